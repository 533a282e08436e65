"""The VDC models (robomodels.vdc) as the study sees them (robofmu.study.models).

The VDC observer offers what the study can use today: its gains and integrator (the sweeps
and the Lyapunov function (42) of the figures need them); it has no hold-bias theory yet and
no dynamics block (its measurement hold keeps the previous step's measurement), so the study
leaves those columns empty. The plant offers its robot model.
"""
from __future__ import annotations

import numpy as np

from . import vdc


def chain_from(p) -> vdc.Chain:
    """The robot model from an FMU's parameter values (raises ValueError naming a parameter)."""
    return vdc.make_chain(p["l"], p["m"], p["I"], p["I_m"], p["Fc"], p["dq_c"], p["g"])


class VDCRobotStudy:
    def __init__(self, chain: vdc.Chain):
        self.chain = chain

    @classmethod
    def from_parameters(cls, p) -> "VDCRobotStudy":
        return cls(chain_from(p))


class VDCObserverStudy:
    # the measurement each measurement_hold expects over a step: its value at the step's
    # "end" (the plant stepped first, gauss-seidel) or "start" (jacobi); zero-order: either
    EXPECTS = {"interpolate": "end", "extrapolate": "start"}

    def __init__(self, chain: vdc.Chain, ell, L_B, integrator: str, measurement_hold: str = "zero-order"):
        self.chain = chain
        self.ell, self.L_B = (np.asarray(v, dtype=float) for v in (ell, L_B))
        self.integrator = integrator
        self.measurement_hold = measurement_hold

    @classmethod
    def from_parameters(cls, p) -> "VDCObserverStudy":
        return cls(chain_from(p), p["ell"], p["L_B"], str(p["integrator"]),
                   str(p.get("measurement_hold", "zero-order")))

    def hold_note(self, given: str) -> str | None:
        """Why the measurement_hold does not fit a coupling that gives the observer the
        measurement of the step's ``given`` end ("start" or "end"), or None when it fits."""
        expected = self.EXPECTS.get(self.measurement_hold)
        if expected in (None, given):
            return None
        fits = next(hold for hold, end in self.EXPECTS.items() if end == given)
        return (f"measurement_hold = {self.measurement_hold!r} expects the measurement at the {expected} of each "
                f"step, but this coupling gives it at the {given} (jacobi and libcosim: the start; gauss-seidel "
                f"with the plant first: the end), which biases the estimate; {fits!r} (or 'zero-order') fits")

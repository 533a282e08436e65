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
    def __init__(self, chain: vdc.Chain, ell, L_B, integrator: str):
        self.chain = chain
        self.ell, self.L_B = (np.asarray(v, dtype=float) for v in (ell, L_B))
        self.integrator = integrator

    @classmethod
    def from_parameters(cls, p) -> "VDCObserverStudy":
        return cls(chain_from(p), p["ell"], p["L_B"], str(p["integrator"]))

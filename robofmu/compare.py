"""Comparing result CSVs: per-signal maximum deviation after interpolation onto the reference's grid."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from .errors import RobofmuError


@dataclass
class Comparison:
    table: pd.DataFrame   # one row per signal: max_abs, max_rel, at_time, within
    rtol: float
    atol: float

    @property
    def within(self) -> bool:
        return bool(self.table["within"].all())


def compare(result: pd.DataFrame, reference: pd.DataFrame, signals: list[str] | None = None,
            rtol: float = 1e-6, atol: float = 1e-9, labels: tuple[str, str] = ("result", "reference")
            ) -> Comparison:
    """Compare ``result`` with ``reference`` signal by signal.

    The result is linearly interpolated onto the reference's time grid (only
    the part of the grid both cover); a point is within tolerance when
    |result - reference| <= atol + rtol |reference|.
    """
    common = [c for c in reference.columns if c != "time" and c in result.columns]
    if signals:
        missing = [s for s in signals if s not in common]
        if missing:
            raise RobofmuError(f"--signals: {', '.join(missing)} not in both {labels[0]} and {labels[1]}")
        common = list(signals)
    if not common:
        raise RobofmuError(f"{labels[0]} and {labels[1]} have no signal in common")
    t_ref = reference["time"].to_numpy()
    t_res = result["time"].to_numpy()
    inside = (t_ref >= t_res[0] - 1e-12) & (t_ref <= t_res[-1] + 1e-12)
    if not inside.any():
        raise RobofmuError(f"{labels[0]} and {labels[1]} do not overlap in time")
    rows = []
    for name in common:
        ref = reference[name].to_numpy()[inside]
        res = np.interp(t_ref[inside], t_res, result[name].to_numpy())
        deviation = np.abs(res - ref)
        k = int(np.argmax(deviation))
        scale = np.maximum(np.abs(ref), np.finfo(float).tiny)
        rows.append({"signal": name, "max_abs": float(deviation[k]),
                     "max_rel": float(np.max(deviation / scale)),
                     "at_time": float(t_ref[inside][k]),
                     "within": bool(np.all(deviation <= atol + rtol * np.abs(ref)))})
    return Comparison(pd.DataFrame(rows).set_index("signal"), rtol, atol)

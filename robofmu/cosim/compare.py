"""Comparing result CSVs: per-signal maximum deviation after interpolation onto the reference's grid.

Results from other tools are accepted alike (:func:`load_result`,
:func:`match_signals`): robofmu's and fmpy.ssp's CSVs (``time``,
``instance.variable``), ``fmpy simulate``'s of one FMU (``time``, bare variable
names such as ``q[1]``), and libcosim's file-observer CSVs (one file per
instance, ``<instance>_<timestamp>.csv`` or ``<instance>.csv``, columns
``Time``, ``StepCount``, bare variable names, in older libcosim versions
followed by `` [<reference> <type> <causality>]``).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import RobofmuError

_LIBCOSIM_FILE = re.compile(r"^(?P<instance>.+?)(_\d{8}_\d{6}_\d+)?$")
_LIBCOSIM_SUFFIX = re.compile(r"\s+\[\d+\s+\w+\s+\w+\]$")


def normalize_columns(frame: pd.DataFrame, instance: str | None = None) -> pd.DataFrame:
    """Other tools' column names mapped onto robofmu's (``time``, ``instance.variable``).

    ``Time`` becomes ``time``, libcosim's ``StepCount`` is dropped and its
    `` [16 real output]`` suffixes removed; with ``instance``, bare variable
    names get the prefix ``instance.``.
    """
    frame = frame.drop(columns=[c for c in frame.columns if str(c).strip().strip('"') == "StepCount"])
    renamed = {}
    for column in frame.columns:
        name = _LIBCOSIM_SUFFIX.sub("", str(column).strip().strip('"'))
        if name.lower() in ("time", "time [s]"):
            name = "time"
        elif instance and "." not in name.split("[")[0]:
            name = f"{instance}.{name}"
        renamed[column] = name
    frame = frame.rename(columns=renamed)
    if "time" not in frame.columns:
        raise RobofmuError("no time column (expected 'time' or 'Time')")
    return frame


def load_result(path, instance: str | None = None) -> pd.DataFrame:
    """Read a result CSV of robofmu, fmpy (simulate or SSP) or libcosim, names normalised.

    For a libcosim file-observer CSV the instance is taken from the file name
    (``plant_20240101_120000_123456.csv`` -> ``plant``) unless given.
    """
    path = Path(path)
    if not path.is_file():
        raise RobofmuError(f"{path}: result file not found")
    try:
        frame = pd.read_csv(path)
    except (ValueError, pd.errors.ParserError) as error:
        raise RobofmuError(f"{path}: not a result CSV ({error})") from None
    if instance is None and "StepCount" in frame.columns:
        instance = _LIBCOSIM_FILE.match(path.stem).group("instance")
    try:
        frame = normalize_columns(frame, instance)
    except RobofmuError as error:
        raise RobofmuError(f"{path}: {error}") from None
    bad = [c for c in frame.columns if not pd.api.types.is_numeric_dtype(frame[c])]
    if bad:
        raise RobofmuError(f"{path}: non-numeric column(s) {', '.join(bad[:3])}")
    return frame


def match_signals(result: pd.DataFrame, reference: pd.DataFrame) -> pd.DataFrame:
    """``result`` with columns renamed to the reference's names where they differ only by prefix.

    A bare name on one side (``q[1]``, as ``fmpy simulate`` writes) matches a
    prefixed name on the other (``plant.q[1]``) when exactly one prefixed
    name ends in it; exact names always win.
    """
    ref_names = [c for c in reference.columns if c != "time"]
    res_names = [c for c in result.columns if c != "time"]
    exact = set(ref_names) & set(res_names)
    renamed = {}
    for name in res_names:
        if name in exact:
            continue
        if "." not in name:   # bare result name -> unique prefixed reference name
            candidates = [r for r in ref_names if r not in exact and r.split(".", 1)[-1] == name and "." in r]
        else:                 # prefixed result name -> bare reference name
            bare = name.split(".", 1)[1]
            candidates = [bare] if bare in ref_names and bare not in exact else []
            if candidates and sum(1 for n in res_names if "." in n and n.split(".", 1)[1] == bare) > 1:
                candidates = []  # two instances have this variable: ambiguous
        if len(candidates) == 1:
            renamed[name] = candidates[0]
    if len(set(renamed.values())) != len(renamed):
        taken = {}
        for k, v in renamed.items():
            taken.setdefault(v, []).append(k)
        renamed = {k: v for k, v in renamed.items() if len(taken[v]) == 1}
    return result.rename(columns=renamed)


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

    Names that differ only by an instance prefix are matched first
    (:func:`match_signals`). The result is linearly interpolated onto the
    reference's time grid (only
    the part of the grid both cover); a point is within tolerance when
    |result - reference| <= atol + rtol |reference|.
    """
    result = match_signals(result, reference)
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

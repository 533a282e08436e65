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

import math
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
    if not len(frame):
        raise RobofmuError(f"{path}: a header and no rows")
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


def check_time(frame: pd.DataFrame, label: str) -> np.ndarray:
    """A result's time column: at least one row, finite, never decreasing (one RobofmuError line)."""
    t = frame["time"].to_numpy(dtype=float)
    if not len(t):
        raise RobofmuError(f"{label}: no rows")
    bad = ~np.isfinite(t)
    if bad.any():
        raise RobofmuError(f"{label}: time = {t[bad][0]} at data row {int(np.flatnonzero(bad)[0]) + 1}")
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        k = int(back[0])
        raise RobofmuError(f"{label}: time goes back at data row {k + 2} (t = {t[k + 1]:.9g} s after "
                           f"{t[k]:.9g} s): the rows must be sorted by time")
    return t


@dataclass
class Comparison:
    """``table``: one row per signal of the reference (or of ``--signals``): max_abs, max_rel
    (where |reference| > atol), at_time, within, problem ("" or why it fails outright).
    ``reference_range`` and ``compared_range``: the times the reference covers and the part
    of them that was compared (the result's range); ``complete`` says they are the same."""

    table: pd.DataFrame
    rtol: float
    atol: float
    reference_range: tuple[float, float] = (math.nan, math.nan)
    compared_range: tuple[float, float] = (math.nan, math.nan)
    complete: bool = True
    allow_partial: bool = False

    @property
    def failing(self) -> list[str]:
        return [name for name, ok in self.table["within"].items() if not ok]

    @property
    def within(self) -> bool:
        return not self.failing and (self.complete or self.allow_partial)


def compare(result: pd.DataFrame, reference: pd.DataFrame, signals: list[str] | None = None,
            rtol: float = 1e-6, atol: float = 1e-9, labels: tuple[str, str] = ("result", "reference"),
            allow_partial: bool = False) -> Comparison:
    """Compare ``result`` with ``reference`` signal by signal.

    Names that differ only by an instance prefix are matched first (:func:`match_signals`).
    Every signal of the reference (or of ``signals``) is checked; one the result lacks fails
    by name. The result is linearly interpolated onto the reference's time grid; a point is
    within tolerance when |result - reference| <= atol + rtol |reference|. The result must
    cover the reference's time range: a comparison over less is not within tolerance unless
    ``allow_partial`` (then the part covered is compared, and said).
    """
    for bound, value in (("atol", atol), ("rtol", rtol)):
        if not (math.isfinite(value) and value >= 0):
            raise RobofmuError(f"--{bound} {value}: expected a finite number >= 0")
    t_res = check_time(result, labels[0])
    t_ref = check_time(reference, labels[1])
    result = match_signals(result, reference)
    wanted = [c for c in reference.columns if c != "time"]
    if signals:
        unknown = [s for s in signals if s not in wanted]
        if unknown:
            raise RobofmuError(f"--signals: {', '.join(unknown)} not in {labels[1]}")
        wanted = list(dict.fromkeys(signals))
    if not any(name in result.columns for name in wanted):
        raise RobofmuError(f"{labels[0]} and {labels[1]} have no signal in common")
    slack = 1e-9 * max(1.0, abs(t_ref[0]), abs(t_ref[-1]))
    inside = (t_ref >= t_res[0] - slack) & (t_ref <= t_res[-1] + slack)
    if not inside.any():
        raise RobofmuError(f"{labels[0]} (t = {t_res[0]:g} to {t_res[-1]:g} s) and {labels[1]} "
                           f"(t = {t_ref[0]:g} to {t_ref[-1]:g} s) do not overlap in time")
    grid = t_ref[inside]
    rows = []
    for name in wanted:
        if name not in result.columns:
            rows.append({"signal": name, "max_abs": math.nan, "max_rel": math.nan, "at_time": math.nan,
                         "within": False, "problem": f"missing from {labels[0]}"})
            continue
        ref = reference[name].to_numpy(dtype=float)[inside]
        res = np.interp(grid, t_res, result[name].to_numpy(dtype=float))
        deviation = np.abs(res - ref)
        k = int(np.argmax(np.where(np.isnan(deviation), np.inf, deviation)))
        relevant = np.abs(ref) > atol           # relative deviation where the reference is not ~0
        max_rel = float(np.max(deviation[relevant] / np.abs(ref[relevant]))) if relevant.any() else math.nan
        rows.append({"signal": name, "max_abs": float(deviation[k]), "max_rel": max_rel,
                     "at_time": float(grid[k]), "within": bool(np.all(deviation <= atol + rtol * np.abs(ref))),
                     "problem": "" if np.all(np.isfinite(res)) else f"not finite in {labels[0]}"})
    return Comparison(pd.DataFrame(rows).set_index("signal"), rtol, atol, (float(t_ref[0]), float(t_ref[-1])),
                      (float(grid[0]), float(grid[-1])), bool(inside.all()), allow_partial)

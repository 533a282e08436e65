"""Convergence metrics of one run: pure functions over arrays (unit-tested on synthetic signals).

Definitions (t the communication grid, e(t) = q_hat' - q' the velocity observer error,
||e|| its Euclidean norm over the joints; every metric is computed for the norm and
per joint):

* **decay rate** lambda (1/s), :func:`decay_rate`: the upper envelope
  env(t) = max_{s >= t} |e(s)| (it removes zero crossings of oscillating errors and
  of a bias that changes sign) is fitted, from the peak of |e| at t_p on, by
  A exp(-lambda s) + B + C s, s = t - t_p, in least squares (lambda by a bounded
  1-D search, A, B, C linear). B + C s absorbs the slowly varying error floor (a
  hold bias proportional to the velocity) that would otherwise flatten a plain
  log-linear fit. The *transient window* is [t_p, t_p + 7/lambda] (the exponential
  part falls by e^-7 ~ 1e-3), found by iterating from [t_p, first time env <
  lo * peak] (lo = 1e-3; half the remaining run if never). NaN with fewer than
  ``min_points`` samples or a non-positive amplitude A.
* **error floor** (rad/s), :func:`error_floor`: RMS of |e| over the last
  ``last`` = 20 % of the run.
* **settling time** (s), :func:`settling_time`: the earliest t after which
  |e| <= tol (default 1e-2 rad/s) for the rest of the run; NaN if the last sample
  is outside the tolerance.
* **integral of |e|** (rad), :func:`integral_abs`: trapezoidal integral over the run.
* **tracking** (rad), :func:`tracking_rms`, :func:`tracking_max`: RMS and maximum
  of ||q - q_d|| after the transient, t >= t0 + ``after`` (default half the run).
* **divergence**, :func:`divergence`: a run diverged when it failed (the master
  raised: a non-finite state or an FMU error; the time is the failure's), when a
  recorded value is non-finite (its time), or when the error did not decay: the
  maximum of ||e|| over the last 20 % of the run exceeds its maximum over the
  first 20 % (time: the first t after the first 20 % where ||e|| exceeds that
  early maximum).
* **largest stable step**, :func:`largest_stable_step`: over a sweep of H, the
  largest H such that neither it nor any smaller swept H diverged.
* **fitted order**, :func:`fitted_order`: least-squares slope of ln(floor) against
  ln(H).
"""
from __future__ import annotations

import math

import numpy as np
import pandas as pd

DEFAULTS = {"lo": 1e-3, "last": 0.2, "tol": 1e-2, "early": 0.2, "min_points": 5}


def envelope(e: np.ndarray) -> np.ndarray:
    """Upper envelope env(t) = max over s >= t of |e(s)| (non-increasing)."""
    a = np.abs(np.asarray(e, dtype=float))
    return np.maximum.accumulate(a[::-1])[::-1]


def _last(t: np.ndarray, fraction: float) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    return t >= t[-1] - fraction * (t[-1] - t[0]) - 1e-12 * max(1.0, abs(t[-1]))


def error_floor(t, e, last: float = DEFAULTS["last"]) -> float:
    """RMS of |e| over the last ``last`` fraction of the run."""
    e = np.asarray(e, dtype=float)
    keep = _last(t, last)
    return float(np.sqrt(np.mean(e[keep] ** 2)))


def _fit_exponential(s: np.ndarray, y: np.ndarray, lam_bounds: tuple[float, float]) -> tuple[float, float]:
    """Least squares y ~ A exp(-lam s) + B + C s over lam (variable projection); returns (lam, A)."""
    from scipy.optimize import minimize_scalar

    def solve(log_lam):
        X = np.column_stack([np.exp(-np.exp(log_lam) * s), np.ones_like(s), s])
        coef, *_ = np.linalg.lstsq(X, y, rcond=None)
        return float(np.sum((X @ coef - y) ** 2)), coef

    grid = np.linspace(np.log(lam_bounds[0]), np.log(lam_bounds[1]), 61)
    costs = [solve(g)[0] for g in grid]
    k = int(np.argmin(costs))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    best = minimize_scalar(lambda g: solve(g)[0], bounds=(lo, hi), method="bounded",
                           options={"xatol": 1e-6}).x if hi > lo else grid[k]
    return float(np.exp(best)), float(solve(best)[1][0])


def decay_window(t, e, lo: float = DEFAULTS["lo"], iterations: int = 5,
                 min_points: int = DEFAULTS["min_points"]) -> tuple[int, int, float]:
    """(i0, i1, rate): the transient window [i0, i1) and the rate fitted on it (module docstring)."""
    t = np.asarray(t, dtype=float)
    env = envelope(e)
    i0 = int(np.argmax(np.abs(np.asarray(e, dtype=float))))
    s = t[i0:] - t[i0]
    y = env[i0:]
    peak = y[0]
    n = len(s)
    if n < min_points or not peak > 0:
        return i0, i0 + n, math.nan
    dt = float(np.min(np.diff(t))) if len(t) > 1 else 1.0
    lam_bounds = (0.1 / max(s[-1], dt), 20.0 / dt)
    below = np.flatnonzero(y < lo * peak)
    end = s[below[0]] if len(below) else 0.5 * s[-1]
    lam = math.nan
    for _ in range(iterations):
        i1 = int(np.searchsorted(s, end, side="right"))
        if i1 < min_points:
            i1 = min(min_points, n)
        lam, amplitude = _fit_exponential(s[:i1], y[:i1], lam_bounds)
        if not amplitude > 0:
            return i0, i0 + i1, math.nan
        new_end = min(7.0 / lam, s[-1])       # the exponential part decays by e^-7 ~ 1e-3
        if abs(new_end - end) <= 0.02 * end:
            break
        end = new_end
    return i0, i0 + i1, lam


def decay_rate(t, e, lo: float = DEFAULTS["lo"], min_points: int = DEFAULTS["min_points"]) -> float:
    """Exponential convergence rate (1/s) of |e| fitted on its transient window (module docstring)."""
    t = np.asarray(t, dtype=float)
    e = np.asarray(e, dtype=float)
    if len(t) < min_points or not np.all(np.isfinite(e)):
        return math.nan
    i0, i1, lam = decay_window(t, e, lo, min_points=min_points)
    if i1 - i0 < min_points:
        return math.nan
    return lam


def settling_time(t, e, tol: float = DEFAULTS["tol"]) -> float:
    """Earliest time after which |e| <= tol for the rest of the run (NaN if the end is outside)."""
    t = np.asarray(t, dtype=float)
    outside = np.flatnonzero(~(np.abs(np.asarray(e, dtype=float)) <= tol))
    if not len(outside):
        return float(t[0])
    if outside[-1] == len(t) - 1:
        return math.nan
    return float(t[outside[-1] + 1])


def integral_abs(t, e) -> float:
    """Trapezoidal integral of |e| over the run."""
    return float(np.trapezoid(np.abs(np.asarray(e, dtype=float)), np.asarray(t, dtype=float)))


def _after(t, after: float | None) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    start = t[0] + (0.5 * (t[-1] - t[0]) if after is None else after)
    return t >= start - 1e-12 * max(1.0, abs(start))


def tracking_rms(t, err, after: float | None = None) -> float:
    """RMS of the tracking error (1-D) for t >= t0 + after (default: the second half of the run)."""
    err = np.asarray(err, dtype=float)[_after(t, after)]
    return float(np.sqrt(np.mean(err**2))) if len(err) else math.nan


def tracking_max(t, err, after: float | None = None) -> float:
    err = np.abs(np.asarray(err, dtype=float)[_after(t, after)])
    return float(err.max()) if len(err) else math.nan


def divergence(t, e, failed_time: float | None = None,
               early: float = DEFAULTS["early"], last: float = DEFAULTS["last"]) -> tuple[bool, float]:
    """(diverged, time of divergence) by the rules of the module docstring."""
    t = np.asarray(t, dtype=float)
    e = np.abs(np.asarray(e, dtype=float))
    if failed_time is not None:
        return True, float(failed_time)
    bad = np.flatnonzero(~np.isfinite(e))
    if len(bad):
        return True, float(t[bad[0]])
    if len(t) < 2:
        return False, math.nan
    first = t <= t[0] + early * (t[-1] - t[0]) + 1e-12 * max(1.0, abs(t[-1]))
    early_max = e[first].max()
    if e[_last(t, last)].max() > early_max:
        beyond = np.flatnonzero(~first & (e > early_max))
        return True, float(t[beyond[0]])
    return False, math.nan


def largest_stable_step(steps, diverged) -> float:
    """Largest step such that it and every smaller step did not diverge (NaN if the smallest did)."""
    order = np.argsort(np.asarray(steps, dtype=float))
    steps = np.asarray(steps, dtype=float)[order]
    diverged = np.asarray(diverged, dtype=bool)[order]
    if not len(steps) or diverged[0]:
        return math.nan
    bad = np.flatnonzero(diverged)
    return float(steps[bad[0] - 1] if len(bad) else steps[-1])


def fitted_order(steps, values) -> float:
    """Slope of ln(values) against ln(steps), least squares over the finite positive pairs."""
    steps = np.asarray(steps, dtype=float)
    values = np.asarray(values, dtype=float)
    keep = np.isfinite(steps) & np.isfinite(values) & (steps > 0) & (values > 0)
    if keep.sum() < 2:
        return math.nan
    return float(np.polyfit(np.log(steps[keep]), np.log(values[keep]), 1)[0])


# ---------------------------------------------------------------- one run's table
def signal_columns(frame: pd.DataFrame) -> dict[str, list[str]]:
    """Columns by role: dq_hat, dq, q, q_ref (one per joint), found by variable name."""
    import re

    found: dict[str, dict[int, str]] = {"dq_hat": {}, "dq": {}, "q": {}, "q_ref": {}}
    for column in frame.columns:
        match = re.match(r"^[A-Za-z_]\w*\.(dq_hat|dq|q|q_ref)\[(\d+)\]$", column)
        if match and int(match.group(2)) not in found[match.group(1)]:
            found[match.group(1)][int(match.group(2))] = column
    return {role: [cols[i] for i in sorted(cols)] for role, cols in found.items()}


def run_metrics(frame: pd.DataFrame, failed_time: float | None = None, options: dict | None = None) -> dict:
    """Every metric of the module docstring for one run (a result or partial-result DataFrame).

    Keys: ``rate``, ``floor``, ``settling_time``, ``iae``, ``tracking_rms``, ``tracking_max``,
    ``diverged``, ``divergence_time`` for the norm, and ``<metric>_<i>`` per joint i for the
    observer metrics; ``vv_floor``, ``va_floor``, ``aa_floor``: the window means of q'.q',
    q'.q'' and q''.q'' (summed over the joints; q'' by finite differences) over the floor
    window, with which :func:`robofmu.study.theory.predicted_floor` predicts the floor.
    """
    o = {**DEFAULTS, **(options or {})}
    cols = signal_columns(frame)
    t = frame["time"].to_numpy(dtype=float)
    out: dict[str, object] = {"t_end": float(t[-1]) if len(t) else math.nan}
    if len(t) < 2 or not cols["dq_hat"] or len(cols["dq_hat"]) != len(cols["dq"]):
        out.update(diverged=failed_time is not None,
                   divergence_time=math.nan if failed_time is None else float(failed_time))
        return out
    E = frame[cols["dq_hat"]].to_numpy(dtype=float) - frame[cols["dq"]].to_numpy(dtype=float)
    signals = {"": np.linalg.norm(E, axis=1)}
    signals.update({f"_{i + 1}": E[:, i] for i in range(E.shape[1])})
    for suffix, e in signals.items():
        floor = error_floor(t, e, o["last"])
        out[f"rate{suffix}"] = decay_rate(t, e, o["lo"], o["min_points"])
        out[f"floor{suffix}"] = floor
        out[f"settling_time{suffix}"] = settling_time(t, e, o["tol"])
        out[f"iae{suffix}"] = integral_abs(t, e)
    V = frame[cols["dq"]].to_numpy(dtype=float)
    A = np.gradient(V, t, axis=0)
    window = _last(t, o["last"])
    out["vv_floor"] = float(np.mean(np.sum(V[window] ** 2, axis=1)))
    out["va_floor"] = float(np.mean(np.sum(V[window] * A[window], axis=1)))
    out["aa_floor"] = float(np.mean(np.sum(A[window] ** 2, axis=1)))
    if cols["q_ref"] and len(cols["q_ref"]) == len(cols["q"]):
        Q = frame[cols["q"]].to_numpy(dtype=float) - frame[cols["q_ref"]].to_numpy(dtype=float)
        track = np.linalg.norm(Q, axis=1)
        out["tracking_rms"] = tracking_rms(t, track, o.get("after"))
        out["tracking_max"] = tracking_max(t, track, o.get("after"))
    diverged, when = divergence(t, signals[""], failed_time, o["early"], o["last"])
    out["diverged"] = diverged
    out["divergence_time"] = when
    return out

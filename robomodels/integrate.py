"""Fixed-step integrators used inside the FMUs over one communication step.

``rhs`` is a function of time and state only: the caller closes over the inputs, held over the
step or, when the FMU was given input derivatives, as the polynomial of
:func:`robomodels.holds.taylor` in time.

The state is a list of floats: for the few states of these models, list
arithmetic on Python floats costs a fraction of numpy's per-operation
overhead, and the integrator runs several times per communication step in
every FMU. A numpy-array state is accepted as well (converted at the
boundary; ``rhs`` then receives and returns arrays).
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .errors import ModelError, require

Rhs = Callable[[float, np.ndarray], np.ndarray]

METHODS = ("rk4", "euler")


# Internal steps per communication step: beyond this an h_int is a mistake (at some 10 us a
# substep the run would crawl, looking hung), and the step fails with a message saying so.
MAX_SUBSTEPS = 100_000


def substeps(step: float, h_max: float) -> int:
    """Number of equal substeps of at most ``h_max`` that cover ``step`` (ceil(H/h_int)), at
    most :data:`MAX_SUBSTEPS` (raises ModelError naming h_int).

    The relative slack keeps 1e-3/1e-4 at 10 substeps instead of 11, also when a
    host passes H give or take an ulp of t (libcosim computes the step size as a
    difference of two times: 1.8e-12 H off at t = 8 s for H = 1 ms).
    """
    ratio = step / h_max * (1.0 - 1e-9)
    if not ratio <= MAX_SUBSTEPS:   # (the message only when needed: this runs every step)
        raise ModelError(f"h_int = {h_max:g} s: {ratio:.3g} internal steps per communication step of "
                         f"{step:g} s, more than {MAX_SUBSTEPS}: choose h_int >= {step / MAX_SUBSTEPS:.3g} s")
    return max(1, math.ceil(ratio))


def _on_lists(rhs: Rhs) -> Rhs:
    """An array right-hand side seen as one on lists."""
    return lambda t, x: np.asarray(rhs(t, np.asarray(x)), dtype=float).tolist()


def rk4(rhs: Rhs, t: float, x, step: float, h_max: float):
    """Classical RK4 over [t, t+step] in ceil(step/h_max) equal substeps: :func:`rk4_driven`
    with no inputs (the same operations on the state)."""
    if isinstance(x, np.ndarray):
        return np.asarray(rk4(_on_lists(rhs), t, x.tolist(), step, h_max))
    return rk4_driven(lambda s, state, _: rhs(s, state), t, x, step, h_max, None)[0]


def rk4_driven(rate, t: float, x: list, step: float, h_max: float, u: list, d1=None, d2=None,
               stages=None):
    """Classical RK4 over [t, t+step] in ceil(step/h_max) equal substeps of x' = rate(t, x, u),
    the inputs u (a flat list of floats) held, or, given their first derivatives ``d1`` (and
    second ``d2``; None: zero), following the FMI 2 input polynomial u + w (d1 + w d2/2) of
    :func:`robomodels.holds.taylor` at each stage's offset w from t. Returns (x at t + step,
    the inputs there): u when held, else the polynomial at the last substep's end w = n (step/n)
    (step itself for one substep; else within an ulp of it).

    ``stages``, instead of d1 and d2: that polynomial already evaluated at the stages, per
    substep k the inputs at its mid-point w = k (step/n) + (step/n)/2 and at its end
    (k + 1) (step/n), as sequences with ``tolist()`` (the FMU shim evaluates them in C with
    these same operations: robofmu.authoring.robot_fmu.RobotFmu.rk4_step).

    Written for the FMUs' step, where it runs every communication step: the inputs are
    evaluated twice a substep (the mid-point serves stages 2 and 3, a substep's end the next
    one's start and, at the last, the FMU's inputs after the step), in one comprehension each,
    and a held input costs nothing.
    """
    n = substeps(step, h_max)
    h = step / n
    half, sixth = 0.5 * h, h / 6.0
    start = u
    for k in range(n):
        tk = t + k * h
        if stages is not None:
            middle, end = stages[2 * k].tolist(), stages[2 * k + 1].tolist()
        elif d1 is None:
            middle = end = u
        else:
            w_middle, w_end = k * h + half, (k + 1) * h
            if d2 is None:
                middle = [a + w_middle * b for a, b in zip(u, d1)]
                end = [a + w_end * b for a, b in zip(u, d1)]
            else:
                middle = [a + w_middle * (b + w_middle * (0.5 * c)) for a, b, c in zip(u, d1, d2)]
                end = [a + w_end * (b + w_end * (0.5 * c)) for a, b, c in zip(u, d1, d2)]
        k1 = rate(tk, x, start)
        k2 = rate(tk + half, [a + half * b for a, b in zip(x, k1)], middle)
        k3 = rate(tk + half, [a + half * b for a, b in zip(x, k2)], middle)
        k4 = rate(tk + h, [a + h * b for a, b in zip(x, k3)], end)
        x = [a + sixth * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)]
        start = end
    return x, start


def euler(rhs: Rhs, t: float, x, step: float):
    """One forward-Euler step per communication step: the discrete-time observer
    as it would run on a controller sampling at 1/step."""
    if isinstance(x, np.ndarray):
        return np.asarray(euler(_on_lists(rhs), t, x.tolist(), step))
    return [a + step * b for a, b in zip(x, rhs(t, x))]


def integrate(method: str, rhs: Rhs, t: float, x: np.ndarray, step: float, h_max: float) -> np.ndarray:
    """Dispatch on the ``integrator`` parameter of an observer FMU."""
    if method == "rk4":
        return rk4(rhs, t, x, step, h_max)
    return euler(rhs, t, x, step)


def check_method(method: str) -> None:
    require(method in METHODS, f"integrator = {method!r}: expected one of {', '.join(METHODS)}")


def check_step(h_int: float) -> None:
    require(h_int > 0 and np.isfinite(h_int), f"h_int = {h_int}: must be a positive step in s")

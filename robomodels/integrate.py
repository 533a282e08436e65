"""Fixed-step integrators used inside the FMUs over one communication step.

Inputs are held over the step (zero-order hold), so ``rhs`` is a function of
time and state only: the caller closes over the held inputs.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from .fmi import require, substeps

Rhs = Callable[[float, np.ndarray], np.ndarray]

METHODS = ("rk4", "euler")


def rk4(rhs: Rhs, t: float, x: np.ndarray, step: float, h_max: float) -> np.ndarray:
    """Classical RK4 over [t, t+step] in ceil(step/h_max) equal substeps."""
    n = substeps(step, h_max)
    h = step / n
    for k in range(n):
        tk = t + k * h
        k1 = rhs(tk, x)
        k2 = rhs(tk + 0.5 * h, x + 0.5 * h * k1)
        k3 = rhs(tk + 0.5 * h, x + 0.5 * h * k2)
        k4 = rhs(tk + h, x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def euler(rhs: Rhs, t: float, x: np.ndarray, step: float) -> np.ndarray:
    """One forward-Euler step per communication step: the discrete-time observer
    as it would run on a controller sampling at 1/step."""
    return x + step * rhs(t, x)


def integrate(method: str, rhs: Rhs, t: float, x: np.ndarray, step: float, h_max: float) -> np.ndarray:
    """Dispatch on the ``integrator`` parameter of an observer FMU."""
    if method == "rk4":
        return rk4(rhs, t, x, step, h_max)
    return euler(rhs, t, x, step)


def check_method(method: str) -> None:
    require(method in METHODS, f"integrator = {method!r}: expected one of {', '.join(METHODS)}")


def check_step(h_int: float) -> None:
    require(h_int > 0 and np.isfinite(h_int), f"h_int = {h_int}: must be a positive step in s")

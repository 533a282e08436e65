"""The model math's own error type and its two checks.

:class:`ModelError` is what every model function raises for a parameter, input or
state it cannot work with; the FMU authoring layer (:mod:`robofmu.authoring`) turns it
into an fmi2Error with the message logged, the study (:mod:`robofmu.study`) into a
one-line error. It is a ``ValueError``, so plain Python callers can catch it as one.
"""
from __future__ import annotations

import math


class ModelError(ValueError):
    """A parameter, input or state that the model cannot work with.

    The message starts with the variable's name, e.g. ``"R2[1] = 0: must be nonzero"``.
    """


def require(condition: bool, message: str) -> None:
    """Raise :class:`ModelError` with ``message`` unless ``condition`` holds."""
    if not condition:
        raise ModelError(message)


def require_finite(name: str, values, time: float, element_names=None) -> None:
    """Raise :class:`ModelError` naming the first non-finite element of a state vector.

    ``element_names`` (e.g. ``["q[1]", "q[2]", "dq[1]", "dq[2]"]``) names the elements
    as the FMU's variables; otherwise they are ``name[i]``.
    """
    if math.isfinite(sum(values)):   # nan and inf propagate through the sum (one pass in C)
        return
    index = next((i for i, v in enumerate(values) if not math.isfinite(v)), None)
    if index is None:                # finite values whose sum overflowed
        return
    element = element_names[index] if element_names else f"{name}[{index + 1}]"
    raise ModelError(f"state {element} = {values[index]} at t = {time:.6g} s: the integration diverged")

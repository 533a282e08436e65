"""The five FMI 2.0 variable types as the master carries them: values, bounds, the value bus, columns.

FMI 2.0 has Real, Integer, Enumeration, Boolean and String variables, and a value reference is
unique *per base type* only (an Integer and a Real may both have value reference 1): every
call that names a value reference is typed (``fmi2GetInteger`` for Integer and Enumeration,
``fmi2GetBoolean``, ``fmi2GetString``, ``fmi2GetReal``), never guessed.

On the master's value bus (one float64 per slot, :mod:`robofmu.cosim.plan`) every type is a
double, exactly: an Integer or Enumeration as itself (fmi2Integer is 32 bits, every value is a
double), a Boolean as 0.0 or 1.0, a String as the number of its text in the loop's string table
(0.0 is the empty string, others in the order first seen). So copies, the skip rules and the
finiteness check need nothing per type; only the gets and sets convert.

A scenario's value for a variable (``parameters``, ``--set``) is typed by the model description:
a finite number for a Real, a whole number for an Integer (within fmi2Integer), a TOML ``true`` /
``false`` for a Boolean, a string for a String, and for an Enumeration the value or the name of
one of its items. Each is checked against the variable's ``min`` / ``max`` (its own, else its
declared type's; an Enumeration's items bound it), with one line naming the variable and its
range.

Result columns follow fmpy's ``simulate_fmu``: Real float64, Integer and Enumeration int32,
Boolean bool (written ``True`` / ``False`` by fmpy's ``write_csv``), String text (which fmpy does
not record; robofmu writes it quoted, as CSV quotes text).
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import RobofmuError

TYPES = ("Real", "Integer", "Enumeration", "Boolean", "String")
INT32 = (-2**31, 2**31 - 1)
# the fmi2Get*/fmi2Set* function family of each type
FAMILY = {"Real": "Real", "Integer": "Integer", "Enumeration": "Integer", "Boolean": "Boolean", "String": "String"}
DTYPES = {"Real": np.float64, "Integer": np.int32, "Enumeration": np.int32, "Boolean": np.bool_, "String": object}


def _number(text) -> float | None:
    try:
        return float(text) if text is not None else None
    except ValueError:
        return None


def bounds(variable) -> tuple[float, float] | None:
    """(min, max) of a Real, Integer or Enumeration variable (infinite where not given); None
    for Boolean and String. An Integer is bounded by fmi2Integer, an Enumeration by its items."""
    if variable.type not in ("Real", "Integer", "Enumeration"):
        return None
    low, high = _number(variable.min), _number(variable.max)
    if variable.type == "Enumeration" and variable.items:
        values = [value for _, value in variable.items]
        low = min(values) if low is None else low
        high = max(values) if high is None else high
    if variable.type in ("Integer", "Enumeration"):
        low = INT32[0] if low is None else max(low, INT32[0])
        high = INT32[1] if high is None else min(high, INT32[1])
    return (-math.inf if low is None else low, math.inf if high is None else high)


def describe_range(variable) -> str:
    if variable.type == "Enumeration" and variable.items:
        return "one of " + ", ".join(f"{value} ({name!r})" for name, value in variable.items)
    low, high = bounds(variable)

    def text(x):
        return f"{int(x)}" if variable.type != "Real" and math.isfinite(x) else f"{x:g}"

    if math.isinf(low):
        return f"at most {text(high)}"
    if math.isinf(high):
        return f"at least {text(low)}"
    return f"{text(low)} to {text(high)}"


def typed_value(variable, value, where: str, fmu: str):
    """A scenario's value for ``variable`` as the Python value of its type, checked (one line
    naming ``where``, the variable of FMU ``fmu`` and what was expected)."""
    name, kind = variable.name, variable.type
    shown = repr(value) if len(repr(value)) <= 60 else repr(value)[:57] + "..."
    what = f"{fmu}.{name} is a{'n' if kind[0] in 'IE' else ''} {kind}"
    if kind == "Boolean":
        if not isinstance(value, bool):
            raise RobofmuError(f"{where}: expected true or false ({what}), got {shown}")
        return value
    if kind == "String":
        if not isinstance(value, str):
            raise RobofmuError(f"{where}: expected a string ({what}), got {shown}")
        return value
    if kind == "Enumeration" and isinstance(value, str):
        named = dict(variable.items)
        if value not in named:
            raise RobofmuError(f"{where}: {value!r} is not an item of {fmu}.{name} "
                               f"(expected {describe_range(variable)})")
        return named[value]
    if kind == "Real":
        number = None
        if not isinstance(value, bool) and isinstance(value, (int, float)):
            try:
                number = float(value)
            except OverflowError:
                pass
        if number is None or not math.isfinite(number):
            raise RobofmuError(f"{where}: expected a finite number (within the range of a double), got {shown} "
                               f"({what})")
    else:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                isinstance(value, float) and not value.is_integer():
            items = " or the name of an item" if kind == "Enumeration" else ""
            raise RobofmuError(f"{where}: expected a whole number{items} ({what}), got {shown}")
        number = int(value)
    low, high = bounds(variable)
    outside = not (low <= number <= high)
    if kind == "Enumeration" and variable.items and number not in [v for _, v in variable.items]:
        outside = True
    if outside:
        raise RobofmuError(f"{where} = {shown}: outside the range of {fmu}.{name} ({describe_range(variable)})")
    return number


def start_value(variable):
    """The variable's start value from the model description as the Python value of its type,
    or None when it has none."""
    text = variable.start
    if text is None:
        return None
    if variable.type == "Real":
        return float(text)
    if variable.type in ("Integer", "Enumeration"):
        return int(text)
    if variable.type == "Boolean":
        return text.strip().lower() in ("true", "1")
    return text


def start_text(variable) -> str:
    """The variable's start value as a scenario (TOML) writes it: ``0.0``, ``3``, ``true``,
    ``"text"`` (the type's zero when it has none)."""
    value = start_value(variable)
    if value is None:
        value = {"Real": 0.0, "Boolean": False, "String": ""}.get(variable.type, 0)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(value)


def column(kind: str, values: np.ndarray, strings=None) -> np.ndarray:
    """Bus values of one recorded variable as a result column (fmpy's dtypes, String as text via
    ``strings``: the loop's table, id -> text)."""
    if kind == "String":
        return np.array([strings(int(v)) for v in values], dtype=object)
    if kind == "Boolean":
        return values != 0.0
    return values.astype(DTYPES[kind])

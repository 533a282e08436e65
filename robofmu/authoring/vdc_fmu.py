"""FMU-side glue of the VDC models (Humaloja et al.): the robot-model parameters every VDC
FMU carries, the robot model built from them, and the gain checks, all raising ModelError
(an fmi2Error naming the parameter)."""
from __future__ import annotations

import math

import numpy as np

from robomodels import vdc
from robomodels.errors import ModelError

from .robot_fmu import RobotFmu

ROBOT_MODEL = (
    # name, default, unit, description
    ("l", 1.0, "m", "Robot model: link length l_i (centre of mass at the distal end, (47))"),
    ("m", 1.0, "kg", "Robot model: link mass m_i, a point mass at the distal end (47)"),
    ("I", 1.0, "kg.m2", "Robot model: rotational inertia I_i of link i about its centre of mass "
                        "(M_B[3,3] = I_i + m_i l_i^2, (47))"),
    ("I_m", 0.1, "kg.m2", "Robot model: joint (actuator) inertia I_m,i of (15)"),
    ("Fc", 1.0, "N.m", "Robot model: friction level, f_c,i = Fc_i tanh(qdot_i / dq_c,i) (15)"),
    ("dq_c", 1.0, "rad/s", "Robot model: friction velocity scale dq_c,i of f_c,i"),
)


def declare_robot_model(fmu: RobotFmu, n: int) -> None:
    """Declare the robot-model parameters (vectors of n) and g on an FMU."""
    for name, default, unit, description in ROBOT_MODEL:
        fmu.parameter(name, default, unit, description, size=n)
    fmu.parameter("g", 9.81, "m/s2", "Robot model: gravity acceleration (vertical plane, y up)")


def chain_of(fmu: RobotFmu) -> vdc.Chain:
    """The robot model an FMU carries, checked (raises ModelError)."""
    try:
        return vdc.make_chain(fmu.l, fmu.m, fmu.I, fmu.I_m, fmu.Fc, fmu.dq_c, fmu.g)
    except ValueError as error:
        raise ModelError(str(error)) from None


def check_gains(**gains) -> None:
    """Raise ModelError for a gain vector with an element that is not finite and > 0."""
    for name, values in gains.items():
        for i, v in enumerate(np.atleast_1d(values)):
            if not (math.isfinite(v) and v > 0):
                raise ModelError(f"{name}[{i + 1}] = {v}: must be > 0")

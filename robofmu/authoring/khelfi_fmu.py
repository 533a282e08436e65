"""FMU-side glue of the Khelfi (1996) models: the robot-model parameters every FMU of the
appendix robot carries, and the bases of the observer and controller FMUs.

Every observer has inputs q, tau and outputs q_hat, dq_hat; every controller has inputs q,
dq_hat, q_ref, dq_ref, ddq_ref and output tau. Each carries its own robot model (the
parameters :data:`ROBOT_MODEL`, named as :data:`robomodels.bn2dof.COEFFICIENT_NAMES`) so that
a mismatch between plant and model can be studied.
"""
from __future__ import annotations

from pythonfmu.default_experiment import DefaultExperiment

from robomodels import bn2dof, control_laws
from robomodels.errors import require_finite
from robomodels.integrate import check_method, check_step, euler

from .robot_fmu import RobotFmu

N = bn2dof.N_JOINTS

# The robot-model parameters: (name, default, unit, description, size)
ROBOT_MODEL = (
    ("phi11", 8.77, "kg.m2", "Robot model: constant part of Phi11 (Khelfi appendix)", None),
    ("phi12", 0.76, "kg.m2", "Robot model: constant part of Phi12 (Khelfi appendix)", None),
    ("phi22", 0.62, "kg.m2", "Robot model: Phi22 (Khelfi appendix)", None),
    ("phi_c", 0.51, "kg.m2", "Robot model: cos(q2) coefficient of Phi12 (twice it in Phi11)", None),
    ("grav1", 7.6, "kg.m", "Robot model: sin(q1) gravity coefficient of G1/g", None),
    ("grav12", 0.63, "kg.m", "Robot model: sin(q1+q2) gravity coefficient of G/g", None),
    ("g", 10.0, "m/s2", "Robot model: gravity constant (the appendix's factor 10)", None),
    ("Fv", 1.0, "N.m.s/rad", "Robot model: viscous friction coefficient", N),
)


def declare_robot_model(fmu: RobotFmu) -> None:
    """Declare the robot-model parameters on an FMU."""
    for name, default, unit, description, size in ROBOT_MODEL:
        fmu.parameter(name, default, unit, description, size=size)


def robot_model_of(fmu: RobotFmu) -> bn2dof.Coefficients:
    """The robot model an FMU carries, after checking it (raises ModelError)."""
    return bn2dof.checked_coefficients({name: getattr(fmu, name) for name in bn2dof.COEFFICIENT_NAMES})


class ObserverFmu(RobotFmu):
    """Velocity observer: integrates its own ODE over each communication step, the inputs held
    or following the polynomial of the input derivatives the master gave for the step."""

    role = "observer"
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=1.0, step_size=1e-3)
    state_name = "x_hat"
    state_element_names: list[str] | None = None  # the state's elements as FMU variables

    def __init__(self, output_dependencies: dict[str, tuple[str, ...]], **kwargs):
        super().__init__(**kwargs)
        declare_robot_model(self)
        self.parameter("dq_hat0", 0.0, "rad/s", "Initial velocity estimate", size=N)
        self.integrator_parameters()
        self.input("q", "rad", "Measured joint angle y", size=N)
        self.input("tau", "N.m", "Applied joint torque u", size=N)
        self.output("q_hat", "rad", "Estimated joint angle", size=N,
                    depends_on=output_dependencies["q_hat"])
        self.output("dq_hat", "rad/s", "Estimated joint velocity", size=N,
                    depends_on=output_dependencies["dq_hat"])
        self.state = [0.0] * N

    def setup(self):
        self.model = robot_model_of(self)
        check_step(self.h_int)
        check_method(self.integrator)

    def rate(self, t, state, inputs):
        """The observer's state derivative on float lists; ``inputs`` = (q1, q2, tau1, tau2) at t."""
        raise NotImplementedError

    def advance(self, t, h):
        inputs = [*self.q, *self.tau]          # the flat inputs, in the order declared
        if self.integrator == "euler":         # reads the inputs at t only
            self.state = euler(lambda s, x: self.rate(s, x, inputs), t, self.state, h)
        else:
            self.state = self.rk4_step(self.rate, t, self.state, h, self.h_int, inputs)
        require_finite(self.state_name, self.state, t + h, self.state_element_names)


class ControllerFmu(RobotFmu):
    """Static output-feedback law: tau is computed from the current inputs (direct feedthrough)."""

    role = "controller"
    memoryless = True
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=1.0, step_size=1e-3)

    def __init__(self, tau_depends_on: tuple[str, ...], **kwargs):
        super().__init__(**kwargs)
        declare_robot_model(self)
        self.parameter("Kp", (80.0, 100.0), "N.m/rad", "Proportional gain (diagonal of Kp)", size=N)
        self.parameter("Kv", (33.0, 10.0), "N.m.s/rad", "Derivative gain (diagonal of Kv)", size=N)
        self.input("q", "rad", "Measured joint angle", size=N)
        self.input("dq_hat", "rad/s", "Estimated joint velocity (from an observer)", size=N)
        self.input("q_ref", "rad", "Desired joint angle q_d", size=N)
        self.input("dq_ref", "rad/s", "Desired joint velocity q_d'", size=N)
        self.input("ddq_ref", "rad/s2", "Desired joint acceleration q_d''", size=N)
        self.output("tau", "N.m", "Commanded joint torque Gamma", size=N, depends_on=tau_depends_on)

    def setup(self):
        self.model = robot_model_of(self)
        control_laws.check_gains(self.Kp, self.Kv)
        self.gains_p, self.gains_v = self.Kp.tolist(), self.Kv.tolist()

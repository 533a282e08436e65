"""Interfaces shared by the Khelfi (1996) observer and controller FMUs.

Every observer has inputs q, tau and outputs q_hat, dq_hat; every controller
has inputs q, dq_hat, q_ref, dq_ref, ddq_ref and output tau. Each carries its
own robot model (the parameters of :data:`robomodels.bn2dof.MODEL_PARAMETERS`)
so that a mismatch between plant and model can be studied.
"""
from __future__ import annotations

from pythonfmu.default_experiment import DefaultExperiment

from . import bn2dof, control_laws
from .fmi import RobotFmu, require_finite
from .integrate import check_method, check_step, integrate
from .integrate import declare_parameters as integrate_parameters

N = bn2dof.N_JOINTS


class ObserverFmu(RobotFmu):
    """Velocity observer: integrates its own ODE over each communication step, inputs held."""

    default_experiment = DefaultExperiment(start_time=0.0, stop_time=1.0, step_size=1e-3)
    state_name = "x_hat"
    state_element_names: list[str] | None = None  # the state's elements as FMU variables

    def __init__(self, output_dependencies: dict[str, tuple[str, ...]], **kwargs):
        super().__init__(**kwargs)
        bn2dof.declare_model_parameters(self)
        self.parameter("dq_hat0", 0.0, "rad/s", "Initial velocity estimate", size=N)
        integrate_parameters(self)
        self.input("q", "rad", "Measured joint angle y", size=N)
        self.input("tau", "N.m", "Applied joint torque u", size=N)
        self.output("q_hat", "rad", "Estimated joint angle", size=N,
                    depends_on=output_dependencies["q_hat"])
        self.output("dq_hat", "rad/s", "Estimated joint velocity", size=N,
                    depends_on=output_dependencies["dq_hat"])
        self.state = [0.0] * N

    def setup(self):
        self.model = bn2dof.coefficients_of(self)
        check_step(self.h_int)
        check_method(self.integrator)

    def rate(self, t, state):
        """The observer's state derivative on float lists, inputs held in ``self.held_q``/``held_tau``."""
        raise NotImplementedError

    def advance(self, t, h):
        self.held_q, self.held_tau = self.q.tolist(), self.tau.tolist()
        self.state = integrate(self.integrator, self.rate, t, self.state, h, self.h_int)
        require_finite(self.state_name, self.state, t + h, self.state_element_names)


class ControllerFmu(RobotFmu):
    """Static output-feedback law: tau is computed from the current inputs (direct feedthrough)."""

    default_experiment = DefaultExperiment(start_time=0.0, stop_time=1.0, step_size=1e-3)

    def __init__(self, tau_depends_on: tuple[str, ...], **kwargs):
        super().__init__(**kwargs)
        bn2dof.declare_model_parameters(self)
        self.parameter("Kp", (80.0, 100.0), "N.m/rad", "Proportional gain (diagonal of Kp)", size=N)
        self.parameter("Kv", (33.0, 10.0), "N.m.s/rad", "Derivative gain (diagonal of Kv)", size=N)
        self.input("q", "rad", "Measured joint angle", size=N)
        self.input("dq_hat", "rad/s", "Estimated joint velocity (from an observer)", size=N)
        self.input("q_ref", "rad", "Desired joint angle q_d", size=N)
        self.input("dq_ref", "rad/s", "Desired joint velocity q_d'", size=N)
        self.input("ddq_ref", "rad/s2", "Desired joint acceleration q_d''", size=N)
        self.output("tau", "N.m", "Commanded joint torque Gamma", size=N, depends_on=tau_depends_on)

    def setup(self):
        self.model = bn2dof.coefficients_of(self)
        control_laws.check_gains(self.Kp, self.Kv)
        self.gains_p, self.gains_v = self.Kp.tolist(), self.Kv.tolist()

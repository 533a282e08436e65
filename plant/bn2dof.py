"""Plant FMU ``BN2DoF``: the 2-DoF robot of Khelfi (1996), Appendix, eq. (1).

State x = (q, q'), integrated with fixed-step RK4 in ceil(H/h_int) equal
substeps per communication step, torque held over the step (or following its input
derivatives, when the master gives them). Output derivatives of order 1 (fmi2GetRealOutputDerivatives):
q' = dq, dq' = the acceleration (1) at the current torque.

Default h_int = 1e-3 s, from a measurement on khelfi_p2p_roo (2 s, H = 1 ms,
plant and observer): against a run with h_int = 1e-5 the joint angles differ by
9.4e-9 rad at h_int = 1e-3 and 9.2e-13 rad at 1e-4, so one RK4 step per
millisecond is far inside the 1e-6 rad the study needs, at a tenth of the cost.
"""
from pythonfmu.default_experiment import DefaultExperiment

from robofmu.authoring.khelfi_fmu import declare_robot_model, robot_model_of
from robofmu.authoring.robot_fmu import RobotFmu
from robomodels import bn2dof
from robomodels.errors import require_finite
from robomodels.integrate import check_step

N = bn2dof.N_JOINTS
STATE_NAMES = [f"q[{i + 1}]" for i in range(N)] + [f"dq[{i + 1}]" for i in range(N)]


class BN2DoF(RobotFmu):
    role = "plant"
    study = "robomodels.bn2dof:BN2DoFStudy"
    description = ("2-DoF robot manipulator in the vertical plane (Berghuis & Nijmeijer 1993, "
                   "as in Khelfi et al. 1996, Appendix) with viscous friction; "
                   "q is the measurement, dq the true velocity for evaluation only")
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=5.0, step_size=1e-3)
    output_derivative_order = 1

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        declare_robot_model(self)
        self.parameter("q0", 0.5, "rad", "Initial joint angle", size=N)
        self.parameter("dq0", 0.0, "rad/s", "Initial joint velocity", size=N)
        self.parameter("h_int", 1e-3, "s", "Largest internal RK4 step (each communication step is split "
                       "into ceil(H/h_int) equal substeps)")
        self.input("tau", "N.m", "Applied joint torque Gamma", size=N)
        self.output("q", "rad", "Joint angle (measured)", size=N)
        self.output("dq", "rad/s", "True joint velocity (not measured; for evaluation only)", size=N,
                    derivative_of="q")
        self.state = [0.0] * (2 * N)

    def setup(self):
        self.model = robot_model_of(self)
        check_step(self.h_int)
        self.state = [*self.q0.tolist(), *self.dq0.tolist()]
        require_finite("x", self.state, self.time, STATE_NAMES)

    def compute_outputs(self):
        self.q[:] = self.state[:N]
        self.dq[:] = self.state[N:]

    def output_derivatives(self, order, names):
        q1, q2, dq1, dq2 = self.state
        derivatives = {"q": [dq1, dq2]}
        if "dq" in names:       # the acceleration only when asked (a hold on q asks for q' only)
            derivatives["dq"] = bn2dof.acceleration_of(self.model, q1, q2, dq1, dq2, *self.tau)
        return derivatives

    def rate(self, t, x, tau):
        q1, q2, dq1, dq2 = x
        return [dq1, dq2, *bn2dof.acceleration_of(self.model, q1, q2, dq1, dq2, tau[0], tau[1])]

    def advance(self, t, h):
        # tau is the only input: the flat inputs are tau
        self.state = self.rk4_step(self.rate, t, self.state, h, self.h_int, self.tau)
        require_finite("x", self.state, t + h, STATE_NAMES)

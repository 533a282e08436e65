"""Source FMU ``Reference``: the desired trajectory q_d(t) = a - b cos(omega t) with its
analytic derivatives (a constant set-point when b = 0). Outputs depend on time only; their
time derivatives of orders 1 and 2 are analytic too (fmi2GetRealOutputDerivatives)."""
import numpy as np
from pythonfmu.default_experiment import DefaultExperiment

from robofmu.authoring.robot_fmu import RobotFmu
from robomodels import control_laws
from robomodels.errors import require

# The 2-joint reference of both papers, and ones for the 4-, 8- and 16-link VDC chains.
FMU_VARIANTS = {"Reference": {}, "Reference4": {"n_joints": 4}, "Reference8": {"n_joints": 8},
                "Reference16": {"n_joints": 16}}


class Reference(RobotFmu):
    role = "reference"
    study = "robomodels.control_laws:ReferenceStudy"
    description = ("Desired joint trajectory q_d(t) = a - b cos(omega t) with analytic first and "
                   "second derivatives; defaults are the trajectory of Khelfi (1996) section 5 and "
                   "Humaloja section 7 (a = 0.8, b = 1, omega = pi/4, pi/5; omega_i = pi/(3+i) "
                   "for further joints)")
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=10.0, step_size=1e-2)
    output_derivative_order = 2

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        N = self.n_joints
        self.parameter("a", 0.8, "rad", "Offset a_i of q_d,i(t) = a_i - b_i cos(omega_i t)", size=N)
        self.parameter("b", 1.0, "rad", "Amplitude b_i (0 for a constant set-point a_i)", size=N)
        self.parameter("omega", np.pi / (4 + np.arange(N)), "1/s", "Angular frequency omega_i", size=N)
        self.output("q_ref", "rad", "Desired joint angle q_d", size=N)
        self.output("dq_ref", "rad/s", "Desired joint velocity q_d'", size=N)
        self.output("ddq_ref", "rad/s2", "Desired joint acceleration q_d''", size=N)

    def setup(self):
        for name in ("a", "b", "omega"):
            values = getattr(self, name)
            for i, v in enumerate(values):
                require(np.isfinite(v), f"{name}[{i + 1}] = {v}: must be finite")
        self.coefficients = (self.a.tolist(), self.b.tolist(), self.omega.tolist())

    def compute_outputs(self):
        self.q_ref[:], self.dq_ref[:], self.ddq_ref[:] = control_laws.reference_of(
            self.coefficients[0], self.coefficients[1], self.coefficients[2], self.time)

    def output_derivatives(self, order, names):
        a, b, omega = self.coefficients
        return {name: control_laws.reference_derivative_of(a, b, omega, self.time, order + n)
                for n, name in enumerate(("q_ref", "dq_ref", "ddq_ref"))}

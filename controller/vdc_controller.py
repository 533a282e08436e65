"""Controller FMU ``VDCController<n>``: virtual decomposition control with observers,
Humaloja et al. section 5 -- required velocities (29)-(31), link control (32)-(33),
joint control (37)-(38).

A static law (no state): tau is computed from the current inputs, so it feeds every input
through. The time derivatives (32) and (38b) need are computed analytically
(:func:`robomodels.vdc.control` says which estimate stands in for which unmeasured signal):
qddot_r from the reference acceleration and the observer's qdot_hat (the derivative of its
q_hat), d/dt ^{B_i}V_r from qddot_r and d/dt U(q) with qdot_hat in place of qdot.

Besides tau it outputs what the observers copy in place of the quantities Assumption 4.1
does not grant (q and tau only): for the joint observers' tau_a in (25b), tau_a_cmd = the
actuation torque (15) leaves of the commanded tau at the required motion, tau - I_m qddot_r -
f_c(qdot_r) = tau_a,r + k (qdot_r - qdot_hat) (the authors' Simulink model uses tau_a,r of (38a),
also an output); for the link observers' F* in (17b), F_ff = (32) without its feedback term
K_B (V_r - V_hat), i.e. M_B d/dt V_r + C_B(omega_hat) V_r + G_B (README.md, "What the VDC
observers are given", has the measured alternatives).

At initialisation the gain conditions of Lemma 5.1, Lemma 5.2 and Theorem 6.3 are checked
for the velocity bound V_bound; the observer gains L_B, ell enter them and are parameters
here too (set them equal to the observer's). A violation is a logged warning naming the
condition, not a failure; so is q_hat(0) != q_d(0), which Theorem 6.3 assumes.
"""
import numpy as np
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Status

from robofmu.authoring.robot_fmu import RobotFmu
from robofmu.authoring.vdc_fmu import chain_of, check_gains, declare_robot_model
from robomodels import vdc

# Built sizes: the paper's 2 links, and 4, 8, 16 links for the chain-length study (one code
# path for every n; the FMI variables are vectors of n, so n is fixed when the FMU is built).
FMU_VARIANTS = {"VDCController2": {"n_joints": 2}, "VDCController4": {"n_joints": 4},
                "VDCController8": {"n_joints": 8}, "VDCController16": {"n_joints": 16}}

REFERENCE = ("q_ref", "dq_ref", "ddq_ref")
INPUTS = REFERENCE + ("q", "q_hat", "dq_hat", "V_hat_x", "V_hat_y", "V_hat_omega")
FEEDFORWARD_INPUTS = REFERENCE + ("q", "q_hat", "dq_hat", "V_hat_omega")   # what (32) reads besides K_B (V_r - V_hat)


class VDCController(RobotFmu):
    role = "controller"
    memoryless = True      # a static law (module docstring)
    study = "robomodels.vdc_study:VDCControllerStudy"
    description = ("Virtual decomposition control with decentralized velocity observers "
                   "(Humaloja et al., (29)-(33), (37)-(38)) for a planar n-link chain: required "
                   "velocities from the observed q_hat, link control with the observed link "
                   "velocities, joint control with the observed joint velocities; checks the gain "
                   "conditions of Lemmas 5.1 and 5.2 at initialisation; carries its own robot model")
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=1.0, step_size=1e-3)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        n = self.n_joints
        declare_robot_model(self, n)
        self.parameter("lam", 10.0, "1/s", "lambda_i of the required velocity (29): "
                       "qdot_r = qdot_d + lambda (q_d - q_hat)", size=n)
        self.parameter("K_B", 100.0, "N.m.s/rad", "Link velocity gain K_B,i of (32): K_B,i times the 3x3 "
                       "identity (Assumption 6.2; kg/s on the linear components)", size=n)
        self.parameter("k", 10.0, "N.m.s/rad", "Joint velocity feedback gain k_i of (38b)", size=n)
        self.parameter("L_B", 200.0, "N.m.s/rad", "The link observer's gain L_B,i, for the Lemma 5.1 check "
                       "only (set it equal to the observer's)", size=n)
        self.parameter("ell", 200.0, "N.m/rad", "The joint observer's gain ell_i, for the Lemma 5.2 check "
                       "only (set it equal to the observer's)", size=n)
        self.parameter("V_bound", 5.0, "m/s", "Velocity bound M_v,i >= ||B_iV|| assumed in the Lemma 5.1 "
                       "check (omega counted in rad/s)", size=n)
        self.input("q_ref", "rad", "Desired joint angle q_d", size=n)
        self.input("dq_ref", "rad/s", "Desired joint velocity q_d'", size=n)
        self.input("ddq_ref", "rad/s2", "Desired joint acceleration q_d''", size=n)
        self.input("q", "rad", "Measured joint angle", size=n)
        self.input("q_hat", "rad", "Observed joint angle q_hat (from the joint observer (25))", size=n)
        self.input("dq_hat", "rad/s", "Observed joint velocity qdot_hat (25a)", size=n)
        self.input("V_hat_x", "m/s", "Observed link velocity B_iV_hat (17a), x component", size=n)
        self.input("V_hat_y", "m/s", "Observed link velocity B_iV_hat (17a), y component", size=n)
        self.input("V_hat_omega", "rad/s", "Observed link angular velocity omega_hat_i (17a)", size=n)
        self.output("tau", "N.m", "Commanded joint torque tau_i (38b)", size=n,
                    depends_on=INPUTS)
        self.output("dq_r", "rad/s", "Required joint velocity qdot_r (29)", size=n,
                    depends_on=("q_ref", "dq_ref", "q_hat"))
        self.output("V_r_x", "m/s", "Required link velocity B_iV_r (30), x component in B_i", size=n,
                    depends_on=("q_ref", "dq_ref", "q", "q_hat"))
        self.output("V_r_y", "m/s", "Required link velocity B_iV_r (30), y component in B_i", size=n,
                    depends_on=("q_ref", "dq_ref", "q", "q_hat"))
        self.output("V_r_omega", "rad/s", "Required link angular velocity (30): dq_r,1 + ... + dq_r,i",
                    size=n, depends_on=("q_ref", "dq_ref", "q_hat"))
        # What the observers copy into (25b) and (17b) in place of the unmeasurable tau_a and F*
        # (Assumption 4.1 grants q and tau only): the controller's own required quantities.
        self.output("tau_a_r", "N.m", "Required joint actuation torque tau_a,r,i = z^T B_iF_r (38a)",
                    size=n, depends_on=INPUTS)
        self.output("tau_a_cmd", "N.m", "Actuation torque the commanded torque leaves for link i at the "
                    "required motion, (15) with qddot_r, qdot_r: tau_i - I_m,i qddot_r,i - f_c,i(qdot_r,i) = "
                    "tau_a,r,i + k_i (qdot_r,i - qdot_hat_i); the joint observer's stand-in for tau_a in (25b)",
                    size=n, depends_on=INPUTS)
        for axis, unit, what in (("x", "N", "force, x component in B_i"), ("y", "N", "force, y component in B_i"),
                                 ("m", "N.m", "moment about joint i")):
            self.output(f"Fstar_ff_{axis}", unit, f"Required net {what} of link i without the velocity "
                        "feedback of (32): M_B d/dt B_iV_r + C_B(omega_hat) B_iV_r + G_B; the link observer's "
                        "stand-in for B_iF* in (17b)", size=n, depends_on=FEEDFORWARD_INPUTS)
        self.warnings: list[str] = []

    def setup(self):
        self.chain = chain = chain_of(self)
        check_gains(lam=self.lam, K_B=self.K_B, k=self.k, L_B=self.L_B, ell=self.ell,
                        V_bound=self.V_bound)
        warnings = vdc.gain_condition_violations(chain, self.L_B, self.K_B, self.ell, self.k,
                                                 self.lam, self.V_bound)
        if self._in_initialization:
            for i in np.flatnonzero(np.abs(np.subtract(self.q_hat, self.q_ref)) > 1e-9):
                warnings.append(f"Theorem 6.3, joint {i + 1}: q_hat(0) = {self.q_hat[i]:g} != "
                                f"q_d(0) = {self.q_ref[i]:g} (the theorem assumes q_hat(0) = q_d(0))")
        self.warnings = warnings
        self._gains = (self.lam.tolist(), self.K_B.tolist(), self.k.tolist())

    def exit_initialization_mode(self):
        super().exit_initialization_mode()
        for message in self.warnings:
            self.log(f"{self.instance_name}: design condition violated: {message}", Fmi2Status.warning)

    def compute_outputs(self):
        # A static law, computed whenever its inputs were set (the authoring layer calls this
        # only then, and after a step).
        tau, dq_r, V_r, tau_a_r, F_ff, tau_a_cmd = self.chain.control_of(
            *self._gains, self.q, self.q_hat, self.dq_hat, (self.V_hat_x, self.V_hat_y, self.V_hat_omega),
            self.q_ref, self.dq_ref, self.ddq_ref)
        self.tau[:] = tau
        self.dq_r[:] = dq_r
        self.V_r_x[:], self.V_r_y[:], self.V_r_omega[:] = V_r
        self.tau_a_r[:] = tau_a_r
        self.tau_a_cmd[:] = tau_a_cmd
        self.Fstar_ff_x[:], self.Fstar_ff_y[:], self.Fstar_ff_m[:] = F_ff

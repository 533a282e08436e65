"""Observer FMU ``VDCObserver<n>``: the decentralized velocity observers of Humaloja et al.,
section 4 -- per link (17), per joint (25) with L_i = ell_i + 1/I_m,i.

State per joint (q_hat_i, z_i), per link (^{B_i}P_hat, ^{B_i}Z). Inputs: what Assumption 4.1
grants, the measured q and the applied torque tau, and the actuation torques tau_a (25b) and
net forces ^{B_i}F* (17b) the observers copy, which are not measurable: the shipped scenarios
connect the controller's tau_a_cmd (tau - I_m qddot_r - f_c(qdot_r)) and F_ff ((32) without
its feedback term) to them (controller/vdc_controller.py; README.md, "What the VDC observers
are given", says what each choice measures). ^{B_i}P of (17a) is computed here from the
measured q, as the path integral of the body velocity (:mod:`robomodels.vdc_sensing`);
gravity G_B in (17b) from the measured q.

Outputs: q_hat (a state: no feedthrough); qdot_hat = z - L (q_hat - q) (25a) and
^{B_i}V_hat = Z - M_B^-1 L_B (P_hat - P) (17a), which feed the measurement q through.

Initial state (the paper gives none besides q_hat(0) = q_d(0) in Theorem 6.3): q_hat(0) =
q_hat0; z(0) such that qdot_hat(0) = dq_hat0 at the measured q(0); P_hat(0) = P(0) =
(0, 0, theta_i(q(0))); Z(0) = V_hat(0) = the link velocities
that dq_hat0 implies at the measured q(0) by (8).

Measurements over a communication step: the observers multiply q and the P they compute from it by high
gains (L = 210 1/s in (25a), M_B^-1 L_B up to ~520 1/s in (17a)). Held constant over a step H
they are a staircase that leads or lags the true signal by H/2 on average, and the velocity
estimates get a bias of about L H/2 qdot (10 % at H = 1 ms; the theory is in
:mod:`robomodels.vdc_study`). The remedy is the master's: a hold that gives the FMU input
derivatives (``experiment.hold`` of a scenario, e.g. ``interpolate``), with which every input
(q, tau, tau_a, F*) follows its polynomial over the step (:meth:`RobotFmu.input_polynomials`);
P follows q along the chord. Held inputs, or q linear with the others held (the shipped
scenarios' interpolate; P is then taken linear between its values at the step's ends), run
the float kernel :meth:`robomodels.vdc.Chain.observer_advance` (G_B of (17b) once per step, at
the angles of the step's midpoint); any other polynomial the generic integrator over the
observers' right-hand side at each stage's inputs (G_B from q there).
"""
import math
from itertools import chain as chained

import numpy as np
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Status

from robofmu.authoring.robot_fmu import RobotFmu
from robofmu.authoring.vdc_fmu import chain_of, check_gains, declare_robot_model
from robomodels import vdc
from robomodels.errors import require_finite
from robomodels.integrate import check_method, check_step, integrate
from robomodels.vdc_sensing import LinkPositions

# Built sizes: the paper's 2 links, and 4, 8, 16 links for the chain-length study (one code
# path for every n; the FMI variables are vectors of n, so n is fixed when the FMU is built).
FMU_VARIANTS = {"VDCObserver2": {"n_joints": 2}, "VDCObserver4": {"n_joints": 4},
                "VDCObserver8": {"n_joints": 8}, "VDCObserver16": {"n_joints": 16}}

MEASUREMENTS = ("q", "tau", "tau_a", "Fstar_x", "Fstar_y", "Fstar_m")


class VDCObserver(RobotFmu):
    role = "observer"
    study = "robomodels.vdc_study:VDCObserverStudy"
    description = ("Decentralized link (17) and joint (25) velocity observers of Humaloja et al. "
                   "for virtual decomposition control of a planar n-link chain; uses the measured "
                   "joint angles (the link positions P are computed from them), the applied torques "
                   "and the actuation torques tau_a and net forces F* given to it; carries its own "
                   "robot model")
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=1.0, step_size=1e-3)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        n = self.n_joints
        declare_robot_model(self, n)
        self.parameter("ell", 200.0, "N.m/rad", "Joint observer gain ell_i of (25b); L_i = ell_i + "
                       "1/I_m,i in (25a) (SI numbers, as in the paper)", size=n)
        self.parameter("L_B", 200.0, "N.m.s/rad", "Link observer gain L_B,i of (17a): L_B,i times the "
                       "3x3 identity (Assumption 6.2; kg/s on the linear components)", size=n)
        self.parameter("q_hat0", 0.0, "rad", "Initial joint angle estimate q_hat(0) (Theorem 6.3 "
                       "assumes q_hat(0) = q_d(0))", size=n)
        self.parameter("dq_hat0", 0.0, "rad/s", "Initial joint velocity estimate qdot_hat(0); the link "
                       "velocity estimates start at the link velocities it implies", size=n)
        self.parameter("V_bound", 5.0, "m/s", "Velocity bound M_v,i >= ||B_iV|| assumed in the check of "
                       "(24) at initialisation (omega counted in rad/s)", size=n)
        self.integrator_parameters()
        self.input("q", "rad", "Measured joint angle", size=n)
        self.input("tau", "N.m", "Applied joint torque tau_i", size=n)
        self.input("tau_a", "N.m", "Joint actuation torque tau_a,i (14) copied into (25b): not measurable "
                   "(the shipped scenarios connect the controller's tau_a_cmd)", size=n)
        self.input("Fstar_x", "N", "Net force B_iF* of link i copied into (17b), x component in B_i: not "
                   "measurable (the shipped scenarios connect the controller's Fstar_ff_x)", size=n)
        self.input("Fstar_y", "N", "Net force B_iF* of link i copied into (17b), y component in B_i: not "
                   "measurable (the shipped scenarios connect the controller's Fstar_ff_y)", size=n)
        self.input("Fstar_m", "N.m", "Net moment B_iF* of link i about joint i copied into (17b): not "
                   "measurable (the shipped scenarios connect the controller's Fstar_ff_m)", size=n)
        self.output("q_hat", "rad", "Estimated joint angle q_hat (25)", size=n)
        self.output("dq_hat", "rad/s", "Estimated joint velocity qdot_hat = z - L (q_hat - q) (25a)",
                    size=n, depends_on=("q",))
        self.output("V_hat_x", "m/s", "Estimated link velocity B_iV_hat (17a), x component in B_i",
                    size=n, depends_on=("q",))
        self.output("V_hat_y", "m/s", "Estimated link velocity B_iV_hat (17a), y component in B_i",
                    size=n, depends_on=("q",))
        self.output("V_hat_omega", "rad/s", "Estimated link angular velocity omega_hat_i (17a)",
                    size=n, depends_on=("q",))
        self.state = tuple([0.0] * n for _ in range(8))   # (q_hat, z, P_hat_x/y/phi, Z_x/y/omega)
        self._state_names = [f"{base}[{i + 1}]" for base in ("q_hat", "z", "P_hat_x", "P_hat_y", "P_hat_phi",
                                                              "Z_x", "Z_y", "Z_omega") for i in range(n)]
        self._positions = LinkPositions([1.0] * n, [0.0] * n)   # ^{B_i}P from the measured q
        self._outputs_at = (None, None, None)   # (state, q, outputs) the kernel left at a step's end
        self.warnings: list[str] = []

    def setup(self):
        self.chain = chain = chain_of(self)
        check_step(self.h_int)
        check_method(self.integrator)
        check_gains(ell=self.ell, L_B=self.L_B, V_bound=self.V_bound)
        self._gains = chain.observer_gains(self.ell, self.L_B)
        self.warnings = vdc.observer_condition_violations(chain, self.L_B, self.ell, self.V_bound)
        if self.integrator == "rk4":
            self.warnings += vdc.observer_integration_violations(chain, self.L_B, self.ell, self.h_int)
        if self._in_initialization:
            self._positions = LinkPositions(self.l.tolist(), self.q)
            z0 = self.dq_hat0 + chain.joint_observer_gain(self.ell) * (self.q_hat0 - np.array(self.q))
            V0 = chain.outward(self.q, self.dq_hat0)
            self.state = (self.q_hat0.tolist(), z0.tolist(), *(p[:] for p in self._positions.P),
                          *(V0[:, k].tolist() for k in range(3)))
            self._check_state(self.time)

    def _check_state(self, time):
        # nan and inf propagate through the sum (one sum over the eight lists: 0.41 us at n = 2
        # against 0.76 as a sum of their sums, measured; 1.03 against 1.11 at n = 16)
        if not math.isfinite(sum(chained(*self.state))):
            require_finite("x_hat", [v for part in self.state for v in part], time, self._state_names)

    def exit_initialization_mode(self):
        super().exit_initialization_mode()
        for message in self.warnings:
            self.log(f"{self.instance_name}: design condition violated: {message}", Fmi2Status.warning)

    def compute_outputs(self):
        state, q, outputs = self._outputs_at
        if state is not self.state or q != self.q:   # not the state and inputs a step ended at
            outputs = self.chain.observer_outputs_of(self.state, self.q, self._positions.at(self.q), self._gains)
        dq_hat, V_hat = outputs
        self.q_hat[:] = self.state[0]
        self.dq_hat[:] = dq_hat
        self.V_hat_x[:], self.V_hat_y[:], self.V_hat_omega[:] = V_hat

    def advance(self, t, h):
        derivatives = self.input_derivatives()       # flat over MEASUREMENTS' elements, q first
        tau, tau_a, F_star = self.tau, self.tau_a, (self.Fstar_x, self.Fstar_y, self.Fstar_m)
        q = self.q[:]
        n = self.n_joints
        if derivatives is None:                     # every input held
            q_rate, end = [0.0] * n, q
        elif derivatives[1] is None and not any(derivatives[0][n:]):
            # q linear over the step (e.g. the master's interpolate), tau, tau_a, F* held; P is
            # taken linear between its values at the step's ends (second order, as the chord)
            q_rate = derivatives[0][:n]
            end = [a + h * r for a, r in zip(q, q_rate)]      # the bits of RobotFmu's end value
        else:
            # any other polynomial: the observers' right-hand side at the inputs of each stage
            # (G_B from q there), through the array API; slower, and no shipped scenario needs it
            self._positions.commit(q)               # a zero-order hold's jump: one chord
            self._advance_on_polynomials(t, h)
            return
        # P at the step's start (after a zero-order hold's jump: one chord) and end, end committed
        P, P_end = self._positions.step(q, end)
        # the kernel computes the outputs at the step's end too (the master reads them next)
        self.state, outputs = self.chain.observer_advance(self.state, self.integrator, h, self.h_int, q, q_rate,
                                                          P, P_end, tau, tau_a, F_star, self._gains)
        self._outputs_at = (self.state, end, outputs)
        if derivatives is not None:                 # the inputs at the step's end: q moved, the rest held
            self.inputs_reached(end)
        self._check_state(t + h)

    def _advance_on_polynomials(self, t, h):
        chain, n, inputs = self.chain, self.n_joints, self.step_inputs(MEASUREMENTS, t)

        def rhs(s, x):
            q, tau, tau_a, F_x, F_y, F_m = inputs(s)
            return chain.observer_rates(x, q, tau, tau_a, np.array([F_x, F_y, F_m]).T,
                                        np.array(self._positions.at(q)).T, self.ell, self.L_B)

        x = integrate(self.integrator, rhs, t, vdc.flat_observer_state(self.state), h, self.h_int)
        self._positions.commit(inputs(t + h)[0])
        self.state = vdc.observer_state(x, n)
        self._check_state(t + h)

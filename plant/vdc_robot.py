"""Plant FMU ``VDCRobot<n>``: a planar open chain of n revolute joints in the vertical plane,
modelled link by link as in virtual decomposition control (Humaloja et al., sections 3, 7).

Links (11) with M_B, C_B of (47) and the gravity wrench of each link from its absolute
orientation; joints (15) with inertia I_m and friction f_c = Fc tanh(qdot / dq_c).
The link and joint models are coupled through (8), (12)-(14); the plant solves them
for qddot link by link, O(n) (see :meth:`robomodels.vdc.Chain._articulated`).

State x = (q, qdot, ^{B_i}P), integrated with fixed-step RK4 in ceil(H/h_int) equal
substeps per communication step, torque held over the step or following the input
derivatives the master gives for the step (:meth:`robomodels.vdc.Chain.plant_step`).

Measured output: the joint angles q (Assumption 4.1 grants q and the applied torque tau).
Evaluation-only outputs (their descriptions begin "Evaluation only"; no shipped scenario
connects them to an observer or controller input, tests/test_vdc_fidelity.py checks it):

* dq and the link velocities ^{B_i}V: what the observers estimate;
* the joint actuation torques tau_a,i = z_tau^T ^{B_i}F (14), i.e. the torque the joint
  transmits to link i, and each link's net force/moment ^{B_i}F* (11) in its frame {B_i}
  (they contain qddot: no function of q and tau); the observers copy the controller's
  tau_a_cmd and F_ff instead (controller/vdc_controller.py);
* each link's "position" ^{B_i}P with d/dt ^{B_i}P = ^{B_i}V, integrated inside the plant
  from ^{B_i}P(0) = (0, 0, theta_i(0)). Its angular component is the absolute link angle
  theta_i; its linear components integrate the body-frame velocity (not a function of q);
  the observers integrate the same from the measured q (robomodels.vdc_sensing), which is
  this output's limit as the communication step goes to zero.

tau_a and F* depend on the applied torque directly (through qddot): they are the plant's
only direct-feedthrough outputs.
Output derivatives of order 1 (fmi2GetRealOutputDerivatives), with the torque held: q' = dq,
dq' = qddot, P' = V, V' = dV (the link accelerations), and for tau_a, F* (whose derivatives
involve the jerk, which the model does not have in closed form) a central difference of the
output function along the state's own rate, over +-1e-6 s.
"""
import math

import numpy as np
from pythonfmu.default_experiment import DefaultExperiment

from robofmu.authoring.robot_fmu import RobotFmu
from robofmu.authoring.vdc_fmu import chain_of, declare_robot_model
from robomodels.errors import require_finite
from robomodels.integrate import check_step

# Built sizes: the paper's 2 links, and 4, 8, 16 links for the chain-length study (one code
# path for every n; the FMI variables are vectors of n, so n is fixed when the FMU is built).
FMU_VARIANTS = {"VDCRobot2": {"n_joints": 2}, "VDCRobot4": {"n_joints": 4},
                "VDCRobot8": {"n_joints": 8}, "VDCRobot16": {"n_joints": 16}}


# The start of every evaluation-only output's description (tests/test_vdc_fidelity.py checks
# that no shipped scenario connects such an output to an observer or controller).
EVALUATION_ONLY = ("Evaluation only (Assumption 4.1 grants q and tau; no observer or controller input may "
                   "connect to it): ")


class VDCRobot(RobotFmu):
    on_demand_outputs = ("tau_a", "Fstar_x", "Fstar_y", "Fstar_m")
    role = "plant"
    study = "robomodels.vdc_study:VDCRobotStudy"
    description = ("Planar n-link open-chain robot in the vertical plane modelled by virtual "
                   "decomposition (Humaloja et al., sections 3 and 7: link dynamics (11) with (47), "
                   "joint dynamics (15) with tanh friction); measured output q; for evaluation only "
                   "(not measurable under Assumption 4.1): dq, the joint actuation torques tau_a, the "
                   "link net forces/moments F*, link positions P and link velocities V")
    default_experiment = DefaultExperiment(start_time=0.0, stop_time=5.0, step_size=1e-3)
    output_derivative_order = 1

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        n = self.n_joints
        declare_robot_model(self, n)
        self.parameter("q0", 0.0, "rad", "Initial joint angle (q_1 from the horizontal, q_i relative "
                       "to link i-1)", size=n)
        self.parameter("dq0", 0.0, "rad/s", "Initial joint velocity", size=n)
        self.parameter("h_int", 1e-3, "s", "Largest internal RK4 step (each communication step is split "
                       "into ceil(H/h_int) equal substeps)")
        self.input("tau", "N.m", "Applied joint torque tau_i (15)", size=n)
        self.output("q", "rad", "Joint angle (measured)", size=n)
        self.output("dq", "rad/s", EVALUATION_ONLY + "true joint velocity", size=n)
        self.output("tau_a", "N.m", EVALUATION_ONLY + "joint actuation torque "
                    "tau_a,i = z^T B_iF (14), transmitted from joint i to link i", size=n, depends_on=("tau",))
        self.output("Fstar_x", "N", EVALUATION_ONLY + "net force B_iF* of link i (11), x component in "
                    "frame B_i (along the link)", size=n, depends_on=("tau",))
        self.output("Fstar_y", "N", EVALUATION_ONLY + "net force B_iF* of link i (11), y component in "
                    "frame B_i (normal to the link)", size=n, depends_on=("tau",))
        self.output("Fstar_m", "N.m", EVALUATION_ONLY + "net moment B_iF* of link i (11) about the "
                    "origin of B_i (joint i)", size=n, depends_on=("tau",))
        self.output("P_x", "m", EVALUATION_ONLY + "link position B_iP, x component: integral of "
                    "B_iV_x from 0 (a quasi-coordinate)", size=n)
        self.output("P_y", "m", EVALUATION_ONLY + "link position B_iP, y component: integral of "
                    "B_iV_y from 0 (a quasi-coordinate)", size=n)
        self.output("P_phi", "rad", EVALUATION_ONLY + "link position B_iP, angular component: "
                    "integral of omega_i, i.e. the absolute link angle q_1 + ... + q_i", size=n)
        self.output("V_x", "m/s", EVALUATION_ONLY + "true link velocity B_iV, x "
                    "component: velocity of joint i along link i", size=n)
        self.output("V_y", "m/s", EVALUATION_ONLY + "true link velocity B_iV, y "
                    "component: velocity of joint i normal to link i", size=n)
        self.output("V_omega", "rad/s", EVALUATION_ONLY + "true link angular velocity "
                    "omega_i = dq_1 + ... + dq_i", size=n)
        self.state = ([0.0] * n, [0.0] * n, ([0.0] * n, [0.0] * n, [0.0] * n))   # (q, dq, (P_x, P_y, P_phi))
        self._state_names = [f"{base}[{i + 1}]" for base in ("q", "dq", "P_x", "P_y", "P_phi") for i in range(n)]
        self._outputs_of = None   # (state, tau) the outputs were last computed for

    def setup(self):
        self._outputs_of = None
        self.chain = chain_of(self)
        check_step(self.h_int)
        q0 = self.q0.tolist()
        n = len(q0)
        self.state = (q0, self.dq0.tolist(), ([0.0] * n, [0.0] * n, np.cumsum(q0).tolist()))
        self._check_state(self.time)

    def _check_state(self, time):
        q, dq, (Px, Py, Pw) = self.state
        if not math.isfinite(sum(q) + sum(dq) + sum(Px) + sum(Py)):   # nan, inf propagate (P_phi sums q)
            require_finite("x", q + dq + Px + Py + Pw, time, self._state_names)

    def compute_outputs(self):
        # The master reads the outputs after each step and again once the new tau is set
        # (tau_a and F* feed tau through): the state's own outputs are written once per state.
        state, tau = self.state, self.tau
        written = self._outputs_of
        if written is not None and written[0] is state and written[1] == tau:
            return
        tau = tau[:]   # a copy: kept in _outputs_of
        q, dq, P = state
        if written is None or written[0] is not state:
            # The state's outputs need no torque: the outward pass and the torque-free part of
            # the inward one, which the next step's first RK4 stage runs the rest of at the
            # torque set by then (comment above robomodels.vdc.Chain._articulated). tau_a and F*
            # are evaluation-only (no shipped scenario connects them): computed when a get asks
            # for them (compute_on_demand_outputs).
            V, self._at_state = self.chain.plant_velocities(q, dq)
            self.q[:], self.dq[:] = q, dq
            self.P_x[:], self.P_y[:], self.P_phi[:] = P
            self.V_x[:], self.V_y[:], self.V_omega[:] = V
        # A new tau at the same state changes tau_a and F* only, computed when asked for; their
        # evaluation is not kept as the next step's first stage: that stage runs this same part
        # of the recursion itself, over what the evaluation above left in the chain, so a run
        # does not depend on whether the master asked for tau_a and F* (evaluation-only
        # outputs, got where recorded)
        self._outputs_of = (state, tau)
        self.on_demand_outputs_stale = True

    def compute_on_demand_outputs(self):
        # the same operations as a full recursion at (state, tau) (Chain.plant_outputs_at)
        _, _, F, tau_a, _ = self.chain.plant_outputs_at(self._at_state, self._outputs_of[1])
        self.Fstar_x[:], self.Fstar_y[:], self.Fstar_m[:] = F
        self.tau_a[:] = tau_a

    def output_derivatives(self, order, names):
        q, dq, _ = self.state
        if names <= {"q"}:      # a hold on the measurement asks for q' only: no recursion
            return {"q": dq}
        q, dq, tau = np.array(q), np.array(dq), self.tau
        now = self.chain.plant_signals(q, dq, tau)
        ddq, eps = now["ddq"], 1e-6
        ahead, behind = (self.chain.plant_signals(q + sign * eps * dq, dq + sign * eps * ddq, tau) for sign in (1, -1))
        dF = (ahead["F_star"] - behind["F_star"]) / (2 * eps)
        V, dV = now["V"], now["dV"]
        return {"q": dq, "dq": ddq, "P_x": V[:, 0], "P_y": V[:, 1], "P_phi": V[:, 2],
                "V_x": dV[:, 0], "V_y": dV[:, 1], "V_omega": dV[:, 2],
                "tau_a": (ahead["tau_a"] - behind["tau_a"]) / (2 * eps),
                "Fstar_x": dF[:, 0], "Fstar_y": dF[:, 1], "Fstar_m": dF[:, 2]}

    def advance(self, t, h):
        q, dq, P = self.state
        torque = self.step_inputs(("tau",), t)
        self.state = self.chain.plant_step(q, dq, P, self.tau, h, self.h_int, None,
                                           None if torque is None else (lambda s: torque(s)[0]), t)
        self._outputs_of = None
        self._check_state(t + h)

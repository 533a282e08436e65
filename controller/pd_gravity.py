"""Controller FMU ``PDGravity``: point-to-point control with gravity compensation,
Khelfi et al. (1996) eq. (68), Gamma = G(q) - Kp (q - q_d) - Kv q_hat'."""
from robofmu.authoring.khelfi_fmu import ControllerFmu
from robomodels import control_laws


class PDGravity(ControllerFmu):
    study = "robomodels.control_laws:PDGravityStudy"
    description = ("Observer-based PD control with gravity compensation, Khelfi et al. (1996) eq. (68); "
                   "q_ref is the set-point q_d (dq_ref and ddq_ref are accepted and unused)")

    def __init__(self, **kwargs):
        super().__init__(tau_depends_on=("q", "dq_hat", "q_ref"), **kwargs)

    def compute_outputs(self):
        self.tau[:] = control_laws.pd_gravity_of(self.model, self.gains_p, self.gains_v, self.q,
                                                 self.dq_hat, self.q_ref)

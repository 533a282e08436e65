"""Controller FMU ``TrajectoryTracking``: Khelfi et al. (1996) eq. (79), with the
observer's velocity estimate in place of q' wherever it appears."""
from robomodels import control_laws
from robomodels.khelfi_fmu import ControllerFmu


class TrajectoryTracking(ControllerFmu):
    description = ("Observer-based trajectory control, Khelfi et al. (1996) eq. (79) with the "
                   "estimated velocity in place of the measured one")

    def __init__(self, **kwargs):
        super().__init__(tau_depends_on=("q", "dq_hat", "q_ref", "dq_ref", "ddq_ref"), **kwargs)

    def compute_outputs(self):
        self.tau[:] = control_laws.trajectory_tracking(self.model, self.Kp, self.Kv, self.q, self.dq_hat,
                                                       self.q_ref, self.dq_ref, self.ddq_ref)

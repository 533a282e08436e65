"""Controller FMU ``TrajectoryTracking``: Khelfi et al. (1996) eq. (79), with the
observer's velocity estimate in place of q' wherever it appears."""
from robofmu.authoring.khelfi_fmu import ControllerFmu
from robomodels import control_laws


class TrajectoryTracking(ControllerFmu):
    study = "robomodels.control_laws:TrajectoryTrackingStudy"
    description = ("Observer-based trajectory control, Khelfi et al. (1996) eq. (79) with the "
                   "estimated velocity in place of the measured one")

    def __init__(self, **kwargs):
        super().__init__(tau_depends_on=("q", "dq_hat", "q_ref", "dq_ref", "ddq_ref"), **kwargs)

    def compute_outputs(self):
        self.tau[:] = control_laws.trajectory_tracking_of(
            self.model, self.gains_p, self.gains_v, self.q, self.dq_hat,
            self.q_ref, self.dq_ref, self.ddq_ref)

"""Observer FMU ``ReducedOrderObserver``: Khelfi et al. (1996), eqs (14)-(16), design of section 3.3.

State z (one per joint). q_hat = q and dq_hat = z/R2 - N q (15) feed the
measurement q through directly, so both outputs depend on the input q.
"""

from robofmu.authoring.khelfi_fmu import N, ObserverFmu
from robomodels import reduced_order


class ReducedOrderObserver(ObserverFmu):
    study = "robomodels.reduced_order:ReducedOrderStudy"
    description = ("Reduced-order velocity observer of Khelfi et al. (1996), eqs (14)-(16), designed "
                   "at initialisation by section 3.3 from R1, R2 and the pole N; carries its own "
                   "model of the 2-DoF appendix robot")
    state_name = "z"

    def __init__(self, **kwargs):
        super().__init__(output_dependencies={"q_hat": ("q",), "dq_hat": ("q",)}, **kwargs)
        self.parameter("R1", 0.0, "1/s", "Design parameter R_i1 of R_i = [R_i1 R_i2] (39)", size=N)
        self.parameter("R2", 1.0, "1", "Design parameter R_i2 of R_i = [R_i1 R_i2] (39); nonzero", size=N)
        self.parameter("N", -30.0, "1/s", "Observer pole N_i (negative); k_i follows from (42)", size=N)

    def setup(self):
        super().setup()
        self.design = reduced_order.design(self.R1, self.R2, self.N)
        if self._in_initialization:
            # z(0) follows the measurement at the initial communication point and dq_hat0.
            self.state = reduced_order.initial_z(self.design, self.q, self.dq_hat0).tolist()

    def compute_outputs(self):
        # (15): q_hat = q (E_i1 = 1, M_i1 = 0), dq_hat = z/R2 - N q
        self.q_hat[:] = self.q
        self.dq_hat[:] = reduced_order.velocity_estimate_of(self.design, self.state, self.q)

    def rate(self, t, z, inputs):
        return reduced_order.z_rate_of(self.design, self.model, z, inputs)

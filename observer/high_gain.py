"""Observer FMU ``HighGainObserver``: the full-order observer of Deza & Gauthier (1991)
that Khelfi et al. (1996) compare against in section 5.

State x_hat = (q_hat, dq_hat); both outputs are states, so neither depends
directly on an input.
"""

from robofmu.authoring.khelfi_fmu import N, ObserverFmu
from robomodels import high_gain


class HighGainObserver(ObserverFmu):
    study = "robomodels.high_gain:HighGainStudy"
    description = ("Full-order high-gain observer of Deza & Gauthier (1991), per-joint gain "
                   "[2 theta, theta^2] (double pole -theta), as compared in Khelfi et al. (1996) "
                   "section 5; carries its own model of the 2-DoF appendix robot")
    state_element_names = [f"q_hat[{i + 1}]" for i in range(N)] + [f"dq_hat[{i + 1}]" for i in range(N)]

    def __init__(self, **kwargs):
        super().__init__(output_dependencies={"q_hat": (), "dq_hat": ()}, **kwargs)
        self.parameter("theta", 30.0, "1/s", "Design parameter theta (double observer pole at -theta)")
        self.parameter("q_hat0", 0.0, "rad", "Initial angle estimate", size=N)
        self.state = [0.0] * (2 * N)

    def setup(self):
        super().setup()
        self.k1, self.k2 = high_gain.gain(self.theta).tolist()
        if self._in_initialization:
            self.state = [*self.q_hat0.tolist(), *self.dq_hat0.tolist()]

    def compute_outputs(self):
        self.q_hat[:] = self.state[:N]
        self.dq_hat[:] = self.state[N:]

    def rate(self, t, x_hat, inputs):
        return high_gain.state_rate_of(self.model, self.k1, self.k2, x_hat, inputs)

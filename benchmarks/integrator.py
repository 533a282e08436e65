"""Trivial FMU for benchmarks: y = x, x' = u (exact over a step). Three in a ring are the cost floor
of a co-simulation step: one get, one set and one doStep per FMU and step, no model arithmetic.
Built with the same authoring layer as the models (so its output declares no feedthrough)."""
from robofmu.authoring.robot_fmu import RobotFmu


class Integrator(RobotFmu):
    description = "Benchmark fixture: x' = u, y = x"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.input("u", "1", "Input u")
        self.output("y", "1", "State x")
        self.x = 1.0

    def compute_outputs(self):
        self.y = self.x

    def advance(self, t, h):
        self.x += h * self.u

"""The papers' study on top of the co-simulation core: sweeps, metrics, theory, report,
monolithic references, the papers' figures and the benchmark. It asks the models what it
needs (:mod:`.models`), never their names."""

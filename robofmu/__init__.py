"""robofmu: FMI 2.0 co-simulation models for output-feedback control of robot manipulators.

Layers, each knowing only those below it: the model math (:mod:`robomodels`, numpy only), the
FMU authoring layer (:mod:`robofmu.authoring`, packed into the FMUs), the co-simulation core
(:mod:`robofmu.cosim`, :mod:`robofmu.build`, :mod:`robofmu.engines`: no model known by name),
the papers' study (:mod:`robofmu.study`: it asks the models), the API (this package) and the
CLI (:mod:`robofmu.cli`). From Python::

    import robofmu
    frame = robofmu.run("khelfi_p2p_roo", step=1e-3, ordering="jacobi")   # a pandas DataFrame
    frame.attrs["warnings"]                                               # the FMUs' warnings
"""
__version__ = "0.1.0"

from .api import (InvalidParameter, RobofmuError, RunFailed, RunInterrupted, build, compare,  # noqa: E402
                  ensure_fmus, export_ssp, load_scenario, model_info, models, run, scenario_path, scenarios,
                  start_warnings, sweep)

__all__ = ["__version__", "build", "compare", "ensure_fmus", "export_ssp", "load_scenario", "model_info", "models",
           "run", "scenario_path", "scenarios", "start_warnings", "sweep", "InvalidParameter", "RobofmuError", "RunFailed",
           "RunInterrupted"]

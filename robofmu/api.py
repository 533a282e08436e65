"""The Python API: ``robofmu.run(scenario, step=..., ordering=...) -> DataFrame``."""
from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd

from .cosim.master import simulate
from .cosim.scenario import Scenario, load_scenario, with_overrides


def ensure_fmus(fmu_dir: Path | None = None, quiet: bool = False) -> Path:
    """Build the FMUs into ``fmu_dir`` (default: :func:`robofmu.locations.default_fmu_dir`) if
    any is missing or was built from other sources than today's."""
    from .build import ensure_built, stale_fmus
    from .locations import fmu_dir as resolve_fmu_dir

    fmu_dir = resolve_fmu_dir(fmu_dir)
    if stale_fmus(fmu_dir):
        if not quiet:
            print(f"robofmu: building the FMUs into {fmu_dir} (missing or built from other sources)",
                  file=sys.stderr)
        ensure_built(fmu_dir)
    return fmu_dir


def run(scenario, step: float | None = None, ordering: str | None = None, stop: float | None = None,
        settings: dict | None = None, fmu_dir: Path | None = None, progress: bool = False,
        build: bool = True) -> pd.DataFrame:
    """Co-simulate a scenario (a path to a TOML file, or a loaded :class:`Scenario`).

    ``step``, ``ordering``, ``stop`` override the scenario's experiment;
    ``settings`` maps ``"instance.parameter"`` to a value. Raises
    :class:`robofmu.errors.RobofmuError` on bad input and
    :class:`robofmu.cosim.master.RunFailed` (with ``.partial``) when a run fails.
    """
    if not isinstance(scenario, Scenario):
        if build:
            fmu_dir = ensure_fmus(fmu_dir, quiet=True)
        scenario = load_scenario(scenario, fmu_dir)
    scenario = with_overrides(scenario, step=step, ordering=ordering, stop=stop, settings=settings)
    return simulate(scenario, progress=progress)

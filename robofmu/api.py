"""The Python API: what ``robofmu``'s commands do, as functions (the CLI only parses arguments).

A *scenario* argument is a shipped scenario's name (``"khelfi_p2p_roo"``, see :func:`scenarios`),
a path to a TOML file, or a loaded :class:`~robofmu.cosim.scenario.Scenario`.

FMUs by name (``fmu = "BN2DoF"``): ``fmu_dir`` is *your* FMU folder (``--fmus``): a name is looked
up there first, and robofmu never writes into it. Else the name is one of robofmu's own models,
built when a scenario uses it and it is missing or out of date (unless ``build=False``) into
*robofmu's folder* (:mod:`robofmu.locations`: ``./fmus`` if it exists, else the user cache), where
robofmu never replaces a file it did not build. A model name in both your folder and robofmu's
models takes yours, with one note saying so (:func:`ensure_fmus`).
"""
from __future__ import annotations

import difflib
import hashlib
import re
import sys
import tomllib
from pathlib import Path

import pandas as pd

from .cosim.compare import Comparison, load_result
from .cosim.compare import compare as compare_frames
from .cosim.master import InvalidParameter, RunFailed, RunInterrupted, simulate
from .cosim.scenario import FmuInfo, Scenario, read_fmu
from .cosim.scenario import load_scenario as load_scenario_file
from .cosim.scenario import with_overrides
from .errors import RobofmuError
from .locations import default_fmu_dir, shipped
from .locations import fmu_dir as resolve_fmu_dir

__all__ = ["build", "compare", "ensure_fmus", "export_ssp", "load_scenario", "model_info", "models", "run",
           "scenario_path", "scenarios", "start_warnings", "sweep", "InvalidParameter", "RunFailed", "RunInterrupted", "RobofmuError"]


# ------------------------------------------------------------------- FMUs
def build(fmu_dir=None, shim: bool = True, on_built=None) -> list[Path]:
    """Build every FMU into ``fmu_dir`` (default: robofmu's folder); returns their paths
    (``on_built(path)`` after each). A file there that robofmu did not build is never replaced
    (a RobofmuError)."""
    from .build import build_all

    return build_all(resolve_fmu_dir(fmu_dir), shim=shim, on_built=on_built)


def _fmu_files(fmu_dir=None, model_names=None) -> dict[str, Path]:
    """The FMU files a scenario can name, by name (robofmu's own of ``model_names``, default all,
    built first when missing or out of date): your folder ``fmu_dir``'s before robofmu's."""
    from .build import model_names as all_models
    from .cosim.scenario import fmu_folders

    ensure_fmus(fmu_dir, quiet=True, models=all_models() if model_names is None else model_names,
                note=lambda text: None)
    found: dict[str, Path] = {}
    for folder in fmu_folders(fmu_dir):
        for path in sorted(Path(folder).glob("*.fmu")):
            found.setdefault(path.stem, path)
    return found


def models(fmu_dir=None) -> list[tuple[str, str]]:
    """The FMUs a scenario can name: your folder ``fmu_dir``'s and robofmu's own (built first when
    missing or out of date), as (name, description); a name in both is yours."""
    return [(name, " ".join((read_fmu(path).model_description.description or "").split()))
            for name, path in sorted(_fmu_files(fmu_dir).items())]


def model_info(model, fmu_dir=None) -> FmuInfo:
    """An FMU's model description by model name (your folder's, else robofmu's) or path to a ``.fmu``."""
    from .cosim.scenario import fmu_folders

    path = Path(model)
    if path.suffix != ".fmu":
        found = _fmu_files(fmu_dir, [str(model)])
        if str(model) not in found:
            found = _fmu_files(fmu_dir)
            names = sorted(found)
            near = difflib.get_close_matches(str(model), names, n=3, cutoff=0.5)
            hint = f"did you mean {' or '.join(near)}? " if near else ""
            folders = " or ".join(str(f) for f in fmu_folders(fmu_dir))
            raise RobofmuError(f"{model}: no such model in {folders} ({hint}models: {', '.join(names) or 'none'})")
        path = found[str(model)]
    elif not path.is_file():
        raise RobofmuError(f"{path}: FMU file not found")
    return read_fmu(path)


def ensure_fmus(fmu_dir=None, quiet: bool = False, scenarios=None, note=None, models=None) -> Path | None:
    """Build robofmu's own FMUs that ``scenarios`` (paths or names; default: every shipped
    scenario) use, or the ``models`` named, and that are missing or out of date, into robofmu's folder (one line on stderr
    unless ``quiet``); a model your folder ``fmu_dir`` has is taken from there instead, with one
    ``note`` (default: to stderr) when it is not robofmu's build of that model. Returns
    ``fmu_dir`` (None: none given), the folder to load the scenarios with."""
    from .build import ensure_built, foreign_fmus, is_own_build, model_sources, stale_fmus
    from .cosim.scenario import named_fmus

    note = note or (lambda text: print(text, file=sys.stderr))
    paths = [scenario_path(s) for s in scenarios] if scenarios is not None else \
        sorted(shipped("scenarios").glob("*.toml"))
    used = list(models or [])
    for path in paths if models is None else []:
        try:
            used += named_fmus(tomllib.loads(Path(path).read_text()))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            pass                       # loading the scenario reports it
    ours = {s.name: s for s in model_sources()}
    user = Path(fmu_dir) if fmu_dir else None
    own = default_fmu_dir()
    wanted = []
    for name in dict.fromkeys(n for n in used if n in ours):
        mine = user / f"{name}.fmu" if user else None
        if mine is not None and mine.is_file() and (user.resolve() != own.resolve()):
            if not is_own_build(mine, ours[name]):
                note(f"robofmu: note: FMU {name!r}: took {mine} (your --fmus folder), not robofmu's own model "
                     f"{name} (of the same name)")
            elif stale_fmus(user, [name]):
                note(f"robofmu: note: FMU {name!r}: took {mine} (your --fmus folder), robofmu's {name} built from "
                     f"other sources than today's (`robofmu build --out {user}` rebuilds it there)")
            continue
        wanted.append(name)
    for path in foreign_fmus(own, wanted):
        note(f"robofmu: note: FMU {path.stem!r}: took {path}, which robofmu did not build, not robofmu's own "
             f"model {path.stem} (robofmu does not replace it)")
    if wanted and stale_fmus(own, wanted):
        if not quiet:
            print(f"robofmu: building the FMUs into {own} (missing or built from other sources)", file=sys.stderr)
        ensure_built(own, wanted)
    return user


# -------------------------------------------------------------- scenarios
def scenarios() -> list[tuple[str, str]]:
    """The shipped scenarios: (name, the first line of its description)."""
    found = []
    for path in sorted(shipped("scenarios").glob("*.toml")):
        try:
            description = str(tomllib.loads(path.read_text()).get("description", ""))
        except tomllib.TOMLDecodeError:
            description = ""
        found.append((path.stem, (description.strip().splitlines() or [""])[0]))
    return found


def scenario_path(scenario) -> Path:
    """A scenario file: ``scenario`` itself if it is a path (it ends in .toml, names a folder or an
    existing file), else the shipped scenario of that name."""
    path = Path(scenario)
    if path.suffix == ".toml" or path.exists() or len(path.parts) > 1:
        return path
    shipped_path = shipped("scenarios") / f"{scenario}.toml"
    if shipped_path.is_file():
        return shipped_path
    names = ", ".join(name for name, _ in scenarios())
    raise RobofmuError(f"{scenario}: no scenario file and no shipped scenario of that name (shipped: {names})")


def load_scenario(scenario, fmu_dir=None, build: bool = True, step: float | None = None,
                  ordering: str | None = None, stop: float | None = None, settings: dict | None = None,
                  every: int | None = None, hold: str | None = None, steps: dict | None = None) -> Scenario:
    """A scenario (name, path or Scenario) loaded and checked against its FMUs (built first unless
    ``build=False``), with the overrides of :func:`run` applied and checked."""
    if not isinstance(scenario, Scenario):
        if build:
            ensure_fmus(fmu_dir, quiet=True, scenarios=[scenario])
        scenario = load_scenario_file(scenario_path(scenario), fmu_dir)
    return with_overrides(scenario, step=step, ordering=ordering, stop=stop, settings=settings, every=every,
                          hold=hold, steps=steps)


# -------------------------------------------------------------------- runs
def default_result_path(scenario, step=None, ordering=None, stop=None, settings: list[str] | None = None,
                        every=None, engine: str = "robofmu", hold: str | None = None,
                        steps: list[str] | None = None) -> Path:
    """``results/<scenario>.csv``, with what the command line changes in the name, so that runs
    of different configurations never overwrite each other: ``results/khelfi_p2p_roo-jacobi-
    H0.002-observer.N=-60,-60.csv`` (a hash instead when that would be longer than 120
    characters)."""
    from .cosim.scenario import parse_setting

    parts = [scenario_path(scenario).stem if not isinstance(scenario, Scenario) else
             (scenario.path.stem if scenario.path else "scenario")]
    parts += ["libcosim"] if engine == "libcosim" else []
    parts += [ordering] if ordering else []
    parts += [hold] if hold else []
    parts += [f"H{step:g}"] if step is not None else []
    parts += [f"stop{stop:g}"] if stop is not None else []
    parts += [f"every{every}"] if every is not None else []
    from .cosim.scenario import parse_step_setting

    named = [parse_setting(text) for text in settings or []]
    named += [(f"{name}.step", value) for name, value in map(parse_step_setting, steps or [])]
    for key, value in named:
        shown = ",".join(map(_short, value)) if isinstance(value, list) else _short(value)
        parts.append(f"{key.replace('[', '_').replace(']', '')}={shown}")
    name = re.sub(r"[^A-Za-z0-9._=,+-]", "_", "-".join(parts))
    if len(name) > 120:
        name = f"{parts[0]}-{hashlib.sha256(name.encode()).hexdigest()[:12]}"
    return Path("results") / f"{name}.csv"


def _short(value) -> str:
    return format(value, "g") if isinstance(value, (int, float)) and not isinstance(value, bool) else str(value)


def start_warnings(scenario, fmu_dir=None) -> list[str]:
    """What the models say about a scenario's initial point, one line each, naming the scenario
    (e.g. ``humaloja_vdc2 starts outside Theorem 6.3's guaranteed region (41): ...``; the
    study's :func:`robofmu.study.theory.start_warnings`). Empty for a scenario whose models
    have nothing to say (every Khelfi scenario; a VDC run inside the region)."""
    from .study.theory import start_warnings as models_say

    scenario = load_scenario(scenario, fmu_dir)
    name = scenario.path.stem if scenario.path else scenario.label
    return [f"{name} {warning}" for warning in models_say(scenario)]


def run(scenario, step: float | None = None, ordering: str | None = None, stop: float | None = None,
        settings: dict | None = None, every: int | None = None, fmu_dir=None, loop: str | None = None,
        engine: str = "robofmu", profile: bool = False, progress: bool = False, build: bool = True,
        hold: str | None = None, steps: dict | None = None) -> pd.DataFrame:
    """Co-simulate a scenario; returns the recorded variables over time (``time`` first).

    ``step``, ``ordering``, ``stop``, ``every`` override the scenario's experiment and record;
    ``hold`` (:data:`robomodels.holds.HOLDS`) replaces the hold of every connection;
    ``settings`` maps ``"instance.parameter"`` to a value, ``steps`` an instance to its own
    communication step (multi-rate: seconds, a whole multiple of the base step, or "<m>x"). ``loop``: "c", "python" or None (C,
    or Python with a note when there is no C compiler); ``engine``: "robofmu" or "libcosim" (the
    scenario exported as SSP and run in libcosim). The frame's ``attrs`` hold ``"warnings"`` (the
    FMUs' logged warnings), ``"loop"`` and, with ``profile``, ``"profile"`` (where a step's time
    went). Raises :class:`RobofmuError` on bad input and :class:`RunFailed` (with ``.partial``)
    when a run fails.
    """
    scenario = load_scenario(scenario, fmu_dir, build, step=step, ordering=ordering, stop=stop, settings=settings,
                             every=every, hold=hold, steps=steps)
    if engine == "libcosim":
        if profile:
            raise RobofmuError("--profile: only the robofmu engine can be profiled")
        from .engines.libcosim import simulate_libcosim

        frame = simulate_libcosim(scenario)
        held = sorted({scenario.hold_of(c) for c in scenario.connections} - {"zero-order"})
        if held:
            frame.attrs["warnings"] = [f"libcosim holds every input constant: the scenario's hold "
                                       f"{', '.join(held)} is not applied"] + list(frame.attrs.get("warnings", ()))
        return frame
    if engine != "robofmu":
        raise RobofmuError(f"--engine {engine!r}: expected robofmu or libcosim")
    return simulate(scenario, loop=loop, progress=progress, profile=profile)


def compare(result, reference, signals: list[str] | None = None, rtol: float = 1e-6, atol: float = 1e-9,
            allow_partial: bool = False) -> Comparison:
    """Per-signal maximum deviation of ``result`` from ``reference`` (DataFrames or result CSV paths
    of robofmu, fmpy or libcosim); ``.within`` says whether every signal of the reference (or
    of ``signals``) is in the result and within ``atol + rtol |reference|`` over the
    reference's whole time range (or the part the result covers, with ``allow_partial``)."""
    labels = (str(result) if not isinstance(result, pd.DataFrame) else "result",
              str(reference) if not isinstance(reference, pd.DataFrame) else "reference")
    frames = [x if isinstance(x, pd.DataFrame) else load_result(x) for x in (result, reference)]
    return compare_frames(*frames, signals, rtol=rtol, atol=atol, labels=labels, allow_partial=allow_partial)


def export_ssp(scenario, out, step: float | None = None, stop: float | None = None, settings: dict | None = None,
               fmu_dir=None, steps: dict | None = None) -> Path:
    """Write a scenario as an SSP 1.0 archive (for libcosim, fmpy.ssp and other tools)."""
    from .engines.ssp import export_ssp as write_ssp

    return write_ssp(load_scenario(scenario, fmu_dir, step=step, stop=stop, settings=settings, steps=steps), out)


def sweep(scenarios_, steps, orderings=None, settings=None, vary=None, stop=None, out="sweep", workers=None,
          scheduler=None, fmu_dir=None, progress: bool = False, options: dict | None = None, log=None,
          on_run=None, holds=None):
    """A communication-step sweep (see :mod:`robofmu.study.sweep`); scenarios by name or path;
    ``holds``: hold names to sweep (default: each scenario's own)."""
    from .study.sweep import sweep as run_sweep

    folder = ensure_fmus(fmu_dir, quiet=not progress, scenarios=scenarios_)
    return run_sweep([scenario_path(s) for s in scenarios_], steps, orderings, settings, vary, stop, out,
                     workers=workers, scheduler=scheduler, fmu_dir=folder, progress=progress, options=options,
                     log=log, on_run=on_run, holds=holds)

"""``robofmu sweep``: communication-step sweeps of scenarios, in parallel or on a Dask cluster.

One *run* is a scenario with one communication step H, one ordering, one hold (``--hold``: the
scenario's own when not given) and one value of every ``--vary`` parameter, on top of the fixed
``--set`` overrides. ``interpolate`` under jacobi is extrapolation (:mod:`robofmu.cosim.coupling`):
a sweep leaves that combination out, with one note. Runs are
independent: they execute through the one executor interface of
:mod:`robofmu.cosim.parallel`, in a local process pool (``--workers``, default the number
of cores) or, with ``--scheduler tcp://host:port``, on a Dask distributed cluster; each gives
back a :class:`RunOutcome`. The FMUs travel as files: the parent reads each FMU's bytes once;
a local pool reads them from one temporary folder of the parent's, Dask workers get them
scattered and write them into their own temporary folder (once per worker process), so no
shared file system is assumed there.

Steps: ``--steps 1e-4:5e-2:25`` is 25 log-spaced values, ``--steps 1e-3,2e-3`` a list.
The master needs stop - start to be a whole multiple of H, so each value is rounded
to the nearest (stop - start)/n; metrics.csv keeps both (``step`` and
``step_requested``).

Output in ``--out DIR``:

* ``runs/<scenario>-<ordering>[-<hold>]-H<step>-<key>.csv``: each run's result (atomic, via
  :func:`robofmu.cosim.results.write_result`); a failed run's partial result as
  ``...FAILED.csv``; ``runs/<key>.json`` its metrics row (atomic).
* ``metrics.csv``: one row per run of this sweep (identification, status and reason,
  the metrics of :mod:`robofmu.study.metrics`, the predictions of :mod:`robofmu.study.theory`),
  rewritten atomically after every finished run and at the end, so an interrupt
  keeps what finished and nothing is ever half-written. It holds only what the runs
  compute: the same sweep on another machine writes the same bytes. What depends on the
  machine (each run's ``wall_time`` and ``host``) goes to ``runs/timings.csv``.

A run's key is a hash of the scenario file's content, the content hash of each of its FMUs
(:func:`robofmu.build.content_hash`: a rebuild from changed models is a different run),
the overrides (``--set`` and the varied values), the stop time, the step, the ordering and
the hold (when given and not the one every connection of the scenario has anyway).
A run whose
``runs/<key>.json`` says it finished (``ok`` or ``failed``) is reused, so re-running
the same command resumes an interrupted sweep; rows of status ``error`` (a worker
process that died, a lost Dask worker) are run again. A run that diverges or whose
FMU fails is a row with its reason, never the end of the sweep; so is a worker
process that crashes (a native crash in an FMU: the pool is replaced, the runs that were
pending go on, see :mod:`robofmu.cosim.parallel`). Divergences are the stability data of a
sweep: they are counted in the closing summary (:meth:`SweepResult.summary`), not reported one
by one; other failures and errors get one line each.

Everything is checked before anything is written (the scenarios, overrides and steps, the
output folder, the scheduler address), so a sweep with bad input creates nothing.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import tempfile
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from ..cosim import lifetime
from ..cosim.atomic import check_folder, check_output, write_text
from ..cosim.parallel import check_scheduler, map_unordered
from ..errors import RobofmuError

KEY_VERSION = 2                  # 2: the FMUs' content hashes are part of the key
METRICS_FILE = "metrics.csv"
RUNS_DIR = "runs"
TIMINGS_FILE = "timings.csv"     # in runs/: what depends on the machine
MACHINE_COLUMNS = ("wall_time", "host")
FINISHED = ("ok", "failed")


# ------------------------------------------------------------------ arguments
MAX_SWEPT_STEPS = 1000


def parse_steps(text: str) -> list[float]:
    """``a:b:n`` -> n log-spaced values from a to b; ``a,b,c`` -> a list; ``a`` -> [a]; at most
    :data:`MAX_SWEPT_STEPS` values."""
    try:
        if ":" in text:
            parts = text.split(":")
            if len(parts) != 3:
                raise ValueError
            a, b, n = float(parts[0]), float(parts[1]), int(parts[2])
            if not (0 < a and 0 < b and n >= 1):
                raise ValueError
            if n > MAX_SWEPT_STEPS:
                raise RobofmuError(f"--steps {text!r}: {n} steps, more than a sweep takes ({MAX_SWEPT_STEPS})")
            if n == 1:
                return [a]
            return [a * (b / a) ** (k / (n - 1)) for k in range(n)]
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise RobofmuError(f"--steps {text!r}: expected FIRST:LAST:COUNT (log-spaced) or a comma-"
                           "separated list of positive steps in s") from None
    if not values or any(not (v > 0 and math.isfinite(v)) for v in values):
        raise RobofmuError(f"--steps {text!r}: steps must be positive numbers of seconds")
    if len(values) > MAX_SWEPT_STEPS:
        raise RobofmuError(f"--steps: {len(values)} steps, more than a sweep takes ({MAX_SWEPT_STEPS})")
    return values


def _split_top_level(text: str) -> list[str]:
    """Split on commas outside brackets: ``rk4,euler`` / ``[-30,-30],[-60,-60]``."""
    parts, depth, current = [], 0, ""
    for ch in text:
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(current)
            current = ""
        else:
            current += ch
    parts.append(current)
    return [p.strip() for p in parts if p.strip()]


def parse_vary(text: str) -> tuple[str, list[object]]:
    """``observer.integrator=rk4,euler`` -> ("observer.integrator", ["rk4", "euler"])."""
    from ..cosim.scenario import parse_setting

    key, sep, raw = text.partition("=")
    if not sep or "." not in key or not raw.strip():
        raise RobofmuError(f"--vary {text!r}: expected instance.name=VALUE,VALUE,...")
    return key.strip(), [parse_setting(f"{key.strip()}={v}")[1] for v in _split_top_level(raw)]


def rounded_step(step: float, span: float) -> float:
    """The step nearest to ``step`` that divides ``span`` into a whole number of steps."""
    return span / max(1, round(span / step))


# ---------------------------------------------------------------------- tasks
@dataclass
class Task:
    key: str
    scenario_path: str
    stem: str
    step: float
    step_requested: float
    ordering: str
    stop: float
    settings: dict                       # every override (fixed --set and varied)
    varied: dict                         # the varied part, for the metrics columns
    config: int                          # index into the sweep's configurations
    payload: dict = field(default_factory=dict, repr=False)
    hold: str | None = None              # --hold: every connection's; None: the scenario's own

    @property
    def csv_name(self) -> str:
        hold = f"-{self.hold}" if self.hold else ""
        return f"{self.stem}-{self.ordering}{hold}-H{self.step:.4e}-{self.key}.csv"


def run_key(scenario_text: str, settings: dict, stop: float, step: float, ordering: str,
            fmus: dict[str, str] | None = None, hold: str | None = None) -> str:
    """The run's identity (see the module docstring); ``fmus``: instance -> content hash; without
    a hold the key the run has when its scenario's own holds apply."""
    content = {"version": KEY_VERSION, "scenario": scenario_text, "fmus": sorted((fmus or {}).items()),
               "settings": sorted((k, v) for k, v in settings.items()),
               "stop": repr(float(stop)), "step": repr(float(step)), "ordering": ordering}
    if hold is not None:
        content["hold"] = hold
    canonical = json.dumps(content, sort_keys=True, default=str)
    return hashlib.sha256(canonical.encode()).hexdigest()[:16]


def hold_label(scenario) -> str:
    """The hold a run's row names: the one hold of every connection, or "per-connection"."""
    holds = {scenario.hold_of(c) for c in scenario.connections}
    return holds.pop() if len(holds) == 1 else "per-connection" if holds else scenario.hold


# --------------------------------------------------------------------- worker
@dataclass
class RunOutcome:
    """What one run of a sweep gives back (from a local worker or a Dask worker)."""

    status: str = "ok"                   # "ok", "failed" (diverged, an FMU error, bad input) or "error"
    reason: str = ""
    failed_time: float | None = None
    metrics: dict = field(default_factory=dict)
    n_steps: int | None = None
    wall_time: float = math.nan
    host: str = ""
    frame: object = None                 # the result (Dask: the parent writes it), or None
    written: str | None = None           # the result CSV the worker wrote itself (local pool)


def _crashed(task: "Task", reason: str) -> RunOutcome:
    return RunOutcome(status="error", reason=reason)


_LOCK = threading.Lock()          # one run at a time per process (Dask workers may have threads)
_MATERIALIZED: dict[str, Path] = {}


def _materialize(bundle: dict[str, bytes]) -> Path:
    """Write the FMU files of a bundle into this process's own folder (once per content)."""
    root = _MATERIALIZED.get("root")
    if root is None:
        import atexit
        import shutil

        root = Path(tempfile.mkdtemp(prefix="robofmu_sweep_fmus_"))
        atexit.register(shutil.rmtree, root, True)       # when the Dask worker process ends
        _MATERIALIZED["root"] = root
    for name, data in bundle.items():
        path = root / name
        if name not in _MATERIALIZED:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".part")
            tmp.write_bytes(data)
            os.replace(tmp, path)
            _MATERIALIZED[name] = path
    return root


def execute(task: "Task", bundle: dict[str, bytes] | None = None) -> RunOutcome:
    """Run one task (in a local worker process or a Dask worker): the scenario text with its FMUs
    replaced by the copies in the task's ``fmu_root`` (local) or this process's copies of the
    ``bundle`` (Dask), the overrides, then the metrics. Never raises for a failing run: the
    outcome says ``failed`` (the master's RunFailed: divergence, FMU error) or ``error``
    (anything else) with the reason."""
    import tomllib

    from ..cosim.master import RunFailed, simulate
    from ..cosim.scenario import parse_scenario, with_overrides
    from .metrics import run_metrics

    payload = task.payload
    with _LOCK:
        started = time.perf_counter()
        outcome = RunOutcome(host=f"{os.uname().nodename}:{os.getpid()}")
        frame = None
        try:
            root = Path(payload["fmu_root"]) if payload.get("fmu_root") else _materialize(bundle)
            data = tomllib.loads(payload["scenario_text"])
            for instance, name in payload["fmu_files"].items():
                data["fmus"][instance]["fmu"] = str(root / name)
            scenario = parse_scenario(data, Path(payload["scenario_path"]), root)
            scenario = with_overrides(scenario, step=payload["step"], ordering=payload["ordering"],
                                      stop=payload["stop"], settings=payload["settings"], hold=payload.get("hold"))
            outcome.n_steps = scenario.n_steps
            try:
                frame = simulate(scenario)
            except RunFailed as failure:
                # a divergence is stability data (its time is the divergence time); another
                # failure (an FMU error, a rejected parameter) is only a failed run
                frame, outcome.status, outcome.reason = failure.partial, "failed", str(failure)
                outcome.failed_time = failure.time if failure.diverged else None
        except RobofmuError as error:
            outcome.status, outcome.reason = "failed", str(error)
        except Exception as error:  # a bug or an environment problem: a row, not the end of the sweep
            outcome.status = "error"
            outcome.reason = f"{type(error).__name__}: {error} | " + " ".join(
                traceback.format_exc().strip().splitlines()[-3:])
        outcome.reason = " ".join(outcome.reason.split())
        if frame is not None and len(frame):
            outcome.metrics = run_metrics(frame, outcome.failed_time, payload.get("options"))
            if payload.get("write_to"):     # local pool: the worker writes its own CSV, in parallel
                from ..cosim.results import failed_path, write_result

                target = Path(payload["write_to"])
                outcome.written = str(write_result(frame, target if outcome.status == "ok" else failed_path(target)))
            else:
                outcome.frame = frame
        elif outcome.status != "ok":
            outcome.metrics = {"diverged": outcome.status == "failed" and outcome.failed_time is not None,
                               "divergence_time": outcome.failed_time if outcome.failed_time is not None else math.nan}
        outcome.wall_time = time.perf_counter() - started
        return outcome


# --------------------------------------------------------------------- parent
def write_metrics(rows: list[dict], path: Path, inputs=()) -> None:
    """metrics.csv, atomically, identification and status columns first, without the machine's
    columns; those go to runs/timings.csv next to the runs."""
    import pandas as pd

    frame = pd.DataFrame(rows).drop(columns=list(MACHINE_COLUMNS), errors="ignore")
    first = [c for c in ("scenario", "observer", "kind", "pole", "integrator", "ordering", "hold", "step",
                         "step_requested", "stop", "settings", "status", "reason", "diverged",
                         "divergence_time") if c in frame.columns]
    frame = frame[first + [c for c in frame.columns if c not in first and c not in MACHINE_COLUMNS]]
    write_text(path, frame.to_csv(index=False, float_format="%.10g"), inputs=inputs)
    timings = pd.DataFrame(rows, columns=["key", "scenario", "ordering", "step", *MACHINE_COLUMNS])
    write_text(path.parent / RUNS_DIR / TIMINGS_FILE, timings.to_csv(index=False, float_format="%.6g"),
               inputs=inputs)


def read_metrics(out_dir):
    import pandas as pd

    path = Path(out_dir) / METRICS_FILE
    if not path.is_file():
        raise RobofmuError(f"{path}: no metrics.csv (run `robofmu sweep ... --out {out_dir}` first)")
    try:
        return pd.read_csv(path)
    except (ValueError, UnicodeDecodeError) as error:   # EmptyDataError, ParserError are ValueErrors
        raise RobofmuError(f"{path}: not a metrics table ({' '.join(str(error).split())})") from None


@dataclass
class SweepResult:
    rows: list[dict]
    executed: int
    reused: int
    failed: int              # runs executed now that did not end ok
    wall_time: float
    out: Path

    @property
    def table(self):
        import pandas as pd

        return pd.DataFrame(self.rows)

    def counts(self) -> dict[str, int]:
        """Every run of the sweep (executed or reused): converged, diverged (the stability data:
        failed by divergence, or the error grew), failed otherwise (an FMU error, a rejected
        parameter), error (a worker that crashed, a bug)."""
        counts = {"converged": 0, "diverged": 0, "failed": 0, "error": 0}
        for row in self.rows:
            if row["status"] == "error":
                counts["error"] += 1
            elif row.get("diverged"):
                counts["diverged"] += 1
            else:
                counts["converged" if row["status"] == "ok" else "failed"] += 1
        return counts

    def summary(self) -> str:
        """``264 runs: 225 converged, 39 diverged (...), 0 failed, 0 errors``."""
        c = self.counts()
        return (f"{len(self.rows)} runs: {c['converged']} converged, {c['diverged']} diverged (expected beyond "
                f"the stability boundary), {c['failed']} failed, {c['error']} errors "
                f"({self.executed} executed, {self.reused} reused, in {self.wall_time:.1f} s)")


class _Theory:
    """Per configuration: what the theory predicts for its observer, as far as the models offer
    it (the hold bias, the linear error dynamics, the sampled loop if the scenario has a
    set-point and every model its dynamics), and the loop's stability boundaries.

    The rates are those of each run: an instance step given in seconds is a different multiple
    of every swept base step (``controller.step = 4e-3``: x4 at H = 1 ms, x2 at H = 2 ms), so the
    sampled loop (its plan's ``every``) and its boundary are those of the scenario at the run's
    base step, one per rate pattern (:meth:`_loop_at`), never the scenario's own ratio."""

    def __init__(self, scenario):
        from .models import study_models, with_role

        self.scenario = scenario
        self.observer = None
        self._loops: dict[tuple, tuple] = {}     # rate pattern -> (scenario at it, loop, jacobians)
        self.boundaries: dict[tuple, float] = {}
        try:
            observer = with_role(scenario, "observer", study_models(scenario))
        except ValueError:
            return
        self.observer, self.observer_instance = observer.study, observer.instance

    def _loop_at(self, base: float):
        """The scenario at the first base step seen with ``base``'s rate pattern (its instances'
        multiples of ``base``, as the run had them; the plan depends on nothing else), its :class:`~robofmu.study.theory.SampledLoop` (None without one) and Jacobians."""
        from ..cosim.scenario import with_overrides
        from . import theory

        pattern = tuple(rates_at(self.scenario, base).items())
        if pattern not in self._loops:
            scenario = with_overrides(self.scenario, step=base)
            try:
                loop = theory.SampledLoop.from_scenario(scenario)
                self._loops[pattern] = (scenario, loop, loop.continuous_jacobians())
            except (ValueError, KeyError):
                self._loops[pattern] = (scenario, None, None)
        return self._loops[pattern]

    def columns(self, step: float, ordering: str, metrics: dict, n_steps: int | None,
                hold: str | None = None) -> dict:
        import numpy as np

        from . import metrics as m
        from . import theory

        nan = math.nan
        out = {"theory_bias": nan, "theory_floor": nan, "theory_rate": nan, "theory_fitted_rate": nan,
               "theory_rho": nan, "theory_boundary": nan, "theory_euler_limit": nan}
        observer = self.observer
        integrator = getattr(observer, "integrator", None)
        if observer is None or integrator not in theory.INTEGRATORS:
            return out
        base = step
        scenario, loop, jacobians = self._loop_at(base)      # the rates this run had (any base step of them)
        step = base * scenario.multiple(self.observer_instance)     # the observer's own step
        if hasattr(observer, "bias_coefficients"):
            signal = theory.measurement_hold(scenario, ordering, hold)
            beta_v, beta_a = observer.bias_coefficients(step, signal, integrator)
            out["theory_bias"] = beta_v
            out["theory_bias_accel"] = beta_a
            if all(isinstance(metrics.get(k), float) for k in ("vv_floor", "va_floor", "aa_floor")):
                out["theory_floor"] = theory.predicted_floor(observer, step, signal, integrator, metrics["vv_floor"],
                                                             metrics["va_floor"], metrics["aa_floor"])
        if hasattr(observer, "error_matrix"):
            A_obs = observer.error_matrix()
            out["theory_rate"] = theory.observer_rate(A_obs, step, integrator)
            if n_steps:
                with np.errstate(all="ignore"):
                    e = theory.observer_error_signal(A_obs, step, integrator, 1.0, int(n_steps))
                if np.all(np.isfinite(e)):
                    out["theory_fitted_rate"] = m.decay_rate(step * np.arange(len(e)), e)
        if integrator == "euler" and hasattr(observer, "design_poles"):
            out["theory_euler_limit"] = theory.euler_step_limit(observer.design_poles())
        if loop is not None:
            # multi-rate: the lifted map over the slowest step, scanned in the base step at the
            # run's ratios (theory.py, "Two rates")
            out["theory_rho"] = loop.spectral_radius(base, ordering, integrator, jacobians, hold)
            key = (tuple(scenario.multiples.items()), ordering, hold)
            if key not in self.boundaries:
                self.boundaries[key] = loop.stability_boundary(ordering, integrator, H_min=1e-4, H_max=1.0,
                                                               points=120, hold=hold)
            out["theory_boundary"] = self.boundaries[key]
            if self.scenario.multi_rate or scenario.multi_rate:
                out["theory_boundary_slowest"] = out["theory_boundary"] * max(scenario.multiples.values())
        return out


def rates_at(scenario, step: float) -> dict[str, int]:
    """Every instance's multiple of the base step ``step`` (a run of the sweep at that step)."""
    from ..cosim.scenario import step_multiple

    return {name: step_multiple(inst.step, step, f"{scenario.label}: fmus.{name}.step")
            for name, inst in scenario.instances.items()}


def rates_text(multiples: dict[str, int]) -> str:
    """``controller x10`` for the instances slower than the base step ("" for one rate)."""
    return ", ".join(f"{name} x{m}" for name, m in multiples.items() if m > 1)


def given_rates_text(scenario) -> str:
    """The slower instances' steps as the configuration gives them, whatever the swept base step:
    ``controller x10`` ("10x"), ``controller 0.004 s`` (seconds: a different multiple of each
    swept step, which each row's ``rates`` gives)."""
    return ", ".join(f"{name} x{scenario.multiple(name)}" if isinstance(inst.step, str) else f"{name} {inst.step:g} s"
                     for name, inst in scenario.instances.items() if scenario.multiple(name) > 1)


def plan(scenarios, steps, orderings=None, settings=None, vary=None, stop=None, fmu_dir=None,
         options=None, holds=None, note=None):
    """Tasks of a sweep, the FMU bundle, and per configuration (scenario x varied values) its
    loaded scenario and observer description. ``holds``: None (each scenario's own) or hold
    names; ``note`` receives the one line about left-out combinations."""
    import itertools

    from ..cosim.scenario import load_scenario, with_overrides
    from .models import describe_observer

    settings = dict(settings or {})
    vary = dict(vary or {})
    bundle: dict[str, bytes] = {}
    tasks: list[Task] = []
    configs: list[dict] = []
    seen = set()
    left_out: set[str] = set()
    combos = list(itertools.product(*vary.values())) if vary else [()]
    from ..build import content_hash
    from ..cosim.scenario import read_scenario_text

    for path in scenarios:
        path = Path(path)
        base = load_scenario(path, fmu_dir)
        text = read_scenario_text(path)
        fmu_files, contents = {}, {}
        for name, inst in base.instances.items():
            data = inst.fmu.path.read_bytes()
            digest = hashlib.sha256(data).hexdigest()[:16]
            ref = f"{digest}/{inst.fmu.path.name}"
            bundle.setdefault(ref, data)
            fmu_files[name] = ref
            contents[name] = content_hash(inst.fmu.path)
        run_stop = base.stop if stop is None else float(stop)
        span = run_stop - base.start
        for combo in combos:
            varied = dict(zip(vary, combo))
            overrides = {**settings, **varied}
            scenario = with_overrides(base, stop=run_stop, settings=overrides)
            info = describe_observer(scenario).row()
            if scenario.multi_rate:     # a configuration of its own in the report
                info["observer"] = f"{info['observer']} [{given_rates_text(scenario)}]"
            if any(inst.step is not None for inst in scenario.instances.values()):
                info["rates"] = rates_text(scenario.multiples)
            configs.append({"scenario": scenario, "info": info, "path": str(path), "varied": varied})
            config = len(configs) - 1
            for ordering, hold in itertools.product(orderings or [base.ordering], holds or [None]):
                if hold == "interpolate" and ordering == "jacobi":
                    left_out.add(path.stem)
                    continue
                for requested in steps:
                    step = rounded_step(requested, span)
                    with_overrides(scenario, step=step, ordering=ordering, hold=hold)   # checks now
                    # a hold the scenario already has everywhere is the same run as none given
                    same = hold is None or all(scenario.hold_of(c) == hold for c in scenario.connections)
                    key = run_key(text, overrides, run_stop, step, ordering, contents, None if same else hold)
                    if key in seen:
                        continue
                    seen.add(key)
                    payload = {"scenario_text": text, "scenario_path": str(path), "fmu_files": fmu_files,
                               "settings": overrides, "step": step, "ordering": ordering, "stop": run_stop,
                               "options": options or {}, "hold": hold}
                    tasks.append(Task(key, str(path), path.stem, step, requested, ordering, run_stop,
                                      overrides, varied, config, payload, hold))
    if left_out and note:
        note(f"robofmu sweep: note: hold interpolate under jacobi is extrapolation (no source has stepped "
             f"when its target steps): left out for {', '.join(sorted(left_out))}")
    return tasks, bundle, configs


def start_warnings(configs: list[dict]) -> list[str]:
    """What the models say about the runs' initial points (:func:`robofmu.study.theory.start_warnings`),
    once per scenario and warning, not once per run: the step, ordering and hold do not change
    the initial point; the varied values may, and are named when a warning holds for some of a
    scenario's configurations only."""
    from .theory import start_warnings as models_say

    said: dict[str, dict[str, list[str]]] = {}
    configurations: dict[str, int] = {}
    for config in configs:
        stem = Path(config["path"]).stem
        configurations[stem] = configurations.get(stem, 0) + 1
        for text in models_say(config["scenario"]):
            said.setdefault(stem, {}).setdefault(text, []).append(_settings_text(config["varied"]))
    return [f"{stem}{'' if len(where) == configurations[stem] else ' (' + '; '.join(where) + ')'} {text}"
            for stem, texts in said.items() for text, where in texts.items()]


def _settings_text(settings: dict) -> str:
    return " ".join(f"{k}={json.dumps(v) if not isinstance(v, str) else v}" for k, v in sorted(settings.items()))


def sweep(scenarios, steps, orderings=None, settings=None, vary=None, stop=None, out="sweep",
          workers: int | None = None, scheduler=None, fmu_dir=None, progress: bool = False,
          options: dict | None = None, log=None, on_run=None, holds=None) -> SweepResult:
    """Run (or resume) a sweep; see the module docstring. ``scheduler`` is a Dask address or a
    ``distributed.Client``; ``log`` receives one line per run that failed other than by
    diverging, and the notes (default: stderr); ``on_run(row)`` is called after each run's row is
    written; ``holds``: hold names (default: each scenario's own)."""
    started = time.perf_counter()
    out = check_folder(out, "--out")
    runs_dir = check_folder(out / RUNS_DIR)
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise RobofmuError(f"--workers {workers}: expected a whole number >= 1")
    if scheduler is not None:
        check_scheduler(scheduler)
    emit = log or (lambda line: print(line, file=sys.stderr))
    tasks, bundle, configs = plan(scenarios, steps, orderings, settings, vary, stop, fmu_dir, options, holds, emit)
    for warning in start_warnings(configs):          # e.g. outside Theorem 6.3's region (41)
        emit(f"robofmu sweep: warning: {warning}")
    inputs = sorted({p for c in configs for p in c["scenario"].input_files})
    for name in (METRICS_FILE, f"{RUNS_DIR}/{TIMINGS_FILE}"):
        check_output(out / name, inputs=inputs)
    runs_dir.mkdir(parents=True, exist_ok=True)
    theories: dict[int, _Theory] = {}

    def theory_for(config: int) -> _Theory:
        if config not in theories:
            theories[config] = _Theory(configs[config]["scenario"])
        return theories[config]

    rows: dict[str, dict] = {}
    todo: list[Task] = []
    for task in tasks:
        row_path = runs_dir / f"{task.key}.json"
        if row_path.is_file():
            try:
                row = json.loads(row_path.read_text())
            except (OSError, ValueError):
                row = None
            if row and row.get("status") in FINISHED:
                rows[task.key] = row
                continue
        todo.append(task)
    reused = len(rows)
    metrics_path = out / METRICS_FILE
    ordered = lambda: [rows[t.key] for t in tasks if t.key in rows]  # noqa: E731
    write_metrics(ordered(), metrics_path, inputs) if rows else None

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), initial=reused, unit="run", desc="sweep", dynamic_ncols=True)
        emit_line = emit if log else bar.write
    else:
        emit_line = emit

    executed = failed = 0
    with lifetime.scratch_dir("sweep_fmus") as fmu_root:
        if todo and not scheduler:
            # a local pool shares this file system: the workers read the FMUs from one folder of
            # ours and write their result CSVs themselves, in parallel
            for name, data in bundle.items():
                (fmu_root / name).parent.mkdir(parents=True, exist_ok=True)
                (fmu_root / name).write_bytes(data)
            for task in todo:
                task.payload["fmu_root"] = str(fmu_root)
                task.payload["write_to"] = str((runs_dir / task.csv_name).resolve())
        try:
            for task, outcome in map_unordered(execute, todo, workers=workers, scheduler=scheduler,
                                               crashed=_crashed, shared=bundle if scheduler else None):
                executed += 1
                rows[task.key] = _finish(task, outcome, configs, theory_for, runs_dir)
                write_metrics(ordered(), metrics_path, inputs)
                row = rows[task.key]
                if row["status"] != "ok":
                    failed += 1
                    if row["status"] == "error" or not row["diverged"]:   # divergences go to the summary
                        emit_line(f"robofmu sweep: {task.stem} {task.ordering} {task.hold or ''} H={task.step:.4g} "
                                  f"{_settings_text(task.varied)}: {row['status']}: {row['reason']}".replace("  ", " "))
                if bar is not None:
                    bar.update(1)
                if on_run is not None:
                    on_run(row)
        finally:
            if bar is not None:
                bar.close()
    write_metrics(ordered(), metrics_path, inputs)
    return SweepResult(ordered(), executed, reused, failed, time.perf_counter() - started, out)


def _finish(task: Task, outcome: RunOutcome, configs, theory_for, runs_dir: Path) -> dict:
    """Write the run's CSV (if the worker did not) and its row (atomically); return the row."""
    from ..cosim.results import failed_path, write_result

    info = configs[task.config]["info"]
    csv_path = runs_dir / task.csv_name
    run_csv = f"{RUNS_DIR}/{Path(outcome.written).name}" if outcome.written else ""
    if outcome.frame is not None and len(outcome.frame):
        target = csv_path if outcome.status == "ok" else failed_path(csv_path)
        write_result(outcome.frame, target)
        run_csv = f"{RUNS_DIR}/{target.name}"
    row = {"scenario": task.stem, **info, "ordering": task.ordering,
           "hold": task.hold or hold_label(configs[task.config]["scenario"]), "step": task.step,
           "step_requested": task.step_requested, "stop": task.stop,
           "settings": _settings_text(task.settings), "status": outcome.status, "reason": outcome.reason}
    multiples = rates_at(configs[task.config]["scenario"], task.step)
    if max(multiples.values()) > 1 or "rates" in info:
        row.update(rates=rates_text(multiples), slowest_step=task.step * max(multiples.values()))
    for k, v in task.varied.items():
        row[k] = v if isinstance(v, (str, int, float)) else json.dumps(v)
    metrics = dict(outcome.metrics)
    row["diverged"] = bool(metrics.pop("diverged", outcome.status != "ok"))
    row["divergence_time"] = metrics.pop("divergence_time", math.nan)
    row.update(metrics)
    if outcome.status != "error":
        try:
            row.update(theory_for(task.config).columns(task.step, task.ordering, metrics, outcome.n_steps,
                                                       task.hold))
        except Exception as error:  # the theory must never cost a finished run
            row["theory_error"] = f"{type(error).__name__}: {error}"
    row.update({"n_steps": outcome.n_steps, "wall_time": outcome.wall_time, "host": outcome.host,
                "run_csv": run_csv, "key": task.key, "scenario_path": task.scenario_path})
    row = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in row.items()}
    write_text(runs_dir / f"{task.key}.json", json.dumps(row, default=_json_default))
    return row


def _json_default(value):
    try:
        return value.item()     # numpy scalars
    except AttributeError:
        return str(value)

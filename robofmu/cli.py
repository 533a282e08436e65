"""robofmu: co-simulate robot plant, observer and controller FMUs (FMI 2.0 co-simulation).

Every command that runs a scenario takes it by name (see `robofmu scenarios`) or as a path to
a TOML file, and finds an FMU named in it by one rule: in your folder --fmus DIR if given
(robofmu never writes there), else among robofmu's own models, built when a scenario uses them
into robofmu's folder: ./fmus if that folder exists, else the user cache
$XDG_CACHE_HOME/robofmu/fmus (~/.cache/robofmu/fmus).

Exit status: 0 done; 1 `compare` found a difference; 2 bad input (one line on stderr naming the
file, field or variable) or a failed run; 128 + N when ended by signal N (130 Ctrl-C, 143 SIGTERM).
Outputs are written whole or not at all, and only over a regular file (or a link to one) that
is not one of the command's inputs. `robofmu COMMAND --help` describes each command.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from robomodels.holds import HOLDS

from . import __version__, api
from .errors import RobofmuError

FMUS_HELP = ("your FMU folder (default: none): FMU names are looked up there first, and robofmu never writes into it "
             "(robofmu's own FMUs are built when used into ./fmus if that folder exists, else the user cache "
             "$XDG_CACHE_HOME/robofmu/fmus: the FMU folder rule, see robofmu -h)")
SCENARIO_HELP = "a shipped scenario's name (see robofmu scenarios) or a scenario TOML file"
SET_HELP = ("set a parameter, or give an unconnected input a constant value, e.g. --set observer.N=[-60,-60] "
            "or --set observer.integrator=euler (repeatable; a connected input cannot be set; default: none)")
SET_STEP_HELP = ("an instance's own communication step (multi-rate), e.g. --set-step controller=1e-3 (seconds, a "
                 "whole multiple of the base step --step) or --set-step controller=10x (10 base steps); "
                 "repeatable; default: the scenario's [fmus.<name>] step, else the base step")
SIGNALS_HELP = "comma-separated signals, e.g. 'plant.q[1],observer.dq_hat[1]' (repeatable)"


def _settings(items: list[str]) -> dict:
    from .cosim.scenario import parse_setting

    return dict(parse_setting(s) for s in items)


def _steps(items: list[str]) -> dict:
    from .cosim.scenario import parse_step_setting

    return dict(parse_step_setting(s) for s in items)


def _signals(groups: list[str] | None) -> list[str] | None:
    if not groups:
        return None
    signals = [s.strip() for group in groups for s in group.split(",") if s.strip()]
    if not signals:
        raise RobofmuError("--signals: expected a comma-separated list of signals")
    return signals


def _build(args) -> int:
    built: list[Path] = []

    def done(path: Path) -> None:
        built.append(path)
        print(path, flush=True)

    args.interrupted = lambda: (f"interrupted after building {len(built)} FMU{'s' if len(built) != 1 else ''}"
                                f"{' (listed above)' if built else ''}; the others are as they were")
    api.build(args.fmus, shim=not args.no_shim, on_built=done)
    return 0


def _scenarios(args) -> int:
    for name, description in api.scenarios():
        print(f"{name:20s} {description}")
    return 0


def _models(args) -> int:
    for name, description in api.models(args.fmus):
        print(f"{name:22s} {description}")
    return 0


def _info(args) -> int:
    from .cosim.fmi_types import start_text

    info = api.model_info(args.model, args.fmus)
    md = info.model_description
    print(f"{info.path.stem}: {' '.join((md.description or '').split())}")
    print(f"  {info.path}")
    groups: dict[str, list] = {}
    for variable in md.modelVariables:
        base, _, index = variable.name.partition("[")
        key = (variable.causality, base)
        groups.setdefault(key, []).append(variable)
    feedthrough = info.output_dependencies
    for causality, title in (("parameter", "parameters (set with --set or in the scenario)"),
                             ("input", "inputs (connect them, or set a constant value)"),
                             ("output", "outputs (direct feedthrough from the inputs in brackets)")):
        rows = [(base, variables) for (c, base), variables in groups.items() if c == causality]
        if not rows:
            continue
        print(f"{title}:")
        for base, variables in rows:
            v = variables[0]
            name = base if len(variables) == 1 and v.name == base else f"{base}[1..{len(variables)}]"
            unit = v.unit or (v.declaredType.unit if v.declaredType else None) or \
                ("1" if v.type == "Real" else v.type.lower())
            if causality == "output":
                depends = sorted({d.split("[")[0] for x in variables for d in feedthrough.get(x.name, ())})
                value = f"({', '.join(depends)})" if depends else "(none)"
            else:
                starts = [x.start for x in variables]
                value = ", ".join(f"{float(x.start):g}" if v.type == "Real" else repr(x.start) if v.type == "String"
                                  else start_text(x) for x in variables) if None not in starts else "-"
            description = (v.description or "").replace(" (joint/link 1)", "")
            print(f"  {name:16s} {unit:10s} {value:18s} {description}")
    return 0


def _run(args) -> int:
    import time

    from .cosim.atomic import STDOUT, check_output
    from .cosim.results import partial_path, remove_partials, write_result

    scenario = api.load_scenario(args.scenario, args.fmus, step=args.step, ordering=args.ordering, stop=args.stop,
                                 settings=_settings(args.set), every=args.every, hold=args.hold,
                                 steps=_steps(args.set_step))
    if args.out is not None:
        out = args.out
        if not out.strip():
            raise RobofmuError("--out '': expected a file name, or - for standard output")
    else:
        out = api.default_result_path(args.scenario, args.step, args.ordering, args.stop, args.set, args.every,
                                      args.engine, args.hold, args.set_step)
    inputs = scenario.input_files
    to_stdout = str(out) == STDOUT          # then no partial result files either
    if not to_stdout:
        check_output(out, "--out", inputs)
        for kind in ("FAILED", "INTERRUPTED") if args.keep_partial else ("FAILED",):
            check_output(partial_path(out, kind), inputs=inputs)
    report = sys.stderr if to_stdout else sys.stdout
    for warning in api.start_warnings(scenario):     # e.g. outside Theorem 6.3's region (41)
        print(f"robofmu run: warning: {warning}", file=sys.stderr)
    started = time.perf_counter()
    try:
        frame = api.run(scenario, loop=args.loop, engine=args.engine, profile=args.profile,
                        progress=sys.stderr.isatty())
    except api.InvalidParameter as failure:
        raise RobofmuError(f"{scenario.label}: {failure}") from None
    except api.RunFailed as failure:
        # the design conditions the FMUs logged at initialisation often say why a run diverged
        for warning in failure.warnings:
            print(f"robofmu: warning: {warning}", file=sys.stderr)
        message = f"{scenario.label}: run failed: {failure}"
        if failure.partial is not None and len(failure.partial) and not to_stdout:
            target = partial_path(out, "FAILED")
            until = f"until t = {failure.partial['time'].iloc[-1]:.6g} s"
            try:
                write_result(failure.partial, target, inputs)
                message += f" (partial result {until} in {target})"
            except (OSError, RobofmuError) as error:
                message += f" (the partial result {until} could not be written to {target}: {error})"
        raise RobofmuError(message) from None
    except api.RunInterrupted as interrupt:
        written = "no result written"
        if args.keep_partial and interrupt.partial is not None and len(interrupt.partial) and not to_stdout:
            target = write_result(interrupt.partial, partial_path(out, "INTERRUPTED"), inputs)
            written = f"what was computed until t = {interrupt.partial['time'].iloc[-1]:.6g} s is in {target}"
        note = f"{interrupt}; {written}"
        args.interrupted = lambda: note
        raise
    elapsed = time.perf_counter() - started
    for warning in frame.attrs.get("warnings", []):
        print(f"robofmu: warning: {warning}", file=sys.stderr)
    stopped = frame.attrs.get("stopped")
    if stopped:
        print(f"robofmu: note: {stopped[0]} asked to stop at t = {stopped[1]:.6g} s (fmi2Discard with "
              "fmi2Terminated); the run ends there", file=sys.stderr)
    write_result(frame, out, inputs)
    removed = remove_partials(out)
    ordering = "libcosim, jacobi" if args.engine == "libcosim" else scenario.ordering
    from .cosim.coupling import held

    holds = sorted({held(scenario, c) for c in scenario.connections})   # Real inputs only
    if args.engine != "libcosim" and holds not in ([], ["zero-order"]):
        ordering += ", hold " + "/".join(holds)
    if args.engine == "libcosim":
        from .engines.ssp import export_scenario

        scenario = export_scenario(scenario)   # the step libcosim ran at
    if scenario.multi_rate:
        ordering += "; " + ", ".join(f"{name} every {m} steps ({m * scenario.step:g} s)"
                                     for name, m in scenario.multiples.items() if m > 1)
    where = "standard output" if to_stdout else out
    steps = round((frame["time"].iloc[-1] - scenario.start) / scenario.step) if stopped else scenario.n_steps
    print(f"{scenario.label}: {steps} steps of {scenario.step:g} s ({ordering}) "
          f"to t = {frame['time'].iloc[-1] if stopped else scenario.stop:g} s in {elapsed:.2f} s -> {where} "
          f"({len(frame)} rows, {len(frame.columns) - 1} signals)"
          + (f"; removed the older {', '.join(p.name for p in removed)}" if removed else ""), file=report)
    if args.profile:
        print(f"where a step's time goes ({frame.attrs['loop']} loop; FMI calls with the model inside them, "
              "the master's own time between them, and the whole loop timed from outside):", file=report)
        for row in frame.attrs["profile"]:
            print(f"  {row['part']:16s} {row['us_per_step']:9.1f} us/step  {100 * row['share']:5.1f} %", file=report)
    return 0


def _compare(args) -> int:
    import pandas as pd

    comparison = api.compare(args.result, args.reference, _signals(args.signals), rtol=args.rtol, atol=args.atol,
                             allow_partial=args.allow_partial)
    table = comparison.table.copy()
    if not table["problem"].any():
        table = table.drop(columns="problem")
    with pd.option_context("display.float_format", "{:.3e}".format, "display.width", 140,
                           "display.max_rows", None):
        print(table.to_string(na_rep="-"))
    tolerance = f"(atol = {args.atol:g}, rtol = {args.rtol:g})"
    (r0, r1), (c0, c1) = comparison.reference_range, comparison.compared_range
    n, failing = len(comparison.table), comparison.failing
    if failing:
        print(f"NOT within tolerance {tolerance}: {len(failing)} of {n} signals fail: {', '.join(failing)}")
    if not comparison.complete:
        coverage = (f"the result covers t = {c0:g} to {c1:g} s of the reference's {r0:g} to {r1:g} s")
        if comparison.allow_partial:
            print(f"compared over t = {c0:g} to {c1:g} s only (--allow-partial): {coverage}")
        else:
            print(f"NOT within tolerance: {coverage} (--allow-partial compares the part it covers)")
    if comparison.within:
        print(f"within tolerance {tolerance} for all {n} signals over t = {c0:g} to {c1:g} s")
    return 0 if comparison.within else 1


def _export_ssp(args) -> int:
    from .engines.ssp import check_ssp_output, export_scenario

    scenario = api.load_scenario(args.scenario, args.fmus, step=args.step, stop=args.stop, settings=_settings(args.set),
                                 steps=_steps(args.set_step))
    check_ssp_output(scenario, args.out)
    path = api.export_ssp(scenario, args.out)
    print(f"{scenario.label}: {len(scenario.instances)} components, {len(scenario.connections)} "
          f"connections, step {export_scenario(scenario).step:g} s -> {path}")
    return 0


def _plot(args) -> int:
    from .cosim.plotting import figure_format, overlay
    from .cosim.results import read_result

    signals = _signals(args.signals)
    figure_format(args.out, "--out", args.results)
    runs = {path: read_result(path) for path in args.results}
    print(overlay(runs, signals, Path(args.out), inputs=args.results))
    return 0


def _figures(args) -> int:
    from .cosim.atomic import check_folder, check_output
    from .progress import Progress
    from .study.figures import KHELFI_FIGURES, RUNS, khelfi_figures
    from .study.figures_vdc import FIGURES as VDC_FIGURES, SCENARIOS as VDC_RUNS, vdc_figures

    out = check_folder(args.out, "--out")
    names = [f"khelfi_fig{f[0]}.png" for f in KHELFI_FIGURES] + VDC_FIGURES
    for name in names:
        check_output(out / name)
    fmu_dir = api.ensure_fmus(args.fmus)
    with Progress("figures", len(RUNS) + len(VDC_RUNS) + len(names)) as progress:
        paths = khelfi_figures(out, fmu_dir, progress=progress.advance)
        paths += vdc_figures(out, fmu_dir, progress=progress.advance)
    for path in paths:
        print(path)
    return 0


def _bench(args) -> int:
    from .progress import Progress
    from .study.bench import STAGES, bench

    with Progress("bench", STAGES, unit="measurement") as progress:
        lines = []
        bench(args.fmus, args.stop, args.vdc_stop, out=lines.append, progress=progress.advance)
    print("\n".join(lines))
    return 0


def _choices(text: str | None, option: str, allowed) -> list[str] | None:
    """A comma-separated list of values of ``allowed`` (None when the option is not given)."""
    if not text:
        return None
    values = [v.strip() for v in text.split(",") if v.strip()]
    for v in values:
        if v not in allowed:
            raise RobofmuError(f"{option} {v!r}: expected one of {', '.join(allowed)}")
    return values


def _sweep(args) -> int:
    from .cosim.scenario import ORDERINGS
    from .study.sweep import METRICS_FILE, parse_steps, parse_vary

    steps = parse_steps(args.steps)
    orderings = _choices(args.ordering, "--ordering", ORDERINGS)
    holds = _choices(args.hold, "--hold", HOLDS)
    vary = dict(parse_vary(v) for v in args.vary)
    metrics = Path(args.out) / METRICS_FILE
    args.interrupted = lambda: (f"interrupted; the finished runs are kept in {metrics} (and runs/); run the same "
                                "command again to resume")
    result = api.sweep(args.scenarios, steps, orderings, _settings(args.set), vary, args.stop, Path(args.out),
                       workers=args.workers, scheduler=args.scheduler, fmu_dir=args.fmus,
                       progress=sys.stderr.isatty(), holds=holds)
    print(f"{result.summary()} -> {result.out / METRICS_FILE}")
    return 0


def _report(args) -> int:
    from .study.report import write_report

    for path in write_report(Path(args.directory), Path(args.out) if args.out else None):
        print(path)
    return 0


COMMANDS = {
    "build": ("build the FMUs", "Build every FMU from the shipped plant/, observer/ and controller/ sources "
              "into the FMU folder, one after the other (each moved into place when it is complete)."),
    "scenarios": ("the shipped scenarios", "List the shipped scenarios, with the first line of each description."),
    "models": ("the FMUs in the FMU folder", "List the FMUs in the FMU folder (built first when missing), with "
               "their descriptions; `robofmu info MODEL` shows one in full."),
    "info": ("one FMU's parameters, inputs and outputs", "Show an FMU's parameters (with their defaults), inputs "
             "and outputs, each with its unit and description: the names --set and scenario files use."),
    "run": ("co-simulate a scenario and write its result CSV", "Co-simulate a scenario and write the recorded "
            "variables as a result CSV (fmpy's format). A failed run writes what it computed to "
            "<out>.FAILED.csv and exits 2; an interrupted one writes nothing (see --keep-partial)."),
    "export-ssp": ("write a scenario as an SSP 1.0 archive", "Write a scenario (FMUs, connections, parameters, "
                   "the step) as an SSP 1.0 archive for other FMI tools (libcosim, fmpy.ssp, ...)."),
    "compare": ("compare a result CSV with a reference", "Compare a result CSV with a reference CSV signal by "
                "signal (robofmu's, fmpy's and libcosim's CSVs alike): the result is interpolated onto the "
                "reference's time grid, and a point is within tolerance when |result - reference| <= atol + rtol "
                "|reference|. Every signal of the reference (or of --signals) must be in the result, and the "
                "result must cover the reference's time range. Exit status: 0 within tolerance, 1 not, 2 bad input."),
    "plot": ("overlay signals of result CSVs in a figure", "Overlay signals of one or more result CSVs, one axis "
             "per signal; the format follows the extension of --out (.png, .pdf, .svg, ...)."),
    "figures": ("the papers' figures", "Draw the figures of Khelfi et al. (1996), Figs 1-8, and Humaloja et al., "
                "Figs 2-4, from runs of the shipped scenarios (progress on stderr)."),
    "bench": ("benchmark the master", "Wall time of the master on khelfi_p2p_roo against the cost floor of "
              "pythonfmu + fmpy (three trivial FMUs), the monolithic reference and libcosim, and the CPU time "
              "per step under each hold against the zero-order hold (issue 11's target: at most 1.10); "
              "prints ratios."),
    "sweep": ("communication-step sweep (parallel, resumable)", "Run every scenario at each communication step "
              "H, in each ordering and for each combination of --vary values, in parallel (a local process pool, "
              "or a Dask cluster with --scheduler), and write one row of metrics per run to OUT/metrics.csv and "
              "each run's result to OUT/runs/. Re-running the same command reuses the finished runs (a run is "
              "identified by the scenario, its FMUs' contents, the overrides, the step and the ordering). "
              "Divergences are counted in the closing summary; other failures get one line each."),
    "report": ("figures and a Markdown report of a sweep", "Write report.md, summary.csv and figures/ for the "
               "metrics.csv of a sweep: stability boundaries, error floors and convergence rates, measured "
               "against the theory."),
}


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="robofmu", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"robofmu {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name: str, handler):
        summary, description = COMMANDS[name]
        sub = commands.add_parser(name, help=summary, description=description)
        sub.set_defaults(handler=handler)
        return sub

    build = command("build", _build)
    build.add_argument("--out", "--fmus", dest="fmus", metavar="DIR",
                       help="folder to build into (default: robofmu's folder, ./fmus if it exists, else the user "
                            "cache: the FMU folder rule, see robofmu --help); a file there that robofmu did not "
                            "build is never replaced")
    build.add_argument("--no-shim", action="store_true",
                       help="keep pythonfmu's binary as is (a Python exception is then fmi2Fatal, not fmi2Error)")

    command("scenarios", _scenarios)

    models = command("models", _models)
    models.add_argument("--fmus", metavar="DIR", help=FMUS_HELP)

    info = command("info", _info)
    info.add_argument("model", metavar="MODEL", help="an FMU's name in the FMU folder (see robofmu models) or a .fmu file")
    info.add_argument("--fmus", metavar="DIR", help=FMUS_HELP)

    run = command("run", _run)
    run.add_argument("scenario", metavar="SCENARIO", help=SCENARIO_HELP)
    run.add_argument("--step", type=float, metavar="H", help="communication step H in s (default: the scenario's)")
    run.add_argument("--ordering", choices=["jacobi", "gauss-seidel"],
                     help="coupling: jacobi (all FMUs step from the outputs at t_k) or gauss-seidel (one after "
                          "another, each with its predecessors' new outputs) (default: the scenario's)")
    run.add_argument("--hold", choices=HOLDS,
                     help="how every input follows its source over a communication step: input derivatives "
                          "by extrapolation from the source's samples, by interpolation to its new sample "
                          "(gauss-seidel), or from its own output derivatives; replaces the scenario's holds "
                          "(default: the scenario's, else zero-order)")
    run.add_argument("--stop", type=float, metavar="T", help="stop time in s (default: the scenario's)")
    run.add_argument("--set", action="append", default=[], metavar="INSTANCE.NAME=VALUE", help=SET_HELP)
    run.add_argument("--set-step", action="append", default=[], metavar="INSTANCE=STEP", help=SET_STEP_HELP)
    run.add_argument("--every", type=int, metavar="M",
                     help="record every M-th communication point, and the last (default: the scenario's, else 1)")
    run.add_argument("--out", metavar="FILE",
                     help="result CSV, or - for standard output (the summary then goes to stderr, and no partial "
                          "results are written) (default: results/<scenario>.csv, the name extended "
                          "by what --ordering, --hold, --step, --stop, --every, --set and --engine change, e.g. "
                          "results/khelfi_p2p_roo-jacobi-H0.002.csv, so that different runs never overwrite each "
                          "other; an older <out>.FAILED.csv is removed when the run succeeds)")
    run.add_argument("--keep-partial", action="store_true",
                     help="when interrupted, write what was computed to <out>.INTERRUPTED.csv (default: write nothing)")
    run.add_argument("--fmus", metavar="DIR", help=FMUS_HELP)
    run.add_argument("--profile", action="store_true",
                     help="report the share of a step spent in each FMU and in the master")
    run.add_argument("--loop", choices=["c", "python"],
                     help="executor of the call plan: c (default; python with a note when there is no C "
                          "compiler) or python (the reference; slower, bit-identical results)")
    run.add_argument("--engine", choices=["robofmu", "libcosim"], default="robofmu",
                     help="co-simulate with robofmu's master (default) or with libcosim via an SSP export "
                          "(Jacobi, one exchange per step; needs robofmu[libcosim])")

    ssp = command("export-ssp", _export_ssp)
    ssp.add_argument("scenario", metavar="SCENARIO", help=SCENARIO_HELP)
    ssp.add_argument("--out", required=True, metavar="FILE.ssp", help="SSP archive to write (required)")
    ssp.add_argument("--step", type=float, metavar="H", help="communication step H in s (default: the scenario's)")
    ssp.add_argument("--stop", type=float, metavar="T", help="stop time in s (default: the scenario's)")
    ssp.add_argument("--set", action="append", default=[], metavar="INSTANCE.NAME=VALUE", help=SET_HELP)
    ssp.add_argument("--set-step", action="append", default=[], metavar="INSTANCE=STEP", help=SET_STEP_HELP)
    ssp.add_argument("--fmus", metavar="DIR", help=FMUS_HELP)

    cmp_ = command("compare", _compare)
    cmp_.add_argument("result", metavar="RESULT", help="the result CSV to check")
    cmp_.add_argument("reference", metavar="REFERENCE", help="the reference CSV (its signals and time grid are compared)")
    cmp_.add_argument("--signals", action="append", metavar="LIST",
                      help=SIGNALS_HELP + " (default: every signal of the reference)")
    cmp_.add_argument("--rtol", type=float, default=1e-6, help="relative tolerance (default: 1e-6)")
    cmp_.add_argument("--atol", type=float, default=1e-9, help="absolute tolerance (default: 1e-9)")
    cmp_.add_argument("--allow-partial", action="store_true",
                      help="compare over the part of the reference's time range the result covers, instead of "
                           "failing when it covers less (default: fail)")

    plot = command("plot", _plot)
    plot.add_argument("results", nargs="+", metavar="CSV", help="result CSVs (one line style each)")
    plot.add_argument("--signals", action="append", required=True, metavar="LIST", help=SIGNALS_HELP + " (required)")
    plot.add_argument("--out", required=True, metavar="FILE", help="figure to write: .png, .pdf, .svg, ... (required)")

    figures = command("figures", _figures)
    figures.add_argument("--out", default="figures", metavar="DIR", help="output folder (default: figures)")
    figures.add_argument("--fmus", metavar="DIR", help=FMUS_HELP)

    bench = command("bench", _bench)
    bench.add_argument("--fmus", metavar="DIR", help=FMUS_HELP)
    bench.add_argument("--stop", type=float, default=10.0, metavar="T",
                       help="simulated time of the scenario runs in s (default: 10)")
    bench.add_argument("--vdc-stop", type=float, default=None, metavar="T",
                       help="simulated time of the VDC chain runs in s (default: each scenario's, 20 s)")

    sweep = command("sweep", _sweep)
    sweep.add_argument("scenarios", nargs="+", metavar="SCENARIO", help=SCENARIO_HELP + " (one or more)")
    sweep.add_argument("--steps", required=True, metavar="STEPS",
                       help="FIRST:LAST:COUNT (COUNT log-spaced steps) or a comma-separated list of steps H in s, "
                            "each rounded so that it divides the run (required)")
    sweep.add_argument("--ordering", metavar="LIST",
                       help="comma-separated orderings, e.g. jacobi,gauss-seidel (default: each scenario's own)")
    sweep.add_argument("--hold", metavar="LIST",
                       help="comma-separated holds, e.g. zero-order,extrapolate,interpolate (default: each "
                            "scenario's own; interpolate is left out under jacobi)")
    sweep.add_argument("--set", action="append", default=[], metavar="INSTANCE.NAME=VALUE",
                       help="fixed parameter override, as for robofmu run (repeatable; default: none)")
    sweep.add_argument("--vary", action="append", default=[], metavar="INSTANCE.NAME=V1,V2,...",
                       help="sweep a parameter over values too, e.g. observer.integrator=rk4,euler (repeatable; "
                            "default: none)")
    sweep.add_argument("--stop", type=float, metavar="T", help="stop time in s (default: each scenario's)")
    sweep.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: the number of cores)")
    sweep.add_argument("--scheduler", metavar="ADDRESS",
                       help="run on a Dask distributed cluster, e.g. tcp://host:8786 (needs robofmu[dask]; "
                            "default: a local process pool)")
    sweep.add_argument("--fmus", metavar="DIR", help=FMUS_HELP)
    sweep.add_argument("--out", required=True, metavar="DIR",
                       help="output folder: metrics.csv, runs/ (each run's CSV and row, runs/timings.csv) (required)")

    report = command("report", _report)
    report.add_argument("directory", metavar="DIR", help="the sweep's --out folder (with its metrics.csv)")
    report.add_argument("--out", metavar="DIR",
                        help="where to write report.md, summary.csv and figures/ (default: the sweep's folder)")
    return parser


def main(argv: list[str] | None = None) -> int:
    from .cosim import lifetime

    args = make_parser().parse_args(argv)
    args.interrupted = lambda: "interrupted; nothing half-written (every output is written whole or not at all)"
    previous = lifetime.install()
    try:
        lifetime.reap()
        return args.handler(args)
    except RobofmuError as error:
        print(f"robofmu: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:  # an unwritable output, a full disk: the system's own one-line reason
        print(f"robofmu: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as interrupt:
        try:
            note = args.interrupted()
        except Exception:           # the note must never cost the exit status
            note = "interrupted"
        print(f"robofmu {args.command}: {note}", file=sys.stderr)
        return lifetime.exit_status(interrupt)
    except Exception as error:  # a bug: one line (ROBOFMU_TRACEBACK=1 shows the traceback)
        if os.environ.get("ROBOFMU_TRACEBACK"):
            raise
        print(f"robofmu: internal error: {type(error).__name__}: {' '.join(str(error).split())} (a bug: please "
              "report it with the command; ROBOFMU_TRACEBACK=1 shows where it happened)", file=sys.stderr)
        return 70
    finally:
        lifetime.restore(previous)


if __name__ == "__main__":
    sys.exit(main())

"""robofmu: co-simulate robot plant, observer and controller FMUs.

Every command takes a scenario by name (robofmu scenarios lists the shipped ones) or as a path
to a TOML file, and finds its FMUs by one rule: --fmus DIR if given, else ./fmus if that folder
exists, else the user cache $XDG_CACHE_HOME/robofmu/fmus (~/.cache/robofmu/fmus); FMUs are
built there when missing or out of date. Bad input is one line and exit status 2.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import __version__, api
from .errors import RobofmuError

FMUS_HELP = ("folder of the FMUs (default: ./fmus if that folder exists, else the user cache "
             "$XDG_CACHE_HOME/robofmu/fmus); built or rebuilt there when missing or out of date")
SCENARIO_HELP = "a shipped scenario's name (see robofmu scenarios) or a scenario TOML file"


def _settings(items: list[str]) -> dict:
    from .cosim.scenario import parse_setting

    return dict(parse_setting(s) for s in items)


def _build(args) -> int:
    for fmu in api.build(args.fmus, shim=not args.no_shim):
        print(fmu)
    return 0


def _scenarios(args) -> int:
    for name, description in api.scenarios():
        print(f"{name:20s} {description}")
    return 0


def _run(args) -> int:
    import time

    from .cosim.results import failed_path, write_result

    scenario = api.load_scenario(args.scenario, args.fmus, step=args.step, ordering=args.ordering, stop=args.stop,
                                 settings=_settings(args.set), every=args.every)
    out = Path(args.out) if args.out else Path("results") / f"{api.scenario_path(args.scenario).stem}.csv"
    started = time.perf_counter()
    try:
        frame = api.run(scenario, loop=args.loop, engine=args.engine, profile=args.profile,
                        progress=sys.stderr.isatty())
    except api.RunFailed as failure:
        if failure.partial is not None and len(failure.partial):
            partial = write_result(failure.partial, failed_path(out))
            raise RobofmuError(f"{scenario.label}: run failed: {failure} "
                               f"(partial result until t = {failure.partial['time'].iloc[-1]:.6g} s "
                               f"in {partial})") from None
        raise RobofmuError(f"{scenario.label}: run failed: {failure}") from None
    elapsed = time.perf_counter() - started
    for warning in frame.attrs.get("warnings", []):
        print(f"robofmu: warning: {warning}", file=sys.stderr)
    write_result(frame, out)
    ordering = "libcosim, jacobi" if args.engine == "libcosim" else scenario.ordering
    if args.engine == "libcosim":
        from .engines.ssp import export_scenario

        scenario = export_scenario(scenario)   # the step libcosim ran at
    print(f"{scenario.label}: {scenario.n_steps} steps of {scenario.step:g} s ({ordering}) "
          f"to t = {scenario.stop:g} s in {elapsed:.2f} s -> {out} ({len(frame)} rows, "
          f"{len(frame.columns) - 1} signals)")
    if args.profile:
        print(f"where a step's time goes ({frame.attrs['loop']} loop; FMI calls with the model inside them, "
              "the master's own time between them, and the whole loop timed from outside):")
        for row in frame.attrs["profile"]:
            print(f"  {row['part']:16s} {row['us_per_step']:9.1f} us/step  {100 * row['share']:5.1f} %")
    return 0


def _compare(args) -> int:
    import pandas as pd

    signals = [s for group in args.signals for s in group.split(",")] if args.signals else None
    comparison = api.compare(args.result, args.reference, signals, rtol=args.rtol, atol=args.atol)
    with pd.option_context("display.float_format", "{:.3e}".format, "display.width", 120):
        print(comparison.table.to_string())
    verdict = "within" if comparison.within else "NOT within"
    print(f"{verdict} tolerance (atol = {args.atol:g}, rtol = {args.rtol:g}) "
          f"for {int(comparison.table['within'].sum())} of {len(comparison.table)} signals")
    return 0 if comparison.within else 1


def _export_ssp(args) -> int:
    scenario = api.load_scenario(args.scenario, args.fmus, step=args.step, stop=args.stop, settings=_settings(args.set))
    path = api.export_ssp(scenario, args.out)
    from .engines.ssp import export_scenario

    print(f"{scenario.label}: {len(scenario.instances)} components, {len(scenario.connections)} "
          f"connections, step {export_scenario(scenario).step:g} s -> {path}")
    return 0


def _plot(args) -> int:
    from .cosim.plotting import overlay
    from .cosim.results import read_result

    runs = {path: read_result(path) for path in args.results}
    signals = [s for group in args.signals for s in group.split(",")]
    print(overlay(runs, signals, Path(args.out)))
    return 0


def _figures(args) -> int:
    from .study.figures import khelfi_figures
    from .study.figures_vdc import vdc_figures

    fmu_dir = api.ensure_fmus(args.fmus)
    for path in khelfi_figures(Path(args.out), fmu_dir) + vdc_figures(Path(args.out), fmu_dir):
        print(path)
    return 0


def _bench(args) -> int:
    from .study.bench import bench

    bench(args.fmus, args.stop)
    return 0


def _sweep(args) -> int:
    from .cosim.scenario import ORDERINGS
    from .study.sweep import METRICS_FILE, parse_steps, parse_vary

    steps = parse_steps(args.steps)
    orderings = None
    if args.ordering:
        orderings = [o.strip() for o in args.ordering.split(",") if o.strip()]
        for o in orderings:
            if o not in ORDERINGS:
                raise RobofmuError(f"--ordering {o!r}: expected one of {', '.join(ORDERINGS)}")
    vary = dict(parse_vary(v) for v in args.vary)
    try:
        result = api.sweep(args.scenarios, steps, orderings, _settings(args.set), vary, args.stop, Path(args.out),
                           workers=args.workers, scheduler=args.scheduler, fmu_dir=args.fmus,
                           progress=sys.stderr.isatty())
    except KeyboardInterrupt:
        print(f"robofmu sweep: interrupted; the finished runs are kept in {Path(args.out) / METRICS_FILE}; "
              "run the same command again to resume", file=sys.stderr)
        return 130
    print(f"{len(result.rows)} runs ({result.executed} executed, {result.reused} reused, "
          f"{result.failed} not ok) in {result.wall_time:.1f} s -> {result.out / METRICS_FILE}")
    return 0


def _report(args) -> int:
    from .study.report import write_report

    for path in write_report(Path(args.directory), Path(args.out) if args.out else None):
        print(path)
    return 0


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="robofmu", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"robofmu {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    build = commands.add_parser("build", help="build the FMUs from the shipped plant/, observer/, controller/ sources")
    build.add_argument("--fmus", "--out", dest="fmus", help="folder to build into (the FMU folder rule, see robofmu -h)")
    build.add_argument("--no-shim", action="store_true",
                       help="keep pythonfmu's binary as is (Python exceptions then give fmi2Fatal)")
    build.set_defaults(handler=_build)

    listing = commands.add_parser("scenarios", help="the shipped scenarios, with one line of description each")
    listing.set_defaults(handler=_scenarios)

    run = commands.add_parser("run", help="co-simulate a scenario and write its result CSV")
    run.add_argument("scenario", help=SCENARIO_HELP)
    run.add_argument("--step", type=float, help="communication step H in s (default: the scenario's)")
    run.add_argument("--ordering", choices=["jacobi", "gauss-seidel"])
    run.add_argument("--stop", type=float, help="stop time in s")
    run.add_argument("--set", action="append", default=[], metavar="INSTANCE.NAME=VALUE",
                     help="set a parameter, e.g. --set observer.N=[-60,-60] (repeatable)")
    run.add_argument("--every", type=int, help="record every m-th communication point (default: the scenario's)")
    run.add_argument("--out", help="result CSV (default: results/<scenario>.csv)")
    run.add_argument("--fmus", help=FMUS_HELP)
    run.add_argument("--profile", action="store_true",
                     help="report the share of a step spent in each FMU and in the master")
    run.add_argument("--loop", choices=["c", "python"],
                     help="executor of the call plan: c (default; python with a note when there is no C "
                          "compiler) or python (the reference; slower, bit-identical results)")
    run.add_argument("--engine", choices=["robofmu", "libcosim"], default="robofmu",
                     help="co-simulate with robofmu's master (default) or with libcosim via an SSP export")
    run.set_defaults(handler=_run)

    ssp = commands.add_parser("export-ssp", help="write a scenario as an SSP 1.0 archive for other FMI tools")
    ssp.add_argument("scenario", help=SCENARIO_HELP)
    ssp.add_argument("--out", required=True, help="SSP archive to write (FILE.ssp)")
    ssp.add_argument("--step", type=float, help="communication step H in s (default: the scenario's)")
    ssp.add_argument("--stop", type=float, help="stop time in s")
    ssp.add_argument("--set", action="append", default=[], metavar="INSTANCE.NAME=VALUE",
                     help="set a parameter (repeatable)")
    ssp.add_argument("--fmus", help=FMUS_HELP)
    ssp.set_defaults(handler=_export_ssp)

    cmp_ = commands.add_parser("compare", help="per-signal maximum deviation between two result CSVs")
    cmp_.add_argument("result")
    cmp_.add_argument("reference")
    cmp_.add_argument("--signals", nargs="+", help="signals to compare (default: all in common)")
    cmp_.add_argument("--rtol", type=float, default=1e-6)
    cmp_.add_argument("--atol", type=float, default=1e-9)
    cmp_.set_defaults(handler=_compare)

    plot = commands.add_parser("plot", help="overlay signals of one or more result CSVs in a PNG")
    plot.add_argument("results", nargs="+", help="result CSVs")
    plot.add_argument("--signals", nargs="+", required=True, help="signals, e.g. plant.q[1]")
    plot.add_argument("--out", required=True, help="PNG file to write")
    plot.set_defaults(handler=_plot)

    figures = commands.add_parser("figures", help="the papers' figures from the shipped scenarios")
    figures.add_argument("--out", default="figures", help="output folder (default: figures)")
    figures.add_argument("--fmus", help=FMUS_HELP)
    figures.set_defaults(handler=_figures)

    bench = commands.add_parser("bench", help="wall-time benchmark of the master against its cost floor")
    bench.add_argument("--fmus", help=FMUS_HELP)
    bench.add_argument("--stop", type=float, default=10.0, help="simulated time of the scenario run (s)")
    bench.set_defaults(handler=_bench)

    sweep = commands.add_parser("sweep", help="communication-step sweep of scenarios (parallel, resumable)",
                                description="Communication-step sweeps of scenarios, in parallel or on a Dask "
                                            "cluster (see robofmu.study.sweep).")
    sweep.add_argument("scenarios", nargs="+", metavar="SCENARIO", help=SCENARIO_HELP + " (several)")
    sweep.add_argument("--steps", required=True,
                       help="FIRST:LAST:COUNT (log-spaced) or a comma-separated list of steps H in s")
    sweep.add_argument("--ordering", help="comma-separated orderings (default: each scenario's own)")
    sweep.add_argument("--set", action="append", default=[], metavar="INSTANCE.NAME=VALUE",
                       help="fixed parameter override, as for `robofmu run` (repeatable)")
    sweep.add_argument("--vary", action="append", default=[], metavar="INSTANCE.NAME=V1,V2,...",
                       help="sweep a parameter over values too, e.g. observer.integrator=rk4,euler (repeatable)")
    sweep.add_argument("--stop", type=float, help="stop time in s (default: each scenario's)")
    sweep.add_argument("--workers", type=int, help="local worker processes (default: the number of cores)")
    sweep.add_argument("--scheduler", metavar="ADDRESS",
                       help="run on a Dask distributed cluster, e.g. tcp://host:8786 (needs robofmu[dask])")
    sweep.add_argument("--fmus", help=FMUS_HELP)
    sweep.add_argument("--out", required=True, help="output folder (metrics.csv and runs/)")
    sweep.set_defaults(handler=_sweep)

    report = commands.add_parser("report", help="figures and a Markdown report of a sweep's metrics.csv")
    report.add_argument("directory", help="the sweep's --out folder")
    report.add_argument("--out", help="where to write report.md and figures/ (default: the sweep's folder)")
    report.set_defaults(handler=_report)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    try:
        return args.handler(args)
    except RobofmuError as error:
        print(f"robofmu: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:  # an unwritable --out, a full disk: the system's own one-line reason
        print(f"robofmu: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("robofmu: interrupted; no result written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

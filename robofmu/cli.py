"""robofmu: co-simulate robot plant, observer and controller FMUs.

A thin layer over the Python API (robofmu.run, robofmu.cosim.compare, ...).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import RobofmuError

FMUS_HELP = ("folder of the FMUs (default: ./fmus if that folder exists, else the user cache "
             "$XDG_CACHE_HOME/robofmu/fmus; built or rebuilt when missing or out of date)")


def _build(args) -> int:
    from .build import build_all
    from .locations import fmu_dir

    for fmu in build_all(fmu_dir(args.fmus), shim=not args.no_shim):
        print(fmu)
    return 0


def _run(args) -> int:
    import time

    from .api import ensure_fmus
    from .cosim.master import CoSimulation, RunFailed
    from .cosim.results import failed_path, write_result
    from .cosim.scenario import load_scenario, parse_setting, with_overrides

    fmu_dir = ensure_fmus(Path(args.fmus) if args.fmus else None)
    scenario = load_scenario(args.scenario, fmu_dir)
    settings = dict(parse_setting(s) for s in args.set)
    scenario = with_overrides(scenario, step=args.step, ordering=args.ordering, stop=args.stop,
                              settings=settings, every=args.every)
    out = Path(args.out) if args.out else Path("results") / f"{Path(args.scenario).stem}.csv"
    if args.profile and args.engine != "robofmu":
        raise RobofmuError("--profile: only the robofmu engine can be profiled")
    started = time.perf_counter()
    try:
        if args.engine == "libcosim":
            from .engines.libcosim import simulate_libcosim

            frame = simulate_libcosim(scenario)
        else:
            frame = CoSimulation(scenario, loop=args.loop, progress=sys.stderr.isatty(), profile=args.profile).run()
    except RunFailed as failure:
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
    from .cosim.compare import compare, load_result

    result, reference = load_result(args.result), load_result(args.reference)
    signals = [s for group in args.signals for s in group.split(",")] if args.signals else None
    comparison = compare(result, reference, signals, rtol=args.rtol, atol=args.atol,
                         labels=(args.result, args.reference))
    import pandas as pd

    with pd.option_context("display.float_format", "{:.3e}".format, "display.width", 120):
        print(comparison.table.to_string())
    verdict = "within" if comparison.within else "NOT within"
    print(f"{verdict} tolerance (atol = {args.atol:g}, rtol = {args.rtol:g}) "
          f"for {int(comparison.table['within'].sum())} of {len(comparison.table)} signals")
    return 0 if comparison.within else 1


def _export_ssp(args) -> int:
    from .api import ensure_fmus
    from .cosim.scenario import load_scenario, parse_setting, with_overrides
    from .engines.ssp import export_ssp

    fmu_dir = ensure_fmus(Path(args.fmus) if args.fmus else None)
    scenario = load_scenario(args.scenario, fmu_dir)
    scenario = with_overrides(scenario, step=args.step, stop=args.stop,
                              settings=dict(parse_setting(s) for s in args.set))
    path = export_ssp(scenario, Path(args.out))
    print(f"{scenario.label}: {len(scenario.instances)} components, {len(scenario.connections)} "
          f"connections -> {path}")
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

    fmu_dir = Path(args.fmus) if args.fmus else None
    paths = khelfi_figures(Path(args.out), fmu_dir)
    try:
        from .study.figures_vdc import vdc_figures
    except ImportError:
        vdc_figures = None
    if vdc_figures is not None:
        paths += vdc_figures(Path(args.out), fmu_dir)
    for path in paths:
        print(path)
    return 0


def _bench(args) -> int:
    from .study.bench import main as bench_main

    return bench_main(args)


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="robofmu", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)

    build = commands.add_parser("build", help="build the FMUs from plant/, observer/, controller/")
    build.add_argument("--fmus", "--out", dest="fmus", help=FMUS_HELP)
    build.add_argument("--no-shim", action="store_true",
                       help="keep pythonfmu's binary as is (Python exceptions then give fmi2Fatal)")
    build.set_defaults(handler=_build)

    run = commands.add_parser("run", help="co-simulate a scenario and write its result CSV")
    run.add_argument("scenario", help="scenario TOML file")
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
    ssp.add_argument("scenario", help="scenario TOML file")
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

    from .study import report, sweep  # the discretization study

    sweep.add_parser(commands)
    report.add_parser(commands)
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

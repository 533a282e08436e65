"""``robofmu bench``: wall time of a real scenario against the cost floor of pythonfmu + fmpy.

Prints, measured in one run:
* the master on ``khelfi_p2p_roo`` (H = 1 ms);
* the CPU time per step of ``khelfi_p2p_roo`` under the holds that give the FMUs input
  derivatives (:mod:`robomodels.holds`) against the zero-order hold of the same ordering, and
  whether that ratio meets issue 11's target (:data:`HOLD_TARGET`): process CPU time, not wall
  time (the machine may be shared), of a run to ``stop`` minus a run to ``stop / 10`` (so that
  loading and instantiating the FMUs cancel), in :data:`HOLD_REPEATS` rounds in which every
  configuration runs once, alternating: the cost is the best round's, the ratio the median of
  the rounds' own ratios (a hold against the zero-order run of the same round: on a shared
  machine the best of each configuration on its own scattered by 0.1 in three rounds);
* the monolithic reference of the same scenario (scipy solve_ivp);
* the master on three trivial FMUs (benchmarks/integrator.py, x' = u in a ring)
  for the same number of steps, a plain fmpy loop over the same three FMUs
  (one get, one set, one doStep each per step), and fmpy's native container
  FMU running them: the cost floor;
and the ratios between them; then the VDC chains humaloja_vdc2, 4, 8, 16 (each to its
stop time, in :data:`VDC_ROUNDS` rounds, each after a profiled khelfi_p2p_roo run): their
per-step cost (the least), a least-squares fit a + b n over the number of links n (b: the
cost per added link), the ratio humaloja_vdc2 / khelfi_p2p_roo per step (the median of the
rounds' own ratios), and the check of the 2- and 4-link runs against their shipped
reference CSVs. A benchmark, not a test: it asserts nothing.
"""
from __future__ import annotations

import math
import statistics
import time
from pathlib import Path

from ..cosim.lifetime import scratch_dir
from ..locations import shipped
from ..progress import nothing

# the holds the bench times on khelfi_p2p_roo, each against the zero-order hold of its ordering
HELD = (("interpolate", "gauss-seidel"), ("extrapolate", "gauss-seidel"), ("extrapolate", "jacobi"),
        ("output-derivatives", "gauss-seidel"))
HOLD_TARGET = 1.10      # issue 11: a hold costs at most 10 % more per step than the zero-order hold
HOLD_REPEATS = 7


def hold_costs(scenario, repeats: int = HOLD_REPEATS, progress=nothing) -> tuple[dict, dict]:
    """CPU seconds per step of ``scenario`` under each (hold, ordering) of :data:`HELD` and the
    zero-order hold of each of their orderings (module docstring: the difference of a full and a
    tenth run, best of ``repeats`` alternating rounds), and each hold's ratio to the zero-order
    hold of its ordering (the median over the rounds of that round's ratio)."""
    import warnings

    from ..cosim.master import simulate
    from ..cosim.scenario import with_overrides

    configurations = [("zero-order", o) for o in dict.fromkeys(o for _, o in HELD)] + list(HELD)
    runs = {c: [with_overrides(scenario, hold=c[0], ordering=c[1], stop=stop)
                for stop in (scenario.stop, scenario.stop / 10)] for c in configurations}
    steps = runs[configurations[0]][0].n_steps - runs[configurations[0]][1].n_steps
    rounds: list[dict] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")     # the holds' notes (e.g. no output derivatives) are known here
        for round_ in range(repeats):
            seconds = {}
            for c in configurations:
                full_and_tenth = []
                for run in runs[c]:
                    started = time.process_time()
                    simulate(run)
                    full_and_tenth.append(time.process_time() - started)
                seconds[c] = (full_and_tenth[0] - full_and_tenth[1]) / steps
            rounds.append(seconds)
            progress(f"khelfi_p2p_roo, CPU time under the holds, round {round_ + 1} of {repeats}")
    costs = {c: min(r[c] for r in rounds) for c in configurations}
    ratios = {c: statistics.median(r[c] / r[("zero-order", c[1])] for r in rounds) for c in HELD}
    return costs, ratios


def build_trivial(out_dir: Path) -> Path:
    from ..build import ModelSource, build_fmu

    return build_fmu(ModelSource("benchmarks", shipped("benchmarks") / "integrator.py"), out_dir, shim_so=None)


def build_container(fmu: Path, out_dir: Path, step: float) -> Path:
    """fmpy's container FMU (native, Jacobi, fixed step) over three copies of ``fmu`` in a ring.

    fmpy 0.3.32's container writer emits connection type "Real" for FMI 2
    components, which its own runtime rejects; "Float64" works, so the written
    configuration is patched.
    """
    import json
    import shutil
    import zipfile

    from fmpy import read_model_description
    from fmpy.container_fmu.cli import create_container_fmu
    from fmpy.container_fmu.config import Component, Configuration, Connection
    from fmpy.model_description import CoSimulation, ModelDescription, ModelVariable

    components = []
    for name in "abc":
        copy = out_dir / f"{name}.fmu"
        shutil.copy(fmu, copy)
        components.append(Component(name=name, filename=copy, modelDescription=read_model_description(str(copy))))

    def variable(component, name):
        return next(v for v in component.modelDescription.modelVariables if v.name == name)

    connections = [Connection(components[i], [variable(components[i], "y")],
                              components[(i + 1) % 3], [variable(components[(i + 1) % 3], "u")]) for i in range(3)]
    md = ModelDescription()
    md.fmiVersion, md.modelName, md.instantiationToken = "3.0", "Ring", "{robofmu-bench-ring}"
    md.coSimulation = CoSimulation()
    md.coSimulation.modelIdentifier, md.coSimulation.fixedInternalStepSize = "container_fmu", step
    md.modelVariables = [ModelVariable(type="Float64", variability="continuous", causality="independent",
                                       name="time", valueReference=0)]
    unzipped = out_dir / "container"
    unzipped.mkdir()
    written = out_dir / "written.fmu"
    create_container_fmu(Configuration(parallelDoStep=False, modelDescription=md, components=components,
                                       connections=connections, variableMappings={}), unzipped, written)
    container = out_dir / "Container.fmu"
    with zipfile.ZipFile(written) as source, zipfile.ZipFile(container, "w", zipfile.ZIP_DEFLATED) as target:
        for item in source.infolist():
            data = source.read(item.filename)
            if item.filename == "resources/container.json":
                configuration = json.loads(data)
                for connection in configuration["connections"]:
                    if connection["variableType"] == "Real":
                        connection["variableType"] = "Float64"
                data = json.dumps(configuration, indent=2).encode()
            target.writestr(item, data)
    return container


def container_run(container: Path, n_steps: int, step: float) -> float:
    """Seconds for fmpy.simulate_fmu of the container over ``n_steps`` (one output point)."""
    from fmpy import simulate_fmu

    started = time.perf_counter()
    simulate_fmu(str(container), stop_time=n_steps * step, step_size=step, output_interval=n_steps * step)
    return time.perf_counter() - started


def trivial_scenario(fmu: Path, n_steps: int, step: float):
    from ..cosim.scenario import parse_scenario

    data = {
        "connections": ["a.y -> b.u", "b.y -> c.u", "c.y -> a.u"],
        "experiment": {"start": 0.0, "stop": n_steps * step, "step": step, "ordering": "jacobi"},
        "fmus": {name: {"fmu": str(fmu)} for name in ("a", "b", "c")},
    }
    return parse_scenario(data, None)


def plain_fmpy_loop(fmu: Path, n_steps: int, step: float, unzip_dir: Path) -> float:
    """Seconds for ``n_steps`` of the ring with fmpy's FMU2Slave wrappers and nothing else."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(fmu))
    unzipped = extract(str(fmu), unzipdir=str(unzip_dir))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    slaves = []
    for name in "abc":
        slave = FMU2Slave(guid=md.guid, unzipDirectory=unzipped,
                          modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        slave.instantiate()
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        slaves.append(slave)
    y, u = [vr["y"]], [vr["u"]]
    started = time.perf_counter()
    for k in range(n_steps):
        t = k * step
        outputs = [s.getReal(y)[0] for s in slaves]
        for i, s in enumerate(slaves):
            s.setReal(u, [outputs[i - 1]])
        for s in slaves:
            s.doStep(t, step)
    elapsed = time.perf_counter() - started
    for s in slaves:
        s.terminate()
        s.freeInstance()
    return elapsed


VDC_LINKS = (2, 4, 8, 16)
# Rounds of the VDC chains, each after a profiled khelfi_p2p_roo run: per n the least loop cost,
# and humaloja_vdc2 / khelfi_p2p_roo the median of the rounds' own ratios (one khelfi run read
# 31-42 us a step on this shared machine, and with it the ratio 1.8-2.7).
VDC_ROUNDS = 3


def loop_cost(scenario):
    """(end-to-end seconds, us per step in the stepping loop (the FMI calls with the models
    inside them and the master, as ``robofmu run --profile`` counts them), the frame)."""
    from ..cosim.master import CoSimulation

    cosimulation = CoSimulation(scenario, profile=True)
    seconds, frame = timed(cosimulation.run)
    return seconds, cosimulation.seconds_in_loop / scenario.n_steps * 1e6, frame


def vdc_chains(fmu_dir: Path, stop: float | None, paired, progress=nothing, rounds: int = VDC_ROUNDS):
    """Run humaloja_vdc<n> for n in VDC_LINKS in ``rounds`` rounds, each after a profiled run of
    the scenario ``paired``: per n (end-to-end seconds, the least us per step in the loop, steps,
    stop, the time reached or the failure, the check against the shipped reference CSV where
    there is one), and per round (us per step of ``paired``, {n: us per step})."""
    from ..cosim.compare import compare
    from ..cosim.master import RunFailed
    from ..cosim.results import read_result
    from ..cosim.scenario import load_scenario, with_overrides

    runs, per_round = {}, []
    scenarios = {n: with_overrides(load_scenario(shipped("scenarios") / f"humaloja_vdc{n}.toml", fmu_dir), stop=stop)
                 for n in VDC_LINKS}
    for round_ in range(rounds):
        _, paired_cost, _ = loop_cost(paired)
        costs = {}
        for n, scenario in scenarios.items():
            if n in runs and runs[n][0] is None:
                continue                          # stopped in the first round: it stops again
            try:
                seconds, per_step, frame = loop_cost(scenario)
                outcome = f"ran to t = {frame['time'].iloc[-1]:g} s"
            except RunFailed as failure:
                seconds = per_step = frame = None
                outcome = f"stopped: {failure}; " + "; ".join(failure.warnings)
            if per_step is not None:
                costs[n] = per_step
            if n in runs:
                if per_step is not None:
                    best = runs[n]
                    runs[n] = (min(best[0], seconds), min(best[1], per_step)) + best[2:]
                continue
            check = None
            reference_path = shipped("scenarios") / "reference" / f"humaloja_vdc{n}.csv"
            if frame is not None and reference_path.is_file():
                reference = read_result(reference_path)
                check = compare(frame, reference[reference["time"] <= scenario.stop + 1e-12], rtol=1e-7, atol=1e-9)
            runs[n] = (seconds, per_step, scenario.n_steps, scenario.stop, outcome, check)
        per_round.append((paired_cost, costs))
        progress(f"khelfi_p2p_roo and humaloja_vdc{', '.join(map(str, VDC_LINKS))}, profiled loops, "
                 f"round {round_ + 1} of {rounds}")
    return runs, per_round


def linear_fit(ns, costs):
    """(a, b, largest relative residual) of the least-squares cost = a + b n."""
    import numpy as np

    ns, costs = np.asarray(ns, dtype=float), np.asarray(costs, dtype=float)
    b, a = np.polyfit(ns, costs, 1)
    return float(a), float(b), float(np.max(np.abs(costs - (a + b * ns)) / costs))


def timed(function, *args):
    started = time.perf_counter()
    value = function(*args)
    return time.perf_counter() - started, value


STAGES = 10 + HOLD_REPEATS + VDC_ROUNDS   # the measurements bench() reports progress of (with
                                          # libcosimpy installed; the last: the VDC rounds)


def bench(fmu_dir=None, stop: float = 10.0, vdc_stop: float | None = None, out=print,
          progress=nothing) -> None:
    """Run the benchmark and ``out`` its report lines (``robofmu bench``); ``progress(label)``
    after each measurement."""
    import importlib.util

    from ..api import ensure_fmus
    from ..cosim.compare import compare
    from ..cosim.master import simulate
    from ..cosim.results import read_result
    from ..cosim.scenario import load_scenario, with_overrides
    from .monolithic import solve

    path = shipped("scenarios") / "khelfi_p2p_roo.toml"
    chain_paths = [shipped("scenarios") / f"humaloja_vdc{n}.toml" for n in VDC_LINKS]
    fmu_dir = ensure_fmus(fmu_dir, scenarios=[path, *chain_paths])     # every FMU the bench runs
    scenario = with_overrides(load_scenario(path, fmu_dir), stop=stop)
    n = scenario.n_steps
    real, result = timed(simulate, scenario)
    progress("khelfi_p2p_roo, robofmu master")
    cpu, hold_ratios = hold_costs(scenario, progress=progress)
    libcosim = ours_jacobi = None
    if importlib.util.find_spec("libcosimpy") is not None:     # libcosimpy is an optional extra
        from ..engines.libcosim import simulate_libcosim

        libcosim, _ = timed(simulate_libcosim, with_overrides(scenario, ordering="jacobi"))
        progress("khelfi_p2p_roo jacobi, libcosim")
        ours_jacobi, _ = timed(simulate, with_overrides(scenario, ordering="jacobi"))
        progress("khelfi_p2p_roo jacobi, robofmu")
    # multi-rate: the same number of base steps of H/10, the controller at one rate and at 10 H/10
    fine = with_overrides(scenario, step=scenario.step / 10, stop=scenario.start + (scenario.stop - scenario.start) / 10)
    one_rate, _ = timed(simulate, fine)
    progress("khelfi_p2p_roo at H/10, one rate")
    slow_controller, _ = timed(simulate, with_overrides(fine, steps={"controller": "10x"}))
    progress("khelfi_p2p_roo at H/10, controller at H")
    mono, _ = timed(solve, scenario)
    progress("khelfi_p2p_roo, monolithic solve_ivp")
    with scratch_dir("bench") as tmp:
        trivial = build_trivial(tmp)
        floor_master, _ = timed(simulate, trivial_scenario(trivial, n, scenario.step))
        progress("3 trivial FMUs, robofmu master")
        floor_fmpy = plain_fmpy_loop(trivial, n, scenario.step, tmp / "plain")
        progress("3 trivial FMUs, plain fmpy loop")
        container = build_container(trivial, tmp, scenario.step)
        floor_container = container_run(container, n, scenario.step)
        progress("3 trivial FMUs, fmpy container FMU")
    chains, chain_rounds = vdc_chains(fmu_dir, vdc_stop, scenario, progress)
    khelfi_per_step = min(paired for paired, _ in chain_rounds)
    # numerics: the internal steps behind these numbers, and the shipped reference
    finer = simulate(with_overrides(scenario, settings={"plant.h_int": 1e-4, "observer.h_int": 1e-4}))
    angles = [c for c in result.columns if c.startswith("plant.q[")]
    finer_deviation = float((result[angles] - finer[angles]).abs().to_numpy().max())
    progress("khelfi_p2p_roo, h_int = 1e-4")
    reference = read_result(shipped("scenarios") / "reference" / "khelfi_p2p_roo.csv")
    reference_check = compare(result, reference[reference["time"] <= scenario.stop + 1e-12],
                              rtol=1e-7, atol=1e-9)
    us = 1e6 / n
    out(f"steps: {n} of H = {scenario.step:g} s ({scenario.stop:g} s simulated)")
    out(f"  khelfi_p2p_roo, robofmu master      {real:8.3f} s  {real * us:8.1f} us/step")
    out(f"  khelfi_p2p_roo, H/10, one rate      {one_rate:8.3f} s  {one_rate * us:8.1f} us/step")
    out(f"  khelfi_p2p_roo, H/10, controller at H {slow_controller:6.3f} s  {slow_controller * us:8.1f} us/step")
    out(f"  khelfi_p2p_roo, monolithic solve_ivp {mono:8.3f} s  {mono * us:8.1f} us/step")
    out(f"  3 trivial FMUs, robofmu master      {floor_master:8.3f} s  {floor_master * us:8.1f} us/step")
    out(f"  3 trivial FMUs, plain fmpy loop     {floor_fmpy:8.3f} s  {floor_fmpy * us:8.1f} us/step")
    out(f"  3 trivial FMUs, fmpy container FMU  {floor_container:8.3f} s  {floor_container * us:8.1f} us/step")
    if libcosim is not None:
        out(f"  khelfi_p2p_roo jacobi, libcosim     {libcosim:8.3f} s  {libcosim * us:8.1f} us/step (end to end)")
        out(f"  khelfi_p2p_roo jacobi, robofmu      {ours_jacobi:8.3f} s  {ours_jacobi * us:8.1f} us/step (end to end)")
    out("ratios:")
    out(f"  real scenario / plain fmpy floor    {real / floor_fmpy:8.2f}")
    out(f"  real scenario / master floor        {real / floor_master:8.2f}")
    out(f"  real scenario / monolithic          {real / mono:8.2f}")
    out(f"  master floor / plain fmpy floor     {floor_master / floor_fmpy:8.2f}")
    out(f"  master floor / fmpy container       {floor_master / floor_container:8.2f}")
    out(f"  controller 10x slower / one rate    {slow_controller / one_rate:8.2f}")
    if libcosim is not None:
        out(f"  libcosim / robofmu (jacobi)         {libcosim / ours_jacobi:8.2f}")
    out(f"holds on khelfi_p2p_roo: CPU time per step (best of {HOLD_REPEATS} alternating rounds), "
        f"and against the zero-order hold (median of the rounds' ratios; target: at most {HOLD_TARGET:.2f})")
    for (hold, ordering), seconds in cpu.items():
        line = f"  {hold + ', ' + ordering:32s} {seconds * 1e6:6.1f} us/step"
        if hold != "zero-order":
            ratio = hold_ratios[(hold, ordering)]
            line += f"  {ratio:5.2f} x zero-order ({'within' if ratio <= HOLD_TARGET else 'NOT within'} the target)"
        out(line)
    out(f"VDC chains (humaloja_vdc<n>, H = 2 ms; us/step of the stepping loop, as run --profile, "
        f"the least of {VDC_ROUNDS} rounds):")
    per_step = {}
    for links, (seconds, cost, steps, stop, outcome, _) in chains.items():
        if seconds is None:
            out(f"  {links:2d} links  {outcome}")
            continue
        per_step[links] = cost
        out(f"  {links:2d} links, robofmu master         {seconds:8.3f} s  {cost:8.1f} us/step  "
            f"({steps} steps, {outcome})")
    if len(per_step) > 2:
        a, b, residual = linear_fit(list(per_step), list(per_step.values()))
        out(f"  fit over n = {', '.join(map(str, per_step))}: {a:.1f} + {b:.2f} n us/step, "
            f"{b:.2f} us per added link (largest residual {100 * residual:.1f} %)")
    if 2 in per_step:
        ratio = statistics.median(costs[2] / paired for paired, costs in chain_rounds)
        out(f"  humaloja_vdc2 / khelfi_p2p_roo per step  {ratio:6.2f} (median of {len(chain_rounds)} rounds' own "
            f"ratios; khelfi_p2p_roo: {khelfi_per_step:.1f} us/step in the loop, the least)")
    out("numerics:")
    out(f"  max |q - q(h_int = 1e-4)| = {finer_deviation:.2e} rad (default h_int = 1e-3 s)")
    out(f"  against scenarios/reference/khelfi_p2p_roo.csv (rtol 1e-7, atol 1e-9): "
        f"{'within' if reference_check.within else 'NOT within'}, "
        f"max deviation {reference_check.table['max_abs'].max():.2e}")
    for links, (_, _, _, stop, _, check) in chains.items():
        if check is not None:
            out(f"  humaloja_vdc{links} ({stop:g} s) against scenarios/reference/humaloja_vdc{links}.csv (rtol 1e-7, "
                f"atol 1e-9): {'within' if check.within else 'NOT within'}, "
                f"max deviation {check.table['max_abs'].max():.2e}")

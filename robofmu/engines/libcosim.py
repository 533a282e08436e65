"""The libcosim engine (``robofmu run --engine libcosim``), and robofmu's master in libcosim's semantics.

:func:`simulate_libcosim` exports the scenario as an SSP (:mod:`robofmu.engines.ssp`),
loads it with ``libcosimpy.CosimExecution.from_ssp_file`` as a libcosim user
would, records the scenario's variables with a time-series observer and
returns the same frame as :func:`robofmu.cosim.master.simulate` (column ``time``
first, then ``instance.variable``), so the CSVs are interchangeable.

What libcosim 0.11 does (``fixed_step_algorithm`` and ``slave_simulator``):

* initialisation: start values and parameters are set, ``fmi2SetupExperiment``
  and ``fmi2EnterInitializationMode``; then N rounds (N = number of FMUs) of
  "set the inputs transferred so far, read the outputs, transfer every
  connection", then ``fmi2ExitInitializationMode``, read outputs, transfer.
  For an acyclic feedthrough chain of at most N - 1 links this reaches the same
  consistent values at t0 as robofmu's feedthrough resolution;
* each step: every FMU (in parallel, on a thread pool) sets the inputs that were
  transferred at the end of the previous step, steps [t_k, t_k + H], and has its
  outputs read right after the step; only then are all connections transferred.
  Outputs are read once per step, never after new inputs are set.

* time: an integer number of nanoseconds; an FMU is passed t_k = ns / 1e9 and
  the communication step t_k+1 - t_k computed in doubles, i.e. H give or take
  an ulp of t_k.

So an output with direct feedthrough read at t_k+1 is computed from the inputs
of t_k: every feedthrough FMU in a chain adds one step of delay. In the Khelfi
scenarios the controller's torque (tau depends on q, dq_hat, q_ref directly)
reaches the plant one step late; with the reduced-order observer (dq_hat depends
on q directly) the measured q reaches the torque through two feedthrough FMUs.
robofmu's own master resolves the chain at every communication point and has
no such delay, so the two differ by exactly this delay (order H).

:func:`simulate_once_per_step` is robofmu's master with libcosim's exchange
(:class:`robofmu.cosim.coupling.OncePerStep`: Jacobi, each output read once right after
the step, the inputs of the next step set from those values, libcosim's time arithmetic);
it is what the test compares libcosim with at 1e-9 (measured: identical to the last bit over
the full 10 s of the Khelfi scenarios). ``initial_exchange=False`` gives fmpy.ssp's variant
(no exchange during initialisation: the first step runs on inputs of 0.0).
"""
from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import RobofmuError
from ..cosim.coupling import OncePerStep
from ..cosim.lifetime import scratch_dir, tied_to_us
from ..cosim.master import RunFailed, recorded_frame, simulate
from ..cosim.scenario import Scenario

NANOSECONDS = 1_000_000_000


def _libcosimpy():
    try:
        from libcosimpy.CosimEnums import CosimVariableType
        from libcosimpy.CosimExecution import CosimExecution
        from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
        from libcosimpy.CosimObserver import CosimObserver
        from libcosimpy._internal import get_last_error_message, libcosimc, wrap_function
    except ImportError as error:
        raise RobofmuError(f"--engine libcosim needs libcosimpy (pip install 'robofmu[libcosim]' "
                           f"or pip install libcosimpy): {error}") from None
    return (CosimExecution, CosimObserver, CosimVariableType, CosimLogLevel, log_output_level,
            get_last_error_message, libcosimc, wrap_function)


def _nanoseconds(seconds: float, what: str) -> int:
    ns = round(seconds * NANOSECONDS)
    if abs(ns - seconds * NANOSECONDS) > 1e-6 * max(1.0, abs(seconds * NANOSECONDS)):
        raise RobofmuError(f"{what} = {seconds!r} s is not a whole number of nanoseconds "
                           "(libcosim's time resolution)")
    return ns


def _samples(observer, slave: int, vr: int, integer: bool, count: int, wrap_function, libcosimc):
    """All samples of one observed Real (or Integer) variable from step 0 on.

    Called through libcosimc directly: libcosimpy 0.0.6's ``time_series_real_samples``
    drops one sample whenever step 0 is among them (it counts step numbers equal to 0
    as unused slots).
    """
    kind = "integer" if integer else "real"
    values = ((ctypes.c_int32 if integer else ctypes.c_double) * count)()
    steps = (ctypes.c_int64 * count)()
    times = (ctypes.c_int64 * count)()
    function = wrap_function(lib=libcosimc(), funcname=f"cosim_observer_slave_get_{kind}_samples",
                             argtypes=[ctypes.c_void_p, ctypes.c_int, ctypes.c_uint32, ctypes.c_int64,
                                       ctypes.c_size_t, type(values), ctypes.c_int64 * count,
                                       ctypes.c_int64 * count],
                             restype=ctypes.c_int64)
    n = function(ctypes.cast(observer.ptr(), ctypes.c_void_p), slave, vr, 0, count, values, steps, times)
    if n < 0:
        raise RobofmuError(f"libcosim: no samples for slave {slave}, value reference {vr}")
    return np.array(steps[:n]), np.array(times[:n]), np.array(values[:n], dtype=np.float64)


def check_libcosim(scenario: Scenario) -> Scenario:
    """What libcosim (0.11, through libcosimpy) cannot carry, refused by name in one line:
    Enumeration variables (libcosim drops them from an FMU's variables, and its SSP reader aborts
    on an Enumeration connector), and recording a Boolean or String variable (its time-series
    observer holds Real and Integer values; the last-value observer cannot be read at t0).
    Integer, Boolean and String connections and parameters it carries. Returns the scenario
    libcosim runs: an Enumeration given its FMU's own start value (an unconnected input must be
    given a value, :func:`robofmu.cosim.scenario.check_inputs`) changes nothing and is left out."""
    from dataclasses import replace

    from ..cosim.fmi_types import start_value

    def refuse(what: str, instance: str, name: str) -> None:
        variable = scenario.variable(instance, name)
        raise RobofmuError(f"{scenario.label}: --engine libcosim: {what} {instance}.{name} ({variable.type}): "
                           + ("libcosim 0.11 has no Enumeration variables" if variable.type == "Enumeration"
                              else "libcosim's time-series observer records Real and Integer variables only")
                           + "; run it with robofmu's engine")

    for c in scenario.connections:
        if scenario.variable(c.source, c.output).type == "Enumeration":
            refuse("the connection of", c.source, c.output)
    instances = {}
    for name, instance in scenario.instances.items():
        at_start = {p for p, value in instance.parameters_of("Enumeration").items()
                    if value == start_value(instance.fmu.variables[p])}
        for parameter in instance.parameters_of("Enumeration"):
            if parameter not in at_start:
                refuse("the parameter", name, parameter)
        instances[name] = replace(instance, parameters={p: v for p, v in instance.parameters.items()
                                                        if p not in at_start})
    for instance, name in scenario.fmu_record:
        if scenario.variable(instance, name).type in ("Enumeration", "Boolean", "String"):
            refuse("recording", instance, name)
    return replace(scenario, instances=instances)


def _run_here(ssp_path: str, stop_ns: int, n_steps: int, record: list[tuple[str, str]],
              integers: dict[str, list[str]] | None = None,
              multiples: dict[str, int] | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """libcosim in this process: (times in ns, values [n_points x len(record)], error message or "");
    ``integers``: per instance, the recorded variables that are Integers (the others are Reals).

    An instance with a step decimation factor m (``multiples``) is sampled by libcosim's observer
    only when its step ends (steps 0, m, 2m, ...); its values are held over the base steps in
    between, as robofmu records an instance between its communication points."""
    integers = integers or {}
    (CosimExecution, CosimObserver, CosimVariableType, CosimLogLevel, log_output_level,
     get_last_error_message, libcosimc, wrap_function) = _libcosimpy()
    log_output_level(CosimLogLevel.WARNING)
    try:
        # the step as a libcosim user gets it: from the SSP's OSP annotation (the step the
        # export declares); a different one would show as a wrong number of samples
        execution = CosimExecution.from_ssp_file(ssp_path)
    except AssertionError:
        return np.zeros(0), np.zeros((0, len(record))), f"libcosim could not load {ssp_path}: " \
            f"{get_last_error_message()}"
    # the default time-series observer keeps only the last 10000 samples
    observer = CosimObserver.create_time_series(buffer_size=n_steps + 1)
    execution.add_observer(observer)
    index = {info.name.decode(): info.index for info in execution.slave_infos()}
    references = {}
    for instance, variable in record:
        if instance not in index:
            return np.zeros(0), np.zeros((0, len(record))), f"no component {instance!r} in {ssp_path}"
        if instance not in references:
            references[instance] = {v.name.decode(): v.reference
                                    for v in execution.slave_variables(index[instance])}
        kind = CosimVariableType.INTEGER if variable in integers.get(instance, ()) else CosimVariableType.REAL
        if not observer.start_time_series(index[instance], references[instance][variable], kind):
            return np.zeros(0), np.zeros((0, len(record))), \
                f"cannot observe {instance}.{variable}: {get_last_error_message()}"
    ok = execution.simulate_until(stop_ns)
    message = "" if ok else (get_last_error_message() or "libcosim stopped without a message")
    series = []
    times = None
    for instance, variable in record:
        m = (multiples or {}).get(instance, 1)
        steps, t, values = _samples(observer, index[instance], references[instance][variable],
                                    variable in integers.get(instance, ()), n_steps + 2, wrap_function, libcosimc)
        if not np.array_equal(steps, m * np.arange(len(steps))):
            message = message or f"libcosim returned samples of steps {steps[:3]}... for {instance}.{variable}"
        if m > 1:
            values = np.repeat(values, m)[:n_steps + 1]      # held between its own steps
        else:
            times = t if times is None or len(t) < len(times) else times
        series.append(values)
    if times is None and series:          # every recorded instance is a slower one: its grid, refined
        m = (multiples or {}).get(record[-1][0], 1)
        times = t[0] + (t[1] - t[0]) // m * np.arange(len(series[-1])) if len(t) > 1 else t
    n = len(times) if times is not None else 0
    data = np.column_stack([v[:n] for v in series]) if series else np.zeros((n, 0))
    del execution  # frees the FMU instances now rather than at garbage collection
    return np.asarray(times if times is not None else []), data, message


def _worker(argv: list[str]) -> int:
    """``python -m robofmu.engines.libcosim SSP SPEC.json OUT.npz``: one libcosim run in a child process."""
    import json

    ssp, spec_path, out = argv
    spec = json.loads(Path(spec_path).read_text())
    times, data, message = _run_here(ssp, spec["stop_ns"], spec["n_steps"],
                                     [tuple(r) for r in spec["record"]], spec["integers"], spec.get("multiples"))
    np.savez(out, times=times, data=data, message=np.array(message))
    return 0


def _fmu_messages(log: str) -> str:
    """The FMUs' own error messages from libcosim's log (without pythonfmu's generic line)."""
    import re

    lines = []
    for match in re.finditer(r"\[FMI status=(?:error|fatal)[^\]]*\]\s*(.*)", log):
        text = match.group(1).strip()
        generic = text.startswith("Fatal py exception") or "instance unusable after a Python exception" in text
        if not generic and text not in lines:
            lines.append(text)
    return "; ".join(lines)


def run_ssp(ssp_path, scenario: Scenario) -> pd.DataFrame:
    """Run an SSP exported from ``scenario`` in libcosim and record ``scenario.record``.

    libcosim runs in a child process: libcosim 0.11 calls ``std::terminate`` when
    an FMU fails during initialisation (the error escapes its thread pool), which
    would abort the calling Python process. The child's death is reported as a
    :class:`RunFailed` with the FMUs' own messages from libcosim's log.
    """
    import json
    import subprocess

    _libcosimpy()  # a missing libcosimpy is reported here, not in the child
    step_ns = _nanoseconds(scenario.step, "experiment.step")
    start_ns = _nanoseconds(scenario.start, "experiment.start")
    stop_ns = _nanoseconds(scenario.stop, "experiment.stop")
    n_steps = scenario.n_steps
    with scratch_dir("libcosim") as tmp:
        spec, out = tmp / "spec.json", tmp / "result.npz"
        integers: dict[str, list[str]] = {}
        for instance, variable in scenario.fmu_record:
            if scenario.variable(instance, variable).type == "Integer":
                integers.setdefault(instance, []).append(variable)
        spec.write_text(json.dumps({"stop_ns": stop_ns, "n_steps": n_steps,
                                    "record": scenario.fmu_record, "integers": integers,
                                    "multiples": scenario.multiples}))
        # the child dies with us, and whatever libcosim unpacks goes into our scratch folder
        child = subprocess.run([sys.executable, "-m", "robofmu.engines.libcosim", str(Path(ssp_path).resolve()),
                                str(spec), str(out)], capture_output=True, text=True,
                               env={**os.environ, "TMPDIR": str(tmp)}, preexec_fn=tied_to_us())
        if not out.is_file():
            log = child.stdout + child.stderr  # libcosim logs to stdout, std::terminate to stderr
            reason = _fmu_messages(log) or (log.strip().splitlines() or ["no output"])[-1]
            raise RunFailed(f"libcosim: the run failed (libcosim exited with status {child.returncode}): "
                            f"{reason}", scenario.start)
        with np.load(out) as result:
            times, data, message = result["times"], result["data"], str(result["message"])
    frame = recorded_frame(scenario, times / NANOSECONDS, data).iloc[::scenario.record_every].reset_index(drop=True)
    n = len(times)
    if message or n != n_steps + 1:
        failed_at = (start_ns + max(n - 1, 0) * step_ns) / NANOSECONDS
        reason = _fmu_messages(child.stdout + child.stderr) or message
        raise RunFailed(f"libcosim: the run stopped at t = {failed_at:.6g} s: {reason}", failed_at, frame)
    bad = ~np.isfinite(frame.drop(columns="time").to_numpy(dtype=np.float64))
    if bad.any():
        row, col = map(int, np.argwhere(bad)[0])
        raise RunFailed(f"{frame.columns[col + 1]} = {frame.iat[row, col + 1]} at t = "
                        f"{frame['time'].iat[row]:.6g} s: the run diverged", frame["time"].iat[row],
                        frame.iloc[:row])
    return frame


def simulate_libcosim(scenario: Scenario, keep_ssp=None) -> pd.DataFrame:
    """Run a scenario in libcosim through an SSP export; same frame as robofmu's master.

    libcosim has one algorithm, fixed-step Jacobi with one exchange per step, and runs at the
    step the export declares (:func:`robofmu.engines.ssp.export_scenario`: the scenario's
    ``[export] step``, else its own); a note goes to stderr when that is not the scenario's
    step or ordering.
    """
    from .ssp import check_once_per_step, export_scenario, export_ssp

    exported = export_scenario(scenario)
    carried = check_libcosim(exported)
    if scenario.ordering != "jacobi":
        print(f"robofmu: note: libcosim steps all FMUs in parallel with one exchange per step "
              f"(Jacobi); the scenario's ordering {scenario.ordering!r} does not apply",
              file=sys.stderr)
    if exported.step != scenario.step:
        print(f"robofmu: note: libcosim runs at the step the export declares, H = {exported.step:g} s "
              f"(the scenario's [export] step), not at its own {scenario.step:g} s", file=sys.stderr)
    with scratch_dir("libcosim") as tmp:
        ssp = Path(keep_ssp) if keep_ssp else tmp / f"{scenario.path.stem if scenario.path else 'run'}.ssp"
        check_once_per_step(exported)          # with every value, as robofmu's master runs it
        export_ssp(carried, ssp, check=False)
        return run_ssp(ssp, carried)


# ------------------------------------------------ robofmu's master, libcosim's exchange
def simulate_once_per_step(scenario: Scenario, initial_exchange: bool = True,
                           nanosecond_time: bool | None = None, loop: str | None = None,
                           inputs_before_record: bool = False) -> pd.DataFrame:
    """robofmu's master in libcosim's semantics; ``initial_exchange=False``: fmpy.ssp's.

    The coupling algorithm :class:`robofmu.cosim.coupling.OncePerStep` on robofmu's loops;
    ``nanosecond_time`` (default: on for libcosim's semantics, off for fmpy's) passes the FMUs
    libcosim's times and step sizes instead of t_k = start + k H and H. (This matters: our
    FMUs split a step into ceil(H / h_int) substeps with a relative slack, and near t = 8 s an
    ulp of t is 1.8e-12 of H = 1 ms.) ``inputs_before_record=True`` gives ecos's (see
    :mod:`robofmu.engines.ecos`): the same dynamics, recorded outputs read after the next inputs
    are set.
    """
    return simulate(scenario, coupling=OncePerStep(initial_exchange, nanosecond_time, inputs_before_record),
                    loop=loop)


if __name__ == "__main__":
    sys.exit(_worker(sys.argv[1:]))

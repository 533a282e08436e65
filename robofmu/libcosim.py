"""The libcosim engine (``robofmu run --engine libcosim``), and robofmu's master in libcosim's semantics.

:func:`simulate_libcosim` exports the scenario as an SSP (:mod:`robofmu.ssp`),
loads it with ``libcosimpy.CosimExecution.from_ssp_file`` as a libcosim user
would, records the scenario's variables with a time-series observer and
returns the same frame as :func:`robofmu.master.simulate` (column ``time``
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
(Jacobi, each output read once right after the step, the inputs of the next
step set from those values, libcosim's time arithmetic); it is what the test
compares libcosim with at 1e-9 (measured: identical to the last bit over the
full 10 s of the Khelfi scenarios). ``initial_exchange=False`` gives fmpy.ssp's variant (no exchange during
initialisation: the first step runs on the inputs' start values).
"""
from __future__ import annotations

import ctypes
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import RobofmuError
from .master import CoSimulation, RunFailed
from .scenario import Scenario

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


def libcosim_version() -> str:
    *_, libcosimc, _ = _libcosimpy()

    class Version(ctypes.Structure):
        _fields_ = [("major", ctypes.c_int), ("minor", ctypes.c_int), ("patch", ctypes.c_int)]

    function = libcosimc().cosim_libcosim_version
    function.restype = Version
    v = function()
    return f"{v.major}.{v.minor}.{v.patch}"


def _nanoseconds(seconds: float, what: str) -> int:
    ns = round(seconds * NANOSECONDS)
    if abs(ns - seconds * NANOSECONDS) > 1e-6 * max(1.0, abs(seconds * NANOSECONDS)):
        raise RobofmuError(f"{what} = {seconds!r} s is not a whole number of nanoseconds "
                           "(libcosim's time resolution)")
    return ns


def _real_samples(observer, slave: int, vr: int, count: int, wrap_function, libcosimc):
    """All samples of one observed real variable from step 0 on.

    Called through libcosimc directly: libcosimpy 0.0.6's ``time_series_real_samples``
    drops one sample whenever step 0 is among them (it counts step numbers equal to 0
    as unused slots).
    """
    values = (ctypes.c_double * count)()
    steps = (ctypes.c_int64 * count)()
    times = (ctypes.c_int64 * count)()
    function = wrap_function(lib=libcosimc(), funcname="cosim_observer_slave_get_real_samples",
                             argtypes=[ctypes.c_void_p, ctypes.c_int, ctypes.c_uint32, ctypes.c_int64,
                                       ctypes.c_size_t, ctypes.c_double * count, ctypes.c_int64 * count,
                                       ctypes.c_int64 * count],
                             restype=ctypes.c_int64)
    n = function(ctypes.cast(observer.ptr(), ctypes.c_void_p), slave, vr, 0, count, values, steps, times)
    if n < 0:
        raise RobofmuError(f"libcosim: no samples for slave {slave}, value reference {vr}")
    return np.array(steps[:n]), np.array(times[:n]), np.array(values[:n])


def _run_here(ssp_path: str, step_ns: int, stop_ns: int, n_steps: int,
              record: list[tuple[str, str]]) -> tuple[np.ndarray, np.ndarray, str]:
    """libcosim in this process: (times in ns, values [n_points x len(record)], error message or "")."""
    (CosimExecution, CosimObserver, CosimVariableType, CosimLogLevel, log_output_level,
     get_last_error_message, libcosimc, wrap_function) = _libcosimpy()
    log_output_level(CosimLogLevel.WARNING)
    try:
        execution = CosimExecution.from_ssp_file(ssp_path, step_size=step_ns)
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
        if not observer.start_time_series(index[instance], references[instance][variable],
                                          CosimVariableType.REAL):
            return np.zeros(0), np.zeros((0, len(record))), \
                f"cannot observe {instance}.{variable}: {get_last_error_message()}"
    ok = execution.simulate_until(stop_ns)
    message = "" if ok else (get_last_error_message() or "libcosim stopped without a message")
    series = []
    times = None
    for instance, variable in record:
        steps, t, values = _real_samples(observer, index[instance], references[instance][variable],
                                         n_steps + 2, wrap_function, libcosimc)
        if not np.array_equal(steps, np.arange(len(steps))):
            message = message or f"libcosim returned samples of steps {steps[:3]}... for {instance}.{variable}"
        times = t if times is None or len(t) < len(times) else times
        series.append(values)
    n = len(times) if times is not None else 0
    data = np.column_stack([v[:n] for v in series]) if series else np.zeros((n, 0))
    del execution  # frees the FMU instances now rather than at garbage collection
    return np.asarray(times if times is not None else []), data, message


def _worker(argv: list[str]) -> int:
    """``python -m robofmu.libcosim SSP SPEC.json OUT.npz``: one libcosim run in a child process."""
    import json

    ssp, spec_path, out = argv
    spec = json.loads(Path(spec_path).read_text())
    times, data, message = _run_here(ssp, spec["step_ns"], spec["stop_ns"], spec["n_steps"],
                                     [tuple(r) for r in spec["record"]])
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
    with tempfile.TemporaryDirectory(prefix="robofmu_libcosim_") as tmp:
        spec, out = Path(tmp) / "spec.json", Path(tmp) / "result.npz"
        spec.write_text(json.dumps({"step_ns": step_ns, "stop_ns": stop_ns, "n_steps": n_steps,
                                    "record": scenario.record}))
        child = subprocess.run([sys.executable, "-m", "robofmu.libcosim", str(Path(ssp_path).resolve()),
                                str(spec), str(out)], capture_output=True, text=True)
        if not out.is_file():
            log = child.stdout + child.stderr  # libcosim logs to stdout, std::terminate to stderr
            reason = _fmu_messages(log) or (log.strip().splitlines() or ["no output"])[-1]
            raise RunFailed(f"libcosim: the run failed (libcosim exited with status {child.returncode}): "
                            f"{reason}", scenario.start)
        with np.load(out) as result:
            times, data, message = result["times"], result["data"], str(result["message"])
    columns = [f"{instance}.{variable}" for instance, variable in scenario.record]
    frame = pd.DataFrame(data, columns=columns)
    frame.insert(0, "time", times / NANOSECONDS)
    frame = frame.iloc[::scenario.record_every].reset_index(drop=True)
    n = len(times)
    if message or n != n_steps + 1:
        failed_at = (start_ns + max(n - 1, 0) * step_ns) / NANOSECONDS
        reason = _fmu_messages(child.stdout + child.stderr) or message
        raise RunFailed(f"libcosim: the run stopped at t = {failed_at:.6g} s: {reason}", failed_at, frame)
    bad = ~np.isfinite(frame.drop(columns="time").to_numpy())
    if bad.any():
        row, col = map(int, np.argwhere(bad)[0])
        raise RunFailed(f"{frame.columns[col + 1]} = {frame.iat[row, col + 1]} at t = "
                        f"{frame['time'].iat[row]:.6g} s: the run diverged", frame["time"].iat[row],
                        frame.iloc[:row])
    return frame


def simulate_libcosim(scenario: Scenario, keep_ssp=None) -> pd.DataFrame:
    """Run a scenario in libcosim through an SSP export; same frame as robofmu's master.

    libcosim has one algorithm, fixed-step Jacobi with one exchange per step;
    the scenario's ``ordering`` does not apply (a note goes to stderr for
    gauss-seidel scenarios).
    """
    from .ssp import export_ssp

    if scenario.ordering != "jacobi":
        print(f"robofmu: note: libcosim steps all FMUs in parallel with one exchange per step "
              f"(Jacobi); the scenario's ordering {scenario.ordering!r} does not apply",
              file=sys.stderr)
    with tempfile.TemporaryDirectory(prefix="robofmu_libcosim_") as tmp:
        ssp = Path(keep_ssp) if keep_ssp else Path(tmp) / f"{scenario.path.stem if scenario.path else 'run'}.ssp"
        export_ssp(scenario, ssp)
        return run_ssp(ssp, scenario)


# ------------------------------------------------ robofmu's master, libcosim's exchange
class OncePerStepExchange(CoSimulation):
    """robofmu's master with libcosim's (and fmpy.ssp's) exchange instead of feedthrough resolution.

    Instantiation, initialisation, the run loop, recording and clean-up are
    :class:`robofmu.master.CoSimulation`'s; only the exchange differs from its
    jacobi: at every step, set every connected input from the outputs read at the
    previous point, step every FMU, then read every connected output once, right
    after the steps and before any input changes. The recorded values are read
    at that same moment, as libcosim's observers read them.

    With ``nanosecond_time`` the FMUs get libcosim's time arithmetic: t_k as
    ``ns / 1e9`` and the step size as the difference of two such doubles, which
    is H give or take an ulp of t. (This matters: our FMUs split a step into
    ceil(H / h_int) substeps with a relative slack of 1e-12, and near t = 8 s an
    ulp of t is 1.8e-12 of H = 1 ms, so a step "of 1.0000000000018 ms" gets two
    RK4 substeps instead of one; in khelfi_traj_hgo60 that moves tau by 2e-6.)

    With ``initial_exchange=False`` nothing is exchanged in initialisation mode
    and the first step runs on inputs set to 0.0, as fmpy.ssp's ``simulate_ssp``
    does (the outputs at t0 are still read and recorded).

    Deliberately built on fmpy's ``FMU2Slave`` calls and the scenario alone (not
    on the master's internal call plans), so that it follows the master's
    algorithm without depending on how the master optimises its own exchange.
    """

    def __init__(self, scenario: Scenario, initial_exchange: bool = True, nanosecond_time: bool = False,
                 progress: bool = False):
        super().__init__(scenario, progress=progress)
        self.initial_exchange = initial_exchange
        self.nanosecond_time = nanosecond_time
        index = {n: i for i, n in enumerate(self.names)}
        variables = {n: scenario.instances[n].fmu.variables for n in self.names}
        outputs: dict[tuple[str, str], int] = {}
        for c in scenario.connections:
            outputs.setdefault((c.source, c.output), len(outputs))
        self._values = np.zeros(len(outputs))
        self._gets: dict[int, tuple[list[int], list[int]]] = {}
        for (inst, var), slot in outputs.items():
            vrs, slots = self._gets.setdefault(index[inst], ([], []))
            vrs.append(variables[inst][var].value_reference)
            slots.append(slot)
        self._sets: dict[int, tuple[list[int], list[int]]] = {}
        for c in scenario.connections:
            vrs, slots = self._sets.setdefault(index[c.target], ([], []))
            vrs.append(variables[c.target][c.input].value_reference)
            slots.append(outputs[(c.source, c.output)])
        self._records: list[tuple[int, list[int], list[int]]] = []
        for name in self.names:
            columns = [k for k, (inst, _) in enumerate(scenario.record) if inst == name]
            if columns:
                self._records.append((index[name], [variables[name][scenario.record[k][1]].value_reference
                                                    for k in columns], columns))

    def _get_outputs(self, time: float) -> None:
        for i, (vrs, slots) in self._gets.items():
            self._values[slots] = self._call(i, "fmi2GetReal", time, self.slaves[i].getReal, vrs)
        if not np.all(np.isfinite(self._values)):
            raise RunFailed(f"a connected output is {self._values[~np.isfinite(self._values)][0]} at "
                            f"t = {time:.6g} s: the run diverged", time)

    def _set_inputs(self, time: float) -> None:
        for i, (vrs, slots) in self._sets.items():
            self._call(i, "fmi2SetReal", time, self.slaves[i].setReal, vrs, self._values[slots].tolist())

    def _initialize(self) -> None:
        s = self.scenario
        if self.initial_exchange:
            super()._initialize()  # robofmu's feedthrough resolution = libcosim's fixed point at t0
        else:
            self._apply_parameters()
            for i, slave in enumerate(self.slaves):
                self._call(i, "fmi2EnterInitializationMode", s.start, slave.enterInitializationMode)
            for i, slave in enumerate(self.slaves):
                self._call(i, "fmi2ExitInitializationMode", s.start, slave.exitInitializationMode)
        self._get_outputs(s.start)
        if not self.initial_exchange:
            self._zero_inputs = True

    def _step(self, t: float, h: float) -> None:
        if self.nanosecond_time:
            # libcosim's time: an integer count of ns, converted as ns / 1e9 for fmi2DoStep, and
            # the step size passed is the difference of two such doubles (to_double_duration),
            # which differs from H by up to an ulp of t
            start, end = round(t * NANOSECONDS), round(t * NANOSECONDS) + round(h * NANOSECONDS)
            t, h = start / NANOSECONDS, end / NANOSECONDS - start / NANOSECONDS
        if getattr(self, "_zero_inputs", False):
            read, self._values = self._values, np.zeros_like(self._values)
            self._set_inputs(t)
            self._values, self._zero_inputs = read, False
        else:
            self._set_inputs(t)
        for i, slave in enumerate(self.slaves):
            self._call(i, "fmi2DoStep", t, slave.doStep, t, h)
        self._get_outputs(t + h)

    def run(self) -> pd.DataFrame:
        """A plain Python loop (speed is not the point here): instantiate, initialise,
        then step and record at every point, terminating and freeing also on failure."""
        s = self.scenario
        every = s.record_every
        n_rows = s.n_steps // every + 1
        data = np.empty((n_rows, len(self.columns)))
        times = s.start + s.step * np.arange(0, n_rows * every, every)
        rows = 0
        try:
            self._instantiate()
            self._initialize()
            self._record(data[0], s.start)
            rows = 1
            for k in range(s.n_steps):
                t = s.start + k * s.step
                self._step(t, s.step)
                if (k + 1) % every == 0:
                    self._record(data[rows], t + s.step)
                    rows += 1
        except RunFailed as failure:
            failure.partial = self._frame(times[:rows], data[:rows])
            raise
        finally:
            self.close()
        return self._frame(times, data)

    def _record(self, row: np.ndarray, time: float) -> None:
        for i, vrs, columns in self._records:
            row[columns] = self._call(i, "fmi2GetReal", time, self.slaves[i].getReal, vrs)
        if not np.all(np.isfinite(row)):
            k = int(np.flatnonzero(~np.isfinite(row))[0])
            raise RunFailed(f"{self.columns[k]} = {row[k]} at t = {time:.6g} s: the run diverged", time)


def simulate_once_per_step(scenario: Scenario, initial_exchange: bool = True,
                           nanosecond_time: bool | None = None) -> pd.DataFrame:
    """robofmu's master in libcosim's semantics; ``initial_exchange=False``: fmpy.ssp's.

    ``nanosecond_time`` (default: on for libcosim's semantics, off for fmpy's) passes
    the FMUs libcosim's times and step sizes (see :class:`OncePerStepExchange`)
    instead of t_k = start + k H and H.
    """
    if nanosecond_time is None:
        nanosecond_time = initial_exchange
    return OncePerStepExchange(scenario, initial_exchange=initial_exchange,
                               nanosecond_time=nanosecond_time).run()


if __name__ == "__main__":
    sys.exit(_worker(sys.argv[1:]))

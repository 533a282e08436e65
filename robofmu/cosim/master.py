"""The co-simulation master: the life cycle of one run.

A run of a scenario: the coupling algorithm states the exchange as a call plan
(:mod:`robofmu.cosim.coupling`); the master instantiates every FMU, sets up the experiment and
the scenario's parameters, enters initialisation mode, runs the plan's ``initialize`` phase,
exits, runs ``after_initialize``, records t0, then runs the plan's steps on a loop
(:mod:`robofmu.cosim.loops`: C by default, or the Python reference) in chunks of about 1 % of
the run (the progress bar moves between them), recording every m-th point and the last one,
and terminates and frees every instance, also when the run fails or is interrupted.

A failed FMI call or a non-finite value on the bus is a :class:`RunFailed` naming the FMU,
the variable or call, the time and the FMU's own message, with what was recorded until then;
a parameter the FMU rejects is an :class:`InvalidParameter` (a RunFailed) saying so. A signal
(Ctrl-C, SIGTERM) during the run is noted while the FMUs compute (an exception raised inside
an FMU's code would come back as an FMU error) and raised between chunks of steps as
:class:`RunInterrupted`, with the time reached and what was recorded
(:mod:`robofmu.cosim.lifetime`).

An FMU that asks to stop (fmi2Discard with fmi2Terminated, :mod:`robofmu.cosim.plan`) ends the
run cleanly at that time: the frame ends there and ``frame.attrs["stopped"]`` says who and when
(the CLI prints it as one note).

Recorded variables become columns of their FMI type, as fmpy's ``simulate_fmu`` records them
(:func:`robofmu.cosim.fmi_types.column`); a recorded independent variable (``time``) is the
communication time.
"""
from __future__ import annotations

import signal
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pandas as pd
from fmpy import extract
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)

from ..errors import RobofmuError
from . import lifetime
from .coupling import for_ordering
from .fmi_types import FAMILY, column
from .loops import FUNCTIONS, LoopFailure, LoopStopped, make_loop
from .plan import Clock
from .scenario import Scenario, check_inputs

STATUS = ["ok", "warning", "discard", "error", "fatal", "pending"]
fmi2LastSuccessfulTime = 2
# How an FMU's log message says that a parameter value was rejected (robofmu's FMUs write it,
# robofmu.authoring.robot_fmu; any FMU may).
INVALID_PARAMETER = "invalid parameter: "


class RunFailed(RobofmuError):
    """A run that diverged or whose FMU failed; ``partial`` holds what was recorded until then,
    ``warnings`` the FMUs' logged warnings (design conditions often say why a run diverged).
    ``diverged``: a value or state left the finite range (the master's check, or an FMU that
    says "diverged", as robofmu's do), rather than some other FMU error."""

    def __init__(self, message: str, time: float, partial: pd.DataFrame | None = None):
        super().__init__(message)
        self.time = time
        self.partial = partial
        self.warnings: list[str] = []

    @property
    def diverged(self) -> bool:
        return "diverged" in str(self)


class InvalidParameter(RunFailed):
    """An FMU rejected a parameter value (at initialisation): bad input, not a failed run."""

    diverged = False


class RunInterrupted(lifetime.Interrupted):
    """A run ended by a signal; ``time`` is the time reached, ``partial`` what was recorded."""

    def __init__(self, signum: int, time: float, stop: float, partial: pd.DataFrame | None = None):
        super().__init__(signum)
        self.time, self.stop, self.partial = time, stop, partial

    def __str__(self) -> str:
        return f"interrupted ({signal.Signals(self.signum).name}) at t = {self.time:.6g} s of {self.stop:g} s"


class _Log:
    """Collects the FMUs' log messages per instance (for error messages)."""

    def __init__(self):
        self.count = 0
        self.messages: dict[str, list[tuple[int, int, str]]] = {}

    def __call__(self, env, instance_name, status, category, message):
        name = instance_name.decode("utf-8", "replace") if instance_name else "?"
        text = message.decode("utf-8", "replace") if message else ""
        self.messages.setdefault(name, []).append((self.count, status, text))
        self.count += 1

    def warnings(self) -> list[str]:
        """Every warning the FMUs logged, as ``instance: message``."""
        return [f"{name}: {' '.join(text.removeprefix(name + ': ').split())}"
                for name, messages in self.messages.items() for _, status, text in messages if status == 1]

    def problem_since(self, name: str, mark: int) -> str:
        """The FMU's own warning/error messages logged since ``mark``, on one line.

        pythonfmu adds a generic "Fatal py exception encountered ..." line after
        the model's own message; it is left out when the model said more.
        """
        texts = [text for seq, status, text in self.messages.get(name, []) if seq >= mark and status >= 1]
        specific = [t for t in texts if not t.startswith("Fatal py exception encountered")]
        lines = [t.removeprefix(f"{name}: ") for t in (specific or texts)]
        return "; ".join(" ".join(t.split()) for t in lines)


class CoSimulation:
    """One run of a scenario with a coupling algorithm on a loop. Use :func:`simulate` unless
    you need the pieces.

    ``coupling``: an algorithm of :mod:`robofmu.cosim.coupling` (default: the scenario's
    ordering); ``loop``: "c", "python" or None (C if a compiler is there, else Python with a
    note); ``profile``: measure each FMU's FMI calls and the loop's own time.
    """

    def __init__(self, scenario: Scenario, coupling=None, loop: str | None = None, progress: bool = False,
                 profile: bool = False):
        check_inputs(scenario)
        self.scenario = scenario
        self.coupling = coupling or for_ordering(scenario.ordering)
        self.plan = self.coupling.plan(scenario)
        self.loop_name = loop
        self.progress = progress
        self.profile = profile
        self.names = list(scenario.instances)
        self.columns = [f"{inst}.{var}" for inst, var in scenario.record]
        self.stopped: tuple[str, float] | None = None     # (instance, time) of an FMU's request to stop
        check_step_sizes(scenario, self.plan.clock)
        self.log = _Log()
        self.loop = None
        self.seconds_in_loop = 0.0
        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = fmi2CallbackLoggerTYPE(self.log)
        from fmpy import calloc, free

        self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self.slaves: list[FMU2Slave] = []
        self._instantiated: list[FMU2Slave] = []
        self._scratch = ExitStack()      # the FMUs' unzip folder, for the duration of run()
        self._tmp = None

    # ----------------------------------------------------------------- pieces
    def _call(self, i: int, what: str, time: float, function, *args):
        """Call an FMU function through fmpy (outside the loop); an FMI error becomes RunFailed
        naming the instance, time and reason."""
        mark = self.log.count
        try:
            return function(*args)
        except FMICallException as error:
            raise self._failure(i, what, error.status, time, mark) from None

    def _failure(self, i: int, what: str, status: int, time: float, mark: int) -> RunFailed:
        name = self.names[i]
        reason = self.log.problem_since(name, mark) or "no message from the FMU"
        if reason.startswith(INVALID_PARAMETER):
            return InvalidParameter(f"{name}: {reason}", time)
        label = STATUS[status] if 0 <= status < len(STATUS) else f"{status} (illegal)"
        return RunFailed(f"{name}: {what} failed with status {label} at t = {time:.6g} s: {reason}", time)

    def _loop_failure(self, failure: LoopFailure, mark: int) -> RunFailed:
        if failure.kind is None:
            slot = failure.slot
            name = self.plan.slot_names[slot] if 0 <= slot < self.plan.n_slots else f"slot {slot}"
            return RunFailed(f"{name} = {self.loop.bus[slot]} at t = {failure.time:.6g} s: the run diverged",
                             failure.time)
        if failure.unsupported:
            return RunFailed(f"{self.plan.algorithm} plan: action kind {failure.kind!r} is not supported by "
                             f"the {self.loop_name} loop", failure.time)
        return self._failure(failure.instance, FUNCTIONS.get(failure.kind, str(failure.kind)), failure.status,
                             failure.time, mark)

    def _execute(self, phase: str, time: float) -> None:
        mark = self.log.count
        try:
            self.loop.execute(phase, time)
        except LoopFailure as failure:
            raise self._loop_failure(failure, mark) from None

    def _instantiate(self) -> None:
        s = self.scenario
        unzipped: dict[Path, str] = {}
        for i, name in enumerate(self.names):
            inst = s.instances[name]
            path = inst.fmu.path
            if path not in unzipped:
                unzipped[path] = extract(str(path), unzipdir=str(Path(self._tmp) / f"{len(unzipped)}"))
            md = inst.fmu.model_description
            try:
                slave = FMU2Slave(guid=md.guid, unzipDirectory=unzipped[path],
                                  modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
            except Exception as error:    # the binary does not load (a missing library, wrong architecture)
                raise RunFailed(f"{name}: cannot load {path.name}'s binary: {' '.join(str(error).split())}",
                                s.start) from None
            self.slaves.append(slave)
            mark = self.log.count
            try:
                self._call(i, "fmi2Instantiate", s.start, slave.instantiate, False, self._callbacks, False)
            except RunFailed:
                raise
            except Exception:             # fmpy: "Failed to instantiate model" (fmi2Instantiate returned NULL)
                reason = self.log.problem_since(name, mark) or "no message from the FMU"
                raise RunFailed(f"{name}: fmi2Instantiate of {path.name} returned no instance: {reason}",
                                s.start) from None
            self._instantiated.append(slave)
        self.loop_name, self.loop = make_loop(self.loop_name, self.plan, self.slaves, s.start, s.step,
                                              s.record_every, self.profile)

    def _apply_parameters(self) -> None:
        """fmi2SetupExperiment and the scenario's parameter values, for every instance."""
        s = self.scenario
        for i, name in enumerate(self.names):
            inst, slave = s.instances[name], self.slaves[i]
            self._call(i, "fmi2SetupExperiment", s.start, slave.setupExperiment, None, s.start, s.stop)
            for family in ("Real", "Integer", "Boolean", "String"):
                values = inst.parameters_of(*(t for t, f in FAMILY.items() if f == family))
                if values:
                    # fmpy's set* convert the Python values (setString encodes str itself)
                    vrs = [inst.fmu.variables[n].value_reference for n in values]
                    self._call(i, "setting parameters", s.start, getattr(slave, f"set{family}"), vrs,
                               list(values.values()))

    def _initialize(self) -> None:
        s = self.scenario
        self._apply_parameters()
        for i, slave in enumerate(self.slaves):
            self._call(i, "fmi2EnterInitializationMode", s.start, slave.enterInitializationMode)
        self._execute("initialize", s.start)
        for i, slave in enumerate(self.slaves):
            self._call(i, "fmi2ExitInitializationMode", s.start, slave.exitInitializationMode)
        self._execute("after_initialize", s.start)
        self._execute("record", s.start)
        self._check_bus(s.start)

    def _check_bus(self, time: float) -> None:
        finite = np.isfinite(self.loop.bus[:self.plan.n_slots])
        if not finite.all():
            slot = int(np.flatnonzero(~finite)[0])
            raise self._loop_failure(LoopFailure(time, None, slot=slot), self.log.count)

    # -------------------------------------------------------------------- run
    def run(self) -> pd.DataFrame:
        """Run the scenario; the frame has ``time`` then the recorded variables, and
        ``frame.attrs["warnings"]`` (the coupling algorithm's, e.g. an FMU that cannot interpolate
        its inputs, then the FMUs' logged warnings), ``frame.attrs["loop"]``,
        ``frame.attrs["stopped"]`` (None, or the instance that asked to stop and the time the run
        ended) and, when profiling, ``frame.attrs["profile"]`` (:meth:`profile_rows`)."""
        s = self.scenario
        n_steps = s.n_steps
        every = s.record_every
        # every m-th point, and the last one when m does not divide the steps
        points = np.arange(0, n_steps + 1, every)
        if points[-1] != n_steps:
            points = np.append(points, n_steps)
        data = np.empty((len(points) + 1, len(self.plan.record_slots)))   # + 1: the point where an FMU stops
        times = s.start + s.step * points
        rows = 0
        reached = s.start
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=n_steps, unit="step", desc=s.label, leave=False, mininterval=0.5)
        # every FMU call, also terminating and freeing them, in one deferred section: a signal
        # is raised between chunks of steps (or when the section ends), never inside an FMU
        with lifetime.deferred():
            try:
                self._tmp = self._scratch.enter_context(lifetime.scratch_dir("run"))
                self._instantiate()
                self._initialize()
                data[0] = self.loop.bus[list(self.plan.record_slots)]
                rows = 1
                chunk = max(1, n_steps // 100)
                self.loop.reset_profile()
                started = time.perf_counter()
                for begin in range(0, n_steps, chunk):
                    end = min(n_steps, begin + chunk)
                    mark = self.log.count
                    try:
                        rows = self.loop.run_steps(begin, end, data, rows)
                    except LoopStopped as stop:
                        rows = stop.rows
                        times = np.append(times[:rows - 1], self._stop_time(stop))
                        break
                    except LoopFailure as failure:
                        rows = self.loop.rows
                        raise self._loop_failure(failure, mark) from None
                    reached = s.start + s.step * end
                    lifetime.check()
                    if bar is not None:
                        bar.update(end - begin)
                if self.stopped is None and rows < len(points):       # the last point, not a multiple of m
                    self._execute("record", reached)
                    self._check_bus(reached)
                    data[rows] = self.loop.bus[list(self.plan.record_slots)]
                    rows += 1
                self.seconds_in_loop = time.perf_counter() - started
            except RunFailed as failure:
                signum = lifetime.take()
                if signum is not None:        # the FMU failed because of the interrupt
                    raise RunInterrupted(signum, reached, s.stop, self._frame(times[:rows], data[:rows])) from None
                failure.partial = self._frame(times[:rows], data[:rows])
                failure.warnings = self.log.warnings()
                raise
            except KeyboardInterrupt as interrupt:
                lifetime.take()
                raise RunInterrupted(getattr(interrupt, "signum", signal.SIGINT), reached, s.stop,
                                     self._frame(times[:rows], data[:rows])) from None
            finally:
                if bar is not None:
                    bar.close()
                self.close()
        frame = self._frame(times[:rows], data[:rows])
        frame.attrs["warnings"] = list(self.plan.notes.get("warnings", ())) + self.log.warnings()
        frame.attrs["loop"] = self.loop_name
        frame.attrs["stopped"] = self.stopped
        if self.profile:
            frame.attrs["profile"] = self.profile_rows()
        return frame

    def _stop_time(self, stop: LoopStopped) -> float:
        """The time the run ends when an FMU asked to stop in the step ending at ``stop.time``: the
        FMU's last successful time (fmi2LastSuccessfulTime, as fmpy records it) when that lies
        inside the step, else the communication point (on the master's time grid)."""
        s = self.scenario
        point = s.start + s.step * round((stop.time - s.start) / s.step)
        try:
            last = self.slaves[stop.instance].getRealStatus(fmi2LastSuccessfulTime)
        except Exception:            # the FMU does not say (fmi2GetRealStatus is optional)
            last = point
        ended = last if point - s.step < last < point else point
        self.stopped = (self.names[stop.instance], float(ended))
        return ended

    def profile_rows(self) -> list[dict]:
        """Where a step's time went (after a run with ``profile=True``): each FMU's FMI calls (get,
        set, doStep, with the model arithmetic inside them), the master's own time between those
        calls (measured by the loop), and the whole loop as timed from outside ("loop")."""
        steps = max(1, self.scenario.n_steps)
        parts = list(zip(self.names, self.loop.seconds_in_fmu)) + [("master", self.loop.seconds_in_master)]
        total = max(self.seconds_in_loop, 1e-12)
        return [{"part": part, "seconds": seconds, "us_per_step": seconds / steps * 1e6, "share": seconds / total}
                for part, seconds in parts + [("loop", self.seconds_in_loop)]]

    def _frame(self, times: np.ndarray, data: np.ndarray) -> pd.DataFrame:
        return recorded_frame(self.scenario, times, data, self.loop.text if self.loop is not None else None)

    def close(self) -> None:
        """Terminate and free every instance that was created (also after a failure)."""
        for slave in self._instantiated:
            try:
                slave.terminate()
            except Exception:
                pass  # an instance in error state may refuse to terminate; it is still freed
            try:
                slave.freeInstance()
            except Exception:
                pass
        self._instantiated = []
        self._scratch.close()


def recorded_frame(scenario: Scenario, times: np.ndarray, data: np.ndarray, text=None) -> pd.DataFrame:
    """``time``, then the recorded variables as columns of their FMI types; ``data`` holds
    ``scenario.fmu_record`` (the record without independent variables, which are the time) as
    bus values, String ones as ids of the executor's texts (``text``)."""
    index = {item: k for k, item in enumerate(scenario.fmu_record)}
    columns = {"time": times}
    for inst, var in scenario.record:
        variable = scenario.variable(inst, var)
        columns[f"{inst}.{var}"] = times.copy() if variable.is_time else \
            column(variable.type, data[:, index[(inst, var)]], text)
    return pd.DataFrame(columns)


def check_step_sizes(scenario: Scenario, clock) -> None:
    """An FMU that cannot handle a variable communication step size must get the same step every
    time: under the nanosecond clock (libcosim's arithmetic) the step size passed varies by
    rounding, which such an FMU is refused for, in one line."""
    fixed = [name for name, inst in scenario.instances.items()
             if inst.fmu.model_description.coSimulation.canHandleVariableCommunicationStepSize is False]
    if not fixed or clock != Clock.NANOSECONDS:
        return
    k = np.arange(scenario.n_steps, dtype=np.float64)
    t_ns = np.rint((scenario.start + k * scenario.step) * 1e9)
    sizes = np.unique((t_ns + np.rint(scenario.step * 1e9)) / 1e9 - t_ns / 1e9)
    if len(sizes) > 1:
        raise RobofmuError(f"{scenario.label}: fmus.{fixed[0]}: {scenario.instances[fixed[0]].fmu.path.name} cannot "
                           "handle a variable communication step size (canHandleVariableCommunicationStepSize="
                           f"false), and libcosim's nanosecond clock passes steps of {sizes[0]!r} to {sizes[-1]!r} s "
                           f"for H = {scenario.step:g} s: run it with robofmu's own orderings")


def simulate(scenario: Scenario, coupling=None, loop: str | None = None, progress: bool = False,
             profile: bool = False) -> pd.DataFrame:
    """Run a loaded scenario; returns the recorded variables over time (column ``time`` first)."""
    return CoSimulation(scenario, coupling=coupling, loop=loop, progress=progress, profile=profile).run()

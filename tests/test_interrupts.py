"""Interrupts (issue 13): SIGINT, SIGTERM and SIGKILL of `robofmu run` and of a `robofmu sweep`
with two workers leave no process behind, no partial or temporary file, and the same command
afterwards gives the result an uninterrupted one gives (a sweep resumes: it reuses the runs that
finished). Real processes and real signals: the only way to test what a signal does."""
import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from robofmu.cosim.atomic import STALE_SECONDS
from robofmu.cosim.results import read_result
from robofmu.study.sweep import read_metrics

REPO = Path(__file__).resolve().parent.parent
ROO = REPO / "scenarios" / "khelfi_p2p_roo.toml"
# a sweep of 4 runs of 1 s: one long (H = 20 us, 50000 steps, about 2 s; at 10000 steps the
# faster holds' FMUs once finished it before the signal came), three short; the signal comes
# when the first short one has finished, while the long one runs
LONG_STEP = 2e-5
SWEEP = ["--steps", f"{LONG_STEP},1e-2,2e-2,5e-2", "--stop", "1", "--workers", "2"]
METRICS = ["key", "status", "rate", "floor", "iae", "theory_rho"]


def start(args, cwd, tmp, mark):
    """``python -m robofmu ARGS`` in a process group of its own, with a private temporary folder
    and an environment mark that every process it starts inherits."""
    env = {**os.environ, "TMPDIR": str(tmp), "ROBOFMU_TEST_MARK": mark}
    return subprocess.Popen([sys.executable, "-m", "robofmu", *map(str, args)], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def marked(mark: str) -> list[int]:
    """Live processes carrying the mark (zombies and our own excluded)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if f"ROBOFMU_TEST_MARK={mark}".encode() in (entry / "environ").read_bytes().split(b"\0") \
                    and "State:\tZ" not in (entry / "status").read_text():
                found.append(int(entry.name))
        except OSError:
            pass
    return found


def wait_for(condition, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def leftovers(*folders: Path) -> list[str]:
    """Temporary and partial files: robofmu's scratch folders, .tmp files, partial results."""
    found = []
    for folder in folders:
        for path in folder.rglob("*"):
            name = path.name
            if (name.startswith("robofmu_") or name.endswith((".tmp", ".part")) or ".INTERRUPTED." in name
                    or (name.endswith(".FAILED.csv") and "runs" not in path.parts)):
                found.append(str(path.relative_to(folder)))
    return found


@pytest.fixture(scope="module")
def reference_run(fmu_dir, tmp_path_factory):
    """The run's result without an interrupt (bytes)."""
    out = tmp_path_factory.mktemp("uninterrupted") / "r.csv"
    assert subprocess.run([sys.executable, "-m", "robofmu", "run", ROO, "--stop", "0.5", "--out", out,
                           "--fmus", fmu_dir], capture_output=True).returncode == 0
    return out.read_bytes()


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_an_interrupted_run_leaves_nothing_and_runs_again(fmu_dir, tmp_path, reference_run, signum):
    tmp, mark = tmp_path / "tmp", uuid.uuid4().hex
    tmp.mkdir()
    run = start(["run", ROO, "--stop", "300", "--out", "r.csv", "--fmus", fmu_dir], tmp_path, tmp, mark)
    # stepping: the run's scratch folder exists, and a moment later the FMUs are instantiated
    wait_for(lambda: any(tmp.glob("robofmu_run_*")), 30, "the run to start")
    time.sleep(1.0)
    os.kill(run.pid, signum)
    stdout, stderr = run.communicate(timeout=30)
    assert run.returncode == (-9 if signum == signal.SIGKILL else 128 + signum), stderr
    if signum != signal.SIGKILL:
        name = signal.Signals(signum).name
        line = stderr.strip()
        assert "\n" not in line and "Traceback" not in stderr
        assert line.startswith(f"robofmu run: interrupted ({name}) at t = ") and line.endswith(
            " s of 300 s; no result written"), line
        assert leftovers(tmp_path) == []
    assert marked(mark) == []                                    # no process left behind
    assert not (tmp_path / "r.csv").exists() and not (tmp_path / "r.FAILED.csv").exists()
    # the same command afterwards: it removes what a SIGKILL left and writes the right result
    again = subprocess.run([sys.executable, "-m", "robofmu", "run", ROO, "--stop", "0.5", "--out", "r.csv",
                            "--fmus", fmu_dir], cwd=tmp_path, capture_output=True, text=True,
                           env={**os.environ, "TMPDIR": str(tmp)})
    assert again.returncode == 0, again.stderr
    assert (tmp_path / "r.csv").read_bytes() == reference_run
    assert leftovers(tmp_path) == []


@pytest.fixture(scope="module")
def reference_sweep(fmu_dir, tmp_path_factory):
    from robofmu.cli import main

    out = tmp_path_factory.mktemp("sweep_reference")
    assert main(["sweep", str(ROO), *SWEEP, "--out", str(out), "--fmus", str(fmu_dir)]) == 0
    return read_metrics(out)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_an_interrupted_sweep_leaves_no_worker_and_resumes(fmu_dir, tmp_path, reference_sweep, signum):
    """The signal goes to the parent only (kill PID, as `kill -TERM $!` does): the workers must
    not outlive it, nor keep its stdout open (a `| tee` would hang)."""
    tmp, mark, out = tmp_path / "tmp", uuid.uuid4().hex, tmp_path / "sweep"
    tmp.mkdir()
    sweep = start(["sweep", ROO, *SWEEP, "--out", out, "--fmus", fmu_dir], tmp_path, tmp, mark)
    wait_for(lambda: len(marked(mark)) >= 3, 30, "the workers to start")
    wait_for(lambda: len(list((out / "runs").glob("*.json"))) >= 1, 60, "a first finished run")
    os.kill(sweep.pid, signum)
    stdout, stderr = sweep.communicate(timeout=30)        # returns only when no worker holds the pipes
    assert sweep.returncode == (-9 if signum == signal.SIGKILL else 128 + signum), stderr
    if signum != signal.SIGKILL:
        assert "Traceback" not in stderr and stderr.strip().splitlines()[-1].startswith(
            "robofmu sweep: interrupted; the finished runs are kept in")
    wait_for(lambda: marked(mark) == [], 15, "the workers to end")
    left = leftovers(tmp_path)
    if signum == signal.SIGKILL:
        # A parent killed between the link and the rename of an atomic write (a window of two
        # system calls that no process can close against SIGKILL) leaves that write's named
        # temporary file; the next write there removes it once stale. Nothing else may be left.
        in_flight = [name for name in left if re.fullmatch(r"(.*/)?\.[^/]+\.[0-9a-f]{8}\.tmp", name)]
        left = [name for name in left if name not in in_flight]
        if in_flight:
            time.sleep(STALE_SECONDS)
    assert left == [], left                                # also after SIGKILL: the workers clean up
    finished = [json.loads(p.read_text()) for p in (out / "runs").glob("*.json")]
    for row in finished:                                   # whatever finished is complete
        assert read_result(out / row["run_csv"])["time"].iloc[-1] == pytest.approx(1.0)
    assert len(finished) < 4 and not any(row["step"] == LONG_STEP for row in finished)
    resumed = subprocess.run([sys.executable, "-m", "robofmu", "sweep", ROO, *SWEEP, "--out", out, "--fmus", fmu_dir],
                             capture_output=True, text=True, env={**os.environ, "TMPDIR": str(tmp)})
    assert resumed.returncode == 0, resumed.stderr
    assert f"({4 - len(finished)} executed, {len(finished)} reused" in resumed.stdout
    metrics = read_metrics(out)
    assert metrics[METRICS].equals(reference_sweep[METRICS])
    assert leftovers(tmp_path) == []


# An interrupt raised inside a weakref callback (or a __del__), e.g. while an import runs, is
# "ignored" by Python: printed with a traceback and lost. Seen once in a sweep's worker.
_LOST_IN_A_CALLBACK = """
import os, sys, time, weakref
from robofmu.cosim import lifetime, parallel
{setup}
class Thing:
    pass
thing = Thing()
def callback(ref):
    raise lifetime.Interrupted(15)
ref = weakref.ref(thing, callback)
try:
    del thing
    time.sleep(2)
    print("lost")
except lifetime.Interrupted as interrupt:
    print("raised", interrupt.signum)
"""


@pytest.mark.parametrize("where, setup, status, printed", [
    ("the CLI's process", "lifetime.install()", 0, "raised 15"),
    ("a sweep's worker", "parallel._worker_init(None, os.getppid())", 143, ""),
])
def test_an_interrupt_raised_where_python_cannot_raise_is_not_lost(where, setup, status, printed):
    child = subprocess.run([sys.executable, "-c", _LOST_IN_A_CALLBACK.format(setup=setup)],
                           capture_output=True, text=True, timeout=60)
    assert (child.returncode, child.stdout.strip()) == (status, printed), (where, child.stderr)
    assert "Exception ignored" not in child.stderr and "Traceback" not in child.stderr, child.stderr

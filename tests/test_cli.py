"""The command line: one-line errors with exit 2, summaries, compare exit codes, scenarios by name,
the FMU folder rule, the version."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SCENARIO = REPO / "scenarios" / "khelfi_p2p_roo.toml"


def robofmu(*args, cwd=None):
    result = subprocess.run([sys.executable, "-m", "robofmu.cli", *map(str, args)], capture_output=True,
                            text=True, cwd=cwd)
    return result.returncode, result.stdout, result.stderr


@pytest.fixture(scope="module")
def two_runs(fmu_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli")
    a, b = out / "a.csv", out / "b.csv"
    code, stdout, stderr = robofmu("run", SCENARIO, "--stop", "0.2", "--out", a, "--fmus", fmu_dir)
    assert code == 0, stderr
    assert "200 steps of 0.001 s (gauss-seidel) to t = 0.2 s" in stdout and str(a) in stdout
    code, _, stderr = robofmu("run", SCENARIO, "--stop", "0.2", "--step", "2e-3", "--ordering", "jacobi",
                              "--set", "observer.N=[-60,-60]", "--out", b, "--fmus", fmu_dir)
    assert code == 0, stderr
    return a, b


def test_compare_exit_codes(two_runs):
    a, b = two_runs
    code, stdout, _ = robofmu("compare", a, a)
    assert code == 0 and "within tolerance" in stdout and "plant.q[1]" in stdout
    code, stdout, _ = robofmu("compare", b, a, "--signals", "plant.q[1],plant.q[2]")
    assert code == 1 and "NOT within" in stdout and "2 of 2 signals fail: plant.q[1], plant.q[2]" in stdout
    code, stdout, _ = robofmu("compare", b, a, "--signals", "reference.q_ref[1]", "--atol", "1e-12")
    assert code == 0  # the set-point is identical on both grids (b is interpolated onto a's)


@pytest.mark.parametrize("args, message", [
    (("compare", "missing.csv", "other.csv"), "missing.csv: result file not found"),
    (("run", "nope.toml"), "nope.toml: scenario file not found"),
    (("run", SCENARIO, "--stop", "0.0105"), "is not a whole multiple of the step"),
    (("run", SCENARIO, "--set", "observer.N=abc"), "--set observer.N: expected a finite number"),
    (("run", SCENARIO, "--set", "observer.R2=[1,0]", "--stop", "0.01"), "R2[2]"),
])
def test_bad_input_is_one_line_and_exit_2(fmu_dir, tmp_path, args, message):
    code, stdout, stderr = robofmu(*args, "--fmus", fmu_dir) if args[0] == "run" else robofmu(*args)
    assert code == 2
    assert stderr.startswith("robofmu: error: ") and message in stderr
    assert len(stderr.strip().splitlines()) == 1, stderr
    assert "Traceback" not in stderr


def test_compare_without_common_signals_is_exit_2(tmp_path, two_runs):
    other = tmp_path / "other.csv"
    other.write_text('"time","x"\n0.0,1.0\n1.0,2.0\n')
    code, _, stderr = robofmu("compare", two_runs[0], other)
    assert code == 2 and "no signal in common" in stderr


def test_failed_run_writes_a_failed_file(fmu_dir, tmp_path):
    out = tmp_path / "run.csv"
    code, _, stderr = robofmu("run", SCENARIO, "--stop", "0.5", "--set", "controller.Kp=[1e9,1e9]",
                              "--set", "controller.Kv=[0,0]", "--out", out, "--fmus", fmu_dir)
    assert code == 2 and "run failed" in stderr and "diverged" in stderr
    assert not out.exists()
    assert (tmp_path / "run.FAILED.csv").is_file() and "run.FAILED.csv" in stderr


def test_plot_writes_png(two_runs, tmp_path):
    out = tmp_path / "fig.png"
    code, _, stderr = robofmu("plot", *two_runs, "--signals", "observer.dq_hat[1],plant.q[2]",
                              "--out", out)
    assert code == 0, stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    code, _, stderr = robofmu("plot", two_runs[0], "--signals", "plant.nope", "--out", out)
    assert code == 2 and "no signal plant.nope" in stderr


def _profile(fmu_dir, out, loop):
    code, stdout, stderr = robofmu("run", SCENARIO, "--stop", "1.0", "--profile", "--loop", loop, "--out", out,
                                   "--fmus", fmu_dir)
    assert code == 0, stderr
    assert f"({loop} loop;" in stdout
    lines = stdout.splitlines()[2:]
    return {line.split()[0]: float(line.split()[1]) for line in lines}     # us/step


def test_profile_measures_every_fmu_and_the_master_separately(fmu_dir, tmp_path):
    """Each FMU's FMI calls and the master's own time between them are measured inside the loop;
    the whole loop is timed from outside. The parts must account for the whole (they are not
    defined as its remainder), and the Python loop's own share must show as larger."""
    profiles = {loop: _profile(fmu_dir, tmp_path / f"{loop}.csv", loop) for loop in ("c", "python")}
    for loop, parts in profiles.items():
        assert set(parts) == {"reference", "plant", "observer", "controller", "master", "loop"}, loop
        measured = sum(v for k, v in parts.items() if k != "loop")
        assert 0.9 * parts["loop"] <= measured <= 1.001 * parts["loop"], (loop, parts)
        assert parts["master"] > 0
        assert parts["observer"] > parts["reference"]  # the observer integrates, the reference only evaluates
    assert profiles["python"]["master"] > 3 * profiles["c"]["master"], profiles


def test_loop_python_and_c_write_the_same_bytes(fmu_dir, tmp_path):
    outs = {}
    for loop in ("c", "python"):
        outs[loop] = tmp_path / f"{loop}.csv"
        code, stdout, stderr = robofmu("run", SCENARIO, "--stop", "1", "--loop", loop, "--out", outs[loop],
                                       "--fmus", fmu_dir)
        assert code == 0, stderr
    assert outs["c"].read_bytes() == outs["python"].read_bytes()
    assert len(outs["c"].read_bytes().splitlines()) == 1002


def test_version_and_python_dash_m(tmp_path):
    from robofmu import __version__

    for command in ([sys.executable, "-m", "robofmu", "--version"], [sys.executable, "-m", "robofmu.cli", "--version"]):
        result = subprocess.run(command, capture_output=True, text=True, cwd=tmp_path)
        assert result.returncode == 0 and result.stdout.strip() == f"robofmu {__version__}", result


def test_shipped_scenarios_are_listed_and_run_by_name(fmu_dir, tmp_path):
    code, stdout, _ = robofmu("scenarios")
    lines = dict(line.split(None, 1) for line in stdout.splitlines())
    assert sorted(lines) == sorted(p.stem for p in (REPO / "scenarios").glob("*.toml"))
    assert lines["khelfi_p2p_roo"].strip() == ("Point-to-point PD control with gravity compensation, "
                                                "reduced-order observer N = -30 (Khelfi 1996).")
    out = tmp_path / "r.csv"
    code, stdout, stderr = robofmu("run", "khelfi_p2p_roo", "--stop", "0.1", "--out", out, "--fmus", fmu_dir,
                                   cwd=tmp_path)
    assert code == 0, stderr
    by_path = tmp_path / "p.csv"
    assert robofmu("run", SCENARIO, "--stop", "0.1", "--out", by_path, "--fmus", fmu_dir)[0] == 0
    assert out.read_bytes() == by_path.read_bytes()
    code, _, stderr = robofmu("run", "khelfi_nope", cwd=tmp_path)
    assert code == 2 and "khelfi_nope: no scenario file and no shipped scenario" in stderr
    assert len(stderr.strip().splitlines()) == 1


def test_one_fmu_folder_rule(fmu_dir, tmp_path, monkeypatch):
    """--fmus if given; else ./fmus if it exists; else the user cache. A run uses ./fmus as is."""
    from robofmu.locations import default_fmu_dir

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert default_fmu_dir() == tmp_path / "cache" / "robofmu" / "fmus"
    shutil.copytree(fmu_dir, tmp_path / "fmus")
    assert default_fmu_dir() == Path("fmus")
    code, stdout, stderr = robofmu("run", "khelfi_p2p_roo", "--stop", "0.01", "--out", "r.csv", cwd=tmp_path)
    assert code == 0 and "building" not in stderr, stderr
    assert not (tmp_path / "cache" / "robofmu" / "fmus").exists()     # (the cache holds the compiled C loop)
    for command in ("run", "build", "export-ssp", "sweep", "figures", "bench"):
        help_text = " ".join(robofmu(command, "--help")[1].split())
        assert "./fmus" in help_text or "FMU folder rule" in help_text, command
    assert "$XDG_CACHE_HOME/robofmu/fmus" in " ".join(robofmu("--help")[1].split())


def test_run_keeps_the_fmus_warnings_on_the_frame(fmu_dir):
    import robofmu as api

    frame = api.run("humaloja_vdc2", stop=0.01, settings={"controller.k": [50.0, 50.0]}, fmu_dir=fmu_dir, build=False)
    assert any("Lemma 5.2" in w for w in frame.attrs["warnings"]) and frame.attrs["loop"] == "c"
    code, _, stderr = robofmu("run", "humaloja_vdc2", "--stop", "0.01", "--set", "controller.k=[50,50]",
                              "--out", Path(fmu_dir).parent / "w.csv", "--fmus", fmu_dir)
    assert code == 0 and "robofmu: warning: controller: design condition violated: Lemma 5.2" in stderr


def test_a_dask_scheduler_without_dask_is_one_line_naming_the_extra(fmu_dir, tmp_path, monkeypatch):
    import robofmu as api

    monkeypatch.setitem(sys.modules, "distributed", None)          # as if robofmu[dask] were not installed
    with pytest.raises(api.RobofmuError, match=r"pip install 'robofmu\[dask\]'"):
        api.sweep(["khelfi_p2p_roo"], [1e-2], stop=0.1, out=tmp_path, scheduler="tcp://127.0.0.1:1", fmu_dir=fmu_dir)


def test_bench_builds_every_fmu_it_runs_on_a_fresh_machine(tmp_path):
    """From an empty folder with an empty user cache (a fresh machine): the bench builds the
    Khelfi and the VDC chains' FMUs itself (it once built only the Khelfi ones and stopped at
    the VDC chains with "unknown FMU 'VDCRobot2'"). Short stops: the numbers are not the point."""
    import os

    work = tmp_path / "empty"
    work.mkdir()
    child = subprocess.run([sys.executable, "-m", "robofmu", "bench", "--stop", "0.1", "--vdc-stop", "0.02"],
                           cwd=work, capture_output=True, text=True,
                           env={**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache")}, timeout=600)
    assert child.returncode == 0, child.stderr[-2000:]
    assert "humaloja_vdc2 / khelfi_p2p_roo per step" in child.stdout
    for links in (2, 4):
        assert f"humaloja_vdc{links} (0.02 s) against scenarios/reference/humaloja_vdc{links}.csv" in child.stdout
    assert sorted(p.stem for p in (tmp_path / "cache" / "robofmu" / "fmus").glob("VDCRobot*.fmu")) == [
        "VDCRobot16", "VDCRobot2", "VDCRobot4", "VDCRobot8"]

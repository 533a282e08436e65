"""The FMUs in a C host: tests/c_host/fmi_host.c, compiled here, loads two different FMUs
without LD_PRELOAD or a Python of its own, instantiates, steps and frees them three times,
unloads and reloads one, and exits cleanly -- also under valgrind (no invalid read or write:
pythonfmu's exit-time use of its freed PyState is what the shim prevents)."""
import os
import re
import shutil
import subprocess
from pathlib import Path

import fmpy
import pytest

HERE = Path(__file__).parent / "c_host"
STEPS, H = 10, 1e-3
MODELS = ("Reference", "BN2DoF")


@pytest.fixture(scope="module")
def host(tmp_path_factory):
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        pytest.skip("no C compiler (cc) to build the C host")
    program = tmp_path_factory.mktemp("c_host") / "fmi_host"
    subprocess.run([compiler, "-std=c99", "-Wall", "-Wextra", "-Werror", "-O1", "-g", "-o", str(program),
                    str(HERE / "fmi_host.c"), "-ldl"], check=True)
    return program


@pytest.fixture(scope="module")
def fmus(fmu_dir, tmp_path_factory):
    """Per model: (extracted folder, GUID, value reference and name of its first output)."""
    root = tmp_path_factory.mktemp("c_host_fmus")
    found = {}
    for name in MODELS:
        md = fmpy.read_model_description(str(fmu_dir / f"{name}.fmu"))
        output = next(v for v in md.modelVariables if v.causality == "output")
        found[name] = (fmpy.extract(str(fmu_dir / f"{name}.fmu"), unzipdir=str(root / name)), md.guid,
                       output.valueReference, output.name)
    return found


def host_environment(**extra) -> dict:
    """The test's environment without anything that would give the host a Python."""
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "PYTHONPATH", "PYTHONHOME")}
    env.update(extra)
    return env


def arguments(fmus, guid=None) -> list[str]:
    args = [str(STEPS), repr(H)]
    for name, (folder, md_guid, vr, _) in fmus.items():
        args += [folder, name, guid or md_guid, str(vr)]
    return args


def test_two_fmus_three_rounds_a_reload_and_a_clean_exit(host, fmus, fmu_dir):
    run = subprocess.run([str(host), *arguments(fmus)], capture_output=True, text=True, timeout=120,
                         env=host_environment())
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.stdout.rstrip().endswith("done")
    values = re.findall(r"^round (\d) (\w+) (\S+) (\S+)$", run.stdout, re.MULTILINE)
    assert len(values) == 4 * len(MODELS)
    for name, (_, _, _, output) in fmus.items():
        theirs = {float(v) for r, n, t, v in values if n == name}
        assert len(theirs) == 1, f"{name}: every round gives the same value: {theirs}"
        ours = fmpy.simulate_fmu(str(fmu_dir / f"{name}.fmu"), stop_time=STEPS * H, output_interval=H,
                                 output=[output])
        assert theirs == {float(ours[output][-1])}, name          # bit-identical to fmpy's run


def test_a_wrong_guid_is_refused_at_instantiation(host, fmus):
    run = subprocess.run([str(host), *arguments(fmus, guid="{00000000-0000-0000-0000-000000000000}")],
                         capture_output=True, text=True, timeout=60, env=host_environment())
    assert run.returncode == 3, run.stdout + run.stderr        # fmi2Instantiate returned NULL
    assert 'GUID "{00000000-0000-0000-0000-000000000000}" does not match' in run.stdout
    assert f'built for "{fmus["Reference"][1]}"' in run.stdout


def test_a_missing_libpython_is_one_clear_message(host, fmus):
    run = subprocess.run([str(host), *arguments(fmus)], capture_output=True, text=True, timeout=60,
                         env=host_environment(ROBOFMU_LIBPYTHON="/nonexistent/libpython3.so"))
    assert run.returncode == 3
    assert "this host has no Python and /nonexistent/libpython3.so cannot be loaded" in run.stdout
    assert "set ROBOFMU_LIBPYTHON" in run.stdout


def under_valgrind(command: list[str], env: dict) -> subprocess.CompletedProcess:
    """``command`` under memcheck; fails the test on any invalid read, write or free.

    (memcheck also reports uses of uninitialised values inside CPython's eval loop and garbage
    collector; they are CPython's, with or without robofmu, and not asserted on.)"""
    valgrind = shutil.which("valgrind")
    if valgrind is None:
        pytest.skip("valgrind is not installed (apt-get install valgrind)")
    env = {**env, "PYTHONMALLOC": "malloc"}                     # CPython's own allocator fools memcheck
    run = subprocess.run([valgrind, f"--suppressions={HERE / 'valgrind.supp'}", *command],
                         capture_output=True, text=True, timeout=300, env=env)
    invalid = re.findall(r"^==\d+== (Invalid (?:read|write|free)[^\n]*)", run.stderr, re.MULTILINE)
    assert invalid == [], "\n".join(run.stderr.splitlines()[-60:])
    assert "ERROR SUMMARY" in run.stderr and run.returncode == 0, run.stdout + run.stderr[-3000:]
    return run


def test_a_c_host_under_valgrind_has_no_invalid_access(host, fmus):
    run = under_valgrind([str(host), *arguments(fmus)], host_environment())
    assert run.stdout.rstrip().endswith("done")


def test_a_python_host_under_valgrind_has_no_invalid_access_at_exit(fmu_dir):
    """fmpy's command line, as tests/test_fmpy_cli.py runs it. Before the shim released
    pythonfmu's PyState, every such process read and decremented freed memory at exit
    (finalizePythonInterpreter from _dl_fini); in 15 and 17 of 300 parallel runs glibc then
    aborted with "corrupted double-linked list", now in 0 of 1,300."""
    import sys

    under_valgrind([sys.executable, "-m", "fmpy.cli", "simulate", str(fmu_dir / "Reference.fmu"),
                    "--stop-time", "0.01", "--output-file", os.devnull], dict(os.environ))

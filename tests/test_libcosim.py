"""libcosim (through libcosimpy) runs the exported SSPs; agreement with robofmu's master at 1e-9.

libcosim exchanges values once per step (Jacobi, outputs read right after each
FMU's step, before new inputs are set), so a direct-feedthrough FMU's output
reaches its consumers one step late. robofmu's master resolves feedthrough at
every communication point. The 1e-9 comparison is therefore made against
robofmu's master run with libcosim's exchange (``simulate_once_per_step``);
the test also measures that the plain jacobi run differs by the delay.
"""
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libcosimpy")

from robofmu.cli import main  # noqa: E402
from robofmu.errors import RobofmuError  # noqa: E402
from robofmu.engines.libcosim import run_ssp, simulate_libcosim, simulate_once_per_step  # noqa: E402
from robofmu.cosim.master import RunFailed, simulate  # noqa: E402
from robofmu.cosim.results import read_result  # noqa: E402
from robofmu.cosim.scenario import load_scenario, with_overrides  # noqa: E402
from robofmu.engines.ssp import export_scenario, export_ssp  # noqa: E402

ROOT = Path(__file__).parent.parent
SCENARIOS = sorted((ROOT / "scenarios").glob("khelfi_*.toml"))
STOP = 1.0


def jacobi(path, fmu_dir, **overrides):
    return with_overrides(load_scenario(path, fmu_dir), stop=overrides.pop("stop", STOP), ordering="jacobi",
                          **overrides)


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_libcosim_agrees_with_robofmu_at_every_communication_point(path, fmu_dir):
    s = jacobi(path, fmu_dir)
    theirs = simulate_libcosim(s)
    ours = simulate_once_per_step(s)
    columns = [c for c in ours.columns if c != "time"]
    assert list(theirs.columns) == list(ours.columns)
    assert len(theirs) == len(ours) == s.n_steps // s.record_every + 1
    np.testing.assert_allclose(theirs["time"], ours["time"], rtol=0, atol=1e-12)
    deviation = np.abs(theirs[columns].to_numpy() - ours[columns].to_numpy())
    assert deviation.max() <= 1e-9, f"max deviation {deviation.max():.3g}"

    # The semantics difference is real: robofmu's own jacobi (feedthrough resolved at
    # every point) differs from libcosim by the one-step feedthrough delay.
    native = simulate(s)
    assert np.abs(native[columns].to_numpy() - theirs[columns].to_numpy()).max() > 1e-4
    # Both start from the same consistent point at t0 (libcosim's initial iterations
    # resolve the feedthrough chain, as robofmu does) ...
    np.testing.assert_allclose(theirs[columns].iloc[0], native[columns].iloc[0], rtol=0, atol=1e-12)
    # ... and in libcosim the torque read at t1 is the torque of t0: the controller's
    # output is computed from the inputs it stepped with.
    for j in (1, 2):
        assert theirs[f"controller.tau[{j}]"].iloc[1] == pytest.approx(theirs[f"controller.tau[{j}]"].iloc[0],
                                                                      abs=1e-12)
        assert native[f"controller.tau[{j}]"].iloc[1] != pytest.approx(native[f"controller.tau[{j}]"].iloc[0],
                                                                      abs=1e-6)


def test_full_length_run_agrees_to_the_last_bit_and_the_step_size_jitter_is_absorbed(fmu_dir):
    """10 s of the trajectory scenario with theta = 60: robofmu in libcosim's semantics (times and
    step sizes from libcosim's nanosecond arithmetic) equals libcosim exactly. With the nominal
    t_k and H it agrees too: libcosim's step size, a difference of doubles, exceeds 1 ms by up to
    1.8e-12 H near t = 8 s, which the FMUs' substep slack (1e-9 relative) absorbs; with the
    earlier slack of 1e-12 an extra RK4 substep moved tau by 2e-6 there."""
    s = jacobi(ROOT / "scenarios" / "khelfi_traj_hgo60.toml", fmu_dir, stop=10.0)
    theirs = simulate_libcosim(s)
    columns = [c for c in theirs.columns if c != "time"]
    exact = simulate_once_per_step(s)
    assert np.abs(theirs[columns].to_numpy() - exact[columns].to_numpy()).max() <= 1e-9
    nominal = simulate_once_per_step(s, nanosecond_time=False)
    deviation = np.abs(theirs[columns].to_numpy() - nominal[columns].to_numpy()).max(axis=1)
    assert deviation.max() <= 1e-9


def test_libcosim_takes_step_start_and_parameters_from_the_ssp(fmu_dir, tmp_path):
    """A libcosim user's call: from_ssp_file without a step size reads the OSP annotation."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimObserver import CosimObserver

    s = jacobi(ROOT / "scenarios" / "khelfi_p2p_hgo30.toml", fmu_dir, stop=0.01, step=2e-3)
    ssp = export_ssp(s, tmp_path / "hgo30.ssp")
    execution = CosimExecution.from_ssp_file(str(ssp))
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer)
    assert execution.step(3)
    assert execution.status().current_time == 3 * 2_000_000  # 3 steps of 2 ms, in ns
    plant = execution.slave_index_from_instance_name("plant")
    variables = {v.name.decode(): v.reference for v in execution.slave_variables(plant)}
    q0, q = observer.last_real_values(plant, [variables["q0[1]"], variables["q[1]"]])
    assert q0 == 3.0 and 3.0 < q < 3.01
    del execution


def test_cli_run_engine_libcosim_writes_robofmus_csv(fmu_dir, tmp_path, capsys):
    path = ROOT / "scenarios" / "khelfi_traj_roo.toml"
    out, native = tmp_path / "libcosim.csv", tmp_path / "robofmu.csv"
    args = [str(path), "--stop", "0.2", "--ordering", "jacobi", "--fmus", str(fmu_dir)]
    assert main(["run", *args, "--engine", "libcosim", "--out", str(out)]) == 0
    assert "libcosim, jacobi" in capsys.readouterr().out
    assert main(["run", *args, "--out", str(native)]) == 0
    theirs, ours = read_result(out), read_result(native)
    assert list(theirs.columns) == list(ours.columns) and len(theirs) == len(ours) == 201
    reference = simulate_once_per_step(jacobi(path, fmu_dir, stop=0.2))
    columns = [c for c in ours.columns if c != "time"]
    assert np.abs(theirs[columns].to_numpy() - reference[columns].to_numpy()).max() <= 1e-9
    # robofmu compare puts them side by side; the feedthrough delay shows in tau
    capsys.readouterr()
    assert main(["compare", str(out), str(native), "--signals", "controller.tau[1]"]) == 1
    assert "NOT within" in capsys.readouterr().out


def test_a_failing_fmu_in_libcosim_is_a_clear_error(fmu_dir, tmp_path):
    s = jacobi(ROOT / "scenarios" / "khelfi_p2p_roo.toml", fmu_dir, stop=0.01,
               settings={"observer.R2": [0.0, 1.0]})
    with pytest.raises((RunFailed, RobofmuError)) as raised:
        run_ssp(export_ssp(s, tmp_path / "bad.ssp"), s)
    assert "R2[1]" in str(raised.value)


# ------------------------------------------------- every shipped scenario, as exported
def declares_an_export(path: Path) -> bool:
    return "export" in tomllib.loads(path.read_text())


# humaloja_vdc8 and humaloja_vdc16 declare no [export] step (their files say why,
# tests/test_ssp.py): the other VDC scenarios, and every other shipped one
VDC = sorted(p for p in (ROOT / "scenarios").glob("humaloja_vdc*.toml") if declares_an_export(p))


def tracking_error_after(frame, seconds: float) -> float:
    t = frame["time"].to_numpy()
    joints = [c.removeprefix("plant.") for c in frame.columns if c.startswith("plant.q[")]
    error = np.column_stack([frame[f"plant.{j}"] - frame[f"reference.q_ref{j[1:]}"] for j in joints])
    return float(np.abs(error[t >= seconds - 1e-12]).max())


@pytest.mark.parametrize("path", VDC, ids=lambda p: p.stem)
def test_the_vdc_exports_run_in_libcosim_from_the_ssp_alone_and_track_below_1e3_after_1s(path, fmu_dir, tmp_path):
    """The VDC scenarios diverge in libcosim at their own step (2 ms: every feedthrough FMU is a
    step late there); the export declares the step of their [export] table, which libcosim reads
    from the SSP. Its run equals robofmu's emulation of the exchange at every recorded point (the
    first 0.3 s compared) and tracks within our 1e-3 rad after 1 s (measured in the emulation,
    first 2 s: vdc2 5.9e-4, vdc4 9.5e-4: libcosim holds every input, the scenarios' [holds] do not
    reach it)."""
    scenario = with_overrides(load_scenario(path, fmu_dir), stop=1.2)
    ssp = export_ssp(scenario, tmp_path / f"{path.stem}.ssp")
    exported = export_scenario(scenario)
    assert exported.step == scenario.export_step < scenario.step
    assert declared_step(ssp) == exported.step
    theirs = run_ssp(ssp, exported)           # libcosim's from_ssp_file(ssp): the step from the SSP
    # the scenario's record grid (10 ms, 20 ms) is kept at the smaller step
    assert exported.step * exported.record_every == pytest.approx(scenario.step * scenario.record_every)
    assert len(theirs) == exported.n_steps // exported.record_every + 1
    assert tracking_error_after(theirs, 1.0) < 1e-3
    ours = simulate_once_per_step(with_overrides(exported, stop=0.3))
    assert list(theirs.columns) == list(ours.columns)
    columns = [c for c in ours.columns if c != "time"]
    assert np.abs(theirs[columns].to_numpy()[:len(ours)] - ours[columns].to_numpy()).max() <= 1e-9


def test_an_export_at_a_step_the_exchange_does_not_survive_is_refused(fmu_dir, tmp_path, capsys):
    """Since the observers take the controller's stand-ins instead of the plant's feedthrough
    outputs (issue 16) the exchange survives vdc2's own 2 ms; with forward-Euler observers at
    10 ms (|1 - 524 H| > 1) it diverges within the 0.2 s checked."""
    out = tmp_path / "vdc2.ssp"
    args = ["export-ssp", str(VDC[0]), "--out", str(out), "--fmus", str(fmu_dir), "--set", "observer.integrator=euler"]
    assert main([*args, "--step", "1e-2"]) == 2
    message = capsys.readouterr().err.strip()
    assert len(message.splitlines()) == 1 and not out.exists()
    assert "exchange values once per step" in message and "H = 0.01 s" in message
    assert "the integration diverged" in message and "export at a smaller step (--step)" in message


def declared_step(ssp) -> float:
    import zipfile
    from xml.etree import ElementTree as ET

    from robofmu.engines.ssp import NS, SSD_NAME

    with zipfile.ZipFile(ssp) as archive:
        ssd = ET.fromstring(archive.read(SSD_NAME))
    return float(ssd.find(f".//{{{NS['osp']}}}FixedStepAlgorithm").get("baseStepSize"))


# ------------------------------------------------------------------------- ecos
SHIPPED = sorted(p for p in (ROOT / "scenarios").glob("*.toml")
                 if not p.stem.startswith("humaloja_vdc") or declares_an_export(p))


@pytest.fixture(scope="module")
def ecos(tmp_path_factory):
    pytest.importorskip("ecospy", reason="ecos comes with the ecospy package (pip install ecospy)")
    from robofmu.engines.ecos import ecos_program

    program = ecos_program()
    probe = subprocess.run([str(program), "--version"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"ecos does not run here ({(probe.stderr.strip().splitlines() or ['?'])[-1]}); "
                    "its binary needs Debian's libtbb12 (apt-get install libtbb12)")
    return program


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_ecos_runs_every_exported_scenario_with_all_its_parameters(path, ecos, fmu_dir, tmp_path):
    """ecos (a C++ host: the shim loads Python) at the declared step equals robofmu's emulation of
    its exchange to its CSV's six decimals; one --parameterSet (the system's name) applies the
    parameters of every component. ecos has no decimation (docs/interoperability.md): a
    multi-rate export (khelfi_p2p_roo_multirate) runs every FMU at the base step, so it is
    compared with the emulation at one rate."""
    from robofmu.engines.ecos import run_ecos

    scenario = with_overrides(load_scenario(path, fmu_dir), stop=0.2)
    exported = export_scenario(scenario)
    theirs = run_ecos(export_ssp(scenario, tmp_path / f"{path.stem}.ssp"), exported)
    one_rate = with_overrides(exported, steps={name: "1x" for name in exported.instances})
    ours = simulate_once_per_step(one_rate, nanosecond_time=False, inputs_before_record=True)
    columns = [c for c in ours.columns if c != "time"]
    # ecos counts its steps as int(stop / H) in doubles: its CSV ends at t_N or at t_N-1
    n = len(theirs)
    assert n in (len(ours), len(ours) - 1) and list(theirs.columns) == list(ours.columns)
    np.testing.assert_allclose(theirs["time"], ours["time"][:n], rtol=0, atol=1e-9)
    assert np.abs(theirs[columns].to_numpy() - ours[columns].to_numpy()[:n]).max() <= 1e-6
    assert theirs["plant.q[1]"].iloc[0] == scenario.instances["plant"].real_parameters["q0[1]"]


def test_ecos_applies_no_parameter_set_that_is_not_named(ecos, fmu_dir, tmp_path):
    """Why every set of an export has one name: ecos applies only the set named on its command
    line; here a name that no set has leaves the plant at the FMU's default q0 = 0.5. (The archive
    p2p.ssp holds the system khelfi_p2p_roo: run_ecos reads ecos's p2p.csv, named after the file.)"""
    from robofmu.engines.ecos import run_ecos

    scenario = export_scenario(with_overrides(load_scenario(SCENARIOS[0], fmu_dir), stop=0.01))
    ssp = export_ssp(scenario, tmp_path / "p2p.ssp")
    assert run_ecos(ssp, scenario)["plant.q[1]"].iloc[0] == 3.0
    assert run_ecos(ssp, scenario, parameter_set="not-a-set")["plant.q[1]"].iloc[0] == 0.5

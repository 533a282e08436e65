"""libcosim (through libcosimpy) runs the exported SSPs; agreement with robofmu's master at 1e-9.

libcosim exchanges values once per step (Jacobi, outputs read right after each
FMU's step, before new inputs are set), so a direct-feedthrough FMU's output
reaches its consumers one step late. robofmu's master resolves feedthrough at
every communication point. The 1e-9 comparison is therefore made against
robofmu's master run with libcosim's exchange (``simulate_once_per_step``);
the test also measures that the plain jacobi run differs by the delay.
"""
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
from robofmu.engines.ssp import export_ssp  # noqa: E402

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
    assert len(theirs) == len(ours) == s.n_steps + 1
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

"""The master algorithm: what each FMU sees under each ordering, feedthrough, failures, results (issue 3)."""
import re
from pathlib import Path

import numpy as np
import pytest
from fmpy.util import read_csv

import robofmu
from robofmu.study.bench import build_trivial
from robofmu.errors import RobofmuError
from robofmu.cosim.master import CoSimulation, RunFailed, simulate
from robofmu.cosim.plan import Kind
from robofmu.cosim.schedule import AlgebraicLoop, feedthrough_schedule, stepping_order
from robofmu.cosim.results import failed_path, read_result, write_result
from robofmu.cosim.scenario import load_scenario, parse_scenario, with_overrides
from robomodels import bn2dof, control_laws

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


@pytest.fixture(scope="module")
def integrator_fmu(tmp_path_factory):
    return build_trivial(tmp_path_factory.mktemp("integrator"))


def ring(fmu, ordering, n_steps=3, step=0.1, order=None):
    """x_a' = x_b, x_b' = x_a with exact-over-a-step integrators (x += h u), x(0) = 1."""
    experiment = {"stop": n_steps * step, "step": step, "ordering": ordering}
    if order:
        experiment["order"] = order
    return parse_scenario({"connections": ["a.y -> b.u", "b.y -> a.u"], "experiment": experiment,
                           "fmus": {"a": {"fmu": str(fmu)}, "b": {"fmu": str(fmu)}}}, None)


def test_jacobi_uses_outputs_at_t_k(integrator_fmu):
    frame = simulate(ring(integrator_fmu, "jacobi"))
    a = b = 1.0
    for k in range(1, 4):
        a, b = a + 0.1 * b, b + 0.1 * a          # both from t_k values
        assert frame["a.y"][k] == pytest.approx(a, abs=1e-15)
        assert frame["b.y"][k] == pytest.approx(b, abs=1e-15)
    assert frame["b.y"][3] == pytest.approx(1.331, abs=1e-12)


def test_gauss_seidel_uses_predecessors_new_outputs(integrator_fmu):
    frame = simulate(ring(integrator_fmu, "gauss-seidel", order=["a", "b"]))
    a = b = 1.0
    for k in range(1, 4):
        a = a + 0.1 * b                          # a steps first with b(t_k)
        b = b + 0.1 * a                          # b then sees a(t_k + H)
        assert frame["a.y"][k] == pytest.approx(a, abs=1e-15)
        assert frame["b.y"][k] == pytest.approx(b, abs=1e-15)
    reversed_order = simulate(ring(integrator_fmu, "gauss-seidel", order=["b", "a"]))
    assert reversed_order["a.y"][1] == pytest.approx(1.0 + 0.1 * 1.1, abs=1e-15)


def test_time_grid_is_exact_and_every_mth_point(integrator_fmu):
    s = ring(integrator_fmu, "jacobi", n_steps=30, step=0.1)
    s.record_every = 10
    frame = simulate(s)
    assert list(frame["time"]) == [0.0, 1.0, 2.0, 3.0]


def test_derived_gauss_seidel_order(fmu_dir):
    s = load_scenario(SCENARIOS / "khelfi_p2p_roo.toml", fmu_dir)
    # source first, then the plant (outputs without feedthrough), then the feedthrough chain
    assert stepping_order(s) == ["reference", "plant", "observer", "controller"]


@pytest.mark.parametrize("ordering", ["jacobi", "gauss-seidel"])
def test_feedthrough_chain_consistent_at_every_point(fmu_dir, ordering):
    """controller.tau at t_k is the control law of plant.q(t_k), observer.dq_hat(t_k), q_ref(t_k):
    the chain plant -> observer -> controller is resolved with no delay."""
    s = with_overrides(load_scenario(SCENARIOS / "khelfi_traj_roo.toml", fmu_dir), stop=0.05,
                       ordering=ordering)
    s.record = s.record + [("reference", "ddq_ref[1]"), ("reference", "ddq_ref[2]")]
    frame = simulate(s)
    model = bn2dof.Coefficients()
    for _, row in frame.iterrows():
        q = np.array([row["plant.q[1]"], row["plant.q[2]"]])
        dq_hat = np.array([row["observer.dq_hat[1]"], row["observer.dq_hat[2]"]])
        ref = [np.array([row[f"reference.{n}[1]"], row[f"reference.{n}[2]"]])
               for n in ("q_ref", "dq_ref", "ddq_ref")]
        tau = control_laws.trajectory_tracking(model, np.array([80.0, 100.0]), np.array([33.0, 10.0]),
                                               q, dq_hat, *ref)
        assert row["controller.tau[1]"] == pytest.approx(tau[0], abs=1e-9)
        assert row["controller.tau[2]"] == pytest.approx(tau[1], abs=1e-9)
        # the reduced-order observer passes the measurement through: q_hat = q at every point
        assert row["observer.q_hat[1]"] == row["plant.q[1]"]


def test_feedthrough_pass_batches_vector_exchanges(fmu_dir):
    """A vector output feeding a vector input (plant.q -> observer.q, the controller's inputs
    and outputs) is one set and one get per FMU in the feedthrough pass, whatever the number of
    links: the FMI calls per step do not grow with n. (Since issue 16 no FMU reads the plant's
    feedthrough outputs tau_a and F*, evaluation-only, so the plant is not in the pass.)"""
    calls = {}
    for n in (2, 4):
        scenario = load_scenario(SCENARIOS / f"humaloja_vdc{n}.toml", fmu_dir)
        names = list(scenario.instances)
        calls[n] = [(a.kind, names[a.instance], len(a.vrs)) for a in feedthrough_schedule(scenario).feedthrough]
    set_, get = Kind.SET_REAL, Kind.GET_REAL
    assert [c[:2] for c in calls[4]] == [c[:2] for c in calls[2]] == [
        (set_, "observer"), (get, "observer"), (set_, "controller"), (get, "controller")]
    assert [c[2] for c in calls[4]] == [2 * c[2] for c in calls[2]]


def test_algebraic_loop_names_variables(fmu_dir, tmp_path):
    text = (SCENARIOS / "khelfi_p2p_roo.toml").read_text().replace(
        '"plant.q -> observer.q",', '"controller.tau -> observer.q",')
    path = tmp_path / "loop.toml"
    path.write_text(text)
    with pytest.raises(AlgebraicLoop) as info:
        CoSimulation(load_scenario(path, fmu_dir))
    message = str(info.value)
    assert "algebraic loop" in message
    for name in ("controller.tau[1]", "observer.q[1]", "observer.dq_hat[1]", "controller.dq_hat[1]"):
        assert name in message


def test_divergence_names_fmu_variable_and_time(fmu_dir):
    s = with_overrides(load_scenario(SCENARIOS / "khelfi_p2p_roo.toml", fmu_dir), stop=1.0,
                       settings={"controller.Kp": [1e9, 1e9], "controller.Kv": [0.0, 0.0]})
    with pytest.raises(RunFailed) as info:
        simulate(s)
    failure = info.value
    message = str(failure)
    # the observer integrates the same huge torque with its own model and may blow up first
    assert re.match(r"^(plant|observer): fmi2DoStep failed with status error at t = [0-9.e-]+ s: "
                    r"state (d?q|z)\[[12]\] = (nan|inf|-inf) at t = .* diverged", message), message
    assert 0 < failure.time < 1.0
    assert failure.partial is not None and failure.partial["time"].iloc[-1] <= failure.time
    assert np.isfinite(failure.partial.drop(columns="time").to_numpy()).all()


def test_bad_parameter_fails_initialization_with_its_name(fmu_dir):
    """A parameter the FMU rejects is said to be one (issue 13), not an FMI call's failure."""
    from robofmu.cosim.master import InvalidParameter

    s = with_overrides(load_scenario(SCENARIOS / "khelfi_p2p_roo.toml", fmu_dir),
                       settings={"observer.R2": [1.0, 0.0]})
    with pytest.raises(InvalidParameter, match=r"^observer: invalid parameter: R2\[2\] = 0.0: must be nonzero") as info:
        simulate(s)
    assert isinstance(info.value, RunFailed) and not info.value.diverged and "fmi2" not in str(info.value)


def test_result_csv_is_fmpy_format_and_atomic(fmu_dir, tmp_path):
    frame = robofmu.run(SCENARIOS / "khelfi_p2p_hgo30.toml", stop=0.01, fmu_dir=fmu_dir, build=False)
    path = write_result(frame, tmp_path / "r.csv")
    header = path.read_text().splitlines()[0]
    assert header.startswith('"time","plant.q[1]","plant.q[2]"')
    traj = read_csv(str(path))
    assert traj.dtype.names[0] == "time" and len(traj) == 11
    np.testing.assert_array_equal(traj["plant.q[1]"], frame["plant.q[1]"].to_numpy())
    assert read_result(path).equals(frame)
    assert [p.name for p in tmp_path.iterdir()] == ["r.csv"]  # no temporary left behind
    assert failed_path(path).name == "r.FAILED.csv"


def test_interrupted_write_leaves_no_file(tmp_path, monkeypatch):
    import pandas as pd

    import robofmu.cosim.results as results

    def interrupted(filename, result, columns=None):
        Path(filename).write_text('"time"\n0.0\n')
        raise KeyboardInterrupt

    monkeypatch.setattr(results, "write_csv", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_result(pd.DataFrame({"time": [0.0]}), tmp_path / "r.csv")
    assert list(tmp_path.iterdir()) == []


def test_stop_not_multiple_of_step_is_an_error(fmu_dir):
    with pytest.raises(RobofmuError, match="not a whole multiple"):
        robofmu.run(SCENARIOS / "khelfi_p2p_roo.toml", step=3e-3, fmu_dir=fmu_dir, build=False)


def test_string_parameters_reach_the_fmu(fmu_dir):
    s = with_overrides(load_scenario(SCENARIOS / "khelfi_p2p_hgo60.toml", fmu_dir), stop=0.02)
    rk4 = simulate(s)
    euler = simulate(with_overrides(s, settings={"observer.integrator": "euler"}))
    difference = np.max(np.abs(rk4["observer.dq_hat[1]"] - euler["observer.dq_hat[1]"]))
    assert 1e-4 < difference < 1.0  # a different integrator, the same observer
    with pytest.raises(RunFailed, match="integrator = 'midpoint'"):
        simulate(with_overrides(s, settings={"observer.integrator": "midpoint"}))


def test_an_h_int_that_would_take_forever_fails_at_once(fmu_dir):
    """h_int = 1e-12 s meant 1e9 RK4 substeps a step: a run that seemed to hang (issue 13)."""
    import time

    from robomodels.errors import ModelError
    from robomodels.integrate import MAX_SUBSTEPS, substeps

    assert substeps(1e-3, 1e-3 / MAX_SUBSTEPS) == MAX_SUBSTEPS
    with pytest.raises(ModelError, match=r"h_int = 1e-12 s: 1e\+09 internal steps per communication step of "
                                         r"0.001 s, more than 100000: choose h_int >= 1e-08 s"):
        substeps(1e-3, 1e-12)
    started = time.perf_counter()
    s = with_overrides(load_scenario(SCENARIOS / "khelfi_p2p_roo.toml", fmu_dir), stop=0.01,
                       settings={"observer.h_int": 1e-12})
    with pytest.raises(RunFailed, match=r"^observer: fmi2DoStep failed with status error at t = 0 s: h_int = 1e-12 s"):
        simulate(s)
    assert time.perf_counter() - started < 10

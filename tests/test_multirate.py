"""Multi-rate co-simulation (issue 14): each FMU at its own communication step, a whole multiple
of the base step; only the FMUs whose step ends at a base point exchange there.

Lean on purpose: short runs of khelfi_p2p_roo (0.3 s to 3 s), FMUs built once per session.
"""
import math

import numpy as np
import pytest

from robofmu.cli import main
from robofmu.cosim.coupling import GaussSeidel, Jacobi, OncePerStep
from robofmu.cosim.master import simulate
from robofmu.cosim.plan import Kind
from robofmu.cosim.scenario import load_scenario, parse_scenario, with_overrides
from robofmu.errors import RobofmuError
from robofmu.study import theory
from robofmu.study.metrics import fitted_order, integral_abs
from robofmu.study.monolithic import solve
from robofmu.study.models import study_models, with_role

from test_bad_input import ROO, SCENARIO


@pytest.fixture(scope="module")
def roo(fmu_dir):
    return load_scenario(ROO, fmu_dir)


def velocity_error_integral(frame) -> float:
    """The integral of ||dq_hat - dq|| over the frame's time."""
    e = np.linalg.norm(frame[["observer.dq_hat[1]", "observer.dq_hat[2]"]].to_numpy()
                       - frame[["plant.dq[1]", "plant.dq[2]"]].to_numpy(), axis=1)
    return integral_abs(frame["time"].to_numpy(), e)


# ------------------------------------------------------------------ scenarios
def test_an_instance_step_is_a_whole_multiple_of_the_base_step(roo, fmu_dir):
    import tomllib

    data = tomllib.loads(SCENARIO)
    data["fmus"]["controller"]["step"] = 1e-2
    assert parse_scenario(data, ROO, fmu_dir).multiples == {"reference": 1, "plant": 1, "observer": 1,
                                                             "controller": 10}
    data["fmus"]["controller"]["step"] = "5x"
    scenario = parse_scenario(data, ROO, fmu_dir)
    assert scenario.multiple("controller") == 5 and scenario.own_step("controller") == pytest.approx(5e-3)
    assert with_overrides(scenario, step=1e-4).own_step("controller") == pytest.approx(5e-4)   # "5x" follows
    for bad, expected in ((1.5e-3, "fmus.controller.step = 0.0015 s: not a whole multiple of the base step"),
                          (0.0, "fmus.controller.step = 0.0: expected the instance's communication step"),
                          ("ten", "fmus.controller.step = 'ten': expected"),
                          (3e-3, "is not a whole number of controller's steps of 0.003 s")):
        data["fmus"]["controller"]["step"] = bad
        with pytest.raises(RobofmuError, match="^" + str(ROO).replace(".", r"\.") + ".*" + expected.replace(".", r"\.")
                           .replace("(", r"\(").replace("'", "'")):
            parse_scenario(data, ROO, fmu_dir)
    assert with_overrides(roo, steps={"controller": 1e-2}).multiple("controller") == 10
    assert with_overrides(roo, settings={"controller.step": "10x"}).multiple("controller") == 10   # --vary
    with pytest.raises(RobofmuError, match=r"^--set-step controller = 0\.0025 s: not a whole multiple"):
        with_overrides(roo, steps={"controller": 2.5e-3})


def test_cli_set_step_errors_are_one_line_and_exit_2(fmu_dir, tmp_path, capsys):
    out = tmp_path / "r.csv"
    assert main(["run", str(ROO), "--fmus", str(fmu_dir), "--stop", "0.1", "--set-step", "controller=1.5e-3",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--set-step controller = 0.0015 s: not a whole multiple" in err
    assert not out.exists()
    assert main(["run", str(ROO), "--fmus", str(fmu_dir), "--stop", "0.1", "--set-step", "controller=10x",
                 "--out", str(out)]) == 0
    import pandas as pd

    tau = pd.read_csv(out)["controller.tau[1]"].to_numpy()
    assert len(set(tau[:10])) == 1 and tau[9] != tau[10]      # held over the controller's 10 ms


def test_the_shipped_multirate_scenario_runs_by_name_and_reproduces_its_reference(fmu_dir, tmp_path):
    """khelfi_p2p_roo_multirate (the controller at 1 ms, plant and observer at 0.1 ms, 10 s)
    run by name from the CLI equals scenarios/reference/khelfi_p2p_roo_multirate.csv (made with
    ``--every 100``, the 10 ms of the other Khelfi references); and its observer, seeing q every
    0.1 ms, has less than half khelfi_p2p_roo's velocity-error integral with the same controller
    step of 1 ms (on the references' 10 ms grid: (0.0376, 0.0321) against (0.0828, 0.0527); the
    continuous-time loop has (0.0331, 0.0323), tests/test_khelfi_reproduction.py)."""
    from robofmu.cosim.compare import compare
    from robofmu.cosim.results import read_result

    references = ROO.parent / "reference"
    scenario = load_scenario(ROO.parent / "khelfi_p2p_roo_multirate.toml", fmu_dir)
    assert scenario.multiples == {"reference": 1, "plant": 1, "observer": 1, "controller": 10}
    assert scenario.own_step("controller") == pytest.approx(1e-3) and scenario.step == pytest.approx(1e-4)
    out = tmp_path / "mr.csv"
    assert main(["run", "khelfi_p2p_roo_multirate", "--fmus", str(fmu_dir), "--out", str(out)]) == 0
    run = read_result(out)
    assert len(run) == 10001                                    # every 1 ms, the controller's step
    reference = read_result(references / "khelfi_p2p_roo_multirate.csv")
    comparison = compare(run, reference, rtol=1e-7, atol=1e-9)
    assert comparison.within, comparison.table
    assert len(comparison.table) == 14

    def velocity_error_integrals(frame):
        t = frame["time"].to_numpy()
        return np.array([integral_abs(t, (frame[f"observer.dq_hat[{i}]"] - frame[f"plant.dq[{i}]"]).to_numpy())
                         for i in (1, 2)])

    one_rate = velocity_error_integrals(read_result(references / "khelfi_p2p_roo.csv"))
    multi_rate = velocity_error_integrals(run.iloc[::10])
    assert np.all(multi_rate < 0.65 * one_rate) and multi_rate[0] < 0.5 * one_rate[0]


# ---------------------------------------------------------------------- plans
def test_single_rate_plans_do_not_change_and_rates_only_mark_the_slow_instance(roo):
    fast = with_overrides(roo, step=1e-4, steps={"controller": "10x"})
    for algorithm in (Jacobi(), GaussSeidel(), OncePerStep()):
        single = algorithm.plan(roo)
        assert single.period == 1 and all(a.every == 1 for a in single.step + single.record)
        plan = algorithm.plan(fast)
        assert plan.period == 10
        rated = {plan.instances[a.instance] for a in plan.step if a.every > 1 and a.kind != Kind.COPY}
        assert rated == {"controller"}
        step = next(a for a in plan.step if a.kind == Kind.DO_STEP and plan.instances[a.instance] == "controller")
        # libcosim steps a decimated FMU when its step starts, robofmu's algorithms when it ends
        assert (step.every, step.at) == ((10, 0) if algorithm.name == "once-per-step" else (10, 9))


@pytest.fixture(scope="module")
def multi_rate(roo):
    return with_overrides(roo, stop=0.3, step=1e-4, steps={"controller": "10x"})


@pytest.mark.parametrize("algorithm", [Jacobi(), GaussSeidel(), OncePerStep(),
                                       GaussSeidel(order=("controller", "reference", "plant", "observer"))],
                         ids=["jacobi", "gauss-seidel", "once-per-step", "gauss-seidel-controller-first"])
def test_both_loops_give_the_same_bits_at_several_rates(multi_rate, algorithm):
    c = simulate(multi_rate, coupling=algorithm, loop="c")
    python = simulate(multi_rate, coupling=algorithm, loop="python")
    assert np.array_equal(c.to_numpy(), python.to_numpy())
    tau = c["controller.tau[1]"].to_numpy()
    # the controller's torque changes only at its own points, every 10th base point
    changes = np.flatnonzero(np.diff(tau)) + 1
    assert len(changes) > 20 and np.all(changes % 10 == 0)
    if getattr(algorithm, "order", None):
        # stepping first, the controller's inputs from the FMUs after it are set at the start of
        # its own step (right after the exchange at its previous point), not one base step old
        plan = algorithm.plan(multi_rate)
        late = [a for a in plan.step if a.kind == Kind.SET_REAL and a.skip and plan.instances[a.instance] == "controller"
                and a.every == 10]
        assert late and late[-1] is plan.step[-1]


@pytest.mark.parametrize("loop", ["c", "python"])
@pytest.mark.parametrize("ordering", ["jacobi", "gauss-seidel"])
def test_a_slow_fmu_steps_only_at_its_own_points(typed_fmus, loop, ordering):
    """Counted, not timed (a timing is the bench's: ``robofmu bench``'s slower-controller line):
    the counter at "5x" beside an echo at the base step takes a step only at its own points, 20
    in 100 base steps, and its outputs (what the echo reads) change only there. That its gets
    and sets are planned at its own points only is the plan test above."""
    from test_types import CHAIN

    echo = str(typed_fmus / "TypedEcho.fmu")
    scenario = parse_scenario({"fmus": {"c": {"fmu": str(typed_fmus / "TypedCounter.fmu"), "step": "5x"},
                                        "e1": {"fmu": echo}},
                               "connections": CHAIN[:5],
                               "experiment": {"stop": 1.0, "step": 0.01, "ordering": ordering},
                               "record": {"variables": ["c.steps", "e1.n_out"]}}, None)
    frame = simulate(scenario, loop=loop)
    steps = frame["c.steps"].to_numpy()
    assert len(frame) == 101 and steps[-1] == 20
    changed = np.flatnonzero(np.diff(steps)) + 1                # base points where it had stepped
    assert list(changed) == list(range(5, 101, 5))
    echoed = np.flatnonzero(np.diff(frame["e1.n_out"].to_numpy())) + 1
    assert set(echoed) <= set(range(0, 101, 5))


# ------------------------------------------------------- convergence, theory
@pytest.fixture(scope="module")
def sampled_data(roo):
    """Controller at 1 ms, 0.5 s: the monolithic sampled-data reference (continuous plant and
    observer, the controller's torque held over 1 ms) at every 1 ms, and the scenario."""
    base = with_overrides(roo, stop=0.5, step=1e-4, steps={"controller": 1e-3})
    reference = solve(with_overrides(base, step=2.5e-5), sampled=("controller",))
    return base, reference.iloc[::40].reset_index(drop=True)


def _errors_against(sampled_data, hs, held=None, ordering=None):
    """Max deviation of plant.q and observer.dq_hat at every 1 ms, for base steps hs; ``held``:
    the hold of the connections plant -> observer (the measurement) only."""
    from dataclasses import replace

    base, reference = sampled_data
    signals = ["plant.q[1]", "plant.q[2]", "observer.dq_hat[1]", "observer.dq_hat[2]"]
    errors = []
    for h in hs:
        scenario = with_overrides(base, step=h, ordering=ordering)
        if held:
            scenario = replace(scenario, connections=[replace(c, hold=held) if (c.source, c.target) == (
                "plant", "observer") else c for c in scenario.connections])
        run = simulate(scenario).iloc[::round(1e-3 / h)].reset_index(drop=True)
        errors.append(float(np.max(np.abs(run[signals].to_numpy() - reference[signals].to_numpy()))))
    return errors


def test_converges_to_the_sampled_data_reference_at_first_order(sampled_data):
    """Controller at 1 ms, plant and observer at h = 1 ms / m: the error against the monolithic
    sampled-data reference falls like h, the order of the zero-order hold of q between plant
    and observer (measured: 0.0163, 0.0081, 0.0041)."""
    hs = [2e-4, 1e-4, 5e-5]
    errors = _errors_against(sampled_data, hs)
    assert errors[0] > errors[1] > errors[2]
    assert fitted_order(hs, errors) == pytest.approx(1.0, abs=0.15)


@pytest.mark.parametrize("ordering, hold", [("gauss-seidel", "interpolate"), ("jacobi", "extrapolate")])
def test_with_the_measurement_interpolated_at_its_rate_the_order_is_two(sampled_data, ordering, hold):
    """The same with the holds of issue 11 on the measurement plant.q -> observer.q, built from
    the samples at the observer's own points: second order (measured: interpolate 1.2e-5,
    2.9e-6, 7.3e-7; extrapolate 5.6e-5, 1.4e-5, 3.5e-6). The torque keeps its zero-order hold,
    as in the sampled-data reference."""
    hs = [2e-4, 1e-4, 5e-5]
    errors = _errors_against(sampled_data, hs, held=hold, ordering=ordering)
    assert fitted_order(hs, errors) == pytest.approx(2.0, abs=0.15)
    assert errors[1] < 1e-4


def test_observer_ten_times_faster_shrinks_the_excess_error_tenfold_as_predicted(roo):
    """khelfi_p2p_roo, controller at 1 ms, 3 s: the integral of ||dq_hat - dq|| against the
    continuous-time one, with the observer (and the plant's measurement) at 1 ms and at 0.1 ms,
    measured and predicted by the hold bias at the observer's own rate
    (:func:`theory.predicted_error_integral`)."""
    short = with_overrides(roo, stop=3.0)
    continuous = solve(with_overrides(short, step=1e-4))
    observer = with_role(short, "observer", study_models(short)).study
    exact = velocity_error_integral(continuous)
    for ordering, hold, measured_expected in (("jacobi", "start", (2.63, 1.160)),
                                              ("gauss-seidel", "end", (2.35, 1.084))):
        measured, predicted = [], []
        for step, controller in ((1e-3, "1x"), (1e-4, "10x")):
            run = simulate(with_overrides(short, step=step, ordering=ordering, steps={"controller": controller}))
            measured.append(velocity_error_integral(run) / exact)
            predicted.append(theory.predicted_error_integral(continuous, observer, step, hold, "rk4") / exact)
        assert measured == pytest.approx(measured_expected, rel=0.01)
        assert predicted == pytest.approx(measured, rel=0.05)
        shrink, predicted_shrink = ((r[0] - 1) / (r[1] - 1) for r in (measured, predicted))
        assert shrink == pytest.approx(predicted_shrink, rel=0.1)
        assert shrink > 9


def test_the_lifted_map_over_the_controllers_step(roo):
    """The sampled loop of a multi-rate plan is the map over the controller's step H_c = m H_o:
    the linearization agrees with the nonlinear lifted map, and at m = 1 it is the one-rate map."""
    loop = theory.SampledLoop.from_scenario(with_overrides(roo, steps={"controller": "10x"}))
    one = theory.SampledLoop.from_scenario(roo)
    s = loop.equilibrium()
    s = s + 1e-6 * np.arange(1, len(s) + 1)
    M = loop.matrix(1e-4, "gauss-seidel")
    step = loop.step(s, 1e-4, "gauss-seidel") - loop.step(loop.equilibrium(), 1e-4, "gauss-seidel")
    assert np.allclose(M @ (s - loop.equilibrium()), step, rtol=1e-4, atol=1e-12)
    assert not np.allclose(M, one.matrix(1e-3, "gauss-seidel"))
    boundary = loop.stability_boundary("gauss-seidel", H_min=1e-4, H_max=1e-1, points=40)
    assert math.isfinite(boundary) and boundary < one.stability_boundary("gauss-seidel", H_min=1e-4, H_max=1.0,
                                                                         points=40)


# ------------------------------------------------------------ other tools
@pytest.mark.parametrize("name, overrides", [
    ("khelfi_p2p_roo", {"stop": 0.5, "steps": {"controller": 1e-2}}),
    ("humaloja_vdc2", {"stop": 0.2, "step": 1e-4, "steps": {"controller": 1e-3}}),
], ids=["khelfi", "vdc"])
def test_exported_multi_rate_scenarios_run_in_libcosim_with_the_same_rates(name, overrides, fmu_dir, tmp_path):
    pytest.importorskip("libcosimpy")
    import zipfile

    from robofmu.engines.libcosim import simulate_libcosim, simulate_once_per_step
    from robofmu.engines.ssp import SSD_NAME, export_scenario, export_ssp, validate_ssp

    scenario = with_overrides(load_scenario(ROO.parent / f"{name}.toml", fmu_dir), ordering="jacobi", **overrides)
    exported = export_scenario(scenario)
    assert exported.own_step("controller") == pytest.approx(scenario.own_step("controller"))
    ssp = export_ssp(scenario, tmp_path / "multi.ssp")
    assert validate_ssp(ssp) == []
    ssd = zipfile.ZipFile(ssp).read(SSD_NAME).decode()
    assert ssd.count("<osp:StepSizeHint") == 1 and f'value="{scenario.own_step("controller"):g}"' in ssd
    theirs = simulate_libcosim(scenario)
    ours = simulate_once_per_step(exported)
    assert list(theirs.columns) == list(ours.columns) and len(theirs) == len(ours)
    assert np.allclose(theirs.to_numpy(), ours.to_numpy(), rtol=1e-9, atol=1e-12)
    tau = theirs["controller.tau[1]"].to_numpy()
    m = exported.multiple("controller") // exported.record_every
    assert np.all((np.flatnonzero(np.diff(tau)) + 1) % m == 0)     # libcosim's decimation, as ours


def test_a_sweep_varies_the_controllers_step_and_the_report_compares_the_rates(roo, fmu_dir, tmp_path):
    from robofmu.study.report import write_report
    from robofmu.study.sweep import read_metrics, sweep

    out = tmp_path / "sweep"
    result = sweep([ROO], [1e-3, 2e-3], vary={"controller.step": ["1x", "10x"]}, stop=0.2, out=out,
                   workers=1, fmu_dir=fmu_dir)
    assert result.counts()["converged"] == 4
    m = read_metrics(out).sort_values(["rates", "step"], na_position="first")
    assert list(m["rates"].fillna("")) == ["", "", "controller x10", "controller x10"]
    assert list(m["slowest_step"]) == pytest.approx([1e-3, 2e-3, 1e-2, 2e-2])
    fast = m[m["rates"] == "controller x10"]
    # the hold bias is the observer's own: at H_o = 1 ms the same with the controller at 10 ms
    observer = with_role(roo, "observer", study_models(roo)).study
    assert list(fast["theory_bias"]) == pytest.approx([observer.bias_coefficients(h, "end", "rk4")[0]
                                                       for h in (1e-3, 2e-3)])
    assert fast["theory_boundary_slowest"].iloc[0] == pytest.approx(10 * fast["theory_boundary"].iloc[0])
    write_report(out)
    report = (out / "report.md").read_text()
    assert "## Rates: the slowest FMU's step H_c" in report and "| controller x10 | 0.01 | 0.001 |" in report
    assert (out / "figures" / "rates_vs_Hc.png").is_file()


def test_a_sweeps_theory_takes_the_ratio_each_run_had_for_a_step_in_seconds(roo, fmu_dir, tmp_path):
    """The controller at 4 ms in seconds is x4 at H = 1 ms and x2 at H = 2 ms: the theory columns
    of each run are those of the "4x" and "2x" forms at that H (before the fix both took the
    scenario's own ratio, x4: theory_rho and the boundaries of x4 at H = 2 ms)."""
    from robofmu.study.sweep import _Theory, read_metrics, sweep

    out = tmp_path / "sweep"
    result = sweep([ROO], [1e-3, 2e-3], vary={"controller.step": [4e-3]}, stop=0.2, out=out, workers=1,
                   fmu_dir=fmu_dir)
    assert result.counts()["converged"] == 2
    m = read_metrics(out).sort_values("step")
    assert list(m["rates"]) == ["controller x4", "controller x2"]
    assert list(m["slowest_step"]) == pytest.approx([4e-3, 4e-3])
    assert set(m["observer"]) == {"roo N=-30 [controller 0.004 s]"}     # the configuration, as given
    columns = ["theory_bias", "theory_rho", "theory_boundary", "theory_boundary_slowest"]
    for (_, row), h, multiple in zip(m.iterrows(), (1e-3, 2e-3), ("4x", "2x")):
        equivalent = with_overrides(roo, stop=0.2, steps={"controller": multiple})
        expected = _Theory(equivalent).columns(h, row["ordering"], {}, None)
        assert [row[c] for c in columns] == pytest.approx([expected[c] for c in columns], rel=1e-8)   # metrics.csv: 10 digits
    # the two ratios are two lines in the (H_o, H_c) plane: different boundaries in the base step
    assert m["theory_boundary"].iloc[1] > 1.2 * m["theory_boundary"].iloc[0]


@pytest.mark.parametrize("hold", ["interpolate", "extrapolate-2", "output-derivatives"])
def test_holds_with_rates_give_the_same_bits_on_both_loops(roo, hold):
    """The observer at 5 base steps, the plant and the controller at 10: each target's history at
    its own points (the memoryless controller takes no derivatives: its sources are ahead)."""
    scenario = with_overrides(roo, stop=0.2, step=1e-4, hold=hold,
                              steps={"controller": "10x", "observer": "5x", "plant": "10x"})
    plan = GaussSeidel().plan(scenario)
    copies = {a.every for a in plan.step if a.kind == Kind.COPY}
    assert {5, 10} <= copies
    assert not [a for a in plan.step if a.kind == Kind.SET_REAL_INPUT_DERIVATIVES
                and plan.instances[a.instance] == "controller"]
    stencils = [a for a in plan.step if a.kind == Kind.SET_REAL_INPUT_DERIVATIVES
                and plan.instances[a.instance] == "observer"]
    assert stencils and all((a.every, a.at) == (5, 4) for a in stencils)
    c = simulate(scenario, loop="c")
    python = simulate(scenario, loop="python")
    assert np.array_equal(c.to_numpy(), python.to_numpy())

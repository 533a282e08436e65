"""Khelfi et al. (1996) section 5 reproduced by co-simulation (issue 3).

* the shipped scenarios reproduce their reference CSVs;
* the co-simulation converges to the monolithic closed loop as H -> 0, at first order;
* the paper's claim: for the same pole the reduced-order observer's velocity error is
  clearly smaller than the high-gain observer's with theta = 30 and comparable to theta = 60.
"""
from pathlib import Path

import numpy as np
import pytest

from robofmu.cosim.compare import compare
from robofmu.study.figures import khelfi_figures, khelfi_runs
from robofmu.cosim.master import simulate
from robofmu.study.monolithic import solve
from robofmu.cosim.results import read_result
from robofmu.cosim.scenario import load_scenario, with_overrides

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


@pytest.fixture(scope="module")
def runs(fmu_dir):
    return khelfi_runs(fmu_dir)


def velocity_error_iae(frame, t_max=None):
    """Integral of |dq_hat_i - dq_i| per joint, over [0, t_max]."""
    t = frame["time"].to_numpy()
    keep = t <= t_max if t_max else slice(None)
    return np.array([np.trapezoid(np.abs(frame[f"observer.dq_hat[{i}]"] - frame[f"plant.dq[{i}]"])
                                  .to_numpy()[keep], t[keep]) for i in (1, 2)])


@pytest.mark.parametrize("name", ["p2p_roo", "p2p_hgo30", "p2p_hgo60", "traj_roo", "traj_hgo30", "traj_hgo60"])
def test_shipped_scenarios_reproduce_their_reference_csv(runs, name):
    reference = read_result(SCENARIOS / "reference" / f"khelfi_{name}.csv")
    comparison = compare(runs[name], reference, rtol=1e-7, atol=1e-9)
    assert comparison.within, comparison.table
    assert len(comparison.table) == 14


def test_claim_holds_in_the_continuous_time_limit(fmu_dir):
    """Monolithic closed loop (no sampling): IAE of the velocity error over the 10 s run.
    Measured: p2p roo (0.0331, 0.0323), hgo30 (0.0667, 0.0683), hgo60 (0.0332, 0.0325)."""
    iae = {obs: velocity_error_iae(solve(load_scenario(SCENARIOS / f"khelfi_p2p_{obs}.toml", fmu_dir)))
           for obs in ("roo", "hgo30", "hgo60")}
    assert np.all(iae["roo"] < 0.6 * iae["hgo30"])                 # clearly smaller, same pole
    assert np.all(np.abs(iae["roo"] / iae["hgo60"] - 1) < 0.1)     # comparable to twice the pole


@pytest.mark.parametrize("family", ["p2p", "traj"])
def test_claim_holds_over_the_observer_transient_at_H_1ms(runs, family):
    """The shipped scenarios (H = 1 ms, gauss-seidel), IAE over the first 0.2 s (six time
    constants of the pole -30). Measured p2p: roo (0.0335, 0.0408), hgo30 (0.0676, 0.0729),
    hgo60 (0.0348, 0.0407); traj: roo (0.0346, 0.0328), hgo30 (0.0635, 0.0555), hgo60 (0.0327, 0.0306)."""
    iae = {obs: velocity_error_iae(runs[f"{family}_{obs}"], t_max=0.2) for obs in ("roo", "hgo30", "hgo60")}
    assert np.all(iae["roo"] < 0.65 * iae["hgo30"])
    assert np.all(np.abs(iae["roo"] / iae["hgo60"] - 1) < 0.15)


def test_reduced_order_observer_has_a_first_order_hold_bias(runs):
    """Not in the paper: the reduced-order observer feeds the held measurement through (15)
    and integrates L y with y held, so at H = 1 ms its velocity error does not vanish after the
    transient (about |N| H |dq| / 2), while the high-gain observers' does. Over the whole
    10 s run this bias makes its IAE no better than theta = 30 on joint 1."""
    t = runs["p2p_roo"]["time"].to_numpy()
    late = (t > 0.5) & (t < 1.5)

    def late_error(name):
        f = runs[name]
        return np.max(np.abs(f["observer.dq_hat[1]"] - f["plant.dq[1]"]).to_numpy()[late])

    assert late_error("p2p_roo") > 10 * late_error("p2p_hgo30")
    f = runs["p2p_roo"]
    predicted = 30 * 1e-3 / 2 * np.max(np.abs(f["plant.dq[1]"].to_numpy()[late]))
    assert late_error("p2p_roo") == pytest.approx(predicted, rel=0.5)


def test_cosimulation_converges_to_the_monolithic_reference_at_first_order(fmu_dir):
    base = with_overrides(load_scenario(SCENARIOS / "khelfi_p2p_roo.toml", fmu_dir), stop=0.5)
    signals = ["plant.q[1]", "plant.q[2]", "observer.dq_hat[1]", "observer.dq_hat[2]"]
    orders = {}
    for ordering in ("jacobi", "gauss-seidel"):
        errors = []
        for step in (2e-3, 1e-3, 5e-4):
            s = with_overrides(base, step=step, ordering=ordering)
            table = compare(simulate(s), solve(s), signals).table
            errors.append(table["max_abs"].max())
        assert errors[0] > errors[1] > errors[2]
        orders[ordering] = np.polyfit(np.log([2e-3, 1e-3, 5e-4]), np.log(errors), 1)[0]
        print(f"{ordering}: max error {errors} -> observed order {orders[ordering]:.2f}")
    for order in orders.values():
        assert 0.85 < order < 1.2  # the zero-order hold makes both orderings first order


def test_figures_are_drawn(runs, tmp_path):
    paths = khelfi_figures(tmp_path, runs=runs)
    assert [p.name for p in paths] == [f"khelfi_fig{k}.png" for k in range(1, 9)]
    assert all(p.stat().st_size > 10_000 for p in paths)

"""Each observer FMU, fed the exact plant signals at a fine communication step, drives its
velocity error to zero at the designed rate (issue 2).

The plant swings freely under gravity (zero torque, no friction, so the motion keeps going);
the observer sees its q and the same (zero) torque, starting from dq_hat = 0 while the robot
moves at dq(0) = (1, -1). H = h_int = 0.1 ms keeps the hold bias (|N| H |dq| / 2 for the
reduced-order observer) far below the transient that is fitted.
"""
import numpy as np
import pytest
from scipy.optimize import curve_fit

from robofmu.cosim.master import simulate
from robofmu.cosim.scenario import parse_scenario


def run(fmu_dir, observer: str, parameters: dict, stop=0.5):
    q0 = [1.0, -0.5]
    data = {
        "connections": ["plant.q -> observer.q"],
        "experiment": {"stop": stop, "step": 1e-4, "ordering": "gauss-seidel"},
        "fmus": {
            "plant": {"fmu": "BN2DoF", "parameters": {"q0": q0, "dq0": [1.0, -1.0], "Fv": [0.0, 0.0],
                                                      "h_int": 1e-4, "tau": [0.0, 0.0]}},
            "observer": {"fmu": observer, "parameters": {"Fv": [0.0, 0.0], "h_int": 1e-4, "tau": [0.0, 0.0],
                                                         **parameters}},
        },
    }
    frame = simulate(parse_scenario(data, None, fmu_dir))
    t = frame["time"].to_numpy()
    errors = [(frame[f"observer.dq_hat[{i}]"] - frame[f"plant.dq[{i}]"]).to_numpy() for i in (1, 2)]
    dq = [frame[f"plant.dq[{i}]"].to_numpy() for i in (1, 2)]
    return t, errors, dq


def hold_bias_bound(t, dq, beta_v):
    """1.5 x the quasi-steady hold bias |beta_v| |dq| + H/2 |ddq| (robofmu.study.theory), H = 0.1 ms."""
    ddq = np.gradient(dq, t)
    return 1.5 * (abs(beta_v) * np.max(np.abs(dq)) + 0.5e-4 * np.max(np.abs(ddq)))


def fitted_rate(t, e, model, window):
    keep = (t >= window[0]) & (t <= window[1])
    if model == "single":
        def f(s, a, lam):
            return a * np.exp(-lam * s)
        p0 = [e[keep][0], 20.0]
    else:
        def f(s, a, b, lam):
            return (a + b * s) * np.exp(-lam * s)
        p0 = [e[keep][0], 0.0, 20.0]
    params, _ = curve_fit(f, t[keep], e[keep], p0=p0, maxfev=20000)
    residual = np.max(np.abs(f(t[keep], *params) - e[keep])) / np.max(np.abs(e[keep]))
    return params[-1], residual


@pytest.mark.parametrize("pole", [-30.0, -60.0])
def test_reduced_order_observer_decays_at_its_pole(fmu_dir, pole):
    t, errors, dqs = run(fmu_dir, "ReducedOrderObserver", {"N": [pole, pole], "dq_hat0": [0.0, 0.0]})
    for e, dq in zip(errors, dqs):
        rate, residual = fitted_rate(t, e, "single", (0.0, 4.0 / abs(pole)))
        assert rate == pytest.approx(abs(pole), rel=0.05), rate
        assert residual < 0.02
        # what remains is the sample-and-hold bias, first order: |N| H / 2 |dq|
        assert np.max(np.abs(e[t > 8.0 / abs(pole)])) < hold_bias_bound(t, dq, abs(pole) * 1e-4 / 2)


@pytest.mark.parametrize("theta", [30.0, 60.0])
def test_high_gain_observer_decays_at_its_double_pole(fmu_dir, theta):
    t, errors, dqs = run(fmu_dir, "HighGainObserver", {"theta": theta, "q_hat0": [1.0, -0.5], "dq_hat0": [0.0, 0.0]})
    for e, dq in zip(errors, dqs):
        rate, residual = fitted_rate(t, e, "double", (0.0, 6.0 / theta))
        assert rate == pytest.approx(theta, rel=0.05), rate
        assert residual < 0.02
        # what remains is the hold bias: theta^2 H^2 / 12 |dq| + H / 2 |ddq|
        assert np.max(np.abs(e[t > 12.0 / theta])) < hold_bias_bound(t, dq, theta**2 * 1e-8 / 12)

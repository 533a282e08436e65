"""Metrics of robofmu.study.metrics on synthetic signals with known answers."""
import math

import numpy as np
import pandas as pd
import pytest

from robofmu.study import metrics as m

T = np.arange(0.0, 2.0 + 1e-12, 1e-3)


@pytest.mark.parametrize("lam", [5.0, 30.0, 60.0, 150.0])
def test_decay_rate_of_an_exponential_with_a_noise_floor_is_within_2_percent(lam):
    rng = np.random.default_rng(1)
    e = 1.4 * np.exp(-lam * T) + 1e-4 * rng.standard_normal(len(T))
    assert m.decay_rate(T, e) == pytest.approx(lam, rel=0.02)


def test_decay_rate_ignores_a_slowly_varying_floor_and_oscillation():
    # the transient of an observer on top of a hold bias that follows the robot's slow motion,
    # with a sign change of the bias, and an alternating (Euler, theta H > 1) transient sequence
    bias = 0.02 * np.cos(2.0 * T)
    e = -1.4 * np.exp(-30.0 * T) + bias
    assert m.decay_rate(T, e) == pytest.approx(30.0, rel=0.02)
    alternating = 1.4 * (-0.9) ** np.arange(len(T))          # |e_k| = 1.4 * 0.9^k, H = 1 ms
    assert m.decay_rate(T, alternating) == pytest.approx(-math.log(0.9) / 1e-3, rel=0.02)


def test_decay_rate_is_nan_without_a_transient():
    assert math.isnan(m.decay_rate(T[:3], np.ones(3)))
    assert math.isnan(m.decay_rate(T, np.full(len(T), np.nan)))


def test_envelope_is_the_future_maximum():
    assert m.envelope(np.array([1.0, -3.0, 2.0, 0.5, -1.0])).tolist() == [3.0, 3.0, 2.0, 1.0, 1.0]


def test_floor_settling_integral_tracking():
    e = np.where(T < 1.0, 1.0, 0.001)
    assert m.error_floor(T, e) == pytest.approx(0.001)                       # last 20 %: t >= 1.6
    assert m.error_floor(T, np.sin(2 * np.pi * 50 * T)) == pytest.approx(1 / math.sqrt(2), rel=1e-2)
    assert m.settling_time(T, e, tol=0.01) == pytest.approx(1.0)
    assert math.isnan(m.settling_time(T, np.ones_like(T), tol=0.01))
    assert m.settling_time(T, np.zeros_like(T)) == 0.0
    assert m.integral_abs(T, -2.0 * np.exp(-4.0 * T)) == pytest.approx(0.5 * (1 - math.exp(-8)), rel=1e-5)  # trapezoid: O(h^2)
    ramp = T.copy()                                                          # tracking error = t
    assert m.tracking_max(T, ramp) == pytest.approx(2.0)
    assert m.tracking_rms(T, ramp) == pytest.approx(math.sqrt(np.mean(T[T >= 1.0] ** 2)))
    assert m.tracking_rms(T, ramp, after=1.5) == pytest.approx(math.sqrt(np.mean(T[T >= 1.5] ** 2)))


def test_divergence_rules():
    decaying = np.exp(-3 * T)
    assert m.divergence(T, decaying) == (False, pytest.approx(math.nan, nan_ok=True))
    growing = 0.1 * np.exp(2 * T)                   # exceeds the first-20 % maximum 0.1 e^0.8 at t = 0.4
    diverged, when = m.divergence(T, growing)
    assert diverged and when == pytest.approx(0.401, abs=2e-3)
    assert m.divergence(T, decaying, failed_time=0.7) == (True, 0.7)
    with_nan = decaying.copy()
    with_nan[1500] = np.nan
    assert m.divergence(T, with_nan) == (True, pytest.approx(1.5))


def test_largest_stable_step_and_fitted_order():
    steps = [1e-3, 1e-2, 2e-3, 5e-2, 2e-2]
    assert m.largest_stable_step(steps, [False, False, False, True, False]) == 2e-2
    assert m.largest_stable_step(steps, [False, True, False, False, False]) == 2e-3  # 2e-2 is above a failure
    assert math.isnan(m.largest_stable_step(steps, [True, False, False, False, False]))
    assert m.largest_stable_step(steps, [False] * 5) == 5e-2
    h = np.geomspace(1e-4, 1e-2, 9)
    assert m.fitted_order(h, 3.0 * h**2) == pytest.approx(2.0)
    assert m.fitted_order(h, 0.5 * h) == pytest.approx(1.0)
    assert math.isnan(m.fitted_order([1e-3], [1.0]))


def test_run_metrics_of_a_synthetic_run():
    rng = np.random.default_rng(2)
    dq = np.column_stack([np.cos(T), -np.cos(T)])
    err = np.column_stack([-np.exp(-30 * T), np.exp(-30 * T)]) + 1e-5 * rng.standard_normal((len(T), 2))
    frame = pd.DataFrame({"time": T, "plant.q[1]": np.sin(T), "plant.q[2]": -np.sin(T),
                          "plant.dq[1]": dq[:, 0], "plant.dq[2]": dq[:, 1],
                          "observer.dq_hat[1]": dq[:, 0] + err[:, 0], "observer.dq_hat[2]": dq[:, 1] + err[:, 1],
                          "reference.q_ref[1]": 0 * T, "reference.q_ref[2]": 0 * T})
    r = m.run_metrics(frame)
    assert r["rate"] == pytest.approx(30.0, rel=0.02)
    assert r["rate_1"] == pytest.approx(30.0, rel=0.02) and r["rate_2"] == pytest.approx(30.0, rel=0.02)
    assert r["floor_1"] == pytest.approx(1e-5, rel=0.2)
    assert r["iae"] == pytest.approx(math.sqrt(2) / 30, rel=0.02)
    assert r["diverged"] is False
    assert r["tracking_max"] == pytest.approx(math.sqrt(2), rel=1e-6)   # sqrt(2) |sin t|, t >= 1: at pi/2
    window = T >= 1.6 - 1e-12
    assert r["vv_floor"] == pytest.approx(np.mean(2 * np.cos(T[window]) ** 2), rel=1e-9)
    assert r["aa_floor"] == pytest.approx(np.mean(2 * np.sin(T[window]) ** 2), rel=1e-3)

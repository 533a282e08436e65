"""The discretization theory of robofmu.study.theory: closed forms against independent recursions,
the sampled linearized loop against the nonlinear map and against real co-simulation steps,
and the predictions against real runs."""
import math
from pathlib import Path

import numpy as np
import pytest

from robofmu.cosim.master import RunFailed, simulate
from robofmu.cosim.scenario import load_scenario, with_overrides
from robofmu.study import theory as th
from robofmu.study.metrics import error_floor, run_metrics
from robofmu.study.model_loop import jacobian
from robomodels import high_gain, reduced_order

HOLD = {"jacobi": "start", "gauss-seidel": "end"}   # the observer steps after the plant in every Khelfi scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


# ------------------------------------------------------------ bias: closed forms
def _simulate_roo_bias(N, H, ordering, integrator, v=0.7, steps=None):
    """Independent check: the per-joint ROO recursion (z' = N z + L y_bar, output z - N q_{k+1},
    R2 = 1) on a ramp, integrated with many small RK4 substeps or one Euler step."""
    L = -N * N
    z, q = 0.0, 0.0
    for _ in range(steps or int(1.0 / H)):          # 30 time constants: the transient is gone
        q_next = q + v * H
        y = q if ordering == "jacobi" else q_next
        if integrator == "euler":
            z = z + H * (N * z + L * y)
        else:
            n = 50
            h = H / n
            for _ in range(n):
                f = lambda zz: N * zz + L * y  # noqa: E731
                k1 = f(z); k2 = f(z + h / 2 * k1); k3 = f(z + h / 2 * k2); k4 = f(z + h * k3)  # noqa: E702
                z += h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        q = q_next
    return (z - N * q - v) / v


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
@pytest.mark.parametrize("ordering", ["jacobi", "gauss-seidel"])
@pytest.mark.parametrize("H", [1e-3, 1e-2])
def test_roo_bias_matches_an_independent_recursion(H, ordering, integrator):
    expected = _simulate_roo_bias(-30.0, H, ordering, integrator)
    assert reduced_order.hold_bias(-30.0, H, HOLD[ordering], integrator) == pytest.approx(expected, rel=1e-6, abs=1e-12)


def test_roo_bias_is_first_order_with_opposite_signs():
    for H in (1e-4, 1e-3):
        x = 30 * H
        bj, bg = reduced_order.hold_bias(-30, H, "start"), reduced_order.hold_bias(-30, H, "end")
        assert bj == pytest.approx(x / 2, rel=2 * x) and bg == pytest.approx(-x / 2, rel=2 * x)
        assert bj - bg == pytest.approx(x, rel=1e-9)
    assert reduced_order.hold_bias(-30, 1e-3, "start", "euler") == 0.0
    assert reduced_order.hold_bias(-30, 1e-3, "end", "euler") == pytest.approx(-0.03)


def _simulate_hgo_bias(theta, H, ordering, a=0.0, v0=0.7, steps=600):
    """Independent check of the HGO: fine RK4 of x_hat' = A x_hat + a e2 - K (q_hat - y_bar) against
    the exact motion q = q_k + v s + a s^2 / 2; returns the velocity error at the last point."""
    k1, k2 = 2 * theta, theta**2
    qh, vh, q, v = 0.0, v0, 0.0, v0
    for _ in range(steps):
        q_next = q + v * H + a * H * H / 2
        y = q if ordering == "jacobi" else q_next
        n = 40
        h = H / n
        for _ in range(n):
            f = lambda s: np.array([s[1] - k1 * (s[0] - y), a - k2 * (s[0] - y)])  # noqa: E731
            s = np.array([qh, vh])
            r1 = f(s); r2 = f(s + h / 2 * r1); r3 = f(s + h / 2 * r2); r4 = f(s + h * r3)  # noqa: E702
            qh, vh = s + h / 6 * (r1 + 2 * r2 + 2 * r3 + r4)
        q, v = q_next, v + a * H
    return vh - v, v


@pytest.mark.parametrize("ordering", ["jacobi", "gauss-seidel"])
def test_hgo_bias_matches_an_independent_recursion_and_is_second_order(ordering):
    for H in (2e-3, 1e-2):
        error, v = _simulate_hgo_bias(30.0, H, ordering)
        assert high_gain.hold_bias(30.0, H, HOLD[ordering]) == pytest.approx(error / v, rel=1e-4)
    assert high_gain.hold_bias(30, 1e-4, HOLD[ordering]) == pytest.approx(-900 * 1e-8 / 12, rel=1e-3)
    assert high_gain.hold_bias(30, 1e-3, "start") == pytest.approx(high_gain.hold_bias(30, 1e-3, "end"), rel=1e-9)
    assert high_gain.hold_bias(30, 1e-3, HOLD[ordering], "euler") == 0.0


@pytest.mark.parametrize("ordering, sign", [("jacobi", -1), ("gauss-seidel", 1)])
def test_hgo_acceleration_bias_is_first_order_with_opposite_signs(ordering, sign):
    H, a = 2e-3, 3.0
    bv, ba = high_gain.hold_bias_coefficients(30.0, H, HOLD[ordering])
    error, v = _simulate_hgo_bias(30.0, H, ordering, a=a)
    assert bv * v + ba * a == pytest.approx(error, rel=1e-3)
    assert ba == pytest.approx(sign * H / 2, rel=0.01)
    bv, ba = reduced_order.hold_bias_coefficients(-30.0, H, HOLD[ordering])
    assert bv == pytest.approx(reduced_order.hold_bias(-30.0, H, HOLD[ordering]), rel=1e-9)
    assert ba == pytest.approx(sign * H / 2, rel=0.05)


def test_euler_step_limit():
    for poles, A_obs in (([-30.0], [[-30.0]]), ([-30.0, -30.0], high_gain.error_matrix(30.0)),
                         ([-60.0, -60.0], high_gain.error_matrix(60.0))):
        pole = poles[0]
        limit = th.euler_step_limit(poles)
        assert limit == 2 / abs(pole)
        rho = lambda H: max(abs(np.linalg.eigvals(th.observer_step_matrix(A_obs, H, "euler"))))  # noqa: E731
        assert rho(0.99 * limit) < 1 < rho(1.01 * limit)
        assert th.observer_rate(A_obs, 1e-3, "rk4") == pytest.approx(abs(pole))
        assert th.observer_rate(A_obs, 0.5 / abs(pole), "euler") == pytest.approx(2 * abs(pole) * math.log(2))
    assert th.euler_step_limit([complex(-3, 4)]) == pytest.approx(6 / 25)   # |1 + H p| < 1 <=> H < -2 Re p / |p|^2


# ------------------------------------------------------------ sampled closed loop
@pytest.fixture(scope="module")
def loops(fmu_dir):
    return {name: (load_scenario(SCENARIOS / f"khelfi_p2p_{name}.toml", fmu_dir),
                   th.SampledLoop.from_scenario(load_scenario(SCENARIOS / f"khelfi_p2p_{name}.toml", fmu_dir)))
            for name in ("roo", "hgo30")}


@pytest.mark.parametrize("name", ["roo", "hgo30"])
@pytest.mark.parametrize("ordering", ["jacobi", "gauss-seidel"])
@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_linear_one_step_matrix_is_the_jacobian_of_the_nonlinear_step(loops, name, ordering, integrator):
    _, loop = loops[name]
    s0 = loop.equilibrium()
    H = 0.0237
    assert np.allclose(loop.step(s0, H, ordering, integrator), s0, atol=1e-12)
    numeric = jacobian(lambda s: loop.step(s, H, ordering, integrator), s0, eps=1e-6)
    assert np.allclose(loop.matrix(H, ordering, integrator), numeric, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("name", ["roo", "hgo30"])
@pytest.mark.parametrize("ordering", ["jacobi", "gauss-seidel"])
def test_nonlinear_step_is_the_masters_step(loops, fmu_dir, name, ordering):
    """Five real co-simulation steps from a perturbed state equal five steps of the Python map."""
    scenario, loop = loops[name]
    H, steps = 0.02, 5
    q0, dq0, dq_hat0 = np.array([0.3, -0.2]), np.array([0.5, 0.4]), np.array([0.1, -0.3])
    settings = {"plant.q0": q0.tolist(), "plant.dq0": dq0.tolist(), "observer.dq_hat0": dq_hat0.tolist(),
                "observer.integrator": "euler"}
    if name != "roo":
        settings["observer.q_hat0"] = q0.tolist()
    frame = simulate(with_overrides(scenario, step=H, stop=steps * H, ordering=ordering, settings=settings))
    w0 = (reduced_order.initial_z(loop.observer.design, q0, dq_hat0) if name == "roo"
          else np.concatenate([q0, dq_hat0]))
    s = np.concatenate([q0, dq0, w0])
    for _ in range(steps):
        s = loop.step(s, H, ordering, "euler")
    last = frame.iloc[-1]
    q, dq = s[:2], s[2:4]
    dq_hat = loop.observer.outputs(0.0, s[4:], {"q": q})["dq_hat"]
    assert np.allclose([last["plant.q[1]"], last["plant.q[2]"]], q, rtol=1e-9, atol=1e-12)
    assert np.allclose([last["plant.dq[1]"], last["plant.dq[2]"]], dq, rtol=1e-9, atol=1e-12)
    assert np.allclose([last["observer.dq_hat[1]"], last["observer.dq_hat[2]"]], dq_hat, rtol=1e-9, atol=1e-12)


def test_predicted_stability_boundary_separates_real_runs(loops, fmu_dir):
    """Near the set-point (the linearization's domain) the co-simulation decays for rho < 1
    and grows for rho > 1, on both sides of the predicted boundary."""
    scenario, loop = loops["hgo30"]
    for ordering, integrator in (("jacobi", "rk4"), ("gauss-seidel", "euler")):
        boundary = loop.stability_boundary(ordering, integrator)
        for factor, grows in ((0.85, False), (1.15, True)):
            H = boundary * factor
            H = 1.2 / round(1.2 / H)              # a whole number of steps in the run
            rho = loop.spectral_radius(H, ordering, integrator)
            assert (rho > 1) == grows
            settings = {"plant.q0": [0.02, -0.02], "plant.dq0": [0.0, 0.0], "observer.q_hat0": [0.02, -0.02],
                        "observer.dq_hat0": [0.0, 0.0], "observer.integrator": integrator}
            try:
                f = simulate(with_overrides(scenario, step=H, stop=1.2 * 5 if not grows else 1.2 * 3,
                                        ordering=ordering, settings=settings))
            except RunFailed:
                assert grows, (ordering, integrator, H, rho)      # grew until the state left the reals
                continue
            size = np.abs(f[["plant.q[1]", "plant.q[2]"]].to_numpy()).max(axis=1)
            early, late = size[: len(size) // 5].max(), size[-len(size) // 5:].max()
            assert (late > early) == grows, (ordering, integrator, H, rho, early, late)


@pytest.mark.parametrize("name, ordering, tol", [("roo", "jacobi", 0.05), ("roo", "gauss-seidel", 0.05),
                                                 ("hgo30", "gauss-seidel", 0.35)])
def test_predicted_floor_matches_real_runs(loops, name, ordering, tol):
    """The quasi-steady hold bias predicts the error floor of the Khelfi p2p runs (2 s, H = 2 ms)."""
    scenario, loop = loops[name]
    H = 2e-3
    f = simulate(with_overrides(scenario, step=H, stop=2.0, ordering=ordering))
    r = run_metrics(f)
    assert th.measurement_hold(scenario, ordering) == HOLD[ordering]
    predicted = th.predicted_floor(loop.observer, H, HOLD[ordering], "rk4", r["vv_floor"], r["va_floor"], r["aa_floor"])
    assert r["floor"] == pytest.approx(predicted, rel=tol)
    assert error_floor(f["time"].to_numpy(), np.zeros(len(f))) == 0.0


# ------------------------------------------------------------ holds (issue 11)
from robomodels import holds  # noqa: E402
from robomodels.vdc_study import VDCObserverStudy  # noqa: E402


def test_each_holds_measurement_error_is_its_stated_polynomial():
    """e(s) = u(s) - q(t_k + s) from the signals' own stencil weights, against the closed forms
    of robomodels.holds (v = 0.7, a = 3, no jerk)."""
    H, v, a = 2e-3, 0.7, 3.0
    s = np.linspace(0, H, 7)
    closed = {"start": -v * s - a * s ** 2 / 2, "end": v * (H - s) + a * (H ** 2 - s ** 2) / 2,
              "interpolate": a * s * (H - s) / 2, "extrapolate": -a * s * (H + s) / 2,
              "taylor": -a * s ** 2 / 2, "extrapolate-2": 0 * s}
    for name, expected in closed.items():
        E = holds.measurement_error(name, H)
        got = sum(s ** m * (E[m] @ [v, a, 0.0]) for m in range(4))
        assert got == pytest.approx(expected, abs=1e-15), name


def _simulate_roo_signal_bias(N, H, signal, a=3.0, v0=0.7):
    """Independent check: the per-joint ROO error recursion (model term = the true acceleration)
    fed the hold's polynomial of q = v s + a s^2/2, fine RK4; returns eps at the last point."""
    z, q, v, q_prev = v0, 0.0, v0, -v0 * H + a * H * H / 2
    for _ in range(int(1.0 / H)):
        q_next = q + v * H + a * H * H / 2
        slope = {"interpolate": (q_next - q) / H, "extrapolate": (q - q_prev) / H, "taylor": v}[signal]
        n = 50
        h = H / n
        for j in range(n):
            f = lambda zz, w: N * zz - N * N * (q + slope * w) + a  # noqa: E731
            w = j * h
            k1 = f(z, w); k2 = f(z + h / 2 * k1, w + h / 2); k3 = f(z + h / 2 * k2, w + h / 2); k4 = f(z + h * k3, w + h)  # noqa: E702,E501
            z += h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        q_prev, q, v = q, q_next, v + a * H
    return z - N * q - v


@pytest.mark.parametrize("signal, leading", [("interpolate", 1 / 12), ("extrapolate", -5 / 12), ("taylor", -1 / 6)])
def test_roo_bias_under_a_first_order_hold_is_second_order(signal, leading):
    """beta_v = 0 and beta_a = leading N H^2 + O(H^3) (robomodels.reduced_order's closed form),
    against an independent recursion and the generic robomodels.holds.quasi_steady_bias."""
    N = -30.0
    for H in (1e-3, 4e-3):
        bv, ba = reduced_order.hold_bias_coefficients(N, H, signal)
        assert bv == 0.0
        assert 3.0 * ba == pytest.approx(_simulate_roo_signal_bias(N, H, signal), rel=1e-6)
        assert (bv, ba) == pytest.approx(holds.quasi_steady_bias([[N]], [-N * N], [1.0], H, signal), rel=1e-9, abs=1e-18)
    H = 1e-4
    assert reduced_order.hold_bias_coefficients(N, H, signal)[1] == pytest.approx(leading * N * H * H, rel=2e-3)
    assert reduced_order.hold_bias(N, H, signal) == 0.0
    assert reduced_order.hold_bias_coefficients(N, H, signal, "euler") == reduced_order.hold_bias_coefficients(
        N, H, "start", "euler")


def test_the_generic_bias_reproduces_the_closed_forms_of_the_zero_order_holds():
    for H in (1e-3, 1e-2):
        for signal in ("start", "end"):
            for integrator in ("rk4", "euler"):
                roo = reduced_order.hold_bias_coefficients(-30.0, H, signal, integrator)
                assert holds.quasi_steady_bias([[-30.0]], [-900.0], [1.0], H, signal, integrator, image=[-30.0]) == \
                    pytest.approx(roo, rel=1e-9, abs=1e-15)
                hgo = high_gain.hold_bias_coefficients(30.0, H, signal, integrator)
                assert holds.quasi_steady_bias(high_gain.error_matrix(30.0), high_gain.gain(30.0), [0.0, 1.0], H, signal,
                                               integrator, image=[1.0, 0.0]) == pytest.approx(hgo, rel=1e-9, abs=1e-15)


def test_hgo_bias_under_a_first_order_hold_matches_an_independent_recursion():
    """Interpolation: fine RK4 of the high-gain observer fed the chord of q = v s + a s^2/2."""
    theta, a, v0 = 30.0, 3.0, 0.7
    for H in (1e-3, 2e-3):
        k1, k2 = 2 * theta, theta ** 2
        qh, vh, q, v = 0.0, v0, 0.0, v0
        for _ in range(600):
            q_next = q + v * H + a * H * H / 2
            n, h = 40, H / 40
            for j in range(n):
                y = lambda w: q + (q_next - q) * w / H  # noqa: E731
                f = lambda st, w: np.array([st[1] - k1 * (st[0] - y(w)), a - k2 * (st[0] - y(w))])  # noqa: E731
                st, w = np.array([qh, vh]), j * h
                r1 = f(st, w); r2 = f(st + h / 2 * r1, w + h / 2); r3 = f(st + h / 2 * r2, w + h / 2); r4 = f(st + h * r3, w + h)  # noqa: E702,E501
                qh, vh = st + h / 6 * (r1 + 2 * r2 + 2 * r3 + r4)
            q, v = q_next, v + a * H
        bv, ba = high_gain.hold_bias_coefficients(theta, H, "interpolate")
        assert bv * v + ba * a == pytest.approx(vh - v, rel=2e-2)       # both about 1e-10: O(H^4)
    assert abs(high_gain.hold_bias_coefficients(theta, 1e-3, "extrapolate")[1]) == pytest.approx(
        theta ** 2 * 1e-9 / 12, rel=0.02)                                  # theta^2 H^3 / 12


def test_the_vdc_joint_observer_bias_is_first_order_held_and_second_order_interpolated(fmu_dir):
    """robomodels.vdc_study: the joint observer (25) feeds the held q through with L = ell + 1/I_m:
    a zero-order hold's bias is about +- L H/2 (210 1/s: 0.105 at 1 ms), a first-order hold's
    beta_v is 0; the link observer (17) is the reduced-order structure with the pole -M^-1 L_B."""
    observer = th.with_role(load_scenario(SCENARIOS / "humaloja_vdc2.toml", fmu_dir), "observer").study
    assert isinstance(observer, VDCObserverStudy) and observer.L[0] == pytest.approx(210.0)
    for H in (1e-4, 1e-3):
        start, end = (observer.bias_coefficients(H, s)[0] for s in ("start", "end"))
        assert start == pytest.approx(210 * H / 2, rel=0.05) and end == pytest.approx(-210 * H / 2, rel=0.05)
        assert observer.bias_coefficients(H, "interpolate")[0] == 0.0
    ratio = observer.bias_coefficients(1e-3, "interpolate")[1] / observer.bias_coefficients(5e-4, "interpolate")[1]
    assert ratio == pytest.approx(4.0, rel=0.02)                          # second order
    B_v, B_a = observer.link_bias_coefficients(0, 1e-3, "start")
    gamma = np.linalg.eigvals(observer.link_gain(0))
    assert sorted(np.linalg.eigvals(B_v).real) == pytest.approx(
        sorted(reduced_order.hold_bias(-g, 1e-3, "start") for g in gamma.real), rel=1e-6)


@pytest.mark.parametrize("hold, ordering", [("interpolate", "gauss-seidel"), ("extrapolate", "jacobi"),
                                            ("output-derivatives", "gauss-seidel")])
def test_the_sampled_loop_follows_the_holds(loops, fmu_dir, hold, ordering):
    """With a hold the plan's sample history is state too: the linear one-step matrix is the
    Jacobian of the nonlinear step, and five real co-simulation steps equal five steps of the map."""
    scenario, loop = loops["roo"]
    s0 = loop.equilibrium(ordering, hold)
    H = 0.0237
    assert len(s0) > 6 and np.allclose(loop.step(s0, H, ordering, "rk4", hold), s0, atol=1e-12)
    numeric = jacobian(lambda s: loop.step(s, H, ordering, "rk4", hold), s0, eps=1e-6)
    assert np.allclose(loop.matrix(H, ordering, "rk4", hold=hold), numeric, rtol=1e-6, atol=1e-7)
    H, steps = 0.02, 5
    q0, dq0, dq_hat0 = np.array([0.3, -0.2]), np.array([0.5, 0.4]), np.array([0.1, -0.3])
    settings = {"plant.q0": q0.tolist(), "plant.dq0": dq0.tolist(), "observer.dq_hat0": dq_hat0.tolist()}
    frame = simulate(with_overrides(scenario, step=H, stop=steps * H, ordering=ordering, settings=settings, hold=hold))
    moved = th.SampledLoop.from_scenario(with_overrides(scenario, settings=settings))
    model = moved._model_loop(ordering, None, hold)
    model.initialize(scenario.start)
    s = np.concatenate([model.state(), model.bus[model.memory]])
    for _ in range(steps):
        s = model.one_step(s, scenario.start, H)
    last = frame.iloc[-1]
    assert np.allclose([last["plant.q[1]"], last["plant.q[2]"]], s[:2], rtol=1e-9, atol=1e-12)
    assert np.allclose([last["observer.dq_hat[1]"], last["observer.dq_hat[2]"]],
                       model.output_values(0.0)[[model.output_names().index(f"observer.dq_hat[{i}]") for i in (1, 2)]],
                       rtol=1e-9, atol=1e-12)


def test_extrapolation_moves_the_stability_boundary(loops):
    """The sampled loop's boundary under each hold (khelfi_p2p_roo, rk4): extrapolating the torque
    and the measurement destabilizes earlier than holding them (measured in the shipped study)."""
    _, loop = loops["roo"]
    boundary = {(o, h): loop.stability_boundary(o, "rk4", points=60, hold=h)
                for o, h in [("jacobi", "zero-order"), ("jacobi", "extrapolate"), ("gauss-seidel", "zero-order"),
                             ("gauss-seidel", "interpolate")]}
    assert boundary[("jacobi", "extrapolate")] == pytest.approx(0.0437, rel=0.01)
    assert boundary[("jacobi", "extrapolate")] < 0.8 * boundary[("jacobi", "zero-order")]          # 0.0597
    assert boundary[("gauss-seidel", "interpolate")] < 0.4 * boundary[("gauss-seidel", "zero-order")]  # 0.0546, 0.145

"""The VDC observers on what Assumption 4.1 grants (q and tau), and Theorem 6.3 along real runs.

The observers take the measured q and tau and the controller's own required tau_a,r and F_ff
(README.md, "What the VDC observers are given"); the plant's tau_a, F*, P, V and dq are
evaluation-only outputs. Short runs of the shipped scenarios, every communication point
recorded, FMUs built once per session (``fmu_dir``).
"""
from pathlib import Path

import numpy as np
import pytest

import robofmu
from robofmu.cosim.scenario import load_scenario
from robomodels import vdc, vdc_theory

REPO = Path(__file__).resolve().parent.parent
SCENARIOS = sorted((REPO / "scenarios").glob("*.toml"))
EVALUATION_ONLY = "Evaluation only"


def run(name, fmu_dir, extra=(), **overrides):
    scenario = load_scenario(REPO / "scenarios" / f"{name}.toml", fmu_dir)
    scenario.record_every = 1
    n = joints_of(scenario)
    scenario.record = scenario.record + [(fmu, f"{base}[{i}]") for fmu, base in extra for i in range(1, n + 1)]
    return scenario, robofmu.run(scenario, **overrides)


def joints_of(scenario) -> int:
    return sum(1 for name in scenario.instances["plant"].fmu.outputs if name.startswith("q["))


def signal(frame, base):
    n = sum(1 for c in frame.columns if c.startswith("plant.q["))
    return np.stack([frame[f"{base}[{i}]"].to_numpy() for i in range(1, n + 1)], axis=1)


def link_signal(frame, base, components=("x", "y", "omega")):
    return np.stack([signal(frame, f"{base}_{c}") for c in components], axis=2)


def vector(parameters, name, n):
    return np.array([parameters[f"{name}[{i}]"] for i in range(1, n + 1)])


def errors(frame):
    """The arguments of vdc.lyapunov / vdc_theory.error_vector from a recorded run."""
    return (link_signal(frame, "controller.V_r"), link_signal(frame, "plant.V"), link_signal(frame, "observer.V_hat"),
            signal(frame, "controller.dq_r"), signal(frame, "plant.dq"), signal(frame, "observer.dq_hat"),
            signal(frame, "observer.q_hat"), signal(frame, "plant.q"))


def chain_and_gains(scenario):
    from robofmu.study.models import study_models, with_role

    chain = with_role(scenario, "plant", study_models(scenario)).study.chain
    n = chain.n
    observer, controller = (scenario.instances[name].real_parameters for name in ("observer", "controller"))
    gains = {name: vector(observer, name, n) for name in ("ell", "L_B")}
    gains.update({name: vector(controller, name, n) for name in ("K_B", "k", "lam", "V_bound")})
    return chain, gains


# ------------------------------------------------------------ what the observers are given
@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_no_input_is_connected_from_an_evaluation_only_output(path, fmu_dir):
    scenario = load_scenario(path, fmu_dir)
    evaluation_only = set()
    for name, instance in scenario.instances.items():
        for variable in instance.fmu.model_description.modelVariables:
            if variable.causality == "output" and (variable.description or "").startswith(EVALUATION_ONLY):
                evaluation_only.add((name, variable.name))
    if path.stem.startswith("humaloja_vdc"):
        n = joints_of(scenario)
        assert {("plant", f"{base}[{i}]") for base in ("dq", "tau_a", "Fstar_x", "Fstar_y", "Fstar_m", "P_x", "P_y",
                                                        "P_phi", "V_x", "V_y", "V_omega")
                for i in range(1, n + 1)} <= evaluation_only
        assert {c.input.split("[")[0] for c in scenario.connections if c.target == "observer"} == \
            {"q", "tau", "tau_a", "Fstar_x", "Fstar_y", "Fstar_m"}
    connected = [str(c) for c in scenario.connections if (c.source, c.output) in evaluation_only]
    assert connected == []


# ------------------------------------------------ the observers' convergence vs the analysis
@pytest.fixture(scope="module")
def initial_error_run(fmu_dir):
    """humaloja_vdc2 with an initial velocity error in both observers (dq_hat(0) = (2, -2)
    rad/s, so V_hat(0) - V(0) = (8) of it) besides q_hat(0) - q(0) = -0.2, at H = 1 ms."""
    return run("humaloja_vdc2", fmu_dir, extra=[("plant", "tau_a"), ("controller", "tau_a_cmd")], step=1e-3,
               stop=0.6, settings={"observer.dq_hat0": [2.0, -2.0], "plant.h_int": 1e-3})


def test_link_observer_converges_from_an_initial_error_at_the_analysed_rate(initial_error_run):
    """With F_ff for F* the link observer's error is (18) forced by the control error
    (vdc_theory.link_observer_forced_error); the rest decays at L_B / max eig M_B = 76.4 1/s."""
    scenario, frame = initial_error_run
    chain, gains = chain_and_gains(scenario)
    t = frame["time"].to_numpy()
    V_r, V, V_hat = (link_signal(frame, b) for b in ("controller.V_r", "plant.V", "observer.V_hat"))
    forced = vdc_theory.link_observer_forced_error(chain, gains["L_B"], t, V_r - V, V_hat[:, :, 2])
    rest = (V_hat - V_r) - forced
    norm = np.sqrt(np.einsum("tia,iab,tib->t", rest, chain.M, rest))
    predicted = vdc_theory.link_observer_rate(chain, gains["L_B"]).min()
    assert predicted == pytest.approx(200.0 / 2.618, rel=1e-3)
    assert norm[0] == pytest.approx(np.sqrt(12.0))                       # ||V_hat(0) - V(0)||_M
    fitted = vdc_theory.decay_rate(t, norm, 0.005, 0.05)
    assert fitted == pytest.approx(predicted, rel=0.03)                 # measured: 77.3 vs 76.4
    # the error itself: from 3.5 to below 1e-2 in 0.15 s, though the control error it excited
    # (V_r - V up to ~1) drives it on
    delta = V_hat - V
    size = np.sqrt(np.einsum("tia,iab,tib->t", delta, chain.M, delta))
    assert size[t >= 0.15].max() < 1e-2 and np.sqrt(np.einsum("tia,iab,tib->t", V_r - V, chain.M, V_r - V)).max() > 0.5


def test_joint_observer_converges_from_an_initial_error_at_the_analysed_rate(initial_error_run):
    """With tau_a,cmd = tau - I_m qddot_r - f_c(qdot_r) for tau_a the joint observer's error is
    (26) forced by tau_a - tau_a,cmd; the rest decays at the slower root of (26), 9.50 1/s."""
    scenario, frame = initial_error_run
    chain, gains = chain_and_gains(scenario)
    t = frame["time"].to_numpy()
    e = signal(frame, "observer.q_hat") - signal(frame, "plant.q")
    forced = vdc_theory.joint_observer_forced_error(chain, gains["ell"], t,
                                                    signal(frame, "plant.tau_a") - signal(frame, "controller.tau_a_cmd"),
                                                    signal(frame, "plant.dq"))
    predicted = vdc_theory.joint_observer_rate(chain, gains["ell"])
    np.testing.assert_allclose(predicted, 9.501, rtol=1e-3)
    for i in range(chain.n):
        fitted = vdc_theory.decay_rate(t, np.abs(e[:, i] - forced[:, i]), 0.1, 0.5)
        assert fitted == pytest.approx(predicted[i], rel=0.02)          # measured: 9.51, 9.52


# --------------------------------------------------------- Theorem 6.3 along the shipped runs
@pytest.fixture(scope="module")
def shipped_2(fmu_dir):
    extra = [("plant", b) for b in ("tau_a", "Fstar_x", "Fstar_y", "Fstar_m")]
    extra += [("controller", b) for b in ("tau_a_r", "Fstar_ff_x", "Fstar_ff_y", "Fstar_ff_m")]
    return run("humaloja_vdc2", fmu_dir, extra=extra, stop=1.0)


def test_region_41_and_the_velocity_bound(shipped_2):
    """Section 7 starts ~600 times outside the region (41): the proof bounds nothing there, so
    V_bound must be given (the scenario says so); inside the region it would follow from (41)."""
    scenario, frame = shipped_2
    chain, gains = chain_and_gains(scenario)
    x0 = float(np.linalg.norm(vdc_theory.error_vector(gains["ell"], *errors(frame))[0]))
    assert x0 == pytest.approx(0.2 * 200.0 * np.sqrt(2.0))              # s_i(0) = ell (q_hat - q)(0)
    reference = scenario.instances["reference"].real_parameters
    dq_d_max = vector(reference, "b", 2) * vector(reference, "omega", 2)
    radius = vdc_theory.attraction_radius(chain, gains["L_B"], gains["K_B"], gains["ell"], gains["lam"], dq_d_max)
    assert radius == pytest.approx(0.0933, abs=1e-4)
    assert "(606x)" in vdc_theory.region_warning(radius, x0)
    proof_bound = vdc_theory.velocity_bounds(chain, gains["ell"], gains["lam"], dq_d_max, x0)
    measured = np.linalg.norm(link_signal(frame, "plant.V"), axis=2).max(axis=0)
    assert np.all(proof_bound > 1000.0) and np.all(measured < gains["V_bound"])   # measured 0.79, 1.60 (20 s)


def test_lyapunov_rate_bound_and_the_subsystem_bounds(shipped_2):
    """v' <= -alpha_p ||x||^2 (alpha_p = 0.5) while v is above the co-simulation's floor
    (v > 1e-6 v(0)); (40) at every point; (36) up to 1e-3 ||x||^2 (finite differences of a
    sampled run, and F_ff for F* forces the link observer during the first 0.05 s: measured
    excess 3.4e-4 ||x||^2 at t = 0.018 s)."""
    scenario, frame = shipped_2
    chain, gains = chain_and_gains(scenario)
    t = frame["time"].to_numpy()
    args = errors(frame)
    constants = vdc_theory.rate_constants(chain, gains["L_B"], gains["K_B"], gains["ell"], gains["k"], gains["V_bound"])
    assert constants["alpha_p"] == 0.5
    v = vdc.lyapunov(chain, gains["ell"], *args)
    x2 = (vdc_theory.error_vector(gains["ell"], *args) ** 2).sum(axis=1)
    above_floor = v > 1e-6 * v[0]          # above the co-simulation's floor: t < 0.72 s
    assert t[above_floor].max() > 0.6
    ratio = -np.gradient(v, t) / x2
    assert ratio[above_floor].min() >= constants["alpha_p"]              # measured: 0.97

    q, V_r, V, V_hat = signal(frame, "plant.q"), args[0], args[1], args[2]
    F_r_star = link_signal(frame, "controller.Fstar_ff", "xym") + gains["K_B"][None, :, None] * (V_r - V_hat)
    F_star = link_signal(frame, "plant.Fstar", "xym")
    F_r = np.array([chain.backward(qk, f) for qk, f in zip(q, F_r_star)])
    F = np.array([chain.backward(qk, f) for qk, f in zip(q, F_star)])
    np.testing.assert_allclose(F_r[:, :, 2], signal(frame, "controller.tau_a_r"), atol=1e-12)
    p_B, p_T = vdc_theory.virtual_power_flows(chain, q, V_r - V, F_r - F)
    v_B, v_a = vdc_theory.subsystem_functions(chain, gains["ell"], *args)
    bound_36, bound_40 = vdc_theory.subsystem_bounds(constants, gains["ell"], *args, p_B, p_T)
    assert np.all(np.gradient(v_a, t, axis=0)[above_floor] <= bound_40[above_floor])
    excess = (np.gradient(v_B, t, axis=0) - bound_36)[above_floor] / x2[above_floor, None]
    assert excess.max() < 1e-3


def test_virtual_power_flows_of_required_minus_actual_cancel_at_every_step(shipped_2):
    """(52) and (54)/(55) on the recorded run: (V_r - V)^T (F_r* - F*) = p_B - p_T and
    (qdot_r - qdot)(tau_a,r - tau_a) = p_B - p_A, to rounding, so the VPFs cancel in (42)."""
    scenario, frame = shipped_2
    chain, gains = chain_and_gains(scenario)
    q, V_r, V, V_hat = signal(frame, "plant.q"), *errors(frame)[:3]
    F_r_star = link_signal(frame, "controller.Fstar_ff", "xym") + gains["K_B"][None, :, None] * (V_r - V_hat)
    F_star = link_signal(frame, "plant.Fstar", "xym")
    F_r = np.array([chain.backward(qk, f) for qk, f in zip(q, F_r_star)])
    F = np.array([chain.backward(qk, f) for qk, f in zip(q, F_star)])
    p_B, p_T = vdc_theory.virtual_power_flows(chain, q, V_r - V, F_r - F)
    scale = np.abs(p_B).max()
    assert scale > 0.1
    np.testing.assert_allclose(np.einsum("tia,tia->ti", V_r - V, F_r_star - F_star), p_B - p_T, atol=1e-13 * scale)
    p_A = np.concatenate([np.zeros((len(q), 1)), p_T[:, :-1]], axis=1)
    dq_r, dq = signal(frame, "controller.dq_r"), signal(frame, "plant.dq")
    np.testing.assert_allclose((dq_r - dq) * (signal(frame, "controller.tau_a_r") - signal(frame, "plant.tau_a")),
                               p_B - p_A, atol=1e-13 * scale)
    # in (36) + (40) they enter as (V_r - V)^T (F_r* - F*) - (qdot_r - qdot)(tau_a,r - tau_a): summed
    # over i, p_A,0 - p_T,n = 0
    total = (np.einsum("tia,tia->ti", V_r - V, F_r_star - F_star)
             - (dq_r - dq) * (signal(frame, "controller.tau_a_r") - signal(frame, "plant.tau_a")))
    np.testing.assert_allclose(total.sum(axis=1), 0.0, atol=1e-13 * scale)


# --------------------------------------------------------------- the authors' simulation
def test_the_authors_start_reproduces_their_fig_4_peak(fmu_dir):
    """humaloja_vdc2_authors (q_hat(0) = 0): the link observers' joint rates minus the desired
    ones peak at about -1.3 rad/s (the authors' Fig. 4, limits [-2, 0.1]); then tracking and
    observers settle below the detail axes of their Figs 3 and 4."""
    from robofmu.study.figures_vdc import link_joint_rates

    _, frame = run("humaloja_vdc2_authors", fmu_dir, stop=1.5)
    t = frame["time"].to_numpy()
    fig4 = link_joint_rates(frame, 2) - signal(frame, "reference.dq_ref")
    peaks = fig4[np.argmax(np.abs(fig4), axis=0), [0, 1]]
    assert np.all((-1.45 < peaks) & (peaks < -1.15)), peaks             # measured: -1.35, -1.25
    assert fig4.max() < 0.1
    assert np.abs(fig4[t >= 1.0]).max() < 1.5e-2
    e = signal(frame, "plant.q") - signal(frame, "reference.q_ref")
    assert np.abs(e[t >= 1.0]).max() < 1e-4                            # measured: 2.0e-5

"""The VDC FMUs in closed loop: the claims of Humaloja et al. section 7 (Figs 2-4) and Theorem 6.3.

Runs the shipped scenarios with the FMUs built once per session (``fmu_dir``, tests/conftest.py):
the 2-link case at a fine communication step (1 ms, half the scenario's), the 4-link case at
its own step; every communication point recorded.
"""
import re
from ctypes import byref
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import (FMU2Slave, calloc, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, free)
from fmpy.logging import addLoggerProxy
from fmpy.validation import validate_fmu

import robofmu
from robofmu.study.figures_vdc import lyapunov_of
from robofmu.cosim.compare import compare
from robofmu.cosim.results import read_result
from robofmu.cosim.scenario import load_scenario, with_overrides
from robomodels import vdc

REPO = Path(__file__).resolve().parent.parent

VDC2 = REPO / "scenarios" / "humaloja_vdc2.toml"
VDC4 = REPO / "scenarios" / "humaloja_vdc4.toml"
VDC8 = REPO / "scenarios" / "humaloja_vdc8.toml"
VDC16 = REPO / "scenarios" / "humaloja_vdc16.toml"
FMI_WARNING = 1


def run_every_point(path, fmu_dir, **overrides):
    scenario = load_scenario(path, fmu_dir)
    scenario.record_every = 1
    return robofmu.run(scenario, **overrides)


@pytest.fixture(scope="module")
def vdc2_fine(fmu_dir):
    return run_every_point(VDC2, fmu_dir, step=1e-3, settings={"plant.h_int": 1e-3})


@pytest.fixture(scope="module")
def vdc4(fmu_dir):
    return run_every_point(VDC4, fmu_dir)


def signal(frame, base):
    n = sum(1 for c in frame.columns if c.startswith("plant.q["))
    return np.stack([frame[f"{base}[{i}]"].to_numpy() for i in range(1, n + 1)], axis=1)


def link_signal(frame, base):
    return np.stack([signal(frame, f"{base}_{c}") for c in ("x", "y", "omega")], axis=2)


# ---------------------------------------------------------------- the FMUs
@pytest.mark.parametrize("name", ["VDCRobot2", "VDCRobot4", "VDCRobot16", "VDCObserver2", "VDCObserver4",
                                  "VDCObserver16", "VDCController2", "VDCController4", "VDCController16"])
def test_vdc_fmus_validate_and_declare_true_feedthrough(fmu_dir, name):
    path = str(fmu_dir / f"{name}.fmu")
    assert validate_fmu(path) == []
    md = read_model_description(path)
    base, n = re.fullmatch(r"(\D+)(\d+)", name).groups()
    n = int(n)
    deps = {o.variable.name: {d.name.split("[")[0] for d in o.dependencies} for o in md.outputs}
    expected = {
        "VDCRobot": {"q": set(), "dq": set(), "tau_a": {"tau"}, "Fstar_x": {"tau"}, "Fstar_y": {"tau"},
                     "Fstar_m": {"tau"}, "P_x": set(), "P_y": set(), "P_phi": set(), "V_x": set(),
                     "V_y": set(), "V_omega": set()},
        "VDCObserver": {"q_hat": set(), "dq_hat": {"q"}, "V_hat_x": {"q"}, "V_hat_y": {"q"}, "V_hat_omega": {"q"}},
        "VDCController": {"tau": {"q_ref", "dq_ref", "ddq_ref", "q", "q_hat", "dq_hat", "V_hat_x",
                                  "V_hat_y", "V_hat_omega"},
                          "dq_r": {"q_ref", "dq_ref", "q_hat"}, "V_r_x": {"q_ref", "dq_ref", "q", "q_hat"},
                          "V_r_y": {"q_ref", "dq_ref", "q", "q_hat"}, "V_r_omega": {"q_ref", "dq_ref", "q_hat"},
                          **{name: {"q_ref", "dq_ref", "ddq_ref", "q", "q_hat", "dq_hat", "V_hat_x", "V_hat_y",
                                    "V_hat_omega"} for name in ("tau_a_r", "tau_a_cmd")},
                          **{f"Fstar_ff_{c}": {"q_ref", "dq_ref", "ddq_ref", "q", "q_hat", "dq_hat", "V_hat_omega"}
                             for c in "xym"}},
    }[base]
    assert set(deps) == {f"{base}[{i}]" for base in expected for i in range(1, n + 1)}
    for output, inputs in deps.items():
        assert inputs == expected[output.split("[")[0]], output
    for v in md.modelVariables:
        if v.type == "Real":
            assert v.unit and v.description, v.name


def instantiate(fmu_dir, name, tmp_path, logging_on=True):
    path = str(fmu_dir / f"{name}.fmu")
    md = read_model_description(path)
    messages = []

    def logger(env, instance, status, category, message):
        messages.append((status, message.decode("utf-8", "replace")))

    callbacks = fmi2CallbackFunctions()
    callbacks.logger = fmi2CallbackLoggerTYPE(logger)
    callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
    addLoggerProxy(byref(callbacks))
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path, str(tmp_path / name)),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
    fmu.instantiate(callbacks=callbacks, loggingOn=logging_on)
    fmu.setupExperiment(startTime=0.0)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    return fmu, vr, messages, callbacks


def test_gain_condition_violation_is_a_logged_warning_not_a_failure(fmu_dir, tmp_path):
    fmu, vr, messages, _callbacks = instantiate(fmu_dir, "VDCController2", tmp_path)
    fmu.setReal([vr["V_bound[2]"], vr["k[1]"]], [12.0, 50.0])
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()          # no exception: fmi2OK
    tau = fmu.getReal([vr["tau[1]"], vr["tau[2]"]])
    assert np.all(np.isfinite(tau))
    warnings = [text for status, text in messages if status == FMI_WARNING]
    assert any("Lemma 5.1, link 2: L_B[2] = 200 <= M_c M_v (1 + M_c M_v / 2) + K_B / 2" in w
               and "allow ||V|| < 11.5607" in w for w in warnings), warnings
    assert any("Lemma 5.2, joint 1: 2 I_m L = 42 <= max(2, m_c^2 + k[1]) = 51" in w for w in warnings)
    assert not any("link 1" in w and "Lemma 5.1" in w for w in warnings)
    fmu.terminate()
    fmu.freeInstance()


@pytest.mark.parametrize("name, parameter, value, message", [
    ("VDCRobot2", "h_int", 0.0, "h_int = 0.0: must be a positive step in s"),
    ("VDCRobot4", "I[3]", 0.0, "I[3] = 0.0: must be > 0"),
    ("VDCObserver2", "L_B[2]", -1.0, "L_B[2] = -1.0: must be > 0"),
    ("VDCObserver4", "ell[4]", 0.0, "ell[4] = 0.0: must be > 0"),
    ("VDCController2", "K_B[1]", -100.0, "K_B[1] = -100.0: must be > 0"),
    ("VDCController4", "l[2]", -1.0, "l[2] = -1.0: must be > 0"),
])
def test_bad_parameters_fail_naming_the_parameter(fmu_dir, tmp_path, name, parameter, value, message):
    from fmpy.fmi1 import FMICallException

    fmu, vr, messages, _callbacks = instantiate(fmu_dir, name, tmp_path, logging_on=False)
    fmu.setReal([vr[parameter]], [value])
    fmu.enterInitializationMode()
    with pytest.raises(FMICallException):
        fmu.exitInitializationMode()
    assert any(message in text for status, text in messages if status >= 3), messages
    fmu.freeInstance()


# ------------------------------------------------------------ section 7 claims
def test_initial_error_decays_and_tracking_is_below_1e3_after_1s(vdc2_fine):
    """Figs 2-3: e(0) = 0.2 rad (q(0) = 0, q_d(0) = -0.2), |e_i| < 1e-3 rad for t >= 1 s (our own
    bound: the paper says "virtually zero"; the authors' script draws Fig. 3's detail at +-5e-3 rad)."""
    t = vdc2_fine["time"].to_numpy()
    e = signal(vdc2_fine, "plant.q") - signal(vdc2_fine, "reference.q_ref")
    np.testing.assert_allclose(e[0], [0.2, 0.2], atol=1e-12)
    assert np.all(np.abs(e[t >= 0.5]).max(axis=0) < 0.2 / 10)    # decays within half a second
    assert np.abs(e[t >= 1.0]).max() < 1e-3                        # ours, stricter than Fig. 3's axes
    assert np.abs(e[t >= 1.0]).max() < 2e-4                        # measured: 1.3e-4
    assert np.abs(e[t >= 5.0]).max() < 2e-5                        # measured: 3e-6


def test_velocity_observer_errors_converge(vdc2_fine):
    """Fig. 4: qdot_hat - qdot (and the link observer's V_hat - V) peak early, then converge."""
    t = vdc2_fine["time"].to_numpy()
    e = signal(vdc2_fine, "observer.dq_hat") - signal(vdc2_fine, "plant.dq")
    e_link = np.linalg.norm(link_signal(vdc2_fine, "observer.V_hat") - link_signal(vdc2_fine, "plant.V"), axis=2)
    peak = np.abs(e[t <= 0.5]).max()
    assert peak > 0.5                                            # the initial peaks of Fig. 4
    assert np.abs(e[t >= 1.0]).max() < 1e-3 * peak               # measured: 1.4e-4 vs 1.7
    assert np.abs(e[t >= 5.0]).max() < 1e-4                      # measured: 1.2e-5
    # the link observers start exact (P_hat(0) = P(0), V_hat(0) = V(0) = 0), but with F_ff for
    # the unmeasurable F* their error (18) is forced by the control error (tests/test_vdc_fidelity.py)
    assert e_link.max() < 0.1                                    # measured: 0.051 at t = 0.021 s
    assert e_link[t >= 1.0].max() < 1e-4                         # measured: 5.8e-5
    # window maxima decrease until the numerical floor is reached
    windows = [np.abs(e[(t >= a) & (t < a + 0.25)]).max() for a in np.arange(0.0, 1.0, 0.25)]
    assert all(b < a for a, b in zip(windows, windows[1:])), windows


def test_lyapunov_function_decreases(vdc2_fine, fmu_dir):
    """v of (42) decreases along the run (Theorem 6.3): from 168 to < 1e-5 in 1 s, and never
    increases by more than a 1e-9 fraction of v(0) (the integration floor, ~1e-8)."""
    t = vdc2_fine["time"].to_numpy()
    v = lyapunov_of(vdc2_fine, load_scenario(VDC2, fmu_dir))
    assert v[0] == pytest.approx(2 * (200 / 2 * 0.2 ** 2 + 0.1 / 2 * (200 * 0.2) ** 2), rel=1e-9)
    assert np.all(np.diff(v) <= 1e-9 * v[0])
    assert np.all(np.diff(v[t <= 0.5]) < 0)                     # strictly while the errors are large
    assert v[t <= 1.0][-1] < 1e-8 * v[0]


def test_the_lyapunov_function_reads_the_scenarios_parameters(vdc2_fine, fmu_dir):
    """v(0) = sum over the joints of ell e_q^2 / 2 + I_m (ell e_q)^2 / 2 (e_q = -0.2, no velocity
    error yet): with the observer's ell = 100 and the plant's I_m = 0.2 it is 84, not 168."""
    scenario = with_overrides(load_scenario(VDC2, fmu_dir), settings={"observer.ell": [100.0, 100.0],
                                                                      "plant.I_m": [0.2, 0.2]})
    v = lyapunov_of(vdc2_fine, scenario)
    assert v[0] == pytest.approx(2 * (100 / 2 * 0.2 ** 2 + 0.2 / 2 * (100 * 0.2) ** 2), rel=1e-9)
    assert v[0] == pytest.approx(84.0, rel=1e-9)


def test_velocity_bound_and_gain_conditions_hold_along_the_run(vdc2_fine, vdc4):
    """The V_bound of the scenarios bounds ||B_iV|| along the runs, and (44) holds with the section 7
    gains for every link, for n = 2 and n = 4 alike; the required bound grows outward."""
    maxima = {}
    for frame, n in ((vdc2_fine, 2), (vdc4, 4)):
        V = np.linalg.norm(link_signal(frame, "plant.V"), axis=2).max(axis=0)
        chain = vdc.make_chain([1.0] * n, [1.0] * n, [1.0] * n, [0.1] * n)
        limit = vdc.velocity_limit(200.0, 100.0, chain.M_c)
        bound = [1.0, 2.0] if n == 2 else [1.0, 2.0, 3.5, 6.0]
        assert np.all(V < bound) and np.all(V < limit)
        assert vdc.gain_condition_violations(chain, np.full(n, 200.0), np.full(n, 100.0), np.full(n, 200.0),
                                             np.full(n, 10.0), np.full(n, 10.0), bound) == []
        maxima[n] = V
    np.testing.assert_allclose(maxima[4][:2], maxima[2], rtol=1e-3)   # the inner links alike
    assert np.all(np.diff(maxima[4]) > 0)                             # ... and outward it grows


def test_four_links_with_the_same_per_joint_gains(vdc4, fmu_dir):
    """The 4-link chain with the section 7 gains tracks as well as the 2-link one."""
    t = vdc4["time"].to_numpy()
    e = signal(vdc4, "plant.q") - signal(vdc4, "reference.q_ref")
    e_obs = signal(vdc4, "observer.dq_hat") - signal(vdc4, "plant.dq")
    np.testing.assert_allclose(e[0], 0.2, atol=1e-12)
    assert np.abs(e[t >= 1.0]).max() < 1e-3          # measured: 1.3e-4
    assert np.abs(e_obs[t >= 5.0]).max() < 1e-3      # measured: 4.5e-5
    v = lyapunov_of(vdc4, load_scenario(VDC4, fmu_dir))
    assert v[t <= 1.0][-1] < 1e-7 * v[0]
    assert np.all(np.diff(v) <= 1e-9 * v[0])


def test_reference_results_reproduce(vdc4):
    """The shipped reference CSV of the 4-link scenario is this run, sampled every 10th point."""
    reference = read_result(REPO / "scenarios" / "reference" / "humaloja_vdc4.csv")
    frame = vdc4.iloc[::10].reset_index(drop=True)
    np.testing.assert_allclose(frame["time"], reference["time"], atol=1e-9)
    comparison = compare(frame, reference, rtol=1e-7, atol=1e-9)
    assert comparison.within, comparison.table[~comparison.table["within"]]
    assert len(comparison.table) == len(reference.columns) - 1 == 68


def test_the_2_link_reference_csv_reproduces(fmu_dir):
    """The shipped scenario as it is (20 s, H = 2 ms, every 5th point) against its reference CSV."""
    frame = robofmu.run(VDC2, fmu_dir=fmu_dir, build=False)
    reference = read_result(REPO / "scenarios" / "reference" / "humaloja_vdc2.csv")
    assert len(frame) == len(reference) == 2001
    comparison = compare(frame, reference, rtol=1e-7, atol=1e-9)
    assert comparison.within, comparison.table[~comparison.table["within"]]
    assert len(comparison.table) == 34


# ------------------------------------------------------------ longer chains
def condition_44_of(frame, L_B):
    n = sum(1 for c in frame.columns if c.startswith("plant.q["))
    chain = vdc.make_chain([1.0] * n, [1.0] * n, [1.0] * n, [0.1] * n)
    return vdc.condition_44(chain, np.asarray(L_B, dtype=float), 100.0, link_signal(frame, "plant.V"))


def test_eight_links_violate_lemma_51_with_the_section_7_gains_and_satisfy_it_with_others(fmu_dir):
    """humaloja_vdc8 (section 7 gains): (44) fails at link 7 in the initial transient and at link 8
    in it and again along the reference (||V_8|| up to 14.0 near t = 2 s), nowhere else;
    L_B = 350, 550 at links 7, 8 satisfy it; both track."""
    section_7 = run_every_point(VDC8, fmu_dir, stop=3.0)
    t = section_7["time"].to_numpy()
    violated = condition_44_of(section_7, 200.0) <= 0
    assert not violated[:, :6].any()

    def switches(v):   # the times (44) starts and stops failing
        return t[np.flatnonzero(np.diff(v.astype(int))) + 1]

    np.testing.assert_allclose(switches(violated[:, 6]), [0.048, 0.184], atol=0.003)
    np.testing.assert_allclose(switches(violated[:, 7]), [0.034, 0.228, 1.350, 2.800], atol=0.003)
    L_B = [200.0] * 6 + [350.0, 550.0]
    raised = run_every_point(VDC8, fmu_dir, stop=3.0,
                             settings={"observer.L_B": L_B, "controller.L_B": L_B})
    assert condition_44_of(raised, L_B).min() > 0                     # measured: 1.7 (link 8)
    for frame in (section_7, raised):
        e = signal(frame, "plant.q") - signal(frame, "reference.q_ref")
        assert np.abs(e[frame["time"].to_numpy() >= 1.0]).max() < 2e-4   # measured: 1.3e-4, 1.6e-4


def test_sixteen_links_track_although_lemma_51_fails_from_link_7(fmu_dir):
    """humaloja_vdc16: (44) fails at links 7-16 in the initial transient and holds at 1-6; the
    chain tracks all the same. Gains that would satisfy (44) out to link 16 make RK4 on the
    link observer unstable at h_int = 1 ms, which the observer's check names."""
    frame = run_every_point(VDC16, fmu_dir, stop=1.5)
    t = frame["time"].to_numpy()
    violated = (condition_44_of(frame, 200.0) <= 0).any(axis=0)
    assert list(np.flatnonzero(violated) + 1) == list(range(7, 17))
    e = signal(frame, "plant.q") - signal(frame, "reference.q_ref")
    assert np.abs(e[t >= 1.0]).max() < 2e-4                            # measured: 1.4e-4
    chain = vdc.make_chain([1.0] * 16, [1.0] * 16, [1.0] * 16, [0.1] * 16)
    lemma_gains = [200.0] * 6 + [300.0, 500.0, 800.0, 1150.0, 1650.0, 2350.0, 3200.0, 4300.0, 5700.0, 7450.0]
    unstable = vdc.observer_integration_violations(chain, lemma_gains, np.full(16, 200.0), 1e-3)
    assert [p.split(":")[0] for p in unstable] == [f"link observer (17), link {i}" for i in range(10, 17)]
    assert vdc.observer_integration_violations(chain, lemma_gains, np.full(16, 200.0), 1e-4) == []

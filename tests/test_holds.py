"""Input approximation over a communication step (issue 11): the FMUs take FMI 2 input
derivatives and give output derivatives (through the shim), the master's holds reach them
through the call plan on both loops, and the holds do what the theory says.

FMI calls are made directly through fmpy (the functions fmi2SetRealInputDerivatives and
fmi2GetRealOutputDerivatives of the FMU's binary), on FMUs built once per session.
"""
import gc
import math
import zipfile
import xml.etree.ElementTree as ET
from ctypes import byref
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
from fmpy.logging import addLoggerProxy

from robofmu.authoring.robot_fmu import derivative_vr
from robofmu.cosim.compare import compare
from robofmu.cosim.coupling import GaussSeidel, Jacobi, OncePerStep
from robofmu.cosim.master import simulate
from robofmu.cosim.scenario import load_scenario, parse_scenario, read_fmu, with_overrides
from robofmu.errors import RobofmuError
from robofmu.study.monolithic import solve
from robomodels import bn2dof, control_laws, reduced_order
from robomodels.holds import HOLDS

REPO = Path(__file__).resolve().parent.parent
SCENARIOS = REPO / "scenarios"
FMI_ERROR = 3


class Instance:
    """One FMU instance driven through fmpy, with its variables by name."""

    def __init__(self, path: Path, name: str = "x", **parameters):
        md = read_model_description(str(path))
        self.md = md
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.slave = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(path)),
                               modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        self.slave.instantiate()
        self.slave.setupExperiment(startTime=0.0)
        if parameters:
            self.slave.setReal([self.vr[k] for k in parameters], list(parameters.values()))
        self.slave.enterInitializationMode()
        self.slave.exitInitializationMode()

    def vrs(self, *names):
        return [self.vr[n] for n in names]

    def get(self, *names):
        return np.array(self.slave.getReal(self.vrs(*names)))

    def close(self):
        try:
            self.slave.terminate()
        except FMICallException:        # an instance retired by a Python exception refuses
            pass
        self.slave.freeInstance()


# A robot model in which q = v t is a motion of the robot under zero torque (no gravity, no
# friction, constant inertia: no Coriolis terms), so that the observer's model term is exact.
FREE_ROBOT = {"g": 0.0, "phi_c": 0.0, "Fv[1]": 0.0, "Fv[2]": 0.0}


def drive_ramp(fmu_dir, v, H, steps, derivatives: bool):
    """ReducedOrderObserver alone, q = v t set at every t_k (and q' = v by fmi2SetRealInputDerivatives
    of order 1): the velocity estimate after ``steps`` steps, with the exact q at the last point."""
    observer = Instance(fmu_dir / "ReducedOrderObserver.fmu", **FREE_ROBOT)
    q = observer.vrs("q[1]", "q[2]")
    for k in range(steps):
        observer.slave.setReal(q, list(v * k * H))
        if derivatives:
            observer.slave.setRealInputDerivatives(q, [1, 1], list(v))
        observer.slave.doStep(k * H, H)
    observer.slave.setReal(q, list(v * steps * H))
    dq_hat = observer.get("dq_hat[1]", "dq_hat[2]")
    observer.close()
    return dq_hat


# --------------------------------------------------------------------- the FMUs
def test_an_exact_input_derivative_removes_the_hold_bias(fmu_dir):
    """q = v t with q' = v set by fmi2SetRealInputDerivatives: the estimate converges to v (after
    1 s, 30 time constants: to 1e-12); without the derivative it keeps the zero-order hold's
    bias, exactly the theory's (hold q_k over the step, robomodels.reduced_order.hold_bias)."""
    v, H = np.array([0.7, -0.4]), 1e-3
    exact = drive_ramp(fmu_dir, v, H, 1000, derivatives=True)
    assert np.all(np.abs(exact / v - 1) < 1e-11), exact / v - 1            # measured 1e-13
    held = drive_ramp(fmu_dir, v, H, 1000, derivatives=False)
    assert held / v - 1 == pytest.approx([reduced_order.hold_bias(-30.0, H, "start")] * 2, rel=1e-6)


def test_derivatives_apply_to_the_next_step_only_and_a_new_value_resets_them(fmu_dir):
    """FMI 2.0 section 4.2.1: a derivative set before fmi2DoStep applies to that step; a new
    fmi2SetReal of the input resets it; after the step the input holds its value at the step's
    end (u + u' H) and the next step holds it."""
    H, q0, rate = 1e-3, [0.3, -0.2], [2.0, -1.0]
    runs = []
    for case in ("reset", "plain", "expired", "explicit"):
        o = Instance(fmu_dir / "ReducedOrderObserver.fmu", case)
        q = o.vrs("q[1]", "q[2]")
        o.slave.setReal(q, q0)
        if case != "plain":
            o.slave.setRealInputDerivatives(q, [1, 1], rate)
        if case == "reset":
            o.slave.setReal(q, q0)                       # resets the derivatives: a plain step
        o.slave.doStep(0.0, H)
        if case in ("expired", "explicit"):
            at_end = o.get("q[1]", "q[2]")               # the input now: its value at the step's end
            assert at_end == pytest.approx(np.array(q0) + H * np.array(rate), rel=1e-15)
            if case == "explicit":
                o.slave.setReal(q, list(at_end))
            o.slave.doStep(H, H)                         # no derivatives: held at that value
        runs.append(o.get("q_hat[1]", "q_hat[2]", "dq_hat[1]", "dq_hat[2]"))
        o.close()
    reset, plain, expired, explicit = runs
    assert reset.tobytes() == plain.tobytes()
    assert expired.tobytes() == explicit.tobytes()
    assert not np.allclose(reset, expired)


def test_input_derivatives_reach_the_model_after_fmi2reset(fmu_dir):
    """pythonfmu's fmi2Reset makes a new Python instance: the shim must write the derivatives into
    the new instance's array, not the freed one (the estimate equals a fresh instance's, bit for bit)."""
    def ramp_step(o):
        q = o.vrs("q[1]", "q[2]")
        o.slave.setReal(q, [0.1, 0.2])
        o.slave.setRealInputDerivatives(q, [1, 1], [3.0, -2.0])
        o.slave.doStep(0.0, 1e-3)
        return o.get("q[1]", "dq_hat[1]", "dq_hat[2]")

    reset, fresh = Instance(fmu_dir / "ReducedOrderObserver.fmu", "reset"), Instance(fmu_dir / "ReducedOrderObserver.fmu", "fresh")
    ramp_step(reset)
    reset.slave.reset()
    reset.slave.setupExperiment(startTime=0.0)
    reset.slave.enterInitializationMode()
    reset.slave.exitInitializationMode()
    after_reset, expected = ramp_step(reset), ramp_step(fresh)
    assert after_reset.tobytes() == expected.tobytes()
    assert after_reset[0] == pytest.approx(0.1 + 3.0e-3, rel=1e-15)      # the input moved: derivatives taken
    reset.close()
    fresh.close()


# Calls of a host that changes everything the shim's stage inputs depend on between steps:
# (H, input values at t_k, [first derivatives], [second derivatives] or None, values set after the step or None)
STAGE_SEQUENCE = [
    (1e-3, [0.30, -0.20, 1.5, -0.5], [2.0, -1.0, 40.0, 10.0], None, None),          # announces H = 1 ms
    (1e-3, [0.31, -0.21, 1.6, -0.4], [2.5, -1.5, 30.0, -20.0], None, None),         # C: order 1
    (1e-3, None, [1.0, 3.0, 0.0, 5.0], [400.0, -300.0, 0.0, 7.0], None),            # C: order 2, inputs as they ended
    (1e-3, [0.33, -0.22, 1.7, -0.3], None, None, [0.34, -0.25, 1.9, -0.1]),          # held; set after the step
    (1e-3, None, [0.7, 0.0, -8.0, 0.0], None, None),                                  # C from the values set after
    (2.5e-3, [0.35, -0.24, 1.8, -0.2], [1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0], None),   # new H: 3 substeps
    (2.5e-3, [0.36, -0.23, 1.7, -0.1], [-1.0, 2.0, -3.0, 4.0], [5.0, -6.0, 7.0, -8.0], None),  # C, 3 substeps
    (1e-3, [0.37, -0.22, 1.6, 0.0], [3.0, 1.0, 2.0, -4.0], None, None),               # back to 1 ms
    (1e-3, [0.38, -0.21, 1.5, 0.1], [3.5, 1.5, 2.5, -4.5], None, None),
]


class InProcess:
    """A model class driven in this process, as a host of the class without the shim (the
    hidden value references reach it through set_real): the input polynomial in Python."""

    def __init__(self, cls):
        self.model = cls(instance_name="x", resources=None)
        self.model.setup_experiment(0.0)
        self.model.enter_initialization_mode()
        self.model.exit_initialization_mode()


def test_the_shims_stage_inputs_give_the_bits_of_the_python_polynomial(fmu_dir):
    """RobotFmu.rk4_step: the shim evaluates the input polynomial at the RK4 stages in C
    (robofmu/build/fmi_shim.c, evaluate_stages) from the input values it keeps; the same
    sequence of calls on the class in this process (no shim: the polynomial in Python) gives
    the same bits after every step, through orders 1 and 2, a change of step size (1 and 3
    substeps), held steps, inputs that ended on the polynomial and inputs set after a step."""
    from observer.reduced_order import ReducedOrderObserver

    fmu = Instance(fmu_dir / "ReducedOrderObserver.fmu")
    python = InProcess(ReducedOrderObserver).model
    inputs = fmu.vrs("q[1]", "q[2]", "tau[1]", "tau[2]")
    outputs = fmu.vrs("q_hat[1]", "q_hat[2]", "dq_hat[1]", "dq_hat[2]")
    t, seen = 0.0, []
    for H, values, d1, d2, after in STAGE_SEQUENCE:
        if values is not None:
            fmu.slave.setReal(inputs, values)
            python.set_real(inputs, values)
        for order, derivatives in ((1, d1), (2, d2)):
            if derivatives is not None:
                fmu.slave.setRealInputDerivatives(inputs, [order] * 4, derivatives)
                python.set_real([derivative_vr(vr, order) for vr in inputs], derivatives)
        fmu.slave.doStep(t, H)
        python.do_step(t, H)
        t += H
        if after is not None:
            fmu.slave.setReal(inputs, after)
            python.set_real(inputs, after)
        by_fmu, by_python = fmu.slave.getReal(inputs + outputs), python.get_real(inputs + outputs)
        assert np.array(by_fmu).tobytes() == np.array(by_python).tobytes(), (H, by_fmu, by_python)
        seen.append(by_fmu)
    fmu.close()
    assert len({tuple(s) for s in seen}) == len(STAGE_SEQUENCE)     # every step moved something


@pytest.mark.parametrize("model", ["ReducedOrderObserver", "VDCObserver2"])
def test_inputs_set_without_a_python_call_are_what_the_model_sees_next(fmu_dir, model):
    """In step mode the shim keeps an fmi2SetReal of inputs only and the model takes the values at
    its next call (robot_fmu.RobotFmu._take_inputs), all of its inputs from the shim's copy: that
    copy must follow the inputs the model moves itself (to the polynomial's end after a step with
    derivatives: by the shim's stages in the Khelfi observer, by the model's own line in the VDC
    observer). A set of one element after such a step, then a get or a step: the bits of the
    class driven in this process."""
    import importlib
    module = {"ReducedOrderObserver": "observer.reduced_order", "VDCObserver2": "observer.vdc_observer"}[model]
    cls = getattr(importlib.import_module(module), model.rstrip("0123456789"))
    if model == "VDCObserver2":
        cls = type(model, (cls,), {"n_joints": 2})
    fmu = Instance(fmu_dir / f"{model}.fmu")
    python = InProcess(cls).model
    inputs = [vr for vr, v in python.vars.items() if v.causality.name == "input"]
    outputs = [vr for vr, v in python.vars.items() if v.causality.name == "output"]
    q = fmu.vrs("q[1]", "q[2]")
    values = [0.1 * (i + 1) for i in range(len(inputs))]
    t, H = 0.0, 2e-3
    for k in range(4):
        fmu.slave.setReal(inputs, values)
        python.set_real(inputs, values)
        for _ in range(2):       # the second step starts from the inputs the first ended at
            fmu.slave.setRealInputDerivatives(q, [1, 1], [3.0, -2.0])
            python.set_real([derivative_vr(vr, 1) for vr in q], [3.0, -2.0])
            fmu.slave.doStep(t, H)
            python.do_step(t, H)
            t += H
        fmu.slave.setReal(inputs[-1:], [values[-1] + 1.0])       # one element, no call into Python
        python.set_real(inputs[-1:], [values[-1] + 1.0])
        if k % 2:
            fmu.slave.doStep(t, H)
            python.do_step(t, H)
            t += H
        by_fmu, by_python = fmu.slave.getReal(inputs + outputs), python.get_real(inputs + outputs)
        assert np.array(by_fmu).tobytes() == np.array(by_python).tobytes(), (k, by_fmu, by_python)
        assert by_fmu[0] != values[0]                             # q moved with its derivative
        values = [v + 0.01 for v in values]
    fmu.close()


def test_a_logger_that_dies_with_its_test_is_not_called_after_it(fmu_dir):
    """What tests/test_vdc_closed_loop.py's instantiate does: fmpy's logger proxy gets a logger that
    lives only as long as the test. The next test (below) logs through fmpy's default callbacks, so
    through the proxy; without conftest's fmpy_logger_proxy_alive it called this freed ctypes
    closure and the pytest process died of a segmentation fault."""
    messages = []
    callbacks = fmi2CallbackFunctions()
    callbacks.logger = fmi2CallbackLoggerTYPE(lambda env, name, status, category, text: messages.append(text))
    addLoggerProxy(byref(callbacks))
    o = Instance(fmu_dir / "ReducedOrderObserver.fmu")
    with pytest.raises(FMICallException):
        o.slave.setRealInputDerivatives(o.vrs("q[1]"), [3], [1.0])
    assert any(b"derivative order 3" in text for text in messages), messages
    o.close()
    del callbacks
    gc.collect()


# Runs right after the test above: its first message goes through fmpy's logger proxy.
def test_an_order_the_fmu_cannot_use_is_an_error_naming_it(fmu_dir, capfd):
    o = Instance(fmu_dir / "ReducedOrderObserver.fmu")
    q = o.vrs("q[1]")
    with pytest.raises(FMICallException) as error:
        o.slave.setRealInputDerivatives(q, [3], [1.0])
    assert error.value.status == FMI_ERROR
    assert "derivative order 3" in capfd.readouterr().out
    o.slave.doStep(0.0, 1e-3)                            # the instance is still usable
    with pytest.raises(FMICallException):
        o.slave.setRealInputDerivatives(q, [1], [math.nan])
    assert "derivative of order 1 of q[1] = nan: must be finite" in capfd.readouterr().out
    o.close()


def test_a_derivative_of_what_is_not_an_input_is_an_error_naming_it(fmu_dir, capfd):
    """The shim writes only an input's finite derivatives into the model's array itself; the
    model names anything else (here an output) and nothing of the call is kept."""
    o = Instance(fmu_dir / "ReducedOrderObserver.fmu")
    o.slave.setReal(o.vrs("q[1]", "q[2]"), [0.1, 0.2])
    o.slave.setRealInputDerivatives(o.vrs("q[1]"), [1], [5.0])      # written by the shim
    with pytest.raises(FMICallException):
        o.slave.setRealInputDerivatives(o.vrs("q[2]", "dq_hat[1]"), [1, 1], [1.0, 2.0])
    assert "the derivative of order 1 of dq_hat[1] is not a derivative of an input" in capfd.readouterr().out
    o.close()


def test_the_hidden_value_references_are_not_reachable_through_set_real(fmu_dir, capfd):
    o = Instance(fmu_dir / "ReducedOrderObserver.fmu")
    hidden = derivative_vr(o.vr["q[1]"], 1)
    with pytest.raises(FMICallException):
        o.slave.setReal([hidden], [1.0])
    assert f"unknown value reference {hidden}" in capfd.readouterr().out
    o.close()


def test_plants_and_the_reference_give_their_output_derivatives(fmu_dir, capfd):
    plant = Instance(fmu_dir / "BN2DoF.fmu", **{"q0[1]": 0.4, "q0[2]": -0.3, "dq0[1]": 0.5, "dq0[2]": -0.7})
    tau = [1.5, -0.5]
    plant.slave.setReal(plant.vrs("tau[1]", "tau[2]"), tau)
    plant.slave.doStep(0.0, 1e-3)
    q, dq = plant.get("q[1]", "q[2]"), plant.get("dq[1]", "dq[2]")
    derivatives = plant.slave.getRealOutputDerivatives(plant.vrs("q[1]", "q[2]", "dq[1]", "dq[2]"), [1] * 4)
    model = bn2dof.checked_coefficients({name: value for name, value in [
        ("phi11", 8.77), ("phi12", 0.76), ("phi22", 0.62), ("phi_c", 0.51), ("grav1", 7.6), ("grav12", 0.63),
        ("g", 10.0), ("Fv", np.array([1.0, 1.0]))]})
    assert derivatives[:2] == list(dq)
    assert derivatives[2:] == list(bn2dof.acceleration_of(model, *q, *dq, *tau))
    with pytest.raises(FMICallException):                 # maxOutputDerivativeOrder = 1
        plant.slave.getRealOutputDerivatives(plant.vrs("q[1]"), [2])
    assert "order 2 is not available (maxOutputDerivativeOrder = 1)" in capfd.readouterr().out
    plant.close()

    reference = Instance(fmu_dir / "Reference.fmu", "r")
    reference.slave.doStep(0.0, 0.25)
    a, b, omega = [0.8, 0.8], [1.0, 1.0], [np.pi / 4, np.pi / 5]
    got = reference.slave.getRealOutputDerivatives(reference.vrs("q_ref[1]", "dq_ref[1]", "q_ref[2]", "ddq_ref[2]"),
                                                   [1, 1, 2, 2])
    expected = [control_laws.reference_derivative_of(a, b, omega, 0.25, n)[i] for n, i in ((1, 0), (2, 0), (2, 1), (4, 1))]
    assert got == pytest.approx(expected, rel=1e-15)
    assert control_laws.reference_derivative_of(a, b, omega, 0.25, 3)[0] == pytest.approx(
        -np.pi ** 3 / 64 * math.sin(np.pi / 16), rel=1e-14)
    reference.close()


def test_vdc_plant_output_derivatives_are_the_time_derivatives_of_its_outputs(fmu_dir):
    """Order 1 with the torque held: against central differences of two real steps of +-1e-5 s."""
    start = {"q0[1]": 0.3, "q0[2]": -0.4, "dq0[1]": 0.6, "dq0[2]": -0.2, "h_int": 1e-6}
    names = ["q[1]", "dq[2]", "P_x[2]", "V_y[1]", "tau_a[1]", "Fstar_m[2]", "Fstar_x[1]"]
    now = Instance(fmu_dir / "VDCRobot2.fmu", "now", **start)
    tau = now.vrs("tau[1]", "tau[2]")
    now.slave.setReal(tau, [2.0, 1.0])
    derivatives = np.array(now.slave.getRealOutputDerivatives(now.vrs(*names), [1] * len(names)))
    ahead = Instance(fmu_dir / "VDCRobot2.fmu", "ahead", **start)
    ahead.slave.setReal(tau, [2.0, 1.0])
    y0 = ahead.get(*names)
    ahead.slave.doStep(0.0, 1e-5)
    difference = (ahead.get(*names) - y0) / 1e-5
    assert np.allclose(derivatives, difference, rtol=2e-4, atol=1e-4), (derivatives, difference)
    now.close()
    ahead.close()


def capabilities(path: Path) -> dict:
    with zipfile.ZipFile(path) as fmu:
        return dict(ET.fromstring(fmu.read("modelDescription.xml")).find("CoSimulation").attrib)


def test_model_descriptions_declare_what_the_fmus_can(fmu_dir):
    for path in sorted(fmu_dir.glob("*.fmu")):
        declared = capabilities(path)
        md = read_model_description(str(path))
        has_inputs = any(v.causality == "input" for v in md.modelVariables)
        assert declared["canInterpolateInputs"] == ("true" if has_inputs else "false"), path.name
        order = {"BN2DoF": "1", "VDCRobot": "1", "Reference": "2"}.get(path.stem.rstrip("0123456789"))
        assert declared.get("maxOutputDerivativeOrder") == order, path.name
        # the robofmu annotation: inputs end on the polynomial (every FMU with inputs), and
        # the static control laws are memoryless
        info = read_fmu(path)
        assert info.inputs_end_on_polynomial == has_inputs, path.name
        role = dict(info.tool_annotations["robofmu"])["Study"].get("role")
        assert info.memoryless == (role == "controller" and has_inputs), path.name


# --------------------------------------------------------------------- the master
@pytest.fixture(scope="module")
def p2p(fmu_dir):
    return {name: load_scenario(SCENARIOS / f"khelfi_p2p_{name}.toml", fmu_dir) for name in ("roo", "hgo30", "hgo60")}


@pytest.mark.parametrize("ordering", ["jacobi", "gauss-seidel"])
@pytest.mark.parametrize("hold", [h for h in HOLDS if h != "zero-order"])
def test_both_loops_give_the_same_bits_under_every_hold(p2p, hold, ordering):
    scenario = with_overrides(p2p["roo"], stop=0.5, hold=hold, ordering=ordering)
    c, python = (simulate(scenario, loop=loop) for loop in ("c", "python"))
    assert c.to_numpy().tobytes() == python.to_numpy().tobytes()
    assert c.attrs["warnings"] == python.attrs["warnings"]


def velocity_error_integral(frame, t_max):
    t = frame["time"].to_numpy()
    e = np.linalg.norm(frame[["observer.dq_hat[1]", "observer.dq_hat[2]"]].to_numpy()
                       - frame[["plant.dq[1]", "plant.dq[2]"]].to_numpy(), axis=1)
    keep = t <= t_max + 1e-12
    return np.trapezoid(e[keep], t[keep])


@pytest.fixture(scope="module")
def runs_10s(p2p):
    """Every p2p scenario at H = 1 ms over 10 s: monolithic, zero-order (gauss-seidel),
    interpolate (gauss-seidel), extrapolate (jacobi)."""
    holds = {"zero-order": "gauss-seidel", "interpolate": "gauss-seidel", "extrapolate": "jacobi"}
    out = {}
    for name, scenario in p2p.items():
        out[(name, "monolithic")] = solve(scenario)
        for hold, ordering in holds.items():
            out[(name, hold)] = simulate(with_overrides(scenario, hold=hold, ordering=ordering))
    return out


@pytest.mark.parametrize("hold, tolerance", [("interpolate", 0.02), ("extrapolate", 0.05)])
def test_with_a_first_order_hold_the_observer_error_is_the_monolithic_one(runs_10s, hold, tolerance):
    """khelfi_p2p_roo, H = 1 ms: the integral of ||dq_hat - dq|| over 3 s and 10 s against the
    monolithic reference. Measured: interpolate (gauss-seidel) 1.00015 of it, extrapolate
    (jacobi) 1.0035; the zero-order hold 2.35."""
    for t_max in (3.0, 10.0):
        ratio = velocity_error_integral(runs_10s[("roo", hold)], t_max) / \
            velocity_error_integral(runs_10s[("roo", "monolithic")], t_max)
        assert abs(ratio - 1) < tolerance, (hold, t_max, ratio)
        held = velocity_error_integral(runs_10s[("roo", "zero-order")], t_max) / \
            velocity_error_integral(runs_10s[("roo", "monolithic")], t_max)
        assert held > 2.0


def joint_integrals(frame):
    t = frame["time"].to_numpy()
    return np.array([np.trapezoid(np.abs(frame[f"observer.dq_hat[{i}]"] - frame[f"plant.dq[{i}]"]).to_numpy(), t)
                     for i in (1, 2)])


@pytest.mark.parametrize("hold", ["interpolate", "extrapolate"])
def test_the_papers_claim_holds_at_1ms_over_10s_with_a_first_order_hold(runs_10s, hold):
    """Khelfi et al.: for the same pole the reduced-order observer's velocity error is about half
    the high-gain observer's (theta = 30) and about equal to theta = 60's. Per joint, over the
    whole 10 s run at H = 1 ms: measured roo/hgo30 = (0.50, 0.47), roo/hgo60 = (1.00, 0.99) with
    either hold; under the zero-order hold (1.15, 0.68) and (2.17, 1.16): the claim fails there."""
    roo, hgo30, hgo60 = (joint_integrals(runs_10s[(name, hold)]) for name in ("roo", "hgo30", "hgo60"))
    assert np.all(roo < 0.6 * hgo30)
    assert np.all(np.abs(roo / hgo60 - 1) < 0.1)
    zoh = {name: joint_integrals(runs_10s[(name, "zero-order")]) for name in ("roo", "hgo30")}
    assert not np.all(zoh["roo"] < 0.6 * zoh["hgo30"])


@pytest.mark.parametrize("hold, ordering, order", [
    ("zero-order", "jacobi", 1), ("zero-order", "gauss-seidel", 1), ("interpolate", "gauss-seidel", 2),
    ("extrapolate", "jacobi", 2), ("extrapolate", "gauss-seidel", 2), ("output-derivatives", "gauss-seidel", 2)])
def test_every_hold_converges_to_the_monolithic_reference_at_its_order(p2p, hold, ordering, order):
    """Max error of q and dq_hat over 0.5 s at H = 2, 1, 0.5 ms. Measured orders: 1.00 (zero-order),
    1.99 (interpolate), 2.00 (extrapolate, either ordering), 2.02 (output-derivatives)."""
    base = with_overrides(p2p["roo"], stop=0.5)
    signals = ["plant.q[1]", "plant.q[2]", "observer.dq_hat[1]", "observer.dq_hat[2]"]
    steps = (2e-3, 1e-3, 5e-4)
    errors = []
    for step in steps:
        scenario = with_overrides(base, step=step, ordering=ordering, hold=hold)
        errors.append(compare(simulate(scenario), solve(scenario), signals).table["max_abs"].max())
    measured = np.polyfit(np.log(steps), np.log(errors), 1)[0]
    assert abs(measured - order) < 0.1, (errors, measured)


# ------------------------------------------------------------------ plans and fallbacks
def test_the_plan_says_what_each_input_sees(p2p):
    interpolate = GaussSeidel().plan(with_overrides(p2p["roo"], hold="interpolate"))
    signals = interpolate.notes["signals"]
    assert signals["observer.q[1]"] == "interpolate"
    assert signals["plant.tau[1]"] == signals["observer.tau[2]"] == "extrapolate"   # the controller steps last
    # the controller is memoryless: it steps last, each input is the new sample (as under zero-order)
    assert signals["controller.dq_hat[2]"] == signals["controller.q_ref[1]"] == "end"
    assert interpolate.notes["warnings"] == []
    jacobi = Jacobi().plan(with_overrides(p2p["roo"], hold="interpolate"))
    # jacobi sets the controller's inputs anew after the steps, before reading its tau
    assert {v for k, v in jacobi.notes["signals"].items() if not k.startswith("controller.")} == {"extrapolate"}
    assert {v for k, v in jacobi.notes["signals"].items() if k.startswith("controller.")} == {"start"}
    assert len(jacobi.notes["warnings"]) == 1 and "extrapolated instead" in jacobi.notes["warnings"][0]
    zoh = GaussSeidel().plan(p2p["roo"])
    assert zoh.notes["signals"]["observer.q[1]"] == "end" and zoh.notes["signals"]["plant.tau[1]"] == "start"
    text = GaussSeidel().plan(with_overrides(p2p["roo"], hold="extrapolate-2")).describe()
    assert "SET_REAL_INPUT_DERIVATIVES #2 order 2 vr [13, 14, 15, 16] = [1.0, -2.0, 1.0]" in text
    derivatives = GaussSeidel().plan(with_overrides(p2p["roo"], hold="output-derivatives"))
    # the plant's q' is its output dq (derivative attribute), on the bus: read with its outputs
    assert "GET_REAL_OUTPUT_DERIVATIVES" not in derivatives.describe()
    assert any("controller (PDGravity.fmu) gives no output derivatives" in w for w in derivatives.notes["warnings"])
    assert any("once-per-step" in w for w in OncePerStep().plan(with_overrides(p2p["roo"], hold="extrapolate"))
               .notes["warnings"])


@pytest.mark.parametrize("ordering", ["gauss-seidel", "jacobi"])
def test_an_output_declared_as_a_derivative_stands_for_fmi2GetRealOutputDerivatives(p2p, ordering):
    """BN2DoF declares dq as q's derivative (the FMI derivative attribute): under
    output-derivatives the master takes q' from the dq it reads anyway (at t_k: its history
    under gauss-seidel, where the plant has stepped); without dq on the bus it asks the plant
    by fmi2GetRealOutputDerivatives. The same bits either way, on both loops."""
    from dataclasses import replace
    scenario = with_overrides(p2p["roo"], stop=0.3, hold="output-derivatives", ordering=ordering)
    md = scenario.instances["plant"].fmu.variables
    assert md["dq[1]"].derivative_of == "q[1]" and md["dq[2]"].derivative_of == "q[2]"
    without_dq = replace(scenario, record=[r for r in scenario.record if r != ("plant", "dq[1]") and r != ("plant", "dq[2]")])
    algorithm = GaussSeidel() if ordering == "gauss-seidel" else Jacobi()
    assert "GET_REAL_OUTPUT_DERIVATIVES #1 order 1" not in algorithm.plan(scenario).describe()
    assert "GET_REAL_OUTPUT_DERIVATIVES #1 order 1" in algorithm.plan(without_dq).describe()
    for loop in ("c", "python"):
        by_bus = simulate(scenario, loop=loop).drop(columns=["plant.dq[1]", "plant.dq[2]"])
        by_call = simulate(without_dq, loop=loop)
        assert list(by_bus.columns) == list(by_call.columns)
        assert by_bus.to_numpy().tobytes() == by_call.to_numpy().tobytes()
    assert not np.array_equal(by_bus.to_numpy(), simulate(with_overrides(scenario, hold="zero-order")).drop(
        columns=["plant.dq[1]", "plant.dq[2]"]).to_numpy())


def test_the_calls_a_step_with_a_hold_saves(p2p):
    """No derivatives for the memoryless controller where they could not show, and no set of the
    observer's interpolated q after its step (robofmu's FMUs end it there), under gauss-seidel;
    under extrapolate the new sample is still set after the step (the line ends elsewhere); and
    where a memoryless FMU's outputs are read after its step (it steps before its source), the
    derivatives are sent."""
    def calls(plan):
        return [(a.kind.name, a.instance) for a in plan.phases["step"]
                if a.kind.name in ("SET_REAL_INPUT_DERIVATIVES", "SET_REAL", "DO_STEP")]

    interpolate = calls(GaussSeidel().plan(with_overrides(p2p["roo"], hold="interpolate")))
    assert ("SET_REAL_INPUT_DERIVATIVES", 3) not in interpolate
    after_observer = interpolate[interpolate.index(("DO_STEP", 2)) + 1]
    assert after_observer == ("SET_REAL", 3)              # straight on to the controller
    extrapolate = calls(GaussSeidel().plan(with_overrides(p2p["roo"], hold="extrapolate")))
    assert extrapolate[extrapolate.index(("DO_STEP", 2)) + 1] == ("SET_REAL", 2)
    controller_first = with_overrides(p2p["roo"], hold="extrapolate")
    from dataclasses import replace
    controller_first = replace(controller_first, order=["reference", "controller", "plant", "observer"])
    plan = GaussSeidel().plan(controller_first)
    assert plan.notes["signals"]["controller.dq_hat[1]"] == "extrapolate"
    assert ("SET_REAL_INPUT_DERIVATIVES", 3) in calls(plan)


def test_a_plan_breaking_a_derivative_rule_is_refused(p2p):
    from dataclasses import replace

    from robofmu.cosim.plan import Action, Kind

    plan = GaussSeidel().plan(with_overrides(p2p["roo"], hold="extrapolate"))
    for bad, message in [(Action(Kind.SET_REAL_INPUT_DERIVATIVES, 1, (14,), (14,), inputs=(0,), order=3, weights=(1.0,)),
                          "order must be 1 to 2"),
                         (Action(Kind.SET_REAL_INPUT_DERIVATIVES, 1, (14,), (14, 15, 16), inputs=(0,), order=1,
                                 weights=(1.0, -1.0)), "one stencil"),
                         (Action(Kind.GET_REAL_OUTPUT_DERIVATIVES, 1, (16, 17), (3, 5), order=1), "contiguous")]:
        with pytest.raises(ValueError, match=message):
            replace(plan, step=plan.step + (bad,)).check()


def test_an_fmu_that_cannot_interpolate_keeps_a_zero_order_hold_with_one_warning(p2p, tmp_path):
    """An observer built without the shim declares canInterpolateInputs="false"."""
    from robofmu.build import build_fmu, model_sources

    source = next(s for s in model_sources() if s.name == "ReducedOrderObserver")
    unshimmed = build_fmu(source, tmp_path, shim_so=None)
    assert capabilities(unshimmed)["canInterpolateInputs"] == "false"
    data = {"connections": [str(c) for c in p2p["roo"].connections],
            "experiment": {"stop": 0.05, "step": 1e-3, "hold": "interpolate"},
            "fmus": {name: {"fmu": str(inst.fmu.path)} for name, inst in p2p["roo"].instances.items()}}
    data["fmus"]["observer"]["fmu"] = str(unshimmed)
    frame = simulate(parse_scenario(data, None))
    warnings = [w for w in frame.attrs["warnings"] if "canInterpolateInputs" in w]
    assert len(warnings) == 1 and warnings[0].startswith("observer (ReducedOrderObserver.fmu) cannot interpolate")
    plan = GaussSeidel().plan(parse_scenario(data, None))
    assert plan.notes["signals"]["observer.q[1]"] == "end" and plan.notes["signals"]["plant.tau[1]"] == "extrapolate"


def test_holds_in_a_scenario_file(p2p, tmp_path):
    scenario = p2p["roo"]
    data = {"connections": [str(c) for c in scenario.connections],
            "experiment": {"stop": 0.01, "step": 1e-3, "hold": "extrapolate"},
            "holds": {"plant.q -> observer.q": "interpolate"},
            "fmus": {name: {"fmu": str(inst.fmu.path)} for name, inst in scenario.instances.items()}}
    loaded = parse_scenario(data, None)
    holds = {str(c): loaded.hold_of(c) for c in loaded.connections}
    assert holds["plant.q[2] -> observer.q[2]"] == "interpolate" and holds["plant.q[1] -> controller.q[1]"] == "extrapolate"
    overridden = with_overrides(loaded, hold="zero-order")
    assert {overridden.hold_of(c) for c in overridden.connections} == {"zero-order"}
    for change, message in [({"experiment": {**data["experiment"], "hold": "linear"}},
                             "experiment.hold = 'linear': expected one of zero-order, extrapolate"),
                            ({"holds": {"plant.q -> controller.q_ref[1]": "interpolate"}}, "connects 2 outputs to 1 inputs"),
                            ({"holds": {"plant.dq -> observer.q": "interpolate"}}, "is not one of the scenario's connections"),
                            ({"holds": {"plant.q -> observer.q": "cubic"}}, "= 'cubic': expected one of")]:
        with pytest.raises(RobofmuError, match=message):
            parse_scenario({**data, **change}, None)
    with pytest.raises(RobofmuError, match="--hold 'cubic'"):
        with_overrides(loaded, hold="cubic")


def test_the_vdc_plants_evaluation_only_outputs_are_computed_when_asked_and_the_same(fmu_dir):
    """tau_a and F* (RobotFmu.on_demand_outputs) are left out of the plant's step and computed
    when a get asks for them: a run that reads them every step and one that reads them once at
    the end give the same bits, and they are the recursion's values (robomodels.vdc)."""
    from robofmu.cosim.scenario import Instance as ScenarioInstance
    from robofmu.study.models import parameter_values
    from robomodels.vdc_study import chain_from

    names = ["tau_a[1]", "tau_a[2]", "Fstar_x[1]", "Fstar_y[2]", "Fstar_m[1]"]
    start = {"q0[1]": 0.3, "q0[2]": -0.4, "dq0[1]": 0.6, "dq0[2]": -0.2}
    every, once = (Instance(fmu_dir / "VDCRobot2.fmu", name, **start) for name in ("every", "once"))
    for k in range(20):
        for o in (every, once):
            o.slave.setReal(o.vrs("tau[1]", "tau[2]"), [2.0 + 0.1 * k, 1.0 - 0.05 * k])
        asked = every.get(*names)                        # at the point, after the new torque
        for o in (every, once):
            o.slave.doStep(k * 2e-3, 2e-3)
    final = every.get("q[1]", "q[2]", "dq[1]", "dq[2]", *names)
    assert final.tobytes() == once.get("q[1]", "q[2]", "dq[1]", "dq[2]", *names).tobytes()
    assert not np.array_equal(asked, final[4:])
    chain = chain_from(parameter_values(ScenarioInstance("plant", read_fmu(fmu_dir / "VDCRobot2.fmu"))))
    signals = chain.plant_signals(final[:2], final[2:4], [2.0 + 0.1 * 19, 1.0 - 0.05 * 19])
    expected = [*signals["tau_a"], signals["F_star"][0, 0], signals["F_star"][1, 1], signals["F_star"][0, 2]]
    assert final[4:] == pytest.approx(expected, rel=1e-12, abs=1e-12)
    every.close()
    once.close()

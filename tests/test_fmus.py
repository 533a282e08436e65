"""The built FMUs: model descriptions, standalone runs, physics, FMI behaviour, error reporting.

The FMUs are built once per session by the ``fmu_dir`` fixture (tests/conftest.py).
"""
import re
import zipfile
import xml.etree.ElementTree as ET
from ctypes import byref

import numpy as np
import pytest
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, calloc, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, free, printLogMessage)
from fmpy.logging import addLoggerProxy
from fmpy.validation import validate_fmu

from robomodels import bn2dof, high_gain, reduced_order
from robomodels.integrate import rk4

FMUS = ("BN2DoF", "ReducedOrderObserver", "HighGainObserver", "PDGravity", "TrajectoryTracking",
        "Reference")
FMI_ERROR = 3

J = ("[1]", "[2]")


def elements(*bases):
    return [b + j for b in bases for j in J]


# Expected ModelStructure/Outputs dependencies (direct feedthrough), per output base name.
EXPECTED_DEPENDENCIES = {
    "BN2DoF": {"q": [], "dq": []},
    "ReducedOrderObserver": {"q_hat": elements("q"), "dq_hat": elements("q")},
    "HighGainObserver": {"q_hat": [], "dq_hat": []},
    "PDGravity": {"tau": elements("q", "dq_hat", "q_ref")},
    "TrajectoryTracking": {"tau": elements("q", "dq_hat", "q_ref", "dq_ref", "ddq_ref")},
    "Reference": {"q_ref": [], "dq_ref": [], "ddq_ref": []},
}

# SI base-unit exponents, written down independently of robofmu.authoring.robot_fmu.UNITS.
BASE_UNITS = {
    "1": {}, "s": {"s": 1}, "1/s": {"s": -1}, "rad": {"rad": 1}, "rad/s": {"rad": 1, "s": -1},
    "rad/s2": {"rad": 1, "s": -2}, "m/s2": {"m": 1, "s": -2}, "kg.m": {"kg": 1, "m": 1},
    "kg.m2": {"kg": 1, "m": 2}, "N.m": {"kg": 1, "m": 2, "s": -2},
    "N.m/rad": {"kg": 1, "m": 2, "s": -2, "rad": -1}, "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
}
# Units of the signals, by base name (all FMUs agree).
SIGNAL_UNITS = {"q": "rad", "q_hat": "rad", "q_ref": "rad", "q0": "rad", "dq": "rad/s",
                "dq_hat": "rad/s", "dq_ref": "rad/s", "dq0": "rad/s", "dq_hat0": "rad/s",
                "ddq_ref": "rad/s2", "tau": "N.m", "Kp": "N.m/rad", "Kv": "N.m.s/rad",
                "Fv": "N.m.s/rad", "theta": "1/s", "N": "1/s", "h_int": "s", "phi11": "kg.m2",
                "phi_c": "kg.m2", "grav1": "kg.m", "g": "m/s2"}


def base_name(name):
    return re.sub(r"\[\d+\]$", "", name)


@pytest.fixture(scope="session")
def fmu_path(fmu_dir):
    def path(name):
        p = fmu_dir / f"{name}.fmu"
        assert p.is_file(), f"{p} was not built"
        return str(p)
    return path


@pytest.fixture(scope="session")
def unzipped(fmu_path, tmp_path_factory):
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = extract(fmu_path(name), str(tmp_path_factory.mktemp(f"unzip_{name}")))
        return cache[name]
    return get


# fmpy's native logger proxy (fmpy.logging.addLoggerProxy, which formats the variadic message)
# has ONE process-wide Python target: whoever called addLoggerProxy last receives the messages of
# every FMU whose callbacks go through the proxy. So there is one module-global logger, alive for
# the whole session, that hands each message to the live Instance of that instance name and
# prints the others the way fmpy's default logger does (so simulate_fmu output stays visible).
_INSTANCES = {}


def _dispatch(env, instance_name, status, category, message):
    name = instance_name.decode("utf-8", "replace") if instance_name else ""
    inst = _INSTANCES.get(name)
    if inst is not None:
        inst.messages.append((status, message.decode("utf-8", "replace")))
    else:
        printLogMessage(env, instance_name, status, category, message)


_LOGGER = fmi2CallbackLoggerTYPE(_dispatch)
_CALLBACKS = fmi2CallbackFunctions()
_CALLBACKS.logger = _LOGGER
_CALLBACKS.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
_CALLBACKS.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
addLoggerProxy(byref(_CALLBACKS))


class Instance:
    """One FMU2Slave instance whose log messages are collected in ``messages``."""

    def __init__(self, fmu_path, unzipdir, instance_name, logging_on=False):
        assert instance_name not in _INSTANCES, f"instance name {instance_name} in use"
        self.name = instance_name
        self.md = read_model_description(fmu_path)
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.messages = []  # (status, text)
        _INSTANCES[instance_name] = self
        # Point the proxy back at _dispatch (other test modules may have re-targeted it;
        # addLoggerProxy is a no-op while the struct already holds the proxy).
        _CALLBACKS.logger = _LOGGER
        addLoggerProxy(byref(_CALLBACKS))
        self.fmu = FMU2Slave(guid=self.md.guid, unzipDirectory=unzipdir,
                             modelIdentifier=self.md.coSimulation.modelIdentifier,
                             instanceName=instance_name)
        self.fmu.instantiate(callbacks=_CALLBACKS, loggingOn=logging_on)

    def set(self, **values):
        for name, value in values.items():
            if isinstance(value, str):
                self.fmu.setString([self.vr[name]], [value])
            else:
                self.fmu.setReal([self.vr[name]], [float(value)])

    def set_vector(self, base, values):
        self.fmu.setReal([self.vr[base + j] for j in J], [float(v) for v in values])

    def get_vector(self, base):
        return np.array(self.fmu.getReal([self.vr[base + j] for j in J]))

    def initialize(self, parameters=None, inputs=None, start=0.0):
        self.fmu.setupExperiment(startTime=start)
        for name, value in (parameters or {}).items():
            self.set(**{name: value})
        self.fmu.enterInitializationMode()
        for base, value in (inputs or {}).items():
            self.set_vector(base, value)
        self.fmu.exitInitializationMode()

    def errors(self):
        return [text for status, text in self.messages if status == FMI_ERROR]

    def free(self):
        try:
            self.fmu.terminate()
        except FMICallException:
            pass  # an instance that failed is retired by the shim: terminate is refused
        self.fmu.freeInstance()
        _INSTANCES.pop(self.name, None)


@pytest.fixture
def instance(fmu_path, unzipped):
    created = []

    def make(name, instance_name=None, logging_on=False):
        inst = Instance(fmu_path(name), unzipped(name), instance_name or name, logging_on)
        created.append(inst)
        return inst
    yield make
    for inst in created:
        inst.free()


def model_description_xml(path):
    with zipfile.ZipFile(path) as z:
        return ET.fromstring(z.read("modelDescription.xml"))


# ------------------------------------------------------------ model descriptions
@pytest.mark.parametrize("name", FMUS)
def test_validates_without_problems(fmu_path, name):
    assert validate_fmu(fmu_path(name)) == []


@pytest.mark.parametrize("name", FMUS)
def test_real_variables_have_units_and_descriptions(fmu_path, name):
    md = read_model_description(fmu_path(name))
    defined = {u.name: u for u in md.unitDefinitions}
    reals = [v for v in md.modelVariables if v.type == "Real"]
    assert len(reals) >= 4
    for v in reals:
        assert v.unit, f"{name}.{v.name} has no unit"
        assert v.description and v.description.strip(), f"{name}.{v.name} has no description"
        assert v.unit in defined, f"{name}.{v.name}: unit {v.unit} not in UnitDefinitions"
        expected = SIGNAL_UNITS.get(base_name(v.name))
        if expected is not None:
            assert v.unit == expected, f"{name}.{v.name}: unit {v.unit}, expected {expected}"
    # Every defined unit is used, and its BaseUnit exponents are the SI ones.
    assert {v.unit for v in reals} == set(defined)
    root = model_description_xml(fmu_path(name))
    for unit in root.find("UnitDefinitions"):
        base = unit.find("BaseUnit")
        exponents = {k: int(v) for k, v in base.attrib.items()} if base is not None else {}
        assert exponents == BASE_UNITS[unit.get("name")], unit.get("name")


@pytest.mark.parametrize("name", FMUS)
def test_output_dependencies(fmu_path, name):
    md = read_model_description(fmu_path(name))
    expected = EXPECTED_DEPENDENCIES[name]
    outputs = {o.variable.name: sorted(d.name for d in o.dependencies) for o in md.outputs}
    assert set(outputs) == {n for base in expected for n in elements(base)}
    declared_outputs = {v.name for v in md.modelVariables if v.causality == "output"}
    assert set(outputs) == declared_outputs
    for output, deps in outputs.items():
        assert deps == sorted(expected[base_name(output)]), output
    # "depends on nothing" must be written as dependencies="" (an absent attribute
    # would mean "depends on every known", FMI 2.0 section 2.2.8).
    root = model_description_xml(fmu_path(name))
    for unknown in root.find("ModelStructure").find("Outputs"):
        assert "dependencies" in unknown.attrib


# ----------------------------------------------------------- standalone runs
@pytest.mark.parametrize("name", FMUS)
def test_runs_standalone_with_defaults(fmu_path, name):
    md = read_model_description(fmu_path(name))
    de = md.defaultExperiment
    start, stop, step = float(de.startTime), float(de.stopTime), float(de.stepSize)
    result = simulate_fmu(fmu_path(name), output_interval=step)
    assert len(result) == round((stop - start) / step) + 1
    assert result["time"][-1] == pytest.approx(stop, abs=1e-9)
    for column in result.dtype.names:
        assert np.all(np.isfinite(result[column])), column


def test_bn2dof_falls_under_gravity(fmu_path):
    result = simulate_fmu(fmu_path("BN2DoF"), stop_time=1.0, step_size=1e-3, output_interval=1e-3)
    q1, dq1 = result["q[1]"], result["dq[1]"]
    assert q1[0] == 0.5 and result["q[2]"][0] == 0.5 and dq1[0] == 0.0
    # G1(0.5, 0.5) = 10 (7.6 sin 0.5 + 0.63 sin 1) > 0, so q1'' < 0 at rest:
    ddq0 = bn2dof.acceleration(bn2dof.Coefficients(), np.array([0.5, 0.5]), np.zeros(2), np.zeros(2))
    assert ddq0[0] == pytest.approx(-4.29, abs=0.01)
    # first 100 ms: q1 decreases, q1(t) ~ q1(0) + ddq0 t^2 / 2
    early = result["time"] <= 0.1
    assert np.all(np.diff(q1[early]) < 0)
    assert np.all(dq1[1:np.count_nonzero(early)] < 0)
    t = result["time"][10]  # 10 ms
    assert q1[10] - 0.5 == pytest.approx(0.5 * ddq0[0] * t**2, rel=1e-2)
    assert q1[-1] < 0.0  # it has swung down past q1 = 0 within the first second
    assert np.all(np.isfinite(result["dq[2]"]))


def test_reference_output(fmu_path):
    result = simulate_fmu(fmu_path("Reference"), stop_time=10.0, output_interval=0.05)
    t = result["time"]
    assert len(t) == 201
    w1, w2 = np.pi / 4, np.pi / 5
    np.testing.assert_allclose(result["q_ref[1]"], 0.8 - np.cos(w1 * t), atol=1e-12)
    np.testing.assert_allclose(result["q_ref[2]"], 0.8 - np.cos(w2 * t), atol=1e-12)
    np.testing.assert_allclose(result["dq_ref[1]"], w1 * np.sin(w1 * t), atol=1e-12)
    np.testing.assert_allclose(result["ddq_ref[2]"], w2**2 * np.cos(w2 * t), atol=1e-12)


@pytest.mark.parametrize("name", ["PDGravity", "TrajectoryTracking"])
def test_controller_output_matches_control_law(fmu_path, name):
    from robomodels import control_laws
    q, dq_hat, q_ref, dq_ref, ddq_ref = ((0.4, -0.3), (0.5, 1.5), (0.8, 0.2), (-0.3, 0.7), (1.1, -0.6))
    start = {}
    for base, value in zip(("q", "dq_hat", "q_ref", "dq_ref", "ddq_ref"), (q, dq_hat, q_ref, dq_ref, ddq_ref)):
        start.update({base + j: v for j, v in zip(J, value)})
    result = simulate_fmu(fmu_path(name), stop_time=0.01, step_size=1e-3, output_interval=1e-3,
                          start_values=start)
    model = bn2dof.Coefficients()
    Kp, Kv = np.array([80.0, 100.0]), np.array([33.0, 10.0])
    args = [np.array(v) for v in (q, dq_hat, q_ref)]
    if name == "PDGravity":
        expected = control_laws.pd_gravity(model, Kp, Kv, *args)
        # (68) written out: G(q) - Kp (q - q_d) - Kv q_hat'
        written = bn2dof.gravity(model, args[0]) - Kp * (args[0] - args[2]) - Kv * args[1]
        np.testing.assert_allclose(expected, written, rtol=1e-14)
    else:
        expected = control_laws.trajectory_tracking(model, Kp, Kv, *args, np.array(dq_ref), np.array(ddq_ref))
    np.testing.assert_allclose(result["tau[1]"], expected[0], rtol=1e-12)
    np.testing.assert_allclose(result["tau[2]"], expected[1], rtol=1e-12)
    assert np.abs(expected).min() > 1.0  # a non-trivial operating point


# ------------------------------------------------------------------- energy
def energies(model, result):
    q = np.column_stack([result["q[1]"], result["q[2]"]])
    dq = np.column_stack([result["dq[1]"], result["dq[2]"]])
    kinetic = np.array([bn2dof.kinetic_energy(model, a, b) for a, b in zip(q, dq)])
    potential = np.array([bn2dof.potential_energy(model, a) for a in q])
    return kinetic, potential, dq


def test_energy_is_conserved_without_friction(fmu_path):
    # h_int pinned to 1e-3 s (one RK4 step per communication step, the current default)
    start = {"Fv[1]": 0.0, "Fv[2]": 0.0, "q0[1]": 1.0, "q0[2]": -0.5, "dq0[1]": 0.5, "dq0[2]": 0.2,
             "h_int": 1e-3}
    result = simulate_fmu(fmu_path("BN2DoF"), start_values=start, stop_time=10.0, step_size=1e-3,
                          output_interval=1e-3)
    assert len(result) == 10001
    model = bn2dof.Coefficients(Fv=np.zeros(2))
    kinetic, potential, _ = energies(model, result)
    total = kinetic + potential
    drift = np.abs(total - total[0]).max() / abs(total[0])
    print(f"\nBN2DoF frictionless 10 s at 1 ms (h_int = 1e-3): E0 = {total[0]:.12g} J, "
          f"max relative energy drift = {drift:.3e}, kinetic energy range "
          f"[{kinetic.min():.4g}, {kinetic.max():.4g}] J")
    # Measured 1.98e-12 (RK4, h = 1e-3, 1e4 steps; 1.7e-14 with h_int = 1e-4): the bound
    # is ~10x the measurement, far below the 1e-6 requirement.
    assert drift < 2e-11
    assert drift < 1e-6
    # the motion is not trivial: energy is exchanged between kinetic and potential
    assert kinetic.max() - kinetic.min() > 1.0
    assert np.ptp(result["q[1]"]) > 0.5


def test_friction_dissipates_energy_at_the_rate_dq_Fv_dq(fmu_path):
    Fv = np.array([1.0, 0.5])
    start = {"Fv[1]": Fv[0], "Fv[2]": Fv[1], "q0[1]": 1.0, "q0[2]": -0.5, "dq0[1]": 0.5, "dq0[2]": 0.2}
    result = simulate_fmu(fmu_path("BN2DoF"), start_values=start, stop_time=2.0, step_size=1e-3,
                          output_interval=1e-3)
    model = bn2dof.Coefficients(Fv=Fv)
    kinetic, potential, dq = energies(model, result)
    total = kinetic + potential
    assert np.all(np.diff(total) <= 1e-12)  # dE/dt = -q'^T Fv q' <= 0 (P2 makes C do no work)
    power = -(dq * dq) @ Fv
    dissipated = np.concatenate([[0.0], np.cumsum(0.5 * (power[1:] + power[:-1]) * 1e-3)])
    assert total[-1] - total[0] < -1.0
    np.testing.assert_allclose(total - total[0], dissipated, atol=1e-5)


# ------------------------------------------------------------ value access
def test_get_and_set_real_in_any_order_and_mix(instance):
    """fmi2GetReal/fmi2SetReal with vector elements in any order, repeated, and mixed with
    scalars (the authoring layer batches a repeated request) give each variable's own value."""
    p = instance("BN2DoF")
    vr = p.vr
    p.fmu.setupExperiment(startTime=0.0)
    p.fmu.setReal([vr["phi11"], vr["q0[2]"], vr["q0[1]"]], [8.5, -0.2, 0.1])      # scalar and vector
    p.fmu.enterInitializationMode()
    p.fmu.exitInitializationMode()
    assert p.fmu.getReal([vr[n] for n in ("q0[2]", "phi11", "q0[1]", "q0[2]", "dq0[1]")]) == [
        -0.2, 8.5, 0.1, -0.2, 0.0]
    for _ in range(2):     # the second call runs the plan made by the first
        assert p.fmu.getReal([vr["dq[2]"], vr["q[2]"], vr["q[1]"], vr["q[2]"]]) == [0.0, -0.2, 0.1, -0.2]
        p.fmu.setReal([vr["tau[2]"], vr["tau[1]"]], [3.0, -1.0])
        assert p.fmu.getReal([vr["tau[1]"], vr["tau[2]"]]) == [-1.0, 3.0]
        # whole vectors in order (one run each), then a run that is part of a vector
        p.fmu.setReal([vr["tau[1]"], vr["tau[2]"]], [5.0, 6.0])
        assert p.fmu.getReal([vr[n] for n in ("q[1]", "q[2]", "tau[1]", "tau[2]", "dq[1]")]) == [
            0.1, -0.2, 5.0, 6.0, 0.0]
        assert p.fmu.getReal([vr["tau[2]"]]) == [6.0]


# ----------------------------------------------------------------- feedthrough
def test_reduced_order_observer_feedthrough_right_after_set(instance):
    R1, R2, N = np.array([0.5, -1.0]), np.array([2.0, -0.5]), np.array([-30.0, -12.0])
    q0, dq_hat0, tau = np.array([0.3, -0.4]), np.array([0.4, -0.7]), np.array([1.0, -2.0])
    obs = instance("ReducedOrderObserver")
    params = {"dq_hat0[1]": dq_hat0[0], "dq_hat0[2]": dq_hat0[1], "h_int": 1e-4}
    for base, value in (("R1", R1), ("R2", R2), ("N", N)):
        params.update({base + j: v for j, v in zip(J, value)})
    obs.initialize(params, inputs={"q": q0, "tau": tau})
    np.testing.assert_allclose(obs.get_vector("dq_hat"), dq_hat0, rtol=1e-14)
    np.testing.assert_array_equal(obs.get_vector("q_hat"), q0)

    obs.fmu.doStep(0.0, 1e-3)
    d = reduced_order.design(R1, R2, N)
    model = bn2dof.Coefficients()
    z = rk4(lambda t, z: reduced_order.z_rate(d, model, z, q0, tau), 0.0,
            reduced_order.initial_z(d, q0, dq_hat0), 1e-3, 1e-4)
    before = obs.get_vector("dq_hat")
    np.testing.assert_allclose(before, z / R2 - N * q0, rtol=1e-12)

    delta = np.array([0.01, -0.02])
    obs.set_vector("q", q0 + delta)       # no doStep in between
    after = obs.get_vector("dq_hat")
    np.testing.assert_allclose(after, z / R2 - N * (q0 + delta), rtol=1e-12)   # (15)
    np.testing.assert_allclose(after - before, -N * delta, rtol=1e-9)          # = (0.3, -0.24)
    np.testing.assert_array_equal(obs.get_vector("q_hat"), q0 + delta)


def test_high_gain_observer_has_no_feedthrough(instance):
    obs = instance("HighGainObserver")
    obs.initialize(inputs={"q": (0.3, -0.4)})
    obs.fmu.doStep(0.0, 1e-3)
    before = np.concatenate([obs.get_vector("q_hat"), obs.get_vector("dq_hat")])
    obs.set_vector("q", (1.3, 0.6))
    after = np.concatenate([obs.get_vector("q_hat"), obs.get_vector("dq_hat")])
    np.testing.assert_array_equal(after, before)
    assert np.abs(before).max() > 1e-3  # the step did move the estimate


# ------------------------------------------------------------- bad parameters
BAD_PARAMETERS = [
    ("ReducedOrderObserver", {"R2[1]": 0.0}, r"R2\[1\] = 0"),
    ("ReducedOrderObserver", {"N[2]": 5.0}, r"N\[2\] = 5"),
    ("ReducedOrderObserver", {"h_int": 0.0}, r"h_int = 0"),
    ("ReducedOrderObserver", {"integrator": "midpoint"}, r"integrator = 'midpoint'"),
    ("HighGainObserver", {"theta": -1.0}, r"theta = -1"),
    ("HighGainObserver", {"integrator": "midpoint"}, r"integrator = 'midpoint'"),
    ("HighGainObserver", {"h_int": 0.0}, r"h_int = 0"),
    ("PDGravity", {"Kp[1]": -3.0}, r"Kp\[1\] = -3"),
    ("TrajectoryTracking", {"Kp[1]": -3.0}, r"Kp\[1\] = -3"),
    ("BN2DoF", {"h_int": 0.0}, r"h_int = 0"),
    ("BN2DoF", {"Fv[2]": -1.0}, r"Fv"),
]


@pytest.mark.parametrize("name, parameters, pattern", BAD_PARAMETERS,
                         ids=[f"{n}-{next(iter(p))}" for n, p, _ in BAD_PARAMETERS])
@pytest.mark.parametrize("logging_on", [False, True], ids=["logging-off", "logging-on"])
def test_bad_parameter_fails_initialization_with_error(instance, name, parameters, pattern, logging_on):
    inst = instance(name, logging_on=logging_on)
    with pytest.raises(FMICallException) as raised:
        inst.initialize(parameters)
    assert raised.value.function == "fmi2ExitInitializationMode"
    assert raised.value.status == FMI_ERROR
    errors = inst.errors()
    assert any(re.search(pattern, text) for text in errors), errors
    assert any(text.startswith(f"{name}: ") for text in errors), errors  # names the instance


def test_bad_parameter_via_simulate_fmu_prints_message(fmu_path, capfd):
    with pytest.raises(FMICallException) as raised:
        simulate_fmu(fmu_path("ReducedOrderObserver"), start_values={"integrator": "midpoint"},
                     stop_time=0.01)
    assert raised.value.status == FMI_ERROR
    out = capfd.readouterr().out
    assert "[ERROR] ReducedOrderObserver: invalid parameter: integrator = 'midpoint'" in out


def test_good_parameters_initialize(instance):
    # The same FMUs initialise with valid non-default values (so the failures above are
    # caused by the bad value, not by setting parameters at all).
    for name, parameters in (("ReducedOrderObserver", {"R2[1]": -2.0, "N[2]": -5.0, "integrator": "euler"}),
                             ("HighGainObserver", {"theta": 60.0}),
                             ("PDGravity", {"Kp[1]": 3.0}),
                             ("BN2DoF", {"h_int": 2e-4})):
        inst = instance(name)
        inst.initialize(parameters)
        inst.fmu.doStep(0.0, 1e-3)
        assert inst.errors() == []


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_nan_state_fails_step_with_error_naming_the_state(instance):
    plant = instance("BN2DoF", "plant")
    plant.initialize()
    plant.fmu.doStep(0.0, 1e-3)
    plant.set_vector("tau", (1e300, 0.0))
    with pytest.raises(FMICallException) as raised:
        plant.fmu.doStep(1e-3, 1e-3)
    assert raised.value.function == "fmi2DoStep"
    assert raised.value.status == FMI_ERROR
    errors = plant.errors()
    assert any(re.search(r"state q\[1\] = (nan|-?inf) at t = 0.002 s.*diverged", text)
               for text in errors), errors


# ----------------------------------------------------------- side by side
def test_several_instances_do_not_interfere(instance):
    """Plant -> two reduced-order observers (different R2, N) and a high-gain observer, all in
    one process, stepped together; each must match its own pure-Python replica."""
    h, steps, h_int = 1e-3, 150, 5e-4   # h_int pinned: two RK4 substeps per step everywhere
    model = bn2dof.Coefficients()
    plant = instance("BN2DoF", "plant")
    plant.initialize({"q0[1]": 0.2, "q0[2]": 0.9, "dq0[1]": 0.3, "dq0[2]": -0.6, "h_int": h_int})
    designs = {"roo_a": ((0.0, 0.0), (1.0, 1.0), (-30.0, -30.0)),
               "roo_b": ((1.0, -2.0), (3.0, -0.5), (-5.0, -8.0))}
    observers = {}
    for inst_name, (R1, R2, N) in designs.items():
        obs = instance("ReducedOrderObserver", inst_name)
        params = {"dq_hat0[1]": 1.0, "dq_hat0[2]": -1.0, "h_int": h_int}
        for base, value in (("R1", R1), ("R2", R2), ("N", N)):
            params.update({base + j: v for j, v in zip(J, value)})
        obs.initialize(params, inputs={"q": (0.2, 0.9)})
        observers[inst_name] = obs
    hgo = instance("HighGainObserver", "hgo")
    hgo.initialize({"theta": 20.0, "q_hat0[1]": 0.0, "q_hat0[2]": 0.0, "h_int": h_int}, inputs={"q": (0.2, 0.9)})

    # pure-Python replicas
    x = np.array([0.2, 0.9, 0.3, -0.6])
    ds = {k: reduced_order.design(*v) for k, v in designs.items()}
    zs = {k: reduced_order.initial_z(ds[k], x[:2], np.array([1.0, -1.0])) for k in ds}
    k_hg = high_gain.gain(20.0)
    xh = np.zeros(4)
    tau = np.zeros(2)
    largest_difference = 0.0
    for step in range(steps):
        t = step * h
        q = plant.get_vector("q")
        np.testing.assert_allclose(q, x[:2], rtol=1e-12, atol=1e-14)
        for obs in (*observers.values(), hgo):
            obs.set_vector("q", q)
            obs.set_vector("tau", tau)
        for inst_name, obs in observers.items():
            expected = reduced_order.estimate(ds[inst_name], zs[inst_name], x[:2])[1]
            np.testing.assert_allclose(obs.get_vector("dq_hat"), expected, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(hgo.get_vector("dq_hat"), xh[2:], rtol=1e-10, atol=1e-12)
        largest_difference = max(largest_difference, np.abs(observers["roo_a"].get_vector("dq_hat")
                                                            - observers["roo_b"].get_vector("dq_hat")).max())
        for inst in (plant, *observers.values(), hgo):
            inst.fmu.doStep(t, h)
        qk = x[:2].copy()
        x = rk4(lambda s, y: np.concatenate([y[2:], bn2dof.acceleration(model, y[:2], y[2:], tau)]),
                t, x, h, h_int)
        for k in zs:
            zs[k] = rk4(lambda s, z, k=k: reduced_order.z_rate(ds[k], model, z, qk, tau), t, zs[k], h, h_int)
        xh = rk4(lambda s, y: high_gain.state_rate(model, k_hg, y, qk, tau), t, xh, h, h_int)
    # different parameters really give different outputs
    assert largest_difference > 0.1
    # and the fast observer (N = -30) is much closer to the true velocity than the slow one
    # (N = -5, -8) after 150 ms: linear decay alone gives exp(-4.5) vs exp(-0.75)
    dq_true = plant.get_vector("dq")
    observers["roo_a"].set_vector("q", plant.get_vector("q"))
    observers["roo_b"].set_vector("q", plant.get_vector("q"))
    err_a = np.abs(observers["roo_a"].get_vector("dq_hat") - dq_true).max()
    err_b = np.abs(observers["roo_b"].get_vector("dq_hat") - dq_true).max()
    print(f"\nvelocity errors after {steps} ms: fast observer {err_a:.4f}, slow {err_b:.4f} rad/s")
    assert err_a < 0.05 < 0.2 < err_b  # measured 0.0201 and 0.319 (see print)
    for inst in (plant, *observers.values(), hgo):
        assert inst.errors() == []

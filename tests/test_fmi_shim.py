"""The FMI error shim turns pythonfmu's "Python exception = fmi2Fatal" into fmi2Error.

A tiny pythonfmu FMU is built once per module, shimmed, and driven through
fmpy in this very process (pythonfmu runs the slave in the host interpreter).
Log messages go through fmpy's default logger, which prints
"[<STATUS>] <message>", so they are read back with capfd.
"""

import gc
import math
import shutil
import sys
import zipfile
from pathlib import Path

import pytest

fmpy = pytest.importorskip("fmpy")
pytest.importorskip("pythonfmu")

from fmpy.fmi1 import FMICallException  # noqa: E402
from fmpy.fmi2 import FMU2Slave  # noqa: E402
from pythonfmu.builder import FmuBuilder  # noqa: E402

from robofmu.build.shim import compile_shim, install_error_shim  # noqa: E402

FMI_ERROR = 3
FMI_FATAL = 4

# The module name ends up in this process's sys.modules (pythonfmu imports it
# into the running interpreter), hence the unusual name.
PROBE_SCRIPT = '''
import math

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real
from pythonfmu.enums import Fmi2Initial, Fmi2Status


class ShimProbe(Fmi2Slave):
    """y = p * u, with Python exceptions for a bad parameter and a NaN input."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.p = 1.0
        self.u = 0.0
        self.y = 0.0
        self.register_variable(Real("p", causality=Fmi2Causality.parameter,
                                    variability=Fmi2Variability.fixed,
                                    initial=Fmi2Initial.exact))
        self.register_variable(Real("u", causality=Fmi2Causality.input))
        self.register_variable(Real("y", causality=Fmi2Causality.output))

    def exit_initialization_mode(self):
        if self.p <= 0:
            raise ValueError(f"p = {self.p} must be positive")

    def do_step(self, current_time, step_size):
        if math.isnan(self.u):
            raise ValueError("u is NaN")
        self.y = self.p * self.u
        # An ordinary (debug) message, to check the shim's logging filter.
        self.log("probe stepped", Fmi2Status.ok)
        return True
'''

VR_P, VR_U, VR_Y = 0, 1, 2


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    """Build the probe FMU once; return shimmed and plain copies, extracted."""
    root = tmp_path_factory.mktemp("shim_probe")
    script = root / "shim_probe_fmu.py"
    script.write_text(PROBE_SCRIPT)
    built = Path(FmuBuilder.build_FMU(script, dest=root))
    if not built.is_absolute():
        built = root / built.name

    plain = root / "plain" / "ShimProbe.fmu"
    shimmed = root / "shimmed" / "ShimProbe.fmu"
    for path in (plain, shimmed):
        path.parent.mkdir()
        shutil.copy(built, path)
    install_error_shim(shimmed, compile_shim(root / "build"))

    md = fmpy.read_model_description(str(shimmed))
    return {
        "md": md,
        "plain_fmu": plain,
        "shimmed_fmu": shimmed,
        "plain": fmpy.extract(str(plain), unzipdir=str(root / "plain_x")),
        "shimmed": fmpy.extract(str(shimmed), unzipdir=str(root / "shimmed_x")),
    }


def open_slave(fmus, which, name, p=None, logging_on=False):
    """Instantiate and enter initialization mode (parameters are set there)."""
    md = fmus["md"]
    slave = FMU2Slave(guid=md.guid, unzipDirectory=fmus[which],
                      modelIdentifier=md.coSimulation.modelIdentifier,
                      instanceName=name)
    slave.instantiate(loggingOn=logging_on)
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    if p is not None:
        slave.setReal([VR_P], [p])
    return slave


def close_slave(slave, terminate=True):
    if terminate:
        slave.terminate()
    slave.freeInstance()


def status_of(excinfo):
    exc = excinfo.value
    if hasattr(exc, "status"):
        return exc.status
    return FMI_ERROR if "status 3" in str(exc) else None


def step(slave, u, t=0.0, h=0.1):
    slave.setReal([VR_U], [u])
    slave.doStep(currentCommunicationPoint=t, communicationStepSize=h)
    return slave.getReal([VR_Y])[0]


def test_install_layout(fmus):
    with zipfile.ZipFile(fmus["shimmed_fmu"]) as z:
        names = set(z.namelist())
        assert z.getinfo("binaries/linux64/ShimProbe.so").compress_type == zipfile.ZIP_DEFLATED
    with zipfile.ZipFile(fmus["plain_fmu"]) as z:
        plain_names = set(z.namelist())
        original = z.read("binaries/linux64/ShimProbe.so")
    assert names == plain_names | {"binaries/linux64/ShimProbe_pythonfmu.so", "binaries/linux64/ShimProbe_shim.txt"}
    with zipfile.ZipFile(fmus["shimmed_fmu"]) as z:
        assert z.read("binaries/linux64/ShimProbe_pythonfmu.so") == original
        assert z.read("binaries/linux64/ShimProbe.so") != original
        settings = dict(line.split("=", 1) for line in z.read("binaries/linux64/ShimProbe_shim.txt").decode()
                        .splitlines() if not line.startswith("#"))
    # the GUID the shim checks is the modelDescription's; the Python is this one
    assert settings["guid"] == fmus["md"].guid
    assert settings["python"] == sys.executable and Path(settings["libpython"]).is_file()


def test_valid_parameter_initializes_and_steps(fmus):
    slave = open_slave(fmus, "shimmed", "ok", p=1.0)
    slave.exitInitializationMode()
    assert step(slave, 2.0) == 2.0
    close_slave(slave)


@pytest.mark.parametrize("logging_on", [False, True])
def test_bad_parameter_is_error_not_fatal(fmus, capfd, logging_on):
    slave = open_slave(fmus, "shimmed", "bad_p", p=-1.0, logging_on=logging_on)
    with pytest.raises(FMICallException) as excinfo:
        slave.exitInitializationMode()
    assert status_of(excinfo) == FMI_ERROR
    out = capfd.readouterr().out
    # Forwarded even with logging off, and with the status actually returned.
    assert "p = -1" in out
    assert "[ERROR] Fatal py exception encountered" in out
    assert "[FATAL]" not in out
    close_slave(slave, terminate=False)


def test_nan_input_is_error_not_fatal(fmus, capfd):
    slave = open_slave(fmus, "shimmed", "nan_u")
    slave.exitInitializationMode()
    slave.setReal([VR_U], [math.nan])
    with pytest.raises(FMICallException) as excinfo:
        slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.1)
    assert status_of(excinfo) == FMI_ERROR
    assert "u is NaN" in capfd.readouterr().out
    close_slave(slave, terminate=False)


def test_unshimmed_fmu_still_reports_fatal(fmus):
    """Documents why the shim exists (and that the plain copy is untouched)."""
    slave = open_slave(fmus, "plain", "plain_nan")
    slave.exitInitializationMode()
    slave.setReal([VR_U], [math.nan])
    with pytest.raises(FMICallException) as excinfo:
        slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.1)
    assert excinfo.value.status == FMI_FATAL
    # Deliberately not freed: pythonfmu 0.7.0 already released this
    # instance's Python objects, and fmi2FreeInstance would decref them again
    # (use-after-free in this very interpreter).  The shim avoids exactly that.


def test_failed_instance_is_retired(fmus, capfd):
    slave = open_slave(fmus, "shimmed", "retired")
    slave.exitInitializationMode()
    slave.setReal([VR_U], [math.nan])
    with pytest.raises(FMICallException):
        slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=0.1)
    capfd.readouterr()
    for call in (lambda: slave.getReal([VR_Y]), slave.reset):
        with pytest.raises(FMICallException) as excinfo:
            call()
        assert status_of(excinfo) == FMI_ERROR
    out = capfd.readouterr().out
    assert "fmi2GetReal: instance unusable after a Python exception" in out
    assert "fmi2Reset: instance unusable" in out
    close_slave(slave, terminate=False)


def test_many_errors_leave_interpreter_intact(fmus):
    """Un-shimmed, a handful of these cycles segfaults the process in the GC."""
    for i in range(30):
        # Odd cycles fail in exit_initialization_mode, even ones in do_step.
        slave = open_slave(fmus, "shimmed", f"cycle{i}", p=-1.0 if i % 2 else 1.0)
        with pytest.raises(FMICallException):
            slave.exitInitializationMode()
            step(slave, math.nan)
        close_slave(slave, terminate=False)
        gc.collect()
    healthy = open_slave(fmus, "shimmed", "healthy", p=2.0)
    healthy.exitInitializationMode()
    assert step(healthy, 2.0) == 4.0
    close_slave(healthy)


def test_instances_side_by_side(fmus):
    a = open_slave(fmus, "shimmed", "a", p=1.0)
    b = open_slave(fmus, "shimmed", "b", p=3.0)
    c = open_slave(fmus, "plain", "c", p=2.0)
    for slave in (a, b, c):
        slave.exitInitializationMode()
    assert [step(s, 2.0) for s in (a, b, c)] == [2.0, 6.0, 4.0]

    # An error in one instance leaves the others (shimmed or not) working.
    b.setReal([VR_U], [math.nan])
    with pytest.raises(FMICallException) as excinfo:
        b.doStep(currentCommunicationPoint=0.1, communicationStepSize=0.1)
    assert status_of(excinfo) == FMI_ERROR
    assert step(a, 5.0, t=0.1) == 5.0
    assert step(c, 5.0, t=0.1) == 10.0

    close_slave(b, terminate=False)
    close_slave(a)
    close_slave(c)


def test_logging_filter_follows_host(fmus, capfd):
    quiet = open_slave(fmus, "shimmed", "quiet", logging_on=False)
    quiet.exitInitializationMode()
    step(quiet, 1.0)
    assert "probe stepped" not in capfd.readouterr().out
    close_slave(quiet)

    chatty = open_slave(fmus, "shimmed", "chatty", logging_on=True)
    chatty.exitInitializationMode()
    step(chatty, 1.0)
    assert "probe stepped" in capfd.readouterr().out

    # pythonfmu files Fmi2Status.ok messages under "logAll"; the exception
    # message must get through a category list that excludes it.
    chatty.setDebugLogging(True, ["logStatusError"])
    step(chatty, 1.0, t=0.1)
    assert "probe stepped" not in capfd.readouterr().out
    chatty.setReal([VR_U], [math.nan])
    with pytest.raises(FMICallException):
        chatty.doStep(currentCommunicationPoint=0.2, communicationStepSize=0.1)
    assert "u is NaN" in capfd.readouterr().out
    close_slave(chatty, terminate=False)


def test_simulate_fmu_runs_to_end(fmus):
    result = fmpy.simulate_fmu(str(fmus["shimmed_fmu"]), output=["y"])
    # No DefaultExperiment in the FMU: fmpy runs from 0 to 1.
    assert result["time"][-1] == pytest.approx(1.0)
    assert all(result["y"] == 0.0)  # defaults: p = 1, u = 0


def test_missing_inner_library_is_reported(fmus, tmp_path, capfd):
    unzipdir = fmpy.extract(str(fmus["shimmed_fmu"]), unzipdir=str(tmp_path / "x"))
    (Path(unzipdir) / "binaries" / "linux64" / "ShimProbe_pythonfmu.so").unlink()
    md = fmus["md"]
    slave = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir,
                      modelIdentifier=md.coSimulation.modelIdentifier,
                      instanceName="orphan")
    with pytest.raises(Exception, match="Failed to instantiate"):
        slave.instantiate()
    out = capfd.readouterr().out
    assert "[FATAL] FMI shim: cannot load pythonfmu library" in out
    assert "ShimProbe_pythonfmu.so" in out


def test_install_twice_raises(fmus, tmp_path):
    again = tmp_path / "ShimProbe.fmu"
    shutil.copy(fmus["shimmed_fmu"], again)
    before = again.read_bytes()
    with pytest.raises(ValueError, match="already shimmed"):
        install_error_shim(again, compile_shim(tmp_path / "build"))
    assert again.read_bytes() == before


def test_compile_shim_needs_a_compiler(monkeypatch, tmp_path):
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(RuntimeError, match="needs a C compiler"):
        compile_shim(tmp_path)


def test_a_wrong_guid_is_refused_at_instantiation(fmus, capfd):
    md = fmus["md"]
    slave = FMU2Slave(guid="{not-this-fmu}", unzipDirectory=fmus["shimmed"],
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="stranger")
    with pytest.raises(Exception, match="Failed to instantiate"):
        slave.instantiate()
    out = capfd.readouterr().out
    assert f'[ERROR] fmi2Instantiate: GUID "{{not-this-fmu}}" does not match this FMU\'s binary, built for "{md.guid}"' in out
    # pythonfmu's own binary accepts any GUID (what the standard asks the FMU to check)
    plain = FMU2Slave(guid="{not-this-fmu}", unzipDirectory=fmus["plain"],
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="accepted")
    plain.instantiate()
    plain.freeInstance()

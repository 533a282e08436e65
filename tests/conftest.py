"""Session fixtures: the FMUs are built once per test session; every test starts and ends with
fmpy's logger proxy pointed at a logger alive for the whole session."""
from ctypes import byref
from pathlib import Path

import pytest
from fmpy.fmi2 import fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, printLogMessage
from fmpy.logging import addLoggerProxy

# fmpy's native logger proxy (fmpy.logging.addLoggerProxy: it formats the variadic message, which
# ctypes cannot) has ONE process-wide target: the logger of the struct last passed to
# addLoggerProxy. Every FMU whose callbacks hold the proxy -- fmpy's default callbacks, used by
# FMU2Slave.instantiate() without callbacks -- logs into that target. A test that registers a
# logger living only as long as the test (a closure, say) leaves the target dangling when the test
# ends, and the next message of any later test jumps into the freed ctypes closure: a segmentation
# fault (tests/test_vdc_closed_loop.py, then test_holds.py's first logged message). So the proxy
# is pointed back at fmpy's printer, a ctypes callback that lives as long as this module, before
# and after every test (after: fixtures torn down later may still log).
_PRINT_LOGGER = fmi2CallbackLoggerTYPE(printLogMessage)


def point_fmpy_logger_proxy_at_print() -> None:
    callbacks = fmi2CallbackFunctions()
    callbacks.logger = _PRINT_LOGGER
    addLoggerProxy(byref(callbacks))


@pytest.fixture(autouse=True)
def fmpy_logger_proxy_alive():
    point_fmpy_logger_proxy_at_print()
    yield
    point_fmpy_logger_proxy_at_print()


@pytest.fixture(scope="session")
def fmu_dir(tmp_path_factory) -> Path:
    from robofmu.build import build_all

    out = tmp_path_factory.mktemp("fmus")
    build_all(out)
    return out


@pytest.fixture(scope="session")
def typed_fmus(tmp_path_factory) -> Path:
    """The test FMUs of tests/models/typed.py (TypedCounter, TypedEcho: every FMI 2.0 type, value
    references shared across types), built without the shim."""
    from robofmu.build import build_fmu
    from robofmu.build.sources import folder_sources

    out = tmp_path_factory.mktemp("typed_fmus")
    for source in folder_sources("tests", Path(__file__).resolve().parent / "models"):
        build_fmu(source, out, shim_so=None)
    return out

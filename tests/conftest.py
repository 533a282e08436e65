"""Session fixtures: the FMUs are built once per test session."""
from pathlib import Path

import pytest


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

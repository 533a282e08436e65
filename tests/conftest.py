"""Session fixtures: the FMUs are built once per test session."""
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def fmu_dir(tmp_path_factory) -> Path:
    from robofmu.build import build_all

    out = tmp_path_factory.mktemp("fmus")
    build_all(out)
    return out

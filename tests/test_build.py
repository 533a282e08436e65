"""``robofmu build``: what goes into an FMU (issue 2: several FMUs in one process)."""
import sys
import zipfile

import fmpy

from robofmu.build import model_names, packed_package_name, stale_fmus


def test_every_model_is_built_with_unique_script_and_package_names(fmu_dir):
    scripts, packages = set(), set()
    for name in model_names():
        with zipfile.ZipFile(fmu_dir / f"{name}.fmu") as fmu:
            module = fmu.read("resources/slavemodule.txt").decode()
            script = fmu.read(f"resources/{module}.py").decode()
            package = packed_package_name(name)
            assert f"resources/{package}/fmi.py" in fmu.namelist()
            assert "from robomodels " not in script and "from robomodels." not in script
            assert f"from {package}" in script
            # the shim sits in front of pythonfmu's binary
            assert {f"binaries/linux64/{name}.so", f"binaries/linux64/{name}_pythonfmu.so"} <= set(fmu.namelist())
        scripts.add(module)
        packages.add(package)
    assert len(scripts) == len(packages) == len(model_names())
    assert stale_fmus(fmu_dir) == []


def test_an_fmu_runs_its_packed_code_not_the_hosts(fmu_dir):
    import robomodels.control_laws  # the host has its own copy imported

    fmpy.simulate_fmu(str(fmu_dir / "PDGravity.fmu"), stop_time=0.01)
    package = packed_package_name("PDGravity")
    assert package in sys.modules
    assert sys.modules[f"{package}.control_laws"].__file__ != robomodels.control_laws.__file__
    # and a second FMU still loads after fmpy deleted the first one's extraction folder
    result = fmpy.simulate_fmu(str(fmu_dir / "TrajectoryTracking.fmu"), stop_time=0.01)
    assert len(result) > 1

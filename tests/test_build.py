"""``robofmu build``: what goes into an FMU (its own names, only what it imports, a manifest)
and when an FMU counts as out of date."""
import hashlib
import json
import shutil
import sys
import zipfile

import fmpy
import pytest

from robofmu.build import MANIFEST, model_names, model_sources, packed_package_name, read_manifest, stale_fmus
from robofmu.build.pack import BuildError, manifest, rewrite_imports
from robofmu.build.shim import SHIM_SOURCE
from robofmu.build.sources import ModelSource


def test_every_model_is_built_with_unique_script_and_package_names(fmu_dir):
    scripts, packages = set(), set()
    for source in model_sources():
        name = source.name
        with zipfile.ZipFile(fmu_dir / f"{name}.fmu") as fmu:
            module = fmu.read("resources/slavemodule.txt").decode()
            script = fmu.read(f"resources/{module}.py").decode()
            package = packed_package_name(source)
            assert f"resources/{package}/authoring/robot_fmu.py" in fmu.namelist()
            assert "from robomodels" not in script and "from robofmu." not in script
            assert f"from {package}.robomodels" in script or f"from {package}.authoring" in script
            # the shim sits in front of pythonfmu's binary
            assert {f"binaries/linux64/{name}.so", f"binaries/linux64/{name}_pythonfmu.so"} <= set(fmu.namelist())
        scripts.add(module)
        packages.add(package)
    assert len(scripts) == len(packages) == len(model_names())
    assert stale_fmus(fmu_dir) == []


def test_an_fmu_packs_what_its_source_imports_and_its_manifest_says_so(fmu_dir):
    for source in model_sources():
        with zipfile.ZipFile(fmu_dir / f"{source.name}.fmu") as fmu:
            record = json.loads(fmu.read(f"resources/{MANIFEST}"))
            package = record["package"]
            packed = {n.removeprefix("resources/"): fmu.read(n) for n in fmu.namelist()
                      if n.startswith(f"resources/{package}/")}
            script = fmu.read(f"resources/{record['script']['file']}")
        assert record["model"] == source.name and record["pythonfmu"] == "0.7.0"
        assert record["shim"] == {"source": "fmi_shim.c", "sha256": hashlib.sha256(SHIM_SOURCE.read_bytes()).hexdigest()}
        # the manifest lists every packed file with its hash, and nothing else is packed
        assert record["packed"] == {name: hashlib.sha256(data).hexdigest() for name, data in packed.items()}
        assert record["script"]["sha256"] == hashlib.sha256(script).hexdigest()
        files = {name.split("/", 1)[1] for name in packed}
        if source.name.startswith("VDC"):       # the VDC models never import the Khelfi robot
            assert "robomodels/vdc.py" in files and "robomodels/bn2dof.py" not in files
            assert "authoring/khelfi_fmu.py" not in files
        else:
            assert "robomodels/vdc.py" not in files and "authoring/vdc_fmu.py" not in files
        # a model's module is packed only with the FMUs that import it
        assert ("robomodels/reduced_order.py" in files) == (source.name == "ReducedOrderObserver")


def test_the_digest_follows_what_the_fmu_contains(tmp_path, monkeypatch):
    import robofmu.build.pack as pack

    copy = tmp_path / "bn2dof.py"
    shutil.copy(model_sources()[0].path, copy)
    source = ModelSource("plant", copy)
    digest = manifest(source, SHIM_SOURCE)["digest"]
    assert manifest(source, SHIM_SOURCE)["digest"] == digest            # deterministic
    assert manifest(source, None)["digest"] != digest                   # with or without the shim
    copy.write_text(copy.read_text() + "\n# a comment changes the script\n")
    assert manifest(source, SHIM_SOURCE)["digest"] != digest
    changed = manifest(source, SHIM_SOURCE)["digest"]
    monkeypatch.setattr(pack, "_pythonfmu_version", lambda: "9.9.9")
    assert manifest(source, SHIM_SOURCE)["digest"] != changed


def test_stale_fmus_judges_by_content_not_by_time(fmu_dir, tmp_path):
    copy = tmp_path / "fmus"
    shutil.copytree(fmu_dir, copy, ignore=shutil.ignore_patterns(".*"))
    assert stale_fmus(copy) == []
    (copy / "PDGravity.fmu").touch()                                      # newer or older: no matter
    assert stale_fmus(copy) == []
    # an FMU whose packed contents differ from today's sources is stale; so is a missing one
    fmu = copy / "Reference.fmu"
    with zipfile.ZipFile(fmu) as source, zipfile.ZipFile(tmp_path / "r.fmu", "w") as target:
        for item in source.infolist():
            data = source.read(item)
            if item.filename == f"resources/{MANIFEST}":
                record = json.loads(data)
                record["digest"] = "0" * 64
                data = json.dumps(record).encode()
            target.writestr(item, data)
    shutil.move(tmp_path / "r.fmu", fmu)
    (copy / "BN2DoF.fmu").unlink()
    assert stale_fmus(copy) == ["BN2DoF", "Reference"]


def test_imports_the_packer_cannot_rewrite_are_a_build_error():
    assert rewrite_imports("from robomodels import bn2dof\n", "p", "x.py") == "from p.robomodels import bn2dof\n"
    assert (rewrite_imports("from robofmu.authoring.robot_fmu import RobotFmu\n", "p", "x.py")
            == "from p.authoring.robot_fmu import RobotFmu\n")
    for text in ("import robomodels.bn2dof\n", "from robofmu.cosim import master\n"):
        with pytest.raises(BuildError, match="cannot be packed"):
            rewrite_imports(text, "p", "x.py")


def test_an_fmu_runs_its_packed_code_not_the_hosts(fmu_dir):
    import robomodels.control_laws  # the host has its own copy imported

    fmpy.simulate_fmu(str(fmu_dir / "PDGravity.fmu"), stop_time=0.01)
    package = packed_package_name(next(s for s in model_sources() if s.name == "PDGravity"))
    assert package in sys.modules
    assert sys.modules[f"{package}.robomodels.control_laws"].__file__ != robomodels.control_laws.__file__
    # and a second FMU still loads after fmpy deleted the first one's extraction folder
    result = fmpy.simulate_fmu(str(fmu_dir / "TrajectoryTracking.fmu"), stop_time=0.01)
    assert len(result) > 1


def test_the_guid_is_a_hash_of_the_contents_and_the_same_for_the_same_sources(fmu_dir, tmp_path):
    from robofmu.build import build_fmu
    from robofmu.build.pack import fmu_guid

    source = next(s for s in model_sources() if s.name == "Reference")
    record = read_manifest(fmu_dir / "Reference.fmu")
    assert record["guid"] == fmu_guid(record["digest"]) == fmpy.read_model_description(
        str(fmu_dir / "Reference.fmu")).guid
    rebuilt = build_fmu(source, tmp_path, None)                 # another build (without the shim)
    other = read_manifest(rebuilt)
    assert other["digest"] != record["digest"] and other["guid"] != record["guid"]
    again = build_fmu(source, tmp_path / "again", None)
    assert fmpy.read_model_description(str(again)).guid == other["guid"]   # same contents, same GUID
    guids = {fmpy.read_model_description(str(fmu)).guid for fmu in fmu_dir.glob("*.fmu")}
    assert len(guids) == len(model_names())


def test_a_changed_build_of_a_model_runs_its_own_code_beside_the_original(fmu_dir, tmp_path):
    """Python caches modules by name: with one script name for every build of BN2DoF, a changed
    copy loaded after the original in the same process ran the original's class."""
    from fmpy import simulate_fmu

    from robofmu.build import build_all

    copy = tmp_path / "plant" / "bn2dof.py"
    copy.parent.mkdir()
    original = next(s for s in model_sources() if s.name == "BN2DoF")
    copy.write_text(original.path.read_text().replace('self.parameter("q0", 0.5,', 'self.parameter("q0", 0.25,'))
    changed = ModelSource("plant", copy)
    assert changed.name == "BN2DoF"
    (changed_fmu,) = build_all(tmp_path / "fmus", sources=[changed])
    names = [read_manifest(f)["script"]["file"] for f in (fmu_dir / "BN2DoF.fmu", changed_fmu)]
    assert names[0] != names[1] and all(n.startswith("robofmu_plant_bn2dof_") for n in names)
    first = simulate_fmu(str(fmu_dir / "BN2DoF.fmu"), stop_time=0.01, output=["q[1]"])
    second = simulate_fmu(str(changed_fmu), stop_time=0.01, output=["q[1]"])
    assert first["q[1]"][0] == 0.5 and second["q[1]"][0] == 0.25

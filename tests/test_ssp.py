"""SSP export: schema validity, contents, and fmpy's SSP reader and simulator running the archive."""
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pytest

from robofmu.cli import main
from robofmu.engines.libcosim import simulate_once_per_step
from robofmu.cosim.master import simulate
from robofmu.cosim.scenario import load_scenario, with_overrides
from robofmu.engines.ssp import NS, SSD_NAME, export_ssp, fmpy_parameter_set, simulate_with_fmpy, validate_ssp

SCENARIOS = sorted((Path(__file__).parent.parent / "scenarios").glob("khelfi_*.toml"))


def scenario(name, fmu_dir, **overrides):
    return with_overrides(load_scenario(Path(__file__).parent.parent / "scenarios" / f"{name}.toml", fmu_dir),
                          **overrides)


@pytest.fixture(scope="module")
def roo_ssp(fmu_dir, tmp_path_factory):
    s = scenario("khelfi_p2p_roo", fmu_dir, stop=0.5, ordering="jacobi")
    return s, export_ssp(s, tmp_path_factory.mktemp("ssp") / "p2p_roo.ssp")


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_every_khelfi_export_validates_against_the_ssp_1_0_schemas(path, fmu_dir, tmp_path):
    ssp = export_ssp(load_scenario(path, fmu_dir), tmp_path / f"{path.stem}.ssp")
    assert validate_ssp(ssp) == []
    with zipfile.ZipFile(ssp) as archive:
        names = set(archive.namelist())
    assert {SSD_NAME, "resources/BN2DoF.fmu", "resources/plant.ssv", "resources/observer.ssv"} <= names


def test_the_validator_rejects_a_broken_ssd(roo_ssp, tmp_path):
    _, ssp = roo_ssp
    broken = tmp_path / "broken.ssp"
    with zipfile.ZipFile(ssp) as source, zipfile.ZipFile(broken, "w") as target:
        for item in source.infolist():
            data = source.read(item)
            if item.filename == SSD_NAME:
                data = data.replace(b'kind="input"', b'kind="sideways"', 1)
            target.writestr(item, data)
    problems = validate_ssp(broken)
    assert problems and "sideways" in problems[0]


def test_connections_are_expanded_to_scalar_connectors_and_parameters_are_exact(roo_ssp):
    s, ssp = roo_ssp
    with zipfile.ZipFile(ssp) as archive:
        ssd = ET.fromstring(archive.read(SSD_NAME))
        ssvs = {name: ET.fromstring(archive.read(name)) for name in archive.namelist() if name.endswith(".ssv")}
        fmus = {name: archive.read(name) for name in archive.namelist() if name.endswith(".fmu")}
    q = lambda p, t: f"{{{NS[p]}}}{t}"  # noqa: E731
    connections = {(c.get("startElement"), c.get("startConnector"), c.get("endElement"), c.get("endConnector"))
                   for c in ssd.iter(q("ssd", "Connection"))}
    # 8 vector shorthand lines in the scenario become 16 scalar connections
    assert len(connections) == 16 == len(s.connections)
    assert ("plant", "q[2]", "observer", "q[2]") in connections
    assert ("controller", "tau[1]", "plant", "tau[1]") in connections
    components = {c.get("name"): c for c in ssd.iter(q("ssd", "Component"))}
    assert list(components) == ["reference", "plant", "observer", "controller"]
    for name, component in components.items():
        assert fmus[component.get("source")] == s.instances[name].fmu.path.read_bytes()
        connectors = {c.get("name"): c.get("kind") for c in component.iter(q("ssd", "Connector"))}
        fmu = s.instances[name].fmu
        assert connectors == {n: fmu.variables[n].causality for n in fmu.inputs + fmu.outputs}
    for name, instance in s.instances.items():
        values = {p.get("name"): float(p.find(q("ssv", "Real")).get("value"))
                  for p in ssvs[f"resources/{name}.ssv"].iter(q("ssv", "Parameter"))}
        assert values == instance.real_parameters  # exact: repr round-trips every double
        # one name for every set (the system's): ecos applies one named set, not per-instance variants
        assert ssvs[f"resources/{name}.ssv"].get("name") == ssd.get("name") == "khelfi_p2p_roo"
    assert components["observer"].find(f"{q('ssd', 'ParameterBindings')}/{q('ssd', 'ParameterBinding')}"
                                       ).get("source") == "resources/observer.ssv"
    experiment = ssd.find(q("ssd", "DefaultExperiment"))
    assert (float(experiment.get("startTime")), float(experiment.get("stopTime"))) == (0.0, 0.5)
    step = experiment.find(f".//{q('osp', 'FixedStepAlgorithm')}")
    assert float(step.get("baseStepSize")) == 1e-3


def test_fmpy_reads_the_archive_and_its_parameter_bindings(roo_ssp):
    from fmpy.ssp.ssd import find_components, read_ssd

    s, ssp = roo_ssp
    ssd = read_ssd(str(ssp))  # validates the SSD (and each SSV) against fmpy's schemas
    assert [c.name for c in find_components(ssd.system)] == list(s.instances)
    assert len(ssd.system.connections) == 16
    parameters = {p.name: float(p.value) for p in fmpy_parameter_set(ssp).parameters}
    assert parameters["plant.q0[1]"] == 3.0 and parameters["observer.N[2]"] == -30.0
    assert len(parameters) == sum(len(i.real_parameters) for i in s.instances.values())


def test_fmpy_simulates_the_archive_exactly_as_robofmu_in_fmpys_semantics(roo_ssp):
    """fmpy.ssp's loop: no exchange at initialisation, inputs 0.0 in the first step, Jacobi with one
    exchange per step, row k labelled t_k holding the values at t_k+1. robofmu's master run in that
    semantics (OncePerStepExchange(initial_exchange=False)) gives the same numbers; the scenario's
    parameters therefore reached every FMU through the SSV bindings."""
    s, ssp = roo_ssp
    fmpy_result = simulate_with_fmpy(ssp, stop_time=0.5, step_size=1e-3)
    ours = simulate_once_per_step(s, initial_exchange=False)
    assert len(fmpy_result) == 500 and len(ours) == 501
    np.testing.assert_allclose(fmpy_result["time"], ours["time"][:-1], rtol=0, atol=1e-12)
    columns = [c for c in ours.columns if c != "time"]
    deviation = np.abs(fmpy_result[columns].to_numpy() - ours[columns].to_numpy()[1:])
    assert deviation.max() <= 1e-9
    # the plant starts where the SSV says (q0 = (3, -2)), not at the FMU default 0.5
    assert abs(fmpy_result["plant.q[1]"].iloc[0] - 3.0) < 0.01
    # and that semantics is not robofmu's: without the initial exchange the reduced-order
    # observer's z(0) follows q = 0 instead of q(0) = (3, -2), and once q arrives its
    # velocity estimate is off by tens of rad/s
    native = simulate(s)
    early = np.abs(fmpy_result["observer.dq_hat[1]"].to_numpy()[:5] - native["observer.dq_hat[1]"].to_numpy()[1:6])
    assert early.max() > 10


def test_cli_export_ssp(fmu_dir, tmp_path, capsys):
    out = tmp_path / "traj.ssp"
    code = main(["export-ssp", str(SCENARIOS[0]), "--out", str(out), "--stop", "2", "--fmus", str(fmu_dir),
                 "--set", "plant.q0=[1.0,0.5]"])
    assert code == 0 and "-> " in capsys.readouterr().out
    assert validate_ssp(out) == []
    with zipfile.ZipFile(out) as archive:
        plant = ET.fromstring(archive.read("resources/plant.ssv"))
    values = {p.get("name"): p.find(f"{{{NS['ssv']}}}Real").get("value") for p in plant.iter(f"{{{NS['ssv']}}}Parameter")}
    assert values["q0[1]"] == "1.0" and values["q0[2]"] == "0.5"
    assert main(["export-ssp", str(SCENARIOS[0]), "--out", str(tmp_path / "x.zip"), "--fmus", str(fmu_dir)]) == 2


def test_the_export_declares_the_scenarios_export_step_and_keeps_its_record_grid(fmu_dir):
    from robofmu.engines.ssp import export_scenario, system_structure

    vdc2 = scenario("humaloja_vdc2", fmu_dir)
    assert (vdc2.step, vdc2.record_every, vdc2.export_step, vdc2.ordering) == (2e-3, 5, 1e-4, "gauss-seidel")
    exported = export_scenario(vdc2)
    assert (exported.step, exported.record_every, exported.ordering) == (1e-4, 100, "jacobi")
    assert export_scenario(exported) == exported                       # applying it twice changes nothing
    step = system_structure(exported).find(f".//{{{NS['osp']}}}FixedStepAlgorithm").get("baseStepSize")
    assert float(step) == 1e-4
    # --step is the step of every engine, the export's too; a scenario without [export] keeps its own
    assert export_scenario(with_overrides(vdc2, step=1e-3)).step == 1e-3
    assert export_scenario(scenario("khelfi_p2p_roo", fmu_dir)).step == 1e-3


def test_fmpy_simulates_the_vdc2_export_at_its_declared_step(fmu_dir, tmp_path):
    """fmpy's simulate_ssp cannot set Strings: a String parameter bound at its FMU default is left
    out; a String that is not the default (the observer's integrator here) stays an error."""
    from robofmu.engines.ssp import export_scenario
    from robofmu.errors import RobofmuError

    s = export_scenario(scenario("humaloja_vdc2", fmu_dir, stop=0.1))
    ssp = export_ssp(s, tmp_path / "vdc2.ssp")
    theirs = simulate_with_fmpy(ssp, stop_time=0.1, step_size=s.step)
    ours = simulate_once_per_step(s, initial_exchange=False)
    columns = [c for c in ours.columns if c != "time"]
    rows = theirs.iloc[s.record_every - 1::s.record_every]   # fmpy: every step, row k holds t_k+1
    assert len(rows) == len(ours) - 1
    assert np.abs(rows[columns].to_numpy() - ours[columns].to_numpy()[1:]).max() <= 1e-9
    other = export_ssp(with_overrides(s, settings={"observer.integrator": "euler"}), tmp_path / "x.ssp",
                       check=False)
    with pytest.raises(RobofmuError, match="integrator is a String parameter"):
        fmpy_parameter_set(other)


@pytest.mark.parametrize("links", [8, 16])
def test_the_long_vdc_chains_declare_no_export_step_and_export_at_their_own(links, fmu_dir, tmp_path, capsys):
    """humaloja_vdc8 and vdc16 declare no [export] step. Before issue 16 the once-per-step
    exchange diverged for them at every step measured (through the plant's tau -> tau_a, F*
    feedthrough into the observers); with the controller's stand-ins it survives their own 2 ms,
    so export-ssp exports them there, where they track poorly (their files give the numbers)."""
    path = Path(__file__).parent.parent / "scenarios" / f"humaloja_vdc{links}.toml"
    out = tmp_path / f"vdc{links}.ssp"
    assert main(["export-ssp", str(path), "--out", str(out), "--fmus", str(fmu_dir)]) == 0
    assert out.exists() and "step 0.002 s" in capsys.readouterr().out

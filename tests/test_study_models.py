"""The study asks the models: every FMU says what it is to the study in its model description,
the study builds the model's own study object from the instance's parameters, and a new
observer (this module's :class:`PluginStudy`, named by an FMU built here) appears in a sweep and
its report with its own label, bias theory and sampled-loop prediction, with no study code
touched."""
import shutil
import subprocess
import zipfile
from pathlib import Path
from xml.etree import ElementTree as ET

import numpy as np
import pandas as pd
import pytest
from fmpy.validation import validate_fmu

from robofmu.build import build_fmu
from robofmu.build.sources import ModelSource
from robofmu.cosim.scenario import load_scenario, with_overrides
from robofmu.study.models import describe_observer, study_models, with_role
from robofmu.study.report import write_report
from robofmu.study.sweep import read_metrics, sweep
from robofmu.study.theory import SampledLoop
from robomodels import high_gain
from robomodels.high_gain import HighGainStudy

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"
CHECKER = ROOT.parent / "shared" / "tools" / "fmu-compliance-checker" / "fmuCheck.linux64"
ROLES = {"BN2DoF": ("plant", "robomodels.bn2dof:BN2DoFStudy"),
         "ReducedOrderObserver": ("observer", "robomodels.reduced_order:ReducedOrderStudy"),
         "HighGainObserver": ("observer", "robomodels.high_gain:HighGainStudy"),
         "PDGravity": ("controller", "robomodels.control_laws:PDGravityStudy"),
         "TrajectoryTracking": ("controller", "robomodels.control_laws:TrajectoryTrackingStudy"),
         "Reference": ("reference", "robomodels.control_laws:ReferenceStudy"),
         "VDCRobot2": ("plant", "robomodels.vdc_study:VDCRobotStudy"),
         "VDCObserver2": ("observer", "robomodels.vdc_study:VDCObserverStudy"),
         "VDCController2": ("controller", "robomodels.vdc_study:VDCControllerStudy")}


@pytest.mark.parametrize("name", list(ROLES))
def test_every_fmu_names_its_role_and_study_interface_in_its_model_description(fmu_dir, name):
    path = fmu_dir / f"{name}.fmu"
    with zipfile.ZipFile(path) as fmu:
        root = ET.fromstring(fmu.read("modelDescription.xml"))
    study = root.find("VendorAnnotations/Tool[@name='robofmu']/Study")
    role, interface = ROLES[name]
    assert study.get("role") == role and study.get("interface") == interface
    # FMI 2.0 order: VendorAnnotations right before ModelVariables; still valid for fmpy
    tags = [child.tag for child in root]
    assert tags.index("VendorAnnotations") + 1 == tags.index("ModelVariables")
    assert validate_fmu(str(path)) == []


@pytest.mark.skipif(not CHECKER.is_file(), reason=f"FMU Compliance Checker not found at {CHECKER}")
def test_the_fmu_compliance_checker_accepts_the_annotated_model_description(fmu_dir, tmp_path):
    # with their capabilities (canInterpolateInputs, maxOutputDerivativeOrder, tests/test_holds.py)
    for name in ("ReducedOrderObserver", "Reference", "VDCController2", "BN2DoF", "VDCRobot2"):
        result = subprocess.run([str(CHECKER), "-k", "xml", str(fmu_dir / f"{name}.fmu")], capture_output=True,
                                text=True, cwd=tmp_path, timeout=120)
        output = result.stdout + result.stderr
        assert result.returncode == 0, output
        assert "FMU check summary" in output and "\t0 Error(s)" in output and "[ERROR]" not in output, output


def test_the_study_objects_carry_the_instances_parameters(fmu_dir):
    s = with_overrides(load_scenario(SCENARIOS / "khelfi_p2p_roo.toml", fmu_dir),
                       settings={"observer.N": [-60.0, -45.0], "observer.integrator": "euler"})
    models = study_models(s)
    assert {m.instance: m.role for m in models.values()} == {"reference": "reference", "plant": "plant",
                                                             "observer": "observer", "controller": "controller"}
    observer = with_role(s, "observer", models).study
    assert (observer.label, observer.kind, observer.pole, observer.integrator) == ("roo N=-60", "roo", -60.0, "euler")
    assert list(observer.design_poles()) == [-60.0, -45.0]
    assert with_role(s, "reference", models).study.set_point().tolist() == [0.0, 0.0]
    assert list(with_role(s, "plant", models).study.q0) == [3.0, -2.0]
    vdc = describe_observer(load_scenario(SCENARIOS / "humaloja_vdc2.toml", fmu_dir))
    # the VDC observer's slower joint pole: s^2 + (ell + (1 + m_c)/I_m) s + ell/I_m = 0 (robomodels.vdc_study)
    assert (vdc.label, vdc.kind, vdc.integrator) == ("vdc ell=200 L_B=200", "vdc", "rk4")
    assert vdc.pole == pytest.approx(-110 + np.sqrt(110 ** 2 - 2000), rel=1e-12)


# ------------------------------------------------------------------- a new observer
class PluginStudy(HighGainStudy):
    """A "new" observer's study interface, defined here: the high-gain observer's math under a
    label of its own, and a hold bias scaled by 2 so that the sweep's column shows whose it is."""

    kind = "plugin"

    def __init__(self, *args):
        super().__init__(*args)
        self.label = f"plugin theta={self.pole:g}"

    def bias_coefficients(self, H, hold, integrator=None):
        beta_v, beta_a = super().bias_coefficients(H, hold, integrator)
        return 2 * beta_v, 2 * beta_a


@pytest.fixture(scope="module")
def plugin_scenario(fmu_dir, tmp_path_factory):
    """An observer FMU built from a source outside the shipped folders, naming PluginStudy, in
    the Khelfi p2p scenario."""
    tmp = tmp_path_factory.mktemp("plugin")
    source = (ROOT / "observer" / "high_gain.py").read_text()
    source = source.replace("class HighGainObserver(ObserverFmu):", "class PluginObserver(ObserverFmu):")
    source = source.replace('study = "robomodels.high_gain:HighGainStudy"', f'study = "{__name__}:PluginStudy"')
    (tmp / "plugin_observer.py").write_text(source)
    fmu = build_fmu(ModelSource("observer", tmp / "plugin_observer.py"), tmp, shim_so=None)
    text = (SCENARIOS / "khelfi_p2p_hgo30.toml").read_text().replace('fmu = "HighGainObserver"', f'fmu = "{fmu}"')
    path = tmp / "plugin_p2p.toml"
    path.write_text(text)
    for name in ("Reference", "BN2DoF", "PDGravity"):
        shutil.copy(fmu_dir / f"{name}.fmu", tmp / f"{name}.fmu")
    return path, tmp


def test_a_new_observer_appears_in_a_sweep_and_its_report(plugin_scenario, tmp_path):
    path, fmus = plugin_scenario
    result = sweep([path], steps=[2e-3, 1e-2], orderings=["jacobi", "gauss-seidel"], stop=0.5, out=tmp_path / "s",
                   workers=2, fmu_dir=fmus, log=lambda line: None)
    assert result.failed == 0
    m = read_metrics(tmp_path / "s")
    assert set(m["observer"]) == {"plugin theta=30"} and set(m["kind"]) == {"plugin"}
    for _, row in m.iterrows():
        hold = "start" if row["ordering"] == "jacobi" else "end"
        assert row["theory_bias"] == pytest.approx(2 * high_gain.hold_bias_coefficients(30.0, row["step"], hold)[0])
        assert 0 < row["theory_rho"] < 1 and row["theory_rate"] == pytest.approx(30.0, rel=0.01)
    write_report(tmp_path / "s", tmp_path / "report")
    text = (tmp_path / "report" / "report.md").read_text()
    assert "| plugin theta=30 | rk4 | jacobi |" in text and "| plugin theta=30 | rk4 | gauss-seidel |" in text
    summary = pd.read_csv(tmp_path / "report" / "summary.csv")
    assert set(summary["observer"]) == {"plugin theta=30"}


def test_the_new_observers_sampled_loop_is_the_high_gain_observers(plugin_scenario, fmu_dir):
    path, fmus = plugin_scenario
    plugin = SampledLoop.from_scenario(load_scenario(path, fmus))
    original = SampledLoop.from_scenario(load_scenario(SCENARIOS / "khelfi_p2p_hgo30.toml", fmu_dir))
    assert plugin.kind == "plugin" and original.kind == "hgo"
    for ordering in ("jacobi", "gauss-seidel"):
        assert np.array_equal(plugin.matrix(0.01, ordering), original.matrix(0.01, ordering))

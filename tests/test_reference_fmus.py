"""FMUs nobody here wrote (issue 15): the Modelica Association's Reference-FMUs (FMI 2.0, linux64,
../shared/tools/reference-fmus) through robofmu scenarios, against fmpy's simulate_fmu at the same
step and the reference results (*_out.csv) shipped with them; connected, with Integer and
Boolean connections; Stair's request to stop; start values and their bounds."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from fmpy import read_model_description, simulate_fmu

from robofmu.cosim.master import simulate
from robofmu.cosim.results import read_result
from robofmu.cosim.scenario import load_scenario, parse_scenario
from robofmu.cosim.schedule import AlgebraicLoop
from robofmu.errors import RobofmuError

REFERENCE = Path(__file__).resolve().parent.parent.parent / "shared" / "tools" / "reference-fmus"
pytestmark = pytest.mark.skipif(not REFERENCE.is_dir(), reason=f"the Reference-FMUs are not here ({REFERENCE})")
FMUS = sorted(REFERENCE.glob("*.fmu")) if REFERENCE.is_dir() else []
# communication steps of the reference results (*_out.csv); other FMUs: their default experiment's
STEPS = {"BouncingBall": 0.01, "Dahlquist": 0.1, "VanDerPol": 0.01, "Feedthrough": 0.1, "Stair": 0.2, "Resource": 0.5}


def experiment(fmu: Path) -> tuple[float, float]:
    default = read_model_description(str(fmu)).defaultExperiment
    stop = float(default.stopTime) if default and default.stopTime else 1.0
    step = STEPS.get(fmu.stem) or (float(default.stepSize) if default and default.stepSize else stop / 100)
    return stop, step


def start_values_of_inputs(fmu: Path) -> dict:
    """Every input at its start value, as fmpy leaves them (given explicitly: an input nothing
    feeds is the scenario's choice, not an accident)."""
    from robofmu.cosim.fmi_types import start_value
    from robofmu.cosim.scenario import Variable

    variables = [Variable.of(v) for v in read_model_description(str(fmu)).modelVariables]
    return {v.name: start_value(v) for v in variables if v.causality == "input"}


def alone(fmu: Path, record: list[str], parameters=None) -> object:
    stop, step = experiment(fmu)
    parameters = {**start_values_of_inputs(fmu), **(parameters or {})}
    return parse_scenario({"fmus": {"m": {"fmu": str(fmu), "parameters": parameters}},
                           "experiment": {"stop": stop, "step": step},
                           "record": {"variables": [f"m.{name}" for name in record]}}, None)


@pytest.mark.parametrize("fmu", FMUS, ids=lambda p: p.stem)
def test_every_reference_fmu_equals_fmpy_and_its_reference_result(fmu):
    """Every variable fmpy records (outputs; with fmpy's dtypes), equal to the last bit in both
    loops; then the reference CSV at its points, every column both have (texts too)."""
    stop, step = experiment(fmu)
    fmpy = simulate_fmu(str(fmu), stop_time=stop, step_size=step, output_interval=step, fmi_type="CoSimulation")
    names = [n for n in fmpy.dtype.names if n != "time"]
    outputs = [v.name for v in read_model_description(str(fmu)).modelVariables if v.causality == "output"]
    for loop in ("c", "python"):
        ours = simulate(alone(fmu, outputs), loop=loop)
        assert len(ours) == len(fmpy) and ours["time"].to_numpy().tobytes() == fmpy["time"].tobytes()
        for name in names:
            assert ours[f"m.{name}"].dtype == fmpy[name].dtype, name
            assert ours[f"m.{name}"].to_numpy().tobytes() == fmpy[name].tobytes(), name
    reference_csv = REFERENCE / f"{fmu.stem}_out.csv"
    if reference_csv.is_file():
        reference = pd.read_csv(reference_csv)
        at = np.searchsorted(ours["time"].to_numpy(), reference["time"].to_numpy() - 1e-9)
        assert np.allclose(ours["time"].to_numpy()[at], reference["time"], rtol=0, atol=1e-12)
        common = [c for c in reference.columns if c != "time" and f"m.{c}" in ours.columns]
        assert common, f"{reference_csv.name} has none of {fmu.stem}'s outputs"
        for name in common:
            assert ours[f"m.{name}"].to_numpy()[at].tolist() == reference[name].tolist(), name


def test_bouncing_balls_locals_and_time_are_recorded_at_every_point():
    fmu = REFERENCE / "BouncingBall.fmu"
    ours = simulate(alone(fmu, ["h", "der(h)", "der(v)", "time"]))
    fmpy = simulate_fmu(str(fmu), stop_time=3.0, step_size=0.01, output_interval=0.01, output=["der(h)", "der(v)"])
    assert ours["m.der(h)"].to_numpy().tobytes() == fmpy["der(h)"].tobytes()
    assert ours["m.der(v)"].to_numpy().tobytes() == fmpy["der(v)"].tobytes()
    assert len(set(ours["m.der(h)"])) > 100 and ours["m.der(v)"].iloc[-1] == 0.0      # it comes to rest
    assert ours["m.time"].to_numpy().tobytes() == ours["time"].to_numpy().tobytes()


def test_start_values_of_states_and_their_bounds():
    """h has initial="exact": settable like a parameter (fmpy --start-values h 2 does the same);
    e has min 0.5, max 1."""
    fmu = REFERENCE / "BouncingBall.fmu"
    ours = simulate(alone(fmu, ["h", "v"], parameters={"h": 2, "e": 0.9}))
    fmpy = simulate_fmu(str(fmu), stop_time=3.0, step_size=0.01, output_interval=0.01, start_values={"h": 2, "e": 0.9})
    assert ours["m.h"].to_numpy().tobytes() == fmpy["h"].tobytes() and ours["m.h"][0] == 2.0
    with pytest.raises(RobofmuError, match=r"fmus.m.parameters.e = 0.2: outside the range of BouncingBall.e "
                                           r"\(0.5 to 1\)"):
        alone(fmu, ["h"], parameters={"e": 0.2})
    with pytest.raises(RobofmuError, match=r"'der\(h\)' is a local \(initial=\"calculated\"\) of BouncingBall, "
                                           "which cannot be set"):
        alone(fmu, ["h"], parameters={"der(h)": 0.0})


def test_stair_asks_to_stop_at_9_s_and_the_run_ends_cleanly_there(tmp_path):
    scenario = tmp_path / "stair.toml"
    scenario.write_text(f'[fmus.stair]\nfmu = "{REFERENCE / "Stair.fmu"}"\n[experiment]\nstop = 10.0\nstep = 0.2\n')
    out = tmp_path / "stair.csv"
    result = subprocess.run([sys.executable, "-m", "robofmu.cli", "run", str(scenario), "--out", str(out)],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stderr.strip() == ("robofmu: note: stair asked to stop at t = 9 s (fmi2Discard with fmi2Terminated); "
                                     "the run ends there")
    frame = read_result(out)
    assert frame["time"].iloc[-1] == 9.0 and frame["stair.counter"].iloc[-1] == 10 and len(frame) == 46
    assert not (tmp_path / "stair.FAILED.csv").exists()
    reference = pd.read_csv(REFERENCE / "Stair_out.csv")
    assert frame["stair.counter"].tolist() == reference["counter"].tolist()


def feedthrough_chain(ordering: str, extra=()):
    ft = str(REFERENCE / "Feedthrough.fmu")
    return parse_scenario({
        "fmus": {"vdp": {"fmu": str(REFERENCE / "VanDerPol.fmu")},
                 "ft1": {"fmu": ft, "parameters": {"Int32_input": 7, "Boolean_input": True, "String_input": "typed",
                                                   "Enumeration_input": "Option 2", "Float64_discrete_input": 0.0}},
                 "ft2": {"fmu": ft, "parameters": {"Float64_discrete_input": 0.0}}},
        "connections": ["vdp.x0 -> ft1.Float64_continuous_input",
                        "ft1.Float64_continuous_output -> ft2.Float64_continuous_input",
                        "ft1.Int32_output -> ft2.Int32_input", "ft1.Boolean_output -> ft2.Boolean_input",
                        "ft1.String_output -> ft2.String_input", "ft1.Enumeration_output -> ft2.Enumeration_input",
                        *extra],
        "experiment": {"stop": 2.0, "step": 0.01, "ordering": ordering},
        "record": {"variables": ["vdp.x0", "ft2.Float64_continuous_output", "ft2.Int32_output", "ft2.Boolean_output",
                                 "ft2.String_output", "ft2.Enumeration_output"]}}, None)


@pytest.mark.parametrize("ordering", ["jacobi", "gauss-seidel"])
def test_a_vanderpol_feedthrough_feedthrough_chain_has_no_delay_with_integer_and_boolean_connections(ordering):
    frames = [simulate(feedthrough_chain(ordering), loop=loop) for loop in ("c", "python")]
    for frame in frames:
        assert frame["ft2.Float64_continuous_output"].to_numpy().tobytes() == frame["vdp.x0"].to_numpy().tobytes()
        assert set(frame["ft2.Int32_output"]) == {7} and frame["ft2.Int32_output"].dtype == np.int32
        assert set(frame["ft2.Boolean_output"]) == {True} and frame["ft2.Boolean_output"].dtype == bool
        assert set(frame["ft2.String_output"]) == {"typed"} and set(frame["ft2.Enumeration_output"]) == {2}
    assert all(frames[0][c].tolist() == frames[1][c].tolist() for c in frames[0].columns)
    vdp = simulate_fmu(str(REFERENCE / "VanDerPol.fmu"), stop_time=2.0, step_size=0.01, output_interval=0.01)
    assert frames[0]["vdp.x0"].to_numpy().tobytes() == vdp["x0"].tobytes()


def test_an_algebraic_loop_through_two_feedthroughs_is_refused_naming_its_cycle():
    ft = REFERENCE / "Feedthrough.fmu"
    others = {n: v for n, v in start_values_of_inputs(ft).items() if n != "Float64_continuous_input"}
    with pytest.raises(AlgebraicLoop, match="algebraic loop through direct feedthrough: ft1.Float64_continuous_output "
                                            "-> ft2.Float64_continuous_input -> ft2.Float64_continuous_output -> "
                                            "ft1.Float64_continuous_input -> ft1.Float64_continuous_output"):
        simulate(parse_scenario({"fmus": {"ft1": {"fmu": str(ft), "parameters": others},
                                          "ft2": {"fmu": str(ft), "parameters": others}},
                                 "connections": ["ft1.Float64_continuous_output -> ft2.Float64_continuous_input",
                                                 "ft2.Float64_continuous_output -> ft1.Float64_continuous_input"],
                                 "experiment": {"stop": 0.1, "step": 0.1}}, None))


def test_the_readmes_example_couples_vanderpol_with_robofmus_robot_and_observer(fmu_dir):
    """docs/examples/bring_your_own_fmu.toml: VanDerPol (by name, from --fmus) drives the robot; the
    observer's velocity error falls from 1 rad/s to the hold bias of H = 1 ms within 0.3 s."""
    example = Path(__file__).resolve().parent.parent / "docs" / "examples" / "bring_your_own_fmu.toml"
    folder = fmu_dir.parent / "byo_fmus"
    folder.mkdir(exist_ok=True)
    for fmu in [REFERENCE / "VanDerPol.fmu", fmu_dir / "BN2DoF.fmu", fmu_dir / "ReducedOrderObserver.fmu"]:
        (folder / fmu.name).write_bytes(fmu.read_bytes())
    frame = simulate(load_scenario(example, folder))
    vdp = simulate_fmu(str(REFERENCE / "VanDerPol.fmu"), stop_time=5.0, step_size=1e-3, output_interval=1e-3,
                       start_values={"mu": 0.5})
    assert frame["excitation.x0"].to_numpy().tobytes() == vdp["x0"].tobytes()
    for joint in (1, 2):
        error = (frame[f"observer.dq_hat[{joint}]"] - frame[f"plant.dq[{joint}]"]).abs()
        assert error.iloc[0] == 1.0 and error[frame["time"] > 0.3].max() < 0.05


def test_info_describes_every_type_of_a_foreign_fmu(capsys):
    """`robofmu info` on Feedthrough: each input's start value as a scenario writes it."""
    from robofmu.cli import main

    assert main(["info", str(REFERENCE / "Feedthrough.fmu")]) == 0
    rows = {line.split()[0]: line.split()[1:3] for line in capsys.readouterr().out.splitlines()
            if line.startswith("  ") and len(line.split()) >= 3}
    assert rows["Int32_input"] == ["integer", "0"] and rows["Boolean_input"] == ["boolean", "false"]
    assert rows["Enumeration_input"] == ["enumeration", "1"] and rows["Float64_discrete_input"] == ["1", "0"]

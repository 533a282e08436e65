"""fmpy's command line on every built FMU: info, validate, simulate (defaults, --output-interval,
--start-values), and a cross-check of `fmpy simulate` against robofmu's master and `robofmu compare`."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description

from robofmu.cli import main
from robofmu.cosim.compare import compare, load_result
from robofmu.cosim.master import simulate
from robofmu.cosim.results import write_result
from robofmu.cosim.scenario import load_scenario


def fmpy(*args, cwd=None) -> subprocess.CompletedProcess:
    """The `fmpy` console script is fmpy.cli:main; run it with this interpreter."""
    result = subprocess.run([sys.executable, "-m", "fmpy.cli", *map(str, args)], capture_output=True,
                            text=True, cwd=cwd, timeout=120)
    assert result.returncode == 0, f"fmpy {' '.join(map(str, args))}:\n{result.stdout}\n{result.stderr}"
    return result


def fmus(fmu_dir) -> list[Path]:
    found = sorted(Path(fmu_dir).glob("*.fmu"))
    assert len(found) >= 7
    return found


def outputs_of(fmu: Path) -> list[str]:
    return [v.name for v in read_model_description(str(fmu)).modelVariables if v.causality == "output"]


def test_fmpy_info_and_validate_on_every_fmu(fmu_dir):
    for fmu in fmus(fmu_dir):
        info = fmpy("info", fmu).stdout
        assert f"Model Name         {fmu.stem}" in info and "Co-Simulation" in info
        assert all(name in info for name in outputs_of(fmu)), fmu.stem
        validate = fmpy("validate", fmu).stdout
        assert "No problems found" in validate, f"{fmu.stem}: {validate}"


def test_fmpy_simulate_every_fmu_with_defaults_output_interval_and_start_values(fmu_dir, tmp_path):
    for fmu in fmus(fmu_dir):
        md = read_model_description(str(fmu))
        experiment = md.defaultExperiment
        outputs = outputs_of(fmu)

        default = tmp_path / f"{fmu.stem}.csv"
        fmpy("simulate", fmu, "--output-file", default)
        result = load_result(default)
        assert list(result.columns) == ["time", *outputs]
        start, stop, step = (float(experiment.startTime), float(experiment.stopTime),
                             float(experiment.stepSize))
        # fmpy's default communication step: the FMU's stepSize, doubled until <= 1000 steps
        interval = step
        while (stop - start) / interval > 1000:
            interval *= 2
        assert len(result) == round((stop - start) / interval) + 1, fmu.stem
        np.testing.assert_allclose(np.diff(result["time"]), interval, rtol=0, atol=1e-9)
        assert result["time"].iloc[0] == start and result["time"].iloc[-1] == pytest.approx(stop)
        assert np.isfinite(result[outputs].to_numpy()).all(), fmu.stem

        coarse = tmp_path / f"{fmu.stem}_coarse.csv"
        fmpy("simulate", fmu, "--output-interval", 0.01, "--output-file", coarse)
        times = load_result(coarse)["time"].to_numpy()
        np.testing.assert_allclose(np.diff(times), 0.01, rtol=0, atol=1e-9)

        # --start-values with a real parameter set to a non-default value: the run takes it
        parameter = next(v for v in md.modelVariables if v.causality == "parameter" and v.type == "Real")
        value = float(parameter.start) * 1.1 if float(parameter.start) else 0.1
        started = tmp_path / f"{fmu.stem}_start.csv"
        fmpy("simulate", fmu, "--start-values", parameter.name, repr(value), "--stop-time", 0.1,
             "--output-file", started)
        assert len(load_result(started)) >= 2


def test_start_values_reach_the_outputs(fmu_dir, tmp_path):
    plant = tmp_path / "plant.csv"
    fmpy("simulate", Path(fmu_dir) / "BN2DoF.fmu", "--start-values", "q0[1]", "1.5", "dq0[2]", "0.25",
         "--stop-time", 0.5, "--output-interval", 0.01, "--output-file", plant)
    result = load_result(plant)
    assert result["q[1]"].iloc[0] == 1.5 and result["dq[2]"].iloc[0] == 0.25
    assert result["q[2]"].iloc[0] == 0.5  # the FMU's default q0[2]

    reference = tmp_path / "reference.csv"
    fmpy("simulate", Path(fmu_dir) / "Reference.fmu", "--start-values", "a[1]", "2.0", "b[1]", "0.5",
         "--stop-time", 1.0, "--output-interval", 0.01, "--output-file", reference)
    result = load_result(reference)
    t = result["time"].to_numpy()
    np.testing.assert_allclose(result["q_ref[1]"], 2.0 - 0.5 * np.cos(np.pi / 4 * t), rtol=0, atol=1e-12)


def test_fmpy_simulate_agrees_with_robofmu_and_robofmu_compare_maps_the_names(fmu_dir, tmp_path, capsys):
    """The plant alone (tau = 0) in fmpy and in robofmu's master: same numbers, bare names mapped."""
    scenario_file = tmp_path / "plant_alone.toml"
    scenario_file.write_text(f'''
[experiment]
stop = 5.0
step = 0.008   # fmpy's default communication step for this FMU (stepSize 1e-3, doubled to <= 1000 steps)
ordering = "jacobi"
[fmus.plant]
fmu = "{(Path(fmu_dir) / 'BN2DoF.fmu').as_posix()}"
parameters = {{ q0 = [1.5, 0.5], tau = [0.0, 0.0] }}   # no torque: the input is set, not left open
''')
    ours = simulate(load_scenario(scenario_file, fmu_dir))
    write_result(ours, tmp_path / "robofmu.csv")
    fmpy("simulate", Path(fmu_dir) / "BN2DoF.fmu", "--start-values", "q0[1]", "1.5",
         "--output-file", tmp_path / "fmpy.csv")
    theirs = load_result(tmp_path / "fmpy.csv")
    comparison = compare(theirs, ours, atol=1e-12, rtol=0)
    assert list(comparison.table.index) == ["plant.q[1]", "plant.q[2]", "plant.dq[1]", "plant.dq[2]"]
    assert comparison.within and comparison.table["max_abs"].max() <= 1e-12
    assert abs(ours["plant.q[1]"].iloc[-1] - 1.5) > 0.1  # it really moved (gravity, no torque)

    assert main(["compare", str(tmp_path / "fmpy.csv"), str(tmp_path / "robofmu.csv"), "--atol", "1e-12"]) == 0
    assert "within tolerance" in capsys.readouterr().out

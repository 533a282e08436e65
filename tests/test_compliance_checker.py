"""The Modelica Association's FMU Compliance Checker, a C host, on every built FMU: the XML
check and a 1 s co-simulation, with no LD_PRELOAD (the shim loads the Python), exit status 0
and no abort at exit, and outputs equal to fmpy's ``simulate_fmu`` of the same FMU."""
import os
import subprocess
from pathlib import Path

import fmpy
import numpy as np
import pandas as pd
import pytest

CHECKER = Path(__file__).resolve().parent.parent.parent / "shared" / "tools" / "fmu-compliance-checker" / "fmuCheck.linux64"
STOP, STEP = 1.0, 1e-3

pytestmark = pytest.mark.skipif(not CHECKER.is_file(), reason=f"the FMU Compliance Checker is not at {CHECKER}")


def checker(*args, cwd) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "PYTHONPATH", "PYTHONHOME")}
    return subprocess.run([str(CHECKER), *map(str, args)], capture_output=True, text=True, timeout=120,
                          cwd=cwd, env=env)


def verdict(run: subprocess.CompletedProcess) -> str:
    text = run.stdout + run.stderr
    assert run.returncode == 0, f"exit status {run.returncode}:\n{text[-3000:]}"
    for fault in ("corrupted", "double free", "Segmentation", "Aborted", "free():"):
        assert fault not in text, text[-3000:]
    assert "0 Warning(s)" in text and "0 Error(s)" in text, text[-3000:]
    return text


def test_every_fmu_passes_the_xml_check_and_a_1s_co_simulation_equal_to_fmpy(fmu_dir, tmp_path):
    fmus = sorted(Path(fmu_dir).glob("*.fmu"))
    assert len(fmus) >= 13
    for fmu in fmus:
        verdict(checker("-k", "xml", fmu, cwd=tmp_path))
        out = tmp_path / f"{fmu.stem}.csv"
        verdict(checker("-k", "cs", "-l", "3", "-s", STOP, "-h", STEP, "-n", 0, "-o", out,
                        "-t", tmp_path, fmu, cwd=tmp_path))
        theirs = pd.read_csv(out)
        outputs = [v.name for v in fmpy.read_model_description(str(fmu)).modelVariables if v.causality == "output"]
        assert list(theirs.columns) == ["time", *outputs], fmu.stem
        ours = fmpy.simulate_fmu(str(fmu), stop_time=STOP, output_interval=STEP, output=outputs)
        assert len(theirs) == len(ours) == round(STOP / STEP) + 1, fmu.stem
        np.testing.assert_allclose(theirs["time"], ours["time"], rtol=0, atol=1e-12)
        # The checker writes 17 significant digits; the two hosts' time arithmetic (the checker
        # adds h, fmpy multiplies) moves the last bits (measured: at most 3.1e-14 of
        # 1 + max |signal|, in VDCRobot4's tau_a, a difference of large terms).
        for name in outputs:
            scale = 1.0 + np.abs(ours[name]).max()
            deviation = np.abs(theirs[name].to_numpy() - ours[name]).max() / scale
            assert deviation <= 1e-12, f"{fmu.stem}.{name}: {deviation:.3g} of its size"

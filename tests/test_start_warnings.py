"""The models' warnings about a run's initial point (issue 16: Theorem 6.3's region (41)).

``robofmu run`` and ``robofmu sweep`` (once per scenario, not per run) print one line on
stderr when a VDC scenario starts outside the region (41), with ||x(0)||, the radius and the
ratio, and keep the exit status; a Khelfi scenario and a VDC run started inside the region
print nothing. The study computes x(0) from the models' own resolution of the first point;
it must be the co-simulation's first point.
"""
import pytest

from robofmu import api
from robofmu.cli import main
from robofmu.study.figures_vdc import region_of

VDC2 = ("humaloja_vdc2 starts outside Theorem 6.3's guaranteed region (41): ||x(0)|| = 56.6 > 0.0933 (606x); "
        "convergence is not guaranteed by the theorem")
INSIDE = "plant.q0=[-0.2,-0.2]"          # q(0) = q_hat(0) = q_d(0), at rest: x(0) = 0


def warnings_of(err: str, command: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith(f"robofmu {command}: warning")]


def test_run_outside_the_region_warns_with_the_numbers(fmu_dir, tmp_path, capsys):
    args = ["run", "humaloja_vdc2", "--stop", "0.004", "--fmus", str(fmu_dir), "--out", str(tmp_path / "r.csv")]
    assert main(args) == 0
    assert warnings_of(capsys.readouterr().err, "run") == [f"robofmu run: warning: {VDC2}"]
    # inside the region (the plant started where the reference and the observer start): nothing
    assert main(args + ["--set", INSIDE]) == 0
    assert "region (41)" not in capsys.readouterr().err


def test_a_khelfi_run_gets_no_start_warning(fmu_dir, tmp_path, capsys):
    assert main(["run", "khelfi_p2p_roo", "--stop", "0.004", "--fmus", str(fmu_dir),
                 "--out", str(tmp_path / "k.csv")]) == 0
    assert "warning" not in capsys.readouterr().err


@pytest.mark.parametrize("name, settings, expected", [
    ("humaloja_vdc2", {}, 40.0 * 2 ** 0.5),               # s_i(0) = ell (q_hat - q)(0) = 200 * 0.2 per joint
    ("humaloja_vdc2_authors", {}, 4.0 * 2 ** 0.5),        # q_hat(0) = q(0) = 0: the link observers' errors only
    ("humaloja_vdc4", {}, 80.0),
    ("humaloja_vdc2", {"plant.q0": [-0.2, -0.2]}, 0.0),
])
def test_the_models_first_point_is_the_cosimulations(fmu_dir, name, settings, expected):
    """||x(0)|| the warning gives (the models' resolution of the first point) is the one of the
    co-simulation's first recorded row (figures_vdc.region_of), and the scenario's known value."""
    scenario = api.load_scenario(name, fmu_dir, settings=settings)
    frame = api.run(scenario, stop=0.004, every=1)
    x0, radius = region_of(frame, scenario)
    assert x0 == pytest.approx(expected, abs=1e-9)
    said = api.start_warnings(scenario)
    if expected < radius:
        assert said == []
    else:
        [line] = said
        assert line.startswith(f"{name} starts outside") and f"||x(0)|| = {x0:.3g} > {radius:.3g}" in line


def test_sweep_warns_once_per_scenario(fmu_dir, tmp_path, capsys):
    args = ["sweep", "humaloja_vdc2", "khelfi_p2p_roo", "--steps", "2e-3,1e-3", "--stop", "0.004", "--workers", "1",
            "--fmus", str(fmu_dir), "--out", str(tmp_path / "sweep")]
    assert main(args) == 0
    assert warnings_of(capsys.readouterr().err, "sweep") == [f"robofmu sweep: warning: {VDC2}"]
    # a varied initial state: the warning names the configurations it holds for
    varied = args[:2] + args[3:-1] + [str(tmp_path / "varied"), "--vary", f"plant.q0=[0,0],{INSIDE.split('=')[1]}"]
    assert main(varied) == 0
    assert warnings_of(capsys.readouterr().err, "sweep") == [
        f"robofmu sweep: warning: {VDC2.replace('humaloja_vdc2', 'humaloja_vdc2 (plant.q0=[0, 0])')}"]

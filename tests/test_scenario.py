"""Bad scenarios get one clear line naming the file and the field (issue 3)."""
import textwrap
from pathlib import Path

import pytest

from robofmu.errors import RobofmuError
from robofmu.cosim.scenario import load_scenario, parse_setting, with_overrides

GOOD = """
connections = ["plant.q -> observer.q", "controller.tau -> plant.tau", "controller.tau -> observer.tau",
               "plant.q -> controller.q", "observer.dq_hat -> controller.dq_hat"]
[experiment]
stop = 0.01
step = 1e-3
[fmus.plant]
fmu = "BN2DoF"
parameters = { q0 = [3.0, -2.0] }
[fmus.observer]
fmu = "ReducedOrderObserver"
[fmus.controller]
parameters = { q_ref = [0.0, 0.0], dq_ref = [0.0, 0.0], ddq_ref = [0.0, 0.0] }   # a constant set-point
fmu = "PDGravity"
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "s.toml"
    path.write_text(textwrap.dedent(text))
    return path


def error_of(tmp_path, fmu_dir, text: str) -> str:
    with pytest.raises(RobofmuError) as info:
        load_scenario(write(tmp_path, text), fmu_dir)
    message = str(info.value)
    assert "\n" not in message
    return message


def test_good_scenario_loads(tmp_path, fmu_dir):
    s = load_scenario(write(tmp_path, GOOD), fmu_dir)
    assert s.n_steps == 10
    assert s.instances["plant"].real_parameters == {"q0[1]": 3.0, "q0[2]": -2.0}
    assert len(s.connections) == 10  # vector shorthand expanded
    assert ("plant", "dq[2]") in s.record  # default: every output


def test_missing_file(tmp_path, fmu_dir):
    with pytest.raises(RobofmuError, match="nope.toml: scenario file not found"):
        load_scenario(tmp_path / "nope.toml", fmu_dir)


def test_not_toml(tmp_path, fmu_dir):
    assert "not valid TOML" in error_of(tmp_path, fmu_dir, "connections = [")


@pytest.mark.parametrize("change, expected", [
    (('fmu = "PDGravity"', 'fmu = "PDGravityX"'), "fmus.controller.fmu: unknown FMU 'PDGravityX'"),
    (('"plant.q -> observer.q"', '"robot.q -> observer.q"'), "unknown instance 'robot'"),
    (('"plant.q -> observer.q"', '"plant.qq -> observer.q"'), "unknown variable 'qq' of plant"),
    (('"plant.q -> observer.q"', '"plant.q -> observer.q", "plant.dq -> observer.q"'),
     "input observer.q[1] is connected twice"),
    (('"plant.q -> observer.q"', '"plant.q -> observer.q_hat"'), "output-to-output"),
    (('"plant.q -> observer.q"', '"observer.q -> plant.tau"'), "observer.q[1] is an input, not an output"),
    (('"plant.q -> observer.q"', '"plant.q => observer.q"'), "connections[1]: expected"),
    (("q0 = [3.0, -2.0]", 'q0 = ["a", "b"]'), "fmus.plant.parameters.q0: expected a finite number"),
    (("q0 = [3.0, -2.0]", "q0 = [3.0, -2.0, 1.0]"), "parameters.q0: expected 2 values"),
    (("q0 = [3.0, -2.0]", "qzero = 1.0"), "BN2DoF has no variable 'qzero'"),
    (("q0 = [3.0, -2.0]", "q = 1.0"), "'q[1]' is an output (initial=\"calculated\") of BN2DoF, which cannot be set"),
    (("step = 1e-3", "step = 0.0"), "experiment.step = 0.0: must be a positive"),
    (("step = 1e-3", "step = -1e-3"), "experiment.step = -0.001: must be a positive"),
    (("stop = 0.01", "stop = 0.0105"), "is not a whole multiple of the step"),
    (("stop = 0.01", 'stop = "ten"'), "experiment.stop: expected a finite number of seconds"),
    (("step = 1e-3", 'step = 1e-3\nordering = "random"'), "experiment.ordering = 'random'"),
    (("[fmus.plant]", "[fmus.plant]\nfnu = 1"), "fmus.plant: unknown field 'fnu'"),
    (('fmu = "PDGravity"', 'fmu = "PDGravity"\n[export]\nstep = 3e-3'), "export.step: experiment.stop - start"),
    (('fmu = "PDGravity"', 'fmu = "PDGravity"\n[export]\nstep = "fine"'), "export.step: expected a finite number of seconds"),
    (('fmu = "PDGravity"', 'fmu = "PDGravity"\n[export]\nstride = 2'), "export.stride: unknown field"),
])
def test_bad_scenario_one_line(tmp_path, fmu_dir, change, expected):
    old, new = change
    assert old in GOOD
    message = error_of(tmp_path, fmu_dir, GOOD.replace(old, new, 1))
    assert expected in message
    assert message.startswith(str(tmp_path / "s.toml"))


def test_overrides_and_settings(tmp_path, fmu_dir):
    s = load_scenario(write(tmp_path, GOOD), fmu_dir)
    key, value = parse_setting("observer.N=[-60,-60]")
    t = with_overrides(s, step=5e-4, ordering="jacobi", settings={key: value})
    assert (t.step, t.ordering, t.n_steps) == (5e-4, "jacobi", 20)
    assert t.instances["observer"].real_parameters == {"N[1]": -60.0, "N[2]": -60.0}
    assert s.instances["observer"].real_parameters == {}  # the original is untouched
    assert parse_setting("observer.integrator=euler") == ("observer.integrator", "euler")
    with pytest.raises(RobofmuError, match="--set robot.N: unknown instance 'robot'"):
        with_overrides(s, settings={"robot.N": 1.0})
    with pytest.raises(RobofmuError, match="not a whole multiple"):
        with_overrides(s, step=3e-3)

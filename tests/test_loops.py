"""The two executors of a call plan: the C loop's structs against their ctypes mirror, and
both loops giving the same results to the last bit on every shipped scenario, in every
coupling algorithm (1 s each)."""
from pathlib import Path

import pytest

from robofmu.cosim import loops
from robofmu.cosim.coupling import GaussSeidel, Jacobi, OncePerStep
from robofmu.cosim.loops import c_loop
from robofmu.cosim.master import RunFailed, simulate
from robofmu.cosim.plan import Action, Kind
from robofmu.cosim.scenario import load_scenario, parse_scenario, with_overrides
from robofmu.study.bench import build_trivial

SCENARIOS = sorted((Path(__file__).resolve().parent.parent / "scenarios").glob("*.toml"))
VDC2 = next(p for p in SCENARIOS if p.stem == "humaloja_vdc2")
ALGORITHMS = {"jacobi": Jacobi(), "gauss-seidel": GaussSeidel(), "once-per-step": OncePerStep(),
              "once-per-step-fmpy": OncePerStep(initial_exchange=False)}


def test_the_c_structs_match_their_ctypes_mirror():
    """sizeof and every offsetof of Action, Actions and Loop, as loop.c compiles them."""
    assert c_loop.c_layout() == c_loop.expected_layout()


def outcome(scenario, coupling, loop):
    """(frame, failure message) of a run; a failed run's partial frame."""
    try:
        return simulate(scenario, coupling=coupling, loop=loop), None
    except RunFailed as failure:
        return failure.partial, str(failure)


@pytest.mark.parametrize("algorithm", list(ALGORITHMS))
@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_both_loops_give_the_same_bits(fmu_dir, path, algorithm):
    scenario = with_overrides(load_scenario(path, fmu_dir), stop=1.0)
    (c_frame, c_failure), (py_frame, py_failure) = (outcome(scenario, ALGORITHMS[algorithm], loop)
                                                    for loop in ("c", "python"))
    assert c_failure == py_failure
    assert list(c_frame.columns) == list(py_frame.columns)
    assert c_frame.to_numpy().tobytes() == py_frame.to_numpy().tobytes()
    if algorithm in ("jacobi", "gauss-seidel"):
        assert c_failure is None and len(c_frame) == scenario.n_steps // scenario.record_every + 1


def test_skipping_fresh_gets_changes_no_bit(fmu_dir):
    """The gauss-seidel feedthrough pass skips gets of outputs that cannot have changed; the
    FMUs see the same values either way."""
    scenario = with_overrides(load_scenario(VDC2, fmu_dir), stop=1.0)
    with_skip = simulate(scenario, coupling=GaussSeidel(skip_fresh_gets=True))
    without = simulate(scenario, coupling=GaussSeidel(skip_fresh_gets=False))
    assert with_skip.to_numpy().tobytes() == without.to_numpy().tobytes()


@pytest.mark.parametrize("algorithm", ["jacobi", "gauss-seidel"])
def test_outputs_only_recorded_are_got_at_recorded_points_with_the_same_bits(fmu_dir, algorithm):
    """humaloja_vdc2 records every 5th point: the outputs no FMU reads (plant.dq, plant.V_*,
    controller.dq_r, controller.V_r_*) are got at those points only, in the plan's record phase,
    and equal to the last bit what a run recording every point (which gets them in the
    exchange) has there, in both loops."""
    scenario = with_overrides(load_scenario(VDC2, fmu_dir), stop=0.5)
    every_point = with_overrides(scenario, every=1)
    coupling = ALGORITHMS[algorithm]
    recorded_apart = {scenario.instances[list(scenario.instances)[a.instance]].fmu.path.stem
                      for a in coupling.plan(scenario).record}
    assert scenario.record_every == 5 and recorded_apart == {"VDCRobot2", "VDCController2"}
    assert coupling.plan(every_point).record == ()
    for loop in ("c", "python"):
        sparse = simulate(scenario, coupling=coupling, loop=loop)
        dense = simulate(every_point, coupling=coupling, loop=loop)
        assert len(sparse) == 51 and len(dense) == 251
        assert sparse.to_numpy().tobytes() == dense.iloc[::5].to_numpy().tobytes()


@pytest.fixture(scope="module")
def ring(tmp_path_factory):
    fmu = build_trivial(tmp_path_factory.mktemp("ring"))
    return parse_scenario({"connections": ["a.y -> b.u", "b.y -> a.u"],
                           "experiment": {"stop": 0.3, "step": 0.1, "ordering": "jacobi"},
                           "fmus": {"a": {"fmu": str(fmu)}, "b": {"fmu": str(fmu)}}}, None)


class WithAction:
    """A coupling algorithm whose steps end with one more action."""

    def __init__(self, action):
        self.action = action

    def plan(self, scenario):
        from dataclasses import replace

        plan = Jacobi().plan(scenario)
        return replace(plan, step=plan.step + (self.action,))


@pytest.mark.parametrize("loop", ["c", "python"])
def test_an_action_kind_the_loop_does_not_know_is_refused(ring, loop):
    with pytest.raises(RunFailed, match=f"action kind 99 is not supported by the {loop} loop"):
        simulate(ring, coupling=WithAction(Action(99, 0)), loop=loop)


@pytest.mark.parametrize("loop", ["c", "python"])
def test_a_copy_moves_bus_values_without_calling_an_fmu(ring, loop):
    """COPY a.y's slot onto b.y's: the recorded b.y is a.y's value, the FMUs are unchanged."""
    plan = Jacobi().plan(ring)
    a, b = (plan.slot_names.index(n) for n in ("a.y", "b.y"))
    frame = simulate(ring, coupling=WithAction(Action(Kind.COPY, slots=(a,), targets=(b,))), loop=loop)
    assert (frame["b.y"].iloc[1:] == frame["a.y"].iloc[1:]).all()
    plain = simulate(ring, loop=loop)
    assert (frame["a.y"] == plain["a.y"]).all()


def test_without_a_compiler_the_python_loop_runs_with_one_note(ring, monkeypatch, capsys):
    from robofmu.build.native import NativeBuildError

    def no_compiler():
        raise NativeBuildError("robofmu needs a C compiler (cc) to build the master's loop")

    monkeypatch.setattr(c_loop, "library", no_compiler)
    frame = simulate(ring)                       # the default falls back; the run is the same
    notes = capsys.readouterr().err.strip().splitlines()
    assert len(notes) == 1 and "C compiler" in notes[0] and "Python loop" in notes[0], notes
    assert frame.attrs["loop"] == "python"
    assert frame.to_numpy().tobytes() == simulate(ring, loop="python").to_numpy().tobytes()
    with pytest.raises(NativeBuildError):        # asked for explicitly, C is C
        loops.make_loop("c", Jacobi().plan(ring), [], 0.0, 0.1, 1)

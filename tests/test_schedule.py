"""The connection graph and the coupling algorithms' call plans, on scenarios made of model
descriptions only (no FMU file, no instance): they are pure functions of the scenario."""
from pathlib import Path

import pytest

from robofmu.cosim.coupling import GaussSeidel, Jacobi, OncePerStep
from robofmu.cosim.plan import Action, CallPlan, Clock, Kind, Skip
from robofmu.cosim.scenario import Connection, FmuInfo, Instance, Scenario, Variable
from robofmu.cosim.schedule import AlgebraicLoop, feedthrough_schedule, stepping_order


def fmu(name, inputs, outputs, depends=None):
    """An FmuInfo with scalar variables; ``depends``: output -> inputs it feeds through from."""
    variables, vr = {}, 0
    for causality, names in (("input", inputs), ("output", outputs)):
        for n in names:
            variables[n] = Variable(n, vr, causality, "Real")
            vr += 1
    return FmuInfo(Path(f"{name}.fmu"), None, variables, {o: tuple((depends or {}).get(o, ())) for o in outputs})


def scenario(instances, connections, record=(), ordering="jacobi", order=None):
    return Scenario(None, "", {n: Instance(n, f) for n, f in instances.items()},
                    [Connection(*c) for c in connections], 0.0, 1.0, 0.1, ordering, order, list(record), 1)


def loop_of_three():
    """plant (no feedthrough) -> observer (y feeds through) -> controller (all feed through) -> plant."""
    return scenario(
        {"plant": fmu("P", ["u"], ["q"]),
         "observer": fmu("O", ["q", "u"], ["v"], {"v": ["q"]}),
         "controller": fmu("C", ["q", "v"], ["u"], {"u": ["q", "v"]})},
        [("plant", "q", "observer", "q"), ("plant", "q", "controller", "q"),
         ("observer", "v", "controller", "v"), ("controller", "u", "plant", "u"),
         ("controller", "u", "observer", "u")])


def names_of(actions, s):
    out = []
    for a in actions:
        inst = list(s.instances)[a.instance]
        if a.kind == Kind.DO_STEP:
            out.append(f"step {inst}")
        else:
            vars_ = {v.value_reference: n for n, v in s.instances[inst].fmu.variables.items()}
            out.append(f"{a.kind.name.lower().split('_')[0]} {inst}.{'+'.join(vars_[vr] for vr in a.vrs)}")
    return out


def test_feedthrough_order_resolves_the_chain_before_its_consumers():
    s = loop_of_three()
    schedule = feedthrough_schedule(s)
    assert names_of(schedule.full, s) == ["get plant.q", "set observer.q", "get observer.v", "set controller.q+v",
                                          "get controller.u", "set plant.u", "set observer.u"]
    # only what changes when inputs change: inputs some output depends on, outputs with feedthrough
    assert names_of(schedule.feedthrough, s) == ["set observer.q", "get observer.v", "set controller.q+v",
                                                 "get controller.u"]
    assert stepping_order(s) == ["plant", "observer", "controller"]


def test_an_algebraic_loop_is_an_error_naming_its_variables():
    s = scenario({"a": fmu("A", ["x"], ["y"], {"y": ["x"]}), "b": fmu("B", ["x"], ["y"], {"y": ["x"]})},
                 [("a", "y", "b", "x"), ("b", "y", "a", "x")])
    with pytest.raises(AlgebraicLoop) as info:
        feedthrough_schedule(s)
    cycle = str(info.value).split(": ")[-1].split(" -> ")
    assert cycle[0] == cycle[-1] and sorted(cycle[:-1]) == ["a.x", "a.y", "b.x", "b.y"]
    assert all(f"{a} -> {b}" in " -> ".join(cycle * 2) for a, b in (("a.y", "b.x"), ("b.y", "a.x")))


def test_jacobi_steps_everyone_then_resolves():
    s = loop_of_three()
    plan = Jacobi().plan(s)
    assert names_of(plan.step, s) == ["step plant", "step observer", "step controller",
                                      *names_of(feedthrough_schedule(s).full, s)]
    assert plan.initialize == feedthrough_schedule(s).full and plan.record == ()


def test_gauss_seidel_sets_before_and_gets_after_each_step_then_the_feedthrough_pass():
    s = loop_of_three()
    plan = GaussSeidel().plan(s)
    assert names_of(plan.step, s) == [
        "set plant.u", "step plant", "get plant.q",           # plant has no feedthrough: q is final
        "set observer.q+u", "step observer", "get observer.v",  # the controller steps later with v
        "set controller.q+v", "step controller",              # u is got in the feedthrough pass
        "set observer.q", "get observer.v", "set controller.q+v", "get controller.u"]
    skips = {(a.kind, a.skip) for a in plan.step[8:]}
    assert skips == {(Kind.SET_REAL, Skip.UNCHANGED_INPUTS), (Kind.GET_REAL, Skip.FRESH_OUTPUTS)}
    assert {a.skip for a in GaussSeidel(skip_fresh_gets=False).plan(s).step[8:] if a.kind == Kind.GET_REAL} \
        == {Skip.NEVER}
    assert plan.notes["order"] == ["plant", "observer", "controller"]
    text = plan.describe()
    assert text.splitlines()[0] == "gauss-seidel (nominal time); instances: #0 plant, #1 observer, #2 controller"
    assert "  DO_STEP #0" in text and "skip if unchanged_inputs" in text and "record:\n  (nothing)" in text


def test_gauss_seidel_sets_the_plant_input_before_the_plant_steps():
    s = loop_of_three()
    plan = GaussSeidel(order=("controller", "plant", "observer")).plan(s)
    steps = names_of(plan.step, s)
    assert steps.index("set plant.u") < steps.index("step plant")
    # the controller's output is read after its step because the plant, stepping later, needs it
    assert steps.index("get controller.u") == steps.index("step controller") + 1


def test_once_per_step_transfers_after_reading_and_sets_from_the_transfer():
    s = loop_of_three()
    for initial_exchange in (True, False):
        plan = OncePerStep(initial_exchange).plan(s)
        kinds = [a.kind for a in plan.step]
        assert kinds == [Kind.SET_REAL] * 3 + [Kind.DO_STEP] * 3 + [Kind.GET_REAL] * 3 + [Kind.COPY]
        copy = plan.step[-1]
        sets = plan.step[:3]
        assert {slot for a in sets for slot in a.slots} == set(copy.targets)   # inputs from the transfer
        gets = plan.step[6:9]
        assert {slot for a in gets for slot in a.slots} == set(copy.slots)
        assert plan.clock == (Clock.NANOSECONDS if initial_exchange else Clock.NOMINAL)
        assert (plan.initialize != ()) == initial_exchange
        assert (plan.after_initialize[-1].kind == Kind.COPY) == initial_exchange  # fmpy: inputs start at 0


def test_recorded_variables_get_their_slots():
    s = loop_of_three()
    s.record = [("plant", "q"), ("controller", "q"), ("observer", "u")]
    plan = Jacobi().plan(s)
    schedule = feedthrough_schedule(s)
    # a connected input is recorded as its source output
    assert list(plan.record_slots) == [schedule.slot_of[("plant", "q")], schedule.slot_of[("plant", "q")],
                                       schedule.slot_of[("controller", "u")]]
    ops = OncePerStep().plan(s)
    # libcosim's semantics read the recorded variables themselves, inputs included
    assert [plan.slot_names[i] for i in plan.record_slots] == ["plant.q", "plant.q", "controller.u"]
    assert [ops.slot_names[i] for i in ops.record_slots] == ["plant.q", "controller.q", "observer.u"]
    assert all(a.kind == Kind.GET_REAL for a in ops.record)


def test_outputs_only_recorded_are_got_at_recorded_points_when_points_are_apart():
    s = loop_of_three()
    s.instances["plant"] = Instance("plant", fmu("P", ["u"], ["q", "dq"]))
    s.record = [("plant", "dq"), ("plant", "q")]
    for algorithm in (Jacobi(), GaussSeidel()):
        s.record_every = 1                  # every point: dq is got in the exchange, with q
        plan = algorithm.plan(s)
        assert plan.record == () and "get plant.dq+q" in names_of(plan.step, s)
        s.record_every = 10                 # every 10th point: dq at those points only
        plan = algorithm.plan(s)
        assert names_of(plan.record, s) == ["get plant.dq"]
        assert "get plant.q" in names_of(plan.step, s) and not any("dq" in a for a in names_of(plan.step, s))
        assert [plan.slot_names[i] for i in plan.record_slots] == ["plant.dq", "plant.q"]


@pytest.mark.parametrize("bad, message", [
    (Action(Kind.GET_REAL, 0, (1, 2), (0, 2)), "contiguous"),
    (Action(Kind.SET_REAL, 0, (1,), (0,)), "sent-values index"),
    (Action(Kind.DO_STEP, 5), "no instance"),
    (Action(Kind.COPY, -1, (), (0,), ()), "as many targets"),
    (Action(Kind.GET_REAL, 0, (1,), (0,), skip=Skip.UNCHANGED_INPUTS), "skip rule"),
])
def test_a_plan_that_breaks_the_executors_rules_is_refused(bad, message):
    plan = CallPlan("test", ("a",), ("a.x", "a.y", "a.z"), 1, (), (), (bad,), (), ())
    with pytest.raises(ValueError, match=message):
        plan.check()

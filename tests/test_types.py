"""Bring your own FMU (issue 15), with test FMUs of our own (tests/models/typed.py: every FMI 2.0
type, value references shared across types, locals, a String output, a request to stop): typed
values in both loops, recording, stopping, start values and bounds, CSV columns, refusals of
FMUs the master cannot run, your FMU folder kept apart from robofmu's, SSP and libcosim."""
import os
import re
import shutil
import subprocess
import sys
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from fmpy import simulate_fmu

from robofmu.cosim.coupling import GaussSeidel, OncePerStep, for_ordering
from robofmu.cosim.master import simulate
from robofmu.cosim.results import read_result, write_result
from robofmu.cosim.scenario import load_scenario, parse_scenario, with_overrides
from robofmu.errors import RobofmuError

CHAIN = ["c.count -> e1.n_in", "c.level -> e1.x_in", "c.even -> e1.b_in", "c.label -> e1.s_in", "c.mode -> e1.m_in",
         "e1.n_out -> e2.n_in", "e1.x_out -> e2.x_in", "e1.b_out -> e2.b_in", "e1.s_out -> e2.s_in",
         "e1.m_out -> e2.m_in"]
OUTPUTS = ["level", "count", "even", "label", "mode"]


def robofmu(*args, cwd=None, env=None):
    result = subprocess.run([sys.executable, "-m", "robofmu.cli", *map(str, args)], capture_output=True, text=True,
                            cwd=cwd, env={**os.environ, **(env or {})})
    return result.returncode, result.stdout, result.stderr


def counter(typed_fmus, stop=1.0, step=0.1, parameters=None, record=None, **experiment):
    record = record or [f"c.{v}" for v in OUTPUTS]
    return parse_scenario({"fmus": {"c": {"fmu": str(typed_fmus / "TypedCounter.fmu"), "parameters": parameters or {}}},
                           "experiment": {"stop": stop, "step": step, **experiment},
                           "record": {"variables": record}}, None)


def chain(typed_fmus, ordering, parameters=None, stop=1.0):
    echo = str(typed_fmus / "TypedEcho.fmu")
    return parse_scenario({"fmus": {"c": {"fmu": str(typed_fmus / "TypedCounter.fmu"), "parameters": parameters or {}},
                                    "e1": {"fmu": echo}, "e2": {"fmu": echo}},
                           "connections": CHAIN, "experiment": {"stop": stop, "step": 0.1, "ordering": ordering},
                           "record": {"variables": [f"c.{v}" for v in OUTPUTS] + [f"e2.{v}_out" for v in "nxbsm"]}},
                          None)


def same(a: pd.DataFrame, b: pd.DataFrame) -> bool:
    """Equal columns, dtypes and values to the last bit (texts equal)."""
    return list(a.columns) == list(b.columns) and all(
        a[c].dtype == b[c].dtype and (a[c].tolist() == b[c].tolist() if pd.api.types.is_string_dtype(a[c])
                                      else a[c].to_numpy().tobytes() == b[c].to_numpy().tobytes())
        for c in a.columns)


@pytest.mark.parametrize("loop", ["c", "python"])
def test_value_references_are_resolved_per_type(typed_fmus, loop):
    """level (Real), count (Integer), even (Boolean) and label (String) all have value reference 1:
    each column holds its own variable, with fmpy's dtypes and values."""
    frame = simulate(counter(typed_fmus), loop=loop)
    count = np.arange(1, 12)
    assert frame["c.count"].dtype == np.int32 and list(frame["c.count"]) == list(count)
    assert frame["c.level"].dtype == np.float64 and list(frame["c.level"]) == list(1.0 * count)
    assert frame["c.even"].dtype == bool and list(frame["c.even"]) == list(count % 2 == 0)
    assert list(frame["c.label"]) == [f"n{k}" for k in count]
    assert frame["c.mode"].dtype == np.int32 and list(frame["c.mode"]) == list(1 + count % 3)
    fmpy = simulate_fmu(str(typed_fmus / "TypedCounter.fmu"), stop_time=1.0, step_size=0.1, output_interval=0.1,
                        output=["level", "count", "even", "mode"])
    for name in ("level", "count", "even", "mode"):
        assert frame[f"c.{name}"].dtype == fmpy[name].dtype
        assert frame[f"c.{name}"].to_numpy().tobytes() == fmpy[name].tobytes()


@pytest.mark.parametrize("loop", ["c", "python"])
def test_locals_and_time_are_read_at_every_recorded_point(typed_fmus, loop):
    scenario = counter(typed_fmus, record=["c.doubled", "c.steps", "c.time", "c.ramp"])
    frame = simulate(replace(scenario, record_every=2), loop=loop)
    k = np.arange(0, 11, 2)
    assert list(frame["c.steps"]) == list(k) and list(frame["c.doubled"]) == list(2.0 * (1 + k))
    assert frame["c.time"].to_numpy().tobytes() == frame["time"].to_numpy().tobytes()
    assert np.allclose(frame["c.ramp"], 0.1 * k, rtol=0, atol=1e-15)


@pytest.mark.parametrize("ordering", ["jacobi", "gauss-seidel"])
def test_typed_connections_through_a_feedthrough_chain_have_no_delay(typed_fmus, ordering):
    """counter -> echo -> echo with Integer, Real, Boolean, String and Enumeration connections:
    at every point echo 2 shows the counter's values of that point, in both loops alike."""
    scenario = chain(typed_fmus, ordering)
    frame = simulate(scenario, loop="c")
    assert same(frame, simulate(scenario, loop="python"))
    assert list(frame["e2.n_out"]) == list(100 * frame["c.count"])
    assert list(frame["e2.x_out"]) == list(frame["c.level"] + 2.0)
    assert list(frame["e2.b_out"]) == list(frame["c.even"])
    assert list(frame["e2.s_out"]) == [f"{label}!!" for label in frame["c.label"]]
    assert list(frame["e2.m_out"]) == list(frame["c.mode"]) and frame["e2.m_out"].dtype == np.int32
    # libcosim's exchange (once per step): two feedthrough FMUs, two steps of delay, every type
    once = simulate(scenario, coupling=OncePerStep())
    assert list(once["e2.n_out"][2:]) == list(100 * once["c.count"][:-2])
    assert list(once["e2.s_out"][2:]) == [f"{label}!!" for label in once["c.label"][:-2]]
    assert list(once["e2.b_out"][2:]) == list(once["c.even"][:-2])


def test_typed_parameters_and_start_values(typed_fmus):
    """An Integer, a Boolean, a String and a Real parameter, the start value of an output with
    initial="exact", an unconnected Enumeration input by item name."""
    frame = simulate(counter(typed_fmus, parameters={"start_count": 5, "rising": False, "prefix": "x", "gain": 0.5,
                                                    "ramp": 2.0}, record=["c.count", "c.level", "c.label", "c.ramp"]))
    count = 5 - np.arange(11)
    assert list(frame["c.count"]) == list(count) and list(frame["c.level"]) == list(0.5 * count)
    assert frame["c.label"][0] == "x5" and frame["c.ramp"][0] == 2.0
    assert frame["c.ramp"].iloc[-1] == pytest.approx(3.0, abs=1e-12)
    echo = parse_scenario({"fmus": {"e": {"fmu": str(typed_fmus / "TypedEcho.fmu"), "parameters": {
        "m_in": "mid", "n_in": 4, "b_in": True, "s_in": "a, \"b\"", "x_in": 0.5}}},
        "experiment": {"stop": 0.2, "step": 0.1}}, None)
    row = simulate(echo).iloc[-1]
    assert (row["e.m_out"], row["e.n_out"], row["e.b_out"], row["e.s_out"]) == (2, 40, False, 'a, "b"!')
    # --set goes through the same typing (TOML values: true, whole numbers, words)
    assert with_overrides(echo, settings={"e.m_in": 3, "e.b_in": False}).instances["e"].parameters["b_in"] is False


@pytest.mark.parametrize("where, value, message", [
    ("start_count", 101, "start_count = 101: outside the range of TypedCounter.start_count (0 to 100)"),
    ("start_count", 3_000_000_000, "outside the range of TypedCounter.start_count (0 to 100)"),
    ("start_count", 1.5, "expected a whole number (TypedCounter.start_count is an Integer), got 1.5"),
    ("gain", 0.2, "gain = 0.2: outside the range of TypedCounter.gain (0.5 to 2)"),
    ("rising", 1, "expected true or false (TypedCounter.rising is a Boolean), got 1"),
    ("prefix", 3, "expected a string (TypedCounter.prefix is a String), got 3"),
    ("doubled", 1.0, "'doubled' is a local (initial=\"calculated\") of TypedCounter, which cannot be set"),
    ("label", "x", "'label' is an output (initial=\"calculated\") of TypedCounter, which cannot be set"),
])
def test_bad_typed_values_are_one_line_naming_the_variable_and_its_range(typed_fmus, where, value, message):
    with pytest.raises(RobofmuError) as error:
        counter(typed_fmus, parameters={where: value})
    assert message in str(error.value) and f"fmus.c.parameters.{where}" in str(error.value)
    assert len(str(error.value).splitlines()) == 1


def test_enumerations_and_types_of_connections_are_checked(typed_fmus):
    echo = {"fmu": str(typed_fmus / "TypedEcho.fmu")}
    for value, message in (("max", "'max' is not an item of TypedEcho.m_in (expected one of 1 ('low'), 2 ('mid'), "
                                   "3 ('high'))"),
                           (4, "m_in = 4: outside the range of TypedEcho.m_in (one of 1 ('low')")):
        with pytest.raises(RobofmuError, match=message.replace("(", r"\(").replace(")", r"\)")):
            parse_scenario({"fmus": {"e": {**echo, "parameters": {"m_in": value}}},
                            "experiment": {"stop": 0.1, "step": 0.1}}, None)
    with pytest.raises(RobofmuError, match=r"c.count \(Integer\) and e.x_in \(Real\) have different types"):
        parse_scenario({"fmus": {"c": {"fmu": str(typed_fmus / "TypedCounter.fmu")}, "e": echo},
                        "connections": ["c.count -> e.x_in"], "experiment": {"stop": 0.1, "step": 0.1}}, None)


@pytest.mark.parametrize("loop", ["c", "python"])
def test_an_fmu_that_asks_to_stop_ends_the_run_there(typed_fmus, loop):
    """The counter asks to stop (fmi2Discard, fmi2Terminated) when it reaches stop_at = 4: the
    run ends at that point, recorded although record.every = 2 skips it; the echo it feeds
    completes that step."""
    echo = str(typed_fmus / "TypedEcho.fmu")
    scenario = parse_scenario({"fmus": {"c": {"fmu": str(typed_fmus / "TypedCounter.fmu"),
                                              "parameters": {"stop_at": 4}}, "e1": {"fmu": echo}},
                               "connections": CHAIN[:5], "experiment": {"stop": 1.0, "step": 0.1, "ordering": "jacobi"},
                               "record": {"variables": ["c.count", "e1.n_out"], "every": 2}}, None)
    frame = simulate(scenario, loop=loop)
    assert list(frame["time"]) == [0.0, 0.2, 0.1 * 3] and list(frame["c.count"]) == [1, 3, 4]
    assert list(frame["e1.n_out"]) == [10, 30, 40]
    assert frame.attrs["stopped"] == ("c", 0.1 * 3)


@pytest.mark.parametrize("ordering", ["jacobi", "gauss-seidel"])
@pytest.mark.parametrize("loop", ["c", "python"])
def test_a_stop_in_the_middle_of_a_slower_fmus_step_ends_the_run_there(typed_fmus, loop, ordering):
    """Multi-rate (issue 14): the echo exchanges every 0.5 s ("5x"), the counter every 0.1 s and
    asks to stop at t = 0.3, in the middle of the echo's first step: the run ends at 0.3, that
    point recorded, the echo never stepped (its outputs still those of t = 0, 10 * count(0))."""
    echo = str(typed_fmus / "TypedEcho.fmu")
    scenario = parse_scenario({"fmus": {"c": {"fmu": str(typed_fmus / "TypedCounter.fmu"),
                                              "parameters": {"stop_at": 4}}, "e1": {"fmu": echo, "step": "5x"}},
                               "connections": CHAIN[:5], "experiment": {"stop": 1.0, "step": 0.1, "ordering": ordering},
                               "record": {"variables": ["c.count", "e1.n_out"]}}, None)
    assert scenario.multiples == {"c": 1, "e1": 5}
    frame = simulate(scenario, loop=loop)
    assert list(frame["time"]) == pytest.approx([0.0, 0.1, 0.2, 0.3]) and list(frame["c.count"]) == [1, 2, 3, 4]
    assert list(frame["e1.n_out"]) == [10, 10, 10, 10]
    assert frame.attrs["stopped"] == ("c", pytest.approx(0.3))


def test_a_stop_is_a_clean_end_in_the_cli(typed_fmus, tmp_path):
    path = tmp_path / "stop.toml"
    path.write_text(f'[fmus.c]\nfmu = "{typed_fmus / "TypedCounter.fmu"}"\nparameters = {{ stop_at = 6 }}\n'
                    '[experiment]\nstop = 1.0\nstep = 0.1\n')
    code, stdout, stderr = robofmu("run", path, "--out", tmp_path / "r.csv")
    assert code == 0 and stderr.strip() == ("robofmu: note: c asked to stop at t = 0.5 s (fmi2Discard with "
                                            "fmi2Terminated); the run ends there")
    assert "5 steps of 0.1 s (gauss-seidel) to t = 0.5 s" in stdout and not (tmp_path / "r.FAILED.csv").exists()
    assert read_result(tmp_path / "r.csv")["c.count"].tolist() == [1, 2, 3, 4, 5, 6]


def test_csv_columns_as_fmpy_writes_them(typed_fmus, tmp_path):
    """Integers as integers, Booleans as fmpy's write_csv writes them (True / False), texts
    quoted; read back with their types."""
    from fmpy.util import write_csv

    frame = simulate(counter(typed_fmus, stop=0.2))
    write_result(frame, tmp_path / "ours.csv")
    lines = (tmp_path / "ours.csv").read_text().splitlines()
    assert lines[0] == '"time","c.level","c.count","c.even","c.label","c.mode"'
    assert lines[1:] == ['0.0,1.0,1,False,"n1",2', '0.1,2.0,2,True,"n2",3', '0.2,3.0,3,False,"n3",1']
    fmpy = simulate_fmu(str(typed_fmus / "TypedCounter.fmu"), stop_time=0.2, step_size=0.1, output_interval=0.1,
                        output=["level", "count", "even", "mode"])
    write_csv(tmp_path / "fmpy.csv", fmpy)

    def columns(path, prefix=""):
        rows = [line.split(",") for line in path.read_text().splitlines()]
        return {name.strip('"').removeprefix(prefix): [row[k] for row in rows[1:]] for k, name in enumerate(rows[0])}

    theirs = columns(tmp_path / "fmpy.csv")       # fmpy groups its columns by type
    assert theirs == {k: v for k, v in columns(tmp_path / "ours.csv", "c.").items() if k in theirs}
    back = read_result(tmp_path / "ours.csv")
    assert back["c.even"].dtype == bool and back["c.label"].tolist() == ["n1", "n2", "n3"]
    assert back["c.count"].tolist() == [1, 2, 3] and back["c.level"].tolist() == [1.0, 2.0, 3.0]


# ------------------------------------------------------------------ FMUs the master cannot run
def edited(fmu: Path, out: Path, replace=(), drop: str | None = None, binary: bytes | None = None) -> Path:
    """A copy of ``fmu`` with its model description edited (``replace``: (pattern, new) pairs), the
    members starting with ``drop`` left out, its linux64 binary replaced by ``binary``."""
    with zipfile.ZipFile(fmu) as source, zipfile.ZipFile(out, "w") as target:
        for item in source.infolist():
            data = source.read(item.filename)
            if drop and item.filename.startswith(drop):
                continue
            if item.filename == "modelDescription.xml":
                text = data.decode()
                for old, new in replace:
                    assert re.search(old, text)
                    text = re.sub(old, new, text)
                data = text.encode()
            if binary is not None and item.filename.startswith("binaries/linux64/") and item.filename.endswith(".so"):
                data = binary
            target.writestr(item, data)
    return out


@pytest.fixture
def fmi3(tmp_path):
    path = tmp_path / "Three.fmu"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("modelDescription.xml", '<?xml version="1.0" encoding="UTF-8"?>\n<fmiModelDescription '
                         'fmiVersion="3.0" modelName="Three" instantiationToken="{0}"><CoSimulation modelIdentifier='
                         '"Three"/><ModelVariables><Float64 name="time" valueReference="0" causality="independent" '
                         'variability="continuous"/></ModelVariables><ModelStructure/></fmiModelDescription>')
    return path


@pytest.mark.parametrize("case, message", [
    ("fmi3", "an FMI 3.0 FMU; robofmu runs FMI 2.0 co-simulation FMUs (FMI 3.0 is not supported)"),
    ("model exchange", "a Model Exchange FMU without Co-Simulation; robofmu runs FMI 2.0 co-simulation FMUs"),
    ("no binary", "no binary for this platform (binaries/linux64/TypedEcho.so); it has binaries for win64"),
    ("not a zip", "not a readable FMU (BadZipFile: File is not a zip file)"),
    ("binary does not load", "e: cannot load TypedEcho.fmu's binary: "),
    ("once per process", "TypedEcho.fmu can be instantiated only once per process"),
])
def test_fmus_the_master_cannot_run_are_one_line(typed_fmus, tmp_path, fmi3, case, message):
    echo = typed_fmus / "TypedEcho.fmu"
    fmu = {"fmi3": lambda: fmi3,
           "model exchange": lambda: edited(echo, tmp_path / "TypedEcho.fmu",
                                            [("<CoSimulation [^>]*/>", '<ModelExchange modelIdentifier="TypedEcho"/>')]),
           "no binary": lambda: edited(echo, tmp_path / "TypedEcho.fmu", drop="binaries/linux64/"),
           "not a zip": lambda: (tmp_path / "TypedEcho.fmu").write_text("no zip") and tmp_path / "TypedEcho.fmu",
           "binary does not load": lambda: edited(echo, tmp_path / "TypedEcho.fmu", binary=b"not a shared library"),
           "once per process": lambda: edited(echo, tmp_path / "TypedEcho.fmu", [(
               'canBeInstantiatedOnlyOncePerProcess="false"', 'canBeInstantiatedOnlyOncePerProcess="true"')]),
           }[case]()
    inputs = 'parameters = { x_in = 0.0, n_in = 0, b_in = false, s_in = "", m_in = 1 }\n'
    second = f'[fmus.f]\nfmu = "{fmu}"\n{inputs}' if case == "once per process" else ""
    (tmp_path / "s.toml").write_text(f'[fmus.e]\nfmu = "{fmu}"\n{inputs}{second}[experiment]\nstop = 0.1\nstep = 0.1\n')
    code, _, stderr = robofmu("run", tmp_path / "s.toml", "--out", tmp_path / "r.csv")
    assert code == 2 and message in stderr and "Traceback" not in stderr, stderr
    assert len(stderr.strip().splitlines()) == 1 and not list(tmp_path.glob("r*.csv"))


def test_a_fixed_step_fmu_is_refused_where_the_step_size_would_vary(typed_fmus, tmp_path):
    """canHandleVariableCommunicationStepSize = false: robofmu's orderings pass H at every step;
    libcosim's nanosecond clock passes H give or take an ulp, which is refused in one line."""
    fixed = edited(typed_fmus / "TypedCounter.fmu", tmp_path / "TypedCounter.fmu", [(
        'canHandleVariableCommunicationStepSize="true"', 'canHandleVariableCommunicationStepSize="false"')])
    scenario = parse_scenario({"fmus": {"c": {"fmu": str(fixed)}}, "experiment": {"stop": 0.5, "step": 1e-3}}, None)
    assert len(simulate(scenario)) == 501
    with pytest.raises(RobofmuError, match="c: TypedCounter.fmu cannot handle a variable communication step size"):
        simulate(scenario, coupling=OncePerStep())


# --------------------------------------------------------- your FMU folder and robofmu's
def test_your_fmus_are_kept_apart_from_robofmus(typed_fmus, tmp_path):
    """A user's Reference.fmu in --fmus DIR is taken (one note), never replaced; robofmu builds
    only the FMUs a scenario uses, into its own folder, never over a file it did not build."""
    mine = tmp_path / "mine"
    mine.mkdir()
    shutil.copy(typed_fmus / "TypedCounter.fmu", mine / "Reference.fmu")
    before = (mine / "Reference.fmu").read_bytes()
    scenario = tmp_path / "s.toml"
    scenario.write_text('[fmus.r]\nfmu = "Reference"\n[experiment]\nstop = 0.2\nstep = 0.1\n')
    cwd, env = tmp_path / "work", {"XDG_CACHE_HOME": str(tmp_path / "cache")}
    cwd.mkdir()
    code, _, stderr = robofmu("run", scenario, "--fmus", mine, "--out", "a.csv", cwd=cwd, env=env)
    assert code == 0 and stderr.strip() == (f"robofmu: note: FMU 'Reference': took {mine / 'Reference.fmu'} (your "
                                            "--fmus folder), not robofmu's own model Reference (of the same name)")
    assert "r.count" in (cwd / "a.csv").read_text().splitlines()[0]
    assert os.listdir(mine) == ["Reference.fmu"] and (mine / "Reference.fmu").read_bytes() == before
    assert not (tmp_path / "cache" / "robofmu" / "fmus").exists()           # nothing of robofmu's was needed
    code, _, stderr = robofmu("build", "--out", mine, cwd=cwd, env=env)
    assert code == 2 and "not an FMU robofmu built" in stderr and len(stderr.strip().splitlines()) == 1
    assert os.listdir(mine) == ["Reference.fmu"] and (mine / "Reference.fmu").read_bytes() == before
    # without --fmus the name is robofmu's own model, built (that one only) into robofmu's folder
    code, _, stderr = robofmu("run", scenario, "--out", "b.csv", cwd=cwd, env=env)
    assert code == 0, stderr
    assert [p.name for p in (tmp_path / "cache" / "robofmu" / "fmus").glob("*.fmu")] == ["Reference.fmu"]
    assert "r.q_ref[1]" in (cwd / "b.csv").read_text().splitlines()[0]
    # a file robofmu did not build in robofmu's own folder (./fmus) is taken as is, not replaced
    (cwd / "fmus").mkdir()
    shutil.copy(mine / "Reference.fmu", cwd / "fmus" / "Reference.fmu")
    code, _, stderr = robofmu("run", scenario, "--out", "c.csv", cwd=cwd, env=env)
    assert code == 0 and "which robofmu did not build, not robofmu's own model Reference" in stderr
    assert (cwd / "fmus" / "Reference.fmu").read_bytes() == before
    assert [p.name for p in (cwd / "fmus").glob("*.fmu")] == ["Reference.fmu"]


# ------------------------------------------------------------------------- SSP, libcosim
def test_the_ssp_export_carries_every_type(typed_fmus, tmp_path):
    from xml.etree import ElementTree as ET

    from robofmu.engines.ssp import NS, export_ssp, validate_ssp

    scenario = chain(typed_fmus, "jacobi", parameters={"start_count": 3, "rising": False, "prefix": "p", "gain": 0.5})
    path = export_ssp(scenario, tmp_path / "typed.ssp")
    assert validate_ssp(path) == []
    with zipfile.ZipFile(path) as archive:
        ssd = ET.fromstring(archive.read("SystemStructure.ssd"))
        ssv = ET.fromstring(archive.read("resources/c.ssv"))
    kinds = {(c.get("name"), c[0].tag.split("}")[1], c[0].get("name")) for c in ssd.iter(f"{{{NS['ssd']}}}Connector")}
    assert {("n_in", "Integer", None), ("b_in", "Boolean", None), ("s_in", "String", None), ("x_in", "Real", None),
            ("m_in", "Enumeration", "Mode"), ("label", "String", None)} <= kinds
    items = [(i.get("name"), i.get("value")) for i in ssd.iter(f"{{{NS['ssc']}}}Item")]
    assert items == [("low", "1"), ("mid", "2"), ("high", "3")]
    values = {p.get("name"): (p[0].tag.split("}")[1], p[0].get("value")) for p in ssv.iter(f"{{{NS['ssv']}}}Parameter")}
    assert values == {"start_count": ("Integer", "3"), "rising": ("Boolean", "false"), "prefix": ("String", "p"),
                      "gain": ("Real", "0.5")}


def test_libcosim_carries_integer_boolean_and_string_and_refuses_the_rest_by_name(typed_fmus):
    pytest.importorskip("libcosimpy")
    from robofmu.engines.libcosim import simulate_libcosim, simulate_once_per_step

    echo = str(typed_fmus / "TypedEcho.fmu")
    scenario = parse_scenario({"fmus": {"c": {"fmu": str(typed_fmus / "TypedCounter.fmu"),
                                              "parameters": {"start_count": 3, "rising": False, "prefix": "p"}},
                                        "e1": {"fmu": echo, "parameters": {"m_in": 1}},
                                        "e2": {"fmu": echo, "parameters": {"m_in": 1}}},
                               "connections": [c for c in CHAIN if "m_" not in c and "mode" not in c],
                               "experiment": {"stop": 0.5, "step": 0.1, "ordering": "jacobi"},
                               "record": {"variables": ["c.count", "c.level", "e2.n_out", "e2.x_out"]}}, None)
    theirs, ours = simulate_libcosim(scenario), simulate_once_per_step(scenario)
    assert same(theirs.drop(columns="time"), ours.drop(columns="time"))     # libcosim's times: whole ns
    assert np.allclose(theirs["time"], ours["time"], rtol=0, atol=1e-15)
    assert theirs["e2.n_out"].dtype == np.int32 and list(theirs["e2.n_out"][2:]) == list(100 * theirs["c.count"][:-2])
    with pytest.raises(RobofmuError, match=r"recording e2.s_out \(String\): libcosim's time-series observer"):
        simulate_libcosim(replace(scenario, record=[("e2", "s_out")]))
    with pytest.raises(RobofmuError, match=r"the connection of c.mode \(Enumeration\): libcosim 0.11 has no Enumeration"):
        simulate_libcosim(chain(typed_fmus, "jacobi"))
    # m_in = 1 is TypedEcho's own start value (left out, as libcosim has no Enumerations); 2 is not
    with pytest.raises(RobofmuError, match=r"the parameter e1.m_in \(Enumeration\): libcosim 0.11 has no Enumeration"):
        simulate_libcosim(with_overrides(scenario, settings={"e1.m_in": 2}))


# ------------------------------------------------------------------ holds and typed values (issue 11)
def test_holds_and_typed_values_coexist_on_both_loops(typed_fmus, fmu_dir):
    """robofmu's p2p scenario under a first-order hold next to the typed chain: the holds act on
    the Real connections of robofmu's FMUs only (TypedEcho cannot interpolate: its Real input
    keeps a zero-order hold with one warning; Integer, Boolean, String, Enumeration inputs are
    never held), both loops give the same bits, and each half equals its run alone."""
    from robofmu.cosim.plan import Kind

    p2p = load_scenario(Path(__file__).resolve().parent.parent / "scenarios" / "khelfi_p2p_roo.toml", fmu_dir)
    robot = {"fmus": {n: {"fmu": str(i.fmu.path), "parameters": dict(i.parameters)} for n, i in p2p.instances.items()},
             "connections": [str(c) for c in p2p.connections]}
    typed = chain(typed_fmus, "gauss-seidel", stop=0.3)
    both = {"fmus": {**robot["fmus"], **{n: {"fmu": str(i.fmu.path), "parameters": dict(i.parameters)}
                                          for n, i in typed.instances.items()}},
            "connections": robot["connections"] + CHAIN,
            "record": {"variables": [f"{i}.{v}" for i, v in p2p.record + typed.record]}}
    for ordering in ("jacobi", "gauss-seidel"):
        experiment = {"stop": 0.3, "step": 0.1, "ordering": ordering, "hold": "extrapolate"}
        scenario = parse_scenario({**both, "experiment": experiment}, None)
        plan = for_ordering(ordering).plan(scenario)
        held = {plan.instances[a.instance] for a in plan.step if a.kind == Kind.SET_REAL_INPUT_DERIVATIVES}
        assert held == {"plant", "observer"}        # the controller is memoryless (docs/holds.md)
        assert set(plan.notes["signals"]) == {f"{c.target}.{c.input}" for c in scenario.connections
                                              if scenario.variable(c.target, c.input).type == "Real"}
        c, python = (simulate(scenario, loop=loop) for loop in ("c", "python"))
        assert same(c, python) and c.attrs["warnings"] == python.attrs["warnings"]
        assert [w for w in c.attrs["warnings"] if "canInterpolateInputs" in w] == [
            "e1 (TypedEcho.fmu) cannot interpolate its inputs (canInterpolateInputs is false): its inputs keep a "
            "zero-order hold", "e2 (TypedEcho.fmu) cannot interpolate its inputs (canInterpolateInputs is false): "
            "its inputs keep a zero-order hold"]
        robot_alone = simulate(parse_scenario({**robot, "experiment": experiment,
                                               "record": {"variables": [f"{i}.{v}" for i, v in p2p.record]}}, None))
        typed_alone = simulate(with_overrides(typed, ordering=ordering))
        assert same(c[robot_alone.columns], robot_alone) and same(c[typed_alone.columns], typed_alone)


def test_a_held_real_input_next_to_typed_inputs_of_one_fmu(typed_fmus, tmp_path):
    """The plan for an FMU that can interpolate (a TypedEcho declared so) with Real and typed inputs
    under gauss-seidel, its source ahead: only its Real input gets derivatives and is set to y_k
    before its step (from the history) and to y_k+1 after it; its typed sets are as they were. A
    hold for a typed connection is refused in one line."""
    from robofmu.cosim.plan import Kind

    echo = edited(typed_fmus / "TypedEcho.fmu", tmp_path / "TypedEcho.fmu",
                  [('canInterpolateInputs="false"', 'canInterpolateInputs="true"')])
    data = {"fmus": {"c": {"fmu": str(typed_fmus / "TypedCounter.fmu")}, "e1": {"fmu": str(echo)}},
            "connections": CHAIN[:5], "experiment": {"stop": 0.3, "step": 0.1, "ordering": "gauss-seidel",
                                                     "hold": "interpolate"}}
    plan = GaussSeidel().plan(parse_scenario(data, None))
    x_in = plan.slot_names.index("c.level")
    before = plan.step[:plan.step.index(next(a for a in plan.step if a.kind == Kind.DO_STEP and a.instance == 1))]
    derivatives = [a for a in before if a.kind == Kind.SET_REAL_INPUT_DERIVATIVES]
    assert [(a.instance, a.vrs) for a in derivatives] == [(1, (1,))]            # x_in only (its vr 1 is a Real's)
    real_set = next(a for a in before if a.kind == Kind.SET_REAL and a.instance == 1)
    assert plan.slot_names[real_set.slots[0]] == "c.level (t_k - 0 H)" and real_set.slots[0] != x_in
    typed_sets = [a for a in before if a.instance == 1 and a.kind in (Kind.SET_INTEGER, Kind.SET_BOOLEAN,
                                                                      Kind.SET_STRING)]
    assert {plan.slot_names[s] for a in typed_sets for s in a.slots} == {"c.count", "c.even", "c.label", "c.mode"}
    assert plan.notes["signals"] == {"e1.x_in": "interpolate"}
    with pytest.raises(RobofmuError, match=r"holds.'c.count -> e1.n_in' = 'extrapolate': e1.n_in is of type Integer; "
                                           "holds apply to Real inputs only"):
        parse_scenario({**data, "holds": {"c.count -> e1.n_in": "extrapolate"}}, None)


@pytest.mark.parametrize("loop", ["c", "python"])
def test_outputs_only_the_record_reads_are_got_by_type_at_the_recorded_points(typed_fmus, loop):
    """record.every = 3 (issue 17: such outputs are got only when a point is recorded): the
    Integer, Boolean, String and Enumeration outputs with their own typed gets, the same values
    as every point recorded, and the last point."""
    from robofmu.cosim.plan import Kind

    every = counter(typed_fmus, stop=1.0)
    third = replace(every, record_every=3)
    plan = for_ordering(third.ordering).plan(third)
    assert {a.kind for a in plan.record} == {Kind.GET_REAL, Kind.GET_INTEGER, Kind.GET_BOOLEAN, Kind.GET_STRING}
    full, sampled = simulate(every, loop=loop), simulate(third, loop=loop)
    assert same(sampled, full.iloc[[0, 3, 6, 9, 10]].reset_index(drop=True))

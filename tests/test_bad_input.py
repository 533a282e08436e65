"""Bad input, tried systematically (issue 13): every command answers with its exit status and
one line on stderr naming the input and what was expected; no traceback; no file created or
changed at any output path (or anywhere in the working folder); no temporary file or folder
left. The commands run in-process (robofmu.cli.main), each in a fresh folder holding the bad
files, with a private temporary folder inside it; the whole folder is compared before and after."""
import os
import shutil
import stat
import tempfile
import textwrap
from pathlib import Path

import pytest

from robofmu.cli import main

REPO = Path(__file__).resolve().parent.parent
ROO = REPO / "scenarios" / "khelfi_p2p_roo.toml"
REFERENCE = REPO / "scenarios" / "reference" / "khelfi_p2p_roo.csv"
SCENARIO = ROO.read_text()


def _scenario(old: str, new: str) -> str:
    assert old in SCENARIO, old
    return SCENARIO.replace(old, new, 1)


def _zip(entries: dict[str, str]) -> bytes:
    import io
    import zipfile

    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for name, text in entries.items():
            archive.writestr(name, text)
    return buffer.getvalue()


def _metrics_without_observer() -> str:
    return "scenario,step\nx,0.1\n"


# the files every case finds in its folder
FILES = {
    "s.toml": SCENARIO,
    "bigint.toml": _scenario("Kp = [80.0, 100.0]", "Kp = [1" + "0" * 400 + ", 100.0]"),
    "stopinf.toml": _scenario("stop = 10.0", "stop = inf"),
    "startinf.toml": _scenario("start = 0.0", "start = -inf"),
    "tiny.toml": _scenario("step = 1e-3", "step = 1e-300"),
    "huge.toml": _scenario("stop = 10.0", "stop = 1e12"),
    "big_record.toml": _scenario("step = 1e-3", "step = 1e-6").replace("stop = 10.0", "stop = 1000.0"),
    "order.toml": _scenario('ordering = "gauss-seidel"', 'ordering = "gauss-seidel"\norder = ["plant", 1, "observer", '
                                                           '"controller"]'),
    "victim.toml": _scenario("[fmus.reference]", '[fmus."../../victim"]\nfmu = "Reference"\n\n[fmus.reference]'),
    "unconnected.toml": _scenario('    "controller.tau -> observer.tau",\n', ""),
    "set_connected.toml": _scenario('R2 = [1.0, 1.0]', 'R2 = [1.0, 1.0], q = [0.0, 0.0]'),
    "fmu_bad.toml": _scenario('fmu = "BN2DoF"', 'fmu = "bad.fmu"'),
    "fmu_nomd.toml": _scenario('fmu = "BN2DoF"', 'fmu = "nomd.fmu"'),
    "fmu_badxml.toml": _scenario('fmu = "BN2DoF"', 'fmu = "badxml.fmu"'),
    "ref.csv": REFERENCE.read_text(),
    "trunc.csv": "".join(REFERENCE.read_text().splitlines(keepends=True)[:101]),
    "onerow.csv": "".join(REFERENCE.read_text().splitlines(keepends=True)[:2]),
    "empty/metrics.csv": "",
    "nometrics/metrics.csv": _metrics_without_observer(),
    "afile": "not a folder\n",
    "header.csv": '"time","plant.q[1]"\n',
}
BINARY = {
    "notutf8.toml": b"\xff\xfe not text",
    "bad.fmu": b"not a zip",
    "nomd.fmu": _zip({"x": "y"}),
    "badxml.fmu": _zip({"modelDescription.xml": "<fmiModelDescription <"}),
}


def _unsorted() -> str:
    lines = REFERENCE.read_text().splitlines(keepends=True)
    return "".join([lines[0], lines[1], lines[3], lines[2]] + lines[4:])


def _missing_signal() -> str:
    lines = REFERENCE.read_text().splitlines()
    return "\n".join(",".join(line.split(",")[:1] + line.split(",")[2:]) for line in lines) + "\n"


FILES["unsorted.csv"] = _unsorted()
FILES["missing_signal.csv"] = _missing_signal()

R = "robofmu: error: "
RUN = ["run", "s.toml", "--stop", "0.01"]
# (id, argv, exit status, what stderr's one line says; for compare's verdicts (exit 1), stdout)
CASES = [
    # run: the scenario
    ("int too large for a double", ["run", "bigint.toml"], 2,
     "bigint.toml: fmus.controller.parameters.Kp: expected a finite number (within the range of a double)"),
    ("stop = inf", ["run", "stopinf.toml"], 2, "stopinf.toml: experiment.stop: expected a finite number of seconds"),
    ("start = -inf", ["run", "startinf.toml"], 2, "startinf.toml: experiment.start: expected a finite number"),
    ("a tiny step", ["run", "tiny.toml"], 2, "tiny.toml: 10 s in steps of 1e-300 s is 1e+301 steps, more than"),
    ("a huge stop", ["run", "huge.toml"], 2, "huge.toml: 1e+12 s in steps of 0.001 s is 1e+15 steps"),
    ("too much to record", ["run", "big_record.toml"], 2, "recorded points of 14 signals"),
    ("order with mixed types", ["run", "order.toml"], 2, "order.toml: experiment.order: expected every instance"),
    ("a scenario not UTF-8", ["run", "notutf8.toml"], 2, "notutf8.toml: not a UTF-8 text file (byte 0xff"),
    ("an FMU not a zip", ["run", "fmu_bad.toml"], 2, "fmu_bad.toml: fmus.plant.fmu: "),
    ("an FMU without modelDescription.xml", ["run", "fmu_nomd.toml"], 2, "nomd.fmu: not a readable FMU (KeyError"),
    ("an FMU with broken XML", ["run", "fmu_badxml.toml"], 2, "badxml.fmu: not a readable FMU (XMLSyntaxError"),
    ("an instance name that is a path", ["run", "victim.toml"], 2,
     "victim.toml: fmus.'../../victim': an instance name must be an identifier (ASCII letters, digits and _"),
    ("an unconnected input", ["run", "unconnected.toml"], 2,
     "inputs observer.tau[1], observer.tau[2] are not connected: connect them or give them a constant value"),
    ("a value for a connected input", ["run", "set_connected.toml"], 2,
     "fmus.observer.parameters: observer.q[1] is a connected input (plant.q[1] -> observer.q[1])"),
    ("--set of a connected input", [*RUN, "--set", "observer.tau=[1,1]"], 2,
     "--set observer.tau: observer.tau[1] is a connected input (controller.tau[1] -> observer.tau[1])"),
    ("--set of an unknown name", [*RUN, "--set", "observer.Nn=1"], 2,
     "--set observer.Nn: ReducedOrderObserver has no variable 'Nn' (did you mean N? parameters and inputs:"),
    ("--set of a rejected value", [*RUN, "--set", "observer.N=[5,-30]"], 2,
     "s.toml: observer: invalid parameter: N[1] = 5.0: the observer pole must be negative (21)"),
    ("--stop inf", [*RUN, "--stop", "inf"], 2, "--stop inf: expected a finite number of seconds"),
    ("--step nan", [*RUN, "--step", "nan"], 2, "experiment.step = nan: must be a positive number of seconds"),
    ("--every 0", [*RUN, "--every", "0"], 2, "--every 0: expected a whole number >= 1"),
    # run: the output
    ("--out ''", [*RUN, "--out", ""], 2, "--out '': expected a file name, or - for standard output"),
    ("--out a FIFO", [*RUN, "--out", "fifo"], 2, "--out fifo: is a FIFO (named pipe), not a regular file; left untouched"),
    ("--out a dangling link", [*RUN, "--out", "dangling.csv"], 2, "--out dangling.csv: a symbolic link to"),
    ("--out a link to a folder", [*RUN, "--out", "link_to_folder"], 2, "is a directory (through the link to"),
    ("--out a folder", [*RUN, "--out", "empty"], 2, "--out empty: is a directory, not a regular file"),
    ("--out a device", [*RUN, "--out", "{null}"], 2, ": is a character device, not a regular file; left untouched"),
    ("--out the scenario", [*RUN, "--out", "s.toml"], 2, "--out s.toml: is one of this run's inputs (s.toml)"),
    ("--out a hard link to the scenario", [*RUN, "--out", "hardlink.toml"], 2, "is one of this run's inputs (s.toml)"),
    ("--out an FMU", [*RUN, "--out", "{fmus}/BN2DoF.fmu"], 2, "BN2DoF.fmu: is one of this run's inputs"),
    ("--out under a file", [*RUN, "--out", "afile/r.csv"], 2, "--out afile/r.csv: "),
    # sweep
    ("sweep: a scenario not UTF-8", ["sweep", "notutf8.toml", "--steps", "1e-2", "--out", "sw"], 2,
     "notutf8.toml: not a UTF-8 text file"),
    ("sweep: --scheduler not an address", ["sweep", "s.toml", "--steps", "1e-2", "--stop", "0.1", "--out", "sw",
                                           "--scheduler", "notaurl"], 2,
     "--scheduler notaurl: not a scheduler address (missing port number"),
    ("sweep: --stop inf", ["sweep", "s.toml", "--steps", "1e-2", "--stop", "inf", "--out", "sw"], 2,
     "--stop inf: expected a finite number of seconds"),
    ("sweep: a tiny step", ["sweep", "s.toml", "--steps", "1e-300:1e-2:3", "--stop", "0.1", "--out", "sw"], 2,
     "s.toml: 0.1 s in steps of 1e-300 s is 1e+299 steps"),
    ("sweep: --workers 0", ["sweep", "s.toml", "--steps", "1e-2", "--stop", "0.1", "--out", "sw", "--workers", "0"], 2,
     "--workers 0: expected a whole number >= 1"),
    ("sweep: --out a file", ["sweep", "s.toml", "--steps", "1e-2", "--stop", "0.1", "--out", "afile"], 2,
     "--out afile: is a file, not a folder"),
    ("sweep: --vary an unknown name", ["sweep", "s.toml", "--steps", "1e-2", "--stop", "0.1", "--out", "sw",
                                       "--vary", "observer.Nx=1,2"], 2, "has no variable 'Nx' (did you mean N?"),
    ("sweep: too many steps", ["sweep", "s.toml", "--steps", "1e-3:1e-2:100000000", "--out", "sw"], 2,
     "--steps '1e-3:1e-2:100000000': 100000000 steps, more than a sweep takes (1000)"),
    ("sweep: --steps nonsense", ["sweep", "s.toml", "--steps", "a:b", "--out", "sw"], 2, "--steps 'a:b': expected"),
    # compare: bad input (2) and results that do not pass (1)
    ("compare: unsorted rows", ["compare", "unsorted.csv", "ref.csv"], 2,
     "unsorted.csv: time goes back at data row 3 (t = 0.01 s after 0.02 s): the rows must be sorted by time"),
    ("compare: a result that is not a CSV", ["compare", "bad.fmu", "ref.csv"], 2, "bad.fmu: "),
    ("compare: a header and no rows", ["compare", "header.csv", "ref.csv"], 2, "header.csv: a header and no rows"),
    ("compare: a missing file", ["compare", "nope.csv", "ref.csv"], 2, "nope.csv: result file not found"),
    ("compare: --rtol nan", ["compare", "ref.csv", "ref.csv", "--rtol", "nan"], 2, "--rtol nan: expected a finite"),
    ("compare: --signals not in the reference", ["compare", "ref.csv", "ref.csv", "--signals", "plant.x"], 2,
     "--signals: plant.x not in ref.csv"),
    ("compare: a truncated result", ["compare", "trunc.csv", "ref.csv"], 1,
     "out:NOT within tolerance: the result covers t = 0 to 0.99 s of the reference's 0 to 10 s"),
    ("compare: a one-row result", ["compare", "onerow.csv", "ref.csv"], 1,
     "out:NOT within tolerance: the result covers t = 0 to 0 s of the reference's 0 to 10 s"),
    ("compare: a signal missing from the result", ["compare", "missing_signal.csv", "ref.csv"], 1,
     "out:1 of 14 signals fail: plant.q[1]"),
    # plot
    ("plot: an unknown format", ["plot", "ref.csv", "--signals", "plant.q[1]", "--out", "a.xyz"], 2,
     "--out a.xyz: unknown figure format .xyz (expected one of"),
    ("plot: --out its input", ["plot", "ref.csv", "--signals", "plant.q[1]", "--out", "ref.csv"], 2,
     "--out ref.csv: is one of this run's inputs (ref.csv)"),
    ("plot: an unknown signal", ["plot", "ref.csv", "--signals", "plant.nope", "--out", "p.png"], 2,
     "ref.csv: no signal plant.nope"),
    ("plot: --out a FIFO", ["plot", "ref.csv", "--signals", "plant.q[1]", "--out", "fifo.png"], 2, "is a FIFO"),
    ("plot: a header and no rows", ["plot", "header.csv", "--signals", "plant.q[1]", "--out", "p.png"], 2,
     "header.csv: a header and no rows"),
    ("plot: a missing CSV", ["plot", "nope.csv", "--signals", "plant.q[1]", "--out", "p.png"], 2,
     "nope.csv: result file not found"),
    # report
    ("report: an empty metrics.csv", ["report", "empty"], 2, "empty/metrics.csv: not a metrics table"),
    ("report: not a sweep's metrics.csv", ["report", "nometrics"], 2,
     "nometrics/metrics.csv: no column observer, integrator"),
    ("report: no metrics.csv", ["report", "nope"], 2, "nope/metrics.csv: no metrics.csv"),
    # export-ssp
    ("export-ssp: not .ssp", ["export-ssp", "s.toml", "--out", "x.zip"], 2, "--out x.zip: an SSP archive must end in .ssp"),
    ("export-ssp: --out a FIFO", ["export-ssp", "s.toml", "--out", "fifo.ssp"], 2, "--out fifo.ssp: is a FIFO"),
    ("export-ssp: an instance name that is a path", ["export-ssp", "victim.toml", "--out", "v.ssp"], 2,
     "an instance name must be an identifier"),
    ("export-ssp: under a file", ["export-ssp", "s.toml", "--out", "afile/x.ssp"], 2, "--out afile/x.ssp: "),
    # build
    ("build: --fmus a device", ["build", "--fmus", "/dev/null"], 2, "--fmus /dev/null: is a character device, not a folder"),
    ("build: --fmus a file", ["build", "--fmus", "afile"], 2, "--fmus afile: is a file, not a folder"),
    ("build: an FMU's place is a folder", ["build", "--fmus", "blocked"], 2,
     "blocked/BN2DoF.fmu: is a directory, not a regular file; left untouched"),
]


def snapshot(root: Path) -> dict:
    """Every entry under root: its type, and for files their size and mtime, for links their
    target (a folder's mtime changes when a temporary entry came and went: not compared)."""
    found = {}
    for path in sorted(root.rglob("*")):
        info = path.lstat()
        kind = stat.S_IFMT(info.st_mode)
        found[str(path.relative_to(root))] = (kind, None if kind == stat.S_IFDIR else (info.st_size, info.st_mtime_ns),
                                              os.readlink(path) if path.is_symlink() else None)
    return found


@pytest.fixture
def folder(tmp_path, monkeypatch):
    for name, text in FILES.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    for name, data in BINARY.items():
        (tmp_path / name).write_bytes(data)
    os.mkfifo(tmp_path / "fifo")
    os.mkfifo(tmp_path / "fifo.png")
    os.mkfifo(tmp_path / "fifo.ssp")
    os.symlink(tmp_path / "gone.csv", tmp_path / "dangling.csv")
    os.symlink(tmp_path / "empty", tmp_path / "link_to_folder")
    os.link(tmp_path / "s.toml", tmp_path / "hardlink.toml")
    (tmp_path / "blocked" / "BN2DoF.fmu").mkdir(parents=True)
    (tmp_path / "tmp").mkdir()
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    return tmp_path


@pytest.mark.parametrize("argv, status, expected", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input(folder, fmu_dir, capsys, argv, status, expected):
    argv = [a.replace("{fmus}", str(fmu_dir)).replace("{null}", null_device(folder)) for a in argv]
    if argv[0] in ("run", "sweep", "export-ssp"):
        argv += ["--fmus", str(fmu_dir)]
    before, fmus_before = snapshot(folder), snapshot(fmu_dir)
    code = main(argv)
    out, err = capsys.readouterr()
    assert code == status, (out, err)
    assert "Traceback" not in err + out
    if expected.startswith("out:"):
        assert err == "" and expected[4:] in out, out
    else:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(R), err
        assert expected in lines[0], lines[0]
    assert snapshot(folder) == before               # nothing created, changed or left behind
    assert snapshot(fmu_dir) == fmus_before
    assert stat.S_ISCHR(os.stat(null_device(folder)).st_mode)


def null_device(folder: Path) -> str:
    """A character device to write to: as root a private node of the null device in the test's
    folder (code that replaced its output would destroy the system's /dev/null, as the issue saw
    happen), else /dev/null (which a non-root process cannot replace)."""
    if os.geteuid() != 0:
        return "/dev/null"
    node = folder / "null"
    if not node.exists():
        os.mknod(node, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
    return str(node)


def test_the_table_walks_every_command():
    commands = {argv[0] for _, argv, _, _ in CASES}
    assert {"run", "sweep", "compare", "plot", "report", "export-ssp", "build"} <= commands

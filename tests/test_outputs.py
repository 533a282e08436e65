"""Where results go (issue 13): through a symbolic link to its regular file, never over anything
else; standard output with --out -; default names that say what differs; no stale .FAILED.csv;
a failure still named when its partial result cannot be written; nothing left by a failed
write, with or without O_TMPFILE."""
import os
from pathlib import Path

import pandas as pd
import pytest

from robofmu import api
from robofmu.cli import main
from robofmu.cosim import atomic
from robofmu.errors import RobofmuError

REPO = Path(__file__).resolve().parent.parent
ROO = REPO / "scenarios" / "khelfi_p2p_roo.toml"


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("unnamed", [True, False], ids=["O_TMPFILE", "named temporary file"])
def test_replacing_follows_a_link_and_leaves_nothing_on_failure(tmp_path, monkeypatch, unnamed):
    if not unnamed:
        monkeypatch.setattr(atomic, "_unnamed", lambda folder: None)
    (tmp_path / "real").mkdir()
    target = tmp_path / "real" / "r.csv"
    target.write_text("old\n")
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    atomic.write_text(link, "new\n")
    assert link.is_symlink() and target.read_text() == "new\n"          # the link stays, its file is replaced
    assert sorted(p.name for p in (tmp_path / "real").iterdir()) == ["r.csv"]
    assert oct(target.stat().st_mode & 0o777) == oct(0o666 & ~_umask())
    with pytest.raises(ZeroDivisionError):
        with atomic.replacing(target) as tmp:
            tmp.write_text("half")
            1 / 0
    assert target.read_text() == "new\n" and sorted(p.name for p in (tmp_path / "real").iterdir()) == ["r.csv"]
    with pytest.raises(RobofmuError, match="is one of this run's inputs"):
        atomic.write_text(link, "x", inputs=[target])


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_a_killed_writers_named_temporary_file_is_removed_by_the_next_write(tmp_path, monkeypatch):
    monkeypatch.setattr(atomic, "_unnamed", lambda folder: None)
    monkeypatch.setattr(atomic, "STALE_SECONDS", 0.0)
    stale = tmp_path / ".r.csv.abc123.tmp"              # as a SIGKILL in the middle of a write leaves it
    stale.write_text("half")
    atomic.write_text(tmp_path / "r.csv", "whole\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.csv"]


def test_run_to_stdout_and_default_names_that_say_what_differs(fmu_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code, out, err = run(capsys, "run", ROO, "--stop", "0.01", "--out", "-", "--fmus", fmu_dir)
    assert code == 0 and out.startswith('"time","plant.q[1]"') and len(out.splitlines()) == 12
    assert "-> standard output (11 rows, 14 signals)" in err and not list(tmp_path.iterdir())
    written = []
    for extra in ([], ["--ordering", "jacobi"], ["--step", "2e-3"], ["--set", "observer.N=[-60,-60]"],
                  ["--ordering", "jacobi", "--set", "plant.q0[1]=1.5"]):
        code, out, err = run(capsys, "run", ROO, "--stop", "0.02", *extra, "--fmus", fmu_dir)
        assert code == 0, err
        written.append(out.split(" -> ")[1].split(" (")[0])
    assert written == ["results/khelfi_p2p_roo-stop0.02.csv", "results/khelfi_p2p_roo-jacobi-stop0.02.csv",
                       "results/khelfi_p2p_roo-H0.002-stop0.02.csv",
                       "results/khelfi_p2p_roo-stop0.02-observer.N=-60,-60.csv",
                       "results/khelfi_p2p_roo-jacobi-stop0.02-plant.q0_1=1.5.csv"]
    assert sorted(str(p) for p in Path("results").iterdir()) == sorted(written)      # none overwrote another
    assert api.default_result_path("khelfi_p2p_roo") == Path("results/khelfi_p2p_roo.csv")
    long = api.default_result_path("khelfi_p2p_roo", settings=[f"observer.N=[{-k},-30]" for k in range(30, 60)])
    assert len(long.name) < 60 and long.name.startswith("khelfi_p2p_roo-")


def test_a_successful_run_removes_an_older_failed_file(fmu_dir, tmp_path, capsys):
    out = tmp_path / "r.csv"
    code, _, err = run(capsys, "run", ROO, "--stop", "0.5", "--set", "controller.Kp=[1e9,1e9]",
                       "--set", "controller.Kv=[0,0]", "--out", out, "--fmus", fmu_dir)
    assert code == 2 and (tmp_path / "r.FAILED.csv").is_file()
    code, stdout, err = run(capsys, "run", ROO, "--stop", "0.01", "--out", out, "--fmus", fmu_dir)
    assert code == 0 and out.is_file() and not (tmp_path / "r.FAILED.csv").exists()
    assert "removed the older r.FAILED.csv" in stdout


def test_a_failure_is_named_also_when_its_partial_result_cannot_be_written(fmu_dir, tmp_path, capsys,
                                                                             monkeypatch):
    import robofmu.cosim.results as results

    real = results.write_result

    def full_disk(frame, path, inputs=()):
        if ".FAILED." in str(path):
            raise OSError(28, "No space left on device")
        return real(frame, path, inputs)

    monkeypatch.setattr(results, "write_result", full_disk)
    code, _, err = run(capsys, "run", ROO, "--stop", "0.5", "--set", "controller.Kp=[1e9,1e9]",
                       "--set", "controller.Kv=[0,0]", "--out", tmp_path / "r.csv", "--fmus", fmu_dir)
    line = err.strip()
    assert code == 2 and "\n" not in line
    assert "run failed: observer: fmi2DoStep failed" in line and "diverged" in line and " at t = " in line
    assert "could not be written to" in line and "No space left on device" in line          # and why no file
    assert list(tmp_path.iterdir()) == []


def test_record_every_keeps_the_last_point(fmu_dir):
    frame = api.run(ROO, stop=0.01, every=3, fmu_dir=fmu_dir, build=False)
    assert frame["time"].tolist() == pytest.approx([0.0, 0.003, 0.006, 0.009, 0.01])
    full = api.run(ROO, stop=0.01, fmu_dir=fmu_dir, build=False)
    pd.testing.assert_frame_equal(frame.iloc[-1:].reset_index(drop=True), full.iloc[-1:].reset_index(drop=True))

"""robofmu sweep: failures are rows, resume reuses finished runs, interrupts leave nothing
half-written, and the Dask path gives the same metrics as the local pool."""
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from robofmu.errors import RobofmuError
from robofmu.cosim.results import read_result
from robofmu.study.sweep import METRICS_FILE, parse_steps, parse_vary, plan, read_metrics, rounded_step, sweep

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
ROO = SCENARIOS / "khelfi_p2p_roo.toml"
# 6 runs of 1 s: euler at H = 0.05 diverges (the sampled loop's boundary is 0.036 s) at t = 0.45 s
ARGS = dict(steps=[2e-3, 1e-2, 5e-2], orderings=["jacobi"], vary={"observer.integrator": ["rk4", "euler"]},
            stop=1.0)
METRICS = ["rate", "rate_1", "floor", "settling_time", "iae", "tracking_rms", "divergence_time", "theory_rho"]


def test_parse_steps_and_vary():
    assert parse_steps("1e-4:1e-2:3") == pytest.approx([1e-4, 1e-3, 1e-2])
    assert parse_steps("1e-3,2e-3") == [1e-3, 2e-3]
    assert parse_steps("5e-3") == [5e-3]
    for bad in ("1e-3:", "a,b", "-1e-3", "1e-3:1e-2:0"):
        with pytest.raises(RobofmuError, match="--steps"):
            parse_steps(bad)
    assert parse_vary("observer.integrator=rk4,euler") == ("observer.integrator", ["rk4", "euler"])
    assert parse_vary("observer.N=[-30,-30],[-60,-60]") == ("observer.N", [[-30, -30], [-60, -60]])
    assert rounded_step(1.3e-4, 10.0) == pytest.approx(10.0 / 76923)
    assert rounded_step(0.03, 1.0) == pytest.approx(1 / 33)


@pytest.fixture(scope="module")
def pooled(fmu_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep_pool")
    lines = []
    result = sweep([ROO], out=out, workers=2, fmu_dir=fmu_dir, log=lines.append, **ARGS)
    return out, result, lines


def test_a_diverging_run_is_a_row_with_its_reason(pooled):
    out, result, lines = pooled
    assert (result.executed, result.reused, result.failed) == (6, 0, 1)
    m = read_metrics(out)
    assert len(m) == 6
    failed = m[m["status"] != "ok"]
    assert len(failed) == 1
    row = failed.iloc[0]
    assert (row["integrator"], row["step"], row["status"], bool(row["diverged"])) == ("euler", 0.05, "failed", True)
    assert "diverged" in row["reason"] and 0.3 < row["divergence_time"] < 1.0
    assert row["theory_rho"] > 1                       # the sampled loop predicts it
    # a divergence is stability data: counted in the summary, not logged as a failure
    assert lines == []
    assert result.counts() == {"converged": 5, "diverged": 1, "failed": 0, "error": 0}
    assert result.summary().startswith("6 runs: 5 converged, 1 diverged (expected beyond the stability "
                                       "boundary), 0 failed, 0 errors (6 executed, 0 reused")
    assert "wall_time" not in m.columns and "host" not in m.columns     # the machine's: in runs/timings.csv
    timings = pd.read_csv(out / "runs" / "timings.csv")
    assert timings["key"].tolist() == m["key"].tolist() and (timings["wall_time"] > 0).all()
    partial = read_result(out / row["run_csv"])
    assert row["run_csv"].endswith(".FAILED.csv") and partial["time"].iloc[-1] <= row["divergence_time"] + 1e-9
    ok = m[m["status"] == "ok"]
    assert not ok["diverged"].any()
    for _, r in ok.iterrows():                         # real, finished runs with their metrics
        frame = read_result(out / r["run_csv"])
        assert frame["time"].iloc[-1] == pytest.approx(1.0) and len(frame) == round(1.0 / r["step"]) + 1
        assert r["floor"] > 0 and r["iae"] > 0 and r["theory_floor"] > 0
    # the reduced-order observer's hold bias: gauss-seidel was not swept, jacobi over-estimates
    assert (ok["theory_bias"][ok["integrator"] == "rk4"] > 0).all()


def test_rerun_reuses_finished_runs_and_resumes(pooled, fmu_dir, tmp_path):
    out, first, _ = pooled
    again = sweep([ROO], out=out, workers=2, fmu_dir=fmu_dir, log=lambda line: None, **ARGS)
    assert (again.executed, again.reused) == (0, 6)
    # an interrupted sweep: copy the folder and drop one finished run's row
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    m = read_metrics(copy)
    dropped = m[m["status"] == "ok"].iloc[0]
    (copy / "runs" / f"{dropped['key']}.json").unlink()
    resumed = sweep([ROO], out=copy, workers=1, fmu_dir=fmu_dir, log=lambda line: None, **ARGS)
    assert (resumed.executed, resumed.reused) == (1, 5)
    assert read_metrics(copy)[METRICS].equals(read_metrics(out)[METRICS])
    # a changed override is a different run
    other = sweep([ROO], out=copy, workers=1, fmu_dir=fmu_dir, log=lambda line: None,
                  **{**ARGS, "steps": [1e-2], "vary": {"observer.integrator": ["rk4"]},
                     "orderings": ["gauss-seidel"]})
    assert other.executed == 1 and len(read_metrics(copy)) == 1


def test_interrupt_leaves_nothing_half_written(fmu_dir, tmp_path):
    def interrupt(row):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sweep([ROO], out=tmp_path, workers=1, fmu_dir=fmu_dir, on_run=interrupt,
              **{**ARGS, "vary": {"observer.integrator": ["euler"]}, "steps": [5e-2, 2e-3, 1e-2]})
    leftovers = [p.name for p in tmp_path.rglob("*") if p.name.endswith((".tmp", ".part"))]
    assert leftovers == []
    m = read_metrics(tmp_path)
    assert len(m) == 1 and m["status"].iloc[0] == "failed"      # the run that finished, complete
    for path in (tmp_path / "runs").glob("*.json"):
        json.loads(path.read_text())
    for path in (tmp_path / "runs").glob("*-*.csv"):       # the run CSVs (not timings.csv)
        read_result(path)
    resumed = sweep([ROO], out=tmp_path, workers=1, fmu_dir=fmu_dir, log=lambda line: None,
                    **{**ARGS, "vary": {"observer.integrator": ["euler"]}, "steps": [5e-2, 2e-3, 1e-2]})
    assert (resumed.executed, resumed.reused) == (2, 1)


def test_dask_cluster_gives_the_same_metrics_as_the_pool(pooled, fmu_dir, tmp_path):
    distributed = pytest.importorskip("distributed")
    out, _, _ = pooled
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        result = sweep([ROO], out=tmp_path, scheduler=cluster.scheduler_address, fmu_dir=fmu_dir,
                       log=lambda line: None, **ARGS)
    assert (result.executed, result.failed) == (6, 1)
    pool, dask = read_metrics(out), read_metrics(tmp_path)
    assert pool["key"].tolist() == dask["key"].tolist()
    assert pool["status"].tolist() == dask["status"].tolist()
    pd.testing.assert_frame_equal(pool[METRICS], dask[METRICS], rtol=1e-12)
    pool_hosts, dask_hosts = (pd.read_csv(o / "runs" / "timings.csv")["host"].dropna() for o in (out, tmp_path))
    hosts = {h.split(":")[-1] for h in dask_hosts}
    assert len(hosts) >= 1 and not (hosts & {h.split(":")[-1] for h in pool_hosts})
    for (_, a), (_, b) in zip(pool.iterrows(), dask.iterrows()):
        if a["status"] == "ok":
            fa, fb = read_result(out / a["run_csv"]), read_result(tmp_path / b["run_csv"])
            assert np.array_equal(fa.to_numpy(), fb.to_numpy())


def test_report_of_a_sweep(pooled, tmp_path):
    from robofmu.study.report import write_report

    out, _, _ = pooled
    paths = write_report(out, tmp_path)
    names = {p.name for p in paths}
    assert {"report.md", "summary.csv", "rate_vs_H.png", "floor_vs_H.png", "stability.png",
            "error_vs_time.png"} <= names
    text = (tmp_path / "report.md").read_text()
    assert "Largest stable step" in text
    verdicts = {line.split(":")[0]: line.rsplit(": ", 1)[1] for line in text.splitlines() if line.startswith("- ")}
    # the measured boundary of the Euler observer (stable at 10 ms, diverged at 50 ms) brackets
    # the predicted 36 ms, and the floors agree with the hold-bias prediction
    assert verdicts == {"- stability, roo N=-30, rk4, jacobi, zero-order": "**agrees** (the prediction lies between them)",
                        "- floor, roo N=-30, rk4, jacobi, zero-order": "**agrees**",
                        "- stability, roo N=-30, euler, jacobi, zero-order": "**agrees** (the prediction lies between them)",
                        "- floor, roo N=-30, euler, jacobi, zero-order": "**agrees**"}
    summary = pd.read_csv(tmp_path / "summary.csv")
    euler = summary[summary["integrator"] == "euler"].iloc[0]
    assert euler["largest_stable_step"] == pytest.approx(1e-2) and euler["first_diverged_step"] == pytest.approx(5e-2)
    assert 1e-2 < euler["predicted_boundary"] < 5e-2


def test_report_of_a_vdc_sweep_with_the_vdc_observers_theory(fmu_dir, tmp_path):
    """The VDC observer offers its blocks and its joint observer's bias and error dynamics
    (robomodels.vdc_study): the report predicts its rate (the slower joint pole) and the sampled
    loop's stability boundary, linearized at rest at the reference's start, and says what diverged."""
    from robofmu.study.report import write_report

    lines = []
    result = sweep([SCENARIOS / "humaloja_vdc2.toml"], steps=[2e-3, 5e-2], orderings=["gauss-seidel"],
                   vary={"observer.integrator": ["rk4", "euler"]}, stop=0.5, out=tmp_path / "vdc",
                   workers=2, fmu_dir=fmu_dir, log=lines.append)
    assert (result.executed, result.failed) == (4, 1)  # euler at 50 ms diverges
    # rk4 at 50 ms does not fail but its error grows: a divergence too (metrics.divergence)
    # the one line: the run starts outside Theorem 6.3's region (41) (tests/test_start_warnings.py)
    assert [line.split(" (41)")[0] for line in lines] == [
        "robofmu sweep: warning: humaloja_vdc2 starts outside Theorem 6.3's guaranteed region"]
    assert result.counts() == {"converged": 2, "diverged": 2, "failed": 0, "error": 0}
    write_report(tmp_path / "vdc", tmp_path / "report")
    text = (tmp_path / "report" / "report.md").read_text()
    assert "| vdc ell=200 L_B=200 | euler | gauss-seidel | per-connection | 0.002 | 0.05 |" in text
    # measured 2 ms stable, 50 ms diverged; predicted 17.5 ms (rk4; 24 ms when the observers had the
    # plant's F*, tau_a and P, before issue 16) and 3.8 ms (euler; 3.4 ms before) between them
    for integrator in ("rk4", "euler"):
        assert (f"- stability, vdc ell=200 L_B=200, {integrator}, gauss-seidel, per-connection: predicted boundary "
                in text)
    assert text.count("**agrees** (the prediction lies between them)") == 2
    summary = pd.read_csv(tmp_path / "report" / "summary.csv").set_index("integrator")
    assert summary.loc["rk4", "predicted_boundary"] == pytest.approx(0.0175, rel=0.01)
    assert summary.loc["euler", "predicted_boundary"] == pytest.approx(0.00382, rel=0.01)
    assert summary.loc["rk4", "rate_1_smallest_step"] == pytest.approx(summary.loc["rk4", "predicted_fitted_rate"], rel=0.02)
    assert "| vdc ell=200 L_B=200 | euler | gauss-seidel | per-connection | 0.05 | plant: fmi2DoStep failed" in text


def test_a_run_is_reused_only_while_its_fmus_compute_the_same(fmu_dir, tmp_path):
    """The key holds each FMU's content hash (its manifest digest): rebuilding the same sources
    gives other bytes (GUID, zip times) but the same runs; a changed model is a new run (issue 13)."""
    import shutil

    from robofmu.build import build_all, build_fmu, model_sources
    from robofmu.build.sources import ModelSource

    fmus = tmp_path / "fmus"
    shutil.copytree(fmu_dir, fmus)
    args = dict(steps=[5e-2], orderings=["jacobi"], stop=0.2, out=tmp_path / "sweep", workers=1, fmu_dir=fmus,
                log=lambda line: None)
    assert sweep([ROO], **args).executed == 1
    observer = next(s for s in model_sources() if s.name == "ReducedOrderObserver")
    before = (fmus / "ReducedOrderObserver.fmu").read_bytes()
    build_all(fmus, sources=[observer])                                   # the same sources, rebuilt
    assert (fmus / "ReducedOrderObserver.fmu").read_bytes() != before
    again = sweep([ROO], **args)
    assert (again.executed, again.reused) == (0, 1)
    changed = tmp_path / "src" / "observer" / "reduced_order.py"         # the same model, one line more
    changed.parent.mkdir(parents=True)
    changed.write_text(observer.path.read_text() + "\n# a changed model\n")
    built = build_fmu(ModelSource("observer", changed), tmp_path / "src", shim_so=None)
    shutil.move(built, fmus / "ReducedOrderObserver.fmu")
    rerun = sweep([ROO], **args)
    assert (rerun.executed, rerun.reused) == (1, 0)
    assert rerun.rows[0]["key"] != again.rows[0]["key"]


def test_the_same_sweep_writes_the_same_bytes(pooled, fmu_dir, tmp_path):
    """metrics.csv and the report depend on what the runs compute only, not on the machine or the
    time (issue 13: a rerun of a committed study reproduces it byte for byte)."""
    from robofmu.study.report import write_report

    out, _, _ = pooled
    again = tmp_path / "again"
    sweep([ROO], out=again, workers=1, fmu_dir=fmu_dir, log=lambda line: None, **ARGS)
    assert (again / "metrics.csv").read_bytes() == (out / "metrics.csv").read_bytes()
    reports = [write_report(folder, tmp_path / f"report_{k}") for k, folder in enumerate((out, again))]
    for a, b in zip(*reports):
        assert a.name == b.name and a.read_bytes() == b.read_bytes(), a.name


def test_a_sweep_across_holds_and_its_report(fmu_dir, tmp_path):
    """--hold: one more dimension (interpolate is left out under jacobi, with one note); the rows
    name their hold and the theory follows it; the report groups by hold and tests the paper's
    claim per hold (reduced-order / high-gain theta = 30: about half)."""
    from robofmu.study.report import write_report

    lines = []
    result = sweep([SCENARIOS / "khelfi_p2p_roo.toml", SCENARIOS / "khelfi_p2p_hgo30.toml"], steps=[1e-3],
                   orderings=["jacobi", "gauss-seidel"], holds=["zero-order", "interpolate"], stop=1.0,
                   out=tmp_path / "holds", workers=2, fmu_dir=fmu_dir, log=lines.append)
    assert result.executed == 6 and result.failed == 0
    assert lines == ["robofmu sweep: note: hold interpolate under jacobi is extrapolation (no source has stepped "
                     "when its target steps): left out for khelfi_p2p_hgo30, khelfi_p2p_roo"]
    m = pd.read_csv(tmp_path / "holds" / METRICS_FILE)
    roo = m[m["kind"] == "roo"].set_index(["ordering", "hold"])
    assert set(roo.index) == {("jacobi", "zero-order"), ("gauss-seidel", "zero-order"), ("gauss-seidel", "interpolate")}
    # the zero-order rows are the runs of a sweep without --hold (same key), the theory follows the hold
    own = plan([SCENARIOS / "khelfi_p2p_roo.toml"], [1e-3], ["gauss-seidel"], stop=1.0, fmu_dir=fmu_dir)[0]
    assert roo.loc[("gauss-seidel", "zero-order"), "key"] == own[0].key
    assert roo.loc[("gauss-seidel", "interpolate"), "theory_bias"] == 0.0
    assert roo.loc[("gauss-seidel", "interpolate"), "theory_bias_accel"] == pytest.approx(-30 * 1e-6 / 12, rel=1e-3)
    assert roo.loc[("gauss-seidel", "interpolate"), "floor"] < 0.01 * roo.loc[("gauss-seidel", "zero-order"), "floor"]
    write_report(tmp_path / "holds", tmp_path / "report")
    text = (tmp_path / "report" / "report.md").read_text()
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in text.splitlines()
             if line.startswith("| roo N=-30 / hgo theta=30 | rk4 | gauss-seidel")]
    assert {c[3]: c[-1] for c in cells} == {"zero-order": "**fails** (claim 0.5)", "interpolate": "**holds** (claim 0.5)"}
    assert (tmp_path / "report" / "figures" / "claim_vs_H.png").stat().st_size > 10_000

"""robofmu compare (issue 13): a result passes only when it has every signal of the reference
over the reference's whole time range; the verdict counts and names what fails; max_rel is not
1e308 where the reference is 0."""
from pathlib import Path

import numpy as np
import pytest

from robofmu import api
from robofmu.cli import main
from robofmu.cosim.results import read_result

REFERENCE = Path(__file__).resolve().parent.parent / "scenarios" / "reference" / "khelfi_p2p_roo.csv"


@pytest.fixture(scope="module")
def reference():
    return read_result(REFERENCE)


def test_a_result_must_cover_the_reference(reference):
    half = reference[reference["time"] <= 5.0]
    comparison = api.compare(half, reference)
    assert not comparison.within and comparison.failing == []         # every signal agrees where both are
    assert comparison.compared_range == (0.0, 5.0) and comparison.reference_range == (0.0, 10.0)
    assert api.compare(half, reference, allow_partial=True).within
    assert not api.compare(reference.iloc[:1], reference).within      # one row covers t = 0 only
    assert api.compare(reference, half).within                        # a longer result covers a shorter reference


def test_a_signal_missing_from_the_result_fails_by_name(reference, tmp_path, capsys):
    result = reference.drop(columns=["observer.dq_hat[2]"])
    comparison = api.compare(result, reference)
    assert comparison.failing == ["observer.dq_hat[2]"] and not comparison.within
    assert comparison.table.loc["observer.dq_hat[2]", "problem"] == "missing from result"
    assert api.compare(result, reference, signals=["plant.q[1]"]).within   # unless not asked for


def test_the_verdict_counts_the_failing_signals(reference, tmp_path, capsys):
    shifted = reference.copy()
    for name in ("plant.q[1]", "plant.q[2]", "observer.q_hat[1]"):
        shifted[name] = shifted[name] + 1e-3
    shifted.to_csv(tmp_path / "shifted.csv", index=False)
    assert main(["compare", str(tmp_path / "shifted.csv"), str(REFERENCE)]) == 1
    out = capsys.readouterr().out
    assert "NOT within tolerance (atol = 1e-09, rtol = 1e-06): 3 of 14 signals fail: plant.q[1], plant.q[2], " \
           "observer.q_hat[1]" in out
    assert main(["compare", str(tmp_path / "shifted.csv"), str(REFERENCE), "--atol", "2e-3"]) == 0
    assert "within tolerance (atol = 0.002, rtol = 1e-06) for all 14 signals over t = 0 to 10 s" in capsys.readouterr().out


def test_max_rel_is_taken_where_the_reference_is_not_zero(reference):
    shifted = reference.copy()
    shifted["reference.q_ref[1]"] += 1e-3           # the set-point is 0 throughout
    shifted["plant.q[1]"] *= 1.0 + 1e-4
    table = api.compare(shifted, reference).table
    assert np.isnan(table.loc["reference.q_ref[1]", "max_rel"]) and table.loc["reference.q_ref[1]", "max_abs"] == \
        pytest.approx(1e-3)
    assert table.loc["plant.q[1]", "max_rel"] == pytest.approx(1e-4, rel=1e-6)
    assert table["max_rel"].max() < 1e300

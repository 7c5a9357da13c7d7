"""The held-out device evaluation (forestgen.firmware.replay.FOLDS / held_out, forestgen.study.judgesweep):
fit, judge and score on disjoint strides; a fold whose fit stride is rejected scores the base."""

from __future__ import annotations

import json

import numpy as np
import pytest

from forestgen.device import personalise as P
from forestgen.firmware.replay import FOLDS, held_out
from forestgen.study import judgesweep

SUBJECT = "2014001"


@pytest.fixture(scope="module")
def base():
    return P.held_out_base(SUBJECT)[0]  # 10 trees depth 6, the subject left out


def test_every_fold_fits_judges_and_scores_disjoint_strides():
    seen = set()
    for f in FOLDS:
        assert f.walk[:2] == (f.fit, f.fit) and set(f.walk[2:]) == {f.judge}  # arm, fit, judge x 3, end
        assert f.fit != f.judge and f.fit[0] == f.judge[0]  # the judge: the other leg at the fit's speed
        assert {c for c, _ in f.scored} == {"C4", "C5"} - {f.fit[0]} and len(set(f.scored)) == 2
        assert f.fit not in f.scored and f.judge not in f.scored
        seen.add(f.fit)
    assert len(seen) == 4  # every stride is the fit stride of one fold


def test_a_fold_scores_the_confirmed_update_on_strides_it_never_saw(base):
    f = FOLDS[0]
    res = held_out(base, SUBJECT, f, bound_pct=100)
    assert res["c_equals_python"] and res["fitted_on_fit"] and res["confirmed"] and len(res["segments"]) == 1
    strides = res["stream"].strides()
    first_install = next(k for k, e in res["events"] if e == "installed")
    assert strides[2].start <= first_install < strides[3].start  # the fit stride's cycle was the one fitted
    scored, judged = res["scored"], res["judged"]
    trial = [k.split("/")[1] for k in scored.keys]  # subject/trial/side, the trial "C5_01"
    assert [k.split("/")[2] for k in scored.keys] == ["r", "l"] and all(t.startswith(f.scored[0][0]) for t in trial)
    assert len(judged.keys) == 1 and judged.keys[0].split("/")[1].startswith(f.judge[0])
    assert judged.keys[0].endswith("/" + f.judge[1])
    assert not np.array_equal(scored.device, scored.base)  # the update runs on the scored strides
    assert np.abs(scored.device - scored.base).max() <= res["config"].delta * 2.0**-base.leaf_frac_bits + 1e-12
    rows = judgesweep.stride_scores(scored)
    assert len(rows) == 2 and all({"base_r2", "device_r2", "device_work_abs_error", "deviation"} <= set(r) for r in rows)


def test_a_rejected_fit_stride_is_no_held_out_update(base):
    """Every cycle rejected by the base-fit gate: nothing fitted, the device keeps the base on every stride."""
    res = held_out(base, SUBJECT, FOLDS[1], r2_min_q15=32768)
    assert not res["fitted_on_fit"] and not res["confirmed"] and res["segments"] == []
    assert np.array_equal(res["scored"].device, res["scored"].base)


def test_the_sweep_writes_its_report(tmp_path):
    assert judgesweep.main(["--subjects", SUBJECT, "--settings", "normative (defaults)", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "heldout.json").read_text())
    assert report["settings"] == ["normative (defaults)"] and len(report["rows"]) == len(FOLDS)
    text = (tmp_path / "heldout.md").read_text()
    assert "| normative (defaults) |" in text and "| yes |" in text  # C == Python on every fold

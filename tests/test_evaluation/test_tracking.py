"""``lcd eval tracking`` on the synthetic scene: a run of frames held out of the map, tracked and scored."""

from __future__ import annotations

import json

import pytest

from lcd.cli import main as cli_main
from lcd.evaluation.common import DEFAULT_BASELINE, EvalError
from lcd.evaluation.tracking import evaluate_tracking


def test_the_held_out_run_is_tracked_and_scored(synthetic_scan, tmp_path):
    out = tmp_path / "eval"
    cli_main(["eval", "tracking", "--scan", str(synthetic_scan), "--model", str(DEFAULT_BASELINE), "--frames", "6:14", "--exclude", "1",
              "--submap-voxel", "0.4", "--out", str(out), "--quiet"])  # fmt: skip
    r = json.loads((out / "tracking.json").read_text())
    assert [row["frame"] for row in r["rows"]] == list(range(6, 14))
    held = set(range(5, 15))
    assert not held & {f for s in r["submaps"] for f in s["keyframes"]}
    assert all(len(s["bounds"]) == 2 for s in r["submaps"])
    s = r["summary"]
    assert s["frames"] == 8 and s["with_pose"] == 8 and s["within_0.1m_5deg"] == 1.0
    assert r["rows"][0]["state"] == "relocalized" and s["relocalizations_after_first"] == 0 and s["jumps"] == 0
    assert s["ate_rmse_m"] < 0.02 and s["ms_p50"] > 0 and s["fps"] > 0


def test_exception(synthetic_scan):
    with pytest.raises(EvalError, match="consecutive frames"):
        evaluate_tracking(synthetic_scan, DEFAULT_BASELINE, "5:6")
    with pytest.raises(EvalError, match="unknown settings"):
        evaluate_tracking(synthetic_scan, DEFAULT_BASELINE, "5:9", conf={"voxel": 0.1})

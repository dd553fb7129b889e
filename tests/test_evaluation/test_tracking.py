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
    assert all(len(row["true_pose"]) == 4 for row in r["rows"])
    for plot in ("errors", "trajectory"):  # next to the JSON: tracking-<plot>.png
        assert (out / f"tracking-{plot}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def run(synthetic_scan, out, *flags) -> dict:
    cli_main(["eval", "tracking", "--scan", str(synthetic_scan), "--model", str(DEFAULT_BASELINE), "--frames", "6:14", "--exclude", "1",
              "--submap-voxel", "0.4", "--out", str(out), "--quiet", *flags])  # fmt: skip
    return json.loads((out / "tracking.json").read_text())


def test_frames_with_depth_are_tracked_by_icp(synthetic_scan, tmp_path):
    """Keyframe submaps keep their clouds: the first frame relocalizes on features, the rest track by colored ICP."""
    r = run(synthetic_scan, tmp_path / "kf", "--depth")
    assert r["conf"]["depth"] and not r["conf"]["clouds_only"]
    assert r["rows"][0]["state"] == "relocalized" and all(row["state"] == "tracking" and row["fitness"] >= 0.5 for row in r["rows"][1:])
    assert r["summary"]["within_0.1m_5deg"] == 1.0 and r["summary"]["jumps"] == 0


def test_bare_clouds_report_no_wrong_pose(synthetic_scan, tmp_path):
    """Bare clouds and an untrained model on a room of planes: registration may find nothing, but never a wrong pose."""
    r = run(synthetic_scan, tmp_path / "bare", "--depth", "--clouds-only")
    assert r["conf"]["clouds_only"] and not any("cameras" in s for s in r["submaps"])
    s = r["summary"]
    assert s["within_0.1m_5deg"] == s["with_pose"] / s["frames"]  # every pose reported is a right one
    assert all(row["reason"] != "ok" for row in r["rows"] if row["pose"] is None)


def test_exception(synthetic_scan):
    with pytest.raises(EvalError, match="consecutive frames"):
        evaluate_tracking(synthetic_scan, DEFAULT_BASELINE, "5:6")
    with pytest.raises(EvalError, match="unknown settings"):
        evaluate_tracking(synthetic_scan, DEFAULT_BASELINE, "5:9", conf={"voxel": 0.1})

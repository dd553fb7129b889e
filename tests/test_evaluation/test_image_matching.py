"""Tests for lcd.evaluation.image_matching on the synthetic scene (exact depth and poses)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lcd.cli import main as cli_main
from lcd.geometry import backproject_pixels, transform
from lcd.patches import image_boxes
from lcd.scans import open_scan
from lcd.evaluation.image_matching import (
    detect_keypoints,
    evaluate_image_matching,
    frame_pairs,
    ground_truth_matches,
    match_precision,
    orb_describer,
    reproject,
    sift_describer,
    table,
)
from lcd.evaluation.common import DEFAULT_BASELINE, EvalError

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def scan(synthetic_scan):
    return open_scan(synthetic_scan)


@pytest.fixture(scope="module")
def pair(scan):
    """Frames 4 and 7 of the sweep (about 0.4 m apart) with their keypoints."""
    fa, fb = scan.frame(4), scan.frame(7)
    return fa, fb, detect_keypoints(fa), detect_keypoints(fb)


def world_describer(frame, kps):
    """Ground-truth descriptor: the keypoint's world point (from depth and pose)."""
    return transform(frame.pose, backproject_pixels(kps.uv, kps.depth, frame.intrinsics)).astype(np.float32)


def random_describer(frame, kps):
    return np.random.default_rng(frame.index).normal(size=(len(kps), 16)).astype(np.float32)


class TestDetectKeypoints:
    def test_every_method_can_describe(self, pair):
        fa, _, ka, _ = pair
        assert 100 < len(ka) <= 1000
        assert (ka.depth > 0).all()
        _, ok = image_boxes(ka.uv, (fa.intrinsics.height, fa.intrinsics.width), ka.depth, fa.intrinsics)
        assert ok.all()
        assert sift_describer()(fa, ka).shape == (len(ka), 128)
        bits = orb_describer()(fa, ka)
        assert bits.shape == (len(ka), 256) and set(np.unique(bits)) <= {0.0, 1.0}


class TestReproject:
    def test_identity(self, pair):
        fa, _, ka, _ = pair
        np.testing.assert_allclose(reproject(fa, fa, ka), ka.uv, atol=1e-6)


class TestMatchPrecision:
    def test_ground_truth_matcher_scores_one(self, pair):
        fa, fb, ka, kb = pair
        uv_ab = reproject(fa, fb, ka)
        gt = ground_truth_matches(uv_ab, kb.uv)
        correct, total = match_precision(uv_ab, kb.uv, gt)
        assert total > 50 and correct == total

    def test_random_matcher_is_low(self, pair):
        fa, fb, ka, kb = pair
        rng = np.random.default_rng(0)
        m = np.stack([np.arange(len(ka)), rng.integers(0, len(kb), len(ka))], axis=1)
        correct, total = match_precision(reproject(fa, fb, ka), kb.uv, m)
        assert total == len(ka) and correct / total < 0.02

    def test_nan_is_wrong(self):
        assert match_precision(np.full((1, 2), np.nan), np.zeros((1, 2)), np.array([[0, 0]])) == (0, 1)
        assert match_precision(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2))) == (0, 0)


class TestFramePairs:
    def test_cardinality(self):
        valid = np.ones(100, bool)
        pairs = frame_pairs(valid, slice(50, 100), (10, 30), 5)
        assert [len(p) for p in pairs.values()] == [5, 5]
        assert all(b - a == g and 50 <= a and b < 100 for g, ps in pairs.items() for a, b in ps)

    def test_skips_invalid_poses(self):
        valid = np.ones(20, bool)
        valid[5] = False
        assert all(5 not in p for p in frame_pairs(valid, None, (2,), 100)[2])

    def test_exception(self):
        with pytest.raises(EvalError, match="no frame pair 30 frames apart"):
            frame_pairs(np.ones(20, bool), None, (30,), 5)


class TestEvaluateImageMatching:
    def test_perfect_and_random(self, synthetic_scan):
        methods = {"world": world_describer, "world-1cm": world_describer, "random": random_describer}
        # world points within 1 cm: a ground-truth matcher (keypoints without a counterpart in b find none)
        r = evaluate_image_matching(synthetic_scan, methods=methods, match_options={"world-1cm": {"max_distance": 0.01}}, gaps=(2, 4), pairs_per_gap=2)
        for g in ("2", "4"):
            res = r["gaps"][g]["methods"]
            assert res["world-1cm"]["matches"] > 50 and res["world-1cm"]["precision"] == 1.0
            # plain mutual NN also pairs keypoints whose counterpart was not detected in b
            assert 0.7 < res["world"]["precision"] < 1.0
            assert res["random"]["precision"] < 0.05
        assert r["order"] == list(methods) and "random" in table(r)

    def test_exception(self, synthetic_scan):
        with pytest.raises(EvalError, match="nothing to evaluate"):
            evaluate_image_matching(synthetic_scan, gaps=(2,))


class TestCli:
    def test_smoke(self, synthetic_scan, tmp_path):
        out = tmp_path / "eval"
        cli_main(["eval", "image-matching", "--scan", str(synthetic_scan), "--model", str(DEFAULT_BASELINE), "--out", str(out),
                  "--frames", "0:20", "--gaps", "2", "4", "--pairs-per-gap", "2", "--max-keypoints", "300"])  # fmt: skip
        r = json.loads((out / "image_matching.json").read_text())
        assert r["order"] == ["lcd-d256-untrained", "sift", "orb"] and list(r["gaps"]) == ["2", "4"]
        assert r["thresholds_px"] == [3.0, 5.0, 10.0]
        for m in r["gaps"]["2"]["methods"].values():
            assert m["matches"] > 0 and 0.0 <= m["precision"] <= 1.0
            assert m["precision"] == m["precision_at"]["3"] <= m["precision_at"]["5"] <= m["precision_at"]["10"]
        assert (out / "image_matching.png").read_bytes()[:8] == PNG

    def test_bad_gap(self, synthetic_scan, tmp_path):
        with pytest.raises(SystemExit, match="no frame pair 30 frames apart"):
            cli_main(["eval", "image-matching", "--scan", str(synthetic_scan), "--model", str(DEFAULT_BASELINE), "--out", str(tmp_path), "--gaps", "30"])

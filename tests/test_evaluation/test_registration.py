"""Tests for lcd.evaluation.registration on fragments of the synthetic scan."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lcd.cli import main as cli_main
from lcd.geometry import transform
from lcd.registration import make_fragments, relative_pose, select_keypoints
from lcd.scans import open_scan
from lcd.evaluation.registration import evaluate_pair, evaluate_registration, fpfh_describer, fragment_pairs, lcd_describer, table
from lcd.evaluation.common import DEFAULT_BASELINE, EvalError, load_encoders, write_json
from lcd.patches import CloudPatcher

PNG = b"\x89PNG\r\n\x1a\n"
# 4 fragments of 5 frames (every 2nd fused) and 150 keypoints each keep the LCD encoder's work at 600 patches
SMALL = {"frames": "0:20", "fragment_frames": 5, "frame_stride": 2, "depth_stride": 2, "max_keypoints": 150, "max_iterations": 20_000}


def perfect(fragment, keypoints):
    """The keypoint's world position: matching it is matching by ground truth."""
    return transform(fragment.pose, fragment.points[keypoints]).astype(np.float32)


def random_descriptor(fragment, keypoints):
    return np.random.default_rng(fragment.index).normal(size=(len(keypoints), 32)).astype(np.float32)


@pytest.fixture(scope="module")
def result(synthetic_scan):
    return evaluate_registration(synthetic_scan, DEFAULT_BASELINE, methods={"perfect": perfect, "random": random_descriptor}, **SMALL)


@pytest.fixture(scope="module")
def fragments(synthetic_scan):
    return make_fragments(open_scan(synthetic_scan), slice(0, 10), fragment_frames=5, frame_stride=2, depth_stride=2)


class TestEvaluateRegistration:
    def test_perfect_scores_one(self, result):
        m = result["methods"]["perfect"]
        assert m["registration_recall"] == 1.0 and m["feature_match_recall"] == 1.0
        # matched keypoints are neighbouring samples of the surface, a few cm apart, not the same points
        assert m["median_rotation_error_deg"] < 2.0 and m["median_translation_error_m"] < 0.05
        assert all(p["rmse"] < 0.1 for p in m["per_pair"])  # the identity is >= 0.2 m off (next test)

    def test_random_near_chance(self, result):
        m = result["methods"]["random"]
        assert m["feature_match_recall"] <= 0.25 and m["mean_inlier_ratio"] < 0.05

    def test_methods_pairs_and_fragments(self, result):
        assert result["order"] == ["lcd-d256-untrained", "fpfh", "perfect", "random"]
        assert [f["frames"] for f in result["fragments"]] == [[0, 4], [5, 9], [10, 14], [15, 19]]
        assert all(f["keypoints"] == 150 for f in result["fragments"])
        n = len(result["pairs"])
        assert result["candidate_pairs"] == 6 and n >= 3
        assert all(p["overlap"] >= 0.3 for p in result["pairs"])
        # the fragments are far enough apart that the identity registers none of them
        assert all(p["identity_rmse"] >= 0.2 for p in result["pairs"])
        for name in ("lcd-d256-untrained", "fpfh"):
            m = result["methods"][name]
            assert len(m["per_pair"]) == n and 0.0 <= m["registration_recall"] <= 1.0 and 0.0 <= m["feature_match_recall"] <= 1.0
            assert m["registered"] == sum(p["rmse"] < 0.2 for p in m["per_pair"])
        assert result["methods"]["fpfh"]["descriptor_dim"] == 33 and result["methods"]["lcd-d256-untrained"]["descriptor_dim"] == 256

    def test_json_and_table(self, result, tmp_path):
        back = json.loads(write_json(tmp_path / "r.json", result).read_text())
        assert back["methods"]["perfect"]["registration_recall"] == 1.0
        lines = table(result).splitlines()
        assert lines[0].split()[:2] == ["method", "RR"] and lines[4].split()[:2] == ["perfect", "1.000"]

    def test_exception(self, synthetic_scan):
        with pytest.raises(EvalError, match="at least 2 fragments"):
            evaluate_registration(synthetic_scan, None, frames="0:20", fragment_frames=15)
        with pytest.raises(EvalError, match="nothing to evaluate"):
            evaluate_registration(synthetic_scan, None, fpfh=False)


class TestFragmentPairs:
    def test_overlapping_pair(self, fragments):
        pairs, candidates = fragment_pairs(fragments, 0.3, 0.05)
        assert candidates == 1 and [(p["i"], p["j"], p["consecutive"]) for p in pairs] == [(0, 1, True)]
        assert fragment_pairs(fragments, 0.99, 0.05)[0] == []


class TestEvaluatePair:
    def test_perfect_descriptors_register(self, fragments):
        a, b = fragments
        ka, kb = (select_keypoints(f, 200, np.random.default_rng(f.index)) for f in fragments)
        r = evaluate_pair(a, b, ka, kb, perfect(a, ka), perfect(b, kb))
        assert r["registered"] and r["rmse"] < 0.05
        # the inlier ratio is the share of source keypoints with a target keypoint within tau1 (200 of ~5000 points are sparse)
        d = np.linalg.norm(transform(relative_pose(a, b), a.points[ka])[:, None] - b.points[kb][None], axis=2).min(1)
        assert r["inlier_ratio"] == pytest.approx((d < 0.1).mean()) and r["inlier_ratio"] > 0.05
        np.testing.assert_allclose(r["transform"], relative_pose(a, b), atol=0.05)


class TestDescribers:
    def test_shapes(self, fragments):
        f = fragments[0]
        kp = select_keypoints(f, 20, np.random.default_rng(0))
        z = lcd_describer(DEFAULT_BASELINE)(f, kp)
        assert z.shape == (20, 256) and z.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(z, axis=1), 1.0, atol=1e-4)
        h = fpfh_describer()(f, kp)
        assert h.shape == (20, 33) and (h >= 0).all()

    def test_world_axes(self, fragments):
        # world axes: each patch cut in the world's axes as seen from the fragment, the same cut as CloudPatcher with that rotation
        f = fragments[1]
        kp = select_keypoints(f, 20, np.random.default_rng(0))
        world = lcd_describer(DEFAULT_BASELINE, axes="world")(f, kp)
        enc = load_encoders(DEFAULT_BASELINE)
        patches, valid = CloudPatcher(f.cloud).patches(f.points[kp], np.random.default_rng([0, f.index]), axes=f.pose[:3, :3].T)
        expected = enc.points(patches)
        expected[~valid] = 0.0
        np.testing.assert_allclose(world, expected, atol=1e-5)
        assert not np.allclose(world, lcd_describer(DEFAULT_BASELINE)(f, kp), atol=1e-3)  # the fragment's own axes differ
        with pytest.raises(EvalError, match="patch axes"):
            lcd_describer(DEFAULT_BASELINE, axes="gravity")


class TestCli:
    def test_smoke(self, synthetic_scan, tmp_path):
        out = tmp_path / "eval"
        cli_main(["eval", "registration", "--scan", str(synthetic_scan), "--model", str(DEFAULT_BASELINE), "--out", str(out), "--frames", "0:10",
                  "--fragment-frames", "5", "--frame-stride", "2", "--max-keypoints", "60", "--max-iterations", "5000"])  # fmt: skip
        r = json.loads((out / "registration.json").read_text())
        assert r["frames"] == "0:10" and r["order"] == ["lcd-d256-untrained", "fpfh"] and len(r["pairs"]) == 1
        assert r["settings"]["max_keypoints"] == 60 and r["settings"]["depth_stride"] == 2
        assert (out / "registration.png").read_bytes()[:8] == PNG
        assert (out / "registration-recall.png").read_bytes()[:8] == PNG and (out / "registration-errors.png").read_bytes()[:8] == PNG

    def test_bad_input(self, synthetic_scan, tmp_path):
        with pytest.raises(SystemExit, match="lcd eval registration: "):
            cli_main(["eval", "registration", "--scan", str(tmp_path / "missing"), "--model", str(DEFAULT_BASELINE), "--out", str(tmp_path)])
        with pytest.raises(SystemExit, match="lcd eval registration: need at least 2 fragments"):
            cli_main(["eval", "registration", "--scan", str(synthetic_scan), "--model", str(DEFAULT_BASELINE), "--out", str(tmp_path), "--fragment-frames", "50"])

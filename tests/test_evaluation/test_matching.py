"""Tests for lcd.evaluation.matching on the synthetic scene's correspondences."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lcd.cli import main as cli_main
from lcd.evaluation.matching import (
    centred,
    colour_histograms,
    evaluate_matching,
    histogram_describer,
    load_correspondences,
    score_descriptors,
    table,
)
from lcd.evaluation.common import DEFAULT_BASELINE, EvalError

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def data(synthetic_h5):
    return load_correspondences(synthetic_h5)


def perfect(images, points):
    """One-hot of the correspondence index: every pair's two descriptors coincide, all others are sqrt(2) apart."""
    z = np.eye(len(images), dtype=np.float32)
    return z, z.copy()


def random_describer(seed):
    def describe(images, points):
        rng = np.random.default_rng(seed)
        return rng.normal(size=(len(images), 32)), rng.normal(size=(len(points), 32))

    return describe


def bundle_alias(tmp_path, name="lcd-d256-copy"):
    """A second bundle folder that points at the untrained graphs (absolute paths), so the baseline is a different folder."""
    card = json.loads((DEFAULT_BASELINE / "model.json").read_text())
    for entry in card["files"].values():
        entry["path"] = str(DEFAULT_BASELINE / entry["path"])
    card["name"] = name
    (tmp_path / name).mkdir()
    (tmp_path / name / "model.json").write_text(json.dumps(card))
    return tmp_path / name


class TestEvaluateMatching:
    def test_perfect_scores_one(self, data):
        r = evaluate_matching(data=data, methods={"perfect": perfect}, pool_sizes=(16, 64), pools=5)
        m = r["methods"]["perfect"]
        assert m["top1_2d3d"] == {"16": 1.0, "64": 1.0} and m["top1_3d2d"] == {"16": 1.0, "64": 1.0}
        assert m["fpr95"] == 0.0 and m["ap"] == {"16": 1.0, "64": 1.0}

    def test_random_is_chance(self, data):
        # 64 pairs are few: average ten random descriptor sets (50 pools of 16 each) to get near chance, 1/16
        r = evaluate_matching(data=data, methods={f"random-{s}": random_describer(s) for s in range(10)}, pool_sizes=(16,), pools=50)
        scores = r["methods"].values()
        assert abs(np.mean([m["top1_2d3d"]["16"] for m in scores]) - 1 / 16) < 0.025
        assert abs(np.mean([m["top1_3d2d"]["16"] for m in scores]) - 1 / 16) < 0.025
        # the 95% quantile of only 64 positives sits a little low (about the 61st of 65 order-statistic gaps)
        assert np.mean([m["fpr95"] for m in scores]) == pytest.approx(0.95, abs=0.05)

    def test_model_baseline_and_histogram(self, data, tmp_path):
        r = evaluate_matching(model=bundle_alias(tmp_path), data=data, pool_sizes=(16, 32), pools=3)
        assert r["order"] == ["lcd-d256-copy", "lcd-d256-untrained", "colour-histogram-64"]
        assert [r["methods"][n]["kind"] for n in r["order"]] == ["model", "baseline", "hand-crafted"]
        # the copy and the baseline run the same graphs, so their scores agree
        assert r["methods"]["lcd-d256-copy"]["top1_2d3d"] == r["methods"]["lcd-d256-untrained"]["top1_2d3d"]
        # colours of the two domains agree on the synthetic scene, so the histograms beat chance by far
        assert r["methods"]["colour-histogram-64"]["top1_2d3d"]["32"] > 0.3
        assert "2D->3D@16" in table(r) and "colour-histogram-64" in table(r)

    def test_centred_removes_each_domains_offset(self, data):
        """Descriptors that differ between the domains by one room-wide offset come out the same once centred."""
        base = np.random.default_rng(5).normal(size=(len(data["images"]), 32))
        offset = np.random.default_rng(6).normal(size=32) * 3.0

        z2, z3 = centred(lambda images, points: (base, base + offset))(data["images"], data["points"])
        np.testing.assert_allclose(z2, z3, atol=1e-6)
        expected = (base - base.mean(axis=0)) / np.linalg.norm(base - base.mean(axis=0), axis=1, keepdims=True)
        np.testing.assert_allclose(z2, expected, atol=1e-6)
        assert z2.dtype == np.float32

    def test_centre_adds_the_models_centred_row(self, data, tmp_path):
        r = evaluate_matching(model=bundle_alias(tmp_path), baseline_model=None, data=data, pool_sizes=(16,), pools=2, centre=True)
        assert r["order"] == ["lcd-d256-copy", "lcd-d256-copy, centred per domain", "colour-histogram-64"]

    def test_skips_pools_larger_than_data(self, data):
        r = evaluate_matching(data=data, methods={"perfect": perfect}, pool_sizes=(16, 1024), pools=2)
        m = r["methods"]["perfect"]
        assert m["top1_2d3d"]["1024"] is None and m["pr"]["1024"] is None and m["ap"]["16"] == 1.0
        assert r["pairs"] == len(data["images"])

    def test_exception(self, data):
        with pytest.raises(EvalError, match="nothing to evaluate"):
            evaluate_matching(data=data)
        with pytest.raises(EvalError, match="scan folder or data"):
            evaluate_matching(methods={"perfect": perfect})


class TestScoreDescriptors:
    def test_exception(self):
        with pytest.raises(EvalError, match=r"\(N, D\)"):
            score_descriptors(np.zeros((4, 3)), np.zeros((4, 2)))


class TestColourHistograms:
    def test_unit_and_one_hot(self):
        rgb = np.zeros((2, 10, 3))
        rgb[1] = 0.99
        h = colour_histograms(rgb, bins=4)
        assert h.shape == (2, 64)
        assert h[0, 0] == 1.0 and h[1, 63] == 1.0 and np.allclose(np.linalg.norm(h, axis=1), 1)

    def test_same_colours_same_descriptor(self):
        rng = np.random.default_rng(0)
        colours = rng.random((3, 4096, 3)).astype(np.float32)
        images, points = colours.reshape(3, 64, 64, 3), np.concatenate([np.zeros((3, 4096, 3), np.float32), colours], axis=2)
        z2, z3 = histogram_describer(4)(images, points[:, :1024])
        z2b, _ = histogram_describer(4)(images[:, :16], points)  # 16 rows x 64 = the first 1024 colours
        np.testing.assert_allclose(z2b, z3, atol=1e-6)
        assert z2.shape == (3, 64)

    def test_exception(self):
        with pytest.raises(EvalError, match=r"\(N, P, 3\)"):
            colour_histograms(np.zeros((2, 3)))


class TestCli:
    def test_smoke(self, synthetic_scan, tmp_path):
        out = tmp_path / "eval"
        cli_main(["eval", "matching", "--scan", str(synthetic_scan), "--model", str(DEFAULT_BASELINE), "--out", str(out),
                  "--pairs", "64", "--pool-sizes", "16", "32", "--pools", "3", "--workers", "1", "--frames", "0:20"])  # fmt: skip
        r = json.loads((out / "matching.json").read_text())
        assert r["pairs"] == 64 and r["frames"] == "0:20" and r["order"] == ["lcd-d256-untrained", "colour-histogram-64"]
        assert 0.0 <= r["methods"]["lcd-d256-untrained"]["top1_2d3d"]["32"] <= 1.0
        assert (out / "matching_pr.png").read_bytes()[:8] == PNG
        assert (r["pairing"], r["min_distance"]) == ("cross-view", 0.5)

    def test_same_frame_pairs(self, synthetic_scan, tmp_path):
        out = tmp_path / "eval"
        cli_main(["eval", "matching", "--scan", str(synthetic_scan), "--model", str(DEFAULT_BASELINE), "--out", str(out), "--pairing", "same-frame",
                  "--pairs", "32", "--pool-sizes", "16", "--pools", "2", "--workers", "1", "--frames", "0:20"])  # fmt: skip
        r = json.loads((out / "matching.json").read_text())
        assert r["pairing"] == "same-frame" and r["min_distance"] is None and r["pairs"] == 32

    def test_bad_scan(self, tmp_path):
        with pytest.raises(SystemExit, match="lcd eval matching: "):
            cli_main(["eval", "matching", "--scan", str(tmp_path / "missing"), "--model", str(DEFAULT_BASELINE), "--out", str(tmp_path)])

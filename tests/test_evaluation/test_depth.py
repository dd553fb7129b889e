"""Tests for lcd.evaluation.depth on the synthetic scene (exact depth and poses)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lcd.cli import main as cli_main
from lcd.depth import plan_depth_patches, sample_sparse
from lcd.evaluation.depth import LcdDepth, evaluate_depth, oracle_clouds, plot_depth, table
from lcd.evaluation.common import DEFAULT_BASELINE, EvalError

PNG = b"\x89PNG\r\n\x1a\n"
SMALL = {"queries": 2, "samples": 400, "grid": 20}


@pytest.fixture(scope="module")
def plan(synthetic_scene):
    f = synthetic_scene.frame(4)
    uv, z = sample_sparse(f.depth, 400, seed=0)
    return f, plan_depth_patches(f.color, uv, z, f.intrinsics, grid=12)


class TestLcdDepth:
    def test_zeros_where_invalid(self, plan):
        _, p = plan
        clouds = LcdDepth(DEFAULT_BASELINE).decode(p)
        assert clouds.shape == (len(p), 1024, 6)
        assert not clouds[~p.valid].any() and np.abs(clouds[p.valid]).sum(axis=(1, 2)).min() > 0


class TestOracleClouds:
    def test_patches_around_centres(self, plan):
        f, p = plan
        clouds, ok = oracle_clouds(f, p)
        assert ok[p.valid].mean() > 0.9 and not ok[~p.valid].any()
        # normalised by the radius and centred on a measured surface point: inside the unit cube, the centre among them
        assert np.abs(clouds[ok, :, :3]).max() <= 1.0 + 1e-5
        assert np.linalg.norm(clouds[ok, :, :3], axis=2).min(axis=1).max() < 0.05


class TestEvaluateDepth:
    def test_oracle_and_interpolation(self, synthetic_scan):
        r = evaluate_depth(synthetic_scan, conf=SMALL)
        assert r["order"] == ["oracle-patches", "nearest", "linear"] and len(r["per_frame"]) == 2
        o, lin = r["methods"]["oracle-patches"], r["methods"]["linear"]
        # the scene's depth is exact: true patches on sample-snapped centres reproduce it where they land
        assert o["rel"] < 0.01 and o["delta1"] > 0.99 and o["coverage"] > 0.6
        assert lin["delta1"] > 0.9 and lin["coverage"] == 1.0 and lin["rel"] > o["rel"]
        assert "oracle-patches" in table(r)

    def test_model_and_plot(self, synthetic_scan, tmp_path):
        r = evaluate_depth(synthetic_scan, DEFAULT_BASELINE, conf={"queries": 1, "samples": 200, "grid": 8}, oracle=False, plot_frame=7)
        assert r["order"] == ["lcd", "nearest", "linear", "nearest@lcd-pixels", "linear@lcd-pixels"]
        assert [f["frame"] for f in r["per_frame"]] == [0, 7] and r["plot"]["frame"] == 7
        m = r["methods"]["lcd"]
        assert 0.0 < m["coverage"] < 1.0 and 0.0 <= m["delta1"] <= 1.0
        assert r["methods"]["linear@lcd-pixels"]["pixels"] == m["pixels"]
        assert plot_depth(r, tmp_path / "d.png").read_bytes()[:8] == PNG

    def test_exception(self, synthetic_scan):
        with pytest.raises(EvalError, match="unknown settings"):
            evaluate_depth(synthetic_scan, conf={"voxel": 1})
        with pytest.raises(EvalError, match="plot frame 99"):
            evaluate_depth(synthetic_scan, conf=SMALL, plot_frame=99)


class TestCli:
    def test_smoke(self, synthetic_scan, tmp_path):
        out = tmp_path / "eval"
        cli_main(["eval", "depth", "--scan", str(synthetic_scan), "--model", str(DEFAULT_BASELINE), "--out", str(out), "--frames", "0:20",
                  "--queries", "1", "--samples", "300", "--grid", "8"])  # fmt: skip
        r = json.loads((out / "depth.json").read_text())
        assert r["frames"] == "0:20" and r["order"][:4] == ["lcd", "oracle-patches", "nearest", "linear"]
        assert r["methods"]["linear"]["delta1"] > 0.9 and r["plot_frame"] == 0 and "plot" not in r
        assert (out / "depth_frame.png").read_bytes()[:8] == PNG

    def test_bad_scan(self, tmp_path):
        with pytest.raises(SystemExit, match="lcd eval depth: "):
            cli_main(["eval", "depth", "--scan", str(tmp_path / "missing"), "--model", str(DEFAULT_BASELINE), "--out", str(tmp_path)])

"""Tests for lcd.evaluation.localization on the synthetic scene (exact depth and poses)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lcd.cli import main as cli_main
from lcd.scans import open_scan
from lcd.evaluation.localization import (
    Described,
    build_map,
    confs,
    evaluate_localization,
    fixed_patch_px,
    localize_query,
    map_axes,
    map_frames_for,
    oracle_method,
    query_frames,
    sift_map_method,
    summarize,
    table,
    voxel_downsample,
)
from lcd.evaluation.common import DEFAULT_BASELINE, EvalError

PNG = b"\x89PNG\r\n\x1a\n"
# small maps: three frames of the 20-frame sweep; 10 cm keypoints (8 px at 2.5 m is 8 cm: the oracle needs them that dense)
SMALL = {"queries": 2, "map_frames": 8, "exclude": 1, "map_stride": 2, "cloud_stride": 4, "keypoint_voxel": 0.1, "max_keypoints": 300}


@pytest.fixture(scope="module")
def scan(synthetic_scan):
    return open_scan(synthetic_scan)


@pytest.fixture(scope="module")
def small_map(scan):
    conf = {**confs["default"], **SMALL}
    return build_map(scan, map_frames_for(10, np.arange(20), 8, 1, 2), conf), conf


def random_method(query, mp):
    """Random 2D and 3D descriptors on real keypoints: matches are chance."""
    rng = np.random.default_rng(query.index)
    uv = rng.uniform([0, 0], [query.intrinsics.width - 1, query.intrinsics.height - 1], (300, 2))
    return Described(uv, rng.normal(size=(300, 16)), mp.keypoints, rng.normal(size=(len(mp.keypoints), 16)))


class TestVoxelDownsample:
    def test_means_per_voxel(self):
        cloud = np.array([[0.01, 0.01, 0.01, 0.2, 0.2, 0.2], [0.03, 0.03, 0.03, 0.4, 0.4, 0.4], [0.51, 0.0, 0.0, 1.0, 0.0, 0.0]])
        out = voxel_downsample(cloud, 0.1)
        assert out.shape == (2, 6) and out.dtype == np.float32
        np.testing.assert_allclose(out[0], [0.02, 0.02, 0.02, 0.3, 0.3, 0.3], atol=1e-6)
        np.testing.assert_allclose(out[1], cloud[2], atol=1e-6)

    def test_exception(self):
        with pytest.raises(EvalError, match=r"\(M, 6\)"):
            voxel_downsample(np.zeros((3, 3)), 0.1)


class TestMapFramesFor:
    def test_window_excludes_the_query_neighbourhood(self):
        allowed = np.arange(100, 200)
        frames = map_frames_for(150, allowed, 50, 10, 3)
        assert frames and all(125 <= i < 175 and abs(i - 150) > 10 for i in frames)
        assert np.diff(frames).min() >= 3

    def test_window_shifts_inside_the_range(self):
        frames = map_frames_for(101, np.arange(100, 200), 50, 5, 1)
        assert min(frames) >= 100 and max(frames) == 149 and len(frames) == 50 - 7

    def test_exception(self):
        with pytest.raises(EvalError, match="map_stride"):
            map_frames_for(5, np.arange(10), 5, 1, 0)


class TestQueryFrames:
    def test_evenly_spaced_valid(self):
        valid = np.ones(100, bool)
        valid[50] = False
        q = query_frames(valid, slice(40, 61), 3)
        assert q == [40, 51, 60] or (len(q) == 3 and 50 not in q and q[0] == 40 and q[-1] == 60)

    def test_exception(self):
        with pytest.raises(EvalError, match="finite pose"):
            query_frames(np.zeros(10, bool), None, 3)


class TestBuildMap:
    def test_world_cloud_and_keypoints(self, small_map, synthetic_scene):
        mp, _ = small_map
        assert mp.frames == [6, 8, 12]
        assert mp.cloud.shape[1] == 6 and len(mp.keypoints) > 50
        lo, hi = synthetic_scene.room
        assert (mp.cloud[:, :3] >= lo - 0.01).all() and (mp.cloud[:, :3] <= hi + 0.01).all()
        assert 1.5 < mp.nominal_depth < 4.0

    def test_exception(self, scan):
        with pytest.raises(EvalError, match="at least one frame"):
            build_map(scan, [], confs["default"])


class TestFixedPatchPx:
    def test_training_footprint_at_the_image_centre(self, scan):
        # f = 249.6 px, 2 m: 2 * 0.15 * 249.6 / 1.85 = 40.5 px, rounded out to whole pixels
        assert 40 <= fixed_patch_px(scan.intrinsics, 2.0) <= 43
        assert fixed_patch_px(scan.intrinsics, 1.0) > fixed_patch_px(scan.intrinsics, 2.0)


class TestLocalizeQuery:
    def test_baselines_localize(self, scan, small_map):
        mp, conf = small_map
        query = scan.frame(10)
        for method in (oracle_method(conf), sift_map_method(conf)):
            r = localize_query(query, mp, method, conf)
            assert r["success"] and r["translation_m"] < 0.05 and r["rotation_deg"] < 2.0
            assert r["match_precision"] > 0.8 and r["inliers"] >= conf["min_inliers"]

    def test_random_fails(self, scan, small_map):
        mp, conf = small_map
        r = localize_query(scan.frame(10), mp, random_method, conf)
        assert r["match_precision"] < 0.1
        assert not r["success"] or r["translation_m"] > 0.25


class TestSummarize:
    def test_failures_count_as_infinite(self):
        rows = [
            {"rotation_deg": 1.0, "translation_m": 0.01, "matches": 10, "inliers": 8, "match_precision": 0.5, "seconds": 1.0},
            {"rotation_deg": 20.0, "translation_m": 0.3, "matches": 10, "inliers": 8, "match_precision": 0.5, "seconds": 1.0},
            {"rotation_deg": None, "translation_m": None, "matches": 0, "inliers": 0, "match_precision": None, "seconds": 1.0},
        ]
        s = summarize(rows, ((0.25, 10.0),))
        assert s["localized"] == {"0.25m_10deg": pytest.approx(1 / 3)} and s["pose_found"] == pytest.approx(2 / 3)
        assert s["median_translation_m"] == 0.3 and s["median_translation_m_found"] == pytest.approx(0.155)
        assert summarize(rows[1:], ((0.25, 10.0),))["median_rotation_deg"] is None  # half failed: the median is infinite


class TestEvaluateLocalization:
    def test_methods(self, synthetic_scan):
        methods = {"oracle": oracle_method({**confs["default"], **SMALL}), "random": random_method}
        r = evaluate_localization(synthetic_scan, methods=methods, conf=SMALL)
        assert r["order"] == ["oracle", "random"] and len(r["queries"]) == 2
        assert r["methods"]["oracle"]["localized"]["0.25m_10deg"] == 1.0
        assert r["methods"]["random"]["localized"]["0.05m_5deg"] == 0.0
        assert all(q["frame"] not in q["map_frames"] for q in r["queries"])
        assert "oracle" in table(r)

    def test_query_range(self, synthetic_scan):
        """Queries from one range (frames lcd adapt never used), maps from all the frames around them."""
        r = evaluate_localization(synthetic_scan, methods={"random": random_method}, conf=SMALL, query_range="16:20")
        assert [q["frame"] for q in r["queries"]] == [16, 19]
        assert all(q["map_frames"] and min(q["map_frames"]) < 16 for q in r["queries"])

    def test_exception(self, synthetic_scan):
        with pytest.raises(EvalError, match="nothing to evaluate"):
            evaluate_localization(synthetic_scan, conf=SMALL)
        with pytest.raises(EvalError, match="unknown settings"):
            evaluate_localization(synthetic_scan, methods={"r": random_method}, conf={"queries": 1, "voxel": 0.1})


class TestCli:
    def test_smoke(self, synthetic_scan, tmp_path):
        out = tmp_path / "eval"
        cli_main(["eval", "localization", "--scan", str(synthetic_scan), "--model", str(DEFAULT_BASELINE), "--out", str(out), "--frames", "0:20",
                  "--queries", "1", "--map-frames", "8", "--exclude", "1", "--map-stride", "2", "--keypoint-voxel", "0.4",
                  "--max-keypoints", "200"])  # fmt: skip
        r = json.loads((out / "localization.json").read_text())
        assert r["order"] == ["lcd-d256-untrained", "sift-map", "oracle"] and r["frames"] == "0:20"
        # 40 cm keypoints keep the model's 3D encoding cheap; too coarse for the oracle, not for sift-map
        assert r["methods"]["sift-map"]["localized"]["0.25m_10deg"] == 1.0
        lcd = r["queries"][0]["methods"]["lcd-d256-untrained"]
        assert lcd["keypoints_2d"] > 0 and lcd["keypoints_3d"] > 0
        assert 0.0 <= r["methods"]["lcd-d256-untrained"]["localized"]["0.25m_10deg"] <= 1.0
        assert (out / "localization_cdf.png").read_bytes()[:8] == PNG
        assert r["conf"]["scales"] == [0.7, 1.0, 1.4]  # the service's footprints
        # one footprint: a third of the 2D rows at most
        cli_main(["eval", "localization", "--scan", str(synthetic_scan), "--model", str(DEFAULT_BASELINE), "--out", str(out / "one"), "--frames", "0:20",
                  "--queries", "1", "--map-frames", "8", "--exclude", "1", "--map-stride", "2", "--keypoint-voxel", "0.4",
                  "--max-keypoints", "200", "--scales", "1", "--no-baselines"])  # fmt: skip
        one = json.loads((out / "one" / "localization.json").read_text())
        assert one["conf"]["scales"] == [1.0] and 3 * one["queries"][0]["methods"]["lcd-d256-untrained"]["keypoints_2d"] >= lcd["keypoints_2d"]
        with pytest.raises(SystemExit, match="--scales: scales must be"):
            cli_main(["eval", "localization", "--scan", str(synthetic_scan), "--model", str(DEFAULT_BASELINE), "--out", str(out), "--scales", "1,1"])

    def test_bad_scan(self, tmp_path):
        with pytest.raises(SystemExit, match="lcd eval localization: "):
            cli_main(["eval", "localization", "--scan", str(tmp_path / "missing"), "--model", str(DEFAULT_BASELINE), "--out", str(tmp_path)])


def run_protocol(protocol: str, scan, out, result: str) -> dict:
    """``lcd eval localization --protocol ...`` on the synthetic scan: 2 queries +-1 frame, submaps of 6 frames."""
    cli_main(["eval", "localization", "--protocol", protocol, "--scan", str(scan), "--model", str(DEFAULT_BASELINE), "--out", str(out),
              "--queries", "2", "--exclude", "1", "--submap-frames", "6", "--overlap", "2", "--keyframe-stride", "2", "--candidates", "2",
              "--submap-voxel", "0.4", "--quiet"])  # fmt: skip
    return json.loads((out / result).read_text())


class TestRetrievalProtocol:
    def test_the_services_pipeline_localizes_held_out_frames(self, synthetic_scan, tmp_path):
        out = tmp_path / "eval"
        r = run_protocol("retrieval", synthetic_scan, out, "relocalization.json")
        assert r["order"] == ["auto", "features", "lcd", "features (oracle retrieval)", "lcd (oracle retrieval)"]
        held = {f for q in r["queries"] for f in range(q["frame"] - 1, q["frame"] + 2)}
        assert not held & {f for s in r["submaps"] for f in s["keyframes"]} and len(r["submaps"]) >= 2
        for name in ("auto", "features", "features (oracle retrieval)"):
            assert r["methods"][name]["localized"]["0.25m_10deg"] == 1.0, name
        assert all(q["methods"]["auto"]["method"] == "features" for q in r["queries"])
        assert all(len(q["retrieved"]) == 2 for q in r["queries"]) and 0.0 <= r["retrieval"]["recall@1"] <= 1.0
        assert (out / "relocalization_cdf.png").read_bytes()[:8] == PNG and (out / "relocalization-retrieval.png").read_bytes()[:8] == PNG

    def test_exception(self, synthetic_scan):
        from lcd.evaluation.relocalization import evaluate_relocalization

        with pytest.raises(EvalError, match="no frame is left for the map"):
            evaluate_relocalization(synthetic_scan, DEFAULT_BASELINE, conf={"queries": 2, "exclude": 10})
        with pytest.raises(EvalError, match="unknown settings"):
            evaluate_relocalization(synthetic_scan, DEFAULT_BASELINE, conf={"voxel": 0.1})


class TestRGBDCloudsProtocol:
    def test_depth_frames_against_bare_clouds(self, synthetic_scan, tmp_path):
        r = run_protocol("rgbd-clouds", synthetic_scan, tmp_path / "eval", "rgbd_clouds.json")
        assert all((tmp_path / "eval" / f"rgbd_clouds-{plot}.png").read_bytes()[:8] == PNG for plot in ("errors", "retrieval"))
        assert r["order"][0] == "lcd" and "registration (cloud retrieval)" in r["order"] and "registration, fpfh only (oracle)" in r["order"]
        assert len(r["submaps"]) >= 2 and all(s["points"] > 1000 for s in r["submaps"])
        assert set(r["retrieval"]) == {"image", "cloud", "fused"} and all(0.0 <= v["recall@1"] <= 1.0 for v in r["retrieval"].values())
        for q in r["queries"]:
            for name, row in q["methods"].items():
                # every reported pose passed the verification, so a pose far from the truth would be a false positive
                if row["success"]:
                    assert row["translation_m"] < 0.1 and row["rotation_deg"] < 5.0, (q["frame"], name, row)
                    assert name == "lcd" or row["fitness"] >= 0.5
        assert r["methods"]["registration (oracle retrieval)"]["localized"]["0.1m_5deg"] >= 0.5

    def test_also_scan_belongs_to_it(self, synthetic_scan, tmp_path):
        with pytest.raises(SystemExit, match="--also-scan belongs to --protocol rgbd-clouds"):
            cli_main(["eval", "localization", "--scan", str(synthetic_scan), "--model", str(DEFAULT_BASELINE), "--out", str(tmp_path),
                      "--also-scan", str(synthetic_scan)])  # fmt: skip


class TestMapAxes:
    def test_the_models_convention(self, synthetic_scan):
        """World models keep the map's own axes; camera models cut the map's patches in its middle frame's camera axes."""
        scan = open_scan(synthetic_scan)
        mp = build_map(scan, [0, 2, 4, 6, 8], confs["default"])
        assert map_axes(mp, "world") is None
        np.testing.assert_allclose(map_axes(mp, "camera"), scan.poses[4][:3, :3])
        g = map_axes(mp, "gravity")
        np.testing.assert_allclose(g @ g.T, np.eye(3), atol=1e-9)

"""Tests for lcd.evaluation.place on the synthetic scene (real files, the real SubmapStore, real ONNX for the CLI)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lcd.cli import main as cli_main
from lcd.patches import cloud_from_frame
from lcd.scans import open_scan
from lcd.evaluation.matching import colour_histograms
from lcd.evaluation.place import (
    add_noise,
    chance_recall,
    describe_scans,
    score,
    evaluate_place_recognition,
    frame_cloud,
    plot_recall,
    positives,
    recall_at_n,
    split_frames,
    table,
    voxel_downsample,
)
from lcd.evaluation.common import DEFAULT_BASELINE, EvalError

PNG = b"\x89PNG\r\n\x1a\n"
# 20 frames of 320x240: 4 submaps of 8 frames every 4, queries 2, 6, 10, 14, 18; a coarse 0.3 m keypoint grid
TINY = dict(submap_frames=8, submap_stride=4, query_every=4, query_offset=2, voxel_size=0.3, max_keypoints=48, clusters=8, grid_step=48, patch_size=32)


class HistogramEncoders:
    """Colour histograms of a 2D patch's pixels and of a 3D patch's point colours: cheap, and shared across domains."""

    name = "colour-histogram"

    def patches(self, images):
        return colour_histograms(images.reshape(len(images), -1, 3), 4)

    def points(self, points):
        return colour_histograms(points[:, :, 3:6], 4)


def pose(t=(0.0, 0.0, 0.0), yaw_deg=0.0) -> np.ndarray:
    a = np.radians(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def result(synthetic_scan):
    return evaluate_place_recognition(synthetic_scan, encoders=HistogramEncoders(), **TINY)


class TestSplitFrames:
    def test_queries_are_held_out_of_every_submap(self):
        s = split_frames(np.arange(600), 100, 50, 10, 5)
        assert s.queries.tolist() == list(range(5, 600, 10)) and s.starts == list(range(0, 501, 50))
        fused = np.concatenate(s.windows)
        assert not np.isin(s.queries, fused).any()
        assert set(fused.tolist()) | set(s.queries.tolist()) == set(range(600))
        assert all(len(w) == 90 for w in s.windows)

    def test_last_window_reaches_the_end(self):
        s = split_frames(np.arange(3, 130), 50, 50, 10)
        assert s.starts == [3, 53, 80] and s.windows[-1].max() == 129

    def test_short_scan_is_one_window(self):
        s = split_frames(np.arange(20), 100, 50, 4, 1)
        assert s.starts == [0] and len(s.windows) == 1

    def test_exception(self):
        with pytest.raises(EvalError, match="query_offset"):
            split_frames(np.arange(10), 5, 5, 4, 4)
        with pytest.raises(EvalError, match="at least 2 usable"):
            split_frames(np.arange(1), 5, 5, 4)
        with pytest.raises(EvalError, match="submap_stride"):
            split_frames(np.arange(10), 5, 0, 4)


class TestFrameCloud:
    def test_same_points_as_cloud_from_frame(self, synthetic_scene):
        frame = synthetic_scene.frame(3)
        for stride, max_depth in ((1, None), (3, 2.5)):
            np.testing.assert_allclose(frame_cloud(frame, stride, max_depth), cloud_from_frame(frame, stride, max_depth), atol=1e-6)


class TestVoxelDownsample:
    def test_mean_per_voxel(self):
        cloud = np.array([[0.01, 0.01, 0.01, 0.2, 0.2, 0.2], [0.03, 0.05, 0.07, 0.4, 0.4, 0.4], [0.51, 0.0, 0.0, 1.0, 0.0, 0.0]], np.float32)
        out = voxel_downsample(cloud, 0.1)
        assert out.shape == (2, 6)
        np.testing.assert_allclose(out[0], [0.02, 0.03, 0.04, 0.3, 0.3, 0.3], atol=1e-6)
        np.testing.assert_allclose(out[1], cloud[2])

    def test_exception(self):
        with pytest.raises(EvalError, match=r"\(M, 6\)"):
            voxel_downsample(np.zeros((4, 3)), 0.1)


class TestPositives:
    def test_position_and_angle_thresholds(self):
        queries = np.stack([pose(), pose((2.0, 0, 0))])
        submaps = [np.stack([pose((0.4, 0, 0), 25.0)]), np.stack([pose((0.6, 0, 0))]), np.stack([pose((0.1, 0, 0), 35.0), pose((2.3, 0, 0), -10.0)])]
        np.testing.assert_array_equal(positives(queries, submaps, 0.5, 30.0), [[True, False, False], [False, False, True]])


class TestRecallAtN:
    def test_perfect_ranking_scores_one(self):
        ranked = np.zeros((7, 5), bool)
        ranked[:, 0] = True
        np.testing.assert_array_equal(recall_at_n(ranked), np.ones(5))

    def test_curve_counts_the_first_positive(self):
        ranked = np.array([[False, True, False], [False, False, False], [True, False, True], [False, False, True]])
        np.testing.assert_allclose(recall_at_n(ranked), [0.25, 0.5, 0.75])

    def test_random_ranking_is_chance(self):
        rng = np.random.default_rng(0)
        s, q = 20, 4000
        num_pos = rng.integers(1, 6, q)
        ranked = np.stack([rng.permutation(np.arange(s) < p) for p in num_pos])
        np.testing.assert_allclose(recall_at_n(ranked), chance_recall(num_pos, s, s), atol=0.02)

    def test_exception(self):
        with pytest.raises(EvalError, match=r"\(Q >= 1, K >= 1\)"):
            recall_at_n(np.zeros((0, 3), bool))


class TestChanceRecall:
    def test_closed_forms(self):
        np.testing.assert_allclose(chance_recall(np.array([1]), 10, 10), np.arange(1, 11) / 10)
        np.testing.assert_allclose(chance_recall(np.array([10]), 10, 3), np.ones(3))
        # two positives of four: 1 - C(2, N) / C(4, N) = 1/2, 5/6, 1
        np.testing.assert_allclose(chance_recall(np.array([2]), 4, 3), [0.5, 5 / 6, 1.0])

    def test_exception(self):
        with pytest.raises(EvalError, match="positives"):
            chance_recall(np.array([0, 2]), 5, 3)


class TestAddNoise:
    def test_sigma_on_unit_colours(self):
        grey = np.full((64, 64, 3), 128, np.uint8)
        noisy = add_noise(grey, 0.1, np.random.default_rng(0))
        assert noisy.dtype == np.uint8 and (noisy.astype(float) - 128).std() / 255 == pytest.approx(0.1, rel=0.03)
        np.testing.assert_array_equal(add_noise(grey, 0.0, np.random.default_rng(0)), grey)


class TestEvaluatePlaceRecognition:
    def test_protocol_and_store(self, result):
        assert result["num_submaps"] == 4 and [s["id"] for s in result["submaps"]] == [f"submap-{s:06d}" for s in (0, 4, 8, 12)]
        assert result["queries"]["frames"] == [2, 6, 10, 14, 18]
        for s in result["submaps"]:  # 8-frame windows less their held-out queries
            assert s["num_frames"] == 6 and 8 <= s["num_descriptors"] <= 48
        assert result["index"]["kind"] == "flat" and result["index"]["size"] == 4 and result["index"]["dim"] == 8 * 64

    def test_recall_curves(self, result):
        assert result["ns"] == [1, 2, 3, 4]
        q = result["queries"]
        evaluated = [n > 0 for n in q["num_positives"]]
        for kind in ("clean", "noisy"):
            curve = np.array(result["recall"][kind])
            assert np.all(np.diff(curve) >= 0) and curve[-1] == 1.0  # every scored query has a positive among all 4 submaps
            ranks = [r for r, e in zip(q["first_positive_rank"][kind], evaluated) if e]
            assert curve[0] == pytest.approx(np.mean([r == 1 for r in ranks]))
        pos = np.array([n for n in q["num_positives"] if n > 0])
        np.testing.assert_allclose(result["recall"]["chance"], chance_recall(pos, 4, 4))

    def test_table_and_plot(self, result, tmp_path):
        text = table(result)
        assert "recall@1" in text and "chance (random ranking)" in text and "noisy queries (sigma 0.1)" in text
        assert text.splitlines()[2].split()[-2] == "-"  # recall@25 above the 4 submaps; then the right-scan share
        assert plot_recall(result, tmp_path / "pr.png").read_bytes()[:8] == PNG

    def test_exception(self, synthetic_scan):
        with pytest.raises(EvalError, match="model bundle or encoders"):
            evaluate_place_recognition(synthetic_scan)
        with pytest.raises(EvalError, match="unknown settings"):
            evaluate_place_recognition(synthetic_scan, encoders=HistogramEncoders(), submap_size=3)
        with pytest.raises(EvalError, match="needs at least"):
            evaluate_place_recognition(open_scan(synthetic_scan), encoders=HistogramEncoders(), **{**TINY, "clusters": 64})


class TestCli:
    def test_smoke(self, synthetic_scan, tmp_path):
        out = tmp_path / "eval"
        cli_main(["eval", "place-recognition", "--scan", str(synthetic_scan), "--model", str(DEFAULT_BASELINE), "--out", str(out), "--frames", "0:12",
                  "--submap-frames", "6", "--submap-stride", "6", "--query-every", "4", "--query-offset", "2", "--voxel-size", "0.3",
                  "--max-keypoints", "16", "--clusters", "8", "--grid-step", "64", "--patch-size", "32", "--quiet"])  # fmt: skip
        r = json.loads((out / "place_recognition.json").read_text())
        assert r["frames"] == ["0:12"] and r["num_submaps"] == 2 and r["queries"]["frames"] == [2, 6, 10]
        assert r["model_name"] == "lcd-d256-untrained" and r["conf"]["max_keypoints"] == 16 and r["index"]["dim"] == 8 * 256
        assert all(0.0 <= v <= 1.0 for v in r["recall"]["clean"] + r["recall"]["noisy"]) and len(r["ns"]) == 2
        assert (out / "place_recognition.png").read_bytes()[:8] == PNG

    def test_bad_scan(self, tmp_path):
        with pytest.raises(SystemExit, match="lcd eval place-recognition: "):
            cli_main(["eval", "place-recognition", "--scan", str(tmp_path / "missing"), "--model", str(DEFAULT_BASELINE), "--out", str(tmp_path)])


@pytest.fixture(scope="module")
def second_scan(tmp_path_factory):
    """Another synthetic room (seed 7): other boxes, other textures."""
    from lcd.synthetic import make_scene, write_scene

    return write_scene(make_scene(seed=7), tmp_path_factory.mktemp("scans") / "other-room", layout="redwood")


@pytest.fixture(scope="module")
def two_rooms(synthetic_scan, second_scan):
    return evaluate_place_recognition([synthetic_scan, second_scan], encoders=HistogramEncoders(), **TINY)


class TestSeveralScans:
    """Two rooms in one database: hits only in the query's own room, the right-room share, per-room rows, the oracle."""

    def test_protocol(self, two_rooms, synthetic_scan, second_scan):
        r = two_rooms
        assert r["scans"] == [str(synthetic_scan), str(second_scan)] and r["scan"] is None and r["num_submaps"] == 8
        assert [s["id"] for s in r["submaps"]][:2] == ["synthetic-room/submap-000000", "synthetic-room/submap-000004"]
        assert {s["scan"] for s in r["submaps"]} == {"synthetic-room", "other-room"}
        q = r["queries"]
        assert q["frames"] == [2, 6, 10, 14, 18] * 2 and q["scans"] == [0] * 5 + [1] * 5
        assert set(r["recall"]) == {"clean", "noisy", "oracle", "chance"} and r["dictionary"]["source"] == "fitted on the first submap"
        assert [row["submaps"] for row in r["per_scan"]] == [4, 4] and r["right_scan"]["chance"] == 0.5

    def test_colour_histograms_tell_the_rooms_apart(self, two_rooms):
        """Two differently textured rooms: colour histograms (both domains) find the right room far above chance (0.5)."""
        assert two_rooms["right_scan"]["clean"] >= 0.8 and two_rooms["right_scan"]["oracle"] >= 0.8
        assert two_rooms["recall"]["clean"][0] > two_rooms["recall"]["chance"][0]

    def test_perfect_descriptors_find_the_right_submap(self, synthetic_scan, second_scan):
        """Descriptors that identify a submap exactly (here: the oracle's own 3D patches of a frame that IS in
        one submap) rank that submap first."""
        d = describe_scans([synthetic_scan, second_scan], HistogramEncoders(), conf=TINY)
        centers = np.random.default_rng(0).standard_normal((8, d.submap_desc[0].shape[1])).astype(np.float32)
        d.query_desc = {"clean": [d.submap_desc[s] for s in range(len(d.submap_desc))]}  # every submap's own descriptors as a query
        d.query_scan, d.positives = d.submap_scan.copy(), np.eye(len(d.submap_desc), dtype=bool)
        out = score(d, centers, max_n=8)
        assert out["recall"]["clean"][0] == 1.0 and out["right_scan"]["clean"] == 1.0

    def test_table_rows_and_plot(self, two_rooms, tmp_path):
        text = table(two_rooms)
        assert "oracle (the query's own 3D patches)" in text and "right scan" in text and "other-room" in text
        assert plot_recall(two_rooms, tmp_path / "pr.png").read_bytes()[:8] == PNG

    def test_frames_per_scan_and_dictionaries(self, synthetic_scan, second_scan, bundle_dir):
        with pytest.raises(EvalError, match="one per scan"):
            evaluate_place_recognition([synthetic_scan, second_scan], encoders=HistogramEncoders(), frames=["0:10", "0:10", "0:10"], **TINY)
        with pytest.raises(EvalError, match="no vocabulary"):
            evaluate_place_recognition([synthetic_scan], model=bundle_dir, dictionary="bundle", **TINY)
        r = evaluate_place_recognition([synthetic_scan, second_scan], encoders=HistogramEncoders(), frames=["0:12", None],
                                       centers=np.eye(8, 64, dtype=np.float32), power_norm=False, intra_norm=False, oracle=False, **TINY)  # fmt: skip
        assert r["dictionary"] == {"source": "given", "words": 8, "power_norm": False, "intra_norm": False} and "oracle" not in r["recall"]
        assert r["frames"] == ["0:12", None] and max(f for f, s in zip(r["queries"]["frames"], r["queries"]["scans"]) if s == 0) < 12


class TestPlaceStudy:
    def test_every_dictionary_and_norm_scored_once_described(self, synthetic_scan, second_scan, synthetic_h5, capsys):
        from lcd.evaluation.place_study import NORMS, run_study, study_table

        conf = {k: v for k, v in TINY.items() if k not in ("grid_step", "voxel_size")}
        study = run_study([synthetic_scan, second_scan], DEFAULT_BASELINE, None, [synthetic_h5], words=(8,), grid_steps=(48,), voxel_sizes=(0.3,),
                          rows=40, oracle=False, **conf)  # fmt: skip
        names = {(r["dictionary"], r["norm"]) for r in study["results"]}
        assert names == {(d, n) for d in ("train 2D+3D 8", "train 3D 8") for n in NORMS}  # the first submap has < 64 descriptors: no "first submap" row
        for r in study["results"]:
            assert 0.0 <= r["right_scan"]["clean"] <= 1.0 and len(r["recall"]["clean"]) == 8 and r["grid_step"] == 48
        text = study_table(study)
        assert "train 2D+3D 8" in text and "chance: r@1" in text

"""lcd.relocalize: retrieval, a pose per candidate submap (keyframe features or LCD), the most inliers wins."""

from __future__ import annotations

import numpy as np
import pytest

from lcd.bundle import ModelSpec
from lcdtest.helpers import fake_encode
from lcd.errors import InvalidInput
from lcd.localize import pose_error
from lcd.maps import Keyframe, LiftedFeatures, lift_features
from lcd.relocalize import MapData, localize_in_map, retrieve

SPEC = ModelSpec(descriptor_dim=4, point_axes="camera")




@pytest.fixture(scope="module")
def maps(synthetic_scene):
    """Three submaps of the scene: "near" (keyframes around query frame 10), "far" (frames 0-2) and "bare" (no features)."""
    s = synthetic_scene

    def data(frames, features=True):
        kfs = [Keyframe(s.colors[i], s.depths[i], s.poses[i], s.intrinsics) for i in frames]
        rng = np.random.default_rng(0)
        xyz = rng.uniform(-1, 1, (50, 3)).astype(np.float32)
        return MapData(fake_encode("point_encoder", rng.random((50, 1024, 6)).astype(np.float32)), xyz, lift_features(kfs) if features else None)

    return {"near": data([8, 12, 14]), "far": data([0, 1, 2]), "bare": data([8, 12], features=False)}


def run(scene, maps, candidates, method="auto", **kw):
    loads = []

    def load(sid):
        loads.append(sid)
        return maps[sid]

    out = localize_in_map(fake_encode, SPEC, scene.colors[10], scene.intrinsics, candidates, load, method, **kw)
    return out, loads


class TestLocalizeInMap:
    def test_features_find_the_pose_in_the_right_submap(self, synthetic_scene, maps):
        loc, loads = run(synthetic_scene, maps, [("far", 0.9), ("near", 0.5)])
        assert loads == ["far", "near"]
        assert loc.success and loc.submap_id == "near" and loc.method == "features"
        rot, trans = pose_error(loc.pose, synthetic_scene.poses[10])
        assert rot < 1.0 and trans < 0.02
        assert [c.submap_id for c in loc.candidates] == ["near", "far"] and loc.candidates[0].score == 0.5
        assert loc.num_inliers == loc.candidates[0].num_inliers == int(loc.inliers.sum()) and loc.uv.shape == (loc.num_matches, 2)

    def test_auto_uses_lcd_where_there_are_no_features(self, synthetic_scene, maps):
        loc, _ = run(synthetic_scene, maps, [("bare", None)])
        assert loc.candidates[0].method == "lcd" and loc.candidates[0].score is None
        assert loc.num_points == 50  # the LCD descriptors of the submap were matched

    def test_features_on_a_bare_submap_say_why(self, synthetic_scene, maps):
        loc, _ = run(synthetic_scene, maps, [("bare", 0.7)], method="features")
        assert not loc.success and loc.submap_id is None and "no keyframe features" in loc.reason and loc.pose is None

    def test_every_failure_is_reported(self, synthetic_scene, maps):
        loc, _ = run(synthetic_scene, maps, [("far", 0.9), ("bare", 0.8)], method="lcd")
        assert not loc.success and loc.pose is None and loc.reason.startswith("no candidate submap gave a pose: ")
        assert {c.submap_id for c in loc.candidates} == {"far", "bare"} and all(c.method == "lcd" for c in loc.candidates)

    def test_check_runs_before_each_candidate(self, synthetic_scene, maps):
        seen = []
        run(synthetic_scene, maps, [("far", 0.9), ("near", 0.5)], check=seen.append)
        assert seen == ["before localizing in submap 'far'", "before localizing in submap 'near'"]

    def test_exception(self, synthetic_scene, maps):
        with pytest.raises(InvalidInput, match="method must be one of"):
            run(synthetic_scene, maps, [("near", None)], method="orb")
        loc, _ = run(synthetic_scene, maps, [])
        assert not loc.success and loc.reason == "no candidate submap" and loc.candidates == []


class TestRetrieve:
    def test_grid_descriptors_go_to_the_search(self, synthetic_scene):
        got = {}

        def search(descriptors, k):
            got["shape"], got["k"] = descriptors.shape, k
            return [{"id": "b", "score": 0.5, "metadata": {}}, {"id": "a", "score": 0.25}]

        assert retrieve(fake_encode, SPEC, synthetic_scene.colors[0], search, 2, grid_step=32, patch_size=64) == [("b", 0.5), ("a", 0.25)]
        assert got["k"] == 2 and got["shape"][1] == 4 and got["shape"][0] > 10


def test_lifted_features_len():
    assert len(LiftedFeatures("sift", np.zeros((3, 3), np.float32), np.zeros((3, 128), np.float32))) == 3


class TestFootprint:
    """A query without depth gets, per candidate, the training footprint at the candidate's nominal depth."""

    def test_choice(self, synthetic_scene):
        from lcd.patches import footprint_px
        from lcd.relocalize import _Query

        s = synthetic_scene
        data = MapData(np.zeros((1, 4), np.float32), np.zeros((1, 3), np.float32), None, nominal_depth=2.0)
        auto = _Query(fake_encode, SPEC, s.colors[0], s.intrinsics, 100, None, None, fallback_px=48)
        assert auto.footprint(data) == footprint_px(s.intrinsics, 2.0, SPEC.radius) and auto.footprint(MapData(data.descriptors, data.xyz)) == 48
        assert footprint_px(s.intrinsics, 1.0) > footprint_px(s.intrinsics, 2.0)  # nearer maps, larger patches
        assert _Query(fake_encode, SPEC, s.colors[0], s.intrinsics, 100, 32, None).footprint(data) == 32  # a fixed size wins
        assert _Query(fake_encode, SPEC, s.colors[0], s.intrinsics, 100, None, s.depths[0]).footprint(data) is None  # depth: per keypoint


class TestScales:
    """A query without depth is described at several multiples of its footprint, all matched at once."""

    def test_rows_per_scale(self, synthetic_scene):
        from lcd.relocalize import describe_at_scales, lcd_query

        s = synthetic_scene
        uv = np.array([[80.0, 60.0], [100.0, 70.0], [3.0, 3.0]], np.float32)  # the last one's patches leave the image
        rows, desc = describe_at_scales(fake_encode, SPEC, s.colors[0], uv, 32, (0.5, 1.0, 2.0))
        one, d1 = describe_at_scales(fake_encode, SPEC, s.colors[0], uv, 32, (1.0,))
        assert one.shape == (2, 2) and rows.shape == (6, 2) and desc.shape == (6, 4)
        assert np.array_equal(rows[2:4], one) and np.array_equal(desc[2:4], d1)  # scale by scale, the 1.0 rows are the single-scale ones
        assert not np.array_equal(desc[0:2], d1)  # another footprint, another patch
        # with depth each keypoint has its own footprint: scales do not multiply the rows
        u_d, d_d = lcd_query(fake_encode, SPEC, s.colors[0], s.intrinsics, 50, None, s.depths[0], (0.7, 1.0, 1.4))
        assert len(u_d) == len(d_d) <= 50
        # no keypoint at all (a close-range footprint wider than the image keeps none inside it): no rows, no error
        none, d0 = describe_at_scales(fake_encode, SPEC, s.colors[0], np.zeros((0, 2), np.float32), 32)
        assert none.shape == (0, 2) and d0.shape == (0, 4)

    def test_localize_matches_every_scale(self, synthetic_scene, maps):
        one, _ = run(synthetic_scene, maps, [("bare", None)], scales=(1.0,))
        three, _ = run(synthetic_scene, maps, [("bare", None)], scales=(0.7, 1.0, 1.4))
        assert one.num_keypoints < three.num_keypoints <= 3 * one.num_keypoints

    @pytest.mark.parametrize("bad", [(), (1.0, 1.0), (0.1,), (1, 2, 3, 4, 5, 6), ("x",)])
    def test_bad_scales(self, synthetic_scene, maps, bad):
        with pytest.raises(InvalidInput, match="scales must be"):
            run(synthetic_scene, maps, [("bare", None)], scales=bad)


class TestCheckMapSource:
    def test_sources(self):
        from lcd.relocalize import check_map_source

        assert check_map_source("a", None, None, None, "auto", None, None) == "submap"
        assert check_map_source(None, np.zeros((4, 6)), np.eye(3), None, "lcd", None, 32) == "cloud"
        assert check_map_source(None, None, None, 3, "features", np.zeros((2, 2)), None) == "retrieve"

    @pytest.mark.parametrize("args, message", [
        (("a", None, None, None, "auto", np.zeros((2, 2)), 32), "depth or patch_size"),
        (("a", np.zeros((4, 6)), None, None, "auto", None, None), "at most one of submap_id or cloud"),
        (("a", None, None, 2, "auto", None, None), "candidates go with retrieval"),
        ((None, np.zeros((4, 6)), None, 2, "auto", None, None), "candidates go with retrieval"),
        (("a", None, np.eye(3), None, "auto", None, None), "keeps the axes it was added with"),
        ((None, None, np.eye(3), None, "auto", None, None), "axes go with a cloud"),
        ((None, np.zeros((4, 6)), None, None, "features", None, None), "no keyframe features"),
    ])  # fmt: skip
    def test_combinations_that_do_not_go_together(self, args, message):
        from lcd.relocalize import check_map_source

        with pytest.raises(InvalidInput, match=message):
            check_map_source(*args)

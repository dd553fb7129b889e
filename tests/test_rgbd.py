"""lcd.rgbd: an RGB-D frame registered to a submap's cloud (LCD 3D + FPFH hypotheses, colored ICP), and its route
through lcd.relocalize (method registration, auto, cloud retrieval)."""

from __future__ import annotations

import numpy as np
import pytest

from lcd.bundle import ModelSpec
from lcd.describe import describe_map
from lcd.errors import InvalidInput
from lcd.geometry import backproject
from lcd.localize import pose_error
from lcd.patches import cloud_from_frame, voxel_mean
from lcd.relocalize import MapData, fuse_rankings, localize_in_map, relocalize
from lcd.rgbd import MapCache, RGBDQuery, check_depth, depth_cloud, free_space, prepare_map, register
from lcdtest.helpers import fake_encode

SPEC = ModelSpec(descriptor_dim=4, point_axes="camera")
QUERY = 10


def cloud_map(scene, frames) -> MapData:
    """A bare-cloud submap of ``frames`` as the service stores one: LCD descriptors on a 0.15 m grid, the cloud at 1 cm."""
    cloud = np.concatenate([cloud_from_frame(scene.frame(i), stride=2) for i in frames])
    desc, xyz = describe_map(fake_encode, SPEC, cloud, 0.15, 256)
    return MapData(desc, xyz, None, None, voxel_mean(cloud, 0.01).astype(np.float32))


@pytest.fixture(scope="module")
def maps(synthetic_scene):
    s = synthetic_scene
    return {"near": cloud_map(s, [8, 12]), "far": cloud_map(s, [0, 1])}


@pytest.fixture(scope="module")
def query(synthetic_scene):
    s = synthetic_scene
    return RGBDQuery(fake_encode, SPEC, s.colors[QUERY], s.depths[QUERY], s.intrinsics)


class TestDepthCloud:
    def test_camera_axes_and_colour(self, synthetic_scene):
        s = synthetic_scene
        c = depth_cloud(s.colors[QUERY], s.depths[QUERY], s.intrinsics, {"depth_stride": 1, "cloud_voxel": 1e-4})
        pts = backproject(s.depths[QUERY], s.intrinsics).reshape(-1, 3)
        assert len(c) == len(pts) and c.shape[1] == 6
        assert np.allclose(np.sort(c[:, 2]), np.sort(pts[:, 2]), atol=1e-4) and 0 <= c[:, 3:].min() and c[:, 3:].max() <= 1

    def test_bad_depth(self, synthetic_scene):
        s = synthetic_scene
        image, depth = s.colors[QUERY], s.depths[QUERY]
        with pytest.raises(InvalidInput, match="image's size"):
            depth_cloud(image, depth[:-1], s.intrinsics)
        with pytest.raises(InvalidInput, match="valid pixels"):
            depth_cloud(image, depth * 100, s.intrinsics)  # a wrong depth_scale: all beyond max_depth
        for bad, what in ((np.zeros_like(depth), "no pixel > 0"), (np.where(depth > 2, np.nan, depth), "NaN"), (-depth, "negative")):
            with pytest.raises(InvalidInput, match=what):
                check_depth(bad)
        assert check_depth(depth) is depth


class TestRegister:
    def test_finds_the_pose_in_the_right_submap(self, synthetic_scene, maps, query):
        data = maps["near"]
        reg = register(query, data.descriptors, data.xyz, prepare_map(data.cloud))
        assert reg.success and reg.reason == "ok" and reg.source in ("lcd", "fpfh")
        rot, trans = pose_error(reg.pose, synthetic_scene.poses[QUERY])
        assert rot < 1.0 and trans < 0.02, (rot, trans)
        assert reg.fitness >= 0.5 and reg.inlier_rmse <= 0.012 and reg.free_space <= 0.15
        assert set(reg.hypotheses) == {"lcd", "fpfh"} and reg.num_inliers == reg.hypotheses[reg.source]["inliers"]

    def test_a_wrong_submap_gives_no_pose(self, maps, query):
        data = maps["far"]  # frames 0-1: another part of the room
        reg = register(query, data.descriptors, data.xyz, prepare_map(data.cloud))
        assert not reg.success and ("fitness" in reg.reason or "RMSE" in reg.reason or "hypothesis" in reg.reason)

    def test_one_source(self, synthetic_scene, maps):
        s = synthetic_scene
        q = RGBDQuery(fake_encode, SPEC, s.colors[QUERY], s.depths[QUERY], s.intrinsics, {"sources": ("fpfh",)})
        data = maps["near"]
        reg = register(q, data.descriptors, data.xyz, prepare_map(data.cloud))
        assert set(reg.hypotheses) == {"fpfh"} and q._lcd is None  # no LCD patch described
        assert reg.success and pose_error(reg.pose, s.poses[QUERY])[1] < 0.02

    def test_thresholds_are_applied(self, synthetic_scene, maps):
        s = synthetic_scene
        q = RGBDQuery(fake_encode, SPEC, s.colors[QUERY], s.depths[QUERY], s.intrinsics, {"min_fitness": 1.0})
        data = maps["near"]
        reg = register(q, data.descriptors, data.xyz, prepare_map(data.cloud))
        assert not reg.success and "min_fitness 1.0" in reg.reason


class TestFreeSpace:
    def test_a_right_pose_leaves_what_the_camera_saw_empty(self, synthetic_scene, maps):
        s = synthetic_scene
        points = maps["near"].cloud[:, :3]
        share, counted = free_space(s.depths[QUERY], s.intrinsics, s.poses[QUERY], points)
        assert counted > 1000 and share < 0.05
        ahead = s.poses[QUERY].copy()
        ahead[:3, 3] += 0.5 * ahead[:3, 2]  # the camera put 0.5 m ahead: the map's surfaces now lie in front of its depth
        share, counted = free_space(s.depths[QUERY], s.intrinsics, ahead, points)
        assert counted > 1000 and share > 0.5

    def test_nothing_in_view(self, synthetic_scene, maps):
        away = synthetic_scene.poses[QUERY].copy()
        away[:3, 3] += 100.0
        assert free_space(synthetic_scene.depths[QUERY], synthetic_scene.intrinsics, away, maps["near"].cloud[:, :3]) == (0.0, 0)


class TestMapCache:
    def test_hits_and_eviction(self, maps):
        one, two = maps["near"].cloud, maps["far"].cloud
        cache = MapCache(1 << 30)
        a = cache.prepare(one)
        assert cache.prepare(one.copy()) is a and (cache.hits, cache.misses) == (1, 1)
        small = MapCache(int(a.nbytes * 1.5))  # room for one
        small.prepare(one), small.prepare(two)
        assert len(small) == 1 and small.prepare(two) is not None and small.hits == 1
        assert len(MapCache(0).__dict__["_items"]) == 0 and MapCache(0).prepare(one) is not None

    def test_warm_stops_when_full_or_told(self, maps):
        one, two = maps["near"].cloud, maps["far"].cloud
        loaders = [lambda: one, lambda: None, lambda: two]
        assert MapCache(1 << 30).warm(loaders) == 2  # None: nothing to prepare
        nbytes = MapCache(1 << 30).prepare(one).nbytes
        small = MapCache(int(nbytes * 1.5))  # room for one: the second evicts, and warming stops there
        assert small.warm(loaders + [lambda: one]) == 2 and len(small) == 1 and small.evictions == 1
        assert MapCache(1 << 30).warm(loaders, stop=lambda: True) == 0


class TestThroughRelocalize:
    def run(self, scene, maps, candidates, method="auto", depth=True, **kw):
        return localize_in_map(fake_encode, SPEC, scene.colors[QUERY], scene.intrinsics, candidates, maps.__getitem__, method,
                               depth=scene.depths[QUERY] if depth else None, **kw)  # fmt: skip

    def test_auto_registers_a_depth_query(self, synthetic_scene, maps):
        loc = self.run(synthetic_scene, maps, [("far", 0.9), ("near", 0.5)])
        assert loc.success and loc.method == "registration" and loc.submap_id == "near"
        assert loc.thresholds == {"min_fitness": 0.5, "max_rmse": 0.012, "max_free_space": 0.15, "min_colour_correlation": 0.6} and loc.fitness >= 0.5
        assert [c.method for c in loc.candidates] == ["registration", "registration"]
        assert loc.candidates[0].submap_id == "near" and loc.candidates[0].fitness == loc.fitness
        assert pose_error(loc.pose, synthetic_scene.poses[QUERY])[1] < 0.02

    def test_enough_fitness_ends_the_search(self, synthetic_scene, maps):
        loc = self.run(synthetic_scene, maps, [("near", 0.9), ("far", 0.5)], enough_fitness=0.3)
        assert loc.success and loc.candidates[1].reason.startswith("not tried") and "enough_fitness" in loc.candidates[1].reason

    def test_without_depth_auto_stays_lcd(self, synthetic_scene, maps):
        loc = self.run(synthetic_scene, maps, [("near", None)], depth=False)
        assert loc.candidates[0].method == "lcd" and loc.fitness is None and loc.thresholds is None

    def test_registration_needs_depth(self, synthetic_scene, maps):
        with pytest.raises(InvalidInput, match="needs the query's depth"):
            self.run(synthetic_scene, maps, [("near", None)], "registration", depth=False)

    def test_a_submap_without_a_cloud_says_so(self, synthetic_scene, maps):
        old = MapData(maps["near"].descriptors, maps["near"].xyz)  # stored before clouds were kept
        loc = localize_in_map(fake_encode, SPEC, synthetic_scene.colors[QUERY], synthetic_scene.intrinsics, [("old", None)], lambda _: old,
                              "registration", depth=synthetic_scene.depths[QUERY])  # fmt: skip
        assert not loc.success and "stores no cloud" in loc.reason

    def test_cloud_retrieval(self, synthetic_scene, maps):
        seen = []

        def search(descriptors, k):
            seen.append(descriptors.shape)
            return [{"id": "near", "score": 0.9}, {"id": "far", "score": 0.1}][:k]

        s = synthetic_scene
        loc = relocalize(fake_encode, SPEC, s.colors[QUERY], s.intrinsics, search, maps.__getitem__, 2, depth=s.depths[QUERY], retrieval="cloud")
        assert loc.success and loc.submap_id == "near" and len(seen) == 1 and seen[0][1] == SPEC.descriptor_dim
        relocalize(fake_encode, SPEC, s.colors[QUERY], s.intrinsics, search, maps.__getitem__, 2, depth=s.depths[QUERY], retrieval="fused")
        assert len(seen) == 3  # the cloud's and the image's
        with pytest.raises(InvalidInput, match="retrieval must be"):
            relocalize(fake_encode, SPEC, s.colors[QUERY], s.intrinsics, search, maps.__getitem__, 2, retrieval="lidar")

    def test_fuse_rankings(self):
        fused = fuse_rankings([[("a", 0.9), ("b", 0.5), ("c", 0.1)], [("c", 0.8), ("a", 0.7)]], 2)
        assert [x[0] for x in fused] == ["a", "c"] and fused[0][1] == pytest.approx(1 / 11 + 1 / 12)

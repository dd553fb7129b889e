"""Maps from RGB-D scans end to end: ``lcd map build`` against a real ``lcd serve``, then ``localize`` with no map named.

A synthetic room (40 frames, 320x240, a sideways sweep) is written to disk in the three
scan layouts. Frames 10 and 30 and their neighbours (+-2) are left out of the map; the
map is built through the CLI over REST and again over gRPC (the same ids: the second
build replaces the first), then the held-out frames are localized by retrieval, with
their image and intrinsics only, and their poses must come back.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from lcd.cli import main
from lcd.client import AsyncLCDClient, LCDClient, LCDError, LCDGrpcClient
from lcd.localize import pose_error
from lcd.scans import open_scan
from lcdtest.helpers import crop
from lcdtest.servers import ServerProcess

QUERIES = (10, 30)
EXCLUDE = "8:13,28:33"
BUILD = ["--submap-frames", "10", "--overlap", "3", "--keyframe-stride", "2", "--quiet"]


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    from lcd.synthetic import make_scene, write_scene

    scene = make_scene(seed=3, width=320, height=240, num_frames=40)
    root = tmp_path_factory.mktemp("map-scans")
    return {layout: write_scene(scene, root / f"room-{layout}", layout) for layout in ("3dmatch", "redwood", "tum")}


@pytest.fixture(scope="module")
def srv(bundle_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("map-server")
    s = ServerProcess(bundle_dir, root / "data", root / "serve.log").wait_ready()
    yield s
    assert s.stop() == 0, s.log()


@pytest.fixture(scope="module")
def clients(srv):
    with LCDClient(srv.url, timeout=120.0) as h, LCDGrpcClient(f"127.0.0.1:{srv.grpc_port}", timeout=120.0) as g:
        yield {"http": h, "grpc": g}


def cli(capsys, *argv) -> dict:
    main([str(a) for a in argv])
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


class TestEmptyStore:
    """Runs first: the server's store is still empty."""

    @pytest.mark.parametrize("transport", ["http", "grpc"])
    def test_localize_without_submaps_is_not_found(self, clients, room, transport):
        scan = open_scan(room["3dmatch"])
        with pytest.raises(LCDError) as info:
            clients[transport].localize(scan.color_paths[10], scan.intrinsics)
        assert info.value.status == 404 and info.value.code == "NOT_FOUND" and "no submaps are stored" in info.value.message


class TestBuildAndLocalize:
    def test_build_over_rest_then_grpc_replaces(self, capsys, srv, clients, room):
        a = cli(capsys, "map", "build", "--scan", room["3dmatch"], "--name", "room", "--exclude", EXCLUDE, *BUILD, "--server", srv.url)
        b = cli(capsys, "map", "build", "--scan", room["3dmatch"], "--name", "room", "--exclude", EXCLUDE, *BUILD, "--server", f"grpc://127.0.0.1:{srv.grpc_port}")
        assert a["ids"] == b["ids"] == [f"room-{k:03d}" for k in range(len(a["ids"]))] and len(a["ids"]) >= 3
        assert a["features"] > 1000 and a["keyframes"] == b["keyframes"]
        records = clients["http"].list_submaps()
        assert [r["id"] for r in records] == a["ids"]  # replaced, never duplicated
        frames = set()
        for r in records:
            assert r["features"]["kind"] == "sift" and r["keyframes"] == len(r["metadata"]["keyframes"]) and r["metadata"]["map"] == "room"
            frames |= set(r["metadata"]["keyframes"])
        assert not frames & {8, 9, 10, 11, 12, 28, 29, 30, 31, 32}  # the held-out frames never entered the map

    def test_progress_shows_each_submap(self, capsys, srv, room):
        """Without --quiet the build draws its bar on stderr, submap by submap (the same map again: replaced, as above)."""
        quiet = [a for a in BUILD if a != "--quiet"]
        main([str(a) for a in ("map", "build", "--scan", room["3dmatch"], "--name", "room", "--exclude", EXCLUDE, *quiet, "--server", srv.url)])
        captured = capsys.readouterr()
        err, n = captured.err, len(json.loads(captured.out.strip().splitlines()[-1])["ids"])
        assert "lcd map build: 100%" in err and f"{n}/{n}" in err and "submap/s" in err, err

    @pytest.mark.parametrize("transport", ["http", "grpc"])
    def test_held_out_views_are_localized_by_retrieval(self, clients, room, transport):
        scan = open_scan(room["3dmatch"])
        for q in QUERIES:
            loc = clients[transport].localize(scan.color_paths[q], scan.intrinsics)
            assert loc.success, loc.reason
            rot, trans = pose_error(loc.pose, scan.poses[q])
            assert rot < 2.0 and trans < 0.05, (q, rot, trans)
            assert loc.method == "features" and loc.submap_id.startswith("room-")
            assert 1 <= len(loc.candidates) <= 3 and loc.candidates[0]["submap_id"] == loc.submap_id and loc.candidates[0]["success"]
            assert all(c["score"] is not None for c in loc.candidates)

    def test_transports_and_async_agree(self, clients, srv, room):
        import asyncio

        scan = open_scan(room["3dmatch"])
        a = clients["http"].localize(scan.color_paths[30], scan.intrinsics, candidates=2)
        b = clients["grpc"].localize(scan.color_paths[30], scan.intrinsics, candidates=2)

        async def run():
            async with AsyncLCDClient(srv.url, timeout=120.0) as c:
                return await c.localize(scan.color_paths[30], scan.intrinsics, candidates=2)

        c = asyncio.run(run())
        for x in (b, c):
            assert x.submap_id == a.submap_id and x.method == a.method and x.num_inliers == a.num_inliers
            np.testing.assert_array_equal(x.pose, a.pose)
            assert list(x.candidates) == list(a.candidates) and len(a.candidates) == 2

    def test_cli_localize_by_retrieval(self, capsys, srv, room, tmp_path):
        scan = open_scan(room["3dmatch"])
        K = json.dumps({"fx": scan.intrinsics.fx, "fy": scan.intrinsics.fy, "cx": scan.intrinsics.cx, "cy": scan.intrinsics.cy})
        out = cli(capsys, "localize", scan.color_paths[10], "--intrinsics", K, "--server", srv.url, "--out", tmp_path / "pose.npz")
        assert out["success"] and out["method"] == "features" and out["submap_id"].startswith("room-") and out["candidates"]
        rot, trans = pose_error(np.load(tmp_path / "pose.npz")["pose"], scan.poses[10])
        assert rot < 2.0 and trans < 0.05

    def test_a_cloud_submap_is_matched_on_lcd(self, clients, room):
        """A submap without keyframes (a bare cloud: LiDAR, a mesh) has no features: auto takes LCD, features says why not."""
        from lcd.patches import cloud_from_frame

        scan = open_scan(room["3dmatch"])
        cloud = crop(cloud_from_frame(scan.frame(20), stride=2), 2.0)
        record = clients["http"].add_submap("bare", cloud, {"kind": "lidar"})
        assert "features" not in record and "keyframes" not in record
        for sdk in clients.values():
            loc = sdk.localize(scan.color_paths[20], scan.intrinsics, submap_id="bare")
            assert loc.method == "lcd" and loc.candidates[0]["method"] == "lcd" and loc.candidates[0]["score"] is None
            assert loc.submap_id == "bare" and loc.num_points == record["num_descriptors"]
            loc = sdk.localize(scan.color_paths[20], scan.intrinsics, submap_id="bare", method="features")
            assert not loc.success and "no keyframe features" in loc.reason
            loc = sdk.localize(scan.color_paths[20], scan.intrinsics, method="lcd", candidates=2)
            assert all(c["method"] == "lcd" for c in loc.candidates)
        clients["http"].delete_submap("bare")

    def test_other_layouts_upload_the_same_map(self, clients, room):
        """Redwood and TUM (depth scale 5000, PNG colour) scans give the submaps the 3DMatch one gives."""
        built = {}
        for layout, sdk in (("3dmatch", clients["http"]), ("redwood", clients["grpc"]), ("tum", clients["http"])):
            built[layout] = sdk.build_map(room[layout], f"room-{layout}", frames="0:14", exclude=EXCLUDE, submap_frames=10, overlap=3,
                                          keyframe_stride=2, progress=False)  # fmt: skip
        for layout in ("redwood", "tum"):
            assert len(built[layout]) == len(built["3dmatch"]) >= 1
            for r, ref in zip(built[layout], built["3dmatch"]):
                assert r["metadata"]["keyframes"] == ref["metadata"]["keyframes"]
                assert abs(r["num_points"] - ref["num_points"]) <= 0.01 * ref["num_points"]
                assert abs(r["features"]["count"] - ref["features"]["count"]) <= 0.05 * ref["features"]["count"]
        for records in built.values():
            for r in records:
                clients["http"].delete_submap(r["id"])


class TestRebuild:
    def test_interrupted_build_then_rerun_leaves_one_map(self, clients, room):
        sdk = clients["http"]
        done = []

        def stop_after_one(record):
            done.append(record["id"])
            raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            sdk.build_map(room["3dmatch"], "again", frames="0:24", submap_frames=10, overlap=3, keyframe_stride=3, progress=False, on_submap=stop_after_one)
        assert done == ["again-000"] and "again-000" in {r["id"] for r in sdk.list_submaps()}
        records = sdk.build_map(room["3dmatch"], "again", frames="0:24", submap_frames=10, overlap=3, keyframe_stride=3, progress=False)
        ids = [r["id"] for r in sdk.list_submaps() if r["metadata"].get("map") == "again"]
        assert ids == [r["id"] for r in records] and len(ids) == len(set(ids)) > 1
        # a rebuild with larger submaps plans fewer: the ones it no longer has are deleted
        fewer = sdk.build_map(room["3dmatch"], "again", frames="0:24", submap_frames=24, overlap=5, keyframe_stride=6, progress=False)
        assert [r["id"] for r in sdk.list_submaps() if r["metadata"].get("map") == "again"] == [r["id"] for r in fewer] and len(fewer) < len(ids)
        for r in fewer:
            sdk.delete_submap(r["id"])


class TestBadScans:
    @pytest.fixture
    def count(self, clients):
        return lambda: len(clients["http"].list_submaps())

    def test_no_depth_fails_before_any_upload(self, capsys, srv, room, tmp_path, count):
        scan = tmp_path / "no-depth"
        shutil.copytree(room["3dmatch"], scan)
        (scan / "frame-000015.depth.png").unlink()
        before = count()
        with pytest.raises(SystemExit) as info:
            main(["map", "build", "--scan", str(scan), "--quiet", "--server", srv.url])
        assert info.value.code == 1 and "missing depth image" in capsys.readouterr().err and count() == before

    def test_no_poses_fails_before_any_upload(self, capsys, srv, room, tmp_path, count):
        scan = tmp_path / "no-poses"
        shutil.copytree(room["tum"], scan)
        (scan / "groundtruth.txt").unlink()
        before = count()
        with pytest.raises(SystemExit) as info:
            main(["map", "build", "--scan", str(scan), "--quiet", "--server", f"grpc://127.0.0.1:{srv.grpc_port}"])
        err = str(info.value.code)  # SystemExit(message): printed to stderr, exit status 1
        assert err.startswith("lcd map build: --scan") and "groundtruth.txt" in err and count() == before

    def test_nothing_left_to_map(self, clients, room):
        with pytest.raises(ValueError, match="nothing to map"):
            clients["http"].build_map(room["3dmatch"], exclude="0:40", progress=False)

    def test_bad_uploads_say_what_is_wrong(self, clients, room):
        scan = open_scan(room["3dmatch"])
        kf = {"color": scan.color_paths[0], "depth": scan.depth_paths[0], "pose": scan.poses[0], "intrinsics": scan.intrinsics}
        for sdk in clients.values():
            with pytest.raises(LCDError) as info:
                sdk.add_submap("bad", keyframes=[{**kf, "pose": np.ones((4, 4))}])
            assert info.value.status == 400 and "pose" in info.value.message
            with pytest.raises(LCDError) as info:
                sdk.add_submap("bad", keyframes=[{**kf, "intrinsics": {"fx": 100, "fy": 100, "cx": 10, "cy": 10, "width": 640, "height": 480}}])
            assert info.value.status == 400 and "640x480" in info.value.message
            with pytest.raises(LCDError) as info:
                sdk.add_submap("bad", keyframes=[{**kf, "color": b"not an image"}])
            assert info.value.status == 400 and "keyframes[0].color" in info.value.message
        with pytest.raises(ValueError, match="exactly one of cloud"):
            clients["http"].add_submap("bad")

    def test_too_many_keyframes_is_413(self, srv, room):
        import httpx

        scan = open_scan(room["3dmatch"])
        color, depth = scan.color_paths[0].read_bytes(), scan.depth_paths[0].read_bytes()
        n = 65  # the default LCD_SUBMAP_MAX_KEYFRAMES is 64
        meta = [{"pose": scan.poses[0].tolist(), "intrinsics": [scan.intrinsics.fx, scan.intrinsics.fy, scan.intrinsics.cx, scan.intrinsics.cy]}] * n
        files = [(k, (k, v, "application/octet-stream")) for _ in range(n) for k, v in (("color", color), ("depth", depth))]
        r = httpx.post(srv.url + "/submaps", data={"id": "big", "keyframes": json.dumps(meta)}, files=files, timeout=60)
        assert r.status_code == 413 and "submap_max_keyframes" in r.json()["error"]["message"]
        r = httpx.post(srv.url + "/submaps", data={"id": "few", "keyframes": json.dumps(meta[:2])}, files=files[:2], timeout=60)
        assert r.status_code == 400 and "1 color parts for 2 keyframes" in r.json()["error"]["message"]

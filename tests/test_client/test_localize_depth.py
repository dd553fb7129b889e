"""The SDK's localize and complete_depth (sync and async, REST and gRPC) and their CLI commands, against a real server.

Transport-level contracts and bad input are covered in tests/server/test_localize.py and
tests/server/test_depth_complete.py; here: the SDK's request building (JSON vs multipart,
its PLY writer), the async twins, and ``lcd localize`` / ``lcd complete-depth``.
"""

from __future__ import annotations

import asyncio
import json

import cv2
import numpy as np
import pytest

from lcd.cli import main
from lcd.client import AsyncLCDClient, AsyncLCDGrpcClient, Localization, calls, grpc_client, http, inputs
from lcd.depth import sample_sparse
from lcd.codec import decode_ply

from lcdtest.helpers import crop

GRID = 10


@pytest.fixture(scope="module")
def map_cloud(clouds) -> np.ndarray:
    return crop(clouds[1], 0.6)  # a few dozen point patches: cheap to describe per call


@pytest.fixture(scope="module")
def samples(scene):
    return sample_sparse(scene.depths[2], 200, seed=1)


def same(a: Localization, b: Localization) -> None:
    for field in ("success", "reason", "num_inliers", "num_matches", "num_keypoints", "num_points", "model"):
        assert getattr(a, field) == getattr(b, field), field
    for field in ("uv", "xyz", "inliers"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert (a.pose is None) == (b.pose is None)
    if a.pose is not None:
        np.testing.assert_array_equal(a.pose, b.pose)


class TestEncodePly:
    def test_server_reads_it_back(self):
        cloud = np.random.default_rng(0).uniform(0, 1, (50, 6)).astype(np.float32)
        np.testing.assert_array_equal(decode_ply(inputs.encode_ply(cloud)), cloud)

    def test_exception(self):
        with pytest.raises(ValueError, match=r"\(M, 6\)"):
            inputs.encode_ply(np.zeros((4, 3), np.float32))


class TestRequests:
    def test_arrays_go_as_json_files_as_multipart(self, scene, map_cloud, tmp_path):
        image, intr = scene.colors[0], scene.intrinsics
        req = http.encode(calls.localize(image, intr, "room", None, None, None, None, 100, None, 0.8, None), 5.0)
        body = json.loads(req["content"])
        assert "files" not in req and body["submap_id"] == "room" and body["max_keypoints"] == 100 and body["ratio"] == 0.8
        req = http.encode(calls.localize(inputs.encode_png(image), intr, None, inputs.encode_ply(map_cloud), None, scene.depths[0], None, None, None, None, None), 5.0)
        assert set(req["files"]) == {"image", "cloud"} and set(req["data"]) == {"intrinsics", "depth"}
        np.testing.assert_array_equal(decode_ply(req["files"]["cloud"][1]), map_cloud)
        (tmp_path / "c.ply").write_bytes(inputs.encode_ply(map_cloud))
        _, request = grpc_client.encode(calls.localize(image, intr, None, tmp_path / "c.ply", None, None, None, None, 16, None, 4.0))
        assert request.WhichOneof("map") == "cloud_ply" and request.WhichOneof("image_input") == "image_array"
        assert request.patch_size == 16 and request.reprojection_px == 4.0 and not request.HasField("ratio")

    def test_exception(self, scene):
        with pytest.raises(ValueError, match="at most one of submap_id"):
            calls.localize(scene.colors[0], scene.intrinsics, "room", np.zeros((1, 6)), None, None, None, None, None, None, None)
        with pytest.raises(ValueError, match="intrinsics"):
            calls.localize(scene.colors[0], None, "room", None, None, None, None, None, None, None, None)


class TestLocalize:
    def test_async_equals_sync(self, http_client, grpc_client, server, grpc_target, scene, map_cloud):
        image, intr = scene.colors[1], scene.intrinsics
        want = http_client.localize(image, intr, cloud=map_cloud, ratio=1.0)
        assert want.model and want.uv.shape == (want.num_matches, 2) and want.num_inliers == int(want.inliers.sum())
        same(want, grpc_client.localize(image, intr, cloud=map_cloud, ratio=1.0))

        async def both():
            async with AsyncLCDClient(server.url, timeout=60.0) as a, AsyncLCDGrpcClient(grpc_target, timeout=60.0) as b:
                return await asyncio.gather(a.localize(image, intr, cloud=map_cloud, ratio=1.0), b.localize(image, intr, cloud=map_cloud, ratio=1.0))

        for got in asyncio.run(both()):
            same(want, got)


class TestCompleteDepth:
    def test_async_equals_sync(self, http_client, grpc_client, server, grpc_target, scene, samples):
        image, intr = scene.colors[2], scene.intrinsics
        uv, z = samples
        want = http_client.complete_depth(image, uv, z, intr, grid=GRID)
        assert want.shape == image.shape[:2] and want.dtype == np.float32 and (want > 0).any()
        np.testing.assert_array_equal(grpc_client.complete_depth(image, uv, z, intr, grid=GRID), want)

        async def both():
            async with AsyncLCDClient(server.url, timeout=60.0) as a, AsyncLCDGrpcClient(grpc_target, timeout=60.0) as b:
                return await asyncio.gather(a.complete_depth(image, uv, z, intr, grid=GRID), b.complete_depth(image, uv, z, intr, grid=GRID))

        for got in asyncio.run(both()):
            np.testing.assert_array_equal(got, want)


@pytest.fixture(params=["http", "grpc"])
def server_url(request, server):
    return server.url if request.param == "http" else f"grpc://127.0.0.1:{server.grpc_port}"


def run(capsys, *argv) -> dict:
    main([str(a) for a in argv])
    return json.loads(capsys.readouterr().out)


class TestCli:
    def test_localize(self, capsys, tmp_path, scene, map_cloud, server_url, http_client):
        cv2.imwrite(str(tmp_path / "q.png"), cv2.cvtColor(scene.colors[1], cv2.COLOR_RGB2BGR))
        np.save(tmp_path / "map.npy", map_cloud)
        out = run(capsys, "localize", tmp_path / "q.png", "--cloud", tmp_path / "map.npy", "--intrinsics", json.dumps(scene.intrinsics.to_dict()),
                  "--ratio", 1.0, "--server", server_url, "--out", tmp_path / "loc.npz")
        want = http_client.localize(scene.colors[1], scene.intrinsics, cloud=map_cloud, ratio=1.0)
        assert out["success"] == want.success and out["num_matches"] == want.num_matches and out["num_inliers"] == want.num_inliers
        saved = np.load(tmp_path / "loc.npz")
        np.testing.assert_array_equal(saved["uv"], want.uv)
        assert ("pose" in saved.files) == want.success

    def test_complete_depth(self, capsys, tmp_path, scene, samples, server_url, http_client):
        uv, z = samples
        np.savez(tmp_path / "s.npz", uv=uv, z=z)
        np.save(tmp_path / "img.npy", scene.colors[2])
        intr = json.dumps(scene.intrinsics.to_dict())
        out = run(capsys, "complete-depth", tmp_path / "img.npy", "--samples", tmp_path / "s.npz", "--intrinsics", intr, "--grid", GRID,
                  "--server", server_url, "--out", tmp_path / "d.npy")
        want = http_client.complete_depth(scene.colors[2], uv, z, scene.intrinsics, grid=GRID)
        np.testing.assert_array_equal(np.load(tmp_path / "d.npy"), want)
        assert out["shape"] == list(want.shape) and out["known"] == round(float((want > 0).mean()), 6)
        run(capsys, "complete-depth", tmp_path / "img.npy", "--samples", tmp_path / "s.npz", "--intrinsics", intr, "--grid", GRID,
            "--server", server_url, "--out", tmp_path / "d.png")
        mm = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
        assert mm.dtype == np.uint16 and np.abs(mm / 1000.0 - want).max() <= 0.0005 + 1e-6

    def test_exception(self, capsys, tmp_path, server_url):
        with pytest.raises(SystemExit, match="--submap ID"):
            main(["localize", "q.png", "--intrinsics", "[1, 1, 1, 1]", "--submap", "a", "--cloud", "c.ply", "--server", server_url])
        np.save(tmp_path / "img.npy", np.zeros((8, 8, 3), np.uint8))
        (tmp_path / "s.json").write_text("[[1, 1, -1.0]]")
        with pytest.raises(SystemExit) as info:
            main(["complete-depth", str(tmp_path / "img.npy"), "--samples", str(tmp_path / "s.json"), "--intrinsics", '{"fx": 5, "fy": 5, "cx": 3.5, "cy": 3.5}', "--server", server_url])
        assert info.value.code == 1 and "400 INVALID_ARGUMENT" in capsys.readouterr().err

"""HTTP-specific SDK behaviour: multipart uploads (encoded images, PNG depth, PLY), the
request deadline header, body limits, the async client."""

from __future__ import annotations

import asyncio

import cv2
import numpy as np
import pytest

from lcd.client import AsyncLCDClient, LCDClient, LCDError

from lcdtest.helpers import crop, image_patches, point_patches

TOL = 1e-5


def png(image: np.ndarray) -> bytes:
    """PNG bytes by OpenCV (RGB or 16-bit grey), independent of the SDK's own encoder."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def ply(cloud: np.ndarray) -> bytes:
    """Binary little-endian PLY of a (M, 6) cloud with float colours."""
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(cloud)}\n"
        + "".join(f"property float {n}\n" for n in ("x", "y", "z", "red", "green", "blue"))
        + "end_header\n"
    )
    return header.encode() + np.ascontiguousarray(cloud, "<f4").tobytes()


class TestDescribeImageUpload:
    def test_encoded_bytes_equal_array(self, http_client, scene):
        color = scene.frame(0).color
        kp = np.array([[40.0, 30.0], [90.0, 70.0]], np.float32)
        a, va = http_client.describe_image(image=color, keypoints=kp, patch_size=32)  # JSON NDArray
        b, vb = http_client.describe_image(image=png(color), keypoints=kp, patch_size=32)  # multipart
        assert va.tolist() == vb.tolist() == [True, True]
        np.testing.assert_array_equal(a, b)

    def test_file_paths_and_depth_png(self, http_client, grpc_client, scene, tmp_path):
        frame = scene.frame(1)
        raw = np.rint(frame.depth * 5000).astype(np.uint16)  # TUM's scale: 5000 units per metre
        (tmp_path / "color.png").write_bytes(png(frame.color))
        (tmp_path / "depth.png").write_bytes(png(raw))
        kp = np.array([[80.0, 60.0], [50.0, 40.0]], np.float32)
        a, va = http_client.describe_image(image=tmp_path / "color.png", keypoints=kp, depth=str(tmp_path / "depth.png"),
                                           intrinsics=scene.intrinsics, depth_scale=5000)
        # the same depth as a uint16 tensor over gRPC
        b, vb = grpc_client.describe_image(image=frame.color, keypoints=kp, depth=raw, intrinsics=scene.intrinsics, depth_scale=5000)
        assert va.all() and va.tolist() == vb.tolist()
        np.testing.assert_array_equal(a, b)

    def test_non_image_upload(self, http_client):
        with pytest.raises(LCDError) as info:
            http_client.describe_image(image=b"certainly not a PNG", keypoints=[[1.0, 2.0]], patch_size=8)
        assert info.value.status == 400 and "not a PNG or JPEG" in info.value.message
        assert http_client.ready()


class TestDescribePointsUpload:
    def test_ply_equals_array(self, http_client, clouds, tmp_path):
        cloud = crop(clouds[1], 0.6)
        (tmp_path / "cloud.ply").write_bytes(ply(cloud))
        a, ka, _ = http_client.describe_points(cloud=cloud, voxel_size=0.3)
        b, kb, _ = http_client.describe_points(cloud=tmp_path / "cloud.ply", voxel_size=0.3)
        np.testing.assert_array_equal(ka, kb)
        np.testing.assert_allclose(a, b, atol=TOL)


class TestSearchUpload:
    def test_encoded_bytes_equal_array(self, http_client, scene, clouds):
        http_client.add_submap("upload-search", crop(clouds[3], 1.0))
        color = scene.frame(3).color
        a, b = http_client.search_submaps(color, k=3), http_client.search_submaps(png(color), k=3)
        assert [h["id"] for h in a] == [h["id"] for h in b] and "upload-search" in {h["id"] for h in a}
        np.testing.assert_allclose([h["score"] for h in a], [h["score"] for h in b], atol=1e-6)


class TestDeadline:
    def test_expired_deadline_is_the_servers_504(self, tight_server):
        # X-Request-Timeout: 0.1 s; the tight server holds requests 400 ms, the client waits 1.1 s
        with LCDClient(tight_server.url, retries=0) as client:
            with pytest.raises(LCDError) as info:
                client.describe_image(patches=image_patches(4), timeout=0.1)
            assert info.value.status == 504 and info.value.code == "DEADLINE_EXCEEDED"
            assert "deadline exceeded" in info.value.message
            assert client.describe_image(patches=image_patches(4), timeout=10.0).shape[0] == 4


class TestLimits:
    def test_body_over_the_limit(self, tight_server):
        with LCDClient(tight_server.url, retries=0) as client:
            with pytest.raises(LCDError) as info:
                client.describe_points(patches=point_patches(50))  # 1.6 MB of JSON > 1 MiB
            assert info.value.status == 413 and info.value.code == "RESOURCE_EXHAUSTED"
            assert "exceeds the limit" in info.value.message
            assert client.ready()


class TestAsyncClient:
    def test_concurrent_mixed_sizes(self, server, reference):
        sizes = [1, 300, 5, 64, 2, 257]

        async def main():
            async with AsyncLCDClient(server.url, timeout=60.0) as client:
                images = [image_patches(n, seed=20 + i) for i, n in enumerate(sizes)]
                points = [point_patches(n, seed=20 + i) for i, n in enumerate([3, 1, 8])]
                calls = [client.describe_image(patches=p) for p in images] + [client.describe_points(patches=p) for p in points]
                out = await asyncio.gather(*calls)
                stream = [d async for d in client.describe_points_stream(points)]
                return images, points, out, stream, await client.ready(), await client.health()

        images, points, out, stream, ready, alive = asyncio.run(main())
        assert ready and alive
        for p, d in zip(images, out):
            np.testing.assert_allclose(d, reference("patch_encoder", p / np.float32(255)), atol=TOL)
        for p, d, s in zip(points, out[len(images) :], stream):
            np.testing.assert_allclose(d, reference("point_encoder", p), atol=TOL)
            np.testing.assert_array_equal(d, s)

    def test_async_errors(self, server):
        async def main():
            async with AsyncLCDClient(server.url) as client:
                with pytest.raises(LCDError) as info:
                    await client.match(np.zeros((2, 8), np.float32), np.zeros((2, 9), np.float32))
                return info.value

        err = asyncio.run(main())
        assert err.status == 400 and "same descriptor size" in err.message


class TestTransportErrors:
    def test_unreachable_is_unavailable(self):
        from lcdtest.servers import free_port

        with LCDClient(f"http://127.0.0.1:{free_port()}", retries=0, timeout=2.0) as client:
            with pytest.raises(LCDError) as info:
                client.model_card()
        assert info.value.status == 503 and info.value.code == "UNAVAILABLE" and info.value.retryable


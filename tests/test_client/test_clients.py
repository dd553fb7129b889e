"""Every SDK method, over REST (LCDClient) and gRPC (LCDGrpcClient), against a real ``lcd serve``.

The ``sdk`` fixture runs each test once per transport; results must equal
onnxruntime run directly on the bundle files, and the two transports must agree.
"""

from __future__ import annotations

import numpy as np
import pytest

from lcd.client import LCDError

from lcdtest.helpers import crop, image_patches, point_patches

TOL = 1e-5


class TestDescribeImage:
    def test_patches_uint8(self, sdk, reference):
        patches = image_patches(5, seed=1)
        d = sdk.describe_image(patches=patches)
        assert d.dtype == np.float32 and d.shape[0] == 5
        np.testing.assert_allclose(d, reference("patch_encoder", patches / np.float32(255)), atol=TOL)

    def test_patches_float(self, sdk, reference):
        patches = image_patches(3, seed=2, dtype=np.float32)
        np.testing.assert_allclose(sdk.describe_image(patches=patches), reference("patch_encoder", patches), atol=TOL)

    def test_image_keypoints_patch_size(self, sdk, scene, http_client, grpc_client):
        color = scene.frame(0).color
        kp = np.array([[40.0, 30.0], [80.0, 60.0], [2.0, 2.0]], np.float32)  # the last one's patch leaves the image
        d, valid = sdk.describe_image(image=color, keypoints=kp, patch_size=24)
        assert d.shape[0] == 3 and valid.dtype == bool and valid.tolist() == [True, True, False]
        assert np.allclose(np.linalg.norm(d[valid], axis=1), 1, atol=1e-4) and not d[~valid].any()

    def test_image_depth_intrinsics(self, sdk, scene):
        frame = scene.frame(1)
        kp = np.array([[80.0, 60.0], [60.0, 50.0]], np.float32)
        d, valid = sdk.describe_image(image=frame.color, keypoints=kp, depth=frame.depth, intrinsics=scene.intrinsics)
        assert valid.all() and d.shape[0] == 2

    def test_transports_agree(self, scene, http_client, grpc_client):
        frame = scene.frame(2)
        kp = np.array([[50.0, 40.0], [100.0, 70.0]], np.float32)
        kwargs = dict(image=frame.color, keypoints=kp, depth=frame.depth, intrinsics=scene.intrinsics)
        (a, va), (b, vb) = http_client.describe_image(**kwargs), grpc_client.describe_image(**kwargs)
        assert va.tolist() == vb.tolist()
        np.testing.assert_array_equal(a, b)

    def test_exception(self, sdk):
        with pytest.raises(ValueError, match="either patches"):
            sdk.describe_image()
        with pytest.raises(LCDError) as info:
            sdk.describe_image(patches=np.zeros((2, 63, 63, 3), np.uint8))
        assert info.value.status == 400 and info.value.code == "INVALID_ARGUMENT"
        assert "(N, 64, 64, 3)" in info.value.message and "(2, 63, 63, 3)" in info.value.message


class TestDescribePoints:
    def test_patches(self, sdk, reference):
        patches = point_patches(6, seed=3)
        np.testing.assert_allclose(sdk.describe_points(patches=patches), reference("point_encoder", patches), atol=TOL)

    def test_cloud_keypoints(self, sdk, clouds):
        cloud = clouds[0]
        kp = np.concatenate([cloud[::600, :3], [[50.0, 50.0, 50.0]]]).astype(np.float32)  # the last one is far from every point
        d, used, valid = sdk.describe_points(cloud=cloud, keypoints=kp)
        # one row per keypoint, in order, with a valid mask (as describe_image)
        assert d.shape[0] == len(kp) == len(valid) and used.shape == kp.shape and np.allclose(used, kp)
        assert valid[:-1].any() and not valid[-1] and not d[~valid].any()
        np.testing.assert_allclose(np.linalg.norm(d[valid], axis=1), 1.0, atol=1e-5)

    def test_cloud_voxel_size(self, sdk, clouds, http_client, grpc_client):
        d, used, valid = sdk.describe_points(cloud=crop(clouds[1], 0.9), voxel_size=0.3)
        assert len(d) == len(used) == len(valid) > 0 and valid.any()

    def test_transports_agree(self, clouds, http_client, grpc_client):
        part = crop(clouds[3], 0.9)
        a, ka, va = http_client.describe_points(cloud=part, voxel_size=0.3)
        b, kb, vb = grpc_client.describe_points(cloud=part, voxel_size=0.3)
        np.testing.assert_array_equal(ka, kb)
        np.testing.assert_array_equal(va, vb)
        np.testing.assert_array_equal(a, b)

    def test_axes_fragment_and_map(self, sdk, scene):
        """A fragment in its first camera's axes and a map in world axes give the same patches once ``axes`` says where the patch axes are.

        The convention of a camera-axes model: a 3D patch is cut in the capturing camera's
        axes. The fragment is already in them (no ``axes``); the map is in world axes, so the
        client passes the camera-to-world pose and the server cuts its cubes in those axes.
        """
        from lcd.geometry import rigid_inverse, transform
        from lcd.patches import cloud_from_frame

        frame = scene.frame(1)
        world = cloud_from_frame(frame)  # the map: world axes
        local = world.copy()
        local[:, :3] = transform(rigid_inverse(frame.pose), world[:, :3])  # the fragment: camera-1 axes
        kp_world = world[::500, :3]
        kp_local = local[::500, :3]
        a, _, va = sdk.describe_points(cloud=local, keypoints=kp_local)
        b, _, vb = sdk.describe_points(cloud=world, keypoints=kp_world, axes=frame.pose)
        c, _, _ = sdk.describe_points(cloud=world, keypoints=kp_world)  # world-axes cubes: other patches
        assert va.tolist() == vb.tolist() and va.sum() >= 5
        cos_ab = np.sum(a[va] * b[va], axis=1)
        cos_ac = np.sum(a[va] * c[va], axis=1)
        assert np.max(1 - cos_ab) < 1e-5, cos_ab  # the same patches, up to float rounding
        assert np.median(1 - cos_ac) > 1e-4, cos_ac  # the test model's descriptors are close together; world cubes still differ

    def test_exception(self, sdk):
        bad = point_patches(2)
        bad[0, 0, 0] = np.nan
        with pytest.raises(LCDError) as info:
            sdk.describe_points(patches=bad)
        assert info.value.code == "INVALID_ARGUMENT" and "NaN" in info.value.message


class TestDescribePointsStream:
    def test_order(self, sdk, reference):
        sizes = [3, 1, 7, 2]
        chunks = [point_patches(n, seed=10 + i) for i, n in enumerate(sizes)]
        out = list(sdk.describe_points_stream(chunks))
        assert [len(o) for o in out] == sizes
        for chunk, d in zip(chunks, out):
            np.testing.assert_allclose(d, reference("point_encoder", chunk), atol=TOL)

    def test_cloud_chunks(self, sdk, clouds):
        out = list(sdk.describe_points_stream([{"cloud": crop(clouds[1], 0.9), "voxel_size": 0.4}, point_patches(2)]))
        (d, kp, valid), d2 = out
        assert len(d) == len(kp) == len(valid) > 0 and d2.shape[0] == 2


class TestMatch:
    def test_smoke(self, sdk):
        rng = np.random.default_rng(0)
        a = rng.standard_normal((20, 16)).astype(np.float32)
        perm = rng.permutation(20)
        b = a[perm] + 0.01 * rng.standard_normal((20, 16)).astype(np.float32)
        matches, distances = sdk.match(a, b)
        assert matches.dtype == np.int64 and matches.shape == (20, 2) and distances.dtype == np.float32
        assert (perm[matches[:, 1]] == matches[:, 0]).all()
        np.testing.assert_allclose(distances, np.linalg.norm(a[matches[:, 0]] - b[matches[:, 1]], axis=1), atol=1e-3)  # the server computes L2 via dot products in float32

    def test_max_distance(self, sdk):
        a = np.eye(4, dtype=np.float32)
        b = np.eye(4, dtype=np.float32) * np.array([[1.0], [1.0], [0.0], [0.0]], np.float32)
        matches, _ = sdk.match(a, b, mutual=False, max_distance=0.5)
        assert matches.tolist() == [[0, 0], [1, 1]]

    def test_empty_result(self, sdk):
        matches, distances = sdk.match(np.eye(3, dtype=np.float32), np.eye(3, dtype=np.float32) * 5, max_distance=0.1)
        assert matches.shape == (0, 2) and distances.shape == (0,)


class TestReconstruct:
    @pytest.mark.parametrize("domain,graph", [("image", "patch_decoder"), ("points", "point_decoder")])
    def test_decoders(self, sdk, reference, card, domain, graph):
        d = np.random.default_rng(1).standard_normal((3, card["descriptor_dim"])).astype(np.float32)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        out = sdk.reconstruct(d, domain)
        assert out.shape == ((3, 64, 64, 3) if domain == "image" else (3, 1024, 6))
        np.testing.assert_allclose(out, reference(graph, d), atol=TOL)

    def test_exception(self, sdk, card):
        with pytest.raises(LCDError) as info:
            sdk.reconstruct(np.zeros((1, card["descriptor_dim"]), np.float32), "voxels")
        assert info.value.code == "INVALID_ARGUMENT" and "'image' or 'points'" in info.value.message


class TestSubmaps:
    def test_lifecycle(self, sdk, clouds, scene, request):
        prefix = request.node.callspec.id  # separate ids per transport: the server is shared
        ids = [f"{prefix}-room-{i}" for i in range(2)]
        parts = [crop(clouds[1 if prefix == "http" else 3], 1.0), crop(clouds[2], 0.5)]
        for i, (sid, part) in enumerate(zip(ids, parts)):
            record = sdk.add_submap(sid, part, {"frame": i, "tags": ["synthetic"]})
            assert record["id"] == sid and record["metadata"] == {"frame": i, "tags": ["synthetic"]}
            assert record["num_points"] == len(part) and record["num_descriptors"] > 0
        listed = {s["id"]: s for s in sdk.list_submaps()}
        assert set(ids) <= set(listed) and listed[ids[1]]["metadata"]["frame"] == 1
        assert sdk.get_submap(ids[0])["num_descriptors"] == listed[ids[0]]["num_descriptors"]
        hits = sdk.search_submaps(scene.frame(1).color, k=10)
        assert set(ids) <= {h["id"] for h in hits}
        scores = [h["score"] for h in hits]
        assert scores == sorted(scores, reverse=True)
        assert {h["id"]: h["metadata"] for h in hits}[ids[0]] == {"frame": 0, "tags": ["synthetic"]}
        sdk.delete_submap(ids[0])
        assert ids[0] not in {s["id"] for s in sdk.list_submaps()}
        with pytest.raises(LCDError) as info:
            sdk.get_submap(ids[0])
        assert info.value.status == 404 and info.value.code == "NOT_FOUND" and ids[0] in info.value.message
        with pytest.raises(LCDError) as info:
            sdk.delete_submap(ids[0])
        assert info.value.code == "NOT_FOUND"


    def test_transports_agree(self, http_client, grpc_client, clouds, scene):
        http_client.add_submap("agree", crop(clouds[3], 1.0), {"by": "http"})
        kwargs = dict(k=50, patch_size=48, grid_step=24)
        a = http_client.search_submaps(scene.frame(3).color, **kwargs)
        b = grpc_client.search_submaps(scene.frame(3).color, **kwargs)
        assert [h["id"] for h in a] == [h["id"] for h in b] and "agree" in {h["id"] for h in b}
        np.testing.assert_allclose([h["score"] for h in a], [h["score"] for h in b], atol=1e-6)
        assert grpc_client.get_submap("agree") == http_client.get_submap("agree")
        grpc_client.delete_submap("agree")

class TestHealth:
    def test_alive_and_ready(self, sdk):
        assert sdk.health() and sdk.ready()

    def test_unreachable(self, sdk):
        from lcd.client import LCDClient, LCDGrpcClient
        from lcdtest.servers import free_port

        port = free_port()
        other = LCDClient(f"http://127.0.0.1:{port}", timeout=1.0) if isinstance(sdk, LCDClient) else LCDGrpcClient(f"127.0.0.1:{port}", timeout=1.0)
        with other:
            assert not other.health() and not other.ready()


class TestModelCard:
    def test_card(self, sdk, card):
        got = sdk.model_card()
        assert got["name"] == card["name"] and got["descriptor_dim"] == card["descriptor_dim"]
        assert got["files"] == card["files"]


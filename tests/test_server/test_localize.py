"""POST /localize and rpc Localize of a real ``lcd serve`` (the shared loopback server), and the SDK's localize.

The served model may be untrained, so these tests hold the contract, not the pose: the
reply's shapes and counts agree with each other, matched pixels are SIFT keypoints of the
query, matched points are keypoints of the map, every transport gives the same answer,
and bad input is a clear 4xx / INVALID_ARGUMENT / NOT_FOUND. (That a right pose comes
back from right correspondences is tested on the library, tests/test_localize.py.)
"""

from __future__ import annotations

import json

import cv2
import grpc
import numpy as np
import pytest

from lcd import arrays
from lcd.client import LCDError, Localization
from lcd.localize import detect_keypoints
from lcd.patches import image_boxes
from lcd.codec import from_tensor, to_tensor
from lcd.v1 import lcd_pb2

enc = arrays.encode
dec = arrays.decode
SUBMAP = "loc-room"
# ratio 1.0 keeps every mutual nearest neighbour: an untrained model's descriptors pass few ratio tests
OPTS = {"ratio": 1.0}


def png(image: np.ndarray) -> bytes:
    return cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))[1].tobytes()


def ply(cloud: np.ndarray) -> bytes:
    props = "".join(f"property float {n}\n" for n in ("x", "y", "z", "red", "green", "blue"))
    return f"ply\nformat binary_little_endian 1.0\nelement vertex {len(cloud)}\n{props}end_header\n".encode() + cloud.astype("<f4").tobytes()


@pytest.fixture(scope="module")
def intr(scene) -> dict:
    return scene.intrinsics.to_dict()


@pytest.fixture(scope="module")
def submap(client, clouds):
    """A stored submap of frame 0's cloud (0.3 m voxel grid on the shared server)."""
    r = client.post("/submaps", json={"id": SUBMAP, "cloud": enc(clouds[0]), "metadata": {"frame": 0}})
    assert r.status_code == 200, r.text
    return r.json()


@pytest.fixture(scope="module")
def map_keypoints(client, clouds, submap):
    """The submap's 3D keypoints: a cloud described on the same voxel grid gives the same ones."""
    r = client.post("/describe/points", json={"cloud": enc(clouds[0]), "voxel_size": submap["voxel_size"]})
    assert r.status_code == 200, r.text
    return dec(r.json()["keypoints"])



@pytest.fixture(scope="module")
def rest_reply(client, scene, intr, submap) -> dict:
    r = client.post("/localize", json={"image": enc(scene.colors[1]), "intrinsics": intr, "submap_id": SUBMAP, **OPTS})
    assert r.status_code == 200, r.text
    return r.json()


def _from_rest(body: dict) -> dict:
    return {"success": body["success"], "reason": body["reason"], "pose": None if body["pose"] is None else np.asarray(body["pose"]),
            "num_inliers": body["num_inliers"], "num_matches": body["num_matches"], "num_keypoints": body["num_keypoints"],
            "num_points": body["num_points"], "uv": dec(body["uv"]), "xyz": dec(body["xyz"]), "inliers": np.asarray(body["inliers"], bool)}


def _from_grpc(reply: lcd_pb2.LocalizeReply) -> dict:
    return {"success": reply.success, "reason": reply.reason, "pose": from_tensor(reply.pose, "pose") if reply.HasField("pose") else None,
            "num_inliers": reply.num_inliers, "num_matches": reply.num_matches, "num_keypoints": reply.num_keypoints,
            "num_points": reply.num_points, "uv": from_tensor(reply.uv, "uv"), "xyz": from_tensor(reply.xyz, "xyz"),
            "inliers": from_tensor(reply.inliers, "inliers")}


def _from_sdk(loc: Localization) -> dict:
    assert isinstance(loc, Localization)
    return {k: getattr(loc, k) for k in ("success", "reason", "pose", "num_inliers", "num_matches", "num_keypoints", "num_points", "uv", "xyz", "inliers")}


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], np.ndarray) or isinstance(b[key], np.ndarray):
            assert a[key] is not None and b[key] is not None, key
            assert a[key].dtype == b[key].dtype, key
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        else:
            assert a[key] == b[key], key


def assert_contract(r: dict, image: np.ndarray, num_points: int) -> None:
    m = r["num_matches"]
    assert r["uv"].shape == (m, 2) and r["uv"].dtype == np.float32
    assert r["xyz"].shape == (m, 3) and r["xyz"].dtype == np.float32
    assert r["inliers"].shape == (m,) and r["inliers"].dtype == bool
    assert r["num_inliers"] == int(r["inliers"].sum()) and 0 <= r["num_inliers"] <= m
    # mutual nearest neighbours: each 2D and each 3D descriptor in at most one match
    assert m <= min(r["num_keypoints"], r["num_points"]) and len({tuple(p) for p in r["xyz"].tolist()}) == m
    assert r["num_points"] == num_points
    h, w = image.shape[:2]
    assert ((r["uv"] >= 0) & (r["uv"] < [w, h])).all()
    if r["success"]:
        pose = r["pose"]
        assert r["reason"] == "ok" and pose.shape == (4, 4) and pose.dtype == np.float64
        np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-6)
        np.testing.assert_array_equal(pose[3], [0, 0, 0, 1])
    else:
        assert r["pose"] is None and r["reason"] and r["num_inliers"] == 0


class TestLocalize:
    def test_reply_keeps_the_contract(self, rest_reply, scene, submap):
        r = _from_rest(rest_reply)
        assert_contract(r, scene.colors[1], submap["num_descriptors"])
        assert r["num_matches"] > 0  # something to check below

    def test_matches_are_query_keypoints_and_map_points(self, rest_reply, scene, map_keypoints):
        r = _from_rest(rest_reply)
        # the server's default footprint is 64 px, so keypoints stay 32 px from the border; each is described
        # at 0.7, 1 and 1.4 times it (LCD_LOCALIZE_SCALES), where that patch fits the image
        sift = detect_keypoints(scene.colors[1], max_keypoints=1024, margin_px=32)
        fits = [image_boxes(sift, scene.colors[1].shape[:2], None, None, round(64 * k))[1].sum() for k in (0.7, 1.0, 1.4)]
        assert fits[1] == len(sift) and fits[0] == len(sift) and r["num_keypoints"] == sum(fits) > 2 * len(sift)
        for uv in r["uv"]:
            assert np.abs(sift - uv).max(axis=1).min() == 0
        for xyz in r["xyz"]:
            assert np.abs(map_keypoints - xyz).max(axis=1).min() <= 1e-6

    def test_every_transport_agrees(self, rest_reply, client, stub, sdk_http, sdk_grpc, scene, intr):
        image = scene.colors[1]
        want = _from_rest(rest_reply)
        multipart = client.post("/localize", files={"image": ("q.png", png(image), "image/png")},
                                data={"intrinsics": json.dumps(intr), "submap_id": SUBMAP, "ratio": "1.0"})
        assert multipart.status_code == 200, multipart.text
        assert_same(want, _from_rest(multipart.json()))
        request = lcd_pb2.LocalizeRequest(image_array=to_tensor(image), intrinsics=lcd_pb2.Intrinsics(**intr), submap_id=SUBMAP, ratio=1.0)
        assert_same(want, _from_grpc(stub.Localize(request)))
        assert_same(want, _from_grpc(stub.Localize(lcd_pb2.LocalizeRequest(image=png(image), intrinsics=lcd_pb2.Intrinsics(**intr), submap_id=SUBMAP, ratio=1.0))))
        for sdk in (sdk_http, sdk_grpc):
            assert_same(want, _from_sdk(sdk.localize(image, scene.intrinsics, submap_id=SUBMAP, **OPTS)))
            assert_same(want, _from_sdk(sdk.localize(png(image), intr, submap_id=SUBMAP, **OPTS)))

    def test_a_cloud_equals_its_submap(self, rest_reply, client, sdk_http, sdk_grpc, scene, intr, clouds):
        want = _from_rest(rest_reply)
        image, cloud = scene.colors[1], clouds[0]
        # each call describes the cloud again: one per way in (REST JSON, REST multipart PLY, gRPC cloud_ply), not every combination
        r = client.post("/localize", json={"image": enc(image), "intrinsics": intr, "cloud": enc(cloud), **OPTS})
        assert r.status_code == 200, r.text
        assert_same(want, _from_rest(r.json()))
        assert_same(want, _from_sdk(sdk_http.localize(png(image), intr, cloud=cloud, **OPTS)))  # multipart: the SDK writes the PLY
        assert_same(want, _from_sdk(sdk_grpc.localize(image, intr, cloud=ply(cloud), **OPTS)))  # PLY bytes travel as cloud_ply

    def test_depth_sets_the_footprint(self, client, sdk_grpc, scene, intr, submap):
        image, depth = scene.colors[1], scene.depths[1]
        lcd = {**OPTS, "method": "lcd"}  # the 2D-3D route (auto registers a depth query to a bare cloud)
        r = client.post("/localize", json={"image": enc(image), "intrinsics": intr, "submap_id": SUBMAP, "depth": enc(depth), **lcd})
        assert r.status_code == 200, r.text
        got = _from_rest(r.json())
        assert_contract(got, image, submap["num_descriptors"])
        # no fixed footprint: keypoints are not held off the border, every one has a depth
        assert got["num_keypoints"] > len(detect_keypoints(image, 1024, margin_px=32))
        assert_same(got, _from_sdk(sdk_grpc.localize(image, intr, submap_id=SUBMAP, depth=depth, **lcd)))

    def test_options_are_applied(self, client, scene, intr, submap):
        r = client.post("/localize", json={"image": enc(scene.colors[1]), "intrinsics": intr, "submap_id": SUBMAP, "max_keypoints": 5, "patch_size": 16, **OPTS})
        assert r.status_code == 200, r.text
        sift = detect_keypoints(scene.colors[1], 5, margin_px=8)
        fits = [image_boxes(sift, scene.colors[1].shape[:2], None, None, round(16 * k))[1].sum() for k in (0.7, 1.0, 1.4)]
        assert len(sift) == 5 and fits[1] == 5 and r.json()["num_keypoints"] == sum(fits)  # a fixed footprint is scaled too

    def test_no_pose_is_200_with_a_reason(self, client, sdk_http, scene, intr, submap):
        flat = np.full_like(scene.colors[1], 128)
        r = client.post("/localize", json={"image": enc(flat), "intrinsics": intr, "submap_id": SUBMAP})
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["success"] is False and body["pose"] is None and "keypoint" in body["reason"] and body["num_matches"] == 0
        loc = sdk_http.localize(scene.colors[1], intr, submap_id=SUBMAP, ratio=0.01)  # a ratio no match passes
        assert not loc.success and loc.pose is None and loc.num_matches == 0 and "too few matches" in loc.reason

    def test_openapi_documents_json_and_multipart(self, client):
        paths = client.get("/openapi.json").json()["paths"]
        for path in ("/localize", "/depth/complete"):
            content = paths[path]["post"]["requestBody"]["content"]
            assert {"application/json", "multipart/form-data"} <= set(content), path
        assert "submap_id" in paths["/localize"]["post"]["requestBody"]["content"]["application/json"]["schema"]["properties"]

    def test_no_500_was_served(self, client, submap):
        text = client.get("/metrics").text
        assert 'route="/localize"' in text
        assert not [line for line in text.splitlines() if 'route="/localize"' in line and 'status="500"' in line]


IMG = np.zeros((48, 64, 3), np.uint8)
K = {"fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}
CLOUD = np.concatenate([np.random.default_rng(0).uniform(-1, 1, (200, 3)), np.full((200, 3), 0.5)], axis=1).astype(np.float32)


def body(**fields) -> dict:
    base = {"image": enc(IMG), "intrinsics": K, "submap_id": SUBMAP}
    base.update(fields)
    return {k: v for k, v in base.items() if v is not None}


BAD_REST = [
    # (name, request kwargs, status, phrase in the message)
    ("unknown submap", {"json": body(submap_id="no-such-map")}, 404, "no-such-map"),
    ("bad submap id", {"json": body(submap_id="../etc")}, 400, "submap id"),
    ("submap and cloud", {"json": body(cloud=enc(CLOUD))}, 400, "at most one of submap_id or cloud"),
    ("retrieval on an image too small for its grid", {"json": body(submap_id=None)}, 400, "too small for 96 px patches"),
    ("features with a cloud", {"json": body(submap_id=None, cloud=enc(CLOUD), method="features")}, 400, "a cloud has no keyframe features"),
    ("unknown method", {"json": body(method="sift")}, 400, "method"),
    ("candidates with a submap", {"json": body(candidates=2)}, 400, "candidates go with retrieval"),
    ("no intrinsics", {"json": body(intrinsics=None)}, 400, "intrinsics"),
    ("zero focal length", {"json": body(intrinsics={**K, "fx": 0.0})}, 400, "fx, fy > 0"),
    ("intrinsics missing cy", {"json": body(intrinsics={"fx": 50.0, "fy": 50.0, "cx": 31.5})}, 400, "cy"),
    ("intrinsics of another size", {"json": body(intrinsics={**K, "width": 640, "height": 480})}, 400, "640x480"),
    ("grey image", {"json": body(image=enc(np.zeros((48, 64), np.uint8)))}, 400, "(H, W, 3)"),
    ("float image", {"json": body(image=enc(np.zeros((48, 64, 3), np.float32)))}, 400, "uint8"),
    ("ratio over 1", {"json": body(ratio=1.5)}, 400, "ratio"),
    ("no keypoints asked", {"json": body(max_keypoints=0)}, 400, "max_keypoints"),
    ("too many keypoints", {"json": body(max_keypoints=10**6)}, 400, "max_keypoints"),
    ("negative threshold", {"json": body(reprojection_px=-1.0)}, 400, "reprojection_px"),
    ("zero patch size", {"json": body(patch_size=0)}, 400, "patch_size"),
    ("depth and patch size", {"json": body(depth=enc(np.ones((48, 64), np.float32)), patch_size=8)}, 400, "not both"),
    ("depth of another shape", {"json": body(depth=enc(np.ones((10, 10), np.float32)))}, 400, "depth must have shape (48, 64)"),
    ("cloud of xyz only", {"json": body(submap_id=None, cloud=enc(CLOUD[:, :3]))}, 400, "cloud must have shape (M, 6)"),
    ("cloud with NaN", {"json": body(submap_id=None, cloud=enc(np.full((4, 6), np.nan, np.float32)))}, 400, "NaN or Inf"),
    ("cloud rgb range", {"json": body(submap_id=None, cloud=enc(CLOUD * 255))}, 400, "rgb must lie in [0, 1]"),
    ("unknown field", {"json": body(colour=1)}, 400, "colour: Extra inputs"),
    ("multipart without image", {"files": {"cloud": ("c.ply", b"ply")}, "data": {"intrinsics": json.dumps(K)}}, 400, "image: Field required"),
    ("multipart non-image", {"files": {"image": ("x.png", b"not an image")}, "data": {"intrinsics": json.dumps(K), "submap_id": SUBMAP}}, 400, "not a PNG or JPEG"),
    ("multipart not a PLY", {"files": {"image": ("x.png", png(IMG)), "cloud": ("c.ply", b"hello")}, "data": {"intrinsics": json.dumps(K)}}, 400, "not a PLY"),
    ("multipart bad number", {"files": {"image": ("x.png", png(IMG))}, "data": {"intrinsics": json.dumps(K), "submap_id": SUBMAP, "max_keypoints": "many"}}, 400, "max_keypoints: Input should be a valid integer"),
]


class TestLocalizeBadInput:
    @pytest.mark.parametrize("name,kwargs,status,phrase", BAD_REST, ids=[b[0] for b in BAD_REST])
    def test_rest_says_what_is_wrong(self, client, submap, name, kwargs, status, phrase):
        r = client.post("/localize", **kwargs)
        assert r.status_code == status, r.text
        err = r.json()["error"]
        assert err["code"] == {400: "INVALID_ARGUMENT", 404: "NOT_FOUND"}[status] and phrase in err["message"], err["message"]

    @pytest.mark.parametrize(
        "fields,code,phrase",
        [
            ({"submap_id": "no-such-map"}, grpc.StatusCode.NOT_FOUND, "no-such-map"),
            ({}, grpc.StatusCode.INVALID_ARGUMENT, "too small for 96 px patches"),
            ({"submap_id": SUBMAP, "intrinsics": None}, grpc.StatusCode.INVALID_ARGUMENT, "intrinsics"),
            ({"submap_id": SUBMAP, "intrinsics": lcd_pb2.Intrinsics(fx=-1, fy=50, cx=31.5, cy=23.5)}, grpc.StatusCode.INVALID_ARGUMENT, "fx, fy > 0"),
            ({"submap_id": SUBMAP, "image_array": None}, grpc.StatusCode.INVALID_ARGUMENT, "needs image or image_array"),
            ({"submap_id": SUBMAP, "image_array": to_tensor(np.zeros((4, 4), np.uint8))}, grpc.StatusCode.INVALID_ARGUMENT, "(H, W, 3)"),
            ({"cloud": to_tensor(CLOUD[:, :3])}, grpc.StatusCode.INVALID_ARGUMENT, "(M, 6)"),
            ({"submap_id": SUBMAP, "ratio": 0.0}, grpc.StatusCode.INVALID_ARGUMENT, "ratio"),
        ],
        ids=["unknown submap", "retrieval, image too small", "no intrinsics", "bad focal", "no image", "grey image", "bad cloud", "zero ratio"],
    )
    def test_grpc_says_what_is_wrong(self, stub, submap, fields, code, phrase):
        request = {"image_array": to_tensor(IMG), "intrinsics": lcd_pb2.Intrinsics(**K), **fields}
        with pytest.raises(grpc.RpcError) as info:
            stub.Localize(lcd_pb2.LocalizeRequest(**{k: v for k, v in request.items() if v is not None}))
        assert info.value.code() == code and phrase in info.value.details(), info.value.details()

    def test_sdk_raises_lcderror(self, sdk_http, sdk_grpc, submap):
        for sdk in (sdk_http, sdk_grpc):
            with pytest.raises(LCDError) as info:
                sdk.localize(IMG, K, submap_id="no-such-map")
            assert info.value.status == 404 and info.value.code == "NOT_FOUND"
            with pytest.raises(LCDError) as info:
                sdk.localize(IMG, {**K, "fy": 0.0}, submap_id=SUBMAP)
            assert info.value.status == 400 and info.value.code == "INVALID_ARGUMENT" and "fx, fy > 0" in info.value.message
            with pytest.raises(ValueError, match="at most one of submap_id"):
                sdk.localize(IMG, K, submap_id=SUBMAP, cloud=CLOUD)

    def test_expired_deadline_is_504(self, client, submap):
        r = client.post("/localize", json=body(), headers={"X-Request-Timeout": "0.000001"})
        assert r.status_code == 504 and r.json()["error"]["code"] == "DEADLINE_EXCEEDED"

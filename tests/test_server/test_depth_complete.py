"""POST /depth/complete and rpc CompleteDepth of a real ``lcd serve`` (the shared loopback server), and the SDK's complete_depth.

The server's answer must be what lcd.depth gives with the bundle's ONNX graphs run by
onnxruntime directly (plan -> patch encoder -> point decoder -> assemble), whichever
transport carries it; bad input is a clear 4xx / INVALID_ARGUMENT.
"""

from __future__ import annotations

import json

import cv2
import grpc
import numpy as np
import pytest

from lcd import arrays
from lcd.client import LCDError
from lcd.depth import assemble_depth, plan_depth_patches, sample_sparse
from lcd.codec import from_tensor, to_tensor
from lcd.v1 import lcd_pb2

enc = arrays.encode
dec = arrays.decode
GRID = 12  # 144 patches: cheap, and enough to cover much of a 160x120 image


def png(image: np.ndarray) -> bytes:
    return cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))[1].tobytes()


@pytest.fixture(scope="module")
def frame(scene):
    return scene.frame(1)


@pytest.fixture(scope="module")
def samples(frame):
    """300 depth samples of frame 1: uv (S, 2) float32, z (S,) float32."""
    return sample_sparse(frame.depth, 300, seed=0)


@pytest.fixture(scope="module")
def intr(scene) -> dict:
    return scene.intrinsics.to_dict()



def rest(client, frame, samples, intr, **extra) -> np.ndarray:
    uv, z = samples
    r = client.post("/depth/complete", json={"image": enc(frame.color), "sparse_uv": enc(uv), "sparse_z": enc(z), "intrinsics": intr, **extra})
    assert r.status_code == 200, r.text
    return dec(r.json()["depth"])


@pytest.fixture(scope="module")
def rest_depth(client, frame, samples, intr) -> np.ndarray:
    return rest(client, frame, samples, intr, grid=GRID, pose=enc(frame.pose))


def library_depth(reference, frame, samples, grid: int, pose: np.ndarray | None) -> np.ndarray:
    """lcd.depth with the bundle's graphs run by onnxruntime: what the server must answer."""
    uv, z = samples
    intr = frame.intrinsics
    plan = plan_depth_patches(frame.color, uv, z, intr, grid=grid)
    clouds = np.zeros((len(plan), 1024, 6), np.float32)
    clouds[plan.valid] = reference("point_decoder", reference("patch_encoder", plan.patches[plan.valid]))
    R_cw = None if pose is None else pose[:3, :3].T
    return assemble_depth(plan, clouds, intr, intr.height, intr.width, R_cw=R_cw, sparse_uv=uv, sparse_z=z)


def assert_depth_close(got: np.ndarray, want: np.ndarray) -> None:
    """Equal up to float noise of batched inference: a decoded point on a pixel boundary may land
    one pixel over, so a handful of pixels may differ; everything else agrees to 1e-4."""
    assert got.shape == want.shape and got.dtype == np.float32
    differ = np.abs(got - want) > 1e-4
    assert differ.sum() <= max(3, differ.size // 1000), f"{differ.sum()} pixels differ"


class TestCompleteDepth:
    def test_dense_float32_of_the_image_shape(self, rest_depth, frame):
        assert rest_depth.shape == frame.depth.shape and rest_depth.dtype == np.float32
        assert np.isfinite(rest_depth).all() and rest_depth.min() >= 0
        assert (rest_depth > 0).sum() > 300  # more than the samples alone

    def test_samples_keep_their_depth(self, rest_depth, samples):
        uv, z = samples
        u, v = np.floor(uv + 0.5).astype(int).T
        np.testing.assert_array_equal(rest_depth[v, u], z)

    def test_equals_the_library_on_onnxruntime(self, rest_depth, reference, frame, samples):
        want = library_depth(reference, frame, samples, GRID, frame.pose)
        assert_depth_close(rest_depth, want)
        # zeros only where the library knows nothing either
        assert ((rest_depth == 0) ^ (want == 0)).sum() <= max(3, want.size // 1000)

    def test_pose_turns_map_axes_into_camera_axes(self, client, rest_depth, reference, frame, samples, intr):
        no_pose = rest(client, frame, samples, intr, grid=GRID)
        assert_depth_close(no_pose, library_depth(reference, frame, samples, GRID, None))
        np.testing.assert_array_equal(rest(client, frame, samples, intr, grid=GRID, pose=enc(np.eye(4))), no_pose)
        assert np.abs(no_pose - rest_depth).max() > 1e-3  # frame 1's camera is not aligned with the map

    def test_every_transport_agrees(self, rest_depth, client, stub, sdk_http, sdk_grpc, frame, samples, intr):
        uv, z = samples
        multipart = client.post(
            "/depth/complete", files={"image": ("f.png", png(frame.color), "image/png")},
            data={"sparse_uv": json.dumps(uv.tolist()), "sparse_z": json.dumps(z.tolist()), "intrinsics": json.dumps(intr),
                  "grid": str(GRID), "pose": json.dumps(frame.pose.tolist())},
        )
        assert multipart.status_code == 200, multipart.text
        np.testing.assert_array_equal(dec(multipart.json()["depth"]), rest_depth)
        request = lcd_pb2.CompleteDepthRequest(image_array=to_tensor(frame.color), sparse_uv=to_tensor(uv), sparse_z=to_tensor(z),
                                               intrinsics=lcd_pb2.Intrinsics(**intr), grid=GRID, pose=to_tensor(frame.pose))
        reply = stub.CompleteDepth(request)
        assert reply.model and reply.depth.dtype == "float32"
        np.testing.assert_array_equal(from_tensor(reply.depth, "depth"), rest_depth)
        for sdk, image in ((sdk_http, png(frame.color)), (sdk_grpc, frame.color)):  # the HTTP SDK's multipart, the gRPC SDK's tensor
            got = sdk.complete_depth(image, uv, z, frame.intrinsics, grid=GRID, pose=frame.pose)
            assert got.dtype == np.float32
            np.testing.assert_array_equal(got, rest_depth)


IMG = np.zeros((48, 64, 3), np.uint8)
K = {"fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5}
UV = np.array([[10.0, 10.0], [30.0, 20.0], [50.0, 40.0]], np.float32)
Z = np.array([1.0, 1.5, 2.0], np.float32)
SHEAR = np.eye(4)
SHEAR[0, 1] = 0.5


def body(**fields) -> dict:
    base = {"image": enc(IMG), "sparse_uv": enc(UV), "sparse_z": enc(Z), "intrinsics": K, "grid": 4}
    base.update(fields)
    return {k: v for k, v in base.items() if v is not None}


BAD_REST = [
    # (name, request kwargs, status, phrase in the message)
    ("no intrinsics", {"json": body(intrinsics=None)}, 400, "intrinsics"),
    ("negative focal length", {"json": body(intrinsics={**K, "fy": -5.0})}, 400, "fx, fy > 0"),
    ("intrinsics as a bad list", {"json": body(intrinsics=[50.0, 50.0])}, 400, "intrinsics must be"),
    ("uv of three columns", {"json": body(sparse_uv=enc(np.zeros((3, 3), np.float32)))}, 400, "sparse_uv must have shape (S, 2)"),
    ("z of another length", {"json": body(sparse_z=enc(Z[:2]))}, 400, "sparse_z must have shape (3,)"),
    ("zero depth", {"json": body(sparse_z=enc(np.array([1.0, 0.0, 2.0], np.float32)))}, 400, "> 0"),
    ("NaN in uv", {"json": body(sparse_uv=enc(np.full((3, 2), np.nan, np.float32)))}, 400, "NaN or Inf"),
    ("uv outside the image", {"json": body(sparse_uv=enc(np.array([[10.0, 10.0], [64.0, 20.0], [5.0, 5.0]], np.float32)))}, 400, "inside the 64x48 image"),
    ("no samples", {"json": body(sparse_uv=enc(np.zeros((0, 2), np.float32)), sparse_z=enc(np.zeros(0, np.float32)))}, 400, "empty"),
    ("zero grid", {"json": body(grid=0)}, 400, "grid must be an integer in [1, 100]"),
    ("grid over the cap", {"json": body(grid=101)}, 400, "grid must be an integer in [1, 100]"),
    ("too many samples", {"json": body(sparse_uv=enc(np.full((200_001, 2), 5.0, np.float32)), sparse_z=enc(np.ones(200_001, np.float32)))}, 413, "200001 depth samples"),
    ("pose of the wrong shape", {"json": body(pose=enc(np.eye(3)))}, 400, "pose must have shape (4, 4)"),
    ("pose not rigid", {"json": body(pose=enc(SHEAR))}, 400, "rigid"),
    ("grey image", {"json": body(image=enc(np.zeros((48, 64), np.uint8)))}, 400, "(H, W, 3)"),
    ("unknown field", {"json": body(samples=1)}, 400, "samples: Extra inputs"),
    ("missing sparse_z", {"json": body(sparse_z=None)}, 400, "sparse_z"),
    ("multipart without samples", {"files": {"image": ("x.png", png(IMG))}, "data": {"intrinsics": json.dumps(K)}}, 400, "sparse_uv: Field required"),
    ("multipart without image", {"files": {"depth": ("x.png", b"x")}, "data": {"sparse_uv": "[[1, 1]]", "sparse_z": "[1]"}}, 400, "unknown form field"),
    ("multipart bad grid", {"files": {"image": ("x.png", png(IMG))}, "data": {"sparse_uv": "[[1, 1]]", "sparse_z": "[1]", "intrinsics": json.dumps(K), "grid": "big"}}, 400, "grid: Input should be a valid integer"),
]


class TestCompleteDepthBadInput:
    @pytest.mark.parametrize("name,kwargs,status,phrase", BAD_REST, ids=[b[0] for b in BAD_REST])
    def test_rest_says_what_is_wrong(self, client, name, kwargs, status, phrase):
        r = client.post("/depth/complete", **kwargs)
        assert r.status_code == status, r.text
        err = r.json()["error"]
        assert err["code"] == {400: "INVALID_ARGUMENT", 413: "RESOURCE_EXHAUSTED"}[status] and phrase in err["message"], err["message"]

    @pytest.mark.parametrize(
        "fields,phrase",
        [
            ({"image_array": None}, "needs image or image_array"),
            ({"sparse_z": None}, "needs sparse_z"),
            ({"intrinsics": None}, "intrinsics"),
            ({"sparse_uv": to_tensor(UV.astype(np.float64) + [[100.0, 0.0]])}, "inside the 64x48 image"),
            ({"grid": 0}, "grid must be"),
            ({"pose": to_tensor(SHEAR)}, "rigid"),
        ],
        ids=["no image", "no z", "no intrinsics", "outside", "zero grid", "shear pose"],
    )
    def test_grpc_says_what_is_wrong(self, stub, fields, phrase):
        request = {"image_array": to_tensor(IMG), "sparse_uv": to_tensor(UV), "sparse_z": to_tensor(Z), "intrinsics": lcd_pb2.Intrinsics(**K), "grid": 4, **fields}
        with pytest.raises(grpc.RpcError) as info:
            stub.CompleteDepth(lcd_pb2.CompleteDepthRequest(**{k: v for k, v in request.items() if v is not None}))
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT and phrase in info.value.details(), info.value.details()

    def test_sdk_raises_lcderror(self, sdk_http, sdk_grpc):
        for sdk in (sdk_http, sdk_grpc):
            with pytest.raises(LCDError) as info:
                sdk.complete_depth(IMG, UV, -Z, K, grid=4)
            assert info.value.status == 400 and info.value.code == "INVALID_ARGUMENT" and "> 0" in info.value.message
            with pytest.raises(ValueError, match="intrinsics"):
                sdk.complete_depth(IMG, UV, Z, None)

    def test_no_500_was_served(self, client):
        text = client.get("/metrics").text
        assert 'route="/depth/complete"' in text
        assert not [line for line in text.splitlines() if 'route="/depth/complete"' in line and 'status="500"' in line]

"""The gRPC transport (lcd.server.grpc_api) through raw lcd.v1 stubs, against real ``lcd serve`` processes.

Shared ``server`` fixture for the RPCs; a ``tight`` server (64-patch queue, 400 ms
batching delay, 1 MiB receive limit) for limits, queue-full, deadlines and
a throw-away server for SIGTERM draining (cancellation: test_limits.py); in-process servers for
``create_grpc_server`` itself.
"""

from __future__ import annotations

import asyncio
import signal
import socket

import cv2
import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from lcdtest.helpers import crop, image_patches, metric, point_patches, wait_for
from lcd.codec import from_struct, from_tensor, to_struct, to_tensor
from lcd.server.grpc_api import SERVICE_NAME, create_grpc_server
from lcd.errors import InvalidInput
from lcd.v1 import lcd_pb2, lcd_pb2_grpc

from lcdtest.servers import ServerProcess

TOL = 1e-5
TIGHT = {
    "LCD_MAX_QUEUE_SIZE": "64",
    "LCD_MAX_QUEUE_DELAY_MS": "400",
    "LCD_DISPATCH_WHEN_IDLE": "false",  # strict delay: an idle server still holds a request 400 ms
    "LCD_RETRY_AFTER_S": "0",
    "LCD_GRPC_MAX_RECEIVE_BYTES": str(2**20),
}
OPTIONS = [("grpc.max_receive_message_length", -1), ("grpc.max_send_message_length", -1)]


@pytest.fixture(scope="module")
def channel(server):
    with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}", options=OPTIONS) as ch:
        yield ch


@pytest.fixture(scope="module")
def stub(channel):
    return lcd_pb2_grpc.LCDStub(channel)


@pytest.fixture(scope="module")
def tight(bundle_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("grpc-tight")
    srv = ServerProcess(bundle_dir, root / "data", root / "serve.log", TIGHT).wait_ready()
    yield srv
    assert srv.stop() == 0, srv.log()


@pytest.fixture(scope="module")
def tight_stub(tight):
    with grpc.insecure_channel(f"127.0.0.1:{tight.grpc_port}", options=OPTIONS) as ch:
        yield lcd_pb2_grpc.LCDStub(ch)


def rpc_error(fn, *args, **kwargs) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as info:
        fn(*args, **kwargs)
    return info.value


def points_call(stub, requests, **kwargs) -> list:
    return list(stub.DescribePoints(iter(requests), **kwargs))


def png(image: np.ndarray) -> bytes:
    return cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))[1].tobytes()


class TestTensor:
    @pytest.mark.parametrize("dtype", ["float32", "float64", "float16", "uint8", "uint16", "int32", "int64", "bool"])
    def test_roundtrip(self, dtype):
        array = (np.arange(24).reshape(2, 3, 4) % 2).astype(dtype)
        t = to_tensor(array)
        assert t.dtype == dtype and list(t.shape) == [2, 3, 4]
        np.testing.assert_array_equal(from_tensor(t, "x"), array)

    def test_little_endian(self):
        big = np.arange(3, dtype=">f4")
        t = to_tensor(big)
        assert t.dtype == "float32" and t.data == np.arange(3, dtype="<f4").tobytes()

    def test_exception(self):
        with pytest.raises(InvalidInput, match=r"patches: 8 bytes do not fit shape \[3\] of float32"):
            from_tensor(lcd_pb2.Tensor(dtype="float32", shape=[3], data=b"\0" * 8), "patches")
        with pytest.raises(InvalidInput, match="complex64"):
            from_tensor(lcd_pb2.Tensor(dtype="complex64", shape=[1], data=b"\0" * 8), "a")
        with pytest.raises(InvalidInput, match="keypoints: missing"):
            from_tensor(lcd_pb2.Tensor(), "keypoints")


class TestDescribeImage:
    def test_patches(self, stub, reference, card):
        patches = image_patches(7, seed=3)
        reply = stub.DescribeImage(lcd_pb2.DescribeImageRequest(patches=to_tensor(patches)))
        assert reply.model == card["name"] and not reply.valid
        np.testing.assert_allclose(from_tensor(reply.descriptors, "d"), reference("patch_encoder", patches / np.float32(255)), atol=TOL)

    def test_image_bytes_equal_array(self, stub, scene):
        color = scene.frame(0).color
        kp = to_tensor(np.array([[40.0, 30.0], [120.0, 90.0]], np.float32))
        a = stub.DescribeImage(lcd_pb2.DescribeImageRequest(image=png(color), keypoints=kp, patch_size=32))
        b = stub.DescribeImage(lcd_pb2.DescribeImageRequest(image_array=to_tensor(color), keypoints=kp, patch_size=32))
        assert list(a.valid) == list(b.valid) == [True, True]
        np.testing.assert_array_equal(from_tensor(a.descriptors, "a"), from_tensor(b.descriptors, "b"))

    def test_depth(self, stub, scene):
        frame, intr = scene.frame(1), scene.intrinsics
        kp = to_tensor(np.array([[80.0, 60.0]], np.float32))
        intrinsics = lcd_pb2.Intrinsics(fx=intr.fx, fy=intr.fy, cx=intr.cx, cy=intr.cy)  # size: the image's
        metres = stub.DescribeImage(lcd_pb2.DescribeImageRequest(image_array=to_tensor(frame.color), keypoints=kp, depth=to_tensor(frame.depth), intrinsics=intrinsics))
        raw = np.rint(frame.depth * 1000).astype(np.uint16)
        png16 = cv2.imencode(".png", raw)[1].tobytes()
        scaled = stub.DescribeImage(lcd_pb2.DescribeImageRequest(image_array=to_tensor(frame.color), keypoints=kp, depth_png=png16, depth_scale=1000, intrinsics=intrinsics))
        assert list(metres.valid) == list(scaled.valid) == [True]
        # millimetre quantisation moves the footprint by under a pixel: same patch to within resampling
        assert (from_tensor(metres.descriptors, "a") @ from_tensor(scaled.descriptors, "b").T).item() > 0.99

    @pytest.mark.parametrize(
        "request_kwargs,message",
        [
            ({}, "needs patches, image or image_array"),
            ({"image": b"GIF89a not really", "keypoints": to_tensor(np.ones((1, 2), np.float32)), "patch_size": 8}, "not a PNG or JPEG"),
            ({"image_array": to_tensor(np.zeros((8, 8, 3), np.uint8))}, "keypoints (K, 2) are required"),
            ({"patches": to_tensor(np.zeros((0, 64, 64, 3), np.uint8))}, "empty"),
            ({"patches": to_tensor(np.zeros((1, 32, 32, 3), np.uint8))}, "(N, 64, 64, 3)"),
            ({"patches": to_tensor(np.full((1, 64, 64, 3), 2.0, np.float32))}, "[0, 1]"),
            ({"patches": to_tensor(np.zeros((1, 64, 64, 3), np.int64))}, "uint8, or float32"),
            ({"patches": lcd_pb2.Tensor(dtype="uint8", shape=[1, 64, 64, 3], data=b"short")}, "bytes do not fit"),
        ],
    )
    def test_exception(self, stub, request_kwargs, message):
        err = rpc_error(stub.DescribeImage, lcd_pb2.DescribeImageRequest(**request_kwargs))
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and message in err.details()


class TestDescribePoints:
    def test_stream_keeps_order(self, stub, reference, clouds):
        chunks = [point_patches(n, seed=30 + i) for i, n in enumerate([4, 1, 9, 2, 6])]
        cloud = crop(clouds[1], 0.6)
        requests = [lcd_pb2.DescribePointsRequest(patches=to_tensor(c)) for c in chunks]
        requests.insert(2, lcd_pb2.DescribePointsRequest(cloud=to_tensor(cloud), voxel_size=0.3, radius=0.15))
        replies = points_call(stub, requests)
        assert [r.index for r in replies] == list(range(len(requests)))
        got = [from_tensor(r.descriptors, "d") for r in replies]
        for c, d in zip(chunks, got[:2] + got[3:]):
            np.testing.assert_allclose(d, reference("point_encoder", c), atol=TOL)
        kp = from_tensor(replies[2].keypoints, "kp")
        assert len(kp) == len(got[2]) > 0 and kp.shape[1] == 3

    def test_ply_chunk(self, stub, clouds):
        cloud = crop(clouds[1], 0.6)
        header = f"ply\nformat ascii 1.0\nelement vertex {len(cloud)}\n" + "".join(f"property float {n}\n" for n in "x y z red green blue".split()) + "end_header\n"
        body = "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in cloud)
        a, b = points_call(stub, [lcd_pb2.DescribePointsRequest(cloud_ply=(header + body).encode(), voxel_size=0.3),
                                  lcd_pb2.DescribePointsRequest(cloud=to_tensor(cloud), voxel_size=0.3)])
        np.testing.assert_array_equal(from_tensor(a.keypoints, "a"), from_tensor(b.keypoints, "b"))
        np.testing.assert_allclose(from_tensor(a.descriptors, "a"), from_tensor(b.descriptors, "b"), atol=TOL)

    def test_failing_chunk_aborts_with_its_index(self, stub):
        requests = [lcd_pb2.DescribePointsRequest(patches=to_tensor(point_patches(1))), lcd_pb2.DescribePointsRequest()]
        call = stub.DescribePoints(iter(requests))
        first = next(call)
        assert first.index == 0
        err = rpc_error(next, call)
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and err.details() == "chunk 1: DescribePoints needs patches, cloud or cloud_ply"

    def test_cloud_needs_keypoints_or_voxels(self, stub, clouds):
        err = rpc_error(points_call, stub, [lcd_pb2.DescribePointsRequest(cloud=to_tensor(clouds[0]))])
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and "exactly one of keypoints or voxel_size" in err.details()


class TestMatch:
    def test_mutual_defaults_to_true(self, stub):
        a = to_tensor(np.array([[1.0, 0.0], [0.9, 0.1]], np.float32))
        b = to_tensor(np.array([[1.0, 0.0], [-1.0, 0.0]], np.float32))
        unset = stub.Match(lcd_pb2.MatchRequest(a=a, b=b))
        off = stub.Match(lcd_pb2.MatchRequest(a=a, b=b, mutual=False))
        assert from_tensor(unset.matches, "m").tolist() == [[0, 0]]
        assert from_tensor(off.matches, "m").tolist() == [[0, 0], [1, 0]]
        assert from_tensor(off.distances, "d").dtype == np.float32

    def test_exception(self, stub):
        err = rpc_error(stub.Match, lcd_pb2.MatchRequest(a=to_tensor(np.zeros((2, 4), np.float32)), b=to_tensor(np.zeros((2, 4), np.float32)), ratio=1.5))
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and "ratio" in err.details()


class TestReconstruct:
    def test_both_domains(self, stub, reference, card):
        d = np.random.default_rng(2).standard_normal((2, card["descriptor_dim"])).astype(np.float32)
        for domain, graph in (("image", "patch_decoder"), ("points", "point_decoder")):
            reply = stub.Reconstruct(lcd_pb2.ReconstructRequest(descriptors=to_tensor(d), domain=domain))
            np.testing.assert_allclose(from_tensor(reply.patches, "p"), reference(graph, d), atol=TOL)

    def test_exception(self, stub):
        err = rpc_error(stub.Reconstruct, lcd_pb2.ReconstructRequest(descriptors=to_tensor(np.zeros((1, 3), np.float32)), domain="image"))
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and "descriptors must have shape" in err.details()


class TestSubmaps:
    def test_lifecycle(self, stub, clouds, scene):
        added = stub.AddSubmap(lcd_pb2.AddSubmapRequest(id="grpc-api-a", cloud=to_tensor(crop(clouds[1], 2.0)), metadata=to_struct({"k": [1, 2]})))
        assert added.id == "grpc-api-a" and from_struct(added.metadata) == {"k": [1, 2]} and added.num_descriptors > 0
        assert from_struct(added.info)["num_points"] == added.num_points
        assert "grpc-api-a" in {s.id for s in stub.ListSubmaps(lcd_pb2.ListSubmapsRequest()).submaps}
        assert stub.GetSubmap(lcd_pb2.GetSubmapRequest(id="grpc-api-a")).num_descriptors == added.num_descriptors
        hits = stub.SearchSubmaps(lcd_pb2.SearchSubmapsRequest(image=png(scene.frame(1).color), k=100)).hits
        assert "grpc-api-a" in {h.id for h in hits}
        stub.DeleteSubmap(lcd_pb2.DeleteSubmapRequest(id="grpc-api-a"))
        err = rpc_error(stub.GetSubmap, lcd_pb2.GetSubmapRequest(id="grpc-api-a"))
        assert err.code() == grpc.StatusCode.NOT_FOUND and "grpc-api-a" in err.details()

    def test_metadata_over_the_limit(self, stub, clouds):
        big = to_struct({"notes": "x" * (70 * 1024)})
        err = rpc_error(stub.AddSubmap, lcd_pb2.AddSubmapRequest(id="bad-meta", cloud=to_tensor(clouds[0][:10]), metadata=big))
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and "the limit is" in err.details()

    def test_search_needs_an_image(self, stub):
        err = rpc_error(stub.SearchSubmaps, lcd_pb2.SearchSubmapsRequest(k=3))
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and "needs image or image_array" in err.details()


class TestGetModel:
    def test_card(self, stub, card):
        reply = stub.GetModel(lcd_pb2.GetModelRequest())
        assert reply.name == card["name"] and reply.descriptor_dim == card["descriptor_dim"] and reply.trained == card["trained"]
        assert from_struct(reply.card)["files"] == card["files"]


class TestHealthAndReflection:
    def test_health(self, channel):
        health = health_pb2_grpc.HealthStub(channel)
        for name in ("", SERVICE_NAME):
            assert health.Check(health_pb2.HealthCheckRequest(service=name)).status == health_pb2.HealthCheckResponse.SERVING
        err = rpc_error(health.Check, health_pb2.HealthCheckRequest(service="no.such.Service"))
        assert err.code() == grpc.StatusCode.NOT_FOUND

    def test_reflection(self, channel):
        from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

        db = ProtoReflectionDescriptorDatabase(channel)
        assert {SERVICE_NAME, "grpc.health.v1.Health"} <= set(db.get_services())
        assert db.FindFileContainingSymbol("lcd.v1.Tensor").package == "lcd.v1"


class TestMetrics:
    def test_calls_are_counted(self, server, stub):
        labels = dict(method="GetSubmap", code="NOT_FOUND")
        before = metric(server.url, "lcd_grpc_requests_total", **labels)
        rpc_error(stub.GetSubmap, lcd_pb2.GetSubmapRequest(id="never-stored"))
        assert metric(server.url, "lcd_grpc_requests_total", **labels) == before + 1


class TestLimits:
    def test_over_the_receive_limit(self, tight_stub):
        big = lcd_pb2.DescribeImageRequest(patches=to_tensor(image_patches(100)))  # 1.2 MB > 1 MiB
        err = rpc_error(tight_stub.DescribeImage, big)
        assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert tight_stub.GetModel(lcd_pb2.GetModelRequest()).name  # still serving

    def test_over_the_queue(self, tight_stub):
        err = rpc_error(tight_stub.DescribeImage, lcd_pb2.DescribeImageRequest(patches=to_tensor(image_patches(65))))
        assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "queue of 64" in err.details()

    def test_queue_full(self, tight_stub):
        request = lcd_pb2.DescribeImageRequest(patches=to_tensor(image_patches(40)))
        first = tight_stub.DescribeImage.future(request)  # held 400 ms in the queue
        err = rpc_error(tight_stub.DescribeImage, request)
        assert err.code() == grpc.StatusCode.UNAVAILABLE and "queue is full" in err.details()
        assert dict(err.trailing_metadata())["retry-after"] == "0"
        assert from_tensor(first.result().descriptors, "d").shape[0] == 40

    def test_expired_deadline(self, tight_stub):
        err = rpc_error(tight_stub.DescribeImage, lcd_pb2.DescribeImageRequest(patches=to_tensor(image_patches(2))), timeout=0.05)
        assert err.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert tight_stub.DescribeImage(lcd_pb2.DescribeImageRequest(patches=to_tensor(image_patches(2))), timeout=10).descriptors.shape[0] == 2


class TestDrain:
    def test_sigterm_drains_in_flight_calls(self, bundle_dir, tmp_path):
        """The call's rows wait in a batch that would only be cut after ten minutes: the drain runs them at once."""
        hold = {"LCD_MAX_QUEUE_DELAY_MS": "600000", "LCD_DISPATCH_WHEN_IDLE": "false", "LCD_DRAIN_TIMEOUT_S": "120"}
        srv = ServerProcess(bundle_dir, tmp_path / "data", tmp_path / "serve.log", hold).wait_ready()
        try:
            with grpc.insecure_channel(f"127.0.0.1:{srv.grpc_port}", options=OPTIONS) as ch:
                watch = health_pb2_grpc.HealthStub(ch).Watch(health_pb2.HealthCheckRequest(service=SERVICE_NAME))
                assert next(watch).status == health_pb2.HealthCheckResponse.SERVING
                stub = lcd_pb2_grpc.LCDStub(ch)
                in_flight = stub.DescribeImage.future(lcd_pb2.DescribeImageRequest(patches=to_tensor(image_patches(5))))
                wait_for(lambda: metric(srv.url, "lcd_queue_depth", model="patch_encoder") == 5, what="the call to be queued")
                srv.proc.send_signal(signal.SIGTERM)
                assert next(watch).status == health_pb2.HealthCheckResponse.NOT_SERVING
                assert from_tensor(in_flight.result(timeout=30).descriptors, "d").shape[0] == 5  # finished, not dropped
                watch.cancel()
            assert srv.proc.wait(30) == 0
        finally:
            srv.stop()


class TestCreateGrpcServer:
    """In process, over a Service that was never started (no model loaded)."""

    def settings(self, tmp_path, **kwargs):
        from lcd.server.settings import Settings

        return Settings(model=tmp_path / "no-model", data_dir=tmp_path / "data", **kwargs)

    def test_not_serving_until_warm(self, tmp_path):
        from lcd.server.service import Service

        async def main():
            settings = self.settings(tmp_path, grpc_port=0)
            server = create_grpc_server(Service(settings), settings)
            assert server.port > 0
            await server.start()
            try:
                async with grpc.aio.insecure_channel(f"127.0.0.1:{server.port}") as ch:
                    health = health_pb2_grpc.HealthStub(ch)
                    before = (await health.Check(health_pb2.HealthCheckRequest(service=SERVICE_NAME))).status
                    with pytest.raises(grpc.RpcError) as info:
                        await lcd_pb2_grpc.LCDStub(ch).GetModel(lcd_pb2.GetModelRequest())
                    await server.set_serving(True)
                    after = (await health.Check(health_pb2.HealthCheckRequest(service=""))).status
            finally:
                await server.stop(0)
            return before, info.value, after

        before, err, after = asyncio.run(main())
        assert before == health_pb2.HealthCheckResponse.NOT_SERVING and after == health_pb2.HealthCheckResponse.SERVING
        assert err.code() == grpc.StatusCode.UNAVAILABLE and "still loading" in err.details()

    def test_port_taken(self, tmp_path):
        from lcd.server.service import Service

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            s.listen()
            settings = self.settings(tmp_path, grpc_port=s.getsockname()[1])

            async def main():
                create_grpc_server(Service(settings), settings)

            with pytest.raises(RuntimeError, match="cannot bind gRPC"):
                asyncio.run(main())


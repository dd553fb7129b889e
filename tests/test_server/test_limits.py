"""Bounded work, cancellation and API keys, against real ``lcd serve`` processes.

- the shared ``server`` (default limits) refuses the three hostile requests of the
  reliability issue (radius 5 m on a 100k-point cloud, a 20,000 x 20,000 match, a
  16,000 x 16,000 PNG) with 413 naming the setting, before any work;
- ``low`` lowers every limit, so small requests that the shared server admits are refused
  there, and raises the radius factor, so the 5 m radius it admits: the limits are settings;
- a disconnecting REST client and a cancelled gRPC call stop their unstarted work;
- ``keyed`` requires an API key.
"""

from __future__ import annotations

import json
import socket
import time

import grpc
import httpx
import numpy as np
import pytest

from lcd import arrays
from lcd.codec import encode_png, to_tensor
from lcd.v1 import lcd_pb2, lcd_pb2_grpc
from lcdtest.helpers import big_png, metric, point_patches, wait_for
from lcdtest.servers import ServerProcess

LOW = {
    "LCD_MAX_MATCH_PAIRS": "100",
    "LCD_MAX_IMAGE_PIXELS": "1000",
    "LCD_MAX_KEYPOINTS": "10",
    "LCD_MAX_CLOUD_POINTS": "500",
    "LCD_MAX_RADIUS_FACTOR": "40",  # raised: 6 m
    "LCD_MAX_SUBMAPS": "1",
    "LCD_CHUNK_TUNE_S": "0",
}
HOLD = {  # every batch waits ten minutes for company: queued rows stay queued until cancelled or drained
    "LCD_MAX_QUEUE_DELAY_MS": "600000",
    "LCD_DISPATCH_WHEN_IDLE": "false",
    "LCD_MAX_PREP_QUEUE": "1",
    "LCD_GRPC_MAX_CONCURRENT_RPCS": "2",
    "LCD_RETRY_AFTER_S": "0",
    "LCD_CHUNK_TUNE_S": "0",
    "LCD_DRAIN_TIMEOUT_S": "120",
}
KEY = "k3y-for-tests"


def enc(x: np.ndarray) -> dict:
    return arrays.encode(np.ascontiguousarray(x))


def error(r: httpx.Response, status: int) -> str:
    assert r.status_code == status, r.text
    return r.json()["error"]["message"]


@pytest.fixture(scope="module")
def low(bundle_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("low-limits")
    srv = ServerProcess(bundle_dir, root / "data", root / "serve.log", LOW).wait_ready()
    yield srv
    assert srv.stop() == 0, srv.log()


@pytest.fixture(scope="module")
def hold(bundle_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("hold")
    srv = ServerProcess(bundle_dir, root / "data", root / "serve.log", HOLD).wait_ready()
    yield srv
    assert srv.stop() == 0, srv.log()


@pytest.fixture(scope="module")
def keyed(bundle_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("keyed")
    (root / "keys").write_text(f"# one key a line\n{KEY}\n")
    srv = ServerProcess(bundle_dir, root / "data", root / "serve.log", {"LCD_API_KEYS": "second-key", "LCD_API_KEYS_FILE": str(root / "keys")}).wait_ready()
    yield srv
    assert srv.stop() == 0, srv.log()
    assert KEY not in srv.log() and "second-key" not in srv.log()  # never logged


class TestHostileRequests:
    """The issue's three requests, refused with the defaults before any work."""

    def test_radius_of_five_metres(self, client):
        cloud = np.random.default_rng(0).uniform(0, 1, (100_000, 6)).astype(np.float32)
        cloud[:, :3] *= 10.0
        r = client.post("/describe/points", json={"cloud": enc(cloud), "keypoints": enc(cloud[:256, :3]), "radius": 5.0})
        assert "radius 5 m: over the limit" in error(r, 413) and "LCD_MAX_RADIUS_FACTOR" in r.json()["error"]["message"]

    def test_match_of_20000_by_20000(self, client):
        a = np.random.default_rng(1).normal(size=(20_000, 8)).astype(np.float32)
        r = client.post("/match", json={"a": enc(a), "b": enc(a)})
        assert "20000 x 20000 descriptor pairs: over the limit" in error(r, 413) and "max_match_pairs" in r.json()["error"]["message"]

    def test_png_of_256_megapixels(self, client):
        data = big_png(16_000, 16_000)
        assert len(data) < 2**20  # a small upload that would decode to 768 MB
        r = client.post("/describe/image", files={"image": ("big.png", data)}, data={"keypoints": "[[10, 10]]", "patch_size": "8"})
        assert "16000x16000 image (256000000 pixels) exceeds the limit" in error(r, 413) and "max_image_pixels" in r.json()["error"]["message"]

    def test_still_serves(self, client, reference):
        x = point_patches(2, seed=3)
        r = client.post("/describe/points", json={"patches": enc(x)})
        np.testing.assert_allclose(arrays.decode(r.json()["descriptors"]), reference("point_encoder", x), atol=1e-5)


class TestLimitsAreSettings:
    """The same small requests: admitted by the defaults (shared server), refused by ``low``, each naming its setting."""

    CASES = {
        "match": ("/match", lambda rng: {"a": enc(rng.normal(size=(11, 4)).astype(np.float32)), "b": enc(rng.normal(size=(11, 4)).astype(np.float32))}, "max_match_pairs"),
        "keypoints": ("/describe/image", lambda rng: {"image": enc(np.zeros((20, 20, 3), np.uint8)), "keypoints": enc(np.full((11, 2), 10.0, np.float32)), "patch_size": 4}, "max_keypoints"),
        "pixels": ("/describe/image", lambda rng: {"image": enc(np.zeros((40, 40, 3), np.uint8)), "keypoints": enc(np.full((1, 2), 20.0, np.float32)), "patch_size": 4}, "max_image_pixels"),
        "cloud points": ("/describe/points", lambda rng: {"cloud": enc(rng.uniform(0, 1, (501, 6)).astype(np.float32)), "voxel_size": 0.5}, "max_cloud_points"),
    }

    @pytest.mark.parametrize("case", sorted(CASES))
    def test_admitted_by_default_refused_when_lowered(self, client, low, case):
        path, body, setting = self.CASES[case]
        assert client.post(path, json=body(np.random.default_rng(0))).status_code == 200
        with httpx.Client(base_url=low.url, timeout=60) as c:
            message = error(c.post(path, json=body(np.random.default_rng(0))), 413)
        assert setting in message and f"LCD_{setting.upper()}" in message

    def test_a_raised_radius_factor_admits_five_metres(self, client, low):
        cloud = np.random.default_rng(2).uniform(0, 1, (400, 6)).astype(np.float32)
        body = {"cloud": enc(cloud), "keypoints": enc(cloud[:2, :3]), "radius": 5.0}
        assert client.post("/describe/points", json=body).status_code == 413
        with httpx.Client(base_url=low.url, timeout=60) as c:
            r = c.post("/describe/points", json=body)
        assert r.status_code == 200 and r.json()["valid"] == [True, True]

    def test_submap_count(self, low, clouds):
        from lcdtest.helpers import crop

        with httpx.Client(base_url=low.url, timeout=120) as c:
            part = crop(clouds[1], 0.4)[:500]
            assert c.post("/submaps", json={"id": "one", "cloud": enc(part)}).status_code in (200, 400)  # 400: too few descriptors for the dictionary
            if c.get("/submaps").json()["submaps"]:
                assert "max_submaps" in error(c.post("/submaps", json={"id": "two", "cloud": enc(part)}), 413)
                assert c.post("/submaps", json={"id": "one", "cloud": enc(part)}).status_code == 200  # replacing is not adding


class TestPrepQueueAndCancellation:
    """On ``hold``, queued rows never run by themselves: every outcome below is one the test causes."""

    def test_full_prep_queue_is_503_and_a_disconnect_stops_the_work(self, hold):
        ran = lambda: metric(hold.url, "lcd_inference_count_total", model="point_encoder")  # noqa: E731
        before = ran()
        rng = np.random.default_rng(4)
        cloud = rng.uniform(0, 1, (8000, 6)).astype(np.float32)  # 8 voxels of 0.5 m, ~1000 points each
        body = json.dumps({"cloud": enc(cloud), "voxel_size": 0.5}).encode()
        sock = socket.create_connection(("127.0.0.1", hold.port))  # a raw client, so the test decides when it goes away
        sock.sendall(b"POST /describe/points HTTP/1.1\r\nHost: lcd\r\nContent-Type: application/json\r\nX-Request-Timeout: 300\r\n"
                     + f"Content-Length: {len(body)}\r\n\r\n".encode() + body)  # fmt: skip
        wait_for(lambda: metric(hold.url, "lcd_queue_depth", model="point_encoder") > 0, timeout=60, what="the job's patches to be queued")
        assert metric(hold.url, "lcd_prep_queue_depth") == 1  # the job holds the one prep slot while it waits
        with httpx.Client(base_url=hold.url, timeout=30) as c:
            r = c.post("/match", json={"a": enc(np.ones((2, 4), np.float32)), "b": enc(np.ones((2, 4), np.float32))})
        assert "preparation queue is full" in error(r, 503) and r.headers["retry-after"] == "0"
        sock.close()  # the client goes away mid-request
        wait_for(lambda: metric(hold.url, "lcd_prep_queue_depth") == 0, timeout=60, what="the cancelled job to leave the prep queue")
        wait_for(lambda: metric(hold.url, "lcd_queue_depth", model="point_encoder") == 0, timeout=60, what="its queued patches to be dropped")
        assert metric(hold.url, "lcd_http_requests_total", route="/describe/points", status="499") == 1
        assert ran() == before  # none of its patches ran

    def test_grpc_calls_in_progress_are_bounded_and_a_cancel_drops_queued_rows(self, hold):
        depth = lambda: metric(hold.url, "lcd_queue_depth", model="point_encoder")  # noqa: E731
        with grpc.insecure_channel(f"127.0.0.1:{hold.grpc_port}") as ch:
            stub = lcd_pb2_grpc.LCDStub(ch)
            first = stub.DescribePoints(iter([lcd_pb2.DescribePointsRequest(patches=to_tensor(point_patches(3)))]))
            second = stub.DescribePoints(iter([lcd_pb2.DescribePointsRequest(patches=to_tensor(point_patches(2)))]))
            wait_for(lambda: depth() == 5, what="both calls' patches to be queued")
            with pytest.raises(grpc.RpcError) as info:  # two calls in progress: the limit of ``hold``
                stub.Match(lcd_pb2.MatchRequest(a=to_tensor(np.ones((1, 4), np.float32)), b=to_tensor(np.ones((1, 4), np.float32))))
            assert info.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            first.cancel(), second.cancel()
            wait_for(lambda: depth() == 0, what="the cancelled calls' rows to be dropped")
            wait_for(lambda: _match_ok(stub), what="a call slot to be free again")


def _match_ok(stub) -> bool:
    try:
        stub.Match(lcd_pb2.MatchRequest(a=to_tensor(np.ones((1, 4), np.float32)), b=to_tensor(np.ones((1, 4), np.float32))))
        return True
    except grpc.RpcError:
        return False


class TestDeadlineMessage:
    def test_says_where_the_time_went(self, client, clouds):
        cloud = clouds[0]
        r = client.post("/describe/points", json={"cloud": enc(cloud), "keypoints": enc(cloud[::20, :3])}, headers={"X-Request-Timeout": "0.05"})
        message = error(r, 504)
        assert "in all" in message and "preparing" in message and "waiting for inference" in message, message


class TestApiKeys:
    def test_rest(self, keyed):
        x = {"patches": enc(point_patches(1))}
        with httpx.Client(base_url=keyed.url, timeout=60) as c:
            assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200  # probes stay open
            r = c.post("/describe/points", json=x)
            assert r.status_code == 401 and r.json()["error"]["code"] == "UNAUTHENTICATED" and r.headers["www-authenticate"] == "Bearer"
            assert c.post("/describe/points", json=x, headers={"Authorization": "Bearer wrong"}).status_code == 401
            assert c.get("/models", headers={"Authorization": f"Bearer {KEY}"}).status_code == 200
            assert c.post("/describe/points", json=x, headers={"Authorization": "Bearer second-key"}).status_code == 200

    def test_grpc(self, keyed):
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        with grpc.insecure_channel(f"127.0.0.1:{keyed.grpc_port}") as ch:
            assert health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest()).status == health_pb2.HealthCheckResponse.SERVING
            stub = lcd_pb2_grpc.LCDStub(ch)
            with pytest.raises(grpc.RpcError) as info:
                stub.GetModel(lcd_pb2.GetModelRequest())
            assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
            with pytest.raises(grpc.RpcError) as info:
                list(stub.DescribePoints(iter([lcd_pb2.DescribePointsRequest(patches=to_tensor(point_patches(1)))])))
            assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
            assert stub.GetModel(lcd_pb2.GetModelRequest(), metadata=(("authorization", f"Bearer {KEY}"),)).name

    def test_open_inference_protocol(self, keyed):
        """tritonclient needs the key too (as a header / metadata); the protocol's health stays open."""
        httpclient = pytest.importorskip("tritonclient.http", reason="tritonclient (the dev extra) is needed for the protocol's clients")
        grpcclient = pytest.importorskip("tritonclient.grpc", reason="tritonclient (the dev extra) is needed for the protocol's clients")
        from tritonclient.utils import InferenceServerException

        x = np.zeros((1, 256), np.float32)
        auth = {"Authorization": f"Bearer {KEY}"}
        c = httpclient.InferenceServerClient(keyed.url.removeprefix("http://"))
        assert c.is_server_live() and c.is_server_ready()
        with pytest.raises(InferenceServerException) as info:
            c.get_model_metadata("point_decoder")
        assert info.value.status() == "401" and "API key" in info.value.message()  # the protocol's {"error": "..."} body
        inp = httpclient.InferInput("descriptors", [1, 256], "FP32")
        inp.set_data_from_numpy(x)
        assert c.infer("point_decoder", [inp], headers=auth).as_numpy("points").shape == (1, 1024, 6)
        c.close()
        with grpcclient.InferenceServerClient(f"127.0.0.1:{keyed.grpc_port}") as g:
            assert g.is_server_live() and g.is_server_ready()
            with pytest.raises(InferenceServerException) as info:
                g.get_model_metadata("point_decoder")
            assert info.value.status() == "StatusCode.UNAUTHENTICATED"
            inp = grpcclient.InferInput("descriptors", [1, 256], "FP32")
            inp.set_data_from_numpy(x)
            assert g.infer("point_decoder", [inp], headers={"authorization": f"Bearer {KEY}"}).as_numpy("points").shape == (1, 1024, 6)

    @pytest.mark.parametrize("transport", ["http", "grpc"])
    def test_sdk(self, keyed, transport):
        from lcd.client import LCDClient, LCDError, LCDGrpcClient

        make = (lambda key: LCDClient(keyed.url, api_key=key, retries=0)) if transport == "http" else (lambda key: LCDGrpcClient(f"127.0.0.1:{keyed.grpc_port}", api_key=key, retries=0))
        with make(None) as c, pytest.raises(LCDError) as info:
            c.model_card()
        assert info.value.status == 401 and info.value.code == "UNAUTHENTICATED"
        with make(KEY) as c:
            assert c.ready() and c.describe_points(patches=point_patches(1)).shape == (1, c.model_card()["descriptor_dim"])


def test_png_helper_is_a_real_png():
    from lcd.codec import decode_image, image_size

    data = big_png(31, 7)
    assert image_size(data) == ("png", 31, 7) and decode_image(data).shape == (7, 31, 3)
    assert image_size(encode_png(np.zeros((3, 5, 3), np.uint8))) == ("png", 5, 3)
    assert time.monotonic() > 0

"""Fuzzing a live ``lcd serve``: schemathesis on REST, random and truncated bytes and random fields on gRPC.

REST: every operation of the live OpenAPI schema, positive and negative data, a fixed
seed and ``EXAMPLES`` examples per operation and mode; the checks ``not_a_server_error``,
``status_code_conformance`` (every answered status is declared) and
``response_schema_conformance`` (every reply matches its declared schema) must pass.

gRPC: for every method of ``lcd.v1.LCD``, random bytes and truncated valid messages through
a raw channel, and random field values (tensors of any dtype and shape, NaN, huge numbers,
odd strings) through the stubs, all seeded. Every status must come from the error table,
never UNKNOWN or INTERNAL, and the server answers a normal request afterwards.
"""

from __future__ import annotations

import numpy as np
import pytest

from lcdtest.helpers import point_patches
from lcdtest.servers import ServerProcess

schemathesis = pytest.importorskip("schemathesis")
grpc = pytest.importorskip("grpc")

from schemathesis import GenerationMode  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.config import SchemathesisConfig  # noqa: E402
from schemathesis.specs.openapi.checks import response_schema_conformance, status_code_conformance  # noqa: E402

from lcd.codec import from_tensor, to_tensor  # noqa: E402
from lcd.v1 import lcd_pb2, lcd_pb2_grpc  # noqa: E402

SEED = 20261215
EXAMPLES = 25
ALLOWED = {"OK", "INVALID_ARGUMENT", "NOT_FOUND", "RESOURCE_EXHAUSTED", "UNAVAILABLE", "DEADLINE_EXCEEDED", "CANCELLED"}


@pytest.fixture(scope="module")
def fuzz_server(bundle_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    # a small body limit keeps generated uploads cheap; the rest are the defaults
    srv = ServerProcess(bundle_dir, root / "data", root / "serve.log", {"LCD_MAX_REQUEST_BYTES": str(2**20), "LCD_GRPC_MAX_RECEIVE_BYTES": str(2**20)}).wait_ready()
    yield srv
    from lcdtest.helpers import metric

    rest = metric(srv.url, "lcd_http_requests_total")
    rest_5xx = sum(metric(srv.url, "lcd_http_requests_total", status=str(code)) for code in range(500, 600))
    rest_5xx -= metric(srv.url, "lcd_http_requests_total", route="/readyz", status="503")  # the start-up probes of wait_ready
    calls = metric(srv.url, "lcd_grpc_requests_total")
    bad = metric(srv.url, "lcd_grpc_requests_total", code="INTERNAL") + metric(srv.url, "lcd_grpc_requests_total", code="UNKNOWN")
    print(f"\nfuzz: {rest:.0f} REST requests ({rest_5xx:.0f} 5xx), {calls:.0f} gRPC calls reaching a handler ({bad:.0f} INTERNAL / UNKNOWN)")
    assert srv.stop() == 0, srv.log()
    assert "Traceback" not in srv.log(), srv.log()  # no handler ever failed unexpectedly


@pytest.fixture(scope="module")
def api_schema(fuzz_server):
    config = SchemathesisConfig(seed=SEED)
    config.projects.default.generation.update(modes=[GenerationMode.POSITIVE, GenerationMode.NEGATIVE], max_examples=EXAMPLES, deterministic=True)
    config.projects.default.update(request_timeout=60)
    return schemathesis.openapi.from_url(fuzz_server.url + "/openapi.json", config=config)


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
def test_rest_schemathesis(case):
    case.call_and_validate(checks=[not_a_server_error, status_code_conformance, response_schema_conformance])


# --------------------------------------------------------------------------- gRPC


def _methods():
    return list(lcd_pb2.DESCRIPTOR.services_by_name["LCD"].methods)


def _raw(channel, method):
    path = f"/lcd.v1.LCD/{method.name}"
    if method.client_streaming:
        return lambda payloads, **kw: list(channel.stream_stream(path, request_serializer=None, response_deserializer=None)(iter(payloads), **kw))
    return lambda payloads, **kw: channel.unary_unary(path, request_serializer=None, response_deserializer=None)(payloads[0], **kw)


def _status(call) -> str:
    try:
        call()
        return "OK"
    except grpc.RpcError as exc:
        return exc.code().name


def _valid(method) -> bytes:
    """A well-formed request of each method (the truncations cut it)."""
    t = to_tensor
    examples = {
        "DescribeImage": lcd_pb2.DescribeImageRequest(patches=t(np.zeros((1, 64, 64, 3), np.uint8))),
        "DescribePoints": lcd_pb2.DescribePointsRequest(patches=t(point_patches(1))),
        "Match": lcd_pb2.MatchRequest(a=t(np.eye(3, dtype=np.float32)), b=t(np.eye(3, dtype=np.float32))),
        "Reconstruct": lcd_pb2.ReconstructRequest(descriptors=t(np.ones((1, 256), np.float32) / 16), domain="image"),
        "AddSubmap": lcd_pb2.AddSubmapRequest(id="fuzz", cloud=t(np.random.default_rng(0).uniform(0, 1, (50, 6)).astype(np.float32))),
        "ListSubmaps": lcd_pb2.ListSubmapsRequest(),
        "GetSubmap": lcd_pb2.GetSubmapRequest(id="nothing-here"),
        "GetSubmapCloud": lcd_pb2.GetSubmapCloudRequest(id="nothing-here", max_points=100),
        "GetSubmapKeyframes": lcd_pb2.GetSubmapKeyframesRequest(id="nothing-here"),
        "DeleteSubmap": lcd_pb2.DeleteSubmapRequest(id="nothing-here"),
        "SearchSubmaps": lcd_pb2.SearchSubmapsRequest(image_array=t(np.zeros((64, 64, 3), np.uint8)), k=2),
        "GetModel": lcd_pb2.GetModelRequest(),
        "ListSites": lcd_pb2.ListSitesRequest(),
        "DeleteSite": lcd_pb2.DeleteSiteRequest(site="fuzz-nothing", confirm="fuzz-nothing"),
        "Localize": lcd_pb2.LocalizeRequest(image_array=t(np.zeros((64, 64, 3), np.uint8)), intrinsics=lcd_pb2.Intrinsics(fx=50, fy=50, cx=32, cy=32),
                                            cloud=t(np.random.default_rng(1).uniform(0, 1, (50, 6)).astype(np.float32))),
        "CompleteDepth": lcd_pb2.CompleteDepthRequest(image_array=t(np.zeros((48, 64, 3), np.uint8)), sparse_uv=t(np.array([[5.0, 5.0]], np.float32)),
                                                      sparse_z=t(np.array([1.0], np.float32)), intrinsics=lcd_pb2.Intrinsics(fx=50, fy=50, cx=32, cy=24), grid=2),
        "Track": lcd_pb2.TrackRequest(config=lcd_pb2.TrackConfig(intrinsics=lcd_pb2.Intrinsics(fx=50, fy=50, cx=32, cy=32))),
    }  # fmt: skip
    return examples[method.name].SerializeToString()


DTYPES = ["float32", "float64", "float16", "uint8", "uint16", "int32", "int64", "bool", "complex64", "", "float32 ", "\x00"]


def _random_tensor(rng) -> lcd_pb2.Tensor:
    shape = [int(rng.choice([0, 1, 2, 3, 6, 64, 1024, 2**31, 2**62, -1])) for _ in range(int(rng.integers(0, 5)))]
    n = int(rng.integers(0, 200))
    return lcd_pb2.Tensor(dtype=str(rng.choice(DTYPES)), shape=shape, data=rng.bytes(n))


def _random_value(rng, field):
    F = field
    if F.message_type is not None:
        if F.message_type.name == "Tensor":
            return _random_tensor(rng)
        if F.message_type.name == "Intrinsics":
            vals = [float(rng.choice([0.0, -1.0, 1.0, 1e300, float("nan"), float("inf"), 500.0])) for _ in range(4)]
            return lcd_pb2.Intrinsics(fx=vals[0], fy=vals[1], cx=vals[2], cy=vals[3], width=int(rng.integers(-5, 5000)), height=int(rng.integers(-5, 5000)))
        if F.message_type.name == "Struct":
            from lcd.codec import to_struct

            return to_struct({"k": float(rng.normal()), "s": "x" * int(rng.integers(0, 50))})
        return None
    kind = F.type
    if kind in (F.TYPE_DOUBLE, F.TYPE_FLOAT):
        return float(rng.choice([0.0, -1.0, 1e-300, 1e300, float("nan"), float("inf"), float(rng.normal())]))
    if kind in (F.TYPE_INT32, F.TYPE_INT64, F.TYPE_UINT64, F.TYPE_UINT32):
        lo = 0 if kind in (F.TYPE_UINT64, F.TYPE_UINT32) else -(2**31)
        return int(rng.choice([lo, 0, 1, 2, 5, 100, 2**31 - 1]))
    if kind == F.TYPE_BOOL:
        return bool(rng.integers(2))
    if kind == F.TYPE_STRING:
        return str(rng.choice(["", "a", "room\n", "../etc", "x" * 200, "image", "points", "voxels", "é"]))
    if kind == F.TYPE_BYTES:
        return rng.bytes(int(rng.integers(0, 300))) if rng.random() < 0.7 else b"\x89PNG\r\n\x1a\n" + rng.bytes(40)
    return None


def _random_message(rng, cls):
    msg = cls()
    for field in cls.DESCRIPTOR.fields:
        if rng.random() < 0.5:
            continue
        value = _random_value(rng, field)
        if value is None:
            continue
        if getattr(field, "is_repeated", False):
            getattr(msg, field.name).extend([value] * int(rng.integers(0, 3)))
        elif field.message_type is not None:
            getattr(msg, field.name).CopyFrom(value)
        else:
            setattr(msg, field.name, value)
    return msg


@pytest.fixture(scope="module")
def channel(fuzz_server):
    with grpc.insecure_channel(f"127.0.0.1:{fuzz_server.grpc_port}") as ch:
        yield ch


@pytest.mark.parametrize("method", _methods(), ids=lambda m: m.name)
def test_grpc_random_and_truncated_bytes(channel, method):
    rng = np.random.default_rng([SEED, len(method.name)])
    raw = _raw(channel, method)
    valid = _valid(method)
    payloads = [rng.bytes(int(n)) for n in rng.integers(1, 400, 12)] + [valid[: int(k)] for k in rng.integers(0, max(1, len(valid)), 12)]
    payloads += [b"\xff" * 10, b"\x0a\xff\xff\xff\xff\x0f", valid + rng.bytes(7)]
    seen = {}
    for p in payloads:
        code = _status(lambda p=p: raw([p], timeout=30))
        seen[code] = seen.get(code, 0) + 1
    assert set(seen) <= ALLOWED, seen


@pytest.mark.parametrize("method", _methods(), ids=lambda m: m.name)
def test_grpc_random_fields(channel, method):
    rng = np.random.default_rng([SEED, 7, len(method.name)])
    stub = lcd_pb2_grpc.LCDStub(channel)
    cls = getattr(lcd_pb2, method.input_type.name)
    seen = {}
    for _ in range(20):
        msg = _random_message(rng, cls)
        if method.client_streaming:
            code = _status(lambda msg=msg: list(getattr(stub, method.name)(iter([msg]), timeout=30)))
        else:
            code = _status(lambda msg=msg: getattr(stub, method.name)(msg, timeout=30))
        seen[code] = seen.get(code, 0) + 1
    assert set(seen) <= ALLOWED, seen


def test_grpc_still_serves(channel, reference):
    stub = lcd_pb2_grpc.LCDStub(channel)
    x = point_patches(2, seed=9)
    (reply,) = list(stub.DescribePoints(iter([lcd_pb2.DescribePointsRequest(patches=to_tensor(x))])))
    np.testing.assert_allclose(from_tensor(reply.descriptors), reference("point_encoder", x), atol=1e-5)

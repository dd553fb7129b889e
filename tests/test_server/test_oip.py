"""The Open Inference Protocol (v2) of ``lcd serve``, called with the real tritonclient.

tritonclient.http and tritonclient.grpc (from PyPI, the dev extra) talk to the shared
server; their outputs must equal our own endpoints' (``/describe/...``, ``/reconstruct``)
and onnxruntime run directly on the bundle files. Errors come back in the protocol's
shape, with the LCD error table's status, and the calls show up in ``/metrics``.
"""

from __future__ import annotations

import gzip
import json
import zlib

import grpc
import httpx
import numpy as np
import pytest

from lcd import arrays
from lcdtest.helpers import image_patches, metric, point_patches, wait_for

httpclient = pytest.importorskip("tritonclient.http", reason="tritonclient (the dev extra: pip install -e '.[dev]') is needed to test the Open Inference Protocol")
grpcclient = pytest.importorskip("tritonclient.grpc", reason="tritonclient (the dev extra) is needed to test the Open Inference Protocol over gRPC")
from tritonclient.utils import InferenceServerException  # noqa: E402

GRAPHS = ("patch_encoder", "point_encoder", "patch_decoder", "point_decoder")


@pytest.fixture(scope="module")
def http(server):
    c = httpclient.InferenceServerClient(server.url.removeprefix("http://"), network_timeout=120.0, connection_timeout=120.0)
    yield c
    c.close()


@pytest.fixture(scope="module")
def grpc_client(server):
    c = grpcclient.InferenceServerClient(f"127.0.0.1:{server.grpc_port}")
    yield c
    c.close()


def inputs_for(card: dict, graph: str, n: int) -> np.ndarray:
    d = card["descriptor_dim"]
    if graph == "patch_encoder":
        return image_patches(n, seed=1, dtype=np.float32)
    if graph == "point_encoder":
        return point_patches(n, seed=2)
    x = np.random.default_rng(3).normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def tensor_names(card: dict, graph: str) -> tuple[str, str]:
    entry = card["files"][graph]
    return entry["input"], entry["output"]


def http_infer(http, card, graph, x, binary_in=True, binary_out=True, **kw):
    name_in, name_out = tensor_names(card, graph)
    inp = httpclient.InferInput(name_in, list(x.shape), "FP32")
    inp.set_data_from_numpy(x, binary_data=binary_in)
    out = httpclient.InferRequestedOutput(name_out, binary_data=binary_out)
    return http.infer(graph, [inp], outputs=[out], **kw).as_numpy(name_out)


def grpc_infer(client, card, graph, x, **kw):
    name_in, name_out = tensor_names(card, graph)
    inp = grpcclient.InferInput(name_in, list(x.shape), "FP32")
    inp.set_data_from_numpy(x)
    return client.infer(graph, [inp], outputs=[grpcclient.InferRequestedOutput(name_out)], **kw).as_numpy(name_out)


def own_endpoint(client: httpx.Client, graph: str, x: np.ndarray) -> np.ndarray:
    """The same graph through the LCD API."""
    if graph == "patch_encoder":
        r = client.post("/describe/image", json={"patches": arrays.encode(x)})
        return arrays.decode(r.json()["descriptors"])
    if graph == "point_encoder":
        r = client.post("/describe/points", json={"patches": arrays.encode(x)})
        return arrays.decode(r.json()["descriptors"])
    domain = "image" if graph == "patch_decoder" else "points"
    r = client.post("/reconstruct", json={"descriptors": arrays.encode(x), "domain": domain})
    return arrays.decode(r.json()["patches"])


class TestHealthAndMetadata:
    def test_http(self, http, card):
        assert http.is_server_live() and http.is_server_ready()
        meta = http.get_server_metadata()
        assert meta["name"] == "lcd" and "binary_tensor_data" in meta["extensions"]
        for graph in GRAPHS:
            assert http.is_model_ready(graph) and http.is_model_ready(graph, model_version=card["name"])
            m = http.get_model_metadata(graph)
            name_in, name_out = tensor_names(card, graph)
            assert m["name"] == graph and m["versions"] == [card["name"]] and m["platform"] == "onnxruntime_onnx"
            assert [t["name"] for t in m["inputs"]] == [name_in] and [t["name"] for t in m["outputs"]] == [name_out]
            assert m["inputs"][0]["datatype"] == "FP32" and m["inputs"][0]["shape"][0] == -1
        d = card["descriptor_dim"]
        assert http.get_model_metadata("point_encoder")["inputs"][0]["shape"] == [-1, card.get("num_points", 1024), 6]
        assert http.get_model_metadata("point_encoder")["outputs"][0]["shape"] == [-1, d]

    def test_grpc(self, grpc_client, card):
        assert grpc_client.is_server_live() and grpc_client.is_server_ready()
        meta = grpc_client.get_server_metadata()
        assert meta.name == "lcd" and "binary_tensor_data" in meta.extensions
        for graph in GRAPHS:
            assert grpc_client.is_model_ready(graph)
            m = grpc_client.get_model_metadata(graph)
            name_in, name_out = tensor_names(card, graph)
            assert m.name == graph and list(m.versions) == [card["name"]]
            assert [t.name for t in m.inputs] == [name_in] and [t.name for t in m.outputs] == [name_out]
            assert list(m.outputs[0].shape)[0] == -1

    def test_unknown_model_and_version(self, http, grpc_client):
        with pytest.raises(InferenceServerException) as info:
            http.get_model_metadata("resnet50")
        assert info.value.status() == "404" and "point_encoder" in info.value.message()
        with pytest.raises(InferenceServerException) as info:
            http.get_model_metadata("point_encoder", model_version="7")
        assert info.value.status() == "404" and "version" in info.value.message()
        with pytest.raises(InferenceServerException) as info:
            grpc_client.get_model_metadata("resnet50")
        assert info.value.status() == "StatusCode.NOT_FOUND"


class TestInferEqualsOwnEndpoints:
    """tritonclient's outputs equal the LCD endpoints' and onnxruntime's on the bundle files."""

    @pytest.mark.parametrize("graph", GRAPHS)
    def test_http_binary(self, http, client, card, reference, graph):
        x = inputs_for(card, graph, 5)
        got = http_infer(http, card, graph, x)
        assert got.dtype == np.float32 and got.shape[0] == 5
        np.testing.assert_allclose(got, own_endpoint(client, graph, x), atol=1e-5)
        np.testing.assert_allclose(got, reference(graph, x), atol=1e-5)

    @pytest.mark.parametrize("graph", GRAPHS)
    def test_grpc_raw(self, grpc_client, client, card, graph):
        x = inputs_for(card, graph, 3)
        got = grpc_infer(grpc_client, card, graph, x)
        np.testing.assert_allclose(got, own_endpoint(client, graph, x), atol=1e-5)

    def test_http_json_tensors(self, http, card, reference):
        x = inputs_for(card, "patch_decoder", 2)
        got = http_infer(http, card, "patch_decoder", x, binary_in=False, binary_out=False)
        np.testing.assert_allclose(got, reference("patch_decoder", x), atol=1e-5)

    def test_http_split_across_batches(self, http, card, reference):
        """More rows than the shared server's batch size of 64: split and reassembled in order."""
        x = inputs_for(card, "point_decoder", 150)
        np.testing.assert_allclose(http_infer(http, card, "point_decoder", x), reference("point_decoder", x), atol=1e-5)

    def test_http_gzip_request(self, http, card, reference):
        x = inputs_for(card, "patch_encoder", 2)
        name_in, name_out = tensor_names(card, "patch_encoder")
        inp = httpclient.InferInput(name_in, list(x.shape), "FP32")
        inp.set_data_from_numpy(x)
        for algorithm in ("gzip", "deflate"):
            got = http.infer("patch_encoder", [inp], request_compression_algorithm=algorithm).as_numpy(name_out)
            np.testing.assert_allclose(got, reference("patch_encoder", x), atol=1e-5)

    def test_grpc_typed_contents_and_version(self, server, card, reference):
        """A request with fp32_contents instead of raw bytes, naming the version, through our own messages."""
        from lcd.oip import inference_pb2 as pb

        x = inputs_for(card, "point_decoder", 2)
        name_in, _ = tensor_names(card, "point_decoder")
        req = pb.ModelInferRequest(model_name="point_decoder", model_version=card["name"], id="r1")
        req.inputs.add(name=name_in, datatype="FP32", shape=list(x.shape)).contents.fp32_contents.extend(x.ravel().tolist())
        with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}") as ch:
            call = ch.unary_unary("/inference.GRPCInferenceService/ModelInfer", request_serializer=pb.ModelInferRequest.SerializeToString,
                                  response_deserializer=pb.ModelInferResponse.FromString)  # fmt: skip
            reply = call(req, timeout=60)
        assert reply.id == "r1" and reply.model_version == card["name"] and list(reply.outputs[0].shape) == [2, *reference("point_decoder", x).shape[1:]]
        got = np.frombuffer(reply.raw_output_contents[0], "<f4").reshape(reply.outputs[0].shape)
        np.testing.assert_allclose(got, reference("point_decoder", x), atol=1e-5)


class TestErrors:
    """Bad requests are refused with a message saying what was wrong, in the protocol's error shape."""

    def post(self, server, graph: str, body: bytes | dict, headers: dict | None = None) -> httpx.Response:
        data = json.dumps(body).encode() if isinstance(body, dict) else body
        return httpx.post(f"{server.url}/v2/models/{graph}/infer", content=data, headers=headers or {}, timeout=60)

    def request(self, card, graph="point_decoder", n=1, **tensor) -> dict:
        name_in, _ = tensor_names(card, graph)
        d = card["descriptor_dim"]
        t = {"name": name_in, "shape": [n, d], "datatype": "FP32", "data": [0.1] * (n * d), **tensor}
        return {"inputs": [t]}

    @pytest.mark.parametrize(
        "change, says",
        [
            ({"datatype": "FP64"}, "FP32"),
            ({"shape": [1, 3]}, "shape"),
            ({"name": "nope"}, "one input"),
            ({"data": [0.1, 0.2]}, "values"),
            ({"data": ["a"] * 256}, "numbers"),
            ({"shape": [0, 256], "data": []}, "batch dimension is 0"),
            ({"shape": "big"}, "shape"),
            ({"data": [float("nan")] * 256}, None),
        ],
    )
    def test_bad_tensor(self, server, card, change, says):
        if change.get("data") and len(change["data"]) == 256 and card["descriptor_dim"] != 256:
            change = {**change, "data": change["data"][:1] * card["descriptor_dim"]}
        body = self.request(card, **change)
        r = self.post(server, "point_decoder", json.dumps(body, allow_nan=True).encode())
        assert r.status_code == 400, r.text
        message = r.json()["error"]
        assert isinstance(message, str) and (says is None or says in message), message

    def test_binary_size_mismatch_and_bad_header(self, server, card):
        name_in, _ = tensor_names(card, "point_decoder")
        d = card["descriptor_dim"]
        head = json.dumps({"inputs": [{"name": name_in, "shape": [1, d], "datatype": "FP32", "parameters": {"binary_data_size": 4 * d}}]}).encode()
        raw = np.zeros(d, np.float32).tobytes()
        r = self.post(server, "point_decoder", head + raw[:-4], {"Inference-Header-Content-Length": str(len(head))})
        assert r.status_code == 400 and "binary_data_size" in r.json()["error"]
        r = self.post(server, "point_decoder", head + raw, {"Inference-Header-Content-Length": str(len(head) + 10**6)})
        assert r.status_code == 400 and "Inference-Header-Content-Length" in r.json()["error"]
        r = self.post(server, "point_decoder", head + raw, {"Inference-Header-Content-Length": str(len(head))})
        assert r.status_code == 200 and "inference-header-content-length" not in r.headers and len(r.json()["outputs"][0]["data"]) > 0  # JSON out unless asked
        binary_out = json.dumps({**json.loads(head), "parameters": {"binary_data_output": True}}).encode()
        r = self.post(server, "point_decoder", binary_out + raw, {"Inference-Header-Content-Length": str(len(binary_out))})
        n = int(r.headers["inference-header-content-length"])
        out = json.loads(r.content[:n])["outputs"][0]
        assert r.status_code == 200 and out["parameters"]["binary_data_size"] == len(r.content) - n == 4 * int(np.prod(out["shape"]))
        r = self.post(server, "point_decoder", b"{not json")
        assert r.status_code == 400 and "not JSON" in r.json()["error"]

    def test_inflated_body_over_the_limit(self, server, card):
        bomb = gzip.compress(b" " * (17 * 2**20))  # the shared server's limit is 16 MiB
        r = self.post(server, "point_decoder", bomb, {"Content-Encoding": "gzip"})
        assert r.status_code == 413 and "max_request_bytes" in r.json()["error"]
        r = self.post(server, "point_decoder", zlib.compress(b"{}")[:-3], {"Content-Encoding": "deflate"})
        assert r.status_code == 400
        r = self.post(server, "point_decoder", b"{}", {"Content-Encoding": "br"})
        assert r.status_code == 400 and "Content-Encoding" in r.json()["error"]

    def test_unknown_output(self, http, card):
        name_in, _ = tensor_names(card, "point_encoder")
        inp = httpclient.InferInput(name_in, [1, 1024, 6], "FP32")
        inp.set_data_from_numpy(point_patches(1))
        with pytest.raises(InferenceServerException) as info:
            http.infer("point_encoder", [inp], outputs=[httpclient.InferRequestedOutput("logits")])
        assert info.value.status() == "400" and "one output" in info.value.message()

    def test_deadline_parameter(self, http, grpc_client, card):
        """The protocol's ``timeout`` parameter (µs) bounds the call: 1 µs cannot be met."""
        x = inputs_for(card, "point_encoder", 4)
        with pytest.raises(InferenceServerException) as info:
            http_infer(http, card, "point_encoder", x, timeout=1)
        assert info.value.status() == "504" and "deadline" in info.value.message()
        with pytest.raises(InferenceServerException) as info:
            grpc_infer(grpc_client, card, "point_encoder", x, timeout=1)
        assert info.value.status() == "StatusCode.DEADLINE_EXCEEDED"

    def test_grpc_errors(self, grpc_client, server, card):
        name_in, _ = tensor_names(card, "point_decoder")
        inp = grpcclient.InferInput(name_in, [1, 3], "FP32")
        inp.set_data_from_numpy(np.zeros((1, 3), np.float32))
        with pytest.raises(InferenceServerException) as info:
            grpc_client.infer("point_decoder", [inp])
        assert info.value.status() == "StatusCode.INVALID_ARGUMENT" and "shape" in info.value.message()
        with grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}") as ch:
            call = ch.unary_unary("/inference.GRPCInferenceService/ModelInfer")
            with pytest.raises(grpc.RpcError) as err:
                call(b"\xff\xff\xff", timeout=30)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "not a valid inference.ModelInferRequest" in err.value.details()
            with pytest.raises(grpc.RpcError) as err:
                ch.unary_unary("/inference.GRPCInferenceService/ModelStreamInfer")(b"", timeout=30)
            assert err.value.code() == grpc.StatusCode.UNIMPLEMENTED

    def test_metrics(self, server, http, card):
        before = metric(server.url, "lcd_http_requests_total", route="/v2/models/{name}/infer", status="200")
        before_grpc = metric(server.url, "lcd_grpc_requests_total", method="inference.ModelInfer", code="OK")
        http_infer(http, card, "point_decoder", inputs_for(card, "point_decoder", 1))
        with grpcclient.InferenceServerClient(f"127.0.0.1:{server.grpc_port}") as c:
            grpc_infer(c, card, "point_decoder", inputs_for(card, "point_decoder", 1))
        # counted as the response goes out: poll rather than race the middleware
        wait_for(lambda: metric(server.url, "lcd_http_requests_total", route="/v2/models/{name}/infer", status="200") == before + 1, what="the REST count")
        wait_for(lambda: metric(server.url, "lcd_grpc_requests_total", method="inference.ModelInfer", code="OK") == before_grpc + 1, what="the gRPC count")
        assert metric(server.url, "lcd_inference_count_total", model="point_decoder") >= 2

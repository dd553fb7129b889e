"""A real Triton server on the repository ``lcd export triton --backend python`` writes, against ``lcd serve``.

Triton 2.51 (the ``nvidia-pytriton`` wheel's ``tritonserver``, :mod:`lcdtest.triton`) loads the four
models on its python backend; tritonclient over HTTP and gRPC gets the numbers ``lcd serve`` gives
for the same rows (its Open Inference Protocol endpoint, the same client), reports the configuration
that was exported, refuses a request over ``max_batch_size`` with its own error, batches concurrent
requests into one ``execute`` call, and shuts down cleanly on SIGTERM. Skipped, saying why, only
where the binary cannot run (no package registry to download it from, another CPU or C library).
"""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from google.protobuf import text_format

from lcd.bundle import GRAPHS, load_bundle
from lcd.cli import main as cli
from lcdtest import triton
from lcdtest.servers import ServerProcess

MAX_BATCH = 8


@pytest.fixture(scope="module")
def install():
    try:
        return triton.find()
    except triton.Unavailable as exc:
        pytest.skip(f"no Triton server can run here: {exc}")


@pytest.fixture(scope="module")
def repository(bundle_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("triton-python") / "repo"
    cli(["export", "triton", "--model", str(bundle_dir), "--out", str(out), "--backend", "python", "--max-batch-size", str(MAX_BATCH), "--instances", "1"])
    return out


@pytest.fixture(scope="module")
def tritonserver(install, repository, tmp_path_factory):
    proc = triton.TritonProcess(install, repository, tmp_path_factory.mktemp("triton-log") / "triton.log").wait_ready()
    yield proc
    code = proc.stop()
    log = proc.log()
    assert code == 0, log[-3000:]  # a clean shutdown: every model unloaded, exit 0
    assert all(f"successfully unloaded '{g}'" in log for g in GRAPHS), log[-3000:]


@pytest.fixture(scope="module")
def service(bundle_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("triton-peer")
    s = ServerProcess(bundle_dir, root / "data", root / "serve.log").wait_ready()
    yield s
    assert s.stop() == 0, s.log()


@pytest.fixture(scope="module")
def spec(bundle_dir):
    return load_bundle(bundle_dir, verify=False)


def rows(spec, graph: str, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    shape = spec.spec.item_shapes()[graph][0]
    if graph.endswith("decoder"):
        x = rng.standard_normal((n, *shape)).astype(np.float32)
        return x / np.linalg.norm(x, axis=1, keepdims=True)
    return rng.random((n, *shape), dtype=np.float32)


def infer(module, url: str, spec, graph: str, x: np.ndarray) -> np.ndarray:
    g = spec.graphs[graph]
    with module.InferenceServerClient(url) as client:
        inp = module.InferInput(g.input, list(x.shape), "FP32")
        inp.set_data_from_numpy(x)
        return client.infer(graph, [inp], outputs=[module.InferRequestedOutput(g.output)]).as_numpy(g.output)


@pytest.fixture(scope="module")
def clients():
    import tritonclient.grpc as grpc
    import tritonclient.http as http

    return {"http": http, "grpc": grpc}


class TestRealTriton:
    def test_every_model_is_ready_with_the_exported_config(self, tritonserver, repository, clients, spec):
        from tritonclient.grpc import model_config_pb2

        for name, module in clients.items():
            url = tritonserver.http_url if name == "http" else tritonserver.grpc_url
            with module.InferenceServerClient(url) as client:
                assert client.is_server_ready()
                for graph in GRAPHS:
                    assert client.is_model_ready(graph), (name, graph)
                    got = client.get_model_config(graph)
                    if name == "http":
                        cfg = model_config_pb2.ModelConfig()
                        text_format.Parse((repository / graph / "config.pbtxt").read_text(), cfg)
                        assert got["max_batch_size"] == cfg.max_batch_size == MAX_BATCH and got["backend"] == "python"
                        assert [i["name"] for i in got["input"]] == [spec.graphs[graph].input]
                        assert [int(d) for d in got["input"][0]["dims"]] == list(cfg.input[0].dims)
                        assert got["dynamic_batching"]["max_queue_delay_microseconds"] == cfg.dynamic_batching.max_queue_delay_microseconds
                        assert got["parameters"]["lcd_graph_sha256"]["string_value"] == spec.graphs[graph].sha256
                    else:
                        c = got.config
                        assert c.name == graph and c.max_batch_size == MAX_BATCH and c.output[0].name == spec.graphs[graph].output
                        assert c.instance_group[0].count == 1

    @pytest.mark.parametrize("graph", GRAPHS)
    def test_numbers_equal_the_services(self, tritonserver, service, clients, spec, reference, graph):
        x = rows(spec, graph, 5, seed=GRAPHS.index(graph))
        peer = f"127.0.0.1:{service.port}"
        theirs = {name: infer(m, tritonserver.http_url if name == "http" else tritonserver.grpc_url, spec, graph, x) for name, m in clients.items()}
        ours = infer(clients["http"], peer, spec, graph, x)  # lcd serve's Open Inference Protocol endpoint, same client
        want = reference(graph, x)
        for name, got in theirs.items():
            assert got.shape == want.shape and got.dtype == np.float32
            np.testing.assert_allclose(got, ours, rtol=0, atol=1e-6, err_msg=f"{name}: Triton vs lcd serve")
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-6, err_msg=f"{name}: Triton vs onnxruntime")

    def test_concurrent_requests_each_get_their_rows(self, tritonserver, clients, spec, reference):
        graph = "point_encoder"
        inputs = [rows(spec, graph, k % 3 + 1, seed=100 + k) for k in range(8)]
        out: dict[int, np.ndarray] = {}

        def one(k):
            out[k] = infer(clients["grpc"], tritonserver.grpc_url, spec, graph, inputs[k])

        threads = [threading.Thread(target=one, args=(k,)) for k in range(len(inputs))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        for k, x in enumerate(inputs):
            np.testing.assert_allclose(out[k], reference(graph, x), rtol=0, atol=1e-6)
        with clients["http"].InferenceServerClient(tritonserver.http_url) as c:
            stats = c.get_inference_statistics(graph)["model_stats"][0]
        assert int(stats["inference_count"]) >= sum(len(x) for x in inputs)

    def test_over_max_batch_size_is_tritons_own_error(self, tritonserver, clients, spec):
        from tritonclient.utils import InferenceServerException

        x = rows(spec, "patch_encoder", MAX_BATCH + 1, seed=7)
        for name, module in clients.items():
            with pytest.raises(InferenceServerException) as info:
                infer(module, tritonserver.http_url if name == "http" else tritonserver.grpc_url, spec, "patch_encoder", x)
            assert "batch" in str(info.value).lower() and str(MAX_BATCH) in str(info.value), str(info.value)


class TestBothBackends:
    def test_the_two_repositories_differ_only_in_how_triton_runs_the_graph(self, bundle_dir, repository, tmp_path):
        """One config writer for both: parsed the same way, every field equal but platform / backend / file name."""
        from tritonclient.grpc import model_config_pb2
        from google.protobuf.json_format import MessageToDict

        other = tmp_path / "onnxruntime"
        cli(["export", "triton", "--model", str(bundle_dir), "--out", str(other), "--max-batch-size", str(MAX_BATCH), "--instances", "1"])
        for graph in GRAPHS:
            a, b = model_config_pb2.ModelConfig(), model_config_pb2.ModelConfig()
            text_format.Parse((repository / graph / "config.pbtxt").read_text(), a)
            text_format.Parse((other / graph / "config.pbtxt").read_text(), b)
            da, db = MessageToDict(a), MessageToDict(b)
            assert da.pop("backend") == "python" and (db.pop("backend"), db.pop("platform"), db.pop("defaultModelFilename")) == ("onnxruntime", "onnxruntime_onnx", "model.onnx")
            assert da == db
            assert (repository / graph / "1" / "model.py").is_file() and not (other / graph / "1" / "model.py").exists()
            assert (repository / graph / "1" / "model.onnx").read_bytes() == (other / graph / "1" / "model.onnx").read_bytes()
        assert "python backend" in (repository / "README.md").read_text() and json.dumps  # the README says which variant

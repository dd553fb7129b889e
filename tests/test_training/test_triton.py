"""Tests for lcd.server.triton (``lcd export triton``): a Triton model repository of a stand-in bundle.

Every ``config.pbtxt`` is parsed into Triton's own ``ModelConfig`` (tritonclient ships the
proto) and every ``1/model.onnx`` runs in onnxruntime with the config's dims. A real Triton
server serves the python-backend variant in ``test_triton_server.py``.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from google.protobuf import text_format

from lcd.bundle import GRAPHS, load_bundle
from lcd.cli import build_parser, main as cli
from lcd.runtime import Model
from lcd.server.settings import Settings
from lcd.server import cli as server_cli
from lcd.training import cli as training_cli
from lcd.server.triton import TritonConf, TritonExportError, check_graph, quote, to_pbtxt, write_repository
from lcdtest.standin import make_standin_bundle

ROOT = Path(__file__).resolve().parents[2]
DIM = 16
SHIPPED = [p for p in sorted((ROOT / "models").glob("*/model.json"))]


@pytest.fixture(scope="module")
def pb2():
    return pytest.importorskip(
        "tritonclient.grpc.model_config_pb2",
        reason="tritonclient (dev dependency) ships Triton's ModelConfig proto; pip install 'tritonclient[grpc]' to check the configs",
    )


@pytest.fixture(scope="module")
def bundle_path(tmp_path_factory) -> Path:
    return make_standin_bundle(tmp_path_factory.mktemp("standin") / "standin", dim=DIM, seed=3)


@pytest.fixture(scope="module")
def settings() -> Settings:
    # not the defaults everywhere, so a value taken from the wrong field shows
    return Settings(max_batch_size=64, max_batch_sizes={"point_encoder": 8}, max_queue_delay_ms=3.5, max_queue_size=1000,
                    default_timeout_s=12.0, inference_workers=2, intra_op_threads=3)  # fmt: skip


@pytest.fixture(scope="module")
def repo(bundle_path, settings, tmp_path_factory) -> Path:
    return write_repository(bundle_path, tmp_path_factory.mktemp("triton") / "model_repository", TritonConf.from_settings(settings))


def parse(pb2, path: Path):
    return text_format.Parse(path.read_text(), pb2.ModelConfig())


def tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def session(path: Path) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


class TestLayout:
    def test_files(self, repo):
        assert sorted(tree(repo)) == sorted(["README.md"] + [f"{g}/config.pbtxt" for g in GRAPHS] + [f"{g}/1/model.onnx" for g in GRAPHS])
        assert not list(repo.parent.glob(".*tmp*")), "the temporary folder is left behind"

    def test_models_are_the_bundles_graphs(self, repo, bundle_path):
        bundle = load_bundle(bundle_path)
        for graph in GRAPHS:
            copy = repo / graph / "1" / "model.onnx"
            assert hashlib.sha256(copy.read_bytes()).hexdigest() == bundle.graphs[graph].sha256
            assert copy.read_bytes() == bundle.graphs[graph].path.read_bytes()

    def test_deterministic(self, repo, bundle_path, settings, tmp_path):
        again = write_repository(bundle_path, tmp_path / "again", TritonConf.from_settings(settings))
        assert tree(again) == tree(repo)

    def test_readme(self, repo, bundle_path):
        text = (repo / "README.md").read_text()
        assert "tritonserver --model-repository=" in text and load_bundle(bundle_path).name in text
        assert "served by a real Triton" in text and str(bundle_path) not in text  # no machine paths: deterministic


class TestModelConfig:
    """Every config.pbtxt as Triton's ModelConfig, against the bundle and the settings."""

    @pytest.mark.parametrize("graph", GRAPHS)
    def test_names_and_backend(self, pb2, repo, bundle_path, graph):
        config = parse(pb2, repo / graph / "config.pbtxt")
        entry = json.loads((bundle_path / "model.json").read_text())["files"][graph]
        assert config.name == graph and config.backend == "onnxruntime" and config.platform == "onnxruntime_onnx"
        assert config.default_model_filename == "model.onnx"
        assert [i.name for i in config.input] == [entry["input"]] and [o.name for o in config.output] == [entry["output"]]
        assert config.version_policy.WhichOneof("policy_choice") == "latest" and config.version_policy.latest.num_versions == 1

    @pytest.mark.parametrize("graph", GRAPHS)
    def test_dims_without_the_batch(self, pb2, repo, graph):
        config = parse(pb2, repo / graph / "config.pbtxt")
        expected = {
            "patch_encoder": ([64, 64, 3], [DIM]),
            "patch_decoder": ([DIM], [64, 64, 3]),
            "point_encoder": ([1024, 6], [DIM]),
            "point_decoder": ([DIM], [1024, 6]),
        }[graph]
        assert (list(config.input[0].dims), list(config.output[0].dims)) == expected
        assert config.input[0].data_type == config.output[0].data_type == pb2.TYPE_FP32

    @pytest.mark.parametrize("graph", GRAPHS)
    def test_batching_from_settings(self, pb2, repo, settings, graph):
        config = parse(pb2, repo / graph / "config.pbtxt")
        assert config.max_batch_size == settings.batch_size_for(graph) == (8 if graph == "point_encoder" else 64)
        batching = config.dynamic_batching
        assert batching.max_queue_delay_microseconds == round(settings.max_queue_delay_ms * 1000) == 3500
        assert list(batching.preferred_batch_size) == []
        policy = batching.default_queue_policy
        assert policy.max_queue_size == settings.max_queue_size == 1000
        assert policy.default_timeout_microseconds == round(settings.default_timeout_s * 1e6) == 12_000_000
        assert policy.timeout_action == pb2.ModelQueuePolicy.REJECT and policy.allow_timeout_override
        assert [(g.count, g.kind) for g in config.instance_group] == [(settings.inference_workers, pb2.ModelInstanceGroup.KIND_CPU)]
        assert config.WhichOneof("scheduling_choice") == "dynamic_batching"

    @pytest.mark.parametrize("graph", GRAPHS)
    def test_parameters(self, pb2, repo, bundle_path, settings, graph):
        config = parse(pb2, repo / graph / "config.pbtxt")
        params = {k: v.string_value for k, v in config.parameters.items()}
        bundle = load_bundle(bundle_path)
        assert params["lcd_bundle"] == bundle.name and params["lcd_graph_sha256"] == bundle.graphs[graph].sha256
        assert params["lcd_descriptor_dim"] == str(DIM) and params["lcd_format"] == "lcd-onnx/1"
        assert params["intra_op_thread_count"] == str(settings.intra_op_threads)
        assert (params["inter_op_thread_count"], params["execution_mode"]) == ("1", "0")

    def test_default_settings(self, pb2, bundle_path, tmp_path):
        s = Settings()
        out = write_repository(bundle_path, tmp_path / "r", TritonConf.from_settings(s))
        for graph in GRAPHS:
            config = parse(pb2, out / graph / "config.pbtxt")
            assert config.max_batch_size == s.batch_size_for(graph)
            assert config.dynamic_batching.max_queue_delay_microseconds == round(s.max_queue_delay_s * 1e6)
            assert config.instance_group[0].count == s.inference_workers
            # unset intra_op_threads: 0, onnxruntime picks the serving machine's cores (not this one's)
            assert config.parameters["intra_op_thread_count"].string_value == str(s.intra_op_threads or 0)

    def test_flags_override(self, pb2, bundle_path, settings, tmp_path):
        conf = TritonConf.from_settings(settings, max_batch_size=5, instances=4, kind="gpu")
        out = write_repository(bundle_path, tmp_path / "r", conf)
        for graph in GRAPHS:
            config = parse(pb2, out / graph / "config.pbtxt")
            assert config.max_batch_size == 5
            assert [(g.count, g.kind) for g in config.instance_group] == [(4, pb2.ModelInstanceGroup.KIND_GPU)]

    def test_strings_are_escaped(self, pb2, bundle_path, settings, tmp_path):
        odd = tmp_path / "odd"
        make_standin_bundle(odd, dim=DIM, seed=3)
        card = json.loads((odd / "model.json").read_text())
        card["name"] = 'lcd "quoted" \\ back\\slash é\n'
        (odd / "model.json").write_text(json.dumps(card))  # the sha256s cover the graphs, not model.json
        out = write_repository(odd, tmp_path / "r", TritonConf.from_settings(settings))
        config = parse(pb2, out / "patch_encoder" / "config.pbtxt")
        assert config.parameters["lcd_bundle"].string_value == card["name"]

    def test_pbtxt_writer(self, pb2):
        message = {"name": "m", "max_batch_size": 2, "input": [{"name": "a", "dims": [1, 2]}, {"name": "b", "dims": []}],
                   "dynamic_batching": {}, "model_transaction_policy": {"decoupled": False}}  # fmt: skip
        config = text_format.Parse(to_pbtxt(message), pb2.ModelConfig())
        assert [(i.name, list(i.dims)) for i in config.input] == [("a", [1, 2]), ("b", [])]
        assert config.HasField("dynamic_batching") and config.max_batch_size == 2
        assert quote('a"b\\c\x01') == '"a\\"b\\\\c\\001"'


class TestModelsRun:
    """Each 1/model.onnx, at the config's dims, batches 1 and 3: the bundle's own outputs."""

    @pytest.mark.parametrize("graph", GRAPHS)
    def test_shapes_and_values(self, pb2, repo, bundle_path, graph):
        config = parse(pb2, repo / graph / "config.pbtxt")
        triton = session(repo / graph / "1" / "model.onnx")
        reference = Model(load_bundle(bundle_path), graphs=(graph,), threads=1)
        (inp,), (out,) = config.input, config.output
        assert [i.name for i in triton.get_inputs()] == [inp.name] and [o.name for o in triton.get_outputs()] == [out.name]
        rng = np.random.default_rng(7)
        for batch in (1, 3):
            assert batch <= config.max_batch_size
            x = rng.random((batch, *inp.dims), dtype=np.float32)
            if graph.endswith("_decoder"):
                x /= np.linalg.norm(x, axis=1, keepdims=True)  # decoders take unit descriptors
            (got,) = triton.run([out.name], {inp.name: x})
            assert got.shape == (batch, *out.dims) and got.dtype == np.float32
            np.testing.assert_allclose(got, reference.run(graph, x), rtol=0, atol=1e-6)

    @pytest.mark.parametrize("graph", GRAPHS)
    def test_full_shape_is_batch_plus_dims(self, pb2, repo, graph):
        # Triton's full shape is [-1] + dims when max_batch_size > 0: the graph's first dim is dynamic
        config = parse(pb2, repo / graph / "config.pbtxt")
        model = onnx.load(str(repo / graph / "1" / "model.onnx"))
        for value, tensor in ((model.graph.input[0], config.input[0]), (model.graph.output[0], config.output[0])):
            dims = value.type.tensor_type.shape.dim
            assert not dims[0].HasField("dim_value") and [d.dim_value for d in dims[1:]] == list(tensor.dims)


class TestChecks:
    @pytest.mark.parametrize("card", SHIPPED, ids=lambda p: p.parent.name)
    def test_shipped_bundles_have_a_dynamic_batch(self, card):
        bundle = load_bundle(card.parent)
        for graph in GRAPHS:
            check_graph(bundle, graph)

    def test_fixed_batch_is_refused(self, bundle_path, settings, tmp_path):
        bad = make_standin_bundle(tmp_path / "fixed", dim=DIM, seed=3)
        model = onnx.load(str(bad / "patch_encoder.onnx"))
        model.graph.input[0].type.tensor_type.shape.dim[0].dim_value = 4
        (bad / "patch_encoder.onnx").write_bytes(model.SerializeToString())
        card = json.loads((bad / "model.json").read_text())
        card["files"]["patch_encoder"]["sha256"] = hashlib.sha256((bad / "patch_encoder.onnx").read_bytes()).hexdigest()
        (bad / "model.json").write_text(json.dumps(card))
        with pytest.raises(TritonExportError, match=r"patch_encoder.onnx: input 'patches' has no dynamic batch dim"):
            write_repository(bad, tmp_path / "r", TritonConf.from_settings(settings))
        assert not (tmp_path / "r").exists()

    def test_corrupt_bundle_is_refused(self, bundle_path, settings, tmp_path):
        bad = make_standin_bundle(tmp_path / "corrupt", dim=DIM, seed=3)
        with open(bad / "point_decoder.onnx", "ab") as f:
            f.write(b"\0")
        with pytest.raises(TritonExportError, match="point_decoder: sha256"):
            write_repository(bad, tmp_path / "r", TritonConf.from_settings(settings))

    def test_existing_out(self, bundle_path, settings, tmp_path):
        out = tmp_path / "r"
        out.mkdir()
        (out / "keep.txt").write_text("x")
        with pytest.raises(TritonExportError, match="exists and is not empty"):
            write_repository(bundle_path, out, TritonConf.from_settings(settings))
        assert (out / "keep.txt").exists()
        write_repository(bundle_path, out, TritonConf.from_settings(settings), overwrite=True)
        assert not (out / "keep.txt").exists() and (out / "patch_encoder" / "config.pbtxt").is_file()

    def test_bad_conf(self, settings):
        with pytest.raises(TritonExportError, match="kind must be one of cpu, gpu"):
            TritonConf.from_settings(settings, kind="tpu")
        with pytest.raises(TritonExportError, match="instances must be >= 1"):
            TritonConf(max_batch_sizes={g: 1 for g in GRAPHS}, max_queue_delay_us=0, max_queue_size=1, default_timeout_us=0, instances=0)

    def test_no_tritonclient_protobuf_or_training_import(self):
        names = set()
        for node in ast.walk(ast.parse((ROOT / "server" / "triton.py").read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                names.add(node.module or "")
        assert not any(n.startswith(("tritonclient", "google.protobuf", "lcd.training")) for n in names), names

    def test_training_imports_nothing_of_the_server(self):
        """`lcd export triton` is the server's (lcd.server.cli adds it under the training subsystem's `lcd export`)."""
        from test_layers import ALLOWED, imports, modules

        found = {(p.relative_to(ROOT).as_posix(), n) for package, pkg, p in modules() if package == "lcd.training" for n in imports(p, pkg) if n.startswith("lcd.server")}
        assert found == set() and not ALLOWED


class TestCli:
    def test_writes_the_same_repository(self, bundle_path, tmp_path, monkeypatch):
        monkeypatch.setenv("LCD_MAX_QUEUE_DELAY_MS", "5")
        monkeypatch.setenv("LCD_INFERENCE_WORKERS", "3")
        cli(["export", "triton", "--model", str(bundle_path), "--out", str(tmp_path / "cli")])
        api = write_repository(bundle_path, tmp_path / "api", TritonConf.from_settings(Settings()))
        assert tree(tmp_path / "cli") == tree(api)
        assert "max_queue_delay_microseconds: 5000" in (tmp_path / "cli" / "patch_encoder" / "config.pbtxt").read_text()
        assert "count: 3" in (tmp_path / "cli" / "point_encoder" / "config.pbtxt").read_text()

    def test_flags(self, pb2, bundle_path, tmp_path):
        out = tmp_path / "cli"
        cli(["export", "triton", "--model", str(bundle_path), "--out", str(out), "--max-batch-size", "16", "--instances", "2", "--kind", "gpu"])
        config = parse(pb2, out / "point_decoder" / "config.pbtxt")
        assert config.max_batch_size == 16 and [(g.count, g.kind) for g in config.instance_group] == [(2, pb2.ModelInstanceGroup.KIND_GPU)]
        with pytest.raises(SystemExit, match="exists and is not empty"):
            cli(["export", "triton", "--model", str(bundle_path), "--out", str(out)])
        cli(["export", "triton", "--model", str(bundle_path), "--out", str(out), "--overwrite"])
        assert parse(pb2, out / "point_decoder" / "config.pbtxt").max_batch_size == Settings().batch_size_for("point_decoder")

    def test_errors(self, bundle_path, tmp_path, capsys):
        with pytest.raises(SystemExit, match="lcd export triton: no model.json"):
            cli(["export", "triton", "--model", str(tmp_path / "missing"), "--out", str(tmp_path / "r")])
        with pytest.raises(SystemExit, match="--checkpoint/--untrained belong to `lcd export`"):
            cli(["export", "--checkpoint", "best.pth", "triton", "--model", str(bundle_path), "--out", str(tmp_path / "r")])
        with pytest.raises(SystemExit) as exc:
            cli(["export", "triton", "--out", str(tmp_path / "r")])
        assert exc.value.code == 2 and "--model" in capsys.readouterr().err

    def test_triton_parses(self):
        args = build_parser().parse_args(["export", "triton", "--model", "models/lcd-d256", "--out", "model_repository/"])
        assert args.export_command == "triton" and args.func is server_cli._run_export_triton
        assert (args.model, args.out, args.kind, args.max_batch_size, args.instances) == (Path("models/lcd-d256"), Path("model_repository"), "cpu", None, None)


class TestOldExportInvocation:
    """``lcd export --checkpoint ... --out ...`` is unchanged by the triton subcommand."""

    def test_parses_as_before(self):
        args = build_parser().parse_args(["export", "--checkpoint", "runs/d256/best.pth", "--out", "models/my-model", "--name", "m", "--opset", "18"])
        assert args.export_command is None
        assert isinstance(args.func, functools.partial) and args.func.func is training_cli._run_export
        assert (args.checkpoint, args.out, args.name, args.opset, args.untrained) == (Path("runs/d256/best.pth"), Path("models/my-model"), "m", 18, False)

    def test_untrained_parses(self):
        args = build_parser().parse_args(["export", "--untrained", "--dim", "16", "--seed", "2", "--out", "o"])
        assert args.export_command is None and (args.untrained, args.dim, args.seed, args.checkpoint) == (True, 16, 2, None)

    def test_a_folder_named_triton_is_still_an_out(self):
        args = build_parser().parse_args(["export", "--untrained", "--out", "triton"])
        assert args.export_command is None and args.out == Path("triton")

    def test_out_still_required(self, capsys):
        with pytest.raises(SystemExit) as exc:
            cli(["export", "--checkpoint", "best.pth"])
        assert exc.value.code == 2 and "required: --out" in capsys.readouterr().err

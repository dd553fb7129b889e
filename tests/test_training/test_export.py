"""Tests for lcd.training.export: real ONNX files, real onnxruntime sessions."""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from lcd.cli import main as cli
from lcd.training import export as export_mod
from lcd.training.export import ExportError, export_models, sample_inputs
from lcd.training.models import build, load_official

from .test_models import official_checkpoint

GRAPHS = {
    "patch_encoder": ("patches", "descriptors", (64, 64, 3)),
    "patch_decoder": ("descriptors", "patches", None),
    "point_encoder": ("points", "descriptors", (1024, 6)),
    "point_decoder": ("descriptors", "points", None),
}
RUN = {  # as lcd train writes it
    "config": "tiny",
    "data": ["pairs.h5"],
    "steps": 7,
    "wall_time_s": 1.5,
    "epochs": 0.5,
    "metrics": {"top1_2d3d": 0.25, "fpr95": 0.5, "step": 7},
    "best_metrics": {"top1_2d3d": 0.5, "fpr95": 0.2, "step": 5},
}
SHIPPED = Path(__file__).resolve().parents[2] / "models" / "lcd-d256-untrained"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _torch_graph(patchnet, pointnet, graph):
    return {
        "patch_encoder": patchnet.encode,
        "patch_decoder": patchnet.decode,
        "point_encoder": pointnet.encode,
        "point_decoder": pointnet.decode,
    }[graph]


def _max_diff(bundle: Path, patchnet, pointnet, graph: str, batch: int, dim: int) -> float:
    name, _, shape = GRAPHS[graph]
    x = sample_inputs(name, batch, shape or (dim,), torch.Generator().manual_seed(batch))
    session = ort.InferenceSession(str(bundle / f"{graph}.onnx"), providers=["CPUExecutionProvider"])
    (got,) = session.run(None, {name: x.numpy()})
    with torch.no_grad():
        expected = _torch_graph(patchnet, pointnet, graph)(x).numpy()
    assert got.shape == expected.shape
    return float(np.abs(got - expected).max())


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """An official-layout checkpoint (with stn tensors) plus a run.json, exported through the CLI."""
    root = tmp_path_factory.mktemp("export")
    ckpt = official_checkpoint(16, seed=5)
    torch.save(ckpt, root / "best.pth")
    (root / "run.json").write_text(json.dumps(RUN))
    cli(["export", "--checkpoint", str(root / "best.pth"), "--out", str(root / "bundle"), "--name", "test-model"])
    return root / "bundle", ckpt


@pytest.mark.slow
class TestExport:
    def test_model_json_schema(self, exported):
        bundle, _ = exported
        meta = json.loads((bundle / "model.json").read_text())
        assert set(meta) == {
            "format", "name", "descriptor_dim", "patch_size", "num_points", "radius", "point_axes", "trained", "description", "opset",
            "inputs", "files", "training", "metrics", "versions", "parity_max_abs_diff",
        }  # fmt: skip
        assert meta["format"] == "lcd-onnx/1" and meta["name"] == "test-model" and meta["descriptor_dim"] == 16
        assert (meta["patch_size"], meta["num_points"], meta["radius"], meta["trained"]) == (64, 1024, 0.15, True)
        assert meta["opset"] >= 17
        assert meta["inputs"]["patches"] == {"layout": "NHWC", "shape": ["N", 64, 64, 3], "dtype": "float32", "range": [0, 1], "meaning": "RGB"}
        assert meta["inputs"]["points"]["shape"] == ["N", 1024, 6] and meta["inputs"]["points"]["layout"] == "NPC"
        assert meta["inputs"]["descriptors"] == {"shape": ["N", 16], "dtype": "float32", "meaning": "unit L2 norm"}
        assert meta["training"]["config"] == "tiny" and meta["training"]["steps"] == 5 and meta["training"]["data"] == ["pairs.h5"]
        assert meta["training"]["checkpoint"] == "best.pth" and len(meta["training"]["checkpoint_sha256"]) == 64
        assert meta["metrics"] == RUN["best_metrics"]
        assert set(meta["versions"]) == {"lcd", "torch", "onnx", "onnxruntime"}
        assert set(meta["parity_max_abs_diff"]) == set(GRAPHS) and max(meta["parity_max_abs_diff"].values()) <= 1e-4

    def test_files_and_hashes(self, exported):
        bundle, _ = exported
        meta = json.loads((bundle / "model.json").read_text())
        for graph, (inp, out, _) in GRAPHS.items():
            entry = meta["files"][graph]
            assert entry["path"] == f"{graph}.onnx" and (entry["input"], entry["output"]) == (inp, out)
            assert entry["sha256"] == _sha256(bundle / entry["path"])
        assert sorted(p.name for p in bundle.iterdir()) == sorted([f"{g}.onnx" for g in GRAPHS] + ["model.json"])

    def test_graph_metadata_mirrors_model_json(self, exported):
        bundle, _ = exported
        meta = json.loads((bundle / "model.json").read_text())
        for entry in meta["files"].values():
            del entry["sha256"]
        for graph in GRAPHS:
            props = {p.key: p.value for p in onnx.load(str(bundle / f"{graph}.onnx")).metadata_props}
            assert json.loads(props["lcd_model_json"]) == meta

    def test_dynamic_batch_axis_and_opset(self, exported):
        bundle, _ = exported
        for graph, (inp, out, _) in GRAPHS.items():
            model = onnx.load(str(bundle / f"{graph}.onnx"))
            assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
            for value, name in ((model.graph.input[0], inp), (model.graph.output[0], out)):
                dims = value.type.tensor_type.shape.dim
                assert value.name == name and dims[0].dim_param == "N"
                assert all(d.dim_value > 0 for d in list(dims)[1:]), f"{graph} {name}: only the batch may be dynamic"

    @pytest.mark.parametrize("graph", list(GRAPHS))
    def test_parity_with_torch(self, exported, graph):
        bundle, ckpt = exported
        patchnet, pointnet, dim = load_official(ckpt)
        # export() itself checked batches 1, 7 and 300; this is an independent check.
        for batch in (1, 7, 64):
            assert _max_diff(bundle, patchnet, pointnet, graph, batch, dim) <= 1e-4

    def test_model_left_untouched_and_untrained_record(self, tmp_path):
        torch.manual_seed(2)
        patchnet, pointnet = build(16)  # in training mode: export must not flip or update it
        before = copy.deepcopy((patchnet.state_dict(), pointnet.state_dict()))
        path = export_models(patchnet, pointnet, tmp_path / "u", trained=False)
        assert patchnet.training and pointnet.training
        for old, new in zip(before, (patchnet.state_dict(), pointnet.state_dict())):
            assert all(torch.equal(old[k], new[k]) for k in old)
        meta = json.loads(path.read_text())
        assert meta["trained"] is False and meta["training"] == {} and "UNTRAINED" in meta["description"]
        assert meta["name"] == "u"

    def test_exception(self, tmp_path, monkeypatch):
        patchnet, pointnet = build(16)
        monkeypatch.setattr(export_mod, "PARITY_TOLERANCE", -1.0)
        with pytest.raises(ExportError, match=r"patch_encoder: onnxruntime differs from torch by .* on batches"):
            export_models(patchnet, pointnet, tmp_path / "x")
        with pytest.raises(ValueError, match="opset must be >= 17"):
            export_models(patchnet, pointnet, tmp_path / "y", opset=13)


class TestRunRecord:
    def test_metrics_belong_to_the_checkpoint(self, tmp_path):
        (tmp_path / "run.json").write_text(json.dumps(RUN))
        for name in ("best.pth", "last.pth"):
            (tmp_path / name).write_bytes(b"x")
        training, metrics = export_mod._run_record(tmp_path / "best.pth")
        assert metrics == RUN["best_metrics"] and training["steps"] == 5
        training, metrics = export_mod._run_record(tmp_path / "last.pth")
        assert metrics == RUN["metrics"] and training["steps"] == 7
        (tmp_path / "run.json").write_text(json.dumps({**RUN, "steps": 9}))  # last.pth saved after the validation
        assert export_mod._run_record(tmp_path / "last.pth")[1] == {}

    def test_bare_checkpoint(self, tmp_path):
        (tmp_path / "model.pth").write_bytes(b"x")
        training, metrics = export_mod._run_record(tmp_path / "model.pth")
        assert metrics == {} and training["config"] is None and training["checkpoint"] == "model.pth"


class TestPointAxes:
    def test_bare_checkpoint_needs_the_flag(self, tmp_path):
        """A bare checkpoint says nothing of its axes: "world" unless --point-axes says otherwise."""
        torch.save(official_checkpoint(16, seed=1), tmp_path / "model.pth")
        cli(["export", "--checkpoint", str(tmp_path / "model.pth"), "--out", str(tmp_path / "w")])
        cli(["export", "--checkpoint", str(tmp_path / "model.pth"), "--out", str(tmp_path / "c"), "--point-axes", "camera"])
        assert json.loads((tmp_path / "w" / "model.json").read_text())["point_axes"] == "world"
        assert json.loads((tmp_path / "c" / "model.json").read_text())["point_axes"] == "camera"

    def test_exception(self, tmp_path):
        torch.save(official_checkpoint(16, seed=1), tmp_path / "best.pth")
        (tmp_path / "run.json").write_text(json.dumps({**RUN, "point_axes": "camera"}))
        with pytest.raises(ValueError, match="trained on camera-axes patches"):
            export_mod.export(tmp_path / "best.pth", tmp_path / "g", point_axes="gravity")
        with pytest.raises(ValueError, match="point_axes must be one of"):
            export_mod.export(tmp_path / "best.pth", tmp_path / "g", point_axes="up")

    def test_cli_choices_are_the_builders(self):
        from lcd.pairs import AXES
        from lcd.training.cli import AXES as CLI_AXES

        assert CLI_AXES == AXES


class TestShippedUntrainedModel:
    def test_hashes_and_record(self):
        meta = json.loads((SHIPPED / "model.json").read_text())
        assert meta["trained"] is False and meta["descriptor_dim"] == 256 and "UNTRAINED" in meta["description"]
        for entry in meta["files"].values():
            assert entry["sha256"] == _sha256(SHIPPED / entry["path"])
        assert "untrained" in (SHIPPED / "README.md").read_text().lower()

    def test_is_the_seed_0_untrained_model(self):
        torch.manual_seed(0)
        patchnet, pointnet = build(256)
        patchnet.eval(), pointnet.eval()
        for graph in GRAPHS:
            assert _max_diff(SHIPPED, patchnet, pointnet, graph, 3, 256) <= 1e-4

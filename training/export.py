"""Export an LCD checkpoint to four ONNX graphs plus ``model.json``.

``lcd export --checkpoint FILE.pth --out DIR`` (ours or an official ``model.pth``)
writes::

    patch_encoder.onnx  patches (N, 64, 64, 3) float32 NHWC in [0, 1] -> descriptors (N, D)
    patch_decoder.onnx  descriptors (N, D) -> patches (N, 64, 64, 3)
    point_encoder.onnx  points (N, 1024, 6) float32 -> descriptors (N, D)
    point_decoder.onnx  descriptors (N, D) -> points (N, 1024, 6)
    model.json          format "lcd-onnx/1": sizes, layouts, training, metrics, sha256s

Every graph has a dynamic batch axis ``N``; onnxruntime is checked against torch on
batches of 1, 7 and 300 and the export fails (:class:`ExportError`) beyond 1e-4.
The networks are deep-copied and put in eval mode first, and their BatchNorm
statistics are compared before and after, so exporting never touches a model.
Each graph's ``metadata_props["lcd_model_json"]`` holds ``model.json`` without the
sha256s (a file cannot hold its own hash).

``python -m lcd.training.export --untrained --seed 0 --out models/lcd-d256-untrained``
exports a seeded, untrained placeholder.
"""

from __future__ import annotations

import argparse
import copy
import io
import json
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import lcd
from lcd import NUM_POINTS, PATCH_SIZE, RADIUS
from lcd.bundle import FORMAT, sha256_file
from lcd.pairs import AXES as POINT_AXES
from lcd.training.models import POINT_CHANNELS, build, load_official

METADATA_KEY = "lcd_model_json"
PARITY_BATCHES = (1, 7, 300)
PARITY_TOLERANCE = 1e-4


class ExportError(RuntimeError):
    """An exported graph disagrees with torch, or exporting changed the model."""


class _Encoder(nn.Module):
    """Graph body: raw encoder + L2 normalisation (the descriptors the service serves)."""

    def __init__(self, autoencoder: nn.Module):
        super().__init__()
        self.encoder = autoencoder.encoder

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.encoder(x), dim=1)


def _graphs(patchnet: nn.Module, pointnet: nn.Module, dim: int) -> dict[str, dict[str, Any]]:
    """name -> module, input/output names and the per-sample input shape."""
    return {
        "patch_encoder": {"module": _Encoder(patchnet), "input": "patches", "output": "descriptors", "shape": (PATCH_SIZE, PATCH_SIZE, 3)},
        "patch_decoder": {"module": patchnet.decoder, "input": "descriptors", "output": "patches", "shape": (dim,)},
        "point_encoder": {"module": _Encoder(pointnet), "input": "points", "output": "descriptors", "shape": (NUM_POINTS, POINT_CHANNELS)},
        "point_decoder": {"module": pointnet.decoder, "input": "descriptors", "output": "points", "shape": (dim,)},
    }


def sample_inputs(name: str, batch: int, shape: tuple[int, ...], generator: torch.Generator) -> torch.Tensor:
    """Random inputs in each graph's documented range, ``(batch, *shape)`` float32."""
    if name == "patches":
        return torch.rand(batch, *shape, generator=generator)
    if name == "points":
        x = torch.rand(batch, *shape, generator=generator)
        x[..., :3] = x[..., :3] * 2 - 1
        return x
    return F.normalize(torch.randn(batch, *shape, generator=generator), dim=1)


def _to_onnx(module: nn.Module, example: torch.Tensor, input_name: str, output_name: str, opset: int):
    import onnx

    buf = io.BytesIO()
    with warnings.catch_warnings():
        # The TorchScript exporter announces its own deprecation; it is the one whose
        # dynamic_axes export these graphs cleanly at opset 17 in torch 2.13.
        warnings.simplefilter("ignore", category=FutureWarning)
        warnings.simplefilter("ignore", category=DeprecationWarning)
        torch.onnx.export(
            module,
            (example,),
            buf,
            input_names=[input_name],
            output_names=[output_name],
            opset_version=opset,
            dynamo=False,
            dynamic_axes={input_name: {0: "N"}, output_name: {0: "N"}},
        )
    proto = onnx.load_from_string(buf.getvalue())
    # The exporter leaves reshaped output dims symbolic; all but the batch are fixed.
    with torch.no_grad():
        out_shape = module(example).shape
    dims = proto.graph.output[0].type.tensor_type.shape.dim
    for dim, size in zip(list(dims)[1:], out_shape[1:]):
        dim.Clear()
        dim.dim_value = int(size)
    onnx.checker.check_model(proto, full_check=True)
    return proto


def _parity(model_proto, module: nn.Module, input_name: str, shape: tuple[int, ...], seed: int) -> dict[str, float]:
    import onnxruntime as ort

    session = ort.InferenceSession(model_proto.SerializeToString(), providers=["CPUExecutionProvider"])
    generator = torch.Generator().manual_seed(seed)
    diffs = {}
    for batch in PARITY_BATCHES:
        x = sample_inputs(input_name, batch, shape, generator)
        with torch.inference_mode():
            # Chunks: eval mode is per-sample, and 300 point patches at once would make
            # torch hold 1.2 GB activations.
            expected = torch.cat([module(chunk) for chunk in x.split(32)]).numpy()
        (got,) = session.run(None, {input_name: x.numpy()})
        if got.shape != expected.shape:
            raise ExportError(f"{input_name} batch {batch}: onnxruntime output shape {got.shape}, torch {expected.shape}")
        diffs[str(batch)] = float(np.abs(got - expected).max())
    return diffs


def _bn_state(*models: nn.Module) -> dict[str, torch.Tensor]:
    return {f"{i}.{k}": v.detach().clone() for i, m in enumerate(models) for k, v in m.state_dict().items()}


def _versions() -> dict[str, str]:
    import onnx
    import onnxruntime

    return {"lcd": lcd.__version__, "torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__}


def _run_record(checkpoint: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(training, metrics)`` for ``checkpoint`` from the ``run.json`` that ``lcd train`` writes next to it.

    ``best.pth`` gets the best validation and the step it was reached at; ``last.pth``
    gets the latest validation only when it was taken at the checkpoint's step.
    A bare checkpoint (e.g. an official release) says nothing about its training.
    """
    run_path = checkpoint.parent / "run.json"
    run = json.loads(run_path.read_text()) if run_path.is_file() else {}
    if not run:
        training = {"data": [], "config": None, "steps": None, "wall_time_s": None}
        metrics: dict[str, Any] = {}
    else:
        training = {k: run.get(k) for k in ("data", "config", "steps", "wall_time_s", "epochs", "seed", "world_size", "point_axes")}
        best, latest = run.get("best_metrics") or {}, run.get("metrics") or {}
        if checkpoint.name == "best.pth" and best:
            metrics, training["steps"] = best, best.get("step", training["steps"])
            training["epochs"] = best.get("epoch", training["epochs"])
        elif latest.get("step") == run.get("steps"):
            metrics = latest
        else:
            metrics = {}
    training["checkpoint"] = checkpoint.name
    training["checkpoint_sha256"] = sha256_file(checkpoint)
    return training, metrics


def _describe(dim: int, trained: bool, training: dict[str, Any], checkpoint: Path | None) -> str:
    if not trained:
        return (
            f"UNTRAINED placeholder: the LCD-D{dim} architecture with random weights and BatchNorm "
            "statistics at their initial values. Its descriptors carry no learned meaning and must not be "
            "used for matching; it exists only so the service can run until the trained release model ships."
        )
    if training.get("config"):
        return (
            f"LCD-D{dim} dual auto-encoder trained with preset {training['config']!r} for "
            f"{training.get('steps')} steps on {', '.join(map(str, training.get('data', []))) or 'unrecorded data'}."
        )
    return f"LCD-D{dim} dual auto-encoder exported from checkpoint {checkpoint.name if checkpoint else '?'}."


def export_models(
    patchnet: nn.Module,
    pointnet: nn.Module,
    out_dir: str | Path,
    name: str | None = None,
    opset: int = 17,
    trained: bool = True,
    training: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
    description: str | None = None,
    seed: int = 0,
) -> Path:
    """Export two networks (left untouched) to ``out_dir``; returns the ``model.json`` path."""
    import onnx

    if opset < 17:
        raise ValueError(f"opset must be >= 17, got {opset}")
    dim = int(patchnet.descriptor_dim)
    if int(pointnet.descriptor_dim) != dim:
        raise ValueError(f"patchnet has D={dim} but pointnet has D={pointnet.descriptor_dim}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    before = _bn_state(patchnet, pointnet)
    patch, point = copy.deepcopy(patchnet).eval(), copy.deepcopy(pointnet).eval()
    training = dict(training or {})

    protos, parity = {}, {}
    for i, (graph, spec) in enumerate(_graphs(patch, point, dim).items()):
        module = spec["module"].eval()
        example = sample_inputs(spec["input"], 2, spec["shape"], torch.Generator().manual_seed(seed))
        protos[graph] = _to_onnx(module, example, spec["input"], spec["output"], opset)
        diffs = _parity(protos[graph], module, spec["input"], spec["shape"], seed + i)
        worst = max(diffs.values())
        if not worst <= PARITY_TOLERANCE:  # also catches NaN
            raise ExportError(f"{graph}: onnxruntime differs from torch by {worst:.3g} (> {PARITY_TOLERANCE}) on batches {diffs}")
        parity[graph] = worst

    changed = [k for k, v in _bn_state(patchnet, pointnet).items() if not torch.equal(v, before[k])]
    changed += [k for k, v in _bn_state(patch, point).items() if not torch.equal(v, before[k])]
    if changed:
        raise ExportError(f"exporting changed model state: {changed[:5]}")

    meta = {
        "format": FORMAT,
        "name": name or out_dir.name,
        "descriptor_dim": dim,
        "patch_size": PATCH_SIZE,
        "num_points": NUM_POINTS,
        "radius": RADIUS,
        # The axes 3D patches are cut in (lcd.patches): "world", "camera" or "gravity".
        "point_axes": str(training.get("point_axes") or "world"),
        "trained": bool(trained),
        "description": description or _describe(dim, trained, training, None),
        "opset": opset,
        "inputs": {
            "patches": {"layout": "NHWC", "shape": ["N", PATCH_SIZE, PATCH_SIZE, 3], "dtype": "float32", "range": [0, 1], "meaning": "RGB"},
            "points": {
                "layout": "NPC",
                "shape": ["N", NUM_POINTS, POINT_CHANNELS],
                "dtype": "float32",
                "meaning": "xyz=(p-center)/radius in [-1,1], rgb in [0,1]",
            },
            "descriptors": {"shape": ["N", dim], "dtype": "float32", "meaning": "unit L2 norm"},
        },
        "files": {
            graph: {"path": f"{graph}.onnx", "input": spec["input"], "output": spec["output"]}
            for graph, spec in _graphs(patch, point, dim).items()
        },
        "training": training if trained else {},
        "metrics": dict(metrics or {}),
        "versions": _versions(),
        "parity_max_abs_diff": parity,
    }
    embedded = json.dumps(meta, sort_keys=True)
    for graph, proto in protos.items():
        del proto.metadata_props[:]
        entry = proto.metadata_props.add()
        entry.key, entry.value = METADATA_KEY, embedded
        path = out_dir / meta["files"][graph]["path"]
        onnx.save_model(proto, path)  # weights inline: one self-contained file per graph
        meta["files"][graph]["sha256"] = sha256_file(path)
    model_json = out_dir / "model.json"
    model_json.write_text(json.dumps(meta, indent=2) + "\n")
    return model_json


def export(
    checkpoint: str | Path,
    out_dir: str | Path,
    name: str | None = None,
    opset: int = 17,
    point_axes: str | None = None,
) -> Path:
    """Export ``checkpoint`` (``{"patchnet", "pointnet"}``, ours or official) to ``out_dir``.

    ``run.json`` next to the checkpoint (written by ``lcd train``) supplies the
    training record and metrics. ``point_axes`` ("world", "camera" or "gravity") is
    the axes the 3D patches were cut in: the run record's by default, "world" for a
    bare checkpoint. Giving one that contradicts the run record is an error.
    Returns the ``model.json`` path.
    """
    checkpoint = Path(checkpoint)
    patchnet, pointnet, dim = load_official(checkpoint)
    training, metrics = _run_record(checkpoint)
    if point_axes is not None:
        if point_axes not in POINT_AXES:
            raise ValueError(f"point_axes must be one of {POINT_AXES}, got {point_axes!r}")
        recorded = training.get("point_axes")
        if recorded and recorded != point_axes:
            raise ValueError(f"{checkpoint} was trained on {recorded}-axes patches (its run.json), not {point_axes}")
        training["point_axes"] = point_axes
    return export_models(
        patchnet,
        pointnet,
        out_dir,
        name=name,
        opset=opset,
        trained=True,
        training=training,
        metrics=metrics,
        description=_describe(dim, True, training, checkpoint),
    )


def export_untrained(out_dir: str | Path, descriptor_dim: int = 256, seed: int = 0, name: str | None = None, opset: int = 17) -> Path:
    """Export a freshly initialised model after ``torch.manual_seed(seed)``: a placeholder only."""
    torch.manual_seed(seed)
    patchnet, pointnet = build(descriptor_dim)
    return export_models(
        patchnet.eval(),
        pointnet.eval(),
        out_dir,
        name=name,
        opset=opset,
        trained=False,
        metrics={},
        description=None,
        seed=seed,
    )


def main(args: argparse.Namespace) -> None:
    """CLI: ``lcd export --checkpoint FILE.pth --out DIR`` or ``--untrained [--dim D --seed S]``."""
    if getattr(args, "untrained", False):
        path = export_untrained(args.out, descriptor_dim=args.dim, seed=args.seed, name=args.name, opset=args.opset)
    elif args.checkpoint is None:
        raise SystemExit("lcd export: give --checkpoint FILE.pth, or --untrained for a placeholder model")
    else:
        path = export(args.checkpoint, args.out, name=args.name, opset=args.opset, point_axes=getattr(args, "point_axes", None))
    meta = json.loads(path.read_text())
    print(f"wrote {path.parent}: D={meta['descriptor_dim']} trained={meta['trained']} parity_max_abs_diff={meta['parity_max_abs_diff']}")


if __name__ == "__main__":
    from lcd.cli import main as cli_main

    cli_main(["export", *sys.argv[1:]])  # same flags as `lcd export`

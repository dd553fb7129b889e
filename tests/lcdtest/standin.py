"""A tiny stand-in model bundle for server tests (onnx helper API; no torch).

Same I/O names, shapes and ``model.json`` schema as ``lcd export``, but the
graphs are fixed random maps: patch_encoder flattens and projects, point_encoder
is a shared per-point MLP + max-pool (PointNet-like, order invariant), both end
in L2 normalisation; the decoders project back and squash to the value ranges.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 17


def _save(graph: onnx.GraphProto, path: Path) -> str:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="lcd-tests-standin")
    model.ir_version = 8
    onnx.checker.check_model(model)
    path.write_bytes(model.SerializeToString())
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _init(name: str, array: np.ndarray) -> onnx.TensorProto:
    return numpy_helper.from_array(np.asarray(array), name)


def make_standin_bundle(root: str | Path, dim: int = 32, seed: int = 0, patch: int = 64, points: int = 1024, point_encoder: str = "mlp") -> Path:
    """Write patch/point encoder/decoder ONNX graphs and model.json into ``root``; return it.

    point_encoder: ``"mlp"`` (a per-point MLP + max-pool) or ``"mean"`` (the mean point, projected: microseconds
    a row, so that a benchmark of a server on it measures the server's own work per request).
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    f32 = TensorProto.FLOAT
    pix = patch * patch * 3
    files = {}

    w = (rng.standard_normal((pix, dim)) / np.sqrt(pix)).astype(np.float32)
    g = helper.make_graph(
        [
            helper.make_node("Reshape", ["patches", "flat_shape"], ["flat"]),
            helper.make_node("Sub", ["flat", "half"], ["centred"]),
            helper.make_node("MatMul", ["centred", "w"], ["proj"]),
            helper.make_node("LpNormalization", ["proj"], ["descriptors"], axis=1, p=2),
        ],
        "patch_encoder",
        [helper.make_tensor_value_info("patches", f32, ["N", patch, patch, 3])],
        [helper.make_tensor_value_info("descriptors", f32, ["N", dim])],
        [_init("flat_shape", np.array([-1, pix], np.int64)), _init("half", np.float32(0.5)), _init("w", w)],
    )
    files["patch_encoder"] = ("patch_encoder.onnx", g, "patches", "descriptors")

    w1 = (rng.standard_normal((6, 64)) / np.sqrt(6)).astype(np.float32)
    w2 = (rng.standard_normal((64, dim)) / 8.0).astype(np.float32)
    if point_encoder == "mlp":
        nodes = [
            helper.make_node("MatMul", ["points", "w1"], ["h1"]),
            helper.make_node("Relu", ["h1"], ["a1"]),
            helper.make_node("MatMul", ["a1", "w2"], ["h2"]),
            helper.make_node("ReduceMax", ["h2"], ["pooled"], axes=[1], keepdims=0),
            helper.make_node("LpNormalization", ["pooled"], ["descriptors"], axis=1, p=2),
        ]
        weights = [_init("w1", w1), _init("w2", w2)]
    elif point_encoder == "mean":
        nodes = [
            helper.make_node("ReduceMean", ["points"], ["mean"], axes=[1], keepdims=0),
            helper.make_node("MatMul", ["mean", "w"], ["proj"]),
            helper.make_node("LpNormalization", ["proj"], ["descriptors"], axis=1, p=2),
        ]
        weights = [_init("w", (rng.standard_normal((6, dim)) / np.sqrt(6)).astype(np.float32))]
    else:
        raise ValueError(f"point_encoder must be 'mlp' or 'mean', got {point_encoder!r}")
    g = helper.make_graph(
        nodes,
        "point_encoder",
        [helper.make_tensor_value_info("points", f32, ["N", points, 6])],
        [helper.make_tensor_value_info("descriptors", f32, ["N", dim])],
        weights,
    )
    files["point_encoder"] = ("point_encoder.onnx", g, "points", "descriptors")

    for name, out_name, shape, act in (("patch_decoder", "patches", [patch, patch, 3], "Sigmoid"), ("point_decoder", "points", [points, 6], "Tanh")):
        size = int(np.prod(shape))
        wd = (rng.standard_normal((dim, size)) / np.sqrt(dim)).astype(np.float32)
        g = helper.make_graph(
            [
                helper.make_node("MatMul", ["descriptors", "w"], ["h"]),
                helper.make_node(act, ["h"], ["a"]),
                helper.make_node("Reshape", ["a", "out_shape"], [out_name]),
            ],
            name,
            [helper.make_tensor_value_info("descriptors", f32, ["N", dim])],
            [helper.make_tensor_value_info(out_name, f32, ["N", *shape])],
            [_init("w", wd), _init("out_shape", np.array([-1, *shape], np.int64))],
        )
        files[name] = (f"{name}.onnx", g, "descriptors", out_name)

    entries = {}
    for name, (fname, graph, inp, out) in files.items():
        entries[name] = {"path": fname, "sha256": _save(graph, root / fname), "input": inp, "output": out}
    card = {
        "format": "lcd-onnx/1",
        "name": f"standin-d{dim}",
        "descriptor_dim": dim,
        "patch_size": patch,
        "num_points": points,
        "radius": 0.15,
        "trained": False,
        "description": "TEST STAND-IN, not LCD: fixed random projections with the export's I/O, for server tests only.",
        "opset": OPSET,
        "inputs": {
            "patches": {"shape": ["N", patch, patch, 3], "dtype": "float32", "range": [0, 1], "layout": "NHWC RGB"},
            "points": {"shape": ["N", points, 6], "dtype": "float32", "xyz": "centred, divided by radius", "rgb": [0, 1]},
        },
        "files": entries,
        "training": {},
        "metrics": {},
        "versions": {"onnx": onnx.__version__},
    }
    (root / "model.json").write_text(json.dumps(card, indent=2))
    return root

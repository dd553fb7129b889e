"""int8 encoders: onnxruntime static quantization of a bundle's two encoders.

``lcd quantize --model models/lcd-d256 --calibration train.h5 --out models/lcd-d256-int8
[--activations int8|uint8 [per encoder]] [--form qdq|qoperator [per encoder]]``

The two encoders (the graphs the service runs per request) are quantized with
``onnxruntime.quantization.quantize_static``: weights int8 per output channel,
activations int8 or uint8 with min/max ranges calibrated on training patches (never
validation ones), in QDQ form (QuantizeLinear/DequantizeLinear around float ops,
which onnxruntime fuses) or QOperator form (QLinearConv, QLinearMatMul, ...). Only the heavy ops (Conv, Gemm, MatMul) are quantized; the
final L2 normalisation stays float. The decoders are referenced from the source
bundle, not copied (``files.*.path`` may be relative, e.g. ``../lcd-d256/x.onnx``),
so the int8 bundle adds only its encoders to the repository.

The written ``model.json`` is the source's with ``name``, ``quantization`` and the
new files' sha256s; the service loads it like any bundle (``--model``).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from lcd.bundle import GRAPHS, load_bundle, sha256_file

ENCODERS = {"patch_encoder": "images", "point_encoder": "points"}  # graph -> h5 dataset
QUANTIZED_OPS = ["Conv", "Gemm", "MatMul"]
ACTIVATIONS = ("int8", "uint8", "fp32")  # fp32: the encoder stays the source's float graph (referenced, not copied)
FORMS = ("qdq", "qoperator")
CALIBRATIONS = ("minmax", "percentile")
PERCENTILE = 99.999  # calibrate="percentile": the |activation| percentile taken as the range


class QuantizeError(ValueError):
    """Quantization cannot run on these inputs."""


def calibration_batches(h5_paths: Sequence[str | Path], dataset: str, count: int, batch: int = 32, seed: int = 0) -> list[np.ndarray]:
    """``count`` seeded random rows of ``dataset`` ("images" (N, 64, 64, 3) or "points" (N, 1024, 6)) in batches."""
    import h5py

    rows = []
    for path in h5_paths:
        with h5py.File(path, "r") as h5:
            if dataset not in h5:
                raise QuantizeError(f"{path}: no {dataset!r} dataset (expected an official-format pairs file)")
            rows.append(len(h5[dataset]))
    total = sum(rows)
    if total < 1:
        raise QuantizeError("calibration files hold no pairs")
    pick = np.sort(np.random.default_rng(seed).choice(total, size=min(count, total), replace=False))
    out, start = [], 0
    for path, n in zip(h5_paths, rows):
        local = pick[(pick >= start) & (pick < start + n)] - start
        if len(local):
            with h5py.File(path, "r") as h5:
                out.append(np.asarray(h5[dataset][np.sort(local)], dtype=np.float32))
        start += n
    data = np.concatenate(out)
    return [data[s : s + batch] for s in range(0, len(data), batch)]


class _Reader:
    """onnxruntime CalibrationDataReader over in-memory batches."""

    def __init__(self, input_name: str, batches: list[np.ndarray]):
        self.input_name = input_name
        self._it: Iterator[np.ndarray] = iter(batches)

    def get_next(self) -> dict[str, np.ndarray] | None:
        x = next(self._it, None)
        return None if x is None else {self.input_name: x}


def quantize_bundle(
    model: str | Path,
    calibration: Sequence[str | Path],
    out: str | Path,
    count: int = 512,
    seed: int = 0,
    name: str | None = None,
    activations: str | dict[str, str] = "int8",
    form: str | dict[str, str] = "qdq",
    calibrate: str = "minmax",
    first_layer_float: bool = True,
) -> Path:
    """Write an int8-encoder bundle to ``out``; returns ``out``.

    model: fp32 bundle folder; calibration: official-format h5 pair files (training
    split); count: calibration rows per encoder; activations: "int8" or "uint8" (the
    weights are int8 either way), or "fp32" to leave that encoder in float; form: "qdq" (QuantizeLinear/DequantizeLinear pairs
    around float ops) or "qoperator" (QLinearConv, QLinearMatMul, ...). Either may be a
    dict graph -> choice, so each encoder gets its fastest form. calibrate: how activation
    ranges come from the calibration rows: "minmax" (the observed extremes) or
    "percentile" (the 99.999th percentile of |x|, ignoring outliers). first_layer_float:
    leave each encoder's first convolution in float (on lcd-d256 an int8 first layer took
    the TUM descriptors to a mean cosine of 0.82 with fp32's, a float one to 0.9998, at
    the same speed).
    """
    import onnx
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if calibrate not in CALIBRATIONS:
        raise QuantizeError(f"calibrate must be one of {', '.join(CALIBRATIONS)}; got {calibrate!r}")
    src = load_bundle(model)
    if not calibration:
        raise QuantizeError("give at least one calibration h5 file")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    card: dict[str, Any] = json.loads((src.root / "model.json").read_text())
    card["name"] = name or out.name
    card["description"] = card.get("description", "") + " Encoders quantized to int8 (static quantization, onnxruntime)."
    files = card["files"]
    choices = {}
    for key, value, allowed in (("activations", activations, ACTIVATIONS), ("form", form, FORMS)):
        per = value if isinstance(value, dict) else {g: value for g in ENCODERS}
        bad = {g: v for g, v in per.items() if g not in ENCODERS or v not in allowed}
        if bad or set(per) != set(ENCODERS):
            raise QuantizeError(f"{key} must be one of {', '.join(allowed)} for each of {', '.join(ENCODERS)}; got {value!r}")
        choices[key] = per
    kept = {g for g in ENCODERS if choices["activations"][g] == "fp32"}
    if kept == set(ENCODERS):
        raise QuantizeError("activations fp32 for both encoders quantizes nothing")
    with tempfile.TemporaryDirectory() as tmp:
        for graph, dataset in ENCODERS.items():
            if graph in kept:
                continue
            g = src.graphs[graph]
            pre = Path(tmp) / f"{graph}.pre.onnx"
            quant_pre_process(str(g.path), str(pre), skip_symbolic_shape=True)
            target = out / f"{graph}.int8.onnx"
            first = next(n.name for n in onnx.load(str(pre)).graph.node if n.op_type == "Conv") if first_layer_float else None
            quantize_static(
                str(pre),
                str(target),
                _Reader(g.input, calibration_batches(calibration, dataset, count, seed=seed)),
                quant_format=QuantFormat.QDQ if choices["form"][graph] == "qdq" else QuantFormat.QOperator,
                per_channel=True,
                activation_type=QuantType.QInt8 if choices["activations"][graph] == "int8" else QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                calibrate_method=CalibrationMethod.MinMax if calibrate == "minmax" else CalibrationMethod.Percentile,
                op_types_to_quantize=QUANTIZED_OPS,
                extra_options={"CalibPercentile": PERCENTILE} if calibrate == "percentile" else None,
                nodes_to_exclude=None if first is None else [first],
            )
            files[graph] = {**files[graph], "path": target.name, "sha256": sha256_file(target)}
    for graph in GRAPHS:
        if graph in ENCODERS and graph not in kept:
            continue
        # the fp32 decoder (or kept encoder) of the source bundle, by a path relative to the new folder
        rel = os.path.relpath(src.graphs[graph].path, out.resolve())
        files[graph] = {**files[graph], "path": rel}
    if card.get("vocabulary"):  # the source's VLAD vocabulary, referenced like the decoders
        card["vocabulary"] = {**card["vocabulary"], "path": os.path.relpath(src.root.resolve() / card["vocabulary"]["path"], out.resolve())}
    card["quantization"] = {
        "method": "onnxruntime quantize_static, per-channel int8 weights, "
        + ("MinMax-calibrated activations" if calibrate == "minmax" else f"activations calibrated at the {PERCENTILE}th percentile"),
        "encoders": {
            g: {"form": None, "activations": "fp32", "weights": "fp32"} if g in kept
            else {"form": choices["form"][g], "activations": choices["activations"][g], "weights": "int8"}
            for g in ENCODERS
        },
        "ops": QUANTIZED_OPS,
        "first_layer": "fp32" if first_layer_float else "int8",
        "calibration": {"files": [Path(p).name for p in calibration], "rows_per_encoder": count, "seed": seed, "method": calibrate},
        "source": src.name,
        "source_sha256": {k: v.sha256 for k, v in src.graphs.items()},
    }
    (out / "model.json").write_text(json.dumps(card, indent=2) + "\n")
    bundle = load_bundle(out)  # every path and sha256 resolves
    if card.get("vocabulary"):
        bundle.vocabulary  # noqa: B018  (loaded and sha256-checked now, not at the first search)
    return out


def main(args) -> None:
    """CLI entry: ``lcd quantize``."""
    def per_graph(values: list[str]) -> str | dict[str, str]:
        return values[0] if len(values) == 1 else dict(zip(ENCODERS, values))

    out = quantize_bundle(args.model, args.calibration, args.out, count=args.count, seed=args.seed, name=args.name,
                          activations=per_graph(args.activations), form=per_graph(args.form), calibrate=args.calibrate,
                          first_layer_float=not args.int8_first_layer)  # fmt: skip
    print(f"wrote {out}")

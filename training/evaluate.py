"""Shared pieces of the ``lcd eval`` commands: ONNX encoders, JSON, tables and plots.

The evaluations run a model bundle exactly as the service does (its exported ONNX
graphs through onnxruntime, not the torch checkpoint), so a reported figure is the
figure of the shipped files. Plots use matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from lcd.server.bundle import Bundle, load_bundle

DEFAULT_BASELINE = Path(__file__).resolve().parent.parent / "models" / "lcd-d256-untrained"


class EvalError(ValueError):
    """An evaluation cannot run on these inputs (too few pairs or frames, bad options)."""


class OnnxEncoders:
    """The two encoders of a bundle as onnxruntime sessions, run in batches.

    model: a bundle folder (``model.json`` + ONNX graphs) or a loaded Bundle;
    batch: rows per session call; threads: intra-op threads (None: onnxruntime's default).
    """

    def __init__(self, model: str | Path | Bundle, batch: int = 64, threads: int | None = None):
        import onnxruntime as ort

        self.bundle = model if isinstance(model, Bundle) else load_bundle(model)
        if batch < 1:
            raise EvalError(f"batch must be >= 1, got {batch}")
        self.batch = batch
        so = ort.SessionOptions()
        so.log_severity_level = 3
        if threads is not None:
            so.intra_op_num_threads = threads
        self._sessions = {
            name: ort.InferenceSession(str(self.bundle.graphs[name].path), so, providers=["CPUExecutionProvider"])
            for name in ("patch_encoder", "point_encoder")
        }

    @property
    def name(self) -> str:
        return self.bundle.name

    def _run(self, name: str, x: np.ndarray, item_shape: tuple[int, ...]) -> np.ndarray:
        x = np.asarray(x)
        if x.ndim != len(item_shape) + 1 or x.shape[1:] != item_shape:
            raise EvalError(f"{name} input must have shape (N, {', '.join(map(str, item_shape))}), got {x.shape}")
        graph = self.bundle.graphs[name]
        out = np.zeros((len(x), self.bundle.descriptor_dim), np.float32)
        for s in range(0, len(x), self.batch):
            chunk = np.ascontiguousarray(x[s : s + self.batch], dtype=np.float32)
            out[s : s + len(chunk)] = self._sessions[name].run([graph.output], {graph.input: chunk})[0]
        return out

    def patches(self, images: np.ndarray) -> np.ndarray:
        """images: (N, 64, 64, 3) float32 RGB in [0, 1] -> (N, D) float32 descriptors."""
        p = self.bundle.patch_size
        return self._run("patch_encoder", images, (p, p, 3))

    def points(self, points: np.ndarray) -> np.ndarray:
        """points: (N, 1024, 6) float32 normalised patches -> (N, D) float32 descriptors."""
        return self._run("point_encoder", points, (self.bundle.num_points, 6))


def frames_str(frames: slice | None) -> str | None:
    """A frame slice as the 'a:b' text of ``--frames`` (None stays None)."""
    if frames is None:
        return None
    parts = [frames.start, frames.stop] + ([frames.step] if frames.step is not None else [])
    return ":".join("" if x is None else str(x) for x in parts)


def write_json(path: str | Path, data: dict[str, Any]) -> Path:
    """Write ``data`` as indented JSON (numpy scalars and arrays become numbers and lists)."""

    def default(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, Path):
            return str(o)
        raise TypeError(f"cannot write {type(o).__name__} to JSON")

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, default=default) + "\n")
    return path


def format_table(header: Sequence[str], rows: Sequence[Sequence[Any]], digits: int = 3) -> str:
    """A fixed-width text table; floats with ``digits`` decimals, None as '-'."""

    def cell(v):
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return "-"
        if isinstance(v, float):
            return f"{v:.{digits}f}"
        return str(v)

    cells = [[cell(v) for v in row] for row in rows]
    widths = [max(len(h), *(len(r[k]) for r in cells)) if cells else len(h) for k, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.rjust(w) if k else c.ljust(w) for k, (c, w) in enumerate(zip(r, widths))) for r in cells]
    return "\n".join(lines)


def pyplot():
    """matplotlib.pyplot on the Agg backend (works without a display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path, dpi: int = 120) -> Path:
    """Lay out, save (creating the folder) and close a matplotlib figure; returns the path."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path


def subsample_curve(x: np.ndarray, y: np.ndarray, points: int = 200) -> tuple[list[float], list[float]]:
    """At most ``points`` evenly spaced samples of a curve (always keeping both ends), for JSON."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) <= points:
        return x.tolist(), y.tolist()
    idx = np.unique(np.linspace(0, len(x) - 1, points).round().astype(int))
    return x[idx].tolist(), y[idx].tolist()


def voxel_downsample(cloud: np.ndarray, voxel: float) -> np.ndarray:
    """Mean xyz and rgb of the points in each occupied voxel: cloud (M, 6) -> (K, 6) float32.

    :func:`lcd.registration.voxel_downsample` (Open3D's definition) on coloured clouds.
    """
    from lcd.registration import voxel_downsample as voxel_mean

    cloud = np.asarray(cloud)
    if cloud.ndim != 2 or cloud.shape[1] != 6:
        raise EvalError(f"cloud must have shape (M, 6), got {cloud.shape}")
    if not voxel > 0:
        raise EvalError(f"voxel size must be > 0, got {voxel}")
    return voxel_mean(cloud, voxel).astype(np.float32)


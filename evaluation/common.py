"""Shared pieces of the ``lcd eval`` commands: the bundle's encoders, JSON, tables and plots.

Every report is a JSON file; its plots go next to it as PNGs (:func:`write_plots`; the newer ones named
:func:`plot_path`, ``<stem>-<plot>.png``), drawn only where matplotlib is importable (it is in the ``train`` and
``viewer`` extras): without it the JSON is written all the same and stderr says which plots were left out.

The evaluations run a model bundle exactly as the service does (its exported ONNX
graphs through onnxruntime, not the torch checkpoint), so a reported figure is the
figure of the shipped files. Plots use matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from lcd.scans import frames_str  # noqa: F401  (re-exported for the evaluations)


DEFAULT_BASELINE = Path(__file__).resolve().parent.parent / "models" / "lcd-d256-untrained"


class EvalError(ValueError):
    """An evaluation cannot run on these inputs (too few pairs or frames, bad options)."""


def load_encoders(model, batch: int = 64, threads: int | None = None):
    """A bundle's two encoders (a :class:`lcd.runtime.Model`, the service's wrapper), run in chunks of ``batch`` rows.

    model: a bundle folder or a loaded :class:`~lcd.bundle.Bundle`; threads: intra-op threads (None: onnxruntime's).
    """
    from lcd.bundle import BundleError
    from lcd.runtime import Model

    if batch < 1:
        raise EvalError(f"batch must be >= 1, got {batch}")
    try:
        return Model(model, graphs=("patch_encoder", "point_encoder"), threads=threads, chunk_sizes={"patch_encoder": batch, "point_encoder": batch})
    except BundleError:
        raise
    except ValueError as exc:
        raise EvalError(str(exc)) from None


def settings(defaults: dict[str, Any], conf: dict | None) -> dict[str, Any]:
    """``defaults`` with the overrides of ``conf``; EvalError naming any key the defaults do not have."""
    merged = {**defaults, **(conf or {})}
    unknown = set(merged) - set(defaults)
    if unknown:
        raise EvalError(f"unknown settings {sorted(unknown)}; known: {sorted(defaults)}")
    return merged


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


def plot_path(json_path: str | Path, plot: str) -> Path:
    """Where a report's plot goes: next to its JSON, the same stem + ``-<plot>.png`` (``tracking.json`` -> ``tracking-errors.png``)."""
    json_path = Path(json_path)
    return json_path.with_name(f"{json_path.stem}-{plot}.png")


def write_plots(plots: dict[Path, Callable[[Path], Any]]) -> list[Path]:
    """Draw each plot (its PNG path -> ``draw(path)``) when matplotlib is importable; without it a one-line note on
    stderr and none (the JSON reports never need it). Returns the paths written."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        names = ", ".join(Path(p).name for p in plots)
        print(f"lcd eval: no plots ({names}): matplotlib is not installed (pip install 'lcd-service[viewer]')", file=sys.stderr)
        return []
    return [Path(draw(Path(path))) for path, draw in plots.items()]


def plot_error_cdf(rows: dict[str, list[dict]], path: str | Path, threshold: Sequence[float], title: str, unit: str = "queries") -> Path:
    """PNG: cumulative distribution of translation and rotation errors (log axes), one line per method.

    rows: method -> one dict per query with ``translation_m`` and ``rotation_deg`` (None or absent: no pose, which
    never enters the curve, so a curve ends below 1 at the fraction posed); threshold: (m, deg) drawn as dotted lines.
    """
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    limits = {"translation_m": (1e-3, 10.0), "rotation_deg": (0.1, 180.0)}
    for k, (name, items) in enumerate(rows.items()):
        n = max(len(items), 1)
        for ax, key in zip(axes, ("translation_m", "rotation_deg")):
            lo, hi = limits[key]
            err = np.clip(np.sort([r[key] for r in items if r.get(key) is not None]), lo, hi)
            ax.step(np.concatenate([[lo], err, [hi]]), np.concatenate([[0.0], np.arange(1, len(err) + 1), [len(err)]]) / n,
                    where="post", color=f"C{k % 10}", label=f"{name} ({len(err)}/{len(items)} posed)")  # fmt: skip
    m, d = threshold
    for ax, key, th, label in ((axes[0], "translation_m", m, "translation error (m)"), (axes[1], "rotation_deg", d, "rotation error (deg)")):
        ax.axvline(th, color="0.5", ls=":", lw=1)
        ax.set(xscale="log", xlabel=label, ylabel=f"fraction of {unit}", xlim=limits[key], ylim=(0, 1.02))
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=8, loc="upper left")
    axes[0].set_title(title)
    return save_figure(fig, path)


def plot_recall_at_k(curves: dict[str, Sequence[float]], path: str | Path, title: str, xlabel: str = "k (top-k candidates)") -> Path:
    """PNG: recall@k against k = 1..K, one line per curve (curves: name -> [recall@1, recall@2, ...]; one named
    "chance" is drawn dashed grey)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    K = 1
    for k, (name, curve) in enumerate(curves.items()):
        ks = np.arange(1, len(curve) + 1)
        K = max(K, len(curve))
        style = {"color": "0.5", "linestyle": "--"} if name == "chance" else {"color": f"C{k % 10}", "marker": "o", "markersize": 3}
        ax.plot(ks, curve, label=name, **style)
    ax.set(xlabel=xlabel, ylabel="recall@k", ylim=(0, 1.02), xlim=(0.8, K + 0.2), title=title)
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8 if len(curves) <= 6 else 6, loc="lower right")
    return save_figure(fig, path)


def subsample_curve(x: np.ndarray, y: np.ndarray, points: int = 200) -> tuple[list[float], list[float]]:
    """At most ``points`` evenly spaced samples of a curve (always keeping both ends), for JSON."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) <= points:
        return x.tolist(), y.tolist()
    idx = np.unique(np.linspace(0, len(x) - 1, points).round().astype(int))
    return x[idx].tolist(), y[idx].tolist()


def voxel_downsample(cloud: np.ndarray, voxel: float) -> np.ndarray:
    """Mean xyz and rgb of the points in each occupied voxel: cloud (M, 6) -> (K, 6) float32.

    :func:`lcd.patches.voxel_mean` (Open3D's definition) on coloured clouds.
    """
    from lcd.patches import voxel_mean

    cloud = np.asarray(cloud)
    if cloud.ndim != 2 or cloud.shape[1] != 6:
        raise EvalError(f"cloud must have shape (M, 6), got {cloud.shape}")
    if not voxel > 0:
        raise EvalError(f"voxel size must be > 0, got {voxel}")
    return voxel_mean(cloud, voxel).astype(np.float32)


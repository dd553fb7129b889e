"""Pictures of results from a running server: the map of the top view through the SDK, and the PNGs that
``lcd localize --plot`` and ``lcd track --plot`` write. The drawing itself is :mod:`lcd.plots` (numpy and matplotlib).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from lcd.plots import (  # noqa: F401  (re-exported: the SDK's pictures)
    INSTALL,
    _image_rgb,
    localization_figure,
    pose_error,
    require,
    save_png,
    trajectory_figure,
    view_basis,
)


# --------------------------------------------------------------------------- the map, through the SDK
def map_layers(client, ids: Sequence[str] | None = None, records: list[dict] | None = None, max_points: int = 30000) -> dict:
    """The map of a top view from a running server: ``{"cloud": (N, 6) or None, "cameras": (K, 6) or None, "bounds": [...]}``.

    ids: the submaps to draw (default: every stored one); records: ``client.list_submaps()`` when already fetched.
    Clouds come from ``client.submap_cloud(id, max_points)`` where the SDK has it (``max_points`` shared between the
    submaps); a client without it, or a server that refuses it, leaves the keyframe centres (``cameras``) and the
    boxes (``bounds``) of the records, which every submap record carries.
    """
    records = client.list_submaps() if records is None else records
    chosen = [r for r in records if ids is None or r.get("id") in set(ids)]
    cameras = [c for r in chosen for c in (r.get("cameras") or ())]
    bounds = [r["bounds"] for r in chosen if r.get("bounds") is not None]
    clouds = []
    if hasattr(client, "submap_cloud") and chosen:
        from .errors import LCDError

        each = max(1, max_points // len(chosen))
        for r in chosen:
            try:
                c = np.asarray(client.submap_cloud(r["id"], max_points=each), np.float32)
            except LCDError as err:  # an older server, or a submap without a stored cloud: its box and cameras still show
                print(f"lcd: the map of the plot has no cloud for {r['id']} ({err}); drawing its box and keyframes", file=sys.stderr)
                continue
            if c.ndim == 2 and c.shape[1] >= 3 and len(c):
                clouds.append(c)
    return {"cloud": np.concatenate(clouds) if clouds else None, "cameras": np.asarray(cameras, np.float64).reshape(-1, 6) if cameras else None,
            "bounds": bounds}  # fmt: skip


def read_image(path: str | Path) -> np.ndarray:
    """An image file (PNG / JPEG, through matplotlib and Pillow) or an (H, W, 3) .npy as (H, W, 3) uint8 RGB."""
    path = Path(path)
    if path.suffix == ".npy":
        return _image_rgb(np.load(path))
    require()
    from matplotlib.image import imread

    return _image_rgb(imread(path))


# --------------------------------------------------------------------------- what the CLI writes
def write_localization_png(path: str | Path, image: Any, loc, *, client=None, intrinsics: Any = None, gt_pose: np.ndarray | None = None,
                           cloud: np.ndarray | None = None, max_points: int = 30000) -> Path:  # fmt: skip
    """``lcd localize --plot``: :func:`localization_figure` of a :class:`~lcd.client.Localization` as a PNG.

    image: the photo (a file or an (H, W, 3) array); the map: ``cloud`` (N, 6) when the photo was localized in a given
    cloud, else the submap of the pose and the other candidates tried, fetched from ``client`` (:func:`map_layers`).
    """
    img = read_image(image) if isinstance(image, (str, Path)) else _image_rgb(image)
    if cloud is not None:
        layers = {"cloud": np.asarray(cloud), "cameras": None, "bounds": None}
    elif client is not None:
        ids = list(dict.fromkeys([i for i in (loc.submap_id, *(c.get("submap_id") for c in loc.candidates)) if i]))
        layers = map_layers(client, ids or None, max_points=max_points)
    else:
        layers = {}
    what = f"{loc.method or 'no method'} in {loc.submap_id}" if loc.submap_id else (loc.method or "")
    title = f"{'localized' if loc.success else 'not localized: ' + loc.reason}{', ' + what if what else ''}"
    fig = localization_figure(img, loc.uv, loc.xyz, loc.inliers, loc.pose, gt_pose=gt_pose, intrinsics=intrinsics, title=title, max_points=max_points,
                              **layers)  # fmt: skip
    return save_png(fig, path)


def write_track_png(path: str | Path, rows: Sequence[dict], *, client=None, submaps: Sequence[str] | None = None, gt_poses: np.ndarray | None = None,
                    title: str | None = None, max_points: int = 30000) -> Path:  # fmt: skip
    """``lcd track --plot``: :func:`trajectory_figure` of the rows ``lcd track --out`` writes ({frame, state, pose}) as a PNG.

    submaps: the ids the stream's poses were in (the map drawn, fetched from ``client``; default every stored one);
    gt_poses: (F, 4, 4) true poses of the rows' frames, NaN where unknown.
    """
    ids = list(submaps) if submaps else None
    layers = map_layers(client, ids, max_points=max_points) if client is not None else {}
    poses = [None if r.get("pose") is None else np.asarray(r["pose"], np.float64) for r in rows]
    fig = trajectory_figure(poses, [r["state"] for r in rows], [r["frame"] for r in rows], gt_poses=gt_poses, title=title, max_points=max_points,
                            **layers)  # fmt: skip
    return save_png(fig, path)

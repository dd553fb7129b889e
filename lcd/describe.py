"""Descriptor pipelines: an image or a cloud -> patches -> ``encode`` -> one descriptor per keypoint.

Each function takes numpy arrays, the model's :class:`~lcd.bundle.ModelSpec` and an
``encode(graph, rows) -> (N, D)`` callable (a :class:`lcd.runtime.Model`, or the
service's bridge into its micro-batchers). An ``encode`` that also has
``submit(graph, rows) -> concurrent.futures.Future`` is used without blocking, so that
large requests are pipelined: chunk k + 1 is cut while chunk k is encoded, and the first
chunk starts encoding as soon as it is cut. Nothing here knows about asyncio, settings
or HTTP; the service and the evaluations call the same functions.

Reply shape, the same for both domains: one row per keypoint, in keypoint order, with a
``valid`` mask (False where no patch could be cut: the footprint leaves the image, no
depth, fewer than ``min_points`` points in the cube); invalid rows are zeros.
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import Future
from typing import Any, Callable, Sequence

import numpy as np

from lcd import checks
from lcd.bundle import ModelSpec
from lcd.geometry import Intrinsics
from lcd.patches import MIN_POINTS, CloudPatcher, grid_keypoints, image_patches, voxel_keypoints

Encode = Callable[[str, np.ndarray], np.ndarray]

CHUNK = 1024  # keypoints cut and submitted at a time (a chunk of 3D patches is 24 MiB)
WINDOW = 2  # chunks submitted and not yet collected (bounds memory while pipelining)


def submitter(encode: Encode) -> Callable[[str, np.ndarray], Future]:
    """``encode.submit`` when it has one, else a wrapper that runs ``encode`` and returns a done future."""
    submit = getattr(encode, "submit", None)
    if submit is not None:
        return submit

    def run(graph: str, rows: np.ndarray) -> Future:
        f: Future = Future()
        f.set_result(encode(graph, rows))
        return f

    return run


def _pipelined(submit, graph: str, chunks, dim: int, count: int) -> np.ndarray:
    """Encode the valid rows of each ``(start, patches, valid)`` chunk, at most WINDOW in flight; (count, dim) out."""
    out = np.zeros((count, dim), np.float32)
    pending: deque[tuple[int, np.ndarray, Future]] = deque()

    def collect() -> None:
        start, valid, fut = pending.popleft()
        out[start + np.flatnonzero(valid)] = fut.result()

    try:
        for start, patches, valid in chunks:
            if valid.any():
                pending.append((start, valid, submit(graph, patches[valid])))
            while len(pending) > WINDOW:
                collect()
        while pending:
            collect()
    finally:
        for _, _, fut in pending:  # a failed chunk: the others need not run
            fut.cancel()
    return out


def describe_image(
    encode: Encode,
    spec: ModelSpec,
    image: np.ndarray,
    keypoints: np.ndarray,
    depth: np.ndarray | None = None,
    intrinsics: Intrinsics | None = None,
    patch_size: int | None = None,
    chunk: int = CHUNK,
) -> tuple[np.ndarray, np.ndarray]:
    """Descriptors of patches around image keypoints.

    image: (H, W, 3) uint8 RGB; keypoints: (K, 2) pixel (x, y); the footprint is either the
    cube of ``spec.radius`` at each keypoint's depth (``depth`` (H, W) metres, 0 = none,
    with ``intrinsics``) or a ``patch_size`` pixel square.
    Returns descriptors (K, D) float32 (zeros where invalid) and valid (K,) bool.
    """
    image = checks.image(image)
    keypoints = checks.array(keypoints, "keypoints", ("K", 2))
    checks.exactly_one(depth=depth, patch_size=patch_size)
    h, w = image.shape[:2]
    kp_depth = None
    if depth is not None:
        if intrinsics is None:
            raise checks.InvalidInput("depth needs intrinsics (fx, fy, cx, cy)")
        depth = checks.array(depth, "depth", (h, w))
        # nearest pixel's depth; keypoints off the image get NaN (-> invalid)
        u = np.floor(keypoints[:, 0] + 0.5).astype(np.int64)
        v = np.floor(keypoints[:, 1] + 0.5).astype(np.int64)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        kp_depth = np.full(len(keypoints), np.nan)
        kp_depth[inside] = depth[v[inside], u[inside]]
    else:
        patch_size = checks.integer(patch_size, "patch_size", 1)
    valid = np.zeros(len(keypoints), bool)

    def chunks():
        for s in range(0, len(keypoints), chunk):
            d = None if kp_depth is None else kp_depth[s : s + chunk]
            patches, ok = image_patches(image, keypoints[s : s + chunk], d, intrinsics, patch_size, radius=spec.radius, out_size=spec.patch_size)
            valid[s : s + len(ok)] = ok
            yield s, patches, ok

    out = _pipelined(submitter(encode), "patch_encoder", chunks(), spec.descriptor_dim, len(keypoints))
    return out, valid


def describe_cloud(
    encode: Encode,
    spec: ModelSpec,
    cloud: np.ndarray,
    keypoints: np.ndarray | None = None,
    voxel_size: float | None = None,
    axes: np.ndarray | None = None,
    seed: int = 0,
    min_points: int = MIN_POINTS,
    max_keypoints: int | None = None,
    patcher: CloudPatcher | None = None,
    chunk: int = CHUNK,
    max_patch_points: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Descriptors of cube patches of a coloured cloud.

    cloud: (M, 6) xyz metres + rgb in [0, 1]; keypoints: (K, 3) patch centres, or None
    with ``voxel_size`` (one keypoint per occupied voxel: the centroid of its points);
    max_keypoints: voxel keypoints beyond this are subsampled (seeded, kept in voxel
    order); axes: the (3, 3) rotation whose columns are the patch axes in the cloud's
    frame (None: the cloud's own axes; see :mod:`lcd.patches`); seed: the resampling of
    each cube's points.
    Returns descriptors (K, D) float32 (zeros where invalid), keypoints (K, 3) float32
    and valid (K,) bool (False where the cube holds fewer than ``min_points`` points).
    max_patch_points: cubes holding more points are subsampled to this many first (bounds the work).
    """
    cloud = checks.cloud(cloud)
    checks.exactly_one(keypoints=keypoints, voxel_size=voxel_size)
    if keypoints is not None:
        keypoints = checks.array(keypoints, "keypoints", ("K", 3)).astype(np.float64)
    else:
        keypoints = voxel_grid(cloud, checks.positive(voxel_size, "voxel_size"), max_keypoints, seed)
    patcher = patcher or CloudPatcher(cloud)
    rng = np.random.default_rng(seed)
    valid = np.zeros(len(keypoints), bool)

    def chunks():
        for s in range(0, len(keypoints), chunk):
            patches, ok = patcher.patches(
                keypoints[s : s + chunk], rng, radius=spec.radius, num_points=spec.num_points, min_points=min_points, axes=axes, max_points=max_patch_points
            )
            valid[s : s + len(ok)] = ok
            yield s, patches, ok

    out = _pipelined(submitter(encode), "point_encoder", chunks(), spec.descriptor_dim, len(keypoints))
    return out, keypoints.astype(np.float32), valid


def voxel_grid(cloud: np.ndarray, voxel_size: float, max_keypoints: int | None = None, seed: int = 0) -> np.ndarray:
    """Voxel keypoints of a cloud (:func:`lcd.patches.voxel_keypoints`), at most ``max_keypoints`` (a seeded subset in voxel order)."""
    keypoints = voxel_keypoints(cloud, voxel_size)
    if max_keypoints is not None and len(keypoints) > max_keypoints:
        pick = np.sort(np.random.default_rng(seed).choice(len(keypoints), max_keypoints, replace=False))
        keypoints = keypoints[pick]
    return keypoints


def describe_map(
    encode: Encode, spec: ModelSpec, cloud: np.ndarray, voxel_size: float, max_keypoints: int | None = None, axes: np.ndarray | None = None, seed: int = 0,
    max_patch_points: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The 3D side of a map (a submap, a localization map): descriptors (P, D) and xyz (P, 3) float32 of the
    valid patches on a voxel grid of ``cloud`` (see :func:`describe_cloud`)."""
    desc, kp, valid = describe_cloud(
        encode, spec, cloud, voxel_size=voxel_size, max_keypoints=max_keypoints, axes=axes, seed=seed, max_patch_points=max_patch_points
    )
    return desc[valid], kp[valid]


def grid_scales(grid_step: int, patch_size: int | Sequence[int]) -> list[tuple[int, int]]:
    """(side, step) of each grid of a search image: one side on ``grid_step``, or several sides, each on a grid of
    ``max(grid_step, side // 4)`` px (a large patch needs fewer positions: 96 px on 32, 192 px on 48)."""
    if isinstance(patch_size, (int, np.integer)):
        return [(checks.integer(patch_size, "patch_size", 1), checks.integer(grid_step, "grid_step", 1))]
    sizes = [checks.integer(p, "patch_size", 1) for p in patch_size]
    if not sizes:
        raise checks.InvalidInput("patch_size: give at least one side")
    grid_step = checks.integer(grid_step, "grid_step", 1)
    return [(p, max(grid_step, p // 4)) for p in sizes]


def describe_grid(encode: Encode, spec: ModelSpec, image: np.ndarray, grid_step: int, patch_size: int | Sequence[int]) -> np.ndarray:
    """Descriptors (L, D) of the valid patches on regular grids of an image (the 2D side of place recognition):
    ``patch_size`` px patches every ``grid_step`` px, or, for several sides, every side on its own grid
    (:func:`grid_scales`), all in one set. A side larger than the image is left out."""
    image = checks.image(image)
    h, w = image.shape[:2]
    grids = grid_scales(grid_step, patch_size)
    out = []
    for side, step in grids:
        uv = grid_keypoints(h, w, step, margin_px=side // 2)
        if len(uv):
            desc, valid = describe_image(encode, spec, image, uv, patch_size=side)
            out.append(desc[valid])
    if not out:
        raise checks.InvalidInput(f"image of {w}x{h} pixels is too small for {min(s for s, _ in grids)} px patches")
    return np.concatenate(out)


def grid_size(height: int, width: int, grid_step: int, patch_size: int | Sequence[int]) -> int:
    """How many keypoints :func:`describe_grid` cuts from an image of this size (to cap a request before any work)."""
    return sum(len(range(s // 2, width - s // 2, step)) * len(range(s // 2, height - s // 2, step)) for s, step in grid_scales(grid_step, patch_size))


def check_axes(axes: Any, name: str = "axes") -> np.ndarray | None:
    """Patch axes given as a (3, 3) rotation or a (4, 4) rigid pose (its rotation) -> (3, 3) float64, or None."""
    if axes is None:
        return None
    a = checks.array(axes, name, dtype="float64", allow_lists=True)
    if a.shape == (4, 4):
        return checks.pose(a, name)[:3, :3].copy()
    if a.shape == (3, 3):
        return checks.rotation(a, name)
    raise checks.InvalidInput(f"{name} must be a (3, 3) rotation or a (4, 4) camera-to-cloud pose, got {checks.shape_str(a.shape)}")

"""Sparse-to-dense depth: LCD's 2D patch -> 3D patch reconstruction, and interpolation baselines.

LCD pipeline (the paper's depth experiment): an RGB image with a few depth samples ->
:func:`plan_depth_patches` (a regular grid of patch centres, each moved onto its
nearest sample so that its depth is measured, the training footprint of the 0.15 m
cube at that depth, 64x64 crops) -> the model's patch encoder and point decoder
(outside this module: the service or the evaluation runs the ONNX graphs) ->
:func:`assemble_depth` (each decoded 1024-point patch placed at its centre's camera
point, turned from map into camera axes, projected with a z-buffer) -> (H, W) depth
in metres.

Why snap: a decoded patch is placed at its centre's depth, so an error there shifts the
whole patch, and a patch placed too near wins the z-buffer over correct ones. With
ground-truth patches on a synthetic frame (320x240, 500 samples, 30x30 grid), centres
left on the grid with the median of their 4 nearest samples gave REL 0.041 (delta1
0.93); snapped centres reproduce the depth exactly where the patches land.

Baselines on the same samples: :func:`interpolate_depth` (nearest / linear). Scoring:
:func:`depth_metrics` (REL, RMSE, delta < 1.25^k); :func:`sample_sparse` draws samples
from a ground-truth depth map. Numpy, scipy and OpenCV only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.interpolate import griddata
from scipy.spatial import QhullError, cKDTree

from lcd import PATCH_SIZE, RADIUS, checks
from lcd.geometry import Intrinsics, backproject_pixels
from lcd.patches import image_boxes, image_patches

confs = {
    # grid x grid centres snapped to their nearest sample (or, without snap, the median of the k nearest samples);
    # holes within fill_px of a pixel with depth are filled
    "default": {"grid": 50, "k": 4, "snap": True, "fill_px": 3, "samples": 2048},
}


@dataclass
class DepthPlan:
    """Patch centres of one image for depth completion.

    centers: (G, 2) float32 pixels (u, v); z: (G,) float32 metres (the centre depth
    estimated from the sparse samples); patch_px: (G,) float32 side of the patch box in
    pixels; valid: (G,) bool (the footprint fits the image); patches: (G, 64, 64, 3)
    float32 RGB in [0, 1], zeros where invalid.
    """

    centers: np.ndarray
    z: np.ndarray
    patch_px: np.ndarray
    valid: np.ndarray
    patches: np.ndarray

    def __len__(self) -> int:
        return len(self.centers)


def check_samples(sparse_uv: np.ndarray, sparse_z: np.ndarray, size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The sparse samples (S, 2) pixels and (S,) metres > 0 as float64 (S >= 1); with ``size`` (width, height),
    every sample's nearest pixel must lie inside the image. Raises :class:`lcd.errors.InvalidInput` saying which."""
    uv = checks.array(np.asarray(sparse_uv), "sparse_uv", ("S", 2), dtype="float64")
    z = checks.array(np.asarray(sparse_z), "sparse_z", (len(uv),), dtype="float64")
    if z.min() <= 0:
        raise checks.InvalidInput(f"sparse_z must be depths in metres > 0, got a minimum of {z.min():.4g}")
    if size is not None:
        w, h = size
        outside = (uv[:, 0] < -0.5) | (uv[:, 0] >= w - 0.5) | (uv[:, 1] < -0.5) | (uv[:, 1] >= h - 0.5)
        if outside.any():
            i = int(np.flatnonzero(outside)[0])
            raise checks.InvalidInput(f"sparse_uv must lie inside the {w}x{h} image; {int(outside.sum())} do not, e.g. #{i} at {uv[i].tolist()}")
    return uv, z


def grid_centers(height: int, width: int, grid: int) -> np.ndarray:
    """(grid * grid, 2) float32 pixel centres (u, v) of a regular grid x grid partition of the image, row-major."""
    if grid < 1:
        raise ValueError(f"grid must be >= 1, got {grid}")
    # cell i spans [i W / grid, (i + 1) W / grid) in continuous coordinates, where pixel u covers [u - 0.5, u + 0.5)
    us = (np.arange(grid) + 0.5) * width / grid - 0.5
    vs = (np.arange(grid) + 0.5) * height / grid - 0.5
    vv, uu = np.meshgrid(vs, us, indexing="ij")
    return np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float32)


def plan_depth_patches(
    image: np.ndarray,
    sparse_uv: np.ndarray,
    sparse_z: np.ndarray,
    intrinsics: Intrinsics,
    grid: int = 50,
    radius: float = RADIUS,
    k: int = 4,
    out_size: int = PATCH_SIZE,
    snap: bool = True,
) -> DepthPlan:
    """2D patches on a grid x grid regular grid, with footprints from the sparse depth.

    image: (H, W, 3) uint8 RGB; sparse_uv: (S, 2) pixels; sparse_z: (S,) metres > 0;
    intrinsics: the camera of image; radius: half side of the cube whose projection at
    the centre's depth is the footprint, as in training (:func:`lcd.patches.image_boxes`).
    Centre depth: with snap (default) each grid centre moves to its nearest sample, so
    the patch is centred on a measured surface point (a decoded patch is placed at its
    centre's depth, and any error there shifts the whole patch); a centre that snaps to
    a sample already taken by an earlier centre is invalid. Without snap the centre
    stays on the grid and takes the median depth of its k nearest samples in pixel space.
    A footprint leaving the image, or a depth within radius of the camera, makes the
    centre invalid.
    Returns a :class:`DepthPlan` of G = grid * grid centres (row-major grid order).
    """
    image = checks.image(np.asarray(image))
    if image.shape[:2] != (intrinsics.height, intrinsics.width):
        raise ValueError(f"image is {image.shape[1]}x{image.shape[0]} but the intrinsics say {intrinsics.width}x{intrinsics.height}")
    uv, z = check_samples(sparse_uv, sparse_z)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    h, w = image.shape[:2]
    centers = grid_centers(h, w, grid)
    tree = cKDTree(uv)
    unique = np.ones(len(centers), bool)
    if snap:
        _, idx = tree.query(centers.astype(np.float64))
        centers, zc = uv[idx].astype(np.float32), z[idx]
        _, first = np.unique(idx, return_index=True)
        unique[:] = False
        unique[first] = True
    else:
        kk = min(k, len(z))
        _, idx = tree.query(centers.astype(np.float64), k=kk)
        zc = np.median(z[idx.reshape(len(centers), kk)], axis=1)
    boxes, _ = image_boxes(centers, (h, w), zc, intrinsics, radius=radius)
    patches, valid = image_patches(image, centers, zc, intrinsics, radius=radius, out_size=out_size)
    patches[valid & ~unique] = 0.0
    valid &= unique
    # the box is square up to rounding; report its mean side (0 where the depth is within radius of the camera)
    side = np.where(zc > radius, (boxes[:, 2] - boxes[:, 0] + boxes[:, 3] - boxes[:, 1]) / 2.0 + 1.0, 0.0)
    return DepthPlan(centers, zc.astype(np.float32), side.astype(np.float32), valid, patches)


def assemble_depth(
    plan: DepthPlan,
    clouds: np.ndarray,
    intrinsics: Intrinsics,
    height: int,
    width: int,
    radius: float = RADIUS,
    R_cw: np.ndarray | None = None,
    fill_px: float = 3.0,
    sparse_uv: np.ndarray | None = None,
    sparse_z: np.ndarray | None = None,
) -> np.ndarray:
    """Dense depth from decoded 3D patches.

    plan: the :class:`DepthPlan` the patches came from; clouds: (G, P, C >= 3) decoded
    patches (xyz divided by radius, centred on the keypoint's surface point, in the
    model's map axes; rows of invalid centres are ignored); R_cw: (3, 3) rotation
    camera-from-world turning map axes into camera axes (identity when None: the patches
    are taken to be in camera axes).
    Each valid patch goes to the camera frame at backproject(centre, z) + radius * R_cw @ xyz
    and is projected; per pixel the nearest point wins (z-buffer). Holes: pixels without
    a point but within fill_px of one take the depth of the nearest pixel that has one
    (0 turns filling off); farther pixels stay 0 (unknown). With sparse_uv (S, 2) and
    sparse_z (S,), the pixels at the samples are then overwritten with the given depths.
    Returns (height, width) float32 metres, 0 where unknown.
    """
    G = len(plan.centers)
    clouds = np.asarray(clouds)
    if clouds.ndim != 3 or clouds.shape[0] != G or clouds.shape[2] < 3:
        raise ValueError(f"clouds must have shape ({G}, P, C >= 3) to match the plan, got {clouds.shape}")
    if (height, width) != (intrinsics.height, intrinsics.width):
        raise ValueError(f"height x width {height}x{width} differ from the intrinsics' {intrinsics.height}x{intrinsics.width}")
    R = np.eye(3) if R_cw is None else np.asarray(R_cw, np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R_cw must be a (3, 3) rotation, got shape {R.shape}")
    # tracked poses are orthonormal only to ~1e-4 (7-Scenes: up to 3e-4); reject what is no rotation at all
    off = float(np.abs(R @ R.T - np.eye(3)).max()) if np.isfinite(R).all() else np.inf
    if off > 1e-2 or np.linalg.det(R) < 0:
        raise ValueError(f"R_cw must be a rotation (R R^T = I, det +1), got max |R R^T - I| = {off:.3g} and det {np.linalg.det(R):.3g}")
    if fill_px < 0:
        raise ValueError(f"fill_px must be >= 0, got {fill_px}")
    depth = np.zeros((height, width), np.float32)
    g = np.flatnonzero(plan.valid)
    if len(g):
        xyz = np.asarray(clouds[g, :, :3], np.float64)
        if not np.isfinite(xyz).all():
            raise ValueError("clouds contain NaN or Inf")
        centres = backproject_pixels(plan.centers[g], plan.z[g], intrinsics)
        cam = (centres[:, None, :] + radius * (xyz @ R.T)).reshape(-1, 3)
        front = cam[:, 2] > 1e-6
        cam = cam[front]
        u = np.floor(intrinsics.fx * cam[:, 0] / cam[:, 2] + intrinsics.cx + 0.5)
        v = np.floor(intrinsics.fy * cam[:, 1] / cam[:, 2] + intrinsics.cy + 0.5)
        inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
        pix = (v[inside] * width + u[inside]).astype(np.int64)
        zs = cam[inside, 2]
        # z-buffer: sort by (pixel, depth) and keep each pixel's first (nearest) point
        order = np.lexsort((zs, pix))
        pix, zs = pix[order], zs[order]
        first = np.ones(len(pix), bool)
        first[1:] = pix[1:] != pix[:-1]
        depth.reshape(-1)[pix[first]] = zs[first]
    if fill_px > 0 and depth.any():
        dist, (iv, iu) = ndimage.distance_transform_edt(depth == 0, return_indices=True)
        hole = (depth == 0) & (dist <= fill_px)
        depth[hole] = depth[iv[hole], iu[hole]]
    if sparse_uv is not None or sparse_z is not None:
        if sparse_uv is None or sparse_z is None:
            raise ValueError("give both sparse_uv and sparse_z, or neither")
        suv, sz = check_samples(sparse_uv, sparse_z)
        r = np.floor(suv + 0.5).astype(np.int64)
        ok = (r[:, 0] >= 0) & (r[:, 0] < width) & (r[:, 1] >= 0) & (r[:, 1] < height)
        depth[r[ok, 1], r[ok, 0]] = sz[ok]
    return depth


def complete_depth(
    encode,
    spec,
    image: np.ndarray,
    sparse_uv: np.ndarray,
    sparse_z: np.ndarray,
    intrinsics: Intrinsics,
    grid: int = 50,
    R_cw: np.ndarray | None = None,
    keep_samples: bool = True,
) -> np.ndarray:
    """Dense depth of an image from sparse depth samples: the pipeline of ``POST /depth/complete``.

    :func:`plan_depth_patches` -> ``encode("patch_encoder")`` -> ``encode("point_decoder")`` ->
    :func:`assemble_depth`. ``R_cw`` turns the model's patch axes into the camera's: None
    when the model cuts its patches in camera axes (``spec.point_axes == "camera"``);
    the camera-from-world rotation for a world-axes model. With keep_samples the
    samples' own pixels keep their measured depth.
    Returns (H, W) float32 metres, 0 where unknown.
    """
    plan = plan_depth_patches(image, sparse_uv, sparse_z, intrinsics, grid=grid, radius=spec.radius, out_size=spec.patch_size)
    valid = np.asarray(plan.valid, bool)
    clouds = np.zeros((len(valid), spec.num_points, 6), np.float32)
    if valid.any():
        descriptors = encode("patch_encoder", np.asarray(plan.patches, np.float32)[valid])
        clouds[valid] = encode("point_decoder", descriptors)
    h, w = image.shape[:2]
    samples = dict(sparse_uv=sparse_uv, sparse_z=sparse_z) if keep_samples else {}
    return np.asarray(assemble_depth(plan, clouds, intrinsics, h, w, radius=spec.radius, R_cw=R_cw, **samples), np.float32)


def interpolate_depth(sparse_uv: np.ndarray, sparse_z: np.ndarray, height: int, width: int, method: str = "linear") -> np.ndarray:
    """Dense depth by interpolating sparse samples over the pixel grid (scipy griddata).

    sparse_uv: (S, 2) pixels (u, v); sparse_z: (S,) metres > 0; method: "nearest" or
    "linear" (barycentric on the Delaunay triangulation; pixels outside the samples'
    convex hull, or every pixel when fewer than 3 samples are not collinear, take the
    nearest sample). Repeated sample positions keep their first depth.
    Returns (height, width) float32 metres.
    """
    if method not in ("nearest", "linear"):
        raise ValueError(f"method must be 'nearest' or 'linear', got {method!r}")
    if height < 1 or width < 1:
        raise ValueError(f"height and width must be >= 1, got {height}x{width}")
    uv, z = check_samples(sparse_uv, sparse_z)
    _, first = np.unique(uv, axis=0, return_index=True)
    first = np.sort(first)
    uv, z = uv[first], z[first]
    vv, uu = np.mgrid[0:height, 0:width]
    grid = np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)
    _, idx = cKDTree(uv).query(grid)
    out = z[idx]
    if method == "linear" and len(z) >= 3:
        try:
            lin = griddata(uv, z, grid, method="linear")
        except QhullError:  # all samples on a line: no triangulation
            lin = np.full(len(grid), np.nan)
        out = np.where(np.isfinite(lin), lin, out)
    return out.reshape(height, width).astype(np.float32)


def depth_metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> dict:
    """Depth errors over the pixels with gt > 0 (and mask) where pred > 0.

    pred, gt: (H, W) metres, 0 = unknown; mask: (H, W) bool or None.
    Returns {"rel": mean |p - g| / g, "rmse": metres, "mae": metres, "delta1", "delta2",
    "delta3": fraction with max(p / g, g / p) < 1.25, 1.25^2, 1.25^3, "pixels": the
    pixels scored, "coverage": pixels / pixels with ground truth (in the mask)}; the
    errors are None when no pixel is scored.
    """
    pred, gt = np.asarray(pred), np.asarray(gt)
    if pred.ndim != 2 or pred.shape != gt.shape:
        raise ValueError(f"pred and gt must be (H, W) of one shape, got {pred.shape} and {gt.shape}")
    has_gt = np.isfinite(gt) & (gt > 0)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != gt.shape:
            raise ValueError(f"mask must have shape {gt.shape}, got {mask.shape}")
        has_gt &= mask.astype(bool)
    scored = has_gt & np.isfinite(pred) & (pred > 0)
    n_gt, n = int(has_gt.sum()), int(scored.sum())
    out = {"pixels": n, "coverage": n / n_gt if n_gt else 0.0}
    if not n:
        return {"rel": None, "rmse": None, "mae": None, "delta1": None, "delta2": None, "delta3": None, **out}
    p, g = pred[scored].astype(np.float64), gt[scored].astype(np.float64)
    err = np.abs(p - g)
    ratio = np.maximum(p / g, g / p)
    return {
        "rel": float(np.mean(err / g)),
        "rmse": float(np.sqrt(np.mean(err**2))),
        "mae": float(np.mean(err)),
        **{f"delta{k}": float(np.mean(ratio < 1.25**k)) for k in (1, 2, 3)},
        **out,
    }


def sample_sparse(depth: np.ndarray, n: int = 2048, seed: int | list = 0) -> tuple[np.ndarray, np.ndarray]:
    """n random pixels with depth > 0, without replacement (all of them when fewer).

    depth: (H, W) metres; seed: numpy seed (an int or a list such as [seed, frame]).
    Returns uv (S, 2) float32 integer pixel coordinates (u, v) and z (S,) float32 metres.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    vv, uu = np.nonzero(np.isfinite(depth) & (depth > 0))
    if not len(vv):
        raise ValueError("depth has no valid pixels (all 0)")
    pick = np.random.default_rng(seed).choice(len(vv), min(n, len(vv)), replace=False)
    pick.sort()
    uv = np.stack([uu[pick], vv[pick]], axis=1).astype(np.float32)
    return uv, depth[vv[pick], uu[pick]].astype(np.float32)

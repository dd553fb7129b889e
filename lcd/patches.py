"""2D and 3D patch extraction with the conventions of the official 2D-3D Match dataset.

- 3D patch around a point p, in the patch axes R (a (3, 3) rotation whose columns are
  the patch's x, y, z axes in the cloud's frame; identity = the cloud's own axes): the
  points inside the cube ``|R^T (x - p)|_inf <= radius`` (radius 0.15 m), resampled
  to exactly ``num_points`` (1024), xyz -> R^T (xyz - p) / radius, rgb in [0, 1]:
  (1024, 6) float32. Which axes a model expects is its bundle's ``point_axes``.
  Resampling: n >= num_points points -> a random subset without replacement;
  fewer -> all n points plus num_points - n random duplicates (with replacement),
  so no measured point is dropped. Below ``min_points`` the patch is invalid.
- 2D patch around pixel (u, v) at depth z: the cube's 8 corners p +- radius along the
  CAMERA axes of the viewing frame (so the box depends on the view only through z),
  projected; their bounding box (rounded to pixels, inclusive) is cropped and resized
  to 64x64 (INTER_AREA when shrinking, INTER_LINEAR when enlarging), RGB float32 in
  [0, 1], NHWC. Without depth, a square of ``patch_size_px`` pixels centred on (u, v).
  A box that leaves the image, or a corner behind the camera, makes the patch invalid
  (it is never clamped).

Invalid patches are all zeros with ``valid[k] == False``. Everything is numpy, scipy and
OpenCV; the server reuses it, so there is no torch here.
"""

from __future__ import annotations

import itertools

import cv2
import numpy as np
from scipy.spatial import cKDTree

from lcd import NUM_POINTS, PATCH_SIZE, RADIUS, checks
from lcd.geometry import Intrinsics, backproject, backproject_pixels, check_rotation, rigid_inverse, transform

MIN_POINTS = 32  # default: fewer measured points than this and a 3D patch is invalid

# Unit cube corners, in the order of the official script (x slowest, z fastest).
_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)


def cube_corners(centers: np.ndarray, radius: float = RADIUS, axes: np.ndarray | None = None) -> np.ndarray:
    """(K, 3) centres -> (K, 8, 3) corners of the cubes of half side radius.

    axes: None (the frame's own axes), a (3, 3) rotation or (K, 3, 3) rotations (columns:
    the cube's axes in the frame).
    """
    centers = checks.array(np.asarray(centers), "centers", ("K", 3), dtype=None, finite=False, nonempty=False).astype(np.float64)
    if axes is None:
        return centers[:, None, :] + radius * _CORNERS[None]
    R = np.broadcast_to(np.asarray(axes, np.float64), (len(centers), 3, 3))
    return centers[:, None, :] + radius * np.einsum("kij,cj->kci", R, _CORNERS)


def patch_axes(axes: np.ndarray | None, count: int) -> np.ndarray | None:
    """None or (3, 3) or (count, 3, 3) rotations -> None (identity) or (count, 3, 3) float64."""
    if axes is None:
        return None
    R = check_rotation(axes, "axes")
    if R.ndim == 3 and len(R) != count:
        raise ValueError(f"axes must be (3, 3) or ({count}, 3, 3), got {R.shape}")
    if R.ndim == 2 and np.abs(R - np.eye(3)).max() < 1e-12:
        return None
    return np.broadcast_to(R, (count, 3, 3))


def resample_indices(n: int, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """Indices into n points giving exactly num_points: a subset if n >= num_points, else all plus duplicates."""
    if n <= 0:
        raise ValueError("cannot resample an empty point set")
    if n >= num_points:
        return rng.choice(n, num_points, replace=False)
    return np.concatenate([np.arange(n), rng.integers(0, n, num_points - n)])


def _normalise(points: np.ndarray, center: np.ndarray, radius: float, num_points: int, rng: np.random.Generator, R: np.ndarray | None = None) -> np.ndarray:
    idx = resample_indices(len(points), num_points, rng)
    out = points[idx].astype(np.float32)
    local = (points[idx, :3] - center) / radius
    out[:, :3] = (local if R is None else local @ R).astype(np.float32)
    return out


class CloudPatcher:
    """3D patches from a coloured point cloud through a KD-tree.

    cloud: (M, 6) xyz (metres, any frame) + rgb in [0, 1].
    """

    def __init__(self, cloud: np.ndarray, leafsize: int = 64):
        self.cloud = np.ascontiguousarray(checks.cloud(np.asarray(cloud)), dtype=np.float64)
        if not len(self.cloud):
            raise ValueError("cloud is empty")
        self.xyz = np.ascontiguousarray(self.cloud[:, :3])
        self.rgb = self.cloud[:, 3:].astype(np.float32)
        self.tree = cKDTree(self.xyz, leafsize=leafsize)

    def __len__(self) -> int:
        return len(self.cloud)

    def patches(
        self,
        centers: np.ndarray,
        rng: np.random.Generator,
        radius: float = RADIUS,
        num_points: int = NUM_POINTS,
        min_points: int = MIN_POINTS,
        axes: np.ndarray | None = None,
        max_points: int | None = None,
        chunk: int = 1024,
        workers: int = -1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Cube patches around centers (K, 3), cut and expressed in ``axes`` (see the module docstring).

        axes: None (the cloud's axes), (3, 3) or (K, 3, 3) rotations; max_points: a cube holding
        more points is first subsampled to this many (seeded), which bounds the work per patch;
        chunk: centers per neighbour query (bounds memory); workers: threads of the query (-1: all).
        Returns patches (K, num_points, 6) float32 and valid (K,) bool.

        Vectorised: one KD-tree ball query per chunk, the per-patch point choice (the same
        ``rng`` draws in the same order as a patch-by-patch loop, so a seed gives the same
        patches), then one gather and one normalisation of all patches of the chunk.
        """
        centers = checks.array(np.asarray(centers), "centers", ("K", 3), dtype=None, finite=False, nonempty=False).astype(np.float64)
        R = patch_axes(axes, len(centers))
        out = np.zeros((len(centers), num_points, 6), np.float32)
        valid = np.zeros(len(centers), bool)
        for s in range(0, len(centers), chunk):
            self._chunk(centers[s : s + chunk], None if R is None else R[s : s + chunk], rng, radius, num_points, min_points, max_points, workers,
                        out[s : s + chunk], valid[s : s + chunk])  # fmt: skip
        return out, valid

    def _chunk(self, centers, R, rng, radius, num_points, min_points, max_points, workers, out, valid) -> None:
        if R is None:
            # p=inf makes the ball a cube: exactly the official |x - p|_inf <= r membership.
            balls = self.tree.query_ball_point(centers, r=radius, p=np.inf, return_sorted=True, workers=workers)
        else:  # a rotated cube lies in the ball through its corners
            balls = self.tree.query_ball_point(centers, r=radius * np.sqrt(3.0) * (1 + 1e-9), return_sorted=True, workers=workers)
        lengths = np.fromiter(map(len, balls), np.int64, len(balls))
        flat = np.fromiter(itertools.chain.from_iterable(balls), np.int64, int(lengths.sum()))
        starts = np.concatenate([[0], np.cumsum(lengths)])
        del balls
        rows, picks = [], []
        for k in range(len(centers)):
            idx = flat[starts[k] : starts[k + 1]]
            if R is not None and len(idx):
                local = (np.take(self.xyz, idx, axis=0) - centers[k]) @ R[k]
                idx = idx[(np.abs(local) <= radius).all(axis=1)]
            if max_points is not None and len(idx) > max_points:
                idx = np.sort(idx[rng.choice(len(idx), max_points, replace=False)])
            if len(idx) >= max(min_points, 1):
                rows.append(k)
                picks.append(idx[resample_indices(len(idx), num_points, rng)])
        if not rows:
            return
        rows = np.asarray(rows)
        sel = np.stack(picks)  # (R, num_points) indices into the cloud
        local = np.take(self.xyz, sel, axis=0)  # float64, as a patch-by-patch loop computes it
        local -= centers[rows][:, None, :]
        local /= radius
        if R is not None:
            local = np.matmul(local, R[rows])
        out[rows, :, :3] = local
        out[rows, :, 3:] = np.take(self.rgb, sel, axis=0)
        valid[rows] = True


def voxel_mean(cloud: np.ndarray, voxel: float) -> np.ndarray:
    """Mean of every column over the points of each occupied voxel (as Open3D's voxel_down_sample).

    cloud: (M, C) with xyz in columns 0-2 (C >= 3). Returns (K, C) float64, ordered by voxel.
    """
    cloud = np.asarray(cloud)
    if cloud.ndim != 2 or cloud.shape[1] < 3:
        raise ValueError(f"cloud must have shape (M, C >= 3), got {cloud.shape}")
    if not voxel > 0:
        raise ValueError(f"voxel must be > 0, got {voxel}")
    if not len(cloud):
        return np.zeros((0, cloud.shape[1]))
    keys = np.floor(cloud[:, :3] / voxel).astype(np.int64)
    keys -= keys.min(0)
    dims = keys.max(0) + 1
    if float(np.prod(dims.astype(np.float64))) >= 2.0**62:
        raise ValueError(f"cloud extent {dims * voxel} m is too large for voxel {voxel}")
    # one int64 code per voxel: a 1-D unique is far faster than unique(axis=0)
    code = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse = np.unique(code, return_inverse=True)
    inverse = inverse.reshape(-1)
    counts = np.bincount(inverse).astype(np.float64)
    return np.stack([np.bincount(inverse, weights=cloud[:, c].astype(np.float64)) / counts for c in range(cloud.shape[1])], axis=1)


def cloud_from_frame(frame, stride: int = 1, max_depth: float | None = None) -> np.ndarray:
    """Back-project a frame's valid depth pixels to world points.

    frame: an :class:`lcd.scans.Frame`; stride: keep every stride-th row and column.
    Returns (M, 6) float32: world xyz in metres + rgb in [0, 1].
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    pts = backproject(frame.depth, frame.intrinsics)[::stride, ::stride]
    rgb = frame.color[::stride, ::stride]
    z = pts[..., 2]
    mask = z > 0
    if max_depth is not None:
        mask &= z <= max_depth
    world = transform(frame.pose, pts[mask])
    return np.concatenate([world, rgb[mask].astype(np.float64) / 255.0], axis=1).astype(np.float32)


def depth_footprint(T_wc: np.ndarray, intr: Intrinsics, corners_world: np.ndarray) -> tuple[np.ndarray, bool]:
    """Pixel box [x0, y0, x1, y1] (inclusive) covering the projection of 8 world corners, and whether it fits the image.

    Any point inside the cube projects inside this box (the projection of a convex body
    lies in the hull of its corners) as long as every corner is in front of the camera;
    otherwise the box is the whole image and fits is False.
    """
    cam = transform(T_wc, corners_world)
    full = np.array([0, 0, intr.width - 1, intr.height - 1])
    if (cam[:, 2] <= 0).any():
        return full, False
    u = intr.fx * cam[:, 0] / cam[:, 2] + intr.cx
    v = intr.fy * cam[:, 1] / cam[:, 2] + intr.cy
    box = np.array([np.floor(u.min() + 0.5), np.floor(v.min() + 0.5), np.floor(u.max() + 0.5), np.floor(v.max() + 0.5)]).astype(int)
    fits = bool(box[0] >= 0 and box[1] >= 0 and box[2] < intr.width and box[3] < intr.height)
    return np.clip(box, 0, [full[2], full[3], full[2], full[3]]), fits


def cube_points_from_depth(frame, center: np.ndarray, radius: float = RADIUS, axes: np.ndarray | None = None, require_inside: bool = True) -> np.ndarray | None:
    """The measured points of one depth frame inside the cube around a world point.

    frame: an :class:`lcd.scans.Frame` (finite pose); center: (3,) world metres; axes: the
    cube's (3, 3) axes in world (None: world axes). Only the pixels of the cube's image
    footprint are back-projected. Returns (n, 6) float64 world xyz + rgb in [0, 1] (n may be
    0), or None when require_inside is set and the footprint leaves the image.
    """
    T_wc = rigid_inverse(frame.pose)
    intr = frame.intrinsics
    (x0, y0, x1, y1), fits = depth_footprint(T_wc, intr, cube_corners(center[None], radius, None if axes is None else axes[None])[0])
    if require_inside and not fits:
        return None
    z = frame.depth[y0 : y1 + 1, x0 : x1 + 1].astype(np.float64)
    vv, uu = np.nonzero(z > 0)
    if not len(vv):
        return np.zeros((0, 6))
    world = transform(frame.pose, backproject_pixels(np.stack([uu + x0, vv + y0], axis=1), z[vv, uu], intr))
    local = world - center if axes is None else (world - center) @ axes
    inside = (np.abs(local) <= radius).all(axis=1)
    rgb = frame.color[vv[inside] + y0, uu[inside] + x0].astype(np.float64) / 255.0
    return np.concatenate([world[inside], rgb], axis=1)


def point_patches_from_depth(
    frame,
    centers_world: np.ndarray,
    rng: np.random.Generator,
    radius: float = RADIUS,
    num_points: int = NUM_POINTS,
    min_points: int = MIN_POINTS,
    require_inside: bool = True,
    axes: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """3D patches of world points from one depth frame (only that view's pixels).

    frame: an :class:`lcd.scans.Frame` (finite pose); centers_world: (K, 3) metres;
    axes: the patch axes in world, None (world axes), (3, 3) or (K, 3, 3).
    Only the pixels in each cube's image footprint are back-projected. With
    require_inside (the official rule) a cube whose footprint leaves the image, so
    that the view would cut the patch, is invalid.
    Returns patches (K, num_points, 6) float32 and valid (K,) bool.
    """
    centers = checks.array(np.asarray(centers_world), "centers_world", ("K", 3), dtype=None, finite=False, nonempty=False).astype(np.float64)
    if not np.isfinite(frame.pose).all():
        raise ValueError(f"frame {frame.name} has a non-finite pose")
    R = patch_axes(axes, len(centers))
    out = np.zeros((len(centers), num_points, 6), np.float32)
    valid = np.zeros(len(centers), bool)
    for k in range(len(centers)):
        Rk = None if R is None else R[k]
        pts = cube_points_from_depth(frame, centers[k], radius, Rk, require_inside)
        if pts is None or len(pts) < max(min_points, 1):
            continue
        out[k] = _normalise(pts, centers[k], radius, num_points, rng, Rk)
        valid[k] = True
    return out, valid


def fused_point_patch(
    frames: list,
    center_world: np.ndarray,
    rng: np.random.Generator,
    radius: float = RADIUS,
    num_points: int = NUM_POINTS,
    min_points: int = MIN_POINTS,
    axes: np.ndarray | None = None,
    voxel: float = 0.005,
) -> tuple[np.ndarray, bool]:
    """One 3D patch from the depth of several frames, as a map fused from a run of frames holds it.

    frames: :class:`lcd.scans.Frame` s with finite poses, the first the capturing one (its
    cube footprint must fit its image, the official rule; the others add what they see of
    the cube); their points inside the cube are thinned to one per ``voxel`` (mean xyz and
    colour), so the density no longer depends on which cameras saw the surface, then
    resampled and normalised as :func:`point_patches_from_depth` does.
    Returns the patch (num_points, 6) float32 and valid bool.
    """
    center = np.asarray(center_world, np.float64).reshape(3)
    R = None if axes is None else check_rotation(np.asarray(axes, np.float64), "axes")
    parts = []
    for n, frame in enumerate(frames):
        pts = cube_points_from_depth(frame, center, radius, R, require_inside=n == 0)
        if pts is None:
            return np.zeros((num_points, 6), np.float32), False
        parts.append(pts)
    pts = np.concatenate(parts)
    if voxel > 0 and len(pts):
        pts = voxel_mean(pts, voxel)
    if len(pts) < max(min_points, 1):
        return np.zeros((num_points, 6), np.float32), False
    return _normalise(pts, center, radius, num_points, rng, R), True


def point_patch_from_depth(frame, center_world: np.ndarray, rng: np.random.Generator, **kwargs) -> tuple[np.ndarray, bool]:
    """One 3D patch: center_world (3,) -> patch (num_points, 6) float32, valid bool. See point_patches_from_depth."""
    center = checks.array(np.asarray(center_world), "center_world", (3,), dtype=None, finite=False, nonempty=False)
    patches, valid = point_patches_from_depth(frame, center[None], rng, **kwargs)
    return patches[0], bool(valid[0])


def image_boxes(
    uv: np.ndarray,
    image_size: tuple[int, int],
    depth: np.ndarray | None = None,
    intrinsics: Intrinsics | None = None,
    patch_size_px: float | None = None,
    radius: float = RADIUS,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel boxes of 2D patches.

    uv: (K, 2) pixel coordinates; image_size: (height, width); depth: (K,) metres of the
    keypoints (with intrinsics) or None (then patch_size_px is the box side in pixels).
    Returns boxes (K, 4) int64 [x0, y0, x1, y1], inclusive, and valid (K,) bool.
    """
    uv = checks.array(np.asarray(uv), "uv", ("K", 2), dtype=None, finite=False, nonempty=False).astype(np.float64)
    height, width = image_size
    K = len(uv)
    if depth is not None:
        if intrinsics is None:
            raise ValueError("image patches from depth need the camera intrinsics")
        z = checks.array(np.asarray(depth), "depth", (K,), dtype=None, finite=False, nonempty=False).astype(np.float64)
        front = np.isfinite(z) & (z - radius > 0)
        zs = np.where(front, z, 1.0)
        x = (uv[:, 0] - intrinsics.cx) * zs / intrinsics.fx
        y = (uv[:, 1] - intrinsics.cy) * zs / intrinsics.fy
        corners = np.stack([x, y, zs], axis=1)[:, None, :] + radius * _CORNERS[None]
        cu = intrinsics.fx * corners[..., 0] / corners[..., 2] + intrinsics.cx
        cv = intrinsics.fy * corners[..., 1] / corners[..., 2] + intrinsics.cy
        lo = np.stack([cu.min(1), cv.min(1)], axis=1)
        hi = np.stack([cu.max(1), cv.max(1)], axis=1)
    else:
        if patch_size_px is None or patch_size_px < 1:
            raise ValueError(f"image patches without depth need patch_size_px >= 1, got {patch_size_px}")
        front = np.ones(K, bool)
        # A side of s pixels centred on u covers the pixel centres u - (s - 1) / 2 ... u + (s - 1) / 2.
        half = (float(patch_size_px) - 1.0) / 2.0
        lo, hi = uv - half, uv + half
    with np.errstate(invalid="ignore"):
        boxes_f = np.floor(np.concatenate([lo, hi], axis=1) + 0.5)
        finite = np.isfinite(boxes_f).all(axis=1)
        boxes = np.where(finite[:, None], boxes_f, -1).astype(np.int64)
    valid = front & finite & (boxes[:, 0] >= 0) & (boxes[:, 1] >= 0) & (boxes[:, 2] < width) & (boxes[:, 3] < height)
    valid &= (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
    return boxes, valid


def footprint_px(intrinsics: Intrinsics, depth: float, radius: float = RADIUS) -> int:
    """Side in pixels of the training footprint (the cube of half side ``radius``) of the image centre at ``depth`` metres:
    the 2D patch size that matches the scale of 3D patches seen from that far, for a query without depth."""
    c = np.array([[intrinsics.cx, intrinsics.cy]])
    boxes, _ = image_boxes(c, (intrinsics.height, intrinsics.width), np.array([float(depth)]), intrinsics, radius=radius)
    return int(max(boxes[0, 2] - boxes[0, 0], boxes[0, 3] - boxes[0, 1]) + 1)


def crop_resize(color: np.ndarray, box: np.ndarray, out_size: int = PATCH_SIZE) -> np.ndarray:
    """Crop an inclusive box [x0, y0, x1, y1] of an (H, W, 3) uint8 image -> (out_size, out_size, 3) float32 in [0, 1]."""
    x0, y0, x1, y1 = (int(b) for b in box)
    crop = color[y0 : y1 + 1, x0 : x1 + 1]
    shrink = crop.shape[0] > out_size or crop.shape[1] > out_size
    resized = cv2.resize(crop, (out_size, out_size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return resized.astype(np.float32) * np.float32(1.0 / 255.0)


def image_patches(
    color: np.ndarray,
    uv: np.ndarray,
    depth: np.ndarray | None = None,
    intrinsics: Intrinsics | None = None,
    patch_size_px: float | None = None,
    radius: float = RADIUS,
    out_size: int = PATCH_SIZE,
) -> tuple[np.ndarray, np.ndarray]:
    """2D patches around pixels.

    color: (H, W, 3) uint8 RGB; uv: (K, 2) pixels (u = column, v = row); depth: (K,)
    metres with intrinsics, or None with patch_size_px.
    Returns patches (K, out_size, out_size, 3) float32 in [0, 1] (NHWC) and valid (K,) bool.
    """
    color = checks.array(np.asarray(color), "color", ("H", "W", 3), dtype=None, finite=False, nonempty=False)
    if color.dtype != np.uint8:
        raise ValueError(f"color must be uint8 RGB, got {color.dtype}")
    if intrinsics is not None and color.shape[:2] != (intrinsics.height, intrinsics.width):
        raise ValueError(f"color is {color.shape[1]}x{color.shape[0]} but the intrinsics say {intrinsics.width}x{intrinsics.height}")
    boxes, valid = image_boxes(uv, color.shape[:2], depth, intrinsics, patch_size_px, radius)
    out = np.zeros((len(boxes), out_size, out_size, 3), np.float32)
    for k in np.flatnonzero(valid):
        out[k] = crop_resize(color, boxes[k], out_size)
    return out, valid


def voxel_keypoints(cloud: np.ndarray, voxel_size: float) -> np.ndarray:
    """Uniformly spaced keypoints: the centroid of the points in each occupied voxel.

    cloud: (M, 3) or (M, 6) (only xyz is used). Returns (K, 3) float64, ordered by voxel index.
    """
    cloud = np.asarray(cloud)
    if cloud.ndim != 2 or cloud.shape[1] not in (3, 6):
        raise ValueError(f"cloud must have shape (M, 3) or (M, 6), got {cloud.shape}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    xyz = cloud[:, :3].astype(np.float64)
    if not len(xyz):
        return np.zeros((0, 3))
    keys = np.floor(xyz / voxel_size).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, xyz)
    return sums / counts[:, None]


def grid_keypoints(height: int, width: int, step_px: int, margin_px: int | None = None) -> np.ndarray:
    """A regular grid of pixels (u, v), row-major, starting margin_px (default step_px // 2) from the border.

    Returns (K, 2) float64 with u = column, v = row.
    """
    if step_px < 1:
        raise ValueError(f"step_px must be >= 1, got {step_px}")
    m = step_px // 2 if margin_px is None else margin_px
    us = np.arange(m, width - m, step_px)
    vs = np.arange(m, height - m, step_px)
    vv, uu = np.meshgrid(vs, us, indexing="ij")
    return np.stack([uu.ravel(), vv.ravel()], axis=1).astype(np.float64)

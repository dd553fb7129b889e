"""Maps from RGB-D keyframes: the fused cloud, its LCD descriptors, and local image features lifted to 3D.

A submap of a scan is a run of its frames; the client uploads a few of them, the
*keyframes* (colour, depth, camera-to-world pose, intrinsics). From them this module builds
what the submap store keeps (:func:`build_submap`):

1. **cloud**: every keyframe's valid depth (every ``cloud_stride``-th row and column, up
   to ``max_depth``) back-projected through its pose, fused and thinned to one point per
   ``cloud_voxel`` (mean xyz and colour): an (M, 6) world cloud, as ``lcd eval
   localization`` fuses its maps;
2. **LCD 3D descriptors** on a voxel grid of that cloud (:func:`lcd.describe.describe_map`),
   the patches cut in the axes of the middle keyframe's camera for a camera-axes model
   (:func:`map_axes`), so that they meet the 2D descriptors of a photo of the same place;
3. **lifted features**: each keyframe's OpenCV SIFT keypoints (:func:`lcd.localize.sift_features`)
   with valid depth, lifted to world points through its pose, thinned to one per
   ``feature_voxel`` (the first seen: a point seen by several keyframes would otherwise
   split its matches), with their SIFT descriptors (:class:`LiftedFeatures`).

Beside these a keyframe submap keeps a small view of each keyframe (:func:`keyframe_views`: a JPEG thumbnail, its
pose and intrinsics) for viewers (``lcd map view``). A photo is then localized on the lifted features (the structure-based baseline of
hloc, as a service) or on the LCD descriptors (:mod:`lcd.relocalize`). Numpy and
OpenCV only; the service and the evaluation call the same functions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lcd import RADIUS, checks, codec
from lcd.bundle import ModelSpec
from lcd.errors import InvalidInput
from lcd.describe import Encode, describe_map
from lcd.geometry import Intrinsics, backproject, backproject_pixels, transform
from lcd.patches import voxel_mean

FEATURE_KINDS = ("sift",)

confs = {
    # The service's and the evaluation's defaults (the evaluation's localization maps use the same numbers).
    "default": {
        "cloud_stride": 2,  # every 2nd depth row and column: a 640x480 keyframe gives ~77k points before thinning
        "max_depth": 4.0,  # metres; farther Kinect depth is noise (as in the dataset builder)
        "cloud_voxel": 0.005,  # metres; about the pixel spacing of single-view patches at 1.5-2 m
        "feature": "sift",
        "features_per_keyframe": 2048,  # SIFT keypoints detected per keyframe (strongest first)
        "feature_voxel": 0.01,  # metres; one lifted feature per voxel (a tracked camera needs them dense: 0.02 lost 1 in 4 frames on the APC desk)
        "voxel_size": RADIUS,  # metres; the LCD keypoint grid of a submap (the service's submap_voxel_size)
        "max_keypoints": 2048,  # LCD keypoints of a submap beyond this are subsampled, seeded (submap_max_keypoints)
        "max_patch_points": 16384,  # points gathered per cube; a denser cube is subsampled first (the service's max_patch_points)
    },
}


@dataclass
class Keyframe:
    """One RGB-D keyframe of a submap: color (H, W, 3) uint8 RGB, depth (H, W) float32 metres (0 = none),
    pose (4, 4) float64 camera-to-world, intrinsics of the colour camera (depth registered to it)."""

    color: np.ndarray
    depth: np.ndarray
    pose: np.ndarray
    intrinsics: Intrinsics


@dataclass
class LiftedFeatures:
    """Local image features of keyframes at their 3D points: kind (e.g. "sift"), xyz (F, 3) float32 world
    metres, descriptors (F, Df) float32, row i of each one feature."""

    kind: str
    xyz: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.xyz)


@dataclass
class Submap:
    """What :func:`build_submap` makes of keyframes: cloud (M, 6) float32, LCD descriptors (P, D) float32 at
    keypoints (P, 3) float32, the patch axes (3, 3) or None, and the lifted features."""

    cloud: np.ndarray = field(repr=False)
    descriptors: np.ndarray = field(repr=False)
    keypoints: np.ndarray = field(repr=False)
    axes: np.ndarray | None
    features: LiftedFeatures | None
    nominal_depth: float | None = None  # metres: the median valid depth of the keyframes (a query's 2D footprint without depth)


def check_keyframe_fields(kf: Any, name: str) -> None:
    """A keyframe upload's fields, before decoding: an object with color, depth, pose and intrinsics (+ depth_scale)."""
    if not isinstance(kf, dict):
        raise InvalidInput(f"{name} must be an object with color, depth, pose and intrinsics")
    unknown = set(kf) - {"color", "depth", "pose", "intrinsics", "depth_scale"}
    missing = [k for k in ("color", "depth", "pose", "intrinsics") if kf.get(k) is None]
    if unknown or missing:
        raise InvalidInput(f"{name}: " + "; ".join(x for x in (f"missing {missing}" if missing else "", f"unknown fields {sorted(unknown)}" if unknown else "") if x))


def decode_keyframes(keyframes: Any, max_keyframes: int, max_pixels: int, max_image_pixels: int | None = None, limit=checks.at_most) -> list[Keyframe]:
    """The keyframes of a submap upload, decoded and checked: a non-empty list of dicts {color (PNG/JPEG bytes or
    (H, W, 3) uint8), depth (16-bit PNG bytes, (H, W) uint16 raw or float32 metres), pose (4, 4) camera-to-world,
    intrinsics[, depth_scale]}, at most ``max_keyframes`` of them and ``max_pixels`` colour pixels in all
    (``limit(value, cap, what, setting)`` raises past a cap; the settings ``submap_max_keyframes`` and
    ``submap_max_keyframe_pixels``). The intrinsics' size is checked with the rest by :func:`check_keyframe`."""
    if not isinstance(keyframes, (list, tuple)) or not keyframes:
        raise InvalidInput("keyframes must be a non-empty list of {color, depth, pose, intrinsics[, depth_scale]}")
    limit(len(keyframes), max_keyframes, f"{len(keyframes)} keyframes", "submap_max_keyframes")
    out, pixels = [], 0
    for i, kf in enumerate(keyframes):
        name = f"keyframes[{i}]"
        check_keyframe_fields(kf, name)
        color = codec.image_input(kf["color"], f"{name}.color", max_image_pixels, limit)
        h, w = color.shape[:2]
        pixels += h * w
        limit(pixels, max_pixels, f"{pixels} keyframe pixels (up to {name})", "submap_max_keyframe_pixels")
        scale = kf.get("depth_scale")
        if scale is not None:
            scale = checks.positive(scale, f"{name}.depth_scale")
        depth = codec.depth_input(kf["depth"], h, w, scale, max_image_pixels)
        out.append(Keyframe(color, depth, checks.pose(kf["pose"], f"{name}.pose"), codec.intrinsics(kf["intrinsics"], w, h)))
    return out


def check_keyframe(kf: Keyframe, index: int = 0) -> Keyframe:
    """The keyframe with checked arrays: colour (H, W, 3) uint8, depth (H, W) finite >= 0, a rigid pose, matching intrinsics."""
    name = f"keyframes[{index}]"
    color = checks.image(kf.color, f"{name}.color")
    h, w = color.shape[:2]
    depth = checks.array(kf.depth, f"{name}.depth", (h, w), dtype="float32")
    if float(depth.min()) < 0:
        raise checks.InvalidInput(f"{name}.depth must be metres >= 0 (0 = no depth), got a minimum of {float(depth.min()):.4g}")
    pose = checks.pose(kf.pose, f"{name}.pose")
    intr = kf.intrinsics
    if (intr.width, intr.height) != (w, h):
        raise checks.InvalidInput(f"{name}: intrinsics are for a {intr.width}x{intr.height} image, the colour image is {w}x{h}")
    return Keyframe(color, depth, pose, intr)


def fuse(keyframes: list[Keyframe], conf: dict | None = None) -> np.ndarray:
    """The keyframes' depth fused into one world cloud thinned to ``cloud_voxel``: (M, 6) float32 xyz + rgb in [0, 1]."""
    from lcd.patches import voxel_mean

    conf = {**confs["default"], **(conf or {})}
    s = int(conf["cloud_stride"])
    parts = []
    for kf in keyframes:
        pts = backproject(kf.depth, kf.intrinsics)[::s, ::s]
        z = pts[..., 2]
        ok = (z > 0) & (z <= conf["max_depth"])
        rgb = kf.color[::s, ::s][ok].astype(np.float64) / 255.0
        parts.append(np.concatenate([transform(kf.pose, pts[ok]), rgb], axis=1))
    cloud = np.concatenate(parts) if parts else np.zeros((0, 6))
    if len(cloud) and conf["cloud_voxel"] > 0:
        cloud = voxel_mean(cloud, conf["cloud_voxel"])
    return cloud.astype(np.float32)


def map_axes(keyframes: list[Keyframe], point_axes: str) -> np.ndarray | None:
    """The patch axes of a map's 3D descriptors: the middle keyframe camera's rotation (3, 3) for a model that
    cuts its patches in a camera's axes, None (the map's own world axes) for a world-axes model."""
    if point_axes == "world" or not keyframes:
        return None
    if point_axes == "gravity":
        from lcd.geometry import estimate_down
        from lcd.pairs import patch_axes_for

        poses = np.stack([kf.pose for kf in keyframes])
        return patch_axes_for("gravity", keyframes[len(keyframes) // 2].pose, estimate_down(poses))
    return np.asarray(keyframes[len(keyframes) // 2].pose, np.float64)[:3, :3].copy()


def lift_features(keyframes: list[Keyframe], conf: dict | None = None) -> LiftedFeatures:
    """Each keyframe's SIFT keypoints with valid depth, lifted through its pose, one per ``feature_voxel`` (see the module docstring)."""
    from lcd.localize import sift_features

    conf = {**confs["default"], **(conf or {})}
    if conf["feature"] not in FEATURE_KINDS:
        raise ValueError(f"feature must be one of {FEATURE_KINDS}, got {conf['feature']!r}")
    xyz, desc = [np.zeros((0, 3))], [np.zeros((0, 128), np.float32)]
    for kf in keyframes:
        uv, d = sift_features(kf.color, int(conf["features_per_keyframe"]))
        r = np.floor(uv + 0.5).astype(np.int64)
        z = kf.depth[r[:, 1], r[:, 0]].astype(np.float64) if len(r) else np.zeros(0)
        ok = (z > 0) & (z <= conf["max_depth"])
        xyz.append(transform(kf.pose, backproject_pixels(uv[ok], z[ok], kf.intrinsics)))
        desc.append(d[ok])
    xyz_all, desc_all = np.concatenate(xyz), np.concatenate(desc)
    if len(xyz_all) and conf["feature_voxel"] > 0:
        _, first = np.unique(np.floor(xyz_all / conf["feature_voxel"]).astype(np.int64), axis=0, return_index=True)
        keep = np.sort(first)
        xyz_all, desc_all = xyz_all[keep], desc_all[keep]
    return LiftedFeatures(conf["feature"], xyz_all.astype(np.float32), desc_all.astype(np.float32))


def build_submap(
    encode: Encode, spec: ModelSpec, keyframes: list[Keyframe], voxel_size: float, max_keypoints: int | None = None, conf: dict | None = None,
    seed: int = 0, max_patch_points: int | None = None, max_points: int | None = None, features: bool = True,
) -> Submap:  # fmt: skip
    """A submap from keyframes: the fused cloud, its LCD descriptors on a ``voxel_size`` grid (at most
    ``max_keypoints``) in :func:`map_axes`, (``features``) the lifted SIFT features, and the keyframes' nominal depth
    (:func:`nominal_depth`).

    max_points: a fused cloud larger than this is an error (ValueError naming the limit), so the
    work per submap is bounded. Raises ValueError when the keyframes give no usable depth.
    """
    if not keyframes:
        raise ValueError("a submap needs at least one keyframe")
    keyframes = [check_keyframe(kf, i) for i, kf in enumerate(keyframes)]
    cloud = fuse(keyframes, conf)
    if not len(cloud):
        raise ValueError(f"the {len(keyframes)} keyframes have no valid depth (0 < depth <= max_depth)")
    if max_points is not None and len(cloud) > max_points:
        raise ValueError(f"the keyframes fuse into {len(cloud)} points, over the limit of {max_points} (setting max_cloud_points)")
    axes = map_axes(keyframes, spec.point_axes)
    descriptors, keypoints = describe_map(encode, spec, cloud, voxel_size, max_keypoints, axes=axes, seed=seed, max_patch_points=max_patch_points)
    return Submap(cloud, descriptors, keypoints, axes, lift_features(keyframes, conf) if features else None, nominal_depth(keyframes, conf))


def stored_fields(cloud: np.ndarray, keyframes: list[Keyframe] | None = None, nominal: float | None = None, axes: np.ndarray | None = None,
                  cloud_voxel: float = 0.01) -> tuple[dict, np.ndarray | None]:
    """What a store keeps of a submap beside its descriptors, from its (M, 6) world cloud: the record's fields
    (``keyframes`` count and ``cameras`` [x, y, z, dx, dy, dz] of each, where it looked from, for a tracking session's
    local map; ``nominal_depth``; ``axes`` its patches were cut in; ``bounds`` its box) and the cloud an RGB-D query
    registers to (:mod:`lcd.rgbd`), thinned to ``cloud_voxel`` metres (0: none, None returned)."""
    extra: dict = {}
    if keyframes is not None:
        extra["keyframes"] = len(keyframes)
        extra["cameras"] = [np.round(np.r_[kf.pose[:3, 3], kf.pose[:3, 2]].astype(np.float64), 3).tolist() for kf in keyframes]
    if nominal is not None:
        extra["nominal_depth"] = round(float(nominal), 4)
    if axes is not None:
        extra["axes"] = np.asarray(axes).tolist()
    xyz = np.asarray(cloud)[:, :3]
    if len(xyz):
        extra["bounds"] = [np.round(xyz.min(0).astype(np.float64), 3).tolist(), np.round(xyz.max(0).astype(np.float64), 3).tolist()]
    registration = voxel_mean(cloud, cloud_voxel).astype(np.float32) if cloud_voxel > 0 and len(xyz) else None
    return extra, registration


def nominal_depth(keyframes: list[Keyframe], conf: dict | None = None) -> float | None:
    """The median valid depth (0 < z <= ``max_depth``) of the keyframes, metres; None without any.

    A photo localized against the submap has no depth; its LCD 2D patches take the training footprint of
    this depth (:func:`lcd.patches.footprint_px`), the scale its 3D patches were seen at."""
    conf = {**confs["default"], **(conf or {})}
    s = int(conf["cloud_stride"])
    values = [kf.depth[::s, ::s][(kf.depth[::s, ::s] > 0) & (kf.depth[::s, ::s] <= conf["max_depth"])] for kf in keyframes]
    values = np.concatenate(values) if values else np.zeros(0)
    return float(np.median(values)) if len(values) else None


def keyframe_views(keyframes: list[Keyframe], longest: int = 160, quality: int = 85) -> list[dict]:
    """Small views of keyframes for a viewer, stored with their submap: each {"pose": (4, 4) float64 camera-to-world
    (OpenCV camera axes: x right, y down, z forward), "intrinsics": {fx, fy, cx, cy, width, height} of the thumbnail,
    "thumbnail": JPEG bytes of the colour image resized to ``longest`` px on its longest side (never enlarged)}."""
    import cv2

    out = []
    for kf in keyframes:
        h, w = kf.color.shape[:2]
        s = min(1.0, float(longest) / max(h, w))
        tw, th = max(1, round(w * s)), max(1, round(h * s))
        small = cv2.resize(kf.color, (tw, th), interpolation=cv2.INTER_AREA) if (tw, th) != (w, h) else kf.color
        ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(small[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
            raise ValueError("a keyframe thumbnail could not be encoded as JPEG")
        sx, sy, k = tw / w, th / h, kf.intrinsics
        # pixel centres: x' + 0.5 = (x + 0.5) * s, so the principal point moves by half a pixel of each size
        intr = {"fx": k.fx * sx, "fy": k.fy * sy, "cx": (k.cx + 0.5) * sx - 0.5, "cy": (k.cy + 0.5) * sy - 0.5, "width": tw, "height": th}
        out.append({"pose": np.asarray(kf.pose, np.float64), "intrinsics": intr, "thumbnail": jpeg.tobytes()})
    return out


def subsample(points: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    """At most ``max_points`` rows of ``points`` (N, C): a uniform random subset kept in stored order, seeded, so the same
    call gives the same rows."""
    if len(points) <= max_points:
        return points
    keep = np.sort(np.random.default_rng(seed).choice(len(points), int(max_points), replace=False))
    return points[keep]

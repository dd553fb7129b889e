"""Live tracking against a map: a pose for every frame of a camera stream.

A :class:`Tracker` is one camera's session. Its :meth:`Tracker.step` takes one frame and
returns a :class:`TrackResult` in one of three states:

- ``relocalized``: no usable motion prior (the first frame, or the track was lost), so the
  frame was localized the way ``POST /localize`` does it (the caller's ``relocalize``:
  retrieval of candidate submaps, then a pose against each; :func:`lcd.relocalize.relocalize`);
- ``tracking``: the pose comes from the motion prior and the map near it, see below;
- ``lost``: neither gave a pose that can be trusted; ``pose`` is None and the next frame
  relocalizes.

A tracked frame (cheap: no model, no retrieval):

1. **motion prior**: the last pose moved on by the last inter-frame motion (constant
   velocity), scaled by the time since the last pose (timestamps when the frames carry them,
   else frame counts; dropped frames count);
2. **optical flow**: the last frame's 2D-3D inliers are followed into this frame with
   pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``), each starting where the prior
   projects its 3D point;
3. **window matching** when fewer than ``min_tracked`` points survive (or every
   ``refresh_every`` frames): SIFT on the half-resolution frame, matched to the local map's
   lifted SIFT features (:class:`lcd.maps.LiftedFeatures` of the submaps that see what the camera
   sees, :func:`near`) whose projection lies within ``window_refined_px`` of a keypoint under the pose
   of the flow tracks (when they give one), else within ``window_px`` under the prior (Lowe's ratio
   among those, mutual); ``replace_tracks`` matches or more replace the flow tracks (flow drifts
   slowly, a match to the map does not), fewer are merged with them;
4. **pose**: P3P RANSAC on the correspondences, SQPnP refit and Levenberg-Marquardt on the
   inliers (:func:`lcd.localize.estimate_pose`, ``reprojection_px``);
5. **check against the prior**: a pose more than ``max_jump_m`` or ``max_jump_deg`` away from
   the prior is kept only with ``strong_inliers`` inliers; otherwise (or when step 4 fails)
   window matching is tried once more, then relocalization; a relocalized pose is kept only
   if it agrees with a recent prior or has ``strong_inliers`` inliers.

Submaps without lifted features (bare clouds) have no window-matching step: their frames are
tracked by optical flow from the LCD inliers of the last relocalization, and relocalized when
that fails.

**A frame with depth** (registered to the colour camera), where the local map's submaps store
their clouds, is tracked frame to model instead: its depth cloud (every ``depth_stride``-th
pixel) is aligned by colored ICP (:mod:`lcd.icp`, at the ``track_scales`` of the submaps' prepared
clouds) starting from the motion prior; the pose is kept when
ICP's fitness reaches ``icp_min_fitness``, its inlier RMSE stays within ``icp_max_rmse`` and it
does not jump from the prior. Otherwise the frame is relocalized, with its depth: registration
against the retrieved submaps (:mod:`lcd.rgbd`), whose pose far from a prior needs
``strong_fitness``.

Conventions of :mod:`lcd.geometry`: pixels (u, v), OpenCV camera axes, poses camera-to-world.
Numpy, SciPy and OpenCV only; the service and ``lcd eval tracking`` run the same class.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import cv2
import numpy as np
from scipy.spatial import cKDTree

from lcd import checks, icp
from lcd.geometry import Intrinsics, project, rigid_inverse, transform
from lcd.localize import estimate_pose, pose_error, sift_features
from lcd.relocalize import MapData, MapLocalization
from lcd.rgbd import MapCache, check_depth, depth_cloud

STATES = ("relocalized", "tracking", "lost")

confs = {
    "default": {
        "klt_window": 21,  # px, Lucas-Kanade window side
        "klt_levels": 3,  # pyramid levels above the frame
        "flow_check_px": 0.0,  # > 0: a track must flow back within this many px of where it started (off: it cost APC-desk frames)
        "min_tracked": 40,  # fewer flow tracks than this: window matching in this frame
        "refresh_every": 10,  # frames between window matchings even when flow holds
        "max_tracks": 600,  # correspondences kept from one frame to the next (the most recent inliers)
        "window_px": 40.0,  # a map point is matched to SIFT keypoints within this radius of its projection under the prior ...
        "window_refined_px": 12.0,  # ... or within this one under the pose of the frame's flow tracks, when they give one
        "match_ratio": 0.85,  # Lowe's ratio among the keypoints of one window
        "replace_tracks": 40,  # window matching with this many matches replaces the flow tracks (fewer: they are merged)
        "sift_scale": 0.5,  # window matching runs SIFT on the frame resized by this (4x cheaper at 0.5)
        "sift_features": 800,
        "reprojection_px": 4.0,
        "iterations": 300,  # RANSAC: flow tracks are mostly inliers
        "min_inliers": 15,
        "max_jump_m": 0.2,  # a pose this far from the prior ...
        "max_jump_deg": 10.0,
        "strong_inliers": 60,  # ... is kept only with this many inliers
        "max_prior_gap_s": 1.0,  # no prior from a pose older than this (frames without timestamps: max_prior_gap_frames)
        "max_prior_gap_frames": 15,
        "map_radius_m": 1.0,  # the local map is assembled again when the camera moves this far from where it was ...
        "map_turn_deg": 30.0,  # ... or turns this far
        "max_submaps": 6,  # submaps of the local map
        "map_voxel": 0.01,  # m; one local-map point per voxel (overlapping submaps share their frames)
        "min_depth": 0.05,  # m; map points nearer the camera are not projected
        "near_m": 3.0,  # submaps whose box lies farther than this from the camera are not part of its local map
        # frames with depth: colored ICP against the local map's clouds (frame to model)
        "depth_stride": 4,  # every 4th depth row and column of the frame (a 640x480 frame: ~19k points before thinning)
        "track_scales": (1, 2),  # which scales of a prepared submap cloud (lcd.icp confs: 4, 2, 1 cm) ICP runs at
        "icp_iterations": (8, 4),  # at most, per scale; a step that changes fitness and RMSE by < 1e-4 ends it
        "icp_max_source": 1000,  # frame points a step pairs up (a seeded subset): SUN3D frames 29 ms, as accurate as 1500 at 42 ms
        "icp_relative_change": 1e-4,
        "icp_min_fitness": 0.5,  # a tracked pose needs this share of the frame's cloud within 1.5 voxels of the map ...
        "icp_max_rmse": 0.01,  # ... and at most this inlier RMSE (m)
        "strong_fitness": 0.8,  # a relocalization by registration far from the prior needs this fitness
    },
}

Relocalize = Callable[[Any, np.ndarray, Intrinsics], MapLocalization]  # (encode, image, intrinsics) -> the best candidate's pose
Nearby = Callable[[str, np.ndarray], list[str]]  # (submap id, camera pose (4, 4)) -> submap ids of its map, nearest first


@dataclass
class TrackResult:
    """One frame's answer: ``index`` (0-based, in the session's frame order), ``state`` (one of :data:`STATES`),
    ``pose`` (4, 4) float64 camera-to-world or None, ``num_inliers`` / ``num_matches`` of the pose, ``reason``
    ("ok" or why not), ``submap_id`` (the submap of the last relocalization), ``tracked`` (flow tracks that
    reached the frame), ``matched`` (window matches, 0 when none were made) and ``ms`` (milliseconds of the step)."""

    index: int
    state: str
    pose: np.ndarray | None
    num_inliers: int = 0
    num_matches: int = 0
    reason: str = "ok"
    submap_id: str | None = None
    tracked: int = 0
    matched: int = 0
    ms: float = 0.0
    fitness: float | None = None  # a frame with depth: ICP's (tracked) or the registration's (relocalized) fitness

    def as_dict(self) -> dict:
        return {"index": self.index, "state": self.state, "pose": None if self.pose is None else self.pose.tolist(),
                "num_inliers": self.num_inliers, "num_matches": self.num_matches, "reason": self.reason, "submap_id": self.submap_id,
                "tracked": self.tracked, "matched": self.matched, "ms": round(self.ms, 3), "fitness": self.fitness}  # fmt: skip


@dataclass
class LocalMap:
    """The lifted features of the submaps near the camera: xyz (P, 3) float64 world, descriptors (P, Df) float32,
    ``ids`` of the submaps, ``centre`` (3,) where the camera was when it was assembled."""

    ids: list[str]
    xyz: np.ndarray
    descriptors: np.ndarray
    centre: np.ndarray
    tree: Any = field(default=None, repr=False)  # cKDTree of xyz (relocalization inliers are looked up in it)
    view: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))  # the camera's optical axis (3,) then

    def __len__(self) -> int:
        return len(self.xyz)


def assemble(ids: list[str], load: Callable[[str], MapData], centre: np.ndarray, voxel: float) -> LocalMap:
    """The local map of submaps ``ids``: their lifted features, one per ``voxel`` (the first submap's first)."""
    xyz, desc = [], []
    for sid in ids:
        features = load(sid).features
        if features is not None and len(features):
            xyz.append(np.asarray(features.xyz, np.float64))
            desc.append(np.asarray(features.descriptors, np.float32))
    if not xyz:
        return LocalMap(list(ids), np.zeros((0, 3)), np.zeros((0, 128), np.float32), centre)
    xyz_all, desc_all = np.concatenate(xyz), np.concatenate(desc)
    if voxel > 0:
        _, first = np.unique(np.floor(xyz_all / voxel).astype(np.int64), axis=0, return_index=True)
        keep = np.sort(first)
        xyz_all, desc_all = xyz_all[keep], desc_all[keep]
    return LocalMap(list(ids), xyz_all, desc_all, centre, cKDTree(xyz_all))


def box_distance(bounds: Any, p: np.ndarray) -> float:
    """Distance (m) from a point (3,) to an axis-aligned box ``[[min x, y, z], [max x, y, z]]`` (0 inside it)."""
    lo, hi = np.asarray(bounds, np.float64)
    return float(np.linalg.norm(np.maximum(0.0, np.maximum(lo - p, p - hi))))


def near(records: dict[str, dict], T_wc: np.ndarray, radius: float, turn_weight: float = 0.5) -> list[str]:
    """Ids of the submaps that see what a camera at ``T_wc`` (4, 4) sees, best first. ``records``: id -> {"cameras":
    [[x, y, z, dx, dy, dz], ...] (its keyframes' centres and optical axes), "bounds": box}. A submap with cameras scores
    its nearest keyframe's distance plus ``turn_weight`` m x (1 - cos) of the angle between their optical axes; one
    without (a bare cloud) scores the distance to its box. Those scoring within ``radius`` are returned."""
    p, view = np.asarray(T_wc, np.float64)[:3, 3], np.asarray(T_wc, np.float64)[:3, 2]
    found = []
    for sid, r in records.items():
        cams = r.get("cameras")
        if cams:
            c = np.asarray(cams, np.float64).reshape(-1, 6)
            d = float(np.min(np.linalg.norm(c[:, :3] - p, axis=1) + turn_weight * (1.0 - c[:, 3:] @ view)))
        elif r.get("bounds") is not None:
            d = box_distance(r["bounds"], p)
        else:
            continue
        found.append((d, sid))
    return [sid for d, sid in sorted(found) if d <= radius]


def pose_gap(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Camera-centre distance (m) and rotation angle (deg) between two camera-to-world poses (:func:`lcd.localize.pose_error`)."""
    rot, trans = pose_error(T_a, T_b)
    return trans, rot


def scale_motion(delta: np.ndarray, k: float) -> np.ndarray:
    """A rigid motion (4, 4) taken ``k`` times (fractions too): rotation vector and translation scaled by k."""
    rvec = cv2.Rodrigues(np.ascontiguousarray(delta[:3, :3]))[0] * k
    out = np.eye(4)
    out[:3, :3] = cv2.Rodrigues(rvec)[0]
    out[:3, 3] = delta[:3, 3] * k
    return out


def project_points(T_wc: np.ndarray, xyz: np.ndarray, intr: Intrinsics, min_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) through camera ``T_wc``: pixels (N, 2) float64 (:func:`lcd.geometry.project`, NaN behind the
    camera) and a mask (N,) of those in front (depth > min_depth) whose pixel lies inside the image."""
    uv, z = project(transform(rigid_inverse(T_wc), xyz), intr)
    inside = (z > min_depth) & (uv[:, 0] >= 0) & (uv[:, 0] <= intr.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= intr.height - 1)
    return uv, inside


def window_matches(uv_q: np.ndarray, desc_q: np.ndarray, uv_m: np.ndarray, desc_m: np.ndarray, radius: float,
                   ratio: float | None) -> np.ndarray:  # fmt: skip
    """Guided matching: query keypoints uv_q (K, 2) with desc_q (K, D) against map points projected to uv_m (P, 2)
    with desc_m (P, D), each query keypoint only against the map points within ``radius`` px.

    A query keypoint takes its nearest map point in descriptor space if it passes Lowe's ``ratio`` against the
    second nearest of its window (one candidate passes); a map point chosen by several keypoints keeps the nearest
    (mutual). Returns (M, 2) int64 rows [query index, map index]."""
    if not len(uv_q) or not len(uv_m):
        return np.zeros((0, 2), np.int64)
    lists = cKDTree(uv_m).query_ball_point(uv_q, r=radius)
    counts = np.fromiter((len(x) for x in lists), np.int64, len(lists))
    if not counts.sum():
        return np.zeros((0, 2), np.int64)
    qi = np.repeat(np.arange(len(uv_q)), counts)
    mi = np.concatenate([np.asarray(x, np.int64) for x in lists if x])
    d = np.linalg.norm(desc_q[qi] - desc_m[mi], axis=1)
    # per query keypoint: nearest and second nearest among its window (pairs grouped by qi, in order)
    order = np.lexsort((d, qi))
    qi, mi, d = qi[order], mi[order], d[order]
    starts = np.flatnonzero(np.r_[True, qi[1:] != qi[:-1]])
    best_q, best_m, best_d = qi[starts], mi[starts], d[starts]
    has_second = np.r_[starts[1:], len(qi)] - starts > 1
    second = np.where(has_second, d[np.minimum(starts + 1, len(d) - 1)], np.inf)
    keep = np.ones(len(starts), bool) if ratio is None else best_d < ratio * second
    best_q, best_m, best_d = best_q[keep], best_m[keep], best_d[keep]
    # mutual: one query keypoint per map point, the nearest
    order = np.lexsort((best_d, best_m))
    best_q, best_m = best_q[order], best_m[order]
    first = np.r_[True, best_m[1:] != best_m[:-1]]
    return np.stack([best_q[first], best_m[first]], axis=1).astype(np.int64)


class Tracker:
    """One camera's tracking session (see the module docstring).

    Args:
        intrinsics: the camera's (None: every frame brings its own to :meth:`step`).
        relocalize: ``(encode, image, intrinsics) -> MapLocalization``: retrieval and a pose (the service binds its
            store and settings; :func:`lcd.relocalize.relocalize`); for a frame with depth it is called with
            ``depth=`` (H, W) metres too.
        load: submap id -> :class:`~lcd.relocalize.MapData` (its lifted features make the local map; its cloud, when
            stored, the map frames with depth are tracked against).
        nearby: ``(submap_id, T_wc (4, 4)) -> ids`` of the submaps of the same map that see what a camera there sees,
            best first (:func:`near`; None: the relocalized submap alone).
        conf: overrides of ``confs["default"]``.
        map_cache: where the submaps' prepared clouds are kept (:class:`lcd.rgbd.MapCache`; None: a cache of its own).
    """

    def __init__(self, intrinsics: Intrinsics | None, relocalize: Relocalize, load: Callable[[str], MapData], nearby: Nearby | None = None,
                 conf: dict | None = None, map_cache: MapCache | None = None):  # fmt: skip
        unknown = set(conf or {}) - set(confs["default"])
        if unknown:
            raise ValueError(f"unknown tracking settings {sorted(unknown)}; known: {sorted(confs['default'])}")
        self.conf = {**confs["default"], **(conf or {})}
        self.intrinsics = intrinsics
        self.relocalize_fn, self.load, self.nearby = relocalize, load, nearby
        self.index = -1  # of the last frame stepped
        self.state = "lost"
        self.submap_id: str | None = None
        self.local: LocalMap | None = None
        self._gray: np.ndarray | None = None  # the last frame with a pose
        self._tracks_uv = np.zeros((0, 2), np.float32)  # its inliers: pixels, world points, local-map index (-1: none)
        self._tracks_xyz = np.zeros((0, 3))
        self._tracks_id = np.zeros(0, np.int64)
        self._poses: list[tuple[int, float | None, np.ndarray]] = []  # the last two (index, timestamp, pose)
        self._since_refresh = 0
        self._why: str | None = None  # why tracking failed in this frame (said when relocalization fails too)
        self.map_cache = map_cache if map_cache is not None else MapCache(256 << 20)
        self._cloud_ids: tuple[str, ...] | None = None  # the local map's submaps whose clouds make _cloud_targets
        self._cloud_targets: list[icp.Target] | None = None

    # -- the motion prior ---------------------------------------------------------------
    def prior(self, index: int, timestamp: float | None) -> np.ndarray | None:
        """The constant-velocity prediction of frame ``index`` (4, 4), or None when the last pose is too old."""
        if not self._poses:
            return None
        i1, t1, T1 = self._poses[-1]
        c = self.conf
        if timestamp is not None and t1 is not None:
            if not 0 <= timestamp - t1 <= c["max_prior_gap_s"]:
                return None
        elif index - i1 > c["max_prior_gap_frames"]:
            return None
        if len(self._poses) < 2:
            return T1.copy()
        i0, t0, T0 = self._poses[-2]
        if timestamp is not None and t1 is not None and t0 is not None and t1 > t0:
            k = (timestamp - t1) / (t1 - t0)
        else:
            k = (index - i1) / max(1, i1 - i0)
        return T1 @ scale_motion(rigid_inverse(T0) @ T1, float(np.clip(k, 0.0, 3.0)))

    # -- one frame ----------------------------------------------------------------------
    def step(self, image: np.ndarray, timestamp: float | None = None, encode: Any = None, intrinsics: Intrinsics | None = None,
             index: int | None = None, depth: np.ndarray | None = None) -> TrackResult:  # fmt: skip
        """Track one frame: image (H, W, 3) uint8 RGB at ``timestamp`` seconds (optional); ``encode`` is passed to
        ``relocalize``; ``index`` is the frame's place in the stream (default: the last one + 1; frames dropped
        before this one make a gap); ``depth`` (H, W) metres registered to the image, optional. Returns a
        :class:`TrackResult`; a frame that cannot be tracked is state ``lost``, not an error. Raises InvalidInput on a
        malformed image or depth, or intrinsics that do not fit the image."""
        t_start = time.perf_counter()
        image = checks.image(image)
        intr = intrinsics or self.intrinsics
        h, w = image.shape[:2]
        if intr is None:
            raise checks.InvalidInput("the frame needs intrinsics (the tracker was made without any)")
        if (intr.width, intr.height) != (w, h):
            raise checks.InvalidInput(f"the intrinsics are for a {intr.width}x{intr.height} image, the frame is {w}x{h}")
        if depth is not None:
            depth = check_depth(checks.array(depth, "depth", (h, w), dtype=None, finite=False))
        index = self.index + 1 if index is None else int(index)
        if index <= self.index:
            raise checks.InvalidInput(f"frame index {index} is not after the last one, {self.index}")
        self.index = index
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if self._gray is not None and self._gray.shape != gray.shape:  # a resized stream: nothing to follow by flow
            self._lose()
        prior = self.prior(index, timestamp)
        result = None
        if prior is not None and self.state != "lost":
            if depth is not None and self._clouds(prior):
                result = self._track_depth(image, depth, intr, prior, index)
            elif self._gray is not None:
                result = self._track(image, gray, intr, prior, index)
        if result is None:
            result = self._relocalize(encode, image, gray, intr, prior, index, depth)
        if result.pose is not None:
            self._poses = (self._poses + [(index, timestamp, result.pose)])[-2:]
            if result.state == "relocalized":
                self._poses = self._poses[-1:]  # no velocity across a relocalization
            self._gray = gray
        self.state = result.state
        result.submap_id = self.submap_id
        result.ms = 1000.0 * (time.perf_counter() - t_start)
        return result

    def _track(self, image, gray, intr: Intrinsics, prior: np.ndarray, index: int) -> TrackResult | None:
        """A pose from the prior: flow, window matching when needed, PnP; None when the frame must be relocalized."""
        c = self.conf
        self._update_map(prior)
        uv, xyz, ids = self._flow(gray, intr, prior)
        tracked = len(uv)
        matched = 0
        refreshed = False
        self._since_refresh += 1
        if tracked < c["min_tracked"] or self._since_refresh >= c["refresh_every"]:
            guide, window = prior, c["window_px"]
            if tracked >= c["min_inliers"]:  # the flow's own pose projects the map within a few pixels: a narrow window
                flow_est, _ = self._pose(uv, xyz, intr, prior)
                if flow_est is not None:
                    guide, window = flow_est.T_wc, c["window_refined_px"]
            uv, xyz, ids, matched = self._refresh(image, intr, guide, window, uv, xyz, ids)
            refreshed = True
        est, why = self._pose(uv, xyz, intr, prior)
        if est is None and not refreshed and self.local is not None and len(self.local):
            uv, xyz, ids, matched = self._refresh(image, intr, prior, c["window_px"], uv, xyz, ids)
            est, why = self._pose(uv, xyz, intr, prior)
        if est is None:
            self._why = why
            return None
        self._keep(uv, xyz, ids, est.inliers)
        return TrackResult(index, "tracking", est.T_wc, est.num_inliers, len(uv), "ok", tracked=tracked, matched=matched)

    def _track_depth(self, image, depth, intr: Intrinsics, prior: np.ndarray, index: int) -> TrackResult | None:
        """A pose by colored ICP of the frame's depth cloud against the local map's clouds from the prior; None when
        the frame must be relocalized."""
        c = self.conf
        try:
            cloud = depth_cloud(image, depth, intr, {"depth_stride": c["depth_stride"]})
        except checks.InvalidInput as exc:
            self._why = str(exc)
            return None
        r = icp.icp(cloud, self._cloud_targets, prior, {"iterations": c["icp_iterations"], "max_source": c["icp_max_source"],
                                                        "relative_change": c["icp_relative_change"]})  # fmt: skip
        dt, dr = pose_gap(r.transform, prior)
        if r.fitness < c["icp_min_fitness"] or not r.inlier_rmse <= c["icp_max_rmse"]:
            self._why = f"ICP fitness {r.fitness:.3f} (min {c['icp_min_fitness']}), inlier RMSE {r.inlier_rmse:.4f} m (max {c['icp_max_rmse']})"
            return None
        if dt > c["max_jump_m"] or dr > c["max_jump_deg"]:
            self._why = f"ICP moved {dt:.2f} m / {dr:.1f} deg from the motion prior"
            return None
        self._keep(np.zeros((0, 2), np.float32), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, bool))  # 2D tracks are stale now
        return TrackResult(index, "tracking", r.transform, r.correspondences, int(min(len(cloud), c["icp_max_source"])), "ok", fitness=round(r.fitness, 4))

    def _clouds(self, T_wc: np.ndarray) -> bool:
        """Whether the local map near ``T_wc`` has clouds to track against (assembling it, and its ICP targets, as needed)."""
        self._update_map(T_wc)
        if self.local is None:
            return False
        ids = tuple(self.local.ids)
        if ids != self._cloud_ids:
            prepared = []
            for sid in ids:
                cloud = self.load(sid).cloud
                if cloud is not None and len(cloud):
                    prepared.append(self.map_cache.prepare(cloud))
            scales = self.conf["track_scales"]
            self._cloud_targets = [icp.concat_targets([p.targets[k] for p in prepared]) for k in scales] if prepared else None
            self._cloud_ids = ids
        return self._cloud_targets is not None

    def _relocalize(self, encode, image, gray, intr: Intrinsics, prior: np.ndarray | None, index: int, depth: np.ndarray | None = None) -> TrackResult:
        why_track = self._why
        self._why = None
        loc = self.relocalize_fn(encode, image, intr) if depth is None else self.relocalize_fn(encode, image, intr, depth=depth)
        if not loc.success or loc.pose is None:
            self._lose()
            reason = loc.reason if why_track is None else f"tracking: {why_track}; relocalization: {loc.reason}"
            return TrackResult(index, "lost", None, int(loc.num_inliers), int(loc.num_matches), reason, fitness=getattr(loc, "fitness", None))
        registered = getattr(loc, "method", None) == "registration"
        if prior is not None:
            dt, dr = pose_gap(loc.pose, prior)
            strong = (loc.fitness or 0.0) >= self.conf["strong_fitness"] if registered else loc.num_inliers >= self.conf["strong_inliers"]
            if (dt > self.conf["max_jump_m"] or dr > self.conf["max_jump_deg"]) and not strong:
                self._lose()
                support = (f"fitness {loc.fitness} (< strong_fitness {self.conf['strong_fitness']})" if registered
                           else f"only {loc.num_inliers} inliers (< strong_inliers {self.conf['strong_inliers']})")  # fmt: skip
                return TrackResult(index, "lost", None, int(loc.num_inliers), int(loc.num_matches),
                                   f"relocalized {dt:.2f} m / {dr:.1f} deg from the motion prior with {support}")  # fmt: skip
        self.submap_id = loc.submap_id
        self.local = None
        self._update_map(loc.pose)
        inl = np.asarray(loc.inliers, bool)
        uv = np.asarray(loc.uv, np.float32)[inl]
        xyz = np.asarray(loc.xyz, np.float64)[inl]
        ids = self._map_ids(xyz)
        self._keep(uv, xyz, ids, np.ones(len(uv), bool))
        self._since_refresh = 0
        return TrackResult(index, "relocalized", np.asarray(loc.pose, np.float64), int(loc.num_inliers), int(loc.num_matches), "ok",
                           fitness=loc.fitness if registered else None)  # fmt: skip

    def _lose(self) -> None:
        self._gray = None
        self._poses = []
        self._keep(np.zeros((0, 2), np.float32), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, bool))

    # -- the parts ------------------------------------------------------------------------
    def _update_map(self, T_wc: np.ndarray) -> None:
        """(Re)assemble the local map when there is none or the camera left its radius."""
        if self.submap_id is None:
            return
        here, view = T_wc[:3, 3], T_wc[:3, 2]
        if self.local is not None and np.linalg.norm(here - self.local.centre) <= self.conf["map_radius_m"] and \
                float(view @ self.local.view) >= np.cos(np.radians(self.conf["map_turn_deg"])):  # fmt: skip
            return
        ids = [self.submap_id]
        if self.nearby is not None:
            near_ids = [s for s in self.nearby(self.submap_id, T_wc) if s != self.submap_id]
            ids += near_ids[: self.conf["max_submaps"] - 1]
        self.local = assemble(ids, self.load, here.copy(), self.conf["map_voxel"])
        self.local.view = view.copy()
        self._tracks_id = self._map_ids(self._tracks_xyz)

    def _map_ids(self, xyz: np.ndarray) -> np.ndarray:
        """Local-map index of each world point (N, 3) that is one of its points (within 1 mm), else -1."""
        if self.local is None or self.local.tree is None or not len(xyz):
            return np.full(len(xyz), -1, np.int64)
        d, j = self.local.tree.query(xyz, distance_upper_bound=1e-3)
        return np.where(np.isfinite(d), j, -1).astype(np.int64)

    def _flow(self, gray: np.ndarray, intr: Intrinsics, prior: np.ndarray):
        """The last frame's inliers followed into this one, each starting at its prior projection."""
        if not len(self._tracks_uv):
            return self._tracks_uv, self._tracks_xyz, self._tracks_id
        guess, inside = project_points(prior, self._tracks_xyz, intr, self.conf["min_depth"])
        guess = np.where(inside[:, None], guess, self._tracks_uv).astype(np.float32)
        win = int(self.conf["klt_window"])
        nxt, status, _ = cv2.calcOpticalFlowPyrLK(
            self._gray, gray, self._tracks_uv.reshape(-1, 1, 2), guess.reshape(-1, 1, 2).copy(), winSize=(win, win),
            maxLevel=int(self.conf["klt_levels"]), flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03),
        )  # fmt: skip
        nxt = nxt.reshape(-1, 2)
        ok = status.reshape(-1).astype(bool) & (nxt[:, 0] >= 0) & (nxt[:, 0] <= intr.width - 1) & (nxt[:, 1] >= 0) & (nxt[:, 1] <= intr.height - 1)
        if ok.any() and self.conf["flow_check_px"] > 0:  # forward-backward: a track that does not flow back to where it came from has slid
            back, status_b, _ = cv2.calcOpticalFlowPyrLK(
                gray, self._gray, nxt[ok].reshape(-1, 1, 2).copy(), self._tracks_uv[ok].reshape(-1, 1, 2).copy(), winSize=(win, win),
                maxLevel=int(self.conf["klt_levels"]), flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03),
            )  # fmt: skip
            err = np.linalg.norm(back.reshape(-1, 2) - self._tracks_uv[ok], axis=1)
            ok[np.flatnonzero(ok)] = status_b.reshape(-1).astype(bool) & (err <= self.conf["flow_check_px"])
        return nxt[ok], self._tracks_xyz[ok], self._tracks_id[ok]

    def _refresh(self, image: np.ndarray, intr: Intrinsics, guide: np.ndarray, window: float, uv, xyz, ids):
        """Window matching (``window`` px) of this frame's SIFT against the local map projected through ``guide``
        (4, 4), merged with the flow tracks (a map point both tracked and matched keeps its match), or replacing them
        when there are ``replace_tracks`` matches (flow accumulates drift; fresh matches to the map do not)."""
        self._since_refresh = 0
        local = self.local
        if local is None or not len(local):
            return uv, xyz, ids, 0
        c = self.conf
        proj, inside = project_points(guide, local.xyz, intr, c["min_depth"])
        if not inside.any():
            return uv, xyz, ids, 0
        uv_q, desc = sift_features(image, int(c["sift_features"]), float(c["sift_scale"]))
        if not len(uv_q):
            return uv, xyz, ids, 0
        visible = np.flatnonzero(inside)
        m = window_matches(uv_q, desc.astype(np.float32), proj[visible], local.descriptors[visible], window, c["match_ratio"])
        if not len(m):
            return uv, xyz, ids, 0
        new_ids = visible[m[:, 1]]
        if len(m) >= c["replace_tracks"]:  # enough fresh matches: the flow tracks (which slide, slowly) are dropped
            return uv_q[m[:, 0]].astype(np.float32), local.xyz[new_ids], new_ids, len(m)
        keep_old = ~np.isin(ids, new_ids) | (ids < 0)
        uv = np.concatenate([np.asarray(uv, np.float32)[keep_old], uv_q[m[:, 0]].astype(np.float32)])
        xyz = np.concatenate([xyz[keep_old], local.xyz[new_ids]])
        ids = np.concatenate([ids[keep_old], new_ids])
        return uv, xyz, ids, len(m)

    def _pose(self, uv, xyz, intr: Intrinsics, prior: np.ndarray):
        """PnP + RANSAC on the correspondences, checked against the prior; (estimate, None) or (None, why)."""
        c = self.conf
        if len(uv) < c["min_inliers"]:
            return None, f"{len(uv)} correspondences < min_inliers {c['min_inliers']}"
        est = estimate_pose(np.asarray(uv, np.float64), np.asarray(xyz, np.float64), intr, reprojection_px=c["reprojection_px"],
                            iterations=int(c["iterations"]), min_inliers=int(c["min_inliers"]))  # fmt: skip
        if not est.success:
            return None, est.reason
        dt, dr = pose_gap(est.T_wc, prior)
        if (dt > c["max_jump_m"] or dr > c["max_jump_deg"]) and est.num_inliers < c["strong_inliers"]:
            return None, f"the pose jumps {dt:.2f} m / {dr:.1f} deg from the motion prior with only {est.num_inliers} inliers"
        return est, None

    def _keep(self, uv, xyz, ids, inliers) -> None:
        """The inliers become the next frame's flow tracks (at most ``max_tracks``, the window matches first)."""
        inliers = np.asarray(inliers, bool)
        uv, xyz, ids = np.asarray(uv, np.float32)[inliers], np.asarray(xyz, np.float64)[inliers], np.asarray(ids, np.int64)[inliers]
        n = int(self.conf["max_tracks"])
        if len(uv) > n:
            uv, xyz, ids = uv[-n:], xyz[-n:], ids[-n:]
        self._tracks_uv, self._tracks_xyz, self._tracks_id = np.ascontiguousarray(uv), xyz, ids

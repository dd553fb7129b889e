"""An RGB-D frame localized by registering its own depth cloud to a submap's cloud: 3D-3D, then colored ICP.

The route for maps without images (a LiDAR scan, a mesh, a fused cloud) when the query carries depth:

1. **query cloud** (:func:`depth_cloud`): the frame's valid depth (every ``depth_stride``-th pixel, up to
   ``max_depth``) back-projected with its intrinsics into camera axes, coloured by the image, thinned to
   ``cloud_voxel``;
2. **hypotheses**: keypoints on a ``keypoint_voxel`` grid of the query cloud, described two ways, and matched to the
   submap's:
   - LCD 3D descriptors (the point encoder, patches in camera axes; at most ``lcd_keypoints``) against the submap's
     stored LCD descriptors (its voxel grid, in its axes);
   - FPFH (:func:`lcd.registration.fpfh_features`, rotation invariant) against the submap cloud's FPFH on the same grid;
   each match set gives a rigid RANSAC pose (:func:`lcd.registration.ransac`);
3. **refinement and verification**: colored ICP (:mod:`lcd.icp`, Park et al. 2017) from each hypothesis, coarse to
   fine; each refined pose is checked, and the one with the best fitness among those that pass wins: ICP's fitness
   at least ``min_fitness``, its inlier RMSE at most ``max_rmse``, at most ``max_free_space`` of the map in view in
   front of the measured depth (:func:`free_space`), and the paired points' intensities correlated by
   ``min_colour_correlation`` (the thresholds are stated in every answer; a failure names the check).

The query cloud is in camera axes, so the registration's transform is the camera-to-world pose. A submap's side
(:class:`MapCloud`: ICP targets per scale, FPFH keypoints) is prepared once from its stored cloud and can be cached
by the caller (:class:`MapCache`); :class:`lcd.track.Tracker` reuses it to follow a camera with depth from a motion prior
(frame to model).
Numpy and scipy only.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np
from scipy.ndimage import minimum_filter

from lcd import checks, icp
from lcd.bundle import ModelSpec
from lcd.describe import Encode, describe_cloud
from lcd.geometry import Intrinsics, backproject_pixels
from lcd.matching import match_descriptors
from lcd.patches import voxel_mean
from lcd.registration import fpfh_features, ransac

confs = {
    "default": {
        "depth_stride": 2,  # every 2nd depth row and column (a 640x480 frame: ~77k pixels before thinning)
        "min_depth": 0.1,  # metres
        "max_depth": 4.0,  # metres, as the map builder's
        "cloud_voxel": 0.01,  # the query cloud and a submap's stored registration cloud (the finest ICP scale)
        "keypoint_voxel": 0.05,  # keypoints of both hypothesis sources (Open3D's global-registration voxel)
        "lcd_keypoints": 128,  # LCD patches of the query at most (a seeded subset of the grid): ~3 ms each on 2 cores
        "normal_radius": 0.10,
        "fpfh_radius": 0.25,
        "lcd_threshold": 0.10,  # RANSAC inlier distance of LCD matches: the submap's LCD grid is 0.15 m
        "fpfh_threshold": 0.075,
        "ransac_iterations": 20_000,
        "min_ransac_inliers": 6,  # a hypothesis with fewer is not refined
        "sources": ("lcd", "fpfh"),  # the hypothesis sources tried, in this order
        "min_points": 200,  # a query cloud with fewer valid points is refused
        # a pose is reported when ICP's fitness (the share of the query cloud within 1.5 cm of the map) reaches
        # min_fitness, its inlier RMSE stays within max_rmse, at most max_free_space of the map points it puts in
        # view lie in front of what the frame measured (:func:`free_space`), and the paired points' intensities
        # correlate by min_colour_correlation. Measured on 137 registrations of 24 held-out frames of three rooms
        # against their six best submaps: wrong poses reached fitness 0.45, never 0.5, with free space 0.12 and more;
        # right ones 0.55-0.98 (two partial overlaps 0.21-0.23), free space at most 0.12, colour correlation 0.89 and
        # more (0.71 partial). A pose slid 0.3 m along the synthetic room's walls kept fitness 0.73 and free space
        # 0.08, and lost its colour (0.32; right: 0.87-0.90). The inlier RMSE did not separate them (wrong 0.005-0.010);
        # the far, noisy depth of SUN3D fragment-1 (median 3.6 m) gives right poses 0.009-0.0095: the bound is loose
        "min_fitness": 0.5,
        "max_rmse": 0.012,
        "max_free_space": 0.15,
        "min_colour_correlation": 0.6,
        "icp": icp.confs["default"],
    },
}


def _conf(conf: dict | None) -> dict:
    return {**confs["default"], **(conf or {})}


def check_depth(depth: np.ndarray, name: str = "depth") -> np.ndarray:
    """A query's depth (H, W) metres, checked: finite, none negative, some pixel > 0. Raises InvalidInput naming ``name``."""
    depth = np.asarray(depth)
    if not np.isfinite(depth).all():
        raise checks.InvalidInput(f"{name} has NaN or infinite values (0 means no measurement)")
    if (depth < 0).any():
        raise checks.InvalidInput(f"{name} has negative values (metres; 0 means no measurement)")
    if not (depth > 0).any():
        raise checks.InvalidInput(f"{name} has no pixel > 0: all zeros (no depth measured), or a depth_scale far too large")
    return depth


def depth_cloud(image: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, conf: dict | None = None) -> np.ndarray:
    """The frame's coloured cloud in camera axes: (M, 6) float64, xyz metres + rgb in [0, 1], thinned to ``cloud_voxel``.

    image (H, W, 3) uint8 and depth (H, W) float metres (0 = none) of the same size; pixels outside
    [``min_depth``, ``max_depth``] are dropped. Raises InvalidInput when the sizes differ or fewer than
    ``min_points`` pixels have depth.
    """
    c = _conf(conf)
    image, depth = np.asarray(image), np.asarray(depth)
    if depth.shape != image.shape[:2]:
        raise checks.InvalidInput(f"depth must have the image's size {image.shape[:2]}, got {depth.shape}")
    s = int(c["depth_stride"])
    z = depth[::s, ::s]
    ok = np.isfinite(z) & (z >= c["min_depth"]) & (z <= c["max_depth"])
    if int(ok.sum()) < c["min_points"]:
        raise checks.InvalidInput(
            f"depth has {int(ok.sum())} valid pixels (every {s}th, {c['min_depth']}-{c['max_depth']} m), fewer than {c['min_points']}: "
            "an all-zero depth, or a wrong depth_scale?"
        )
    v, u = np.nonzero(ok)  # only the strided pixels are lifted
    pts = backproject_pixels(np.stack([u * s, v * s], axis=1), z[ok], intrinsics)
    cloud = np.concatenate([pts, image[::s, ::s][ok].astype(np.float64) / 255.0], axis=1)
    return voxel_mean(cloud, c["cloud_voxel"])


def free_space(depth: np.ndarray, intrinsics: Intrinsics, T_wc: np.ndarray, points: np.ndarray, margin: float = 0.05,
               relative: float = 0.03) -> tuple[float, int]:
    """How much of a map lies where a posed depth frame saw empty space: the share of map ``points`` (N, 3) world that
    project into the frame (``T_wc`` camera-to-world) with valid depth there and lie in front of the measured surface by
    more than ``margin`` + ``relative`` x depth, among those either in front or on it (within the same tolerance).

    A right pose leaves almost none in front (the camera would have seen them); a pose that slides a frame along a
    wall, or into another room, puts map surfaces between the camera and what it measured. Returns (share, counted
    points); (0.0, 0) when no point projects onto measured depth.
    """
    # the nearest valid depth of each pixel's 5x5 neighbourhood: a map point on an object's edge that lands on a
    # background pixel (mixed pixels, a little pose error) is not counted in front of it
    near_depth = minimum_filter(np.where(depth > 0, depth, np.inf), size=5, mode="nearest")
    depth = np.where(np.isfinite(near_depth), near_depth, 0.0)
    R, t = T_wc[:3, :3], T_wc[:3, 3]
    cam = (np.asarray(points, np.float64) - t) @ R
    z = cam[:, 2]
    front = z > 0.05
    cam, z = cam[front], z[front]
    u = np.floor(intrinsics.fx * cam[:, 0] / z + intrinsics.cx + 0.5).astype(np.int64)
    v = np.floor(intrinsics.fy * cam[:, 1] / z + intrinsics.cy + 0.5).astype(np.int64)
    h, w = depth.shape
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    d = np.zeros(len(z))
    d[inside] = depth[v[inside], u[inside]]
    seen = inside & (d > 0)
    tol = margin + relative * d
    before = seen & (z < d - tol)
    on = seen & (np.abs(z - d) <= tol)
    counted = int(before.sum() + on.sum())
    return (float(before.sum()) / counted if counted else 0.0), counted


def _grid(cloud: np.ndarray, voxel: float, normal_radius: float, fpfh_radius: float, viewpoint: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    kp = voxel_mean(cloud[:, :3], voxel)
    return kp, fpfh_features(kp, radius=fpfh_radius, normal_radius=normal_radius, viewpoint=viewpoint)


@dataclass
class MapCloud:
    """A submap's side of a registration, prepared once from its cloud (:func:`prepare_map`): ICP ``targets``
    (coarse to fine), FPFH ``keypoints`` (K, 3) and ``fpfh`` (K, 33)."""

    targets: list[icp.Target]
    keypoints: np.ndarray
    fpfh: np.ndarray

    @property
    def nbytes(self) -> int:
        return int(sum(t.points.nbytes * 3 + t.intensity.nbytes for t in self.targets) + self.keypoints.nbytes + self.fpfh.nbytes)


def prepare_map(cloud: np.ndarray, conf: dict | None = None) -> MapCloud:
    """:class:`MapCloud` of a submap's (M, 6) world cloud (its stored registration cloud)."""
    c = _conf(conf)
    cloud = np.asarray(cloud, np.float64)
    targets = icp.prepare_targets(cloud, c["icp"]["scales"], c["icp"]["normal_nn"])
    # normals of a fused cloud have no single viewpoint; FPFH's angle features are sign-invariant enough for matching
    kp, f = _grid(cloud, c["keypoint_voxel"], c["normal_radius"], c["fpfh_radius"], cloud[:, :3].mean(0) + [0.0, 0.0, 10.0])
    return MapCloud(targets, kp, f)


class RGBDQuery:
    """A depth frame's side of a registration, computed on first use and shared by every candidate: the cloud,
    the keypoint grid with its FPFH, and LCD 3D descriptors of (at most ``lcd_keypoints`` of) the keypoints."""

    def __init__(self, encode: Encode, spec: ModelSpec, image: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, conf: dict | None = None,
                 seed: int = 0):  # fmt: skip
        self.encode, self.spec, self.conf, self.seed = encode, spec, _conf(conf), int(seed)
        self.cloud = depth_cloud(image, depth, intrinsics, self.conf)
        self.depth, self.intrinsics = np.asarray(depth), intrinsics
        self._fpfh: tuple[np.ndarray, np.ndarray] | None = None
        self._lcd: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def fpfh(self) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints (K, 3) camera axes and their FPFH (K, 33)."""
        if self._fpfh is None:
            c = self.conf
            self._fpfh = _grid(self.cloud, c["keypoint_voxel"], c["normal_radius"], c["fpfh_radius"], np.zeros(3))
        return self._fpfh

    @property
    def lcd(self) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints (L, 3) camera axes and their LCD descriptors (L, D) (valid patches only, L <= lcd_keypoints)."""
        if self._lcd is None:
            kp = self.fpfh[0]
            n = int(self.conf["lcd_keypoints"])
            if len(kp) > n:
                kp = kp[np.sort(np.random.default_rng(self.seed).choice(len(kp), n, replace=False))]
            if len(kp):
                desc, kp32, valid = describe_cloud(self.encode, self.spec, self.cloud.astype(np.float32), keypoints=kp, seed=self.seed)
                self._lcd = (kp32[valid].astype(np.float64), desc[valid])
            else:
                self._lcd = (np.zeros((0, 3)), np.zeros((0, self.spec.descriptor_dim), np.float32))
        return self._lcd


@dataclass
class Registration:
    """The outcome against one submap. success: a pose passed ``min_fitness`` and ``max_rmse``; pose (4, 4) camera-to-world
    (the best hypothesis's even on failure, None when none could be refined); fitness / inlier_rmse of ICP; source:
    which hypothesis won ("lcd" or "fpfh"); matches / inliers: its descriptor matches and RANSAC inliers; hypotheses:
    every source's {matches, inliers, fitness, inlier_rmse}."""

    success: bool
    reason: str
    pose: np.ndarray | None
    fitness: float
    inlier_rmse: float | None
    source: str | None
    num_matches: int
    num_inliers: int
    hypotheses: dict = field(default_factory=dict)
    free_space: float | None = None


def _hypotheses(query: RGBDQuery, map_kp_lcd: np.ndarray, map_desc: np.ndarray, prepared: MapCloud, seed: int):
    c = query.conf
    for name in c["sources"]:
        if name == "lcd":
            (kp, desc), (map_kp, map_desc), th = query.lcd, (map_kp_lcd, map_desc), c["lcd_threshold"]
        elif name == "fpfh":
            (kp, desc), (map_kp, map_desc), th = query.fpfh, (prepared.keypoints, prepared.fpfh), c["fpfh_threshold"]
        else:
            raise ValueError(f"unknown hypothesis source {name!r} (lcd, fpfh)")
        if len(kp) < 3 or len(map_desc) < 3:
            yield name, 0, None
            continue
        m, _ = match_descriptors(desc, map_desc, mutual=False)
        yield name, len(m), ransac(kp[m[:, 0]], np.asarray(map_kp, np.float64)[m[:, 1]], th, c["ransac_iterations"], seed=seed)


def register(query: RGBDQuery, descriptors: np.ndarray, xyz: np.ndarray, prepared: MapCloud, seed: int = 0) -> Registration:
    """The pose of the query frame in a submap: LCD and FPFH hypotheses, colored ICP from each, verified (fitness,
    inlier RMSE, :func:`free_space`); the verified one with the best fitness wins.

    descriptors (P, D) / xyz (P, 3): the submap's stored LCD descriptors and where; prepared: its :class:`MapCloud`.
    Never raises on a frame that does not register: success False with the reason (that of the best-fitting
    hypothesis when none passes), and ``pose`` that hypothesis's.
    """
    c = query.conf
    view = prepared.targets[min(1, len(prepared.targets) - 1)].points  # the map at 2 cm: enough to see what lies in view
    passed, failed = [], []
    tried: dict[str, dict] = {}
    for name, matches, r in _hypotheses(query, xyz, descriptors, prepared, seed):
        inl = 0 if r is None else r.num_inliers
        tried[name] = {"matches": int(matches), "inliers": int(inl)}
        if r is None or inl < c["min_ransac_inliers"]:
            continue
        fit = icp.icp(query.cloud, prepared.targets, r.transform, c["icp"], seed=seed)
        rmse = float(fit.inlier_rmse) if np.isfinite(fit.inlier_rmse) else None
        fs, _ = free_space(query.depth, query.intrinsics, fit.transform, view)
        tried[name].update(fitness=round(fit.fitness, 4), inlier_rmse=None if rmse is None else round(rmse, 5), free_space=round(fs, 4),
                           colour_correlation=round(fit.colour_correlation, 4))
        if fit.fitness < c["min_fitness"]:
            why = f"fitness {fit.fitness:.3f} < min_fitness {c['min_fitness']}"
        elif rmse is None or rmse > c["max_rmse"]:
            why = f"inlier RMSE {rmse} m > max_rmse {c['max_rmse']}"
        elif fs > c["max_free_space"]:
            why = f"{fs:.2f} of the map in view lies in front of the measured depth (> max_free_space {c['max_free_space']})"
        elif fit.colour_correlation < c["min_colour_correlation"]:
            why = f"colour correlation {fit.colour_correlation:.2f} < min_colour_correlation {c['min_colour_correlation']} (slid along a surface?)"
        else:
            why = None
        (passed if why is None else failed).append((fit.fitness, name, matches, inl, fit, rmse, fs, why))
    if not passed and not failed:
        why = ", ".join(f"{k} {v['inliers']} of {v['matches']} matches" for k, v in tried.items())
        return Registration(False, f"no hypothesis reached {c['min_ransac_inliers']} RANSAC inliers ({why})", None, 0.0, None, None,
                            max([v["matches"] for v in tried.values()] or [0]), 0, tried)  # fmt: skip
    ok = bool(passed)
    _, name, matches, inl, fit, rmse, fs, why = max(passed or failed, key=lambda x: x[0])
    reason = "ok" if ok else f"the best registration ({name}) has {why}"
    return Registration(ok, reason, fit.transform, float(fit.fitness), rmse, name, int(matches), int(inl), tried, fs)


class MapCache:
    """Prepared :class:`MapCloud` s kept in memory, least recently used evicted beyond ``max_bytes``; keyed by the cloud's
    content (a replaced submap prepares afresh). Thread-safe; ``max_bytes`` 0 keeps nothing."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self._items: "OrderedDict[bytes, MapCloud]" = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = self.misses = self.evictions = 0

    def prepare(self, cloud: np.ndarray, conf: dict | None = None) -> MapCloud:
        c = _conf(conf)
        key = hashlib.blake2b(np.ascontiguousarray(cloud).tobytes(), digest_size=16,
                              person=repr((c["icp"]["scales"], c["keypoint_voxel"], c["fpfh_radius"], c["normal_radius"])).encode()[:16]).digest()  # fmt: skip
        with self._lock:
            hit = self._items.get(key)
            if hit is not None:
                self._items.move_to_end(key)
                self.hits += 1
                return hit
            self.misses += 1
        prepared = prepare_map(cloud, conf)
        with self._lock:
            if key not in self._items and prepared.nbytes <= self.max_bytes:
                self._items[key] = prepared
                self._bytes += prepared.nbytes
                while self._bytes > self.max_bytes and self._items:
                    _, old = self._items.popitem(last=False)
                    self._bytes -= old.nbytes
                    self.evictions += 1
        return prepared

    def warm(self, clouds: Iterable[Callable[[], np.ndarray | None]], conf: dict | None = None, stop: Callable[[], bool] = lambda: False) -> int:
        """Prepare the clouds the loaders give, in their order, until the cache is full (its first eviction) or ``stop()``
        says so; a loader may give None (nothing to prepare). Returns how many were prepared. The service runs it after
        a start, newest submaps first, so that the first RGB-D query against a submap does not pay for it (1-5 s for a
        large one)."""
        done = 0
        for load in clouds:
            if stop() or self.evictions:
                break
            cloud = load()
            if cloud is not None:
                self.prepare(cloud, conf)
                done += 1
        return done

    def __len__(self) -> int:
        return len(self._items)

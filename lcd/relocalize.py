"""Where was this photo taken? Retrieval of candidate submaps, then a pose against each, the best kept.

Hierarchical localization (the design of hloc, Sarlin et al. 2019) over a store of submaps:

1. **retrieval** (:func:`retrieve`): the photo's LCD 2D descriptors on a regular grid
   (:func:`lcd.describe.describe_grid`) -> the caller's ``search`` (the store's VLAD index)
   -> the top ``k`` submaps, best first;
2. **pose per candidate** (:func:`localize_in_map`): with ``method="features"`` the
   photo's SIFT keypoints and descriptors are matched to the candidate's lifted keyframe
   features (:class:`lcd.maps.LiftedFeatures`; mutual nearest neighbours with Lowe's
   ``feature_ratio``); with ``"lcd"`` its LCD 2D descriptors are matched to the candidate's
   LCD 3D descriptors (the image-less case: LiDAR scans, meshes, fused clouds). Then PnP +
   RANSAC (:func:`lcd.localize.estimate_pose`). With ``"registration"`` (a query with depth)
   the frame's own depth cloud is registered to the candidate's stored cloud: LCD 3D and
   FPFH hypotheses, then colored ICP, verified (fitness, inlier RMSE, free space, colour; :mod:`lcd.rgbd`).
   ``"auto"`` takes features where the candidate has them; elsewhere registration when the
   query has depth and the candidate a cloud, else LCD;
3. the answer is the best candidate: a success before a failure, PnP poses (by inliers)
   before registrations (by fitness); every candidate's outcome is reported, so a client
   can see why a photo failed.

A query with depth can also be retrieved by its cloud (``retrieval="cloud"``: the VLAD of its
LCD 3D descriptors, the same domain as the submaps') or by both (``"fused"``: reciprocal-rank
fusion of the two rankings).

The query's SIFT and LCD descriptors are computed once, for all candidates. The service
(``POST /localize``) and ``lcd eval localization`` run these functions; only where the
submaps come from differs (the store, or maps the evaluation builds in memory).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from lcd import checks
from lcd.bundle import ModelSpec
from lcd.describe import Encode, describe_grid, describe_map
from lcd.geometry import Intrinsics
from lcd.localize import ImageLocalization, detect_keypoints, localize, sift_features
from lcd.maps import LiftedFeatures
from lcd.patches import footprint_px, voxel_mean
from lcd.rgbd import MapCache, MapCloud, Registration, RGBDQuery, prepare_map, register
from lcd.rgbd import confs as rgbd_confs

METHODS = ("auto", "features", "lcd", "registration")
RETRIEVALS = ("image", "cloud", "fused")
RRF_K = 10  # reciprocal-rank fusion: score 1 / (RRF_K + rank) summed over the two rankings
DEFAULT_PATCH_PX = 64  # the LCD footprint of a query without depth against a map of unknown depth
# A query without depth is described at these multiples of its footprint, all matched at once (mutual nearest
# neighbours pick the scale per map point): the real depth of a keypoint is not the map's nominal one.
DEFAULT_SCALES = (0.7, 1.0, 1.4)
MAX_SCALES = 5
# The sides (px) of a retrieval's grid patches (lcd.describe.grid_scales: 96 px every 32, 192 every 48, 256 every 64;
# 288 patches of a 640 x 480 photo against 234 for 64 px alone). A 2D patch learned the footprint of a 0.15 m cube: 64 px
# is that cube at about 2.7 m (f = 585), 96 px at 1.8 m, 192 px at 0.9 m, 256 px at 0.7 m. 64 px alone missed the
# close-range APC desk (recall@1 0.20 there, 0.72 over it and two SUN3D fragments); these three sides: 0.96, the right
# room for every photo (docs/guides/place-recognition.md has the study and its commands).
SEARCH_PATCH_PX = (96, 192, 256)


@dataclass
class MapData:
    """What a submap offers a localization: LCD descriptors (P, D) float32 at xyz (P, 3) float32 world
    metres, and its lifted keyframe features (None for a submap added as a bare cloud)."""

    descriptors: np.ndarray
    xyz: np.ndarray
    features: LiftedFeatures | None = None
    nominal_depth: float | None = None  # metres (keyframe submaps): the LCD footprint of a query without depth
    cloud: np.ndarray | None = field(default=None, repr=False)  # (N, 6) world cloud for registration (None: not stored)
    prepared: MapCloud | None = field(default=None, repr=False)  # its registration side, when a cache holds it

    def registration(self, conf: dict | None = None, cache: MapCache | None = None) -> MapCloud | None:
        """The :class:`lcd.rgbd.MapCloud` of the stored cloud, prepared on first use or taken from ``cache`` (None without a cloud)."""
        if self.prepared is None and self.cloud is not None and len(self.cloud):
            self.prepared = cache.prepare(self.cloud, conf) if cache is not None else prepare_map(self.cloud, conf)
        return self.prepared


@dataclass
class Candidate:
    """The outcome of one candidate submap: its retrieval score (None when the caller named it), the method
    used, success / reason, matches and inliers, and the pose (4, 4) camera-to-world or None."""

    submap_id: str
    score: float | None
    method: str
    success: bool
    reason: str
    num_matches: int
    num_inliers: int
    pose: np.ndarray | None = field(default=None, repr=False)
    fitness: float | None = None  # registration: ICP fitness and inlier RMSE (metres) of the best hypothesis
    inlier_rmse: float | None = None

    def as_dict(self) -> dict:
        return {"submap_id": self.submap_id, "score": self.score, "method": self.method, "success": self.success, "reason": self.reason,
                "num_matches": self.num_matches, "num_inliers": self.num_inliers, "fitness": self.fitness, "inlier_rmse": self.inlier_rmse}  # fmt: skip


@dataclass
class MapLocalization(ImageLocalization):
    """:class:`lcd.localize.ImageLocalization` of the chosen candidate, plus ``submap_id`` and ``method`` (that
    candidate's, None when no candidate could be tried) and every candidate's outcome, best first. A registration
    also gives its ``fitness``, ``inlier_rmse`` and the ``thresholds`` it was judged by ({min_fitness, max_rmse,
    max_free_space, min_colour_correlation})."""

    submap_id: str | None = None
    method: str | None = None
    candidates: list[Candidate] = field(default_factory=list)
    fitness: float | None = None
    inlier_rmse: float | None = None
    thresholds: dict | None = None


def retrieve(encode: Encode, spec: ModelSpec, image: np.ndarray, search: Callable[[np.ndarray, int], list[dict]], k: int,
             grid_step: int = 32, patch_size: int | Sequence[int] = SEARCH_PATCH_PX) -> list[tuple[str, float]]:  # fmt: skip
    """The ``k`` submaps most like the image, best first: ``[(submap_id, score)]``.

    search(descriptors (L, D), k) -> [{"id", "score", ...}] is the store's search (VLAD + inner product).
    """
    descriptors = describe_grid(encode, spec, image, grid_step, patch_size)
    return [(str(h["id"]), float(h["score"])) for h in search(descriptors, k)]


class _Query:
    """The photo's descriptors, computed on first use: SIFT (uv, desc), and LCD (uv, desc) per 2D footprint."""

    def __init__(self, encode, spec, image, intrinsics, max_keypoints, patch_size, depth, fallback_px=DEFAULT_PATCH_PX, scales=DEFAULT_SCALES,
                 sift_scale: float = 1.0):  # fmt: skip
        self.encode, self.spec, self.image, self.intrinsics, self.sift_scale = encode, spec, image, intrinsics, float(sift_scale)
        self.max_keypoints, self.patch_size, self.depth, self.fallback_px = max_keypoints, patch_size, depth, int(fallback_px)
        self.scales = tuple(scales)
        self._sift: tuple[np.ndarray, np.ndarray] | None = None
        self._lcd: dict[int | None, tuple[np.ndarray, np.ndarray]] = {}
        self._rgbd: RGBDQuery | None = None
        self.registration: dict | None = None
        self.cache: MapCache | None = None
        self.seed = 0

    @property
    def rgbd(self) -> RGBDQuery:
        """The depth frame's registration side (:class:`lcd.rgbd.RGBDQuery`); InvalidInput without usable depth."""
        if self._rgbd is None:
            if self.depth is None:
                raise checks.InvalidInput("method registration needs the query's depth (with its intrinsics)")
            self._rgbd = RGBDQuery(self.encode, self.spec, self.image, self.depth, self.intrinsics, self.registration, self.seed)
        return self._rgbd

    @property
    def sift(self) -> tuple[np.ndarray, np.ndarray]:
        if self._sift is None:
            self._sift = sift_features(self.image, self.max_keypoints, self.sift_scale)
        return self._sift

    def footprint(self, data: "MapData") -> int | None:
        """The 2D patch side for a candidate: the query's depth decides when given; else the request's fixed size; else
        the training footprint at the candidate's nominal depth; else 64 px."""
        if self.depth is not None:
            return None
        if self.patch_size is not None:
            return int(self.patch_size)
        if data.nominal_depth:
            return max(8, min(footprint_px(self.intrinsics, data.nominal_depth, self.spec.radius), min(self.intrinsics.width, self.intrinsics.height) // 2))
        return self.fallback_px

    def lcd(self, patch_size: int | None) -> tuple[np.ndarray, np.ndarray]:
        if patch_size not in self._lcd:
            self._lcd[patch_size] = lcd_query(self.encode, self.spec, self.image, self.intrinsics, self.max_keypoints, patch_size, self.depth, self.scales)
        return self._lcd[patch_size]


def check_map_source(submap_id: str | None, cloud: object | None, axes: object | None, candidates: int | None,
                     method: str, depth: object | None, patch_size: int | None) -> str:
    """Which map a localization request names, checked: "submap" (a stored id), "cloud" (a given cloud) or
    "retrieve" (neither: the best submaps of the store by VLAD).

    Raises InvalidInput, naming the inputs, for combinations that do not go together: depth with patch_size,
    submap_id with cloud, candidates without retrieval, axes without a cloud, method "features" with a cloud.
    """
    if depth is not None and patch_size is not None:
        raise checks.InvalidInput("give depth or patch_size for the 2D patch footprint, not both")
    if submap_id is not None and cloud is not None:
        raise checks.InvalidInput("give at most one of submap_id or cloud (neither: the best submaps of the store are retrieved)")
    if candidates is not None and (submap_id is not None or cloud is not None):
        raise checks.InvalidInput("candidates go with retrieval: not with submap_id or cloud")
    if submap_id is not None:
        if axes is not None:
            raise checks.InvalidInput("axes go with a cloud; a stored submap keeps the axes it was added with")
        return "submap"
    if cloud is None:
        if axes is not None:
            raise checks.InvalidInput("axes go with a cloud")
        return "retrieve"
    if method == "features":
        raise checks.InvalidInput("a cloud has no keyframe features: use method lcd or auto with a cloud, or store keyframes (lcd map build)")
    return "cloud"


def check_scales(scales) -> tuple[float, ...]:
    """Footprint scales of a query without depth: 1 to :data:`MAX_SCALES` distinct numbers in [0.25, 4]."""
    try:
        out = tuple(float(x) for x in scales)
    except (TypeError, ValueError):
        raise checks.InvalidInput(f"scales must be a list of numbers, got {scales!r}") from None
    if not 1 <= len(out) <= MAX_SCALES or len(set(out)) != len(out) or not all(0.25 <= x <= 4.0 for x in out):
        raise checks.InvalidInput(f"scales must be 1 to {MAX_SCALES} distinct numbers in [0.25, 4], got {list(out)}")
    return out


def describe_at_scales(encode: Encode, spec: ModelSpec, image: np.ndarray, uv: np.ndarray, patch_size: int,
                       scales: tuple[float, ...] = DEFAULT_SCALES) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """2D descriptors of keypoints uv (K, 2) at footprints ``patch_size`` x each scale (at least 8 px), stacked.

    Returns uv (M, 2) float32 and descriptors (M, D) float32, M <= K x len(scales): one row per keypoint and scale
    whose patch fits the image, scale by scale. Matched at once against a map, the mutual nearest neighbours choose
    each map point's scale (:func:`lcd.localize.match_2d3d`)."""
    from lcd.describe import describe_image

    uv = np.asarray(uv, np.float32).reshape(-1, 2)
    if not len(uv):  # no keypoint at all (a footprint wider than the image leaves none inside it)
        return uv, np.zeros((0, spec.descriptor_dim), np.float32)
    sizes = list(dict.fromkeys(max(8, int(round(patch_size * s))) for s in scales))
    rows, descs = [], []
    for px in sizes:
        desc, valid = describe_image(encode, spec, image, uv, patch_size=px)
        rows.append(uv[valid])
        descs.append(desc[valid])
    return np.concatenate(rows), np.concatenate(descs)


def lcd_query(encode: Encode, spec: ModelSpec, image: np.ndarray, intrinsics: Intrinsics, max_keypoints: int = 1024,
              patch_size: int | None = 64, depth: np.ndarray | None = None,
              scales: tuple[float, ...] = DEFAULT_SCALES) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The LCD side of a query photo: SIFT locations (half a patch from the border without depth) and their 2D
    descriptors: at a ``patch_size`` px footprint times each of ``scales`` (:func:`describe_at_scales`), or the
    cube at each keypoint's ``depth`` (scales unused).
    Returns uv (M, 2) float32 and descriptors (M, D) float32 of the patches that could be cut (M <= keypoints x scales)."""
    from lcd.describe import describe_image

    margin = int(patch_size) // 2 if depth is None else 0
    uv = np.asarray(detect_keypoints(image, max_keypoints=max_keypoints, margin_px=margin), np.float32).reshape(-1, 2)
    if not len(uv):
        return uv, np.zeros((0, spec.descriptor_dim), np.float32)
    if depth is None:
        return describe_at_scales(encode, spec, image, uv, int(patch_size), scales)
    desc, valid = describe_image(encode, spec, image, uv, depth=depth, intrinsics=intrinsics)
    return uv[valid], desc[valid]


def _method_for(method: str, data: MapData, has_depth: bool) -> str:
    if method == "auto":
        if data.features is not None and len(data.features):
            return "features"
        return "registration" if has_depth and data.cloud is not None and len(data.cloud) else "lcd"
    return method


def _rank(outcomes: list[tuple[Candidate, ImageLocalization | None]]) -> list[int]:
    """Best first: a success before a failure, PnP poses (more inliers first) before registrations (higher fitness
    first); ties keep retrieval order."""
    def key(i):
        c = outcomes[i][0]
        reg = c.method == "registration"
        return (not c.success, reg, -(c.fitness or 0.0) if reg else -c.num_inliers, i)

    return sorted(range(len(outcomes)), key=key)


def _enough(c: Candidate, enough_inliers: int | None, enough_fitness: float | None) -> str | None:
    if not c.success:
        return None
    if c.method == "registration":
        if enough_fitness is not None and c.fitness is not None and c.fitness >= enough_fitness:
            return f"a registration with fitness {c.fitness:.3f} >= enough_fitness {enough_fitness}"
    elif enough_inliers is not None and c.num_inliers >= enough_inliers:
        return f"a pose with {c.num_inliers} >= enough_inliers {enough_inliers} inliers"
    return None


def _registered(query: "_Query", submap_id: str, score: float | None, data: MapData) -> tuple[Candidate, ImageLocalization | None]:
    """One candidate by registration of the query's depth cloud to the submap's stored cloud."""
    prepared = data.registration(query.registration, query.cache)
    if prepared is None:
        why = "the submap stores no cloud to register to (stored before registration existed: add it again)"
        return Candidate(submap_id, score, "registration", False, why, 0, 0), None
    reg: Registration = register(query.rgbd, data.descriptors, data.xyz, prepared, query.seed)
    pose = np.asarray(reg.pose, np.float64) if reg.success else None
    cand = Candidate(submap_id, score, "registration", reg.success, reg.reason, reg.num_matches, reg.num_inliers, pose, round(reg.fitness, 4),
                     None if reg.inlier_rmse is None else round(reg.inlier_rmse, 5))  # fmt: skip
    loc = ImageLocalization(reg.success, reg.reason, pose, int(len(query.rgbd.lcd[0])), int(len(data.descriptors)), reg.num_matches, reg.num_inliers,
                            np.zeros((0, 2), np.float32), np.zeros((0, 3), np.float32), np.zeros(0, bool))  # fmt: skip
    return cand, loc


def localize_in_map(
    encode: Encode, spec: ModelSpec, image: np.ndarray, intrinsics: Intrinsics, candidates: list[tuple[str, float | None]],
    load: Callable[[str], MapData], method: str = "auto", *, max_keypoints: int = 1024, patch_size: int | None = None,
    depth: np.ndarray | None = None, ratio: float | None = None, feature_ratio: float | None = 0.9, reprojection_px: float = 8.0,
    iterations: int = 2000, min_inliers: int = 12, seed: int = 0, check: Callable[[str], None] | None = None,
    fallback_patch_px: int = DEFAULT_PATCH_PX, scales: tuple[float, ...] = DEFAULT_SCALES, enough_inliers: int | None = None,
    sift_scale: float = 1.0, registration: dict | None = None, enough_fitness: float | None = None, rgbd: RGBDQuery | None = None,
    map_cache: MapCache | None = None,
) -> MapLocalization:  # fmt: skip
    """The pose of a photo against each candidate submap; the one with the most inliers wins.

    image (H, W, 3) uint8 with its intrinsics; candidates: ``[(submap_id, score or None)]`` in
    retrieval order; load(submap_id) -> :class:`MapData` (run once per candidate); method: one of
    :data:`METHODS`; patch_size: a fixed LCD 2D footprint in pixels, or None: the training footprint at the
    candidate's nominal depth (``fallback_patch_px`` for one without), unless ``depth`` gives each keypoint its own;
    scales: without depth, the footprint's multiples each keypoint is described at (:func:`describe_at_scales`);
    ratio: Lowe's ratio of LCD matches (None: mutual nearest neighbours only);
    feature_ratio: that of feature matches; enough_inliers: a candidate whose pose has this many inliers ends the
    search (the later candidates are listed as not tried; None: every candidate is tried); sift_scale: the query's SIFT
    runs on the photo resized by this (:func:`lcd.localize.sift_features`); registration: overrides of
    :data:`lcd.rgbd.confs` for method "registration" (depth needed), whose verified fitness of ``enough_fitness`` or more
    ends the search; rgbd: the query's :class:`lcd.rgbd.RGBDQuery` when the caller has made it (cloud retrieval);
    map_cache: where prepared submap clouds are kept between queries (:class:`lcd.rgbd.MapCache`);
    check(what): called before each candidate (default:
    ``encode.check`` when it has one: the service's deadline and cancellation). A photo that no candidate localizes is
    ``success=False`` with every candidate's reason, not an error.
    """
    if method not in METHODS:
        raise checks.InvalidInput(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    check = check if check is not None else getattr(encode, "check", None)  # the service's encode bridge has one
    query = _Query(encode, spec, image, intrinsics, max_keypoints, patch_size, depth, fallback_patch_px, check_scales(scales), sift_scale)
    query.registration, query.seed, query._rgbd, query.cache = registration, int(seed), rgbd, map_cache
    if method == "registration":
        query.rgbd  # noqa: B018 -- a query without usable depth is refused before any candidate
    pnp = {"reprojection_px": reprojection_px, "iterations": iterations, "min_inliers": min_inliers, "seed": seed}
    outcomes: list[tuple[Candidate, ImageLocalization | None]] = []
    for n, (submap_id, score) in enumerate(candidates):
        enough = _enough(outcomes[-1][0], enough_inliers, enough_fitness) if outcomes else None
        if enough is not None:
            why = f"not tried: submap {outcomes[-1][0].submap_id!r} gave {enough}"
            outcomes += [(Candidate(sid, sc, method, False, why, 0, 0), None) for sid, sc in candidates[n:]]
            break
        if check is not None:
            check(f"before localizing in submap {submap_id!r}")
        data = load(submap_id)
        used = _method_for(method, data, depth is not None)
        if used == "registration":
            outcomes.append(_registered(query, submap_id, score, data))
            continue
        if used == "features" and (data.features is None or not len(data.features)):
            why = "the submap has no keyframe features (it was added as a cloud): use method lcd or auto"
            outcomes.append((Candidate(submap_id, score, used, False, why, 0, 0), None))
            continue
        if used == "features":
            uv, desc2d = query.sift
            desc3d, xyz, r = data.features.descriptors, data.features.xyz, feature_ratio
        else:
            uv, desc2d = query.lcd(query.footprint(data))
            desc3d, xyz, r = data.descriptors, data.xyz, ratio
        loc = _pose(uv, desc2d, desc3d, xyz, intrinsics, r, used, pnp)
        outcomes.append((Candidate(submap_id, score, used, loc.success, loc.reason, loc.num_matches, loc.num_inliers, loc.pose), loc))
    order = _rank(outcomes)
    ranked = [outcomes[i][0] for i in order]
    tried = [outcomes[i] for i in order if outcomes[i][1] is not None]
    if not tried:
        reason = "; ".join(f"{c.submap_id}: {c.reason}" for c in ranked) or "no candidate submap"
        empty = np.zeros((0, 2), np.float32)
        return MapLocalization(False, reason, None, 0, 0, 0, 0, empty, np.zeros((0, 3), np.float32), np.zeros(0, bool),
                               submap_id=None, method=None, candidates=ranked)  # fmt: skip
    best, loc = tried[0]
    reason = loc.reason
    if not best.success and len(ranked) > 1:
        reason = "no candidate submap gave a pose: " + "; ".join(f"{c.submap_id} ({c.method}): {c.reason}" for c in ranked)
    reg = {}
    if best.method == "registration":
        c = {**rgbd_confs["default"], **(registration or {})}
        reg = {"fitness": best.fitness, "inlier_rmse": best.inlier_rmse,
               "thresholds": {k: c[k] for k in ("min_fitness", "max_rmse", "max_free_space", "min_colour_correlation")}}
    return MapLocalization(**{**vars(loc), "reason": reason}, submap_id=best.submap_id, method=best.method, candidates=ranked, **reg)


def _pose(uv, desc2d, desc3d, xyz, intrinsics, ratio, used: str, pnp: dict) -> ImageLocalization:
    """One candidate: matches of the query's descriptors to the map's, then PnP + RANSAC."""
    empty = ImageLocalization(False, "", None, int(len(uv)), int(len(desc3d)), 0, 0, np.zeros((0, 2), np.float32),
                              np.zeros((0, 3), np.float32), np.zeros(0, bool))  # fmt: skip
    if not len(uv):
        empty.reason = "no keypoint of the image could be described (a featureless image, or every patch leaves it)"
        return empty
    if not len(desc3d):
        empty.reason = "no point of the map could be described (no voxel holds enough points for a patch)" if used == "lcd" else "the submap has no lifted features"
        return empty
    est = localize(desc2d, np.asarray(uv, np.float64), desc3d, np.asarray(xyz, np.float64), intrinsics, ratio=ratio, mutual=True, **pnp)
    matches = np.asarray(est.matches, np.int64).reshape(-1, 2)
    return ImageLocalization(
        success=bool(est.success), reason=str(est.reason), pose=None if est.T_wc is None or not est.success else np.asarray(est.T_wc, np.float64),
        num_keypoints=int(len(uv)), num_points=int(len(desc3d)), num_matches=int(len(matches)), num_inliers=int(est.num_inliers),
        uv=np.asarray(uv, np.float32)[matches[:, 0]], xyz=np.asarray(xyz, np.float32)[matches[:, 1]], inliers=np.asarray(est.inliers, bool).reshape(-1),
    )  # fmt: skip


def localize_in_cloud(
    encode: Encode, spec: ModelSpec, image: np.ndarray, intrinsics: Intrinsics, cloud: np.ndarray, *, voxel_size: float,
    map_keypoints: int | None = None, axes: np.ndarray | None = None, max_patch_points: int | None = None, method: str = "auto",
    depth: np.ndarray | None = None, **kwargs,
) -> MapLocalization:  # fmt: skip
    """The pose of a photo in a cloud that comes with the query, not a stored submap: the cloud described on the submap
    voxel grid in ``axes`` (as a submap is when stored), then :func:`localize_in_map` against it (``kwargs`` are its
    options). A given cloud has no keyframes, so ``"auto"`` and ``"features"`` mean registration for a query with depth
    (to the cloud at the registration's ``cloud_voxel``) and LCD 2D-3D without. The result names no submap."""
    desc3d, xyz = describe_map(encode, spec, cloud, voxel_size, map_keypoints, axes=axes, seed=kwargs.get("seed", 0), max_patch_points=max_patch_points)
    reg_cloud = None
    if depth is not None:
        reg_cloud = voxel_mean(cloud, (kwargs.get("registration") or {}).get("cloud_voxel", 0.01)).astype(np.float32)
    if method in ("auto", "features"):
        method = "registration" if depth is not None else "lcd"
    loc = localize_in_map(encode, spec, image, intrinsics, [("cloud", None)], lambda _: MapData(desc3d, xyz, cloud=reg_cloud), method, depth=depth, **kwargs)
    loc.submap_id, loc.candidates = None, []  # not a stored submap: nothing to name
    return loc


def relocalize(
    encode: Encode, spec: ModelSpec, image: np.ndarray, intrinsics: Intrinsics, search: Callable[[np.ndarray, int], list[dict]],
    load: Callable[[str], MapData], k: int, *, grid_step: int = 32, search_patch: int | Sequence[int] = SEARCH_PATCH_PX, retrieval: str = "image", **kwargs,
) -> MapLocalization:  # fmt: skip
    """Where was this photo taken: the ``k`` submaps most like it (:func:`retrieve`, or with depth and ``retrieval``
    "cloud" / "fused" :func:`retrieve_rgbd`), then a pose in each (:func:`localize_in_map`, ``kwargs`` are its options).
    The service's ``POST /localize`` without a map, a tracking session's relocalization, and ``lcd eval`` run it."""
    check = getattr(encode, "check", None)
    if check is not None:
        check("before retrieval")
    if retrieval not in RETRIEVALS:
        raise checks.InvalidInput(f"retrieval must be one of {', '.join(RETRIEVALS)}, got {retrieval!r}")
    if retrieval == "image" or kwargs.get("depth") is None:
        candidates = retrieve(encode, spec, image, search, k, grid_step, search_patch)
    else:
        rgbd = RGBDQuery(encode, spec, image, kwargs["depth"], intrinsics, kwargs.get("registration"), kwargs.get("seed", 0))
        kwargs["rgbd"] = rgbd
        candidates = retrieve_rgbd(encode, spec, image, rgbd, search, k, retrieval, grid_step, search_patch)
    return localize_in_map(encode, spec, image, intrinsics, candidates, load, **kwargs)


def fuse_rankings(rankings: list[list[tuple[str, float]]], k: int) -> list[tuple[str, float]]:
    """Reciprocal-rank fusion (Cormack et al. 2009): each id scores sum 1 / (RRF_K + rank) over the rankings; the top k."""
    scores: dict[str, float] = {}
    for ranking in rankings:
        for rank, (sid, _) in enumerate(ranking):
            scores[sid] = scores.get(sid, 0.0) + 1.0 / (RRF_K + rank + 1)
    return sorted(scores.items(), key=lambda x: -x[1])[:k]


def retrieve_rgbd(encode: Encode, spec: ModelSpec, image: np.ndarray, rgbd: RGBDQuery, search: Callable[[np.ndarray, int], list[dict]], k: int,
                  retrieval: str = "fused", grid_step: int = 32, patch_size: int | Sequence[int] = SEARCH_PATCH_PX) -> list[tuple[str, float]]:  # fmt: skip
    """Candidates of a depth query: by the VLAD of its cloud's LCD 3D descriptors ("cloud"), or that ranking and the
    image's (:func:`retrieve`) fused (:func:`fuse_rankings`; "fused"). Returns ``[(submap_id, score)]``, best first."""
    _, desc = rgbd.lcd
    by_cloud = [(str(h["id"]), float(h["score"])) for h in search(desc, k)] if len(desc) else []
    if retrieval == "cloud":
        return by_cloud
    return fuse_rankings([retrieve(encode, spec, image, search, k, grid_step, patch_size), by_cloud], k)

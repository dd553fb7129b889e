"""Geometric registration of point-cloud fragments, 3DMatch style (numpy + scipy only).

Pipeline (``lcd eval registration`` runs it; the server may reuse the pieces):

1. :func:`make_fragments`: runs of consecutive RGB-D frames fused into fragments.
   Each fragment is fused in world coordinates from the scan's poses, then expressed
   in its own local frame, the camera of its first posed frame (``Fragment.pose`` maps
   local to world), so the ground truth between fragments i and j is
   ``inv(pose_j) @ pose_i`` (:func:`relative_pose`). A fragment keeps a dense cloud
   (``cloud``, for 3D patches) and a voxel-downsampled one (``points``: keypoints,
   FPFH support, overlap and RMSE).
2. :func:`overlap_ratio`: the larger of the two directed fractions of downsampled
   points that have a point of the other fragment within ``radius`` (default one
   voxel, 0.05 m) under the ground truth; pairs with >= 30% overlap are evaluated.
3. Descriptors on keypoints (a seeded subset of the downsampled points):
   :func:`fpfh_features` here, LCD's point encoder in ``lcd.evaluation.registration``.
4. :func:`ransac` on feature matches (:func:`lcd.matching.match_descriptors`):
   3-point Kabsch hypotheses with Open3D's edge-length pre-check, then a refit on
   the inliers.
5. The 3DMatch criteria (Zeng et al. 2017; Deng et al. 2018 for feature-match recall):
   :func:`registration_rmse` < 0.2 m over the ground-truth correspondences means
   registered; :func:`inlier_ratio` > tau2 = 0.05 at tau1 = 0.1 m means the pair's
   features matched.

Transforms are 4x4 float64 rigid matrices that map source points into the target
frame: ``x_target = T @ x_source``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from lcd import RADIUS
from lcd.geometry import rigid_inverse, transform
from lcd.patches import MIN_POINTS, cloud_from_frame, voxel_mean

FPFH_BINS = 11  # per angle feature; 3 features -> 33-D

confs = {
    # Open3D's global-registration settings for a 5 cm voxel (normals 2 voxels, FPFH 5
    # voxels) and the 3DMatch benchmark thresholds.
    "3dmatch": {
        "voxel": 0.05,
        "normal_radius": 0.10,
        "normal_max_nn": 30,
        "feature_radius": 0.25,
        "feature_max_nn": 100,
        "ransac_threshold": 0.10,  # 2 voxels
        "max_iterations": 100_000,
        "confidence": 0.999,
        "edge_ratio": 0.9,
        "min_overlap": 0.3,
        "overlap_radius": 0.05,  # one voxel
        "rmse_threshold": 0.2,
        "tau1": 0.1,
        "tau2": 0.05,
    },
}
_C = confs["3dmatch"]


class RegistrationError(ValueError):
    """Registration inputs are unusable (bad shapes, too few frames or points)."""


def _points(x: np.ndarray, name: str, min_rows: int = 0) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[1] != 3:
        raise RegistrationError(f"{name} must have shape (N, 3), got {x.shape}")
    if len(x) < min_rows:
        raise RegistrationError(f"{name} needs at least {min_rows} points, got {len(x)}")
    return x.astype(np.float64, copy=False)


def _pose(T: np.ndarray, name: str = "transform") -> np.ndarray:
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise RegistrationError(f"{name} must be a finite (4, 4) matrix, got shape {T.shape}")
    return T


# ---------------------------------------------------------------- fragments


@dataclass
class Fragment:
    """A fused fragment in its local frame.

    index: position in the fragment list; frames: (F,) scan frame indices fused;
    pose: (4, 4) float64 local -> world (the first fused frame's camera-to-world);
    cloud: (M, 6) float32 local xyz (m) + rgb in [0, 1], downsampled at ``cloud_voxel``;
    points: (P, 3) float64 local xyz, downsampled at ``voxel``.
    """

    index: int
    frames: list[int]
    pose: np.ndarray
    cloud: np.ndarray = field(repr=False)
    points: np.ndarray = field(repr=False)

    def __repr__(self) -> str:
        return f"Fragment({self.index}, frames {self.frames[0]}..{self.frames[-1]} ({len(self.frames)}), {len(self.cloud)} dense / {len(self.points)} points)"


def voxel_downsample(cloud: np.ndarray, voxel: float) -> np.ndarray:
    """Mean of every column over the points of each occupied voxel (as Open3D's voxel_down_sample): :func:`lcd.patches.voxel_mean`.

    cloud: (M, C) with xyz in columns 0-2 (C >= 3). Returns (K, C) float64, ordered by voxel.
    Raises RegistrationError on bad input.
    """
    try:
        return voxel_mean(cloud, voxel)
    except ValueError as exc:
        raise RegistrationError(str(exc)) from None


def fragment_runs(num_frames: int, frames: slice | None = None, fragment_frames: int = 50, frame_stride: int = 1) -> list[list[int]]:
    """Frame indices of each fragment: consecutive runs of ``fragment_frames`` frames of the range, every ``frame_stride``-th kept.

    A trailing run shorter than ``fragment_frames`` is dropped (3DMatch fragments all
    span the same number of frames).
    """
    if fragment_frames < 1 or frame_stride < 1:
        raise RegistrationError(f"need fragment_frames >= 1 and frame_stride >= 1, got {fragment_frames} and {frame_stride}")
    idx = np.arange(num_frames)
    if frames is not None:
        idx = idx[frames]
    return [idx[s : s + fragment_frames][::frame_stride].tolist() for s in range(0, len(idx) - fragment_frames + 1, fragment_frames)]


def fuse_fragment(
    scan,
    frames: list[int],
    index: int = 0,
    cloud_voxel: float = 0.01,
    voxel: float = _C["voxel"],
    depth_stride: int = 1,
    max_depth: float | None = 4.0,
) -> Fragment:
    """Fuse frames of an :class:`lcd.scans.Scan` (only those with finite poses) into one :class:`Fragment`."""
    posed = [int(i) for i in frames if scan.valid[i]]
    if not posed:
        raise RegistrationError(f"fragment {index}: none of frames {frames[0]}..{frames[-1]} has a finite pose")
    world = np.concatenate([cloud_from_frame(scan.frame(i), stride=depth_stride, max_depth=max_depth) for i in posed])
    if not len(world):
        raise RegistrationError(f"fragment {index}: frames {posed[0]}..{posed[-1]} have no valid depth")
    pose = scan.poses[posed[0]].copy()
    local = np.concatenate([transform(rigid_inverse(pose), world[:, :3]), world[:, 3:]], axis=1)
    cloud = voxel_downsample(local, cloud_voxel).astype(np.float32)
    cloud[:, 3:] = np.clip(cloud[:, 3:], 0.0, 1.0)  # float32 rounding of a mean of values in [0, 1]
    points = voxel_downsample(cloud[:, :3], voxel)
    return Fragment(index, posed, pose, cloud, points)


def make_fragments(
    scan,
    frames: slice | None = None,
    fragment_frames: int = 50,
    frame_stride: int = 1,
    depth_stride: int = 1,
    max_depth: float | None = 4.0,
    cloud_voxel: float = 0.01,
    voxel: float = _C["voxel"],
) -> list[Fragment]:
    """All fragments of a scan (see :func:`fragment_runs`); runs without a single posed frame are skipped."""
    out = []
    for run in fragment_runs(len(scan), frames, fragment_frames, frame_stride):
        if any(scan.valid[i] for i in run):
            out.append(fuse_fragment(scan, run, len(out), cloud_voxel, voxel, depth_stride, max_depth))
    return out


def relative_pose(source: Fragment, target: Fragment) -> np.ndarray:
    """Ground truth (4, 4) mapping source-local points into the target's local frame."""
    return rigid_inverse(target.pose) @ source.pose


def select_keypoints(
    fragment: Fragment, max_keypoints: int, rng: np.random.Generator, patch_radius: float = RADIUS, min_points: int = MIN_POINTS
) -> np.ndarray:
    """Keypoints: up to ``max_keypoints`` random downsampled points whose 3D patch has >= min_points dense points.

    Returns (K,) int64 indices into ``fragment.points``, sorted.
    """
    if max_keypoints < 1:
        raise RegistrationError(f"max_keypoints must be >= 1, got {max_keypoints}")
    tree = cKDTree(fragment.cloud[:, :3])
    # the first passing points of a random order: a uniform subset, without counting every point's patch
    order = rng.permutation(len(fragment.points))
    keep: list[np.ndarray] = []
    found, step = 0, 2 * max_keypoints
    for s in range(0, len(order), step):
        cand = order[s : s + step]
        counts = tree.query_ball_point(fragment.points[cand], r=patch_radius, p=np.inf, return_length=True)
        keep.append(cand[counts >= max(min_points, 1)])
        found += len(keep[-1])
        if found >= max_keypoints:
            break
    ok = np.concatenate(keep)[:max_keypoints] if keep else np.zeros(0, np.int64)
    return np.sort(ok).astype(np.int64)


# ---------------------------------------------------------------- FPFH


def _hybrid_neighbours(points: np.ndarray, radius: float, max_nn: int, tree: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Open3D's KDTreeSearchParamHybrid: the max_nn nearest points within radius (self included).

    Returns idx (N, k) int64 (len(points) where missing) and squared distances (N, k) (inf where missing).
    """
    tree = tree or cKDTree(points)
    k = min(max_nn, len(points))
    d, idx = tree.query(points, k=k, distance_upper_bound=radius)
    d, idx = d.reshape(len(points), k), idx.reshape(len(points), k)
    return idx.astype(np.int64), d**2


def estimate_normals(
    points: np.ndarray, radius: float = _C["normal_radius"], max_nn: int = _C["normal_max_nn"], viewpoint: np.ndarray | None = None
) -> np.ndarray:
    """Unit normals by PCA of the hybrid neighbourhood (smallest-eigenvalue eigenvector, as Open3D).

    points: (N, 3); viewpoint: (3,) sensor position the normals are flipped towards (as
    PCL's NormalEstimation; default the origin, i.e. a fragment's first camera).
    Points with fewer than 3 neighbours get (0, 0, 1), as in Open3D. Returns (N, 3) float64.
    """
    p = _points(points, "points")
    vp = np.zeros(3) if viewpoint is None else np.asarray(viewpoint, np.float64).reshape(3)
    normals = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    if len(p) < 3:
        return normals
    idx, d2 = _hybrid_neighbours(p, radius, max_nn)
    mask = np.isfinite(d2)
    count = mask.sum(1)
    nb = p[np.where(mask, idx, 0)] * mask[..., None]
    mean = nb.sum(1) / np.maximum(count, 1)[:, None]
    centred = (nb - mean[:, None]) * mask[..., None]
    cov = np.einsum("nki,nkj->nij", centred, centred) / np.maximum(count, 1)[:, None, None]
    _, vecs = np.linalg.eigh(cov)
    ok = count >= 3
    normals[ok] = vecs[ok, :, 0]
    flip = np.einsum("ij,ij->i", normals, vp - p) < 0
    normals[flip & ok] *= -1.0
    return normals


def pair_features(p1: np.ndarray, n1: np.ndarray, p2: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Darboux-frame features of point pairs (Rusu et al. 2009; Open3D's ComputePairFeatures).

    p1, n1, p2, n2: (M, 3). Returns (M, 4) float64: [alpha-like angle atan2 in [-pi, pi],
    v . n2, the source normal . unit offset, distance]; all zero for coincident points
    or an offset parallel to the source normal. The source is whichever of the two
    points makes the smaller angle between its normal and the offset line.
    """
    d = p2 - p1
    dist = np.linalg.norm(d, axis=1)
    safe = np.where(dist > 0, dist, 1.0)
    a1 = np.einsum("ij,ij->i", n1, d) / safe
    a2 = np.einsum("ij,ij->i", n2, d) / safe
    swap = np.abs(a1) < np.abs(a2)  # acos(|a1|) > acos(|a2|)
    s = np.where(swap[:, None], n2, n1)
    t = np.where(swap[:, None], n1, n2)
    d = np.where(swap[:, None], -d, d)
    f3 = np.where(swap, -a2, a1)
    v = np.cross(d, s)
    v_norm = np.linalg.norm(v, axis=1)
    v = v / np.where(v_norm > 0, v_norm, 1.0)[:, None]
    w = np.cross(s, v)
    f2 = np.einsum("ij,ij->i", v, t)
    f1 = np.arctan2(np.einsum("ij,ij->i", w, t), np.einsum("ij,ij->i", s, t))
    out = np.stack([f1, f2, f3, dist], axis=1)
    out[(dist == 0) | (v_norm == 0)] = 0.0
    return out


def _bins(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return np.clip(np.floor(FPFH_BINS * (x - lo) / (hi - lo)).astype(np.int64), 0, FPFH_BINS - 1)


def fpfh_features(
    points: np.ndarray,
    normals: np.ndarray | None = None,
    radius: float = _C["feature_radius"],
    max_nn: int = _C["feature_max_nn"],
    normal_radius: float = _C["normal_radius"],
    normal_max_nn: int = _C["normal_max_nn"],
    viewpoint: np.ndarray | None = None,
    chunk: int = 2048,
) -> np.ndarray:
    """Fast Point Feature Histograms (Rusu et al. 2009), as Open3D's compute_fpfh_feature.

    points: (N, 3); normals: (N, 3) unit normals, or None to estimate them with
    :func:`estimate_normals` (normal_radius, normal_max_nn, viewpoint).
    SPFH of a point: its pair features with each hybrid neighbour (radius, max_nn, the
    point itself excluded) binned into 11 bins per angle feature, each block summing to
    100. FPFH = SPFH(p) + the neighbours' SPFH weighted by 1 / squared distance (Open3D
    and PCL weight by the squared distance their searches return), each block of that
    weighted sum rescaled to 100. A point without neighbours gets all zeros.
    Returns (N, 33) float32.
    """
    p = _points(points, "points")
    n = estimate_normals(p, normal_radius, normal_max_nn, viewpoint) if normals is None else np.asarray(normals, np.float64)
    if n.shape != p.shape:
        raise RegistrationError(f"normals must have shape {p.shape} like points, got {n.shape}")
    N = len(p)
    if N < 2:
        return np.zeros((N, 3 * FPFH_BINS), np.float32)
    idx, d2 = _hybrid_neighbours(p, radius, max_nn)
    mask = np.isfinite(d2) & (idx != np.arange(N)[:, None])
    count = mask.sum(1)
    rows, cols = np.nonzero(mask)
    nbr = idx[rows, cols]
    pf = pair_features(p[rows], n[rows], p[nbr], n[nbr])
    incr = 100.0 / count[rows]
    spfh = np.zeros(N * 3 * FPFH_BINS)
    for k, (lo, hi) in enumerate(((-np.pi, np.pi), (-1.0, 1.0), (-1.0, 1.0))):
        spfh += np.bincount(rows * 3 * FPFH_BINS + k * FPFH_BINS + _bins(pf[:, k], lo, hi), weights=incr, minlength=N * 3 * FPFH_BINS)
    spfh = spfh.reshape(N, 3 * FPFH_BINS)

    # neighbours at distance 0 (duplicates) are skipped, as in Open3D
    weights = np.where(mask & (d2 > 0), 1.0 / np.where(d2 > 0, d2, 1.0), 0.0)
    safe_idx = np.where(mask, idx, 0)
    out = np.zeros((N, 3 * FPFH_BINS))
    for s in range(0, N, chunk):
        w = weights[s : s + chunk]
        acc = np.einsum("nk,nkf->nf", w, spfh[safe_idx[s : s + chunk]]).reshape(-1, 3, FPFH_BINS)
        total = acc.sum(2, keepdims=True)
        acc = np.where(total > 0, acc * (100.0 / np.where(total > 0, total, 1.0)), 0.0)
        out[s : s + chunk] = acc.reshape(-1, 3 * FPFH_BINS) + spfh[s : s + chunk]
    out[count == 0] = 0.0
    return out.astype(np.float32)


# ---------------------------------------------------------------- Kabsch / RANSAC


def _kabsch_batch(src: np.ndarray, dst: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotations and translations: src, dst (B, k, 3), w (B, k) -> R (B, 3, 3), t (B, 3)."""
    if w is None:
        w = np.ones(src.shape[:2])
    w = w / np.maximum(w.sum(1, keepdims=True), 1e-300)
    cs = np.einsum("bk,bki->bi", w, src)
    cd = np.einsum("bk,bki->bi", w, dst)
    H = np.einsum("bk,bki,bkj->bij", w, src - cs[:, None], dst - cd[:, None])
    U, _, Vt = np.linalg.svd(H)
    # a reflection solves the unconstrained problem when the points are noisy or planar: flip the last axis
    sign = np.sign(np.linalg.det(np.einsum("bji,bkj->bik", Vt, U)))
    sign[sign == 0] = 1.0
    D = np.tile(np.eye(3), (len(src), 1, 1))
    D[:, 2, 2] = sign
    R = np.einsum("bji,bjk,blk->bil", Vt, D, U)
    t = cd - np.einsum("bij,bj->bi", R, cs)
    return R, t


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The rigid transform minimising sum w ||T src - dst||^2 (Kabsch 1976; Umeyama 1991 without scale).

    src, dst: (N, 3) corresponding points, N >= 3; weights: (N,) >= 0 or None.
    Returns (4, 4) float64.
    """
    src, dst = _points(src, "src", 3), _points(dst, "dst", 3)
    if src.shape != dst.shape:
        raise RegistrationError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    w = None
    if weights is not None:
        w = np.asarray(weights, np.float64)
        if w.shape != (len(src),) or (w < 0).any() or not w.sum() > 0:
            raise RegistrationError(f"weights must be ({len(src)},) non-negative and not all zero, got shape {w.shape}")
        w = w[None]
    R, t = _kabsch_batch(src[None], dst[None], w)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R[0], t[0]
    return T


@dataclass
class RansacResult:
    """transform: (4, 4) source -> target (identity when no hypothesis passed);
    inliers: (N,) bool correspondences within the threshold under it; iterations: hypotheses drawn;
    valid_hypotheses: those that passed the edge-length check."""

    transform: np.ndarray
    inliers: np.ndarray
    iterations: int
    valid_hypotheses: int

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def success(self) -> bool:
        return self.num_inliers >= 3


def ransac(
    src: np.ndarray,
    dst: np.ndarray,
    threshold: float = _C["ransac_threshold"],
    max_iterations: int = _C["max_iterations"],
    confidence: float = _C["confidence"],
    edge_ratio: float | None = _C["edge_ratio"],
    seed: int | np.random.Generator | list = 0,
    batch: int = 1024,
) -> RansacResult:
    """Rigid RANSAC on putative correspondences src[k] <-> dst[k], as Open3D's registration_ransac_based_on_correspondence.

    src, dst: (N, 3). Each hypothesis is the Kabsch fit of 3 random distinct
    correspondences; with edge_ratio, a hypothesis whose three source edge lengths and
    target edge lengths differ by more than that ratio is rejected before scoring
    (Open3D's CorrespondenceCheckerBasedOnEdgeLength). The score is the number of
    correspondences within ``threshold`` (ties: lower inlier RMSE). Stops after
    max_iterations hypotheses, or earlier once the best inlier ratio w gives
    ``log(1 - confidence) / log(1 - w^3)`` draws. The best hypothesis is refitted on its
    inliers (kept when that does not lose inliers). Deterministic for a seed.
    """
    src, dst = _points(src, "src"), _points(dst, "dst")
    if src.shape != dst.shape:
        raise RegistrationError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    if not threshold > 0 or max_iterations < 1 or not 0 < confidence < 1:
        raise RegistrationError(f"need threshold > 0, max_iterations >= 1 and 0 < confidence < 1, got {threshold}, {max_iterations}, {confidence}")
    N = len(src)
    if N < 3:
        return RansacResult(np.eye(4), np.zeros(N, bool), 0, 0)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    th2 = threshold**2
    batch = max(1, min(batch, (1 << 21) // N))  # bound the (batch, N, 3) residual block to ~50 MB
    best = (-1, np.inf, None)  # (inliers, rmse, (R, t))
    drawn = valid_total = 0
    needed = max_iterations
    while drawn < min(needed, max_iterations):
        B = min(batch, max_iterations - drawn)
        drawn += B
        tri = rng.integers(0, N, (B, 3))
        ok = (tri[:, 0] != tri[:, 1]) & (tri[:, 0] != tri[:, 2]) & (tri[:, 1] != tri[:, 2])
        s, d = src[tri], dst[tri]
        es = np.linalg.norm(s - np.roll(s, 1, axis=1), axis=2)
        ed = np.linalg.norm(d - np.roll(d, 1, axis=1), axis=2)
        ok &= (es > 1e-9).all(1) & (ed > 1e-9).all(1)
        if edge_ratio is not None:
            ok &= ((es >= edge_ratio * ed) & (ed >= edge_ratio * es)).all(1)
        if not ok.any():
            continue
        valid_total += int(ok.sum())
        R, t = _kabsch_batch(s[ok], d[ok])
        r2 = ((np.einsum("bij,nj->bni", R, src) + t[:, None] - dst[None]) ** 2).sum(2)
        inl = r2 < th2
        counts = inl.sum(1)
        rmse = np.sqrt((r2 * inl).sum(1) / np.maximum(counts, 1))
        k = int(np.lexsort((rmse, -counts))[0])
        if counts[k] > best[0] or (counts[k] == best[0] and rmse[k] < best[1]):
            best = (int(counts[k]), float(rmse[k]), (R[k], t[k]))
            w = best[0] / N
            miss = np.log1p(-(w**3)) if w < 1 else -np.inf  # log(1 - w^3): 0 when w^3 is below float precision
            needed = drawn if w >= 1 else (max_iterations if miss == 0 else int(min(np.ceil(np.log(1 - confidence) / miss), max_iterations)))
    if best[2] is None:
        return RansacResult(np.eye(4), np.zeros(N, bool), drawn, valid_total)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = best[2]
    inliers = _within(T, src, dst, th2)
    if inliers.sum() >= 3:
        T_refit = kabsch(src[inliers], dst[inliers])
        refit_inliers = _within(T_refit, src, dst, th2)
        if refit_inliers.sum() >= inliers.sum():
            T, inliers = T_refit, refit_inliers
    return RansacResult(T, inliers, drawn, valid_total)


def _within(T: np.ndarray, src: np.ndarray, dst: np.ndarray, th2: float) -> np.ndarray:
    return ((transform(T, src) - dst) ** 2).sum(1) < th2


# ---------------------------------------------------------------- 3DMatch criteria


def overlap_mask(source: np.ndarray, target: np.ndarray, T: np.ndarray, radius: float = _C["overlap_radius"]) -> np.ndarray:
    """Which source points (N, 3), moved by T (4, 4), have a target point (M, 3) within radius: (N,) bool.

    Under the ground truth these are the ground-truth correspondences of 3DMatch.
    """
    source, target = _points(source, "source"), _points(target, "target")
    if not len(source) or not len(target):
        return np.zeros(len(source), bool)
    d, _ = cKDTree(target).query(transform(_pose(T), source), k=1, distance_upper_bound=radius)
    return np.isfinite(d)


def overlap_ratio(source: np.ndarray, target: np.ndarray, T: np.ndarray, radius: float = _C["overlap_radius"]) -> float:
    """Overlap of two fragments: max of the fraction of source points near the target under T and the converse.

    source: (N, 3), target: (M, 3), T: (4, 4) source -> target. The larger direction
    counts so that a small fragment seen entirely inside a big one overlaps fully.
    """
    if not len(source) or not len(target):
        return 0.0
    a = overlap_mask(source, target, T, radius).mean()
    b = overlap_mask(target, source, rigid_inverse(_pose(T)), radius).mean()
    return float(max(a, b))


def registration_rmse(points: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """3DMatch's error: RMSE of ``T_est p`` against ``T_gt p`` over points (N, 3) (the ground-truth correspondences of the source).

    A pair counts as registered when this is below 0.2 m. NaN for no points.
    """
    p = _points(points, "points")
    if not len(p):
        return float("nan")
    return float(np.sqrt(((transform(_pose(T_est, "T_est"), p) - transform(_pose(T_gt, "T_gt"), p)) ** 2).sum(1).mean()))


def inlier_ratio(source_keypoints: np.ndarray, target_keypoints: np.ndarray, matches: np.ndarray, T_gt: np.ndarray, tau1: float = _C["tau1"]) -> float:
    """Fraction of feature matches (L, 2) [i, j] with ``|T_gt s_i - t_j| < tau1`` (0 for no matches).

    source_keypoints: (N, 3), target_keypoints: (M, 3). A pair's features match
    (feature-match recall, Deng et al. 2018) when this exceeds tau2 = 0.05.
    """
    s, t = _points(source_keypoints, "source_keypoints"), _points(target_keypoints, "target_keypoints")
    m = np.asarray(matches, np.int64).reshape(-1, 2)
    if not len(m):
        return 0.0
    if m[:, 0].max() >= len(s) or m[:, 1].max() >= len(t) or m.min() < 0:
        raise RegistrationError(f"matches index outside the keypoints ({len(s)} source, {len(t)} target)")
    return float((np.linalg.norm(transform(_pose(T_gt, "T_gt"), s[m[:, 0]]) - t[m[:, 1]], axis=1) < tau1).mean())


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle (degrees) of R_est^T R_gt for two (3, 3) rotations."""
    c = (np.trace(np.asarray(R_est).T @ np.asarray(R_gt)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))

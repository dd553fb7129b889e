"""Camera localization against a 3D map: 2D keypoints, 2D-3D descriptor matches, PnP + RANSAC.

Pipeline: query image -> :func:`detect_keypoints` (OpenCV SIFT locations) -> 2D
descriptors of their patches (any descriptor; LCD's patch encoder in the service) ->
:func:`match_2d3d` against the map's 3D keypoint descriptors -> :func:`estimate_pose`
(``cv2.solvePnPRansac``, then a refit and Levenberg-Marquardt refinement on the
inliers) -> camera-to-world pose. :func:`localize` chains the last two.

Conventions are those of :mod:`lcd.geometry`: pixels (u = column, v = row), OpenCV
camera axes, poses camera-to-world (``x_world = T_wc @ x_cam``). Numpy and OpenCV only.

RANSAC samples minimal sets with P3P by default: on 500 matches with 1 px noise it
recovered the pose in 10 of 10 trials at 90% outliers, where EPnP and SQPnP minimal
sets (5 points) recovered it in 0 of 10 with the same 2000 iterations.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import cv2
import numpy as np

from lcd import checks
from lcd.geometry import Intrinsics, rigid_inverse
from lcd.matching import match_descriptors

# Minimal-set solvers of the RANSAC loop; the inlier refit always uses SQPnP (globally optimal, any N >= 3).
SOLVERS = {"p3p": cv2.SOLVEPNP_P3P, "ap3p": cv2.SOLVEPNP_AP3P, "epnp": cv2.SOLVEPNP_EPNP, "sqpnp": cv2.SOLVEPNP_SQPNP}

confs = {
    # The service and evaluation defaults: mutual NN without a ratio test (against a dense map a ratio
    # of 0.9 leaves too few matches for the release model: 0 of 10 localized, 10 of 10 without), 8 px inliers.
    "default": {"ratio": None, "mutual": True, "reprojection_px": 8.0, "iterations": 2000, "confidence": 0.999, "min_inliers": 12, "solver": "p3p"},
    # Tighter, for sharp images with accurate intrinsics.
    "strict": {"ratio": 0.8, "mutual": True, "reprojection_px": 4.0, "iterations": 5000, "confidence": 0.9999, "min_inliers": 20, "solver": "p3p"},
}


@dataclass
class PoseEstimate:
    """Result of :func:`estimate_pose`.

    success: a pose with at least min_inliers inliers was found; T_wc: (4, 4) float64
    camera-to-world, None on failure; inliers: (M,) bool over the input correspondences
    (all False on failure); num_inliers: inliers.sum(); reason: "ok" or why it failed.
    """

    success: bool
    T_wc: np.ndarray | None
    inliers: np.ndarray
    num_inliers: int
    reason: str


@dataclass
class MatchedPose(PoseEstimate):
    """Result of :func:`localize`: the :class:`PoseEstimate` fields plus matches (M, 2) int64 [2D index, 3D index]."""

    matches: np.ndarray


@dataclass
class ImageLocalization:
    """The answer of a photo's localization (:func:`lcd.relocalize.localize_in_map`, the pipeline the service serves).

    success / reason: a pose was found, or why not ("ok" on success); pose: (4, 4) float64
    camera-to-world in the map's frame, None without success; num_keypoints: 2D
    descriptors of the image (LCD: one per keypoint and footprint scale); num_points: 3D descriptors of the map; uv (M, 2) float32
    pixels and xyz (M, 3) float32 map points of the M matches; inliers (M,) bool.
    """

    success: bool
    reason: str
    pose: np.ndarray | None
    num_keypoints: int
    num_points: int
    num_matches: int
    num_inliers: int
    uv: np.ndarray
    xyz: np.ndarray
    inliers: np.ndarray


def detect_keypoints(image: np.ndarray, max_keypoints: int = 1024, margin_px: int = 0) -> np.ndarray:
    """OpenCV SIFT keypoint locations, strongest response first.

    image: (H, W, 3) uint8 RGB; max_keypoints: at most this many; margin_px: drop keypoints
    whose nearest pixel lies within margin_px of the border (so a patch of side
    2 * margin_px + 1 around each one fits the image).
    SIFT reports a location once per dominant orientation; only the strongest copy is
    kept, since a patch descriptor of the location does not depend on it.
    Returns (K, 2) float32 pixel coordinates (x = u = column, y = v = row), K <= max_keypoints.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must have shape (H, W, 3), got {image.shape}")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8 RGB, got {image.dtype}")
    if max_keypoints < 1:
        raise ValueError(f"max_keypoints must be >= 1, got {max_keypoints}")
    if margin_px < 0:
        raise ValueError(f"margin_px must be >= 0, got {margin_px}")
    kps = cv2.SIFT_create().detect(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), None)
    if not kps:
        return np.zeros((0, 2), np.float32)
    uv = np.array([k.pt for k in kps], np.float64)
    order = np.argsort(-np.array([k.response for k in kps]), kind="stable")
    uv = uv[order]
    _, first = np.unique(np.round(uv, 2), axis=0, return_index=True)
    uv = uv[np.sort(first)]
    r = np.floor(uv + 0.5)
    h, w = image.shape[:2]
    inside = (r[:, 0] >= margin_px) & (r[:, 0] < w - margin_px) & (r[:, 1] >= margin_px) & (r[:, 1] < h - margin_px)
    return uv[inside][:max_keypoints].astype(np.float32)


def sift_features(image: np.ndarray, max_features: int = 1024, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV SIFT keypoints and descriptors of an image, strongest first.

    image: (H, W, 3) uint8 RGB; max_features: at most this many (SIFT's own ``nfeatures``); scale: detect on the
    image resized by this factor (0.5: about 4x faster, without SIFT's finest octave), pixels given back in the
    image's own coordinates.
    Returns uv (K, 2) float64 pixel (x, y) and descriptors (K, 128) float32. The query side of
    feature localization and the map side (:func:`lcd.maps.lift_features`) both use it.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    if max_features < 1:
        raise ValueError(f"max_features must be >= 1, got {max_features}")
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"scale must be in (0, 1], got {scale}")
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if scale != 1.0:
        gray = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    kps, desc = cv2.SIFT_create(nfeatures=int(max_features)).detectAndCompute(gray, None)
    if desc is None or not kps:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    order = np.argsort(-np.array([k.response for k in kps]), kind="stable")[:max_features]
    uv = np.array([k.pt for k in kps], np.float64)[order]
    if scale != 1.0:
        uv = (uv + 0.5) / scale - 0.5  # pixel centres of the resized image back in the full one
    return uv, desc[order].astype(np.float32)


def match_2d3d(desc2d: np.ndarray, desc3d: np.ndarray, ratio: float | None = None, mutual: bool = True) -> np.ndarray:
    """Nearest-neighbour matches of 2D descriptors (K, D) to 3D descriptors (P, D).

    ratio: Lowe's ratio test (None: off); mutual: keep only mutual nearest neighbours.
    Returns (M, 2) int64 rows [index into desc2d, index into desc3d], sorted by the 2D index.
    """
    matches, _ = match_descriptors(desc2d, desc3d, mutual=mutual, ratio=ratio)
    return matches


def _reprojection(R: np.ndarray, t: np.ndarray, xyz: np.ndarray, uv: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel errors (M,) of world points under x_cam = R x + t, and their camera depths (M,)."""
    cam = xyz @ R.T + t
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = cam[:, :2] / z[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        err = np.linalg.norm(proj - uv, axis=1)
    return np.where(z > 0, err, np.inf), z


def _fail(m: int, reason: str) -> PoseEstimate:
    return PoseEstimate(False, None, np.zeros(m, bool), 0, reason)


def estimate_pose(
    uv: np.ndarray,
    xyz: np.ndarray,
    intrinsics: Intrinsics,
    reprojection_px: float = 8.0,
    iterations: int = 2000,
    confidence: float = 0.999,
    min_inliers: int = 12,
    seed: int = 0,
    solver: str = "p3p",
    refine: bool = True,
) -> PoseEstimate:
    """Camera pose from 2D-3D correspondences with RANSAC.

    uv: (M, 2) pixels; xyz: (M, 3) world points (metres), row i of each one correspondence;
    intrinsics: the query camera (no distortion); reprojection_px: inlier threshold;
    iterations, confidence: RANSAC budget; min_inliers: fewer inliers is a failure;
    seed: OpenCV's RNG seed (the result is deterministic for a seed);
    solver: minimal-set solver of the RANSAC loop ("p3p", "ap3p", "epnp", "sqpnp");
    refine: refit on the RANSAC inliers (SQPnP), re-select inliers, then Levenberg-Marquardt.
    An inlier reprojects within reprojection_px and lies in front of the camera.

    Returns a :class:`PoseEstimate`; too few correspondences or inliers, or a degenerate
    configuration, give success False with the reason (not an exception).
    Raises ValueError on malformed shapes or options.
    """
    uv = checks.array(np.asarray(uv), "uv", ("N", 2), dtype="float64", nonempty=False)
    xyz = checks.array(np.asarray(xyz), "xyz", ("N", 3), dtype="float64", nonempty=False)
    if len(uv) != len(xyz):
        raise ValueError(f"uv and xyz must have the same number of rows, got {len(uv)} and {len(xyz)}")
    if not isinstance(intrinsics, Intrinsics):
        raise ValueError(f"intrinsics must be an lcd.geometry.Intrinsics, got {type(intrinsics).__name__}")
    if not reprojection_px > 0 or iterations < 1 or not 0 < confidence < 1 or min_inliers < 4:
        raise ValueError(
            f"need reprojection_px > 0, iterations >= 1, 0 < confidence < 1 and min_inliers >= 4; "
            f"got {reprojection_px}, {iterations}, {confidence}, {min_inliers}"
        )
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {sorted(SOLVERS)}, got {solver!r}")
    m = len(uv)
    if m < min_inliers:
        return _fail(m, f"too few matches: {m} < min_inliers {min_inliers}")
    K = intrinsics.K
    cv2.setRNGSeed(int(seed))
    try:
        ok, rvec, tvec, idx = cv2.solvePnPRansac(
            xyz, uv, K, None, iterationsCount=int(iterations), reprojectionError=float(reprojection_px),
            confidence=float(confidence), flags=SOLVERS[solver],
        )  # fmt: skip
    except cv2.error as exc:  # degenerate samples (e.g. all points collinear) make some solvers throw
        return _fail(m, f"RANSAC failed: {str(exc).strip().splitlines()[-1]}")
    if not ok or idx is None or len(idx) < 4:
        return _fail(m, "RANSAC found no pose")
    R = cv2.Rodrigues(rvec)[0]
    t = tvec.reshape(3)
    err, z = _reprojection(R, t, xyz, uv, K)
    inl = err < reprojection_px
    if refine and inl.sum() >= 4:
        # OpenCV's own refit uses EPnP for P3P samples; SQPnP + LM on the re-selected inliers is more accurate.
        try:
            ok2, rvec2, tvec2 = cv2.solvePnP(xyz[inl], uv[inl], K, None, flags=cv2.SOLVEPNP_SQPNP)
            if ok2:
                err2, _ = _reprojection(cv2.Rodrigues(rvec2)[0], tvec2.reshape(3), xyz, uv, K)
                if (err2 < reprojection_px).sum() >= inl.sum():
                    rvec, tvec, err = rvec2, tvec2, err2
            inl = err < reprojection_px
            if inl.sum() >= 4:
                rvec, tvec = cv2.solvePnPRefineLM(xyz[inl], uv[inl], K, None, rvec.copy(), tvec.copy())
                err, _ = _reprojection(cv2.Rodrigues(rvec)[0], tvec.reshape(3), xyz, uv, K)
                inl = err < reprojection_px
        except cv2.error:
            pass  # keep the RANSAC pose
        R, t = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
    n = int(inl.sum())
    if n < min_inliers:
        return PoseEstimate(False, None, np.zeros(m, bool), 0, f"too few inliers: {n} < min_inliers {min_inliers}")
    T_cw = np.eye(4)
    T_cw[:3, :3], T_cw[:3, 3] = R, t
    return PoseEstimate(True, rigid_inverse(T_cw), inl, n, "ok")


def localize(
    desc2d: np.ndarray,
    uv: np.ndarray,
    desc3d: np.ndarray,
    xyz: np.ndarray,
    intrinsics: Intrinsics,
    ratio: float | None = None,
    mutual: bool = True,
    **pnp,
) -> MatchedPose:
    """Match 2D keypoint descriptors to a map's 3D keypoint descriptors, then estimate the pose.

    desc2d: (K, D) descriptors of the query keypoints uv (K, 2) pixels; desc3d: (P, D)
    descriptors of the map keypoints xyz (P, 3) world metres; ratio, mutual: see
    :func:`match_2d3d`; pnp: keyword arguments of :func:`estimate_pose`.
    Returns a :class:`MatchedPose` (inliers index the matches).
    """
    uv = checks.array(np.asarray(uv), "uv", ("N", 2), dtype="float64", nonempty=False)
    xyz = checks.array(np.asarray(xyz), "xyz", ("N", 3), dtype="float64", nonempty=False)
    desc2d, desc3d = np.asarray(desc2d), np.asarray(desc3d)
    if desc2d.ndim != 2 or len(desc2d) != len(uv):
        raise ValueError(f"desc2d must have shape ({len(uv)}, D) to match uv, got {desc2d.shape}")
    if desc3d.ndim != 2 or len(desc3d) != len(xyz):
        raise ValueError(f"desc3d must have shape ({len(xyz)}, D) to match xyz, got {desc3d.shape}")
    matches = match_2d3d(desc2d, desc3d, ratio=ratio, mutual=mutual)
    est = estimate_pose(uv[matches[:, 0]], xyz[matches[:, 1]], intrinsics, **pnp)
    return MatchedPose(**{f.name: getattr(est, f.name) for f in fields(PoseEstimate)}, matches=matches)


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """Rotation error (degrees) and camera-centre distance (metres) between two (4, 4) camera-to-world poses."""
    T_est, T_gt = np.asarray(T_est, np.float64), np.asarray(T_gt, np.float64)
    if T_est.shape != (4, 4) or T_gt.shape != (4, 4):
        raise ValueError(f"poses must have shape (4, 4), got {T_est.shape} and {T_gt.shape}")
    dR = T_est[:3, :3].T @ T_gt[:3, :3]
    cos = np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos))), float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))

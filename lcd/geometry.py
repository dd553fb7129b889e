"""Pinhole cameras and rigid transforms (numpy only).

Conventions, shared by every module of the project:
- pixel (u, v): u is the column, v the row; the centre of pixel (u, v) sits at the
  integer coordinates (u, v), so the top-left pixel covers [-0.5, 0.5)^2;
- camera axes are OpenCV's: x right, y down, z forward; depth is the z coordinate;
- poses are camera-to-world 4x4 matrices in metres: ``x_world = T @ x_cam``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lcd import checks


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera without distortion.

    fx, fy, cx, cy in pixels; width, height: the image size in pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (np.isfinite([self.fx, self.fy, self.cx, self.cy]).all() and self.fx > 0 and self.fy > 0):
            raise ValueError(f"intrinsics need finite fx, fy > 0 and finite cx, cy; got {self}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got width={self.width} height={self.height}")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 calibration matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_matrix(cls, K: np.ndarray, width: int, height: int) -> "Intrinsics":
        """Intrinsics from a (3, 3) calibration matrix (skew must be zero)."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must have shape (3, 3), got {K.shape}")
        if abs(K[0, 1]) > 1e-9 or abs(K[2, 2] - 1.0) > 1e-9 or np.abs(K[2, :2]).max() > 1e-9 or abs(K[1, 0]) > 1e-9:
            raise ValueError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}


def backproject(depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Lift a depth image to camera-frame points.

    depth: (H, W) metres, 0 = invalid (gives the point (0, 0, 0)).
    Returns (H, W, 3) float32 camera coordinates.
    """
    depth = np.asarray(depth)
    if depth.shape != (intr.height, intr.width):
        raise ValueError(f"depth must have shape ({intr.height}, {intr.width}) to match the intrinsics, got {depth.shape}")
    z = depth.astype(np.float32)
    u = (np.arange(intr.width, dtype=np.float32) - np.float32(intr.cx)) / np.float32(intr.fx)
    v = (np.arange(intr.height, dtype=np.float32) - np.float32(intr.cy)) / np.float32(intr.fy)
    return np.stack([z * u[None, :], z * v[:, None], z], axis=-1)


def backproject_pixels(uv: np.ndarray, z: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Lift pixels with known depth to camera-frame points.

    uv: (N, 2) pixel coordinates; z: (N,) metres. Returns (N, 3) float64.
    """
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must have shape (N, 2), got {uv.shape}")
    if z.shape != (uv.shape[0],):
        raise ValueError(f"z must have shape ({uv.shape[0]},), got {z.shape}")
    x = (uv[:, 0] - intr.cx) * z / intr.fx
    y = (uv[:, 1] - intr.cy) * z / intr.fy
    return np.stack([x, y, z], axis=1)


def project(points_cam: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points to pixels.

    points_cam: (N, 3). Returns uv (N, 2) float64 and z (N,) float64; uv is NaN where
    z <= 0 (behind the camera), so in-image tests on it fail by themselves.
    """
    p = checks.array(np.asarray(points_cam), "points_cam", ("N", 3), dtype=None, finite=False, nonempty=False).astype(np.float64)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.fx * p[:, 0] / z + intr.cx
        v = intr.fy * p[:, 1] / z + intr.cy
    uv = np.stack([u, v], axis=1)
    uv[z <= 0] = np.nan
    return uv, z


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a rigid (or any affine) 4x4 transform: (N, 3) -> (N, 3) float64."""
    T = checks.array(np.asarray(T, dtype=np.float64), "pose", (4, 4), dtype=None, finite=False)
    p = checks.array(np.asarray(points), "points", ("N", 3), dtype=None, finite=False, nonempty=False).astype(np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (e.g. camera-to-world -> world-to-camera)."""
    T = checks.array(np.asarray(T, dtype=np.float64), "pose", (4, 4), dtype=None, finite=False)
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def in_image(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N, 2) pixel coordinates -> (N,) bool: the nearest pixel lies in the image (NaN -> False)."""
    uv = np.asarray(uv, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        r = np.floor(uv + 0.5)
        return (r[:, 0] >= 0) & (r[:, 0] < width) & (r[:, 1] >= 0) & (r[:, 1] < height)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion qx qy qz qw (TUM order, normalised here) -> (3, 3) rotation."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"quaternion must have shape (4,), got {q.shape}")
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion must be finite and non-zero, got {q.tolist()}")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (4,) quaternion qx qy qz qw with qw >= 0."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"rotation must have shape (3, 3), got {R.shape}")
    # Branch on the largest diagonal term so the square root never sees a tiny argument.
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def check_rotation(R: np.ndarray, name: str = "rotation", tol: float = 1e-3) -> np.ndarray:
    """(3, 3) or (K, 3, 3) proper rotation(s) -> float64; raises ValueError unless R^T R = I, det R = +1 within tol."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3) or R.ndim not in (2, 3):
        raise ValueError(f"{name} must have shape (3, 3) or (K, 3, 3), got {R.shape}")
    if not np.isfinite(R).all():
        raise ValueError(f"{name} must be finite")
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max() if R.size else 0.0
    if err > tol or (R.size and (np.linalg.det(R) <= 0).any()):
        raise ValueError(f"{name} must be a proper rotation (orthonormal, det +1); |R^T R - I| = {err:.2g}")
    return R


def gravity_axes(pose: np.ndarray, down: np.ndarray) -> np.ndarray:
    """A camera's axes with its roll and pitch removed: y along ``down``, z the camera's heading.

    pose: (4, 4) or (K, 4, 4) camera-to-world; down: (3,) unit gravity direction in world.
    Returns (3, 3) or (K, 3, 3) axes-to-world rotations (columns x, y, z). A camera looking
    straight along gravity falls back to its own y axis for the heading.
    """
    T = np.asarray(pose, dtype=np.float64)
    single = T.ndim == 2
    T = T[None] if single else T
    g = np.asarray(down, dtype=np.float64)
    g = g / np.linalg.norm(g)
    fwd = T[:, :3, 2] - (T[:, :3, 2] @ g)[:, None] * g
    weak = np.linalg.norm(fwd, axis=1) < 1e-6
    alt = T[:, :3, 1] - (T[:, :3, 1] @ g)[:, None] * g
    fwd[weak] = -alt[weak]
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    y = np.broadcast_to(g, fwd.shape)
    x = np.cross(y, fwd)
    R = np.stack([x, y, fwd], axis=-1)
    return R[0] if single else R


def estimate_down(poses: np.ndarray) -> np.ndarray:
    """Gravity of a hand-held scan from its camera poses (F, 4, 4): (3,) unit vector in world.

    People hold RGB-D cameras upright, so the camera x axes stay nearly horizontal and
    the y axes point roughly down: the mean y axis, made orthogonal to the mean x axis,
    removes the mean roll (not the mean pitch). An estimate, used only for the
    gravity-aligned patch axes of the model study.
    """
    T = np.asarray(poses, dtype=np.float64)
    T = T[np.isfinite(T).all(axis=(1, 2))]
    if not len(T):
        raise ValueError("no finite poses to estimate gravity from")
    x = T[:, :3, 0].mean(axis=0)
    y = T[:, :3, 1].mean(axis=0)
    x /= np.linalg.norm(x)
    y = y - (y @ x) * x
    return y / np.linalg.norm(y)


def random_rotations(rng: np.random.Generator, n: int, max_angle_deg: float) -> np.ndarray:
    """(n, 3, 3) rotations about uniformly random axes by angles uniform in [0, max_angle_deg]."""
    axis = rng.normal(size=(n, 3))
    axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
    angle = np.deg2rad(rng.uniform(0.0, max_angle_deg, n))
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K -= np.swapaxes(K, 1, 2)
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)

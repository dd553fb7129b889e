"""Small result types of the SDK (numpy only), shared by the HTTP and gRPC clients."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Localization:
    """The answer of ``localize``: a pose, or ``success=False`` with a reason.

    pose: (4, 4) float64 camera-to-world in the map's frame, or None without success.
    uv: (M, 2) float32 pixel (x, y) and xyz: (M, 3) float32 map point of each 2D-3D match;
    inliers: (M,) bool, the matches RANSAC kept (``num_inliers`` of them).
    num_keypoints / num_points: the 2D and 3D descriptors that were matched.
    """

    success: bool
    reason: str
    pose: np.ndarray | None
    num_inliers: int
    num_matches: int
    num_keypoints: int
    num_points: int
    uv: np.ndarray
    xyz: np.ndarray
    inliers: np.ndarray
    model: str = ""

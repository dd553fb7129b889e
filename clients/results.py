"""Result types of the SDK (numpy only), shared by the HTTP and gRPC clients."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np


@dataclass(frozen=True)
class Localization:
    """The answer of ``localize``: a pose, or ``success=False`` with a reason.

    pose: (4, 4) float64 camera-to-world in the map's frame, or None without success.
    uv: (M, 2) float32 pixel (x, y) and xyz: (M, 3) float32 map point of each 2D-3D match;
    inliers: (M,) bool, the matches RANSAC kept (``num_inliers`` of them).
    num_keypoints / num_points: the 2D and 3D descriptors that were matched.
    submap_id: the submap the pose is in (the one named, or the best candidate of a retrieval);
    method: "features", "lcd" or "registration"; candidates: every submap tried, best first, as dicts
    {submap_id, score, method, success, reason, num_matches, num_inliers, fitness, inlier_rmse}.
    fitness / inlier_rmse / thresholds: a registration's ICP fitness, inlier RMSE (m) and the
    {min_fitness, max_rmse} a pose needs (None for a PnP pose).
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
    submap_id: str | None = None
    method: str | None = None
    candidates: tuple[dict, ...] = ()
    fitness: float | None = None
    inlier_rmse: float | None = None
    thresholds: dict | None = None


def localization(reply: Any, array: Callable[[Any], np.ndarray]) -> Localization:
    """A :class:`Localization` from a reply's fields (a JSON dict or a proto message, read with ``array``)."""
    get = reply.get if isinstance(reply, dict) else lambda k, default=None: getattr(reply, k, default)
    pose = get("pose")
    return Localization(
        success=bool(get("success")), reason=str(get("reason")), pose=None if pose is None else np.asarray(array(pose), np.float64),
        num_inliers=int(get("num_inliers")), num_matches=int(get("num_matches")), num_keypoints=int(get("num_keypoints")),
        num_points=int(get("num_points")), uv=array(get("uv")), xyz=array(get("xyz")),
        inliers=np.asarray(array(get("inliers")), dtype=bool).reshape(-1), model=str(get("model", "")),
        submap_id=get("submap_id"), method=get("method"), candidates=tuple(dict(c) for c in (get("candidates") or ())),
        fitness=get("fitness"), inlier_rmse=get("inlier_rmse"), thresholds=get("thresholds"),
    )  # fmt: skip


@dataclass(frozen=True)
class TrackResult:
    """One frame's answer in a tracking stream (``client.track``).

    index: the frame's place in the stream (0-based: the n-th frame sent); state: "relocalized" (localized
    from scratch: the first frame, or after a loss), "tracking" (from the motion prior and the map near it),
    "lost" (no pose; the next frame relocalizes) or "error" (the frame could not be read: ``reason`` and
    ``error_code`` say why; the stream goes on). pose: (4, 4) float64 camera-to-world, or None.
    server_ms: the server's time for the frame; dropped: indices of frames the server skipped (it was behind)
    since the previous result; dropped_total: in the whole stream; session: the server's id of the stream;
    fitness: a frame sent with depth, colored ICP's fitness against the map (None otherwise).
    """

    index: int
    state: str
    pose: np.ndarray | None
    num_inliers: int
    num_matches: int
    reason: str
    submap_id: str | None
    server_ms: float
    timestamp: float | None = None
    dropped: tuple[int, ...] = ()
    dropped_total: int = 0
    error_code: str | None = None
    session: str = ""
    fitness: float | None = None

    @property
    def ok(self) -> bool:
        """A pose was found (relocalized or tracking)."""
        return self.pose is not None


def track_result(reply: dict) -> TrackResult:
    """A :class:`TrackResult` from a reply's fields (pose already an array or None)."""
    pose = reply.get("pose")
    return TrackResult(
        index=int(reply["index"]), state=str(reply["state"]), pose=None if pose is None else np.asarray(pose, np.float64).reshape(4, 4),
        num_inliers=int(reply.get("num_inliers", 0)), num_matches=int(reply.get("num_matches", 0)), reason=str(reply.get("reason", "")),
        submap_id=reply.get("submap_id") or None, server_ms=float(reply.get("server_ms", 0.0)), timestamp=reply.get("timestamp"),
        dropped=tuple(int(i) for i in reply.get("dropped") or ()), dropped_total=int(reply.get("dropped_total", 0)),
        error_code=reply.get("error_code") or None, session=str(reply.get("session", "")), fitness=reply.get("fitness"),
    )  # fmt: skip

"""Pictures of a result: a localization's matches and pose over a top view of the map, a tracked trajectory.

    fig = localization_figure(image, loc.uv, loc.xyz, loc.inliers, loc.pose, gt_pose=T_gt, cloud=cloud)
    save_png(fig, "where.png")                       # what ``lcd localize ... --plot where.png`` writes
    save_png(trajectory_figure(poses, states, frames, gt_poses=scan.poses[frames]), "track.png")   # lcd track --plot

Pure functions, numpy in and a matplotlib ``Figure`` out, drawn on ``matplotlib.figure.Figure`` with the Agg canvas and
never through pyplot: no global state, no display, safe in threads and servers. The SDK's side, the map of the top view
fetched from a server and what ``lcd localize --plot`` / ``lcd track --plot`` write, is :mod:`lcd.client.plots`; the
evaluations draw with these functions too. matplotlib is optional (the ``viewer`` extra):
:func:`require` raises an ImportError that names ``pip install 'lcd-service[viewer]'``.

**The top view** (:func:`view_basis`) projects on the plane orthogonal to "up", found from every pose drawn (the
estimate, the ground truth, a trajectory), since scans disagree on which world axis is up (z in :mod:`lcd.synthetic`,
-y in 3DMatch / 7-Scenes) and the cameras do not: people hold cameras upright, so their x axes stay horizontal and
their y axes (OpenCV camera axes, y down) point roughly down. Up is the common normal of the cameras' x axes where
their heading turns (more than about 13 degrees), else minus their mean y axis (:func:`lcd.geometry.estimate_down`;
a single camera pitched down then tilts the view by its pitch). Without any pose (a failed localization) the view
falls back to the two world axes of largest extent of what is drawn. The plane's axes and up
are right-handed, so the view, seen from above, is never mirrored.

Map layers (all optional, world frame, metres): ``cloud`` (N, 3) xyz or (N, 6) xyz + rgb in [0, 1] (a submap's fused
cloud, drawn as dots in its colours, subsampled to ``max_points``); ``cameras`` (K, 6) ``[x, y, z, dx, dy, dz]`` keyframe
centres and optical axes (a submap record's ``cameras``); ``bounds`` a list of ``[[min x, y, z], [max x, y, z]]`` boxes
(a submap record's ``bounds``, drawn as their outlines).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

INSTALL = "pip install 'lcd-service[viewer]'"
STATE_COLORS = {"relocalized": "tab:blue", "tracking": "tab:green", "lost": "tab:red", "error": "tab:orange", "dropped": "0.6"}
INLIER, OUTLIER = "#1db41d", (0.9, 0.1, 0.1, 0.45)
ESTIMATE, TRUTH = "tab:blue", "black"


def require():
    """The ``matplotlib`` module; ImportError naming the extra that installs it when it is missing."""
    try:
        import matplotlib
        from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: F401
    except ImportError:
        raise ImportError(f"pictures of results need matplotlib: {INSTALL}") from None
    return matplotlib


def _figure(width_px: int, height_px: int, dpi: int):
    require()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_png(fig, path: str | Path) -> Path:
    """Write ``fig`` as a PNG at its own size (figsize x dpi pixels), creating the folder; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=fig.dpi, format="png")
    return path


# --------------------------------------------------------------------------- the top view
def _poses(poses: Any) -> np.ndarray:
    """(P, 4, 4) float64 of the finite poses in ``poses`` (None, a pose, a stack, or a list with None entries)."""
    if poses is None:
        return np.zeros((0, 4, 4))
    if isinstance(poses, np.ndarray):
        items = poses.reshape(-1, 4, 4)
    else:
        items = [np.asarray(p, np.float64) for p in poses if p is not None]
        items = np.stack(items).reshape(-1, 4, 4) if items else np.zeros((0, 4, 4))
    items = np.asarray(items, np.float64)
    return items[np.isfinite(items).all(axis=(1, 2))]


def view_basis(poses: Any = None, points: np.ndarray | None = None) -> np.ndarray:
    """The top view's axes: (2, 3) float64 rows e1, e2 (unit, orthogonal), world x -> (x @ e1, x @ e2).

    poses: camera-to-world (4, 4) poses (None entries skipped): the plane is orthogonal to minus their mean y axis;
    without any, the two world axes of largest extent of ``points`` (M, 3) (x and y without points either).
    """
    from lcd.geometry import estimate_down

    T = _poses(poses)
    if len(T):
        up = -estimate_down(T)
        x = T[:, :3, 0]
        w, v = np.linalg.eigh(x.T @ x / len(x))
        if w[1] > 0.05:  # the x axes (horizontal) turn with the heading: up is their common normal, free of the mean pitch
            up = v[:, 0] * np.sign(v[:, 0] @ up or 1.0)
        if np.isfinite(up).all():
            k = int(np.argmin(np.abs(up)))  # the world axis most orthogonal to up gives e1: a stable, axis-like view
            e1 = np.eye(3)[k] - up[k] * up
            e1 /= np.linalg.norm(e1)
            return np.stack([e1, np.cross(up, e1)])
    pts = np.zeros((0, 3)) if points is None else np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    a, b = sorted(np.argsort(-np.ptp(pts, axis=0), kind="stable")[:2]) if len(pts) >= 2 else (0, 1)
    return np.eye(3)[[a, b]]


def _hull(p: np.ndarray) -> np.ndarray:
    """Convex hull (H, 2) of 2D points (N, 2), counter-clockwise (Andrew's monotone chain)."""
    p = np.unique(p, axis=0)
    if len(p) < 3:
        return p

    def cross(o, a, b) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def half(points):
        out: list = []
        for q in points:
            while len(out) >= 2 and cross(out[-2], out[-1], q) <= 0:
                out.pop()
            out.append(q)
        return out[:-1]

    return np.array(half(p) + half(p[::-1]))


def _extent(parts: list[np.ndarray]) -> tuple[np.ndarray, float]:
    pts = np.concatenate([x.reshape(-1, 2) for x in parts if x is not None and len(x)] or [np.zeros((1, 2))])
    pts = pts[np.isfinite(pts).all(axis=1)]
    lo, hi = (pts.min(0), pts.max(0)) if len(pts) else (np.zeros(2), np.ones(2))
    return (lo + hi) / 2, float(max(np.max(hi - lo), 0.5))


def _frustum(T: np.ndarray, basis: np.ndarray, size: float, hfov_deg: float) -> np.ndarray:
    """The camera's view cone in the top view, (3, 2): the left far corner, the centre, the right far corner."""
    c, x, z = T[:3, 3], T[:3, 0], T[:3, 2]
    w = np.tan(np.radians(hfov_deg) / 2)
    corners = np.stack([c + size * (z - w * x), c, c + size * (z + w * x)])
    return corners @ basis.T


def _draw_camera(ax, T: np.ndarray, basis: np.ndarray, size: float, hfov_deg: float, color, label: str, dashed: bool = False) -> None:
    from matplotlib.patches import Polygon

    tri = _frustum(np.asarray(T, np.float64), basis, size, hfov_deg)
    ax.add_patch(Polygon(tri, closed=True, fill=not dashed, facecolor=color, alpha=0.35 if not dashed else 1.0, edgecolor=color,
                         linestyle="--" if dashed else "-", linewidth=1.5, label=label, zorder=5))  # fmt: skip
    ax.plot(*tri[1], "o", color=color, markersize=4, zorder=6)


def _draw_map(ax, basis: np.ndarray, cloud, cameras, bounds, max_points: int, seed: int = 0) -> list[np.ndarray]:
    """The map layers on a top-view axes; returns their 2D points (for the extent)."""
    from matplotlib.patches import Polygon

    drawn = []
    if cloud is not None and len(cloud):
        cloud = np.asarray(cloud, np.float64)
        cloud = cloud[np.isfinite(cloud[:, :3]).all(axis=1)]
        if len(cloud) > max_points:  # a seeded subset in random order: no surface hides another by draw order
            cloud = cloud[np.random.default_rng(seed).choice(len(cloud), max_points, replace=False)]
        xy = cloud[:, :3] @ basis.T
        rgb = np.clip(cloud[:, 3:6], 0, 1) if cloud.shape[1] >= 6 else "0.55"
        ax.scatter(xy[:, 0], xy[:, 1], s=1.0, c=rgb, marker=".", linewidths=0, alpha=0.8, zorder=1, rasterized=True)
        drawn.append(xy)
    for k, box in enumerate(bounds or ()):
        lo, hi = np.asarray(box, np.float64).reshape(2, 3)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        hull = _hull(corners @ basis.T)
        ax.add_patch(Polygon(hull, closed=True, fill=False, edgecolor="0.5", linewidth=0.8, linestyle=":", zorder=2,
                             label="submap boxes" if k == 0 else None))  # fmt: skip
        drawn.append(hull)
    if cameras is not None and len(cameras):
        cams = np.asarray(cameras, np.float64).reshape(-1, 6)
        xy, d = cams[:, :3] @ basis.T, cams[:, 3:] @ basis.T
        ax.scatter(xy[:, 0], xy[:, 1], s=9, color="0.35", marker="s", zorder=3, label="keyframes")
        ax.quiver(xy[:, 0], xy[:, 1], d[:, 0], d[:, 1], color="0.35", width=0.002, scale=25, zorder=3)
        drawn.append(xy)
    return drawn


def _finish_top(ax, drawn: list[np.ndarray], title: str) -> float:
    centre, span = _extent(drawn)
    half = 0.55 * span
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal", adjustable="box")
    ax.set(title=title, xlabel="m (top view)", ylabel="m")
    ax.grid(alpha=0.25)
    return span


def pose_error(T: np.ndarray, G: np.ndarray) -> tuple[float, float]:
    """Rotation error (degrees) and camera-centre distance (metres) of a (4, 4) pose T against G (as :func:`lcd.localize.pose_error`)."""
    T, G = np.asarray(T, np.float64), np.asarray(G, np.float64)
    cos = np.clip((np.trace(T[:3, :3].T @ G[:3, :3]) - 1) / 2, -1, 1)
    return float(np.degrees(np.arccos(cos))), float(np.linalg.norm(T[:3, 3] - G[:3, 3]))


def _rows(name: str, a: Any, k: int) -> np.ndarray:
    """(M, k) float64 from ``a``; an empty input is (0, k); another shape is a ValueError naming ``name``."""
    a = np.asarray(a, np.float64)
    if a.size == 0:
        return np.zeros((0, k))
    return _check(name, a, (None, k))


def _check(name: str, a: np.ndarray, shape: tuple) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    return a


def _image_rgb(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"image must have shape (H, W, 3), got {img.shape}")
    img = img[..., :3]
    if img.dtype != np.uint8:
        img = np.clip(np.rint(img * 255.0 if img.max() <= 1.0 else img), 0, 255).astype(np.uint8)
    return img


# --------------------------------------------------------------------------- figures
def localization_figure(
    image: np.ndarray, uv: np.ndarray, xyz: np.ndarray, inliers: np.ndarray, pose: np.ndarray | None = None, *,
    gt_pose: np.ndarray | None = None, intrinsics: Any = None, cloud: np.ndarray | None = None, cameras: np.ndarray | None = None,
    bounds: Sequence | None = None, title: str | None = None, max_points: int = 30000, size: tuple[int, int] = (1400, 600), dpi: int = 100,
):  # fmt: skip
    """A localization: the photo with its 2D-3D matches beside a top view of the map with the camera.

    image: (H, W, 3) uint8 RGB (or floats in [0, 1]); uv (M, 2) pixels, xyz (M, 3) map points and inliers (M,) bool of
    the matches (a :class:`~lcd.client.Localization`'s); pose: (4, 4) camera-to-world estimate or None; gt_pose: the
    true (4, 4) pose when known (drawn dashed, its error in the title); intrinsics: {fx, fy, cx, cy} (dict or object):
    the inliers' reprojections under ``pose`` drawn as short residual lines, and the frusta's field of view;
    cloud / cameras / bounds: the map layers (see the module docstring). Inliers are green, outliers faint red, on both
    panels. Returns a ``size`` pixel Figure (save it with :func:`save_png`).
    """
    img = _image_rgb(image)
    uv, xyz = _rows("uv", uv, 2), _rows("xyz", xyz, 3)
    inl = np.asarray(inliers, bool).reshape(-1)
    if not len(uv) == len(xyz) == len(inl):
        raise ValueError(f"uv, xyz and inliers must have one row per match, got {len(uv)}, {len(xyz)} and {len(inl)}")
    pose = None if pose is None else _check("pose", pose, (4, 4)).astype(np.float64)
    gt = None if gt_pose is None else _check("gt_pose", gt_pose, (4, 4)).astype(np.float64)
    fx = None if intrinsics is None else float(intrinsics["fx"] if isinstance(intrinsics, dict) else intrinsics.fx)
    hfov = float(np.degrees(2 * np.arctan(img.shape[1] / (2 * fx)))) if fx else 60.0

    fig = _figure(*size, dpi)
    ax_img, ax_top = fig.subplots(1, 2, width_ratios=[img.shape[1] / img.shape[0], 1.0])
    ax_img.imshow(img, interpolation="nearest")
    ax_img.scatter(uv[~inl, 0], uv[~inl, 1], s=14, color=OUTLIER, marker="x", linewidths=1.0, label=f"outliers ({int((~inl).sum())})")
    ax_img.scatter(uv[inl, 0], uv[inl, 1], s=22, facecolors="none", edgecolors=INLIER, linewidths=1.2, label=f"inliers ({int(inl.sum())})")
    if pose is not None and intrinsics is not None and inl.any():
        get = (lambda k: float(intrinsics[k])) if isinstance(intrinsics, dict) else (lambda k: float(getattr(intrinsics, k)))
        cam = (xyz[inl] - pose[:3, 3]) @ pose[:3, :3]
        ok = cam[:, 2] > 1e-6
        proj = np.stack([get("fx") * cam[ok, 0] / cam[ok, 2] + get("cx"), get("fy") * cam[ok, 1] / cam[ok, 2] + get("cy")], axis=1)
        from matplotlib.collections import LineCollection

        ax_img.add_collection(LineCollection(np.stack([uv[inl][ok], proj], axis=1), colors="yellow", linewidths=1.0, label="reprojection residuals"))
    ax_img.set(xlim=(-0.5, img.shape[1] - 0.5), ylim=(img.shape[0] - 0.5, -0.5), xticks=[], yticks=[],
               title=f"{len(uv)} matches, {int(inl.sum())} inliers")  # fmt: skip
    ax_img.legend(loc="lower right", fontsize=8, framealpha=0.8)

    basis = view_basis([p for p in (pose, gt) if p is not None], np.concatenate([xyz, *([] if cloud is None else [np.asarray(cloud)[:, :3]])]))
    drawn = _draw_map(ax_top, basis, cloud, cameras, bounds, max_points)
    m2 = xyz @ basis.T
    ax_top.scatter(m2[~inl, 0], m2[~inl, 1], s=6, color=OUTLIER, marker="x", linewidths=0.6, zorder=4)
    ax_top.scatter(m2[inl, 0], m2[inl, 1], s=10, color=INLIER, zorder=4, label="matched map points (inliers)")
    drawn += [m2] + [T[:3, 3] @ basis.T for T in (pose, gt) if T is not None]
    _, span = _extent(drawn)
    head = "estimated camera" if pose is not None else "no pose"
    if pose is not None:
        _draw_camera(ax_top, pose, basis, 0.12 * span, hfov, ESTIMATE, "estimated camera")
    if gt is not None:
        _draw_camera(ax_top, gt, basis, 0.12 * span, hfov, TRUTH, "ground truth", dashed=True)
    if pose is not None and gt is not None:
        rot, trans = pose_error(pose, gt)
        head += f": {trans:.3f} m, {rot:.2f} deg from the truth"
    _finish_top(ax_top, drawn, head)
    ax_top.legend(loc="upper right", fontsize=7, framealpha=0.8)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def trajectory_figure(
    poses: Sequence, states: Sequence[str], frames: Sequence[int] | None = None, *, gt_poses: np.ndarray | None = None,
    cloud: np.ndarray | None = None, cameras: np.ndarray | None = None, bounds: Sequence | None = None, title: str | None = None,
    max_points: int = 30000, size: tuple[int, int] = (1400, 600), dpi: int = 100,
):  # fmt: skip
    """A tracked run: the trajectory over a top view of the map, coloured by state, and the per-frame position error.

    poses: F entries, each a (4, 4) camera-to-world pose or None (lost, dropped, an error); states: F strings
    (relocalized / tracking / lost / error / dropped, colours :data:`STATE_COLORS`); frames: F frame numbers (default
    0..F-1); gt_poses: (F, 4, 4) true poses, NaN where unknown (a scan's ``poses[frames]`` with invalid ones NaN):
    drawn as a black line, and with it a panel of each posed frame's position error against its frame number (a lost
    frame marked on the axis). cloud / cameras / bounds: the map layers (see the module docstring). Returns a Figure.
    """
    n = len(poses)
    if len(states) != n:
        raise ValueError(f"poses and states must have one entry per frame, got {n} and {len(states)}")
    frames = np.arange(n) if frames is None else np.asarray(frames)
    if len(frames) != n:
        raise ValueError(f"frames must have one entry per pose, got {len(frames)} for {n}")
    est = np.full((n, 3), np.nan)
    for i, T in enumerate(poses):
        if T is not None:
            est[i] = _check("pose", np.asarray(T, np.float64), (4, 4))[:3, 3]
    gt = None if gt_poses is None else _check("gt_poses", np.asarray(gt_poses, np.float64), (n, 4, 4))
    has_gt = gt is not None and np.isfinite(gt).all(axis=(1, 2)).any()

    fig = _figure(*size, dpi)
    if has_gt:
        ax_top, ax_err = fig.subplots(1, 2, width_ratios=[1.3, 1.0])
    else:
        ax_top, ax_err = fig.subplots(1, 1), None
    basis = view_basis([*[T for T in poses if T is not None], *([] if gt is None else list(gt))], cloud[:, :3] if cloud is not None else est)
    drawn = _draw_map(ax_top, basis, cloud, cameras, bounds, max_points)
    e2 = est @ basis.T
    if has_gt:
        g2 = gt[:, :3, 3] @ basis.T
        ax_top.plot(g2[:, 0], g2[:, 1], "-", color=TRUTH, linewidth=1.2, label="ground truth", zorder=4)
        drawn.append(g2)
    ax_top.plot(e2[:, 0], e2[:, 1], "-", color="0.3", linewidth=0.8, alpha=0.8, zorder=5)  # NaN rows break the line where there is no pose
    st = np.asarray(states, dtype=object)
    for state, color in STATE_COLORS.items():
        count = int((st == state).sum())
        sel = (st == state) & np.isfinite(e2).all(axis=1)
        if sel.any():
            ax_top.scatter(e2[sel, 0], e2[sel, 1], s=16, color=color, zorder=6, label=f"{state} ({count})")
        elif count and has_gt:  # no pose to draw (lost, dropped): mark where the camera truly was
            sel = (st == state) & np.isfinite(g2).all(axis=1)
            ax_top.scatter(g2[sel, 0], g2[sel, 1], s=28, color=color, marker="x", zorder=6, label=f"{state} ({count}, at the truth)")
    drawn.append(e2[np.isfinite(e2).all(axis=1)])
    posed = int(np.isfinite(est).all(axis=1).sum())
    _finish_top(ax_top, drawn, f"{n} frames, {posed} with a pose")
    ax_top.legend(loc="upper right", fontsize=7, framealpha=0.8)
    if ax_err is not None:
        from matplotlib.ticker import MaxNLocator

        err = np.linalg.norm(est - gt[:, :3, 3], axis=1)
        for state, color in STATE_COLORS.items():
            sel = (st == state) & np.isfinite(err)
            if sel.any():
                ax_err.scatter(frames[sel], err[sel], s=14, color=color, label=state, zorder=3)
        ax_err.plot(frames, err, "-", color="0.5", linewidth=0.8, zorder=2)
        miss = ~np.isfinite(err)
        if miss.any():
            ax_err.scatter(frames[miss], np.zeros(miss.sum()), marker="|", s=60, color=[STATE_COLORS.get(s, "0.5") for s in st[miss]], zorder=3,
                           label="no pose")  # fmt: skip
        fin = err[np.isfinite(err)]
        ax_err.set(xlabel="frame", ylabel="position error (m)", ylim=(0, max(0.05, 1.1 * float(fin.max())) if len(fin) else 1.0),
                   title=f"position error: median {np.median(fin):.3f} m" if len(fin) else "position error: no pose")  # fmt: skip
        ax_err.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax_err.grid(alpha=0.3)
        ax_err.legend(loc="upper left", fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig

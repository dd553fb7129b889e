"""Colored ICP (Park, Zhou & Koltun, ICCV 2017) and point-to-plane ICP, coarse to fine (numpy + scipy only).

A source cloud (a depth frame in camera axes) is aligned to a target cloud (a submap in world axes) from an initial
transform. At each scale both clouds are thinned to one point per voxel (:func:`lcd.patches.voxel_mean`); the target
carries per-point normals and, for the colored variant, the gradient of its intensity in each point's tangent plane
(:func:`prepare_target`; a target is prepared once and reused by every query). Each Gauss-Newton step pairs every
source point with its nearest target point within ``distance`` x voxel and minimises

    lambda * sum ((T p - q) . n_q)^2  +  (1 - lambda) * sum (I(p) - I_q(f(T p)))^2

where f projects onto q's tangent plane and I_q(x) = I(q) + g_q . (x - q) is the target's intensity, linear in the
plane (``lambda_geometric`` 0.968, the paper's and Open3D's; 1.0 is point-to-plane ICP). A step ends a scale when the
fitness and inlier RMSE change by less than ``relative_change``, as Open3D's ICPConvergenceCriteria.

Intensity is the mean of r, g, b in [0, 1]. Transforms are (4, 4) float64 mapping source into target points
(``x_target = T @ x_source``); clouds are (M, 6) xyz metres + rgb in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lcd.patches import voxel_mean

confs = {
    # Open3D's colored-registration tutorial: 4, 2, 1 cm with the correspondence distance one voxel... here 1.5
    # voxels (depth of a hand-held frame against a fused map is noisier than the tutorial's), fewer iterations
    # with an early stop, and at most max_source source points per scale (a seeded subset) to bound the work.
    "default": {
        "scales": (0.04, 0.02, 0.01),
        "iterations": (30, 20, 12),
        "distance": 1.5,  # correspondence distance, in voxels of the scale
        "lambda_geometric": 0.968,
        "normal_nn": 30,  # neighbours of a normal and an intensity gradient (within 2 voxels)
        "max_source": 3000,
        "relative_change": 1e-5,
    },
}


@dataclass
class Target:
    """A target cloud prepared at one scale: points (N, 3), normals (N, 3), intensity (N,), gradient (N, 3) in the
    tangent plane, its k-d tree, and the voxel (metres)."""

    points: np.ndarray
    normals: np.ndarray
    intensity: np.ndarray
    gradient: np.ndarray
    tree: cKDTree
    voxel: float

    def __len__(self) -> int:
        return len(self.points)


@dataclass
class ICPResult:
    """transform (4, 4) source -> target; fitness: the share of source points (at the finest scale) with a target
    point within its correspondence distance; inlier_rmse: metres over those; iterations: steps taken in all;
    colour_correlation: how well the source's intensities agree with the target's where they pair up (a pose that
    slides a frame along a plane keeps its fitness but loses this)."""

    transform: np.ndarray
    fitness: float
    inlier_rmse: float
    iterations: int
    correspondences: int
    colour_correlation: float = 0.0  # Pearson's r of the paired points' intensities at the finest scale (0 below 10 pairs)


def _neighbours(points: np.ndarray, tree: cKDTree, radius: float, k: int) -> tuple[np.ndarray, np.ndarray]:
    k = min(k, len(points))
    d, idx = tree.query(points, k=k, distance_upper_bound=radius)
    d, idx = d.reshape(len(points), k), idx.reshape(len(points), k)
    return idx, np.isfinite(d)


def normals_and_gradients(points: np.ndarray, intensity: np.ndarray, tree: cKDTree, radius: float, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (PCA of the neighbours within ``radius``, at most ``k``) and the intensity gradient in each
    tangent plane (least squares over the neighbours projected onto it, Park et al. eq. 10). Points with fewer than
    4 neighbours get the normal (0, 0, 1) and a zero gradient. Returns (N, 3), (N, 3) float64."""
    n = len(points)
    normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    gradient = np.zeros((n, 3))
    if n < 4:
        return normals, gradient
    idx, mask = _neighbours(points, tree, radius, k)
    count = mask.sum(1)
    safe = np.where(mask, idx, 0)
    nb = points[safe]
    w = mask[..., None].astype(np.float64)
    mean = (nb * w).sum(1) / np.maximum(count, 1)[:, None]
    centred = (nb - mean[:, None]) * w
    cov = np.einsum("nki,nkj->nij", centred, centred)
    _, vecs = np.linalg.eigh(cov)
    ok = count >= 4
    normals[ok] = vecs[ok, :, 0]
    # gradient: rows (q' projected on the plane - q), targets I(q') - I(q), plus the constraint g . n = 0
    rel = nb - points[:, None]
    proj = rel - np.einsum("nki,ni->nk", rel, normals)[..., None] * normals[:, None]
    A = proj * w
    b = (intensity[safe] - intensity[:, None]) * mask
    c = normals * np.maximum(count - 1, 1)[:, None]  # Open3D weights the constraint row by the neighbour count
    AtA = np.einsum("nki,nkj->nij", A, A) + np.einsum("ni,nj->nij", c, c) + 1e-9 * np.eye(3)
    Atb = np.einsum("nki,nk->ni", A, b)
    gradient[ok] = np.linalg.solve(AtA[ok], Atb[ok][..., None])[..., 0]
    return normals, gradient


def intensity_of(cloud: np.ndarray) -> np.ndarray:
    """Mean of the rgb columns of an (M, 6) cloud: (M,) float64 in [0, 1]."""
    return np.asarray(cloud[:, 3:6], np.float64).mean(1)


def prepare_target(cloud: np.ndarray, voxel: float, normal_nn: int = confs["default"]["normal_nn"]) -> Target:
    """A target cloud (M, 6) at one scale: thinned to ``voxel``, with normals and intensity gradients (within 2 voxels)."""
    down = voxel_mean(np.asarray(cloud, np.float64), voxel)
    points = np.ascontiguousarray(down[:, :3])
    tree = cKDTree(points)
    intensity = intensity_of(down)
    normals, gradient = normals_and_gradients(points, intensity, tree, 2.0 * voxel, normal_nn)
    return Target(points, normals, intensity, gradient, tree, float(voxel))


def concat_targets(targets: list[Target]) -> Target:
    """One target of several prepared at the same voxel (the submaps of a local map): their points stacked, one new
    k-d tree; normals and gradients are kept (points where two submaps overlap are simply both there)."""
    if not targets:
        raise ValueError("concat_targets needs at least one target")
    voxels = {t.voxel for t in targets}
    if len(voxels) != 1:
        raise ValueError(f"targets of one voxel only, got {sorted(voxels)}")
    if len(targets) == 1:
        return targets[0]
    points = np.concatenate([t.points for t in targets])
    return Target(points, np.concatenate([t.normals for t in targets]), np.concatenate([t.intensity for t in targets]),
                  np.concatenate([t.gradient for t in targets]), cKDTree(points), targets[0].voxel)  # fmt: skip


def prepare_targets(cloud: np.ndarray, scales=confs["default"]["scales"], normal_nn: int = confs["default"]["normal_nn"]) -> list[Target]:
    """:func:`prepare_target` at each scale, coarse to fine."""
    return [prepare_target(cloud, v, normal_nn) for v in scales]


def _exp(xi: np.ndarray) -> np.ndarray:
    """The rigid transform of a twist (omega, t), omega by Rodrigues' formula."""
    w, t = xi[:3], xi[3:]
    theta = float(np.linalg.norm(w))
    T = np.eye(4)
    if theta > 1e-12:
        k = w / theta
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        T[:3, :3] = np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K
    T[:3, 3] = t
    return T


def _residuals(T, src, src_i, target: Target, max_dist: float, lam: float):
    p = src @ T[:3, :3].T + T[:3, 3]
    d, j = target.tree.query(p, distance_upper_bound=max_dist)
    ok = np.isfinite(d)
    return p[ok], src_i[ok], j[ok], d[ok], ok


def _step(p, src_i, j, target: Target, lam: float) -> np.ndarray:
    q, n = target.points[j], target.normals[j]
    r_g = np.einsum("ni,ni->n", p - q, n)
    J_g = np.concatenate([np.cross(p, n), n], axis=1)
    sg = np.sqrt(lam)
    J, r = [J_g * sg], [r_g * sg]
    if lam < 1.0:
        g = target.gradient[j]
        p_proj = p - r_g[:, None] * n
        i_proj = target.intensity[j] + np.einsum("ni,ni->n", p_proj - q, g)
        gm = -(g - np.einsum("ni,ni->n", g, n)[:, None] * n)  # -g^T (I - n n^T)
        sc = np.sqrt(1.0 - lam)
        J.append(np.concatenate([np.cross(p, gm), gm], axis=1) * sc)
        r.append((src_i - i_proj) * sc)
    J, r = np.concatenate(J), np.concatenate(r)
    H = J.T @ J + 1e-9 * np.eye(6)
    return -np.linalg.solve(H, J.T @ r)


def icp(source: np.ndarray, targets: list[Target], init: np.ndarray | None = None, conf: dict | None = None, seed: int = 0) -> ICPResult:
    """Align ``source`` (M, 6) to the prepared ``targets`` (one per scale, coarse to fine) from ``init`` (4, 4).

    conf: :data:`confs` keys (``iterations`` per scale, ``distance``, ``lambda_geometric``, ``max_source``,
    ``relative_change``). Returns an :class:`ICPResult`; fitness 0 when no source point finds a target point.
    """
    conf = {**confs["default"], **(conf or {})}
    if not targets:
        raise ValueError("icp needs at least one prepared target scale")
    source = np.asarray(source, np.float64)
    if source.ndim != 2 or source.shape[1] != 6:
        raise ValueError(f"source must be an (M, 6) cloud, got {source.shape}")
    iterations = conf["iterations"]
    iterations = [int(iterations)] * len(targets) if np.isscalar(iterations) else [int(x) for x in iterations]
    if len(iterations) != len(targets):
        raise ValueError(f"iterations must give one count per scale ({len(targets)}), got {iterations}")
    T = np.eye(4) if init is None else np.asarray(init, np.float64).copy()
    lam = float(conf["lambda_geometric"])
    rng = np.random.default_rng(seed)
    steps, fitness, rmse, count = 0, 0.0, np.inf, 0
    for target, n_iter in zip(targets, iterations):
        down = voxel_mean(source, target.voxel)
        if len(down) > conf["max_source"]:
            down = down[np.sort(rng.choice(len(down), int(conf["max_source"]), replace=False))]
        src, src_i = down[:, :3], intensity_of(down)
        max_dist = float(conf["distance"]) * target.voxel
        prev = (0.0, np.inf)
        for _ in range(n_iter):
            p, si, j, d, ok = _residuals(T, src, src_i, target, max_dist, lam)
            fitness, count = float(ok.mean()) if len(ok) else 0.0, int(ok.sum())
            rmse = float(np.sqrt(np.mean(d**2))) if count else np.inf
            if count < 6:
                break
            if abs(fitness - prev[0]) < conf["relative_change"] and abs(rmse - prev[1]) < conf["relative_change"]:
                break
            prev = (fitness, rmse)
            T = _exp(_step(p, si, j, target, lam)) @ T
            steps += 1
        _, si, j, d, ok = _residuals(T, src, src_i, target, max_dist, lam)
        fitness, count = float(ok.mean()) if len(ok) else 0.0, int(ok.sum())
        rmse = float(np.sqrt(np.mean(d**2))) if count else np.inf
    corr = 0.0
    if count >= 10 and si.std() > 1e-6 and target.intensity[j].std() > 1e-6:
        corr = float(np.corrcoef(si, target.intensity[j])[0, 1])
    return ICPResult(T, fitness, rmse, steps, count, corr)

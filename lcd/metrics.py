"""Cross-domain matching metrics (numpy only): top-1 accuracy, FPR95, precision-recall.

Row ``i`` of ``z_2d`` and row ``i`` of ``z_3d`` describe the same surface patch; every
other pairing is a negative. Distances are Euclidean, computed in float64.
The trainer's validation (:func:`lcd.training.train.evaluate`) and ``lcd eval matching``
both use these functions, so a figure means the same thing in both places.
"""

from __future__ import annotations

import numpy as np


def _check_pair(z_2d: np.ndarray, z_3d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z_2d, z_3d = np.asarray(z_2d, np.float64), np.asarray(z_3d, np.float64)
    if z_2d.ndim != 2 or z_2d.shape != z_3d.shape or z_2d.shape[0] < 2:
        raise ValueError(f"expected two (N, D) descriptor sets with N >= 2, got {z_2d.shape} and {z_3d.shape}")
    if not (np.isfinite(z_2d).all() and np.isfinite(z_3d).all()):
        raise ValueError("descriptors contain NaN or Inf")
    return z_2d, z_3d


def distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance matrix: a (N, D), b (M, D) -> (N, M) float64."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"expected (N, D) and (M, D) arrays, got {a.shape} and {b.shape}")
    d = np.einsum("ij,ij->i", a, a)[:, None] + np.einsum("ij,ij->i", b, b)[None, :] - 2.0 * (a @ b.T)
    return np.sqrt(np.maximum(d, 0.0))


def top1_accuracy(z_2d: np.ndarray, z_3d: np.ndarray) -> float:
    """Fraction of 2D descriptors whose nearest 3D descriptor is their match.

    z_2d, z_3d: (N, D) -> float in [0, 1]; chance level is 1 / N. Swap the arguments
    for 3D -> 2D.
    """
    z_2d, z_3d = _check_pair(z_2d, z_3d)
    return float((distances(z_2d, z_3d).argmin(1) == np.arange(len(z_2d))).mean())


def fpr95(z_2d: np.ndarray, z_3d: np.ndarray) -> float:
    """False-positive rate at 95% recall over all 2D-3D pairs.

    The distance threshold accepts 95% of the N matching pairs (linear-interpolated
    quantile); the result is the fraction of the N * (N - 1) non-matching pairs it also
    accepts (lower is better; about 0.95 for descriptors that carry no information).
    """
    z_2d, z_3d = _check_pair(z_2d, z_3d)
    d = distances(z_2d, z_3d)
    threshold = np.quantile(d.diagonal(), 0.95)
    negatives = d[~np.eye(len(d), dtype=bool)]
    return float((negatives <= threshold).mean())


def pooled_top1(z_2d: np.ndarray, z_3d: np.ndarray, pool_size: int, pools: int, seed: int = 0) -> dict:
    """Top-1 accuracy in both directions inside random pools of ``pool_size`` pairs.

    Each of ``pools`` pools is a random subset (without replacement) drawn from
    ``np.random.default_rng([seed, pool_size])``. Returns ``{"2d3d", "3d2d"}`` means over
    the pools, their standard deviations ``"2d3d_std", "3d2d_std"``, ``"pool_size"`` and
    ``"pools"``, plus ``"nn"``: for every query of every pool, its 2D -> 3D nearest
    distance and whether it is correct (for :func:`precision_recall`).
    """
    z_2d, z_3d = _check_pair(z_2d, z_3d)
    if not 2 <= pool_size <= len(z_2d):
        raise ValueError(f"pool_size must be in [2, {len(z_2d)}] (the number of pairs), got {pool_size}")
    if pools < 1:
        raise ValueError(f"pools must be >= 1, got {pools}")
    rng = np.random.default_rng([seed, pool_size])
    acc_23, acc_32, nn_d, nn_ok = [], [], [], []
    for _ in range(pools):
        idx = rng.choice(len(z_2d), pool_size, replace=False)
        d = distances(z_2d[idx], z_3d[idx])
        truth = np.arange(pool_size)
        j = d.argmin(1)
        acc_23.append(float((j == truth).mean()))
        acc_32.append(float((d.argmin(0) == truth).mean()))
        nn_d.append(d[truth, j])
        nn_ok.append(j == truth)
    return {
        "pool_size": int(pool_size),
        "pools": int(pools),
        "2d3d": float(np.mean(acc_23)),
        "3d2d": float(np.mean(acc_32)),
        "2d3d_std": float(np.std(acc_23)),
        "3d2d_std": float(np.std(acc_32)),
        "nn": (np.concatenate(nn_d), np.concatenate(nn_ok)),
    }


def precision_recall(nn_distance: np.ndarray, correct: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Precision-recall curve of nearest-neighbour matches, thresholding their distance.

    nn_distance: (Q,) distance of each query's nearest neighbour; correct: (Q,) bool,
    whether that neighbour is the true match. Accepting the matches with distance <= t:
    precision = correct accepted / accepted, recall = correct accepted / Q (so recall
    ends at the top-1 accuracy, where precision equals it too).
    Returns recall (Q,), precision (Q,) (in order of increasing threshold) and the
    average precision (the area under the step curve, sum of precision x recall steps).
    """
    nn_distance = np.asarray(nn_distance, np.float64)
    correct = np.asarray(correct, bool)
    if nn_distance.ndim != 1 or correct.shape != nn_distance.shape or not len(nn_distance):
        raise ValueError(f"expected two non-empty (Q,) arrays, got {nn_distance.shape} and {correct.shape}")
    order = np.argsort(nn_distance, kind="stable")
    hits = np.cumsum(correct[order])
    precision = hits / np.arange(1, len(order) + 1)
    recall = hits / len(order)
    ap = float(np.sum(precision * correct[order]) / len(order))
    return recall, precision, ap

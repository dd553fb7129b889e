"""VLAD aggregation of a descriptor set into one vector (numpy only).

``vlad``: hard-assign each descriptor to its nearest dictionary word, sum the
residuals per word, then normalise in three steps (Arandjelovic & Zisserman,
"All about VLAD", CVPR 2013): power (signed square root, damps bursty words),
intra (L2 per word block, so no single word dominates) and a global L2, so two
VLADs compare by inner product. The dictionary itself is trained elsewhere
(FAISS k-means in the service); this module only needs its centres.
"""

from __future__ import annotations

import numpy as np


def _check(descriptors: np.ndarray, centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(descriptors, dtype=np.float32)
    c = np.asarray(centers, dtype=np.float32)
    if c.ndim != 2 or len(c) == 0:
        raise ValueError(f"centers must have shape (C, D) with C >= 1, got {c.shape}")
    if x.ndim != 2 or x.shape[1] != c.shape[1]:
        raise ValueError(f"descriptors must have shape (K, {c.shape[1]}), got {x.shape}")
    if not (np.isfinite(x).all() and np.isfinite(c).all()):
        raise ValueError("descriptors and centers must be finite")
    return x, c


def assign(descriptors: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Nearest centre of each descriptor.

    descriptors: (K, D); centers: (C, D). Returns (K,) int64 in [0, C).
    """
    x, c = _check(descriptors, centers)
    d = np.einsum("ij,ij->i", c, c)[None, :] - 2.0 * (x @ c.T)
    return np.argmin(d, axis=1).astype(np.int64)


def vlad(descriptors: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """VLAD vector of one descriptor set.

    Args:
        descriptors: (K, D) float32, K >= 1.
        centers: (C, D) float32 dictionary.

    Returns:
        (C * D,) float32, unit L2 norm (word blocks in centre order); words no
        descriptor chose stay zero.
    """
    x, c = _check(descriptors, centers)
    if len(x) == 0:
        raise ValueError("vlad needs at least one descriptor")
    words = assign(x, c)
    v = np.zeros_like(c, dtype=np.float64)
    np.add.at(v, words, x.astype(np.float64) - c[words].astype(np.float64))
    v = np.sign(v) * np.sqrt(np.abs(v))
    norms = np.linalg.norm(v, axis=1, keepdims=True)
    v = np.divide(v, norms, out=np.zeros_like(v), where=norms > 0)
    v = v.reshape(-1)
    total = np.linalg.norm(v)
    if total > 0:
        v /= total
    return v.astype(np.float32)

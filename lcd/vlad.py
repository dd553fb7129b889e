"""VLAD aggregation of a descriptor set into one vector (numpy only).

``vlad``: hard-assign each descriptor to its nearest dictionary word, sum the
residuals per word, then normalise in three steps (Arandjelovic & Zisserman,
"All about VLAD", CVPR 2013): power (signed square root, damps bursty words),
intra (L2 per word block, so no single word dominates) and a global L2, so two
VLADs compare by inner product. ``fit_dictionary``: the dictionary, by seeded FAISS
k-means (FAISS is imported only there).
"""

from __future__ import annotations

import numpy as np

from lcd import checks
from lcd.errors import InvalidInput


def _checked(descriptors: np.ndarray, centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = checks.array(np.asarray(centers), "centers", ("C", "D"))
    x = checks.array(np.asarray(descriptors), "descriptors", ("K", c.shape[1]), nonempty=False)
    return x, c


def assign(descriptors: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Nearest centre of each descriptor.

    descriptors: (K, D); centers: (C, D). Returns (K,) int64 in [0, C).
    """
    x, c = _checked(descriptors, centers)
    d = np.einsum("ij,ij->i", c, c)[None, :] - 2.0 * (x @ c.T)
    return np.argmin(d, axis=1).astype(np.int64)


def vlad(descriptors: np.ndarray, centers: np.ndarray, power: bool = True, intra: bool = True) -> np.ndarray:
    """VLAD vector of one descriptor set.

    Args:
        descriptors: (K, D) float32, K >= 1.
        centers: (C, D) float32 dictionary.
        power: signed square root of the residual sums (the service's choice).
        intra: L2 normalisation of each word's block (the service's choice).

    Returns:
        (C * D,) float32, unit L2 norm (word blocks in centre order); words no
        descriptor chose stay zero.
    """
    x, c = _checked(descriptors, centers)
    if len(x) == 0:
        raise ValueError("vlad needs at least one descriptor")
    words = assign(x, c)
    # residual sums per word as one product: (C, K) membership @ (K, D), minus each word's count times its centre
    members = np.zeros((len(c), len(x)), np.float64)
    members[words, np.arange(len(x))] = 1.0
    v = members @ x.astype(np.float64) - np.bincount(words, minlength=len(c))[:, None] * c.astype(np.float64)
    if power:
        v = np.sign(v) * np.sqrt(np.abs(v))
    if intra:
        norms = np.linalg.norm(v, axis=1, keepdims=True)
        v = np.divide(v, norms, out=np.zeros_like(v), where=norms > 0)
    v = v.reshape(-1)
    total = np.linalg.norm(v)
    if total > 0:
        v /= total
    return v.astype(np.float32)


def fit_dictionary(descriptors: np.ndarray, clusters: int, seed: int, niter: int = 20) -> np.ndarray:
    """FAISS k-means dictionary.

    descriptors: (K, D) float32 with K >= clusters. Returns (clusters, D) float32.
    """
    import faiss  # the server extra; only dictionary fitting needs it

    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    if len(x) < clusters:
        raise InvalidInput(f"the VLAD dictionary needs at least {clusters} descriptors, got {len(x)}")
    # min_points_per_centroid=1: training on a single submap is the documented rule, not a mistake to warn about
    km = faiss.Kmeans(x.shape[1], clusters, niter=niter, seed=seed, verbose=False, min_points_per_centroid=1)
    km.train(x)
    return np.asarray(km.centroids, dtype=np.float32).reshape(clusters, x.shape[1])

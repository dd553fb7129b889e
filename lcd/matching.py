"""Nearest-neighbour matching of descriptor sets (numpy only).

Distances are Euclidean; on unit descriptors ``d^2 = 2 - 2 cos``. The full
distance matrix is never held at once: rows are processed in chunks.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from lcd import checks

_CHUNK_ELEMENTS = 1 << 24  # float32 entries of one distance block (64 MiB)


def _two_nearest(q: np.ndarray, db: np.ndarray, check: Callable[[], None] | None = None, back: bool = False):
    """For each row of ``q`` (N, D): nearest index in ``db`` (M, D), its distance and the second distance; with
    ``back``, also each row of ``db``'s nearest index in ``q``, from the same distance blocks (one product).

    Returns (idx (N,) int64, d1 (N,) float32, d2 (N,) float32[, back (M,) int64]); d2 is inf when M < 2.
    Ties go to the lower index.
    """
    n, m = len(q), len(db)
    idx = np.zeros(n, np.int64)
    d1 = np.empty(n, np.float32)
    d2 = np.full(n, np.inf, np.float32)
    back_i, back_d = np.zeros(m, np.int64), np.full(m, np.inf, np.float32)
    if n == 0 or m == 0:
        return (idx, d1, d2, back_i) if back else (idx, d1, d2)
    db_sq = np.einsum("ij,ij->i", db, db)
    step = max(1, _CHUNK_ELEMENTS // m)
    cols = np.arange(m)
    for s in range(0, n, step):
        if check is not None:
            check()
        qc = q[s : s + step]
        d = qc @ db.T
        d *= -2.0
        d += db_sq[None, :]
        d += np.einsum("ij,ij->i", qc, qc)[:, None]
        np.maximum(d, 0.0, out=d)
        rows = np.arange(len(qc))
        j = d.argmin(axis=1)
        v1 = d[rows, j]
        if back:
            ci = d.argmin(axis=0)
            cv = d[ci, cols]
            better = cv < back_d
            back_i[better], back_d[better] = ci[better] + s, cv[better]
        idx[s : s + step] = j
        d1[s : s + step] = np.sqrt(v1)
        if m >= 2:
            d[rows, j] = np.inf
            d2[s : s + step] = np.sqrt(d.min(axis=1))
    return (idx, d1, d2, back_i) if back else (idx, d1, d2)


def match_descriptors(
    a: np.ndarray,
    b: np.ndarray,
    mutual: bool = True,
    ratio: float | None = None,
    max_distance: float | None = None,
    check: Callable[[], None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Match each descriptor of ``a`` to its nearest neighbour in ``b``.

    Args:
        a: (N, D) descriptors.
        b: (M, D) descriptors, same D.
        mutual: keep (i, j) only if i is also the nearest neighbour of j in ``a``.
        ratio: Lowe's test, keep if d1 < ratio * d2 (d2: second nearest in ``b``;
            a match passes when ``b`` has a single row). None: off.
        max_distance: keep if d1 <= max_distance. None: off.
        check: called before each block of rows (a deadline or cancellation check that raises).

    Returns:
        matches: (L, 2) int64 pairs [i, j], sorted by i.
        distances: (L,) float32 Euclidean distances of the pairs.

    Raises:
        ValueError: wrong shapes, different D, NaN/Inf, or a bad ratio / max_distance.
    """
    a = checks.array(a, "a", ("N", "D"), nonempty=False)
    b = checks.array(b, "b", ("M", "D"), nonempty=False)
    if a.shape[1] != b.shape[1]:
        raise checks.InvalidInput(f"a and b must have the same descriptor size, got {a.shape[1]} and {b.shape[1]}")
    if ratio is not None:
        ratio = checks.number(ratio, "ratio", 0.0, 1.0, lo_open=True)
    if max_distance is not None:
        max_distance = checks.number(max_distance, "max_distance", 0.0)
    if len(a) == 0 or len(b) == 0:
        return np.empty((0, 2), np.int64), np.empty(0, np.float32)
    j, d1, d2, back = _two_nearest(a, b, check, back=True)
    keep = np.ones(len(a), bool)
    if mutual:
        keep &= back[j] == np.arange(len(a))
    if ratio is not None:
        keep &= d1 < ratio * d2
    if max_distance is not None:
        keep &= d1 <= max_distance
    i = np.flatnonzero(keep)
    return np.stack([i, j[i]], axis=1).astype(np.int64), d1[i].astype(np.float32)

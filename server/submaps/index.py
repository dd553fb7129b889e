"""The searchable side of a submap store: VLAD vectors in a FAISS index chosen by size.

Index choice (:class:`VladIndex`, chosen from the store's size whenever it (re)builds):
below ``ivf_threshold`` submaps (default 100k) exact inner product
(``IndexIDMap2(IndexFlatIP)`` over the C*D-dimensional VLADs, 16384-D for the release
model); from there on the VLADs are PCA-reduced (default 256-D, fitted on at most
``pca_train`` of them) and searched by an ``IndexIVFFlat`` with nlist = 4 sqrt(N) lists
and ``nprobe`` probes. The switch happens inside the write that reaches the threshold;
it drops back to exact search below half the threshold (hysteresis, so a store at the
boundary does not rebuild on every call), and an IVF index is re-trained when the store
has doubled since it was trained. A rebuild reads the vectors from the exact index
(switching up) or from the store (otherwise); the new index replaces the old one only
once it is complete, and the stored submaps are never touched, so none is lost.

PCA: FAISS's ``PCAMatrix`` goes through the n x n Gram matrix when n < d (a d x d
covariance otherwise), then builds the full d x n matrix of all n directions; it took
minutes for 4096 16384-D vectors on two (busy) cores. :func:`fit_pca` does the Gram
eigendecomposition in numpy on at most ``pca_train`` (2048) vectors and keeps only the
r retained directions.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable, Iterable, Iterator

import faiss
import numpy as np

log = logging.getLogger("lcd.server")

index_confs = {
    # exact up to 100k submaps (at 16384-D that is 6.5 GB of float32 VLADs); beyond, PCA-256 + IVF.
    # pca_train: vectors the PCA is fitted on (8x its output size); train_per_list: IVF k-means
    # points per list (faiss warns below 39); kmeans_iter: its iterations; nlist = lists_per_sqrt * sqrt(N)
    "default": {"ivf_threshold": 100_000, "pca_dim": 256, "nprobe": 128, "pca_train": 2048, "lists_per_sqrt": 4.0, "train_per_list": 40, "kmeans_iter": 10},
}
MIN_IVF_THRESHOLD = 16  # below this an IVF index has too few vectors to fit a PCA and lists on
BUILD_CHUNK = 256  # vectors per add while (re)building


def fit_pca(x: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and top principal directions of a sample, through its n x n Gram matrix.

    x: (n, d) float32 with n >= 2; with n a few thousand and d = 16384 the Gram matrix
    (n^2 d) is far cheaper than the d x d covariance (n d^2), and its eigenvectors v give
    the directions X^T v / sqrt(w). Returns mean (d,) float32 and components (d, r) float32
    with orthonormal columns, r = min(dim, d, n - 1) less directions of (numerically) zero variance.
    """
    x = np.asarray(x, np.float32)
    if x.ndim != 2 or len(x) < 2 or dim < 1:
        raise ValueError(f"fit_pca needs (n >= 2, d) vectors and dim >= 1, got {x.shape} and dim={dim}")
    n, d = x.shape
    r = min(dim, d, n - 1)
    mean = x.mean(axis=0)
    xc = x - mean
    w, v = np.linalg.eigh((xc @ xc.T).astype(np.float64))
    w, v = w[::-1][:r], v[:, ::-1][:, :r]
    keep = w > max(float(w[0]), 0.0) * 1e-9 if w[0] > 0 else np.zeros(len(w), bool)
    if not keep.any():
        raise ValueError(f"fit_pca: the {n} sample vectors have no variance")
    comps = xc.T @ (v[:, keep] / np.sqrt(w[keep])).astype(np.float32)
    return mean.astype(np.float32), np.ascontiguousarray(comps, dtype=np.float32)


def choose_kind(n: int, current: str | None, threshold: int) -> str:
    """The index kind for n submaps: "ivf" from ``threshold`` on, and while an IVF index
    exists down to ``threshold // 2`` (hysteresis); "flat" otherwise."""
    if n >= threshold or (current == "ivf" and n >= threshold // 2):
        return "ivf"
    return "flat"


class FlatIndex:
    """Exact inner product over the full VLADs (``IndexIDMap2(IndexFlatIP)``).

    dim: the VLAD size C * D. Labels are int64 ids chosen by the caller.
    """

    kind = "flat"

    def __init__(self, dim: int):
        self.dim = dim
        self.built_size = 0
        self._index = faiss.IndexIDMap2(faiss.IndexFlatIP(dim))

    @property
    def ntotal(self) -> int:
        return int(self._index.ntotal)

    def add(self, labels: np.ndarray, x: np.ndarray) -> None:
        """labels: (B,) int64; x: (B, dim) float32 unit VLADs."""
        self._index.add_with_ids(np.ascontiguousarray(x, np.float32), np.asarray(labels, np.int64))

    def remove(self, labels: np.ndarray) -> None:
        self._index.remove_ids(np.asarray(labels, np.int64))

    def search(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """x: (Q, dim) -> scores (Q, k') float32 inner products and labels (Q, k') int64, k' = min(k, ntotal)."""
        return self._index.search(np.ascontiguousarray(x, np.float32), min(k, self.ntotal))

    def chunks(self, rng: np.random.Generator, size: int = BUILD_CHUNK) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Every stored (labels, vectors), copied out in chunks, in a random order (so the first
        vectors a builder sees are a fair sample); the index must not change meanwhile."""
        n = self.ntotal
        if n == 0:
            return
        inner = faiss.downcast_index(self._index.index)
        xb = faiss.rev_swig_ptr(inner.get_xb(), n * self.dim).reshape(n, self.dim)
        ids = faiss.vector_to_array(self._index.id_map)
        order = rng.permutation(n)
        for s in range(0, n, size):
            pick = np.sort(order[s : s + size])
            yield ids[pick].copy(), xb[pick].copy()

    def info(self) -> dict:
        return {"kind": self.kind, "size": self.ntotal, "dim": self.dim}


class IvfIndex:
    """PCA-reduced VLADs in an ``IndexIVFFlat``: approximate inner-product search.

    For unit vectors x . y = 1 - |x - y|^2 / 2, so the lists hold the reduced vectors
    under L2 (which, unlike an inner product after centring, ranks the same as the
    inner product of the PCA-projected vectors) and ``search`` reports
    1 - |P(x - y)|^2 / 2: the VLAD inner product, over-estimated by the variance the
    PCA drops (exact for the retained directions).

    dim: the VLAD size; mean (dim,), components (dim, r) from :func:`fit_pca`.
    """

    kind = "ivf"

    def __init__(self, dim: int, mean: np.ndarray, components: np.ndarray, nlist: int, nprobe: int, seed: int = 0, kmeans_iter: int = 10):
        self.dim = dim
        self.components = components
        self.bias = (mean @ components).astype(np.float32)
        self.reduced_dim = components.shape[1]
        self.nlist = nlist
        self.built_size = 0
        self.quantizer = faiss.IndexFlatL2(self.reduced_dim)  # kept referenced: the IVF index points at it
        self._index = faiss.IndexIVFFlat(self.quantizer, self.reduced_dim, nlist, faiss.METRIC_L2)
        self._index.cp.seed = seed
        self._index.cp.niter = kmeans_iter
        self._index.cp.min_points_per_centroid = 1  # small trees are a choice here, not a mistake to warn about
        self._index.nprobe = min(nprobe, nlist)

    @property
    def ntotal(self) -> int:
        return int(self._index.ntotal)

    @property
    def nprobe(self) -> int:
        """Lists visited per search (at most nlist)."""
        return int(self._index.nprobe)

    @nprobe.setter
    def nprobe(self, value: int) -> None:
        if value < 1:
            raise ValueError(f"nprobe must be >= 1, got {value}")
        self._index.nprobe = min(int(value), self.nlist)

    def reduce(self, x: np.ndarray) -> np.ndarray:
        """(B, dim) VLADs -> (B, r) float32 PCA coordinates."""
        return np.ascontiguousarray(np.asarray(x, np.float32) @ self.components - self.bias)

    def train(self, y: np.ndarray) -> None:
        """Fit the lists' centroids on reduced vectors y (n, r), n >= nlist."""
        self._index.train(np.ascontiguousarray(y, np.float32))
        self._index.set_direct_map_type(faiss.DirectMap.Hashtable)  # remove_ids without scanning every list

    def add_reduced(self, labels: np.ndarray, y: np.ndarray) -> None:
        self._index.add_with_ids(np.ascontiguousarray(y, np.float32), np.asarray(labels, np.int64))

    def add(self, labels: np.ndarray, x: np.ndarray) -> None:
        self.add_reduced(labels, self.reduce(x))

    def remove(self, labels: np.ndarray) -> None:
        self._index.remove_ids(np.asarray(labels, np.int64))

    def search(self, x: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """x: (Q, dim) -> scores (Q, k') float32 (see the class docstring) and labels (Q, k') int64, -1 past the hits."""
        dist, labels = self._index.search(self.reduce(x), min(k, self.ntotal))
        return (1.0 - dist / 2.0).astype(np.float32), labels

    def info(self) -> dict:
        return {"kind": self.kind, "size": self.ntotal, "dim": self.dim, "reduced_dim": self.reduced_dim, "nlist": self.nlist, "nprobe": self.nprobe, "trained_on": self.built_size}


def build_index(kind: str, dim: int, chunks: Iterable[tuple[np.ndarray, np.ndarray]], conf: dict | None = None, seed: int = 0) -> FlatIndex | IvfIndex:
    """A new index of ``kind`` ("flat" or "ivf") over the (labels (B,), vectors (B, dim)) chunks.

    IVF: the PCA is fitted on the first ``pca_train`` vectors (stream them in a random
    order), every vector is reduced, the lists are trained on a seeded sample of
    ``train_per_list`` * nlist of them, nlist = ``lists_per_sqrt`` * sqrt(N). With fewer
    than ``MIN_IVF_THRESHOLD`` vectors in all it builds a flat index instead.
    """
    conf = {**index_confs["default"], **(conf or {})}
    if kind not in ("flat", "ivf"):
        raise ValueError(f"index kind must be 'flat' or 'ivf', got {kind!r}")
    if kind == "flat":
        index = FlatIndex(dim)
        for labels, x in chunks:
            index.add(labels, x)
        index.built_size = index.ntotal
        return index
    head: list[np.ndarray] = []
    head_labels: list[np.ndarray] = []
    reduced: list[np.ndarray] = []
    all_labels: list[np.ndarray] = []
    pca = None

    def fit(x_head: list[np.ndarray], labels_head: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        mean, comps = fit_pca(np.concatenate(x_head)[: conf["pca_train"]], conf["pca_dim"])
        bias = mean @ comps
        reduced.extend(h @ comps - bias for h in x_head)
        all_labels.extend(labels_head)
        return mean, comps, bias

    for labels, x in chunks:
        if pca is None:
            head.append(np.asarray(x, np.float32))
            head_labels.append(np.asarray(labels, np.int64))
            if sum(len(h) for h in head) >= conf["pca_train"]:
                pca = fit(head, head_labels)
                head, head_labels = [], []
        else:
            reduced.append(np.asarray(x, np.float32) @ pca[1] - pca[2])
            all_labels.append(np.asarray(labels, np.int64))
    if pca is None:
        if sum(len(h) for h in head) < MIN_IVF_THRESHOLD:  # too few to reduce and cluster: exact search is the right index anyway
            return build_index("flat", dim, zip(head_labels, head))
        pca = fit(head, head_labels)
    y = np.concatenate(reduced).astype(np.float32)
    labels = np.concatenate(all_labels)
    n = len(y)
    nlist = int(np.clip(round(conf["lists_per_sqrt"] * np.sqrt(n)), 1, n))
    index = IvfIndex(dim, pca[0], pca[1], nlist, conf["nprobe"], seed, conf["kmeans_iter"])
    rng = np.random.default_rng(seed)
    train = np.sort(rng.choice(n, min(n, conf["train_per_list"] * nlist), replace=False))
    index.train(y[train])
    for s in range(0, n, 65536):
        index.add_reduced(labels[s : s + 65536], y[s : s + 65536])
    index.built_size = n
    return index


class VladIndex:
    """The searchable side of a store: one VLAD vector per submap id, in a FAISS index chosen by size.

    Thread-safe. ``put`` / ``delete`` / ``search`` run on the caller's thread (the service's
    compute thread). When the size calls for another index kind (or an IVF index has
    doubled), a background thread builds the new index from a snapshot while the old one
    keeps serving; the writes that arrive meanwhile are journaled and replayed onto the new
    index before it is swapped in, so no write is lost and inference never waits for a
    rebuild. ``vectors(ids)`` (the store's) supplies full VLADs for an IVF rebuild, whose
    index keeps only the reduced ones.
    """

    def __init__(self, dim: int, conf: dict, seed: int, vectors: Callable[[list[str]], Iterator[tuple[str, np.ndarray]]], background: bool = True):
        self.dim, self.conf, self.seed, self._vectors, self.background = dim, conf, seed, vectors, background
        self._lock = threading.RLock()
        self._labels: dict[str, int] = {}
        self._ids: dict[int, str] = {}
        self._next = 0
        self.index: FlatIndex | IvfIndex = FlatIndex(dim)
        self._journal: list[tuple[str, str, np.ndarray | None]] | None = None  # writes during a rebuild
        self._builder: threading.Thread | None = None
        self.rebuilds = 0

    def __len__(self) -> int:
        return len(self._labels)

    @property
    def info(self) -> dict:
        with self._lock:
            return {**self.index.info(), "threshold": self.conf["ivf_threshold"], "rebuilding": self._builder is not None}

    def load(self, items: Iterable[tuple[str, np.ndarray]], count: int) -> None:
        """Start-up: index ``count`` (id, VLAD) pairs at once, in the kind their number calls for."""
        kind = choose_kind(count, None, self.conf["ivf_threshold"])

        def chunks():
            labels, vecs = [], []
            for sid, v in items:
                labels.append(self._label(sid))
                vecs.append(v)
                if len(labels) == BUILD_CHUNK:
                    yield np.array(labels, np.int64), np.stack(vecs)
                    labels, vecs = [], []
            if labels:
                yield np.array(labels, np.int64), np.stack(vecs)

        with self._lock:
            self.index = build_index(kind, self.dim, chunks(), self.conf, self.seed)

    def _label(self, sid: str) -> int:
        label = self._next
        self._next += 1
        self._labels[sid] = label
        self._ids[label] = sid
        return label

    def put(self, sid: str, vector: np.ndarray) -> None:
        """Index (or re-index) one submap's VLAD (dim,)."""
        with self._lock:
            old = self._labels.pop(sid, None)
            if old is not None:
                del self._ids[old]
                self.index.remove(np.array([old], np.int64))
            label = self._label(sid)
            self.index.add(np.array([label], np.int64), np.asarray(vector, np.float32)[None])
            if self._journal is not None:
                self._journal.append(("put", sid, np.asarray(vector, np.float32)))
        self._maybe_rebuild()

    def delete(self, sid: str) -> None:
        with self._lock:
            label = self._labels.pop(sid, None)
            if label is None:
                return
            del self._ids[label]
            self.index.remove(np.array([label], np.int64))
            if self._journal is not None:
                self._journal.append(("delete", sid, None))
        self._maybe_rebuild()

    def search(self, vector: np.ndarray, k: int) -> list[tuple[str, float]]:
        """The ``k`` best (id, score) for one VLAD (dim,), best first."""
        with self._lock:
            if self.index.ntotal == 0:
                return []
            scores, labels = self.index.search(np.asarray(vector, np.float32)[None], k)
            return [(self._ids[int(lab)], float(sc)) for sc, lab in zip(scores[0], labels[0]) if lab >= 0 and int(lab) in self._ids]

    # -- rebuilds ----------------------------------------------------------------------
    def _maybe_rebuild(self) -> None:
        with self._lock:
            if self._builder is not None:
                return
            n, current = len(self._labels), self.index
            kind = choose_kind(n, current.kind, self.conf["ivf_threshold"])
            regrow = kind == current.kind == "ivf" and n >= 2 * current.built_size
            if kind == current.kind and not regrow:
                return
            snapshot = dict(self._labels)
            flat_copy = list(current.chunks(np.random.default_rng(self.seed + n))) if current.kind == "flat" else None
            self._journal = []
            self._builder = threading.Thread(target=self._rebuild, args=(kind, snapshot, flat_copy), name="lcd-index-rebuild", daemon=True)
            builder = self._builder
        if self.background:
            builder.start()
        else:
            builder.run()

    def _rebuild(self, kind: str, snapshot: dict[str, int], flat_copy: list | None) -> None:
        t0 = time.monotonic()
        old_kind = self.index.kind
        try:
            if flat_copy is not None:  # the exact index holds every full VLAD
                chunks = iter(flat_copy)
            else:  # a reduced one does not: read them from the store
                ids = list(snapshot)
                order = np.random.default_rng(self.seed + len(ids)).permutation(len(ids))

                def from_store():
                    for start in range(0, len(ids), BUILD_CHUNK):
                        part = [ids[i] for i in order[start : start + BUILD_CHUNK]]
                        got = list(self._vectors(part))
                        if got:
                            yield np.array([snapshot[sid] for sid, _ in got], np.int64), np.stack([v for _, v in got])

                chunks = from_store()
            new = build_index(kind, self.dim, chunks, self.conf, self.seed)
        except Exception:  # the old index is complete and correct: keep serving with it
            log.exception("submaps: rebuilding the %s index as %s failed; keeping the %s index", old_kind, kind, old_kind)
            with self._lock:
                self._journal, self._builder = None, None
            return
        with self._lock:
            for op, sid, vector in self._journal or ():  # the writes that came during the build
                old = snapshot.pop(sid, None)
                if old is not None:
                    new.remove(np.array([old], np.int64))
                if op == "put":
                    label = self._labels[sid] if sid in self._labels else None
                    if label is not None:
                        new.add(np.array([label], np.int64), vector[None])
                        snapshot[sid] = label
            self.index = new
            self._journal, self._builder = None, None
            self.rebuilds += 1
        log.info("submaps: %s index -> %s index over %d submaps in %.1f s (off the compute thread)", old_kind, new.kind, new.ntotal, time.monotonic() - t0)
        self._maybe_rebuild()  # the size may have crossed again meanwhile

    def wait(self, timeout: float | None = None) -> None:
        """Block until no rebuild is running (tests, shutdown)."""
        t_end = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._lock:
                builder = self._builder
            if builder is None:
                return
            builder.join(None if t_end is None else max(0.0, t_end - time.monotonic()))
            if t_end is not None and time.monotonic() >= t_end:
                return

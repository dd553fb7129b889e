"""Submap store: point descriptors per submap, one VLAD vector each, a FAISS index, on disk.

Layout of ``data_dir``::

    store.json          format, model name, point-encoder sha256, descriptor size, dictionary size
    dictionary.npy      (C, D) float32 VLAD dictionary (C = 64 words)
    submaps/<id>.npz    descriptors (K, D) float32, keypoints (K, 3) float32, record (JSON)

The FAISS index is derived state: it is rebuilt from the stored descriptors at
start-up, so the files above are the only thing that must survive a crash. Every
write is atomic: a temp file in the same folder, fsync, ``os.replace``, fsync of
the folder; a call returns (and the API acknowledges) only after that, so a crash
mid-write leaves either the old file or the new one, never a torn one.

Index choice (:class:`VladIndex`, chosen by the store from its size whenever it
(re)builds): below ``ivf_threshold`` submaps (default 100k) exact inner product
(``IndexIDMap2(IndexFlatIP)`` over the C*D-dimensional VLADs, 16384-D for the
release model); from there on the VLADs are PCA-reduced (default 256-D, fitted on
at most ``pca_train`` of them) and searched by an ``IndexIVFFlat`` with
nlist = 4 sqrt(N) lists and ``nprobe`` probes. The switch happens inside the
``add`` that reaches the threshold; it drops back to exact search below half the
threshold (hysteresis, so a store at the boundary does not rebuild on every
call), and an IVF index is re-trained when the store has doubled since it was
trained. A rebuild reads the vectors from the exact index (switching up) or
recomputes them from the submap files (otherwise); the new index replaces the old
one only once it is complete, and the files are never touched, so no submap is
lost. ``index_info`` says which index is in use.

PCA: FAISS's ``PCAMatrix`` goes through the n x n Gram matrix when n < d (a d x d
covariance otherwise), then builds the full d x n matrix of all n directions; it took
minutes for 4096 16384-D vectors on two (busy) cores. :func:`fit_pca` does the Gram
eigendecomposition in numpy on at most ``pca_train`` (2048) vectors and keeps only
the r retained directions.

Dictionary rule (deterministic and explicit): the dictionary is fitted ONCE, by
FAISS k-means (seed ``settings.seed``), on the point descriptors of the first
submap added to an empty store; that submap must therefore have at least C
descriptors. It is persisted before that submap and never changes afterwards
(deleting every submap keeps it), so stored VLADs and queries always share it.
A store is tied to the model that wrote it: opening it with another model fails.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import faiss
import numpy as np

from lcd.vlad import fit_dictionary as train_dictionary, vlad  # noqa: F401  (train_dictionary re-exported)

from lcd.errors import InvalidInput, NotFound

log = logging.getLogger("lcd.server")

FORMAT = "lcd-submaps/1"
ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
MAX_METADATA_BYTES = 64 * 1024


class StoreError(RuntimeError):
    """A data folder this service cannot open (another model wrote it, bad files)."""


def fsync_dir(path: Path) -> None:
    """Make a rename or unlink in ``path`` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, write) -> None:
    """Write ``path`` atomically: ``write(fileobj)`` into a temp file, fsync, rename, fsync the folder."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    fsync_dir(path.parent)


def check_id(submap_id: Any) -> str:
    """A submap id is 1-128 characters of [A-Za-z0-9._-], starting with a letter or digit."""
    if not isinstance(submap_id, str) or not ID_PATTERN.fullmatch(submap_id):
        raise InvalidInput(f"submap id must be 1-128 characters of letters, digits, '.', '_' or '-', starting with a letter or digit; got {submap_id!r}")
    return submap_id


# --------------------------------------------------------------------------- the index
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


def file_name(submap_id: str) -> str:
    """The file of a submap: its id in lower case plus a hash of the exact id, so ids that differ only
    in case ("Room", "room") never share a file on a case-insensitive volume."""
    return f"{submap_id.lower()}.{hashlib.sha256(submap_id.encode()).hexdigest()[:12]}.npz"


class SubmapStore:
    """Submaps of one data folder, searchable by VLAD inner product.

    Writers (``add``, ``remove``) are serialised by the service (one at a time, on its
    compute thread); ``search``, ``list``, ``get`` may run at any time.

    Args:
        root: the data folder (created if missing).
        descriptor_dim: D of the served model.
        model_id: identifies the served model ({"model": name, "point_encoder_sha256": ...}).
        clusters: dictionary size C (the vocabulary's rows when one is given).
        seed: k-means, PCA and IVF seed.
        vocabulary: (C, D) float32 VLAD dictionary that ships with the model (``model.json``
            ``vocabulary``); None: fitted on the first submap of an empty store (older bundles).
        ivf_threshold, pca_dim, nprobe, pca_train: the index settings (``index_confs["default"]``).
        background_rebuilds: build a new index kind off the caller's thread (False in some tests).
    """

    def __init__(
        self,
        root: str | Path,
        descriptor_dim: int,
        model_id: dict[str, str],
        clusters: int = 64,
        seed: int = 0,
        *,
        vocabulary: np.ndarray | None = None,
        ivf_threshold: int | None = None,
        pca_dim: int | None = None,
        nprobe: int | None = None,
        pca_train: int | None = None,
        background_rebuilds: bool = True,
    ):
        self.root = Path(root)
        self.dim = descriptor_dim
        self.seed = seed
        self.model_id = model_id
        self.vocabulary_given = vocabulary is not None
        if vocabulary is not None:
            vocabulary = np.ascontiguousarray(vocabulary, np.float32)
            if vocabulary.ndim != 2 or vocabulary.shape[1] != descriptor_dim:
                raise StoreError(f"the vocabulary must be (C, {descriptor_dim}), got {vocabulary.shape}")
            clusters = len(vocabulary)
        self.clusters = clusters
        self.centers: np.ndarray | None = vocabulary
        given = {"ivf_threshold": ivf_threshold, "pca_dim": pca_dim, "nprobe": nprobe, "pca_train": pca_train}
        self.index_conf = {**index_confs["default"], **{k: int(v) for k, v in given.items() if v is not None}}
        minima = {"ivf_threshold": MIN_IVF_THRESHOLD, "pca_dim": 1, "nprobe": 1, "pca_train": 2}
        bad = {k: self.index_conf[k] for k, m in minima.items() if self.index_conf[k] < m}
        if bad:
            raise ValueError(f"submap index settings {bad} too small; minima: {minima}")
        self._lock = threading.Lock()
        self._records: dict[str, dict] = {}
        self._files: dict[str, Path] = {}
        self.vlads = VladIndex(self.vlad_dim, self.index_conf, seed, self._read_vlads, background_rebuilds)
        (self.root / "submaps").mkdir(parents=True, exist_ok=True)
        self._open()

    @property
    def vlad_dim(self) -> int:
        """Size C * D of one VLAD vector."""
        return self.clusters * self.dim

    @property
    def index(self) -> FlatIndex | IvfIndex:
        return self.vlads.index

    @property
    def index_info(self) -> dict:
        """Which index is in use: {"kind": "flat"|"ivf", "size", "dim", "threshold", "rebuilding"[, "reduced_dim", "nlist", "nprobe", "trained_on"]}."""
        return self.vlads.info

    # -- start-up ----------------------------------------------------------------------
    def _expected_meta(self) -> dict:
        meta = {"format": FORMAT, **self.model_id, "descriptor_dim": self.dim, "clusters": self.clusters}
        if self.vocabulary_given:
            meta["vocabulary_sha256"] = hashlib.sha256(self.centers.tobytes()).hexdigest()
        return meta

    def _open(self) -> None:
        meta_path = self.root / "store.json"
        expected = self._expected_meta()
        if meta_path.exists():
            meta = json.loads(meta_path.read_text())
            diff = {k: (meta.get(k), v) for k, v in expected.items() if meta.get(k) != v}
            if diff:
                raise StoreError(
                    f"{self.root} holds submaps of another model, vocabulary or layout ({diff}: stored vs served); "
                    "use another --data-dir (its VLADs cannot be compared with this model's)"
                )
        else:
            atomic_write(meta_path, lambda f: f.write(json.dumps(expected, indent=2).encode()))
        dict_path = self.root / "dictionary.npy"
        if not self.vocabulary_given and dict_path.exists():
            centers = np.load(dict_path)
            if centers.shape != (self.clusters, self.dim):
                raise StoreError(f"{dict_path}: shape {centers.shape}, expected {(self.clusters, self.dim)}")
            self.centers = centers.astype(np.float32)
        for leftover in self.root.rglob(".*.tmp"):  # a crash mid-write; never acknowledged
            leftover.unlink(missing_ok=True)
        # start-up reads each file's record and stored VLAD, not its descriptors
        entries: dict[str, tuple[dict, Path, np.ndarray, int]] = {}
        for path in sorted((self.root / "submaps").glob("*.npz")):
            try:
                record, vector, version = self._read_head(path)
            except Exception as exc:  # atomic writes make this a foreign or damaged file
                log.error("submaps: skipping unreadable %s (%s)", path, exc)
                continue
            if self.centers is None:
                raise StoreError(f"{path} exists but {dict_path} does not; the folder was not written by this service")
            sid = record["id"]
            if sid in entries:  # a crash between writing a renamed file and removing the old one: the newest wins
                keep, drop = sorted([entries[sid], (record, path, vector, version)], key=lambda e: e[3], reverse=True)
                drop[1].unlink(missing_ok=True)
                entries[sid] = keep
            else:
                entries[sid] = (record, path, vector, version)
        for sid, (record, path, _, _) in entries.items():
            self._records[sid], self._files[sid] = record, path
        order = np.random.default_rng(self.seed).permutation(len(entries))  # an IVF build fits its PCA on the first vectors
        ids = list(entries)
        self.vlads.load(((ids[i], entries[ids[i]][2]) for i in order), len(ids))
        log.info("submaps: %d loaded from %s (%s index)", len(self._records), self.root, self.index.kind)

    def _read_head(self, path: Path) -> tuple[dict, np.ndarray, int]:
        """The record, the VLAD and the write version (ns) of a submap file (older files get their VLAD computed)."""
        with np.load(path, allow_pickle=False) as z:
            record = json.loads(bytes(z["record"]).decode())
            version = int(z["version"]) if "version" in z.files else 0
            if "vlad" in z.files and z["vlad"].shape == (self.vlad_dim,):
                return record, z["vlad"].astype(np.float32), version
            descriptors = z["descriptors"].astype(np.float32)
        if self.centers is None:
            raise StoreError(f"{path} has no VLAD and the store has no dictionary")
        return record, vlad(descriptors, self.centers), version

    def _read_vlads(self, ids: list[str]) -> Iterator[tuple[str, np.ndarray]]:
        for sid in ids:
            path = self._files.get(sid)
            if path is None:
                continue
            try:
                yield sid, self._read_head(path)[1]
            except Exception as exc:
                log.error("submaps: %r left out of the rebuilt index: its file is unreadable (%s)", sid, exc)

    @staticmethod
    def _read(path: Path) -> tuple[dict, np.ndarray, np.ndarray]:
        with np.load(path, allow_pickle=False) as z:
            record = json.loads(bytes(z["record"]).decode())
            return record, z["descriptors"].astype(np.float32), z["keypoints"].astype(np.float32)

    def _path(self, submap_id: str) -> Path:
        return self.root / "submaps" / file_name(submap_id)

    # -- API ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._records)

    def __contains__(self, submap_id: object) -> bool:
        return submap_id in self._records

    def add(self, submap_id: str, descriptors: np.ndarray, keypoints: np.ndarray, metadata: dict, num_points: int, extra: dict | None = None) -> dict:
        """Store (or replace) a submap and index its VLAD vector; returns once the file is durable.

        Args:
            descriptors: (K, D) float32 point descriptors, K >= 1 (>= C for the first submap
                of a store without a vocabulary).
            keypoints: (K, 3) float32 where they were computed.
            metadata: JSON object, stored as given.
        Returns:
            the stored record: id, metadata, num_points, num_descriptors, created, ...
        """
        check_id(submap_id)
        if descriptors.ndim != 2 or descriptors.shape[1] != self.dim or len(descriptors) == 0:
            raise InvalidInput(f"submap {submap_id!r}: expected (K >= 1, {self.dim}) descriptors, got {descriptors.shape}")
        if self.centers is None:
            if len(descriptors) < self.clusters:
                raise InvalidInput(
                    f"submap {submap_id!r} has {len(descriptors)} descriptors; the first submap of a store fits the "
                    f"{self.clusters}-word VLAD dictionary and needs at least {self.clusters} (a larger cloud, or a smaller voxel size)"
                )
            centers = train_dictionary(descriptors, self.clusters, self.seed)
            atomic_write(self.root / "dictionary.npy", lambda f: np.save(f, centers))
            self.centers = centers
            log.info("submaps: fitted the %d-word dictionary on %r (%d descriptors)", self.clusters, submap_id, len(descriptors))
        record = {
            "id": submap_id,
            "metadata": metadata,
            "num_points": int(num_points),
            "num_descriptors": int(len(descriptors)),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            **(extra or {}),
        }
        payload = np.frombuffer(json.dumps(record).encode(), dtype=np.uint8)
        vector = vlad(descriptors, self.centers)

        def write(f):
            np.savez(f, descriptors=descriptors.astype(np.float32), keypoints=keypoints.astype(np.float32), record=payload, vlad=vector,
                     version=np.int64(time.time_ns()))  # fmt: skip

        path = self._path(submap_id)
        atomic_write(path, write)
        old = self._files.get(submap_id)
        if old is not None and old != path:  # a file of an older layout: the new one replaces it
            old.unlink(missing_ok=True)
            fsync_dir(old.parent)
        with self._lock:
            self._records[submap_id], self._files[submap_id] = record, path
        self.vlads.put(submap_id, vector)
        return record

    def remove(self, submap_id: str) -> None:
        """Delete a submap (file and index entry). Raises NotFound."""
        record = self.get(submap_id)
        path = self._files[record["id"]]
        path.unlink(missing_ok=True)
        fsync_dir(path.parent)
        with self._lock:
            del self._records[submap_id]
            del self._files[submap_id]
        self.vlads.delete(submap_id)

    def get(self, submap_id: str) -> dict:
        """The record of a submap. Raises NotFound."""
        with self._lock:
            record = self._records.get(submap_id) if isinstance(submap_id, str) else None
        if record is None:
            raise NotFound(f"no submap with id {submap_id!r}")
        return record

    def arrays(self, submap_id: str) -> tuple[np.ndarray, np.ndarray]:
        """Stored descriptors (K, D) float32 and keypoints (K, 3) float32 of a submap (read
        from its file: they are not kept in memory). Raises NotFound."""
        self.get(submap_id)
        try:
            _, descriptors, keypoints = self._read(self._files[submap_id])
        except (FileNotFoundError, KeyError):  # deleted since get()
            raise NotFound(f"no submap with id {submap_id!r}") from None
        return descriptors, keypoints

    def list(self) -> list[dict]:
        """All records, sorted by id."""
        with self._lock:
            return [self._records[k] for k in sorted(self._records)]

    def search(self, descriptors: np.ndarray, k: int) -> list[dict]:
        """Submaps nearest to the VLAD of ``descriptors`` (Q, D), best first.

        Returns [{"id", "score", "metadata"}] with at most ``k`` entries (none when the
        store is empty). score: inner product of the two VLADs, in [-1, 1] (exact with the
        flat index; with the IVF index, that of their PCA projections, see :class:`IvfIndex`).
        """
        if self.centers is None or len(descriptors) == 0:
            return []
        hits = []
        for sid, score in self.vlads.search(vlad(descriptors, self.centers), k):
            record = self._records.get(sid)
            if record is not None:
                hits.append({"id": sid, "score": score, "metadata": record["metadata"]})
        return hits

    def close(self, timeout: float | None = 30.0) -> None:
        """Let a running index rebuild finish (the files are durable either way)."""
        self.vlads.wait(timeout)

"""Submap store: point descriptors per submap, one VLAD vector each, a FAISS index, on disk.

Layout of ``data_dir``::

    store.json          format, model name, point-encoder sha256, descriptor size, dictionary size
    dictionary.npy      (C, D) float32 VLAD dictionary (C = 64 words)
    submaps/<id>.npz    descriptors (K, D) float32, keypoints (K, 3) float32, record (JSON)

The FAISS index (``IndexIDMap2(IndexFlatIP)`` over the VLAD vectors) is derived
state: it is rebuilt from the stored descriptors at start-up, so the files above
are the only thing that must survive a crash. Every write is atomic: a temp file
in the same folder, fsync, ``os.replace``, fsync of the folder; a call returns
(and the API acknowledges) only after that, so a crash mid-write leaves either
the old file or the new one, never a torn one.

Dictionary rule (deterministic and explicit): the dictionary is fitted ONCE, by
FAISS k-means (seed ``settings.seed``), on the point descriptors of the first
submap added to an empty store; that submap must therefore have at least C
descriptors. It is persisted before that submap and never changes afterwards
(deleting every submap keeps it), so stored VLADs and queries always share it.
A store is tied to the model that wrote it: opening it with another model fails.
"""

from __future__ import annotations

import json
import logging
import os
import re
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import faiss
import numpy as np

from lcd.vlad import vlad

from .errors import InvalidInput, NotFound

log = logging.getLogger("lcd.server")

FORMAT = "lcd-submaps/1"
ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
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


def train_dictionary(descriptors: np.ndarray, clusters: int, seed: int, niter: int = 20) -> np.ndarray:
    """FAISS k-means dictionary.

    descriptors: (K, D) float32 with K >= clusters. Returns (clusters, D) float32.
    """
    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    if len(x) < clusters:
        raise InvalidInput(f"the VLAD dictionary needs at least {clusters} descriptors, got {len(x)}")
    # min_points_per_centroid=1: training on a single submap is the documented rule, not a mistake to warn about
    km = faiss.Kmeans(x.shape[1], clusters, niter=niter, seed=seed, verbose=False, min_points_per_centroid=1)
    km.train(x)
    return np.asarray(km.centroids, dtype=np.float32).reshape(clusters, x.shape[1])


def check_id(submap_id: Any) -> str:
    """A submap id is 1-128 characters of [A-Za-z0-9._-], starting with a letter or digit."""
    if not isinstance(submap_id, str) or not ID_PATTERN.match(submap_id):
        raise InvalidInput(f"submap id must be 1-128 characters of letters, digits, '.', '_' or '-', starting with a letter or digit; got {submap_id!r}")
    return submap_id


class SubmapStore:
    """Submaps of one data folder, searchable by VLAD inner product.

    Not async and not thread-safe for writers: the service calls ``add``, ``remove``
    and ``search`` one at a time on its compute thread; ``list``/``get`` may run
    on the event loop meanwhile (they read under a lock).

    Args:
        root: the data folder (created if missing).
        descriptor_dim: D of the served model.
        model_id: identifies the served model ({"model": name, "point_encoder_sha256": ...}).
        clusters: dictionary size C.
        seed: k-means seed.
    """

    def __init__(self, root: str | Path, descriptor_dim: int, model_id: dict[str, str], clusters: int = 64, seed: int = 0):
        self.root = Path(root)
        self.dim = descriptor_dim
        self.clusters = clusters
        self.seed = seed
        self.model_id = model_id
        self._lock = threading.Lock()
        self._records: dict[str, dict] = {}
        self._labels: dict[str, int] = {}
        self._ids: dict[int, str] = {}
        self._next_label = 0
        self.centers: np.ndarray | None = None
        self.index = faiss.IndexIDMap2(faiss.IndexFlatIP(clusters * descriptor_dim))
        (self.root / "submaps").mkdir(parents=True, exist_ok=True)
        self._open()

    # -- start-up ----------------------------------------------------------------------
    def _open(self) -> None:
        meta_path = self.root / "store.json"
        expected = {"format": FORMAT, **self.model_id, "descriptor_dim": self.dim, "clusters": self.clusters}
        if meta_path.exists():
            meta = json.loads(meta_path.read_text())
            diff = {k: (meta.get(k), v) for k, v in expected.items() if meta.get(k) != v}
            if diff:
                raise StoreError(f"{self.root} holds submaps of another model or layout ({diff}: stored vs served); use another --data-dir")
        else:
            atomic_write(meta_path, lambda f: f.write(json.dumps(expected, indent=2).encode()))
        dict_path = self.root / "dictionary.npy"
        if dict_path.exists():
            centers = np.load(dict_path)
            if centers.shape != (self.clusters, self.dim):
                raise StoreError(f"{dict_path}: shape {centers.shape}, expected {(self.clusters, self.dim)}")
            self.centers = centers.astype(np.float32)
        for leftover in self.root.rglob(".*.tmp"):  # a crash mid-write; never acknowledged
            leftover.unlink(missing_ok=True)
        for path in sorted((self.root / "submaps").glob("*.npz")):
            try:
                record, descriptors, _ = self._read(path)
            except Exception as exc:  # atomic writes make this a foreign or damaged file
                log.error("submaps: skipping unreadable %s (%s)", path, exc)
                continue
            if self.centers is None:
                raise StoreError(f"{path} exists but {dict_path} does not; the folder was not written by this service")
            self._index(record, descriptors)
        log.info("submaps: %d loaded from %s", len(self._records), self.root)

    @staticmethod
    def _read(path: Path) -> tuple[dict, np.ndarray, np.ndarray]:
        with np.load(path, allow_pickle=False) as z:
            record = json.loads(bytes(z["record"]).decode())
            return record, z["descriptors"].astype(np.float32), z["keypoints"].astype(np.float32)

    def _path(self, submap_id: str) -> Path:
        return self.root / "submaps" / f"{submap_id}.npz"

    def _index(self, record: dict, descriptors: np.ndarray) -> None:
        v = vlad(descriptors, self.centers)[None, :]
        label = self._next_label
        self._next_label += 1
        with self._lock:
            old = self._labels.get(record["id"])
            if old is not None:
                del self._ids[old]
        if old is not None:
            self.index.remove_ids(np.array([old], np.int64))
        self.index.add_with_ids(v, np.array([label], np.int64))
        with self._lock:
            self._records[record["id"]] = record
            self._labels[record["id"]] = label
            self._ids[label] = record["id"]

    # -- API ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._records)

    def add(self, submap_id: str, descriptors: np.ndarray, keypoints: np.ndarray, metadata: dict, num_points: int, extra: dict | None = None) -> dict:
        """Store (or replace) a submap and index its VLAD vector.

        Args:
            descriptors: (K, D) float32 point descriptors, K >= 1 (>= C for the first submap).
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

        def write(f):
            np.savez(f, descriptors=descriptors.astype(np.float32), keypoints=keypoints.astype(np.float32), record=payload)

        atomic_write(self._path(submap_id), write)
        self._index(record, descriptors.astype(np.float32))
        return record

    def remove(self, submap_id: str) -> None:
        """Delete a submap (file and index entry). Raises NotFound."""
        record = self.get(submap_id)
        self._path(record["id"]).unlink(missing_ok=True)
        fsync_dir(self.root / "submaps")
        with self._lock:
            label = self._labels.pop(submap_id)
            del self._records[submap_id]
            del self._ids[label]
        self.index.remove_ids(np.array([label], np.int64))

    def get(self, submap_id: str) -> dict:
        """The record of a submap. Raises NotFound."""
        with self._lock:
            record = self._records.get(submap_id) if isinstance(submap_id, str) else None
        if record is None:
            raise NotFound(f"no submap with id {submap_id!r}")
        return record

    def list(self) -> list[dict]:
        """All records, sorted by id."""
        with self._lock:
            return [self._records[k] for k in sorted(self._records)]

    def search(self, descriptors: np.ndarray, k: int) -> list[dict]:
        """Submaps nearest to the VLAD of ``descriptors`` (Q, D), best first.

        Returns [{"id", "score", "metadata"}] with at most ``k`` entries (none
        when the store is empty). score: inner product of the two VLADs, in [-1, 1].
        """
        if self.centers is None or self.index.ntotal == 0 or len(descriptors) == 0:
            return []
        v = vlad(descriptors, self.centers)[None, :]
        scores, labels = self.index.search(v, min(k, self.index.ntotal))
        hits = []
        with self._lock:
            for score, label in zip(scores[0], labels[0]):
                sid = self._ids.get(int(label))
                if label >= 0 and sid is not None:
                    hits.append({"id": sid, "score": float(score), "metadata": self._records[sid]["metadata"]})
        return hits

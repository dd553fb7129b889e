"""The default submap store: files in one data folder, for one ``lcd serve`` process.

Layout of ``data_dir``::

    store.json          format, model name, point-encoder sha256, descriptor size, dictionary size
    dictionary.npy      (C, D) float32 VLAD dictionary (C = 64 words)
    submaps/<id>.npz    descriptors (K, D) float32, keypoints (K, 3) float32, VLAD, record (JSON), version;
                        a submap built from keyframes also feature_xyz (F, 3), feature_descriptors (F, Df) float32
                        and its keyframes' views: view_poses, view_intrinsics, view_offsets, view_jpeg
                        (:func:`~lcd.server.submaps.store.pack_views`); cloud (N, 6) float32 when one is kept

The FAISS index is derived state: it is built from the stored VLADs at start-up, so the
files above are the only thing that must survive a crash. Every write is atomic: a temp
file in the same folder, fsync, ``os.replace``, fsync of the folder; a call returns (and
the API acknowledges) only after that, so a crash mid-write leaves either the old file or
the new one, never a torn one. File names are the id in lower case plus a hash of the
exact id (:func:`file_name`), so ids that differ only in case never share a file.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from lcd.errors import NotFound
from lcd.maps import LiftedFeatures
from lcd.vlad import vlad

from .store import StoreError, SubmapStore, pack_views, unpack_views

log = logging.getLogger("lcd.server")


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


def file_name(submap_id: str) -> str:
    """The file of a submap: its id in lower case plus a hash of the exact id, so ids that differ only
    in case ("Room", "room") never share a file on a case-insensitive volume."""
    return f"{submap_id.lower()}.{hashlib.sha256(submap_id.encode()).hexdigest()[:12]}.npz"


class FolderStore(SubmapStore):
    """Submaps of one data folder (``root``, created if missing); see :class:`SubmapStore` for the other arguments."""

    kind = "folder"

    def __init__(self, root: str | Path, descriptor_dim: int, model_id: dict[str, str], clusters: int = 64, seed: int = 0, **kw):
        super().__init__(descriptor_dim, model_id, clusters, seed, **kw)
        self.root = Path(root)
        self._files: dict[str, Path] = {}
        (self.root / "submaps").mkdir(parents=True, exist_ok=True)
        self._open()

    @property
    def location(self) -> str:
        return str(self.root)

    # -- start-up ----------------------------------------------------------------------
    def _open(self) -> None:
        meta_path = self.root / "store.json"
        if meta_path.exists():
            self.check_meta(json.loads(meta_path.read_text()), str(self.root))
        else:
            expected = self.expected_meta()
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
        for sid, (record, path, _, version) in entries.items():
            self._records[sid], self._files[sid], self._versions[sid] = record, path, version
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
    def add(self, submap_id: str, descriptors: np.ndarray, keypoints: np.ndarray, metadata: dict, num_points: int, extra: dict | None = None,
            features: LiftedFeatures | None = None, cloud: np.ndarray | None = None, views: list[dict] | None = None) -> dict:  # fmt: skip
        self._check_descriptors(submap_id, descriptors)
        self._check_features(submap_id, features)
        cloud = self._check_cloud(submap_id, cloud)
        if self.centers is None:
            centers = self._fit_dictionary(submap_id, descriptors)
            atomic_write(self.root / "dictionary.npy", lambda f: np.save(f, centers))
            self.centers = centers
            log.info("submaps: fitted the %d-word dictionary on %r (%d descriptors)", self.clusters, submap_id, len(descriptors))
        record = self._record(submap_id, metadata, num_points, len(descriptors), extra, features, cloud, views)
        payload = np.frombuffer(json.dumps(record).encode(), dtype=np.uint8)
        vector = vlad(descriptors, self.centers)
        version = time.time_ns()
        more = {} if features is None else {"feature_xyz": features.xyz.astype(np.float32), "feature_descriptors": features.descriptors.astype(np.float32)}
        if cloud is not None:
            more["cloud"] = cloud
        more.update(pack_views(views))

        def write(f):
            np.savez(f, descriptors=descriptors.astype(np.float32), keypoints=keypoints.astype(np.float32), record=payload, vlad=vector,
                     version=np.int64(version), **more)  # fmt: skip

        path = self._path(submap_id)
        atomic_write(path, write)
        old = self._files.get(submap_id)
        if old is not None and old != path:  # a file of an older layout: the new one replaces it
            old.unlink(missing_ok=True)
            fsync_dir(old.parent)
        with self._lock:
            self._files[submap_id] = path
            self._versions.pop(submap_id, None)  # this write is the newest whatever the clock says
            self._put(record, vector, version)
        return record

    def remove(self, submap_id: str) -> None:
        record = self.get(submap_id)
        path = self._files[record["id"]]
        path.unlink(missing_ok=True)
        fsync_dir(path.parent)
        with self._lock:
            self._files.pop(submap_id, None)
            self._drop(submap_id)

    def features(self, submap_id: str) -> LiftedFeatures | None:
        record = self.get(submap_id)
        try:
            with np.load(self._files[submap_id], allow_pickle=False) as z:
                if "feature_xyz" not in z.files:
                    return None
                return LiftedFeatures(record["features"]["kind"], z["feature_xyz"].astype(np.float32), z["feature_descriptors"].astype(np.float32))
        except (FileNotFoundError, KeyError):  # deleted since get()
            raise NotFound(f"no submap with id {submap_id!r}") from None

    def cloud(self, submap_id: str) -> np.ndarray | None:
        self.get(submap_id)
        try:
            with np.load(self._files[submap_id], allow_pickle=False) as z:
                return z["cloud"].astype(np.float32) if "cloud" in z.files else None
        except (FileNotFoundError, KeyError):  # deleted since get()
            raise NotFound(f"no submap with id {submap_id!r}") from None

    def views(self, submap_id: str) -> list[dict]:
        self.get(submap_id)
        try:
            with np.load(self._files[submap_id], allow_pickle=False) as z:
                return unpack_views(z) if "view_jpeg" in z.files else []
        except (FileNotFoundError, KeyError):  # deleted since get()
            raise NotFound(f"no submap with id {submap_id!r}") from None

    def arrays(self, submap_id: str) -> tuple[np.ndarray, np.ndarray]:
        self.get(submap_id)
        try:
            _, descriptors, keypoints = self._read(self._files[submap_id])
        except (FileNotFoundError, KeyError):  # deleted since get()
            raise NotFound(f"no submap with id {submap_id!r}") from None
        return descriptors, keypoints

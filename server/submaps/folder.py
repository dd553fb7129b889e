"""The default submap store: files in one data folder, for one ``lcd serve`` process.

Layout of ``data_dir``::

    store.json                  format, model name, point-encoder sha256, descriptor size, dictionary size
    dictionary.npy              (C, D) float32 VLAD dictionary (C = 64 words), shared by every site
    sites/<site>/<id>.npz       descriptors (K, D) float32, keypoints (K, 3) float32, VLAD, record (JSON), version;
                                a submap built from keyframes also feature_xyz (F, 3), feature_descriptors (F, Df) float32
                                and its keyframes' views: view_poses, view_intrinsics, view_offsets, view_jpeg
                                (:func:`~lcd.server.submaps.store.pack_views`); cloud (N, 6) float32 when one is kept

A folder of the release before sites (``lcd-submaps/1``: ``submaps/<id>.npz``) is migrated on open: its
``submaps`` folder is renamed to ``sites/default`` (one atomic rename), then ``store.json`` says ``lcd-submaps/2``.

The FAISS indexes are derived state: a site's is built from its stored VLADs when the site is first used, so the
files above are the only thing that must survive a crash. Every write is atomic: a temp
file in the same folder, fsync, ``os.replace``, fsync of the folder; a call returns (and
the API acknowledges) only after that, so a crash mid-write leaves either the old file or
the new one, never a torn one. File names are the id in lower case plus a hash of the
exact id (:func:`file_name`), so ids that differ only in case never share a file. A site is deleted by renaming its
folder out of the way (``sites/.deleting-*``, removed then, or at the next start after a crash).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from lcd.maps import LiftedFeatures
from lcd.vlad import vlad

from .store import DEFAULT_SITE, Dictionary, StoreError, SubmapStore, check_site, pack_views, unpack_views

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


class FolderShared:
    """What the sites of one data folder share: the folder, its dictionary, each site's submap count, and one lock that
    orders the loading of a site with the writes (a site loaded while a write runs sees it, or is the one it goes to).

    Opening it checks ``store.json`` against the served model (``first``: the first site's store, whose settings
    say what is expected), loads the dictionary, removes what a crash left (temp files, half-deleted sites) and
    migrates a folder of the release before sites into the site ``default``.
    """

    def __init__(self, root: str | Path, first: "FolderStore"):
        self.root = Path(root)
        self.dictionary: Dictionary = first._dictionary
        self.lock = threading.RLock()
        sites = self.root / "sites"
        sites.mkdir(parents=True, exist_ok=True)
        meta_path = self.root / "store.json"
        old_format = first.check_meta(json.loads(meta_path.read_text()), str(self.root)) if meta_path.exists() else False
        dict_path = self.root / "dictionary.npy"
        if not first.vocabulary_given and dict_path.exists():
            centers = np.load(dict_path)
            if centers.shape != (first.clusters, first.dim):
                raise StoreError(f"{dict_path}: shape {centers.shape}, expected {(first.clusters, first.dim)}")
            self.dictionary.centers = centers.astype(np.float32)
        for leftover in self.root.rglob(".*.tmp"):  # a crash mid-write; never acknowledged
            leftover.unlink(missing_ok=True)
        for gone in sites.glob(".deleting-*"):  # a crash while deleting a site: finish it
            shutil.rmtree(gone, ignore_errors=True)
        if (self.root / "submaps").is_dir():
            self._migrate(self.root / "submaps", sites / DEFAULT_SITE)
        if old_format or not meta_path.exists():
            expected = first.expected_meta()
            atomic_write(meta_path, lambda f: f.write(json.dumps(expected, indent=2).encode()))
        self.counts: dict[str, int] = {}
        for entry in os.scandir(sites):
            if entry.is_dir() and not entry.name.startswith("."):
                n = sum(1 for f in os.scandir(entry.path) if f.name.endswith(".npz") and not f.name.startswith("."))
                if n:
                    self.counts[entry.name] = n

    def _migrate(self, old: Path, target: Path) -> None:
        """The flat ``submaps`` folder of the release before sites becomes the site ``default``: one rename when that site
        is new, else file by file (a file already in the site stays; the other is kept aside under ``submaps``)."""
        files = list(old.glob("*.npz"))
        if not target.exists():
            os.rename(old, target)
            fsync_dir(target.parent)
            fsync_dir(self.root)
        else:
            for f in files:
                if not (target / f.name).exists():
                    os.replace(f, target / f.name)
            fsync_dir(target)
            fsync_dir(old)
            try:
                old.rmdir()
            except OSError:
                log.warning("submaps: %s keeps files that are also in the site %r; they were left there", old, DEFAULT_SITE)
        log.info("submaps: migrated %d submaps of %s into the site %r", len(files), old, DEFAULT_SITE)

    def site_dir(self, site: str) -> Path:
        return self.root / "sites" / site

    def drop_site(self, site: str) -> int:
        """Delete every submap of a site (the folder renamed away at once, then removed); returns how many there were."""
        with self.lock:
            path = self.site_dir(check_site(site))
            count = self.counts.pop(site, 0)
            if path.exists():
                gone = path.with_name(f".deleting-{site}-{time.time_ns()}")
                os.rename(path, gone)
                fsync_dir(path.parent)
                shutil.rmtree(gone, ignore_errors=True)
        return count


class FolderStore(SubmapStore):
    """The submaps of one site of a data folder (``root``, created if missing); see :class:`SubmapStore` for the other
    arguments. ``shared``: the folder's :class:`FolderShared` (None: opened here, for a store used alone)."""

    kind = "folder"

    def __init__(self, root: str | Path, descriptor_dim: int, model_id: dict[str, str], clusters: int = 64, seed: int = 0, *,
                 shared: FolderShared | None = None, **kw):  # fmt: skip
        super().__init__(descriptor_dim, model_id, clusters, seed, dictionary=shared.dictionary if shared is not None else None, **kw)
        self.shared = shared if shared is not None else FolderShared(root, self)
        self.root = self.shared.root
        self.dir = self.shared.site_dir(self.site)
        self._files: dict[str, Path] = {}
        with self.shared.lock:
            self._open()

    @property
    def location(self) -> str:
        return str(self.root)

    # -- start-up ----------------------------------------------------------------------
    def _open(self) -> None:
        # loading reads each file's record, then streams the stored VLADs into the index: what a load holds besides
        # the index is one build chunk of vectors (as PostgreSQL's), never the site's vectors all at once
        entries: dict[str, tuple[dict, Path, int]] = {}
        for path in sorted(self.dir.glob("*.npz")):
            try:
                record, version = self._read_record(path)
            except Exception as exc:  # atomic writes make this a foreign or damaged file
                log.error("submaps: skipping unreadable %s (%s)", path, exc)
                continue
            if self.centers is None:
                raise StoreError(f"{path} exists but {self.root / 'dictionary.npy'} does not; the folder was not written by this service")
            sid = record["id"]
            if sid in entries:  # a crash between writing a renamed file and removing the old one: the newest wins
                keep, drop = sorted([entries[sid], (record, path, version)], key=lambda e: e[2], reverse=True)
                drop[1].unlink(missing_ok=True)
                entries[sid] = keep
            else:
                entries[sid] = (record, path, version)
        for sid, (record, path, version) in entries.items():
            self._records[sid], self._files[sid], self._versions[sid] = record, path, version
        order = np.random.default_rng(self.seed).permutation(len(entries))  # an IVF build fits its PCA on the first vectors
        ids = list(entries)

        def vectors() -> Iterator[tuple[str, np.ndarray]]:
            for i in order:
                sid = ids[i]
                try:
                    yield sid, self._read_head(self._files[sid])[1]
                except Exception as exc:  # noqa: BLE001 - its record was readable a moment ago: leave the submap out
                    log.error("submaps: skipping %s: its VLAD is unreadable (%s)", self._files[sid], exc)
                    for held in (self._records, self._files, self._versions):
                        held.pop(sid, None)

        self.vlads.load(vectors(), len(ids))
        if self._records:
            self.shared.counts[self.site] = len(self._records)
        log.info("submaps: site %r: %d loaded from %s (%s index)", self.site, len(self._records), self.root, self.index.kind)

    @staticmethod
    def _read_record(path: Path) -> tuple[dict, int]:
        """The record and the write version (ns) of a submap file (the zip's small members only)."""
        with np.load(path, allow_pickle=False) as z:
            return json.loads(bytes(z["record"]).decode()), int(z["version"]) if "version" in z.files else 0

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
        return self.dir / file_name(submap_id)

    # -- API ---------------------------------------------------------------------------
    def add(self, submap_id: str, descriptors: np.ndarray, keypoints: np.ndarray, metadata: dict, num_points: int, extra: dict | None = None,
            features: LiftedFeatures | None = None, cloud: np.ndarray | None = None, views: list[dict] | None = None) -> dict:  # fmt: skip
        self._check_descriptors(submap_id, descriptors)
        self._check_features(submap_id, features)
        cloud = self._check_cloud(submap_id, cloud)
        with self.shared.lock:
            return self._add(submap_id, descriptors, keypoints, metadata, num_points, extra, features, cloud, views)

    def _add(self, submap_id, descriptors, keypoints, metadata, num_points, extra, features, cloud, views) -> dict:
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
        if not self.dir.exists():
            self.dir.mkdir(parents=True)
            fsync_dir(self.dir.parent)
        atomic_write(path, write)
        old = self._files.get(submap_id)
        if old is not None and old != path:  # a file of an older layout: the new one replaces it
            old.unlink(missing_ok=True)
            fsync_dir(old.parent)
        with self._lock:
            if submap_id not in self._files:
                self.shared.counts[self.site] = self.shared.counts.get(self.site, 0) + 1
            self._files[submap_id] = path
            self._versions.pop(submap_id, None)  # this write is the newest whatever the clock says
            self._put(record, vector, version)
        return record

    def remove(self, submap_id: str) -> None:
        with self.shared.lock:
            record = self.get(submap_id)
            path = self._files[record["id"]]
            path.unlink(missing_ok=True)
            fsync_dir(path.parent)
            with self._lock:
                self._files.pop(submap_id, None)
                self._drop(submap_id)
                left = self.shared.counts.get(self.site, 1) - 1
                if left > 0:
                    self.shared.counts[self.site] = left
                else:
                    self.shared.counts.pop(self.site, None)

    def features(self, submap_id: str) -> LiftedFeatures | None:
        record = self.get(submap_id)
        try:
            with np.load(self._files[submap_id], allow_pickle=False) as z:
                if "feature_xyz" not in z.files:
                    return None
                return LiftedFeatures(record["features"]["kind"], z["feature_xyz"].astype(np.float32), z["feature_descriptors"].astype(np.float32))
        except (FileNotFoundError, KeyError):  # deleted since get()
            raise self.not_found(submap_id) from None

    def cloud(self, submap_id: str) -> np.ndarray | None:
        self.get(submap_id)
        try:
            with np.load(self._files[submap_id], allow_pickle=False) as z:
                return z["cloud"].astype(np.float32) if "cloud" in z.files else None
        except (FileNotFoundError, KeyError):  # deleted since get()
            raise self.not_found(submap_id) from None

    def views(self, submap_id: str) -> list[dict]:
        self.get(submap_id)
        try:
            with np.load(self._files[submap_id], allow_pickle=False) as z:
                return unpack_views(z) if "view_jpeg" in z.files else []
        except (FileNotFoundError, KeyError):  # deleted since get()
            raise self.not_found(submap_id) from None

    def arrays(self, submap_id: str) -> tuple[np.ndarray, np.ndarray]:
        self.get(submap_id)
        try:
            _, descriptors, keypoints = self._read(self._files[submap_id])
        except (FileNotFoundError, KeyError):  # deleted since get()
            raise self.not_found(submap_id) from None
        return descriptors, keypoints

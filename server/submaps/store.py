"""The submap store interface and what every store shares: records, the dictionary, the VLAD index.

A store keeps, per submap id, a record (id, metadata, sizes, when), the point
descriptors (K, D) and keypoints (K, 3) it was described with, one VLAD vector
(C * D) over a C-word dictionary, and, for a submap built from keyframes, their local
features lifted to 3D (:class:`lcd.maps.LiftedFeatures`: xyz (F, 3), descriptors (F, Df)), its registration
cloud (N, 6) and its keyframes' views (thumbnail, pose, intrinsics: :func:`lcd.maps.keyframe_views`, for viewers).
Searches run on an in-memory FAISS index of the
VLADs (:class:`~lcd.server.submaps.index.VladIndex`); the persistent copy is the
subclass's: :class:`~lcd.server.submaps.folder.FolderStore` (files in a data folder,
one process) or :class:`~lcd.server.submaps.postgres.PostgresStore` (a PostgreSQL
table that many replicas share).

Dictionary rule (deterministic and explicit): a bundle that ships a ``vocabulary``
gives the dictionary; otherwise it is fitted ONCE, by FAISS k-means (seed
``settings.seed``), on the point descriptors of the first submap added to an empty
store, which must therefore have at least C descriptors. It is stored before that
submap and never changes afterwards (deleting every submap keeps it), so stored VLADs
and queries always share it. A store is tied to the model that wrote it: opening it
with another model fails (:class:`StoreError`).

Thread safety: the service serialises its own writers (``add``, ``remove``); ``search``,
``list``, ``get`` and ``arrays`` may run at any time, from any thread.
"""

from __future__ import annotations

import hashlib
import io
import re
import threading
import time
import weakref
from typing import Any, Iterator

import numpy as np

from lcd.errors import InvalidInput, NotFound
from lcd.maps import LiftedFeatures
from lcd.relocalize import MapData
from lcd.vlad import fit_dictionary as train_dictionary, vlad

from .index import MIN_IVF_THRESHOLD, VladIndex, index_confs

FORMAT = "lcd-submaps/2"  # /2: submaps live in sites (/1, one flat namespace, migrates into the site "default" on open)
OLD_FORMATS = ("lcd-submaps/1",)
ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")
SITE_PATTERN = re.compile(r"[a-z0-9][a-z0-9._-]{0,62}")
DEFAULT_SITE = "default"
MAX_METADATA_BYTES = 64 * 1024
# what one loaded submap costs a replica besides its vector: its record, the index's bookkeeping and the allocator's
# slack (measured: RSS per loaded submap of benchmarks/bench_sites.py, 2026-12-24, less the 64 KiB vector)
RECORD_BYTES = 8192


class StoreError(RuntimeError):
    """A store this service cannot open (another model wrote it, bad files, an unreachable database)."""


class Dictionary:
    """The VLAD dictionary of a store, shared by all its sites: (C, D) float32, or None until the first submap fits it."""

    def __init__(self, centers: np.ndarray | None = None):
        self.centers = centers


def check_site(site: Any) -> str:
    """A site name is 1-63 characters of [a-z0-9._-], starting with a letter or digit; None or "" is ``default``."""
    if site is None or site == "":
        return DEFAULT_SITE
    if not isinstance(site, str) or not SITE_PATTERN.fullmatch(site):
        raise InvalidInput(f"site must be 1-63 characters of lower-case letters, digits, '.', '_' or '-', starting with a letter or digit; got {site!r}")
    return site


def check_id(submap_id: Any) -> str:
    """A submap id is 1-128 characters of [A-Za-z0-9._-], starting with a letter or digit."""
    if not isinstance(submap_id, str) or not ID_PATTERN.fullmatch(submap_id):
        raise InvalidInput(f"submap id must be 1-128 characters of letters, digits, '.', '_' or '-', starting with a letter or digit; got {submap_id!r}")
    return submap_id


class SubmapStore:
    """The submaps of one site, searchable by VLAD inner product; subclasses keep the persistent copy.

    Each site of a store is one instance with its own records and index (:class:`~lcd.server.submaps.sites.Sites`
    loads them on first use and evicts the least recently used); what the sites share (the folder or the database
    connections, the dictionary) is the subclass's ``shared`` object, made by the first instance when none is given.

    Args:
        descriptor_dim: D of the served model.
        model_id: identifies the served model ({"model": name, "point_encoder_sha256": ...}).
        clusters: dictionary size C (the vocabulary's rows when one is given).
        seed: k-means, PCA and IVF seed.
        vocabulary: (C, D) float32 VLAD dictionary that ships with the model (``model.json``
            ``vocabulary``); None: fitted on the first submap of an empty store.
        ivf_threshold, pca_dim, nprobe, pca_train: the index settings (``index_confs["default"]``).
        background_rebuilds: build a new index kind off the caller's thread (False in some tests).
        site: the site this instance holds (:func:`check_site`).
        dictionary: the store's :class:`Dictionary`, shared by its sites (None: a new one).

    Subclasses implement ``add``, ``remove``, ``arrays`` and ``_read_vlads`` (the full VLADs of
    some ids, for an IVF rebuild), and fill the shared state with :meth:`_put` / :meth:`_drop`.
    """

    kind = "abstract"

    def __init__(
        self,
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
        site: str = DEFAULT_SITE,
        dictionary: Dictionary | None = None,
    ):
        self.site = check_site(site)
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
        self._dictionary = dictionary if dictionary is not None else Dictionary(vocabulary)
        if self._dictionary.centers is None and vocabulary is not None:
            self._dictionary.centers = vocabulary
        given = {"ivf_threshold": ivf_threshold, "pca_dim": pca_dim, "nprobe": nprobe, "pca_train": pca_train}
        self.index_conf = {**index_confs["default"], **{k: int(v) for k, v in given.items() if v is not None}}
        minima = {"ivf_threshold": MIN_IVF_THRESHOLD, "pca_dim": 1, "nprobe": 1, "pca_train": 2}
        bad = {k: self.index_conf[k] for k, m in minima.items() if self.index_conf[k] < m}
        if bad:
            raise ValueError(f"submap index settings {bad} too small; minima: {minima}")
        self._lock = threading.RLock()
        self._records: dict[str, dict] = {}
        self._versions: dict[str, int] = {}  # the stored version each record was read at
        me = weakref.ref(self)  # not a bound method: no cycle, so an evicted site's index is freed as soon as nothing uses it

        def read_vlads(ids: list[str]) -> Iterator[tuple[str, np.ndarray]]:
            store = me()
            return iter(()) if store is None else store._read_vlads(ids)

        self.vlads = VladIndex(self.vlad_dim, self.index_conf, seed, read_vlads, background_rebuilds)

    # -- what every store answers ------------------------------------------------------
    @property
    def centers(self) -> np.ndarray | None:
        """The VLAD dictionary (C, D) float32 of the store (every site's), None until the first submap fits it."""
        return self._dictionary.centers

    @centers.setter
    def centers(self, value: np.ndarray | None) -> None:
        self._dictionary.centers = value

    @property
    def memory_bytes(self) -> int:
        """What this site holds in memory, estimated: its index's vectors plus :data:`RECORD_BYTES` a submap."""
        info = self.vlads.info
        per = 4 * info.get("reduced_dim", info["dim"]) + 16
        fixed = 4 * info["dim"] * info.get("reduced_dim", 0)  # an IVF index's PCA matrix
        return len(self._records) * (per + RECORD_BYTES) + fixed

    @property
    def bytes_per_submap(self) -> int:
        """What one more submap of an exact index costs in memory (the estimate of :attr:`memory_bytes`)."""
        return 4 * self.vlad_dim + 16 + RECORD_BYTES

    @property
    def vlad_dim(self) -> int:
        """Size C * D of one VLAD vector."""
        return self.clusters * self.dim

    @property
    def index(self):
        return self.vlads.index

    @property
    def index_info(self) -> dict:
        """Which index is in use: {"kind": "flat"|"ivf", "size", "dim", "threshold", "rebuilding"[, "reduced_dim", "nlist", "nprobe", "trained_on"]}."""
        return self.vlads.info

    def expected_meta(self) -> dict:
        """What identifies the store's contents: format, model, sizes and the vocabulary's hash."""
        meta = {"format": FORMAT, **self.model_id, "descriptor_dim": self.dim, "clusters": self.clusters}
        if self.vocabulary_given:
            meta["vocabulary_sha256"] = hashlib.sha256(self.centers.tobytes()).hexdigest()
        return meta

    def check_meta(self, stored: dict, where: str) -> bool:
        """StoreError unless ``stored`` (the store's own meta) matches the served model's; True when it is of an older
        format this release migrates (:data:`OLD_FORMATS`)."""
        old = stored.get("format") in OLD_FORMATS
        diff = {k: (stored.get(k), v) for k, v in self.expected_meta().items() if stored.get(k) != v and not (k == "format" and old)}
        if diff:
            raise StoreError(
                f"{where} holds submaps of another model, vocabulary or layout ({diff}: stored vs served); "
                "use another store (its VLADs cannot be compared with this model's)"
            )
        return old

    def __len__(self) -> int:
        return len(self._records)

    def __contains__(self, submap_id: object) -> bool:
        return submap_id in self._records

    def get(self, submap_id: str) -> dict:
        """The record of a submap. Raises NotFound."""
        with self._lock:
            record = self._records.get(submap_id) if isinstance(submap_id, str) else None
        if record is None:
            raise self.not_found(submap_id)
        return record

    def not_found(self, submap_id: str) -> NotFound:
        """The NotFound of an id this site does not hold (naming the site unless it is ``default``)."""
        where = "" if self.site == DEFAULT_SITE else f" in site {self.site!r}"
        return NotFound(f"no submap with id {submap_id!r}{where}")

    def list(self) -> list[dict]:
        """All records, sorted by id."""
        with self._lock:
            return [self._records[k] for k in sorted(self._records)]

    def search(self, descriptors: np.ndarray, k: int) -> list[dict]:
        """Submaps nearest to the VLAD of ``descriptors`` (Q, D), best first.

        Returns [{"id", "score", "metadata"}] with at most ``k`` entries (none when the
        store is empty). score: inner product of the two VLADs, in [-1, 1] (exact with the
        flat index; with the IVF index, that of their PCA projections).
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
        """Let a running index rebuild finish (the stored copy is durable either way)."""
        self.vlads.wait(timeout)

    # -- what the subclasses do --------------------------------------------------------
    def add(self, submap_id: str, descriptors: np.ndarray, keypoints: np.ndarray, metadata: dict, num_points: int, extra: dict | None = None,
            features: LiftedFeatures | None = None, cloud: np.ndarray | None = None, views: list[dict] | None = None) -> dict:  # fmt: skip
        """Store (or replace) a submap and index its VLAD; returns the record once the write is durable.

        Args:
            descriptors: (K, D) float32 point descriptors, K >= 1 (>= C for the first submap
                of a store without a vocabulary).
            keypoints: (K, 3) float32 where they were computed.
            metadata: JSON object, stored as given.
            features: the keyframes' lifted local features (:class:`lcd.maps.LiftedFeatures`),
                written in the same atomic write; the record says their kind and count.
            cloud: (N, 6) float32 world cloud an RGB-D query registers to (:mod:`lcd.rgbd`), in the same write;
                the record says its point count.
            views: the keyframes' views (:func:`lcd.maps.keyframe_views`), in the same write; the record says their count.
        Returns:
            the stored record: id, metadata, num_points, num_descriptors, created, ...
        """
        raise NotImplementedError

    def remove(self, submap_id: str) -> None:
        """Delete a submap (stored copy and index entry). Raises NotFound."""
        raise NotImplementedError

    def arrays(self, submap_id: str) -> tuple[np.ndarray, np.ndarray]:
        """Stored descriptors (K, D) float32 and keypoints (K, 3) float32 of a submap (read from the
        stored copy: they are not kept in memory). Raises NotFound."""
        raise NotImplementedError

    def features(self, submap_id: str) -> LiftedFeatures | None:
        """The stored lifted features of a submap, None when it has none (added as a cloud). Raises NotFound."""
        raise NotImplementedError

    def map_data(self, submap_id: str, with_cloud: bool = False) -> MapData:
        """What localization needs of a submap (:class:`lcd.relocalize.MapData`), read from the stored copy; with_cloud: its
        registration cloud too (an RGB-D query). Raises NotFound."""
        descriptors, keypoints = self.arrays(submap_id)
        record = self.get(submap_id)
        features = self.features(submap_id) if record.get("features") else None
        cloud = self.cloud(submap_id) if with_cloud and record.get("cloud") else None
        return MapData(descriptors, keypoints, features, record.get("nominal_depth"), cloud)

    def cloud(self, submap_id: str) -> np.ndarray | None:
        """The stored registration cloud (N, 6) float32 of a submap, None when it has none. Raises NotFound."""
        raise NotImplementedError

    def views(self, submap_id: str) -> list[dict]:
        """The stored keyframe views of a submap ([{"pose" (4, 4), "intrinsics", "thumbnail" JPEG bytes}]), [] when it has
        none (a cloud, or stored before views were kept). Raises NotFound."""
        raise NotImplementedError

    def view_cloud(self, submap_id: str) -> np.ndarray:
        """What a viewer shows of a submap, (N, 6) float32 xyz + rgb in [0, 1]: its stored registration cloud, else (a submap
        stored without one) the points its descriptors were cut at, grey. Raises NotFound."""
        cloud = self.cloud(submap_id) if self.get(submap_id).get("cloud") else None
        if cloud is None:
            _, keypoints = self.arrays(submap_id)
            cloud = np.concatenate([keypoints, np.full((len(keypoints), 3), 0.5, np.float32)], axis=1)
        return cloud

    def _read_vlads(self, ids: list[str]) -> Iterator[tuple[str, np.ndarray]]:
        raise NotImplementedError

    # -- shared steps ------------------------------------------------------------------
    def _check_descriptors(self, submap_id: str, descriptors: np.ndarray) -> None:
        check_id(submap_id)
        if descriptors.ndim != 2 or descriptors.shape[1] != self.dim or len(descriptors) == 0:
            raise InvalidInput(f"submap {submap_id!r}: expected (K >= 1, {self.dim}) descriptors, got {descriptors.shape}")

    def _fit_dictionary(self, submap_id: str, descriptors: np.ndarray) -> np.ndarray:
        """The dictionary fitted on the first submap's descriptors (at least C of them)."""
        if len(descriptors) < self.clusters:
            raise InvalidInput(
                f"submap {submap_id!r} has {len(descriptors)} descriptors; the first submap of a store fits the "
                f"{self.clusters}-word VLAD dictionary and needs at least {self.clusters} (a larger cloud, or a smaller voxel size)"
            )
        return train_dictionary(descriptors, self.clusters, self.seed)

    def _record(self, submap_id: str, metadata: dict, num_points: int, num_descriptors: int, extra: dict | None,
                features: LiftedFeatures | None = None, cloud: np.ndarray | None = None, views: list[dict] | None = None) -> dict:  # fmt: skip
        record = {
            "id": submap_id,
            "metadata": metadata,
            "num_points": int(num_points),
            "num_descriptors": int(num_descriptors),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            **(extra or {}),
        }
        if features is not None:
            record["features"] = {"kind": features.kind, "count": len(features), "dim": int(features.descriptors.shape[1])}
        if cloud is not None:
            record["cloud"] = {"count": int(len(cloud))}
        if views:
            record["views"] = {"count": len(views)}
        return record

    @staticmethod
    def _check_cloud(submap_id: str, cloud: np.ndarray | None) -> np.ndarray | None:
        if cloud is None:
            return None
        cloud = np.asarray(cloud, np.float32)
        if cloud.ndim != 2 or cloud.shape[1] != 6:
            raise InvalidInput(f"submap {submap_id!r}: the registration cloud must be (N, 6), got {cloud.shape}")
        return cloud

    @staticmethod
    def _check_features(submap_id: str, features: LiftedFeatures | None) -> None:
        if features is None:
            return
        n = len(features.xyz)
        if features.xyz.shape != (n, 3) or features.descriptors.ndim != 2 or len(features.descriptors) != n:
            raise InvalidInput(f"submap {submap_id!r}: features need xyz (F, 3) and descriptors (F, Df), got {features.xyz.shape} and {features.descriptors.shape}")

    def _put(self, record: dict, vector: np.ndarray, version: int = 0) -> bool:
        """Record and index a stored submap; a version not newer than the one held is ignored (False)."""
        sid = record["id"]
        with self._lock:
            if sid in self._versions and self._versions[sid] >= version:
                return False
            self._records[sid], self._versions[sid] = record, version
            self.vlads.put(sid, vector)
        return True

    def _drop(self, submap_id: str) -> None:
        with self._lock:
            self._records.pop(submap_id, None)
            self._versions.pop(submap_id, None)
            self.vlads.delete(submap_id)


def pack_views(views: list[dict] | None) -> dict[str, np.ndarray]:
    """Keyframe views as arrays (what the stores write): view_poses (K, 4, 4) float64, view_intrinsics (K, 6) float64
    [fx, fy, cx, cy, width, height], view_offsets (K + 1,) int64 into view_jpeg (B,) uint8, the thumbnails end to end."""
    if not views:
        return {}
    jpegs = [bytes(v["thumbnail"]) for v in views]
    keys = ("fx", "fy", "cx", "cy", "width", "height")
    return {
        "view_poses": np.stack([np.asarray(v["pose"], np.float64).reshape(4, 4) for v in views]),
        "view_intrinsics": np.asarray([[float(v["intrinsics"][k]) for k in keys] for v in views], np.float64),
        "view_offsets": np.cumsum([0] + [len(j) for j in jpegs]).astype(np.int64),
        "view_jpeg": np.frombuffer(b"".join(jpegs), np.uint8),
    }


def unpack_views(arrays) -> list[dict]:
    """:func:`pack_views` undone (``arrays``: a mapping with those four keys, e.g. an open npz)."""
    poses, intr, offsets, jpeg = (np.asarray(arrays[k]) for k in ("view_poses", "view_intrinsics", "view_offsets", "view_jpeg"))
    data = jpeg.tobytes()
    return [{"pose": poses[i].astype(np.float64), "thumbnail": data[offsets[i] : offsets[i + 1]],
             "intrinsics": {"fx": float(k[0]), "fy": float(k[1]), "cx": float(k[2]), "cy": float(k[3]), "width": int(k[4]), "height": int(k[5])}}
            for i, k in enumerate(intr)]  # fmt: skip


def views_blob(views: list[dict] | None) -> bytes | None:
    """:func:`pack_views` as one npz blob (a database column), None without views."""
    arrays = pack_views(views)
    if not arrays:
        return None
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def views_of_blob(blob: bytes | None) -> list[dict]:
    if blob is None:
        return []
    with np.load(io.BytesIO(bytes(blob)), allow_pickle=False) as z:
        return unpack_views(z)

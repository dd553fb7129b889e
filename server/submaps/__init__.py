"""Submap stores: point descriptors per submap, one VLAD vector each, searchable in FAISS.

- :mod:`.store`: the :class:`SubmapStore` interface and the state every store shares
  (records, the VLAD dictionary rule, the in-memory index);
- :mod:`.index`: the FAISS index, exact or PCA + IVF by size, rebuilt off the caller's thread;
- :mod:`.folder`: :class:`FolderStore`, the default: atomic files in one data folder;
- :mod:`.postgres`: :class:`PostgresStore`: a PostgreSQL table that many replicas share,
  each replica's index kept in step by LISTEN/NOTIFY and a version column.

:func:`open_store` picks one from ``settings.submap_store`` (``LCD_SUBMAP_STORE``): a
``postgresql://`` URL, or nothing for the data folder (``LCD_DATA_DIR``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from lcd.vlad import fit_dictionary as train_dictionary  # noqa: F401  (re-exported)

from .folder import FolderStore, atomic_write, file_name, fsync_dir  # noqa: F401
from .index import BUILD_CHUNK, FlatIndex, IvfIndex, VladIndex, build_index, choose_kind, fit_pca, index_confs  # noqa: F401
from .store import FORMAT, ID_PATTERN, MAX_METADATA_BYTES, StoreError, SubmapStore, check_id  # noqa: F401

if TYPE_CHECKING:
    from ..settings import Settings


def open_store(settings: "Settings", descriptor_dim: int, model_id: dict[str, str], vocabulary: Any = None) -> SubmapStore:
    """The store the settings name: PostgreSQL for a ``postgresql://`` ``submap_store``, else the data folder."""
    s = settings
    common = dict(
        seed=s.seed, vocabulary=vocabulary, ivf_threshold=s.submap_ivf_threshold, pca_dim=s.submap_pca_dim, nprobe=s.submap_nprobe,
    )  # fmt: skip
    location = s.submap_store.get_secret_value() if s.submap_store is not None else None
    if location:
        from .postgres import PostgresStore, is_postgres_url

        if not is_postgres_url(location):
            raise StoreError(f"LCD_SUBMAP_STORE must be a postgresql:// URL (or unset for the data folder {s.data_dir}); got a {location.split(':', 1)[0]!r} URL")
        return PostgresStore(location, descriptor_dim, model_id, s.vlad_clusters, resync_s=s.submap_resync_s, **common)
    return FolderStore(s.data_dir, descriptor_dim, model_id, s.vlad_clusters, **common)

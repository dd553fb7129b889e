"""Submap stores: point descriptors per submap, one VLAD vector each, searchable in FAISS.

- :mod:`.store`: the :class:`SubmapStore` interface and the state every store shares
  (records, the VLAD dictionary rule, the in-memory index);
- :mod:`.index`: the FAISS index, exact or PCA + IVF by size, rebuilt off the caller's thread;
- :mod:`.folder`: :class:`FolderStore`, the default: atomic files in one data folder;
- :mod:`.postgres`: :class:`PostgresStore`: a PostgreSQL table that many replicas share,
  each replica's index kept in step by LISTEN/NOTIFY and a version column;
- :mod:`.sites`: :class:`Sites`: the named sites of a store, one index each, loaded on first use and the least
  recently used evicted beyond ``LCD_INDEX_MEMORY_MB``.

:func:`open_sites` opens the sites of the store ``settings.submap_store`` (``LCD_SUBMAP_STORE``) names: a
``postgresql://`` URL, or nothing for the data folder (``LCD_DATA_DIR``); :func:`open_store` one site of it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from lcd.vlad import fit_dictionary as train_dictionary  # noqa: F401  (re-exported)

from .folder import FolderStore, atomic_write, file_name, fsync_dir  # noqa: F401
from .index import BUILD_CHUNK, FlatIndex, IvfIndex, VladIndex, build_index, choose_kind, fit_pca, index_confs  # noqa: F401
from .sites import Sites
from .store import DEFAULT_SITE, FORMAT, ID_PATTERN, MAX_METADATA_BYTES, SITE_PATTERN, StoreError, SubmapStore, check_id, check_site  # noqa: F401

if TYPE_CHECKING:
    from ..settings import Settings


def _store_kw(s: "Settings", vocabulary: Any) -> dict:
    return dict(seed=s.seed, vocabulary=vocabulary, ivf_threshold=s.submap_ivf_threshold, pca_dim=s.submap_pca_dim, nprobe=s.submap_nprobe)


def _location(s: "Settings") -> str | None:
    """The PostgreSQL URL of ``submap_store``, None for the data folder."""
    location = s.submap_store.get_secret_value() if s.submap_store is not None else None
    if not location:
        return None
    from .postgres import is_postgres_url

    if not is_postgres_url(location):
        raise StoreError(f"LCD_SUBMAP_STORE must be a postgresql:// URL (or unset for the data folder {s.data_dir}); got a {location.split(':', 1)[0]!r} URL")
    return location


def open_store(settings: "Settings", descriptor_dim: int, model_id: dict[str, str], vocabulary: Any = None, site: str = DEFAULT_SITE,
               shared: Any = None) -> SubmapStore:  # fmt: skip
    """One site of the store the settings name: PostgreSQL for a ``postgresql://`` ``submap_store``, else the data folder.
    ``shared``: what the store's sites share, from a site opened before (None: opened here)."""
    s, location = settings, _location(settings)
    if location:
        from .postgres import PostgresStore

        return PostgresStore(location, descriptor_dim, model_id, s.vlad_clusters, resync_s=s.submap_resync_s, site=site, shared=shared, **_store_kw(s, vocabulary))
    return FolderStore(s.data_dir, descriptor_dim, model_id, s.vlad_clusters, site=site, shared=shared, **_store_kw(s, vocabulary))


def open_sites(settings: "Settings", descriptor_dim: int, model_id: dict[str, str], vocabulary: Any = None) -> Sites:
    """The sites of the store the settings name (:func:`open_store`): the site ``default`` loaded now (it opens what
    the sites share, and migrates a store of the release before sites into it), the others on first use."""
    first = open_store(settings, descriptor_dim, model_id, vocabulary)
    first._owns_shared = False  # the sites close it

    def make(site: str) -> SubmapStore:
        return open_store(settings, descriptor_dim, model_id, vocabulary, site=site, shared=first.shared)

    sites = Sites(make, first.shared, settings.index_memory_mb << 20, first.kind, first.location)
    sites.preload(first)
    return sites

"""Sites: the submaps of a store in named namespaces, each with its own index, loaded on first use and bounded in memory.

A site (:func:`~lcd.server.submaps.store.check_site`: ``[a-z0-9][a-z0-9._-]{0,62}``) is one
:class:`~lcd.server.submaps.store.SubmapStore` instance: its records and its VLAD index, built from the stored copy the
first time the site is used (:meth:`Sites.get`). Searches, localization and tracking use one site's index, so they
never see another site's submaps. Everything the sites of a store share (the folder or the database connections, the
dictionary) is the store's ``shared`` object, opened once.

Memory: every loaded site's :attr:`~lcd.server.submaps.store.SubmapStore.memory_bytes` counts against the budget
(``LCD_INDEX_MEMORY_MB``); loading a site, or writing to one, beyond it evicts the least recently used others first
(never the one being loaded or written: a single site larger than the budget is still served, alone, and logged). A
load first makes room for what it holds while it runs (twice the site, and a batch of rows), so the loaded sites and
a load in flight stay within the budget together. An evicted site is read back from
the store on its next use; nothing stored is touched.

Ordering: a write goes through :meth:`Sites.write`, which, under the store's lock, takes the site's current instance
(loading it if needed) and runs the write on it, and loading takes the same lock, so a site loaded while a write runs
sees it. With PostgreSQL a site loaded in one replica also catches up with the writes of the others (LISTEN/NOTIFY
and a comparison after the load, :mod:`.postgres`).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import threading
import time
from collections import OrderedDict
from functools import lru_cache
from typing import Callable, TypeVar

from .index import BUILD_CHUNK
from .store import DEFAULT_SITE, SubmapStore, check_site

log = logging.getLogger("lcd.server")
T = TypeVar("T")
LOAD_BATCHES = 2  # chunks of BUILD_CHUNK vectors a load holds besides the index it builds (a cursor batch, a stacked chunk)
# a load also holds its site twice for a moment (the index's array grows by copying): with these, loaded sites and the
# load in flight stay within the budget together


@lru_cache(maxsize=1)
def _malloc_trim():
    """glibc's ``malloc_trim``, None elsewhere."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc.malloc_trim
    except (OSError, AttributeError):
        return None


def give_back_memory() -> None:
    """Return the heap's free pages to the OS. An evicted site frees tens of MB in blocks that glibc otherwise keeps
    (its arenas, one per thread that loaded a site), so a replica's RSS would grow past the budget with every
    load; measured by ``benchmarks/bench_sites.py``."""
    gc.collect()  # whatever cycle still holds an evicted site
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


class Sites:
    """The sites of one store.

    Args:
        make: ``make(site)`` opens one site's store (reading its submaps from the stored copy).
        shared: the store's shared object (:class:`~.folder.FolderShared` or :class:`~.postgres.PostgresShared`):
            ``counts`` (site -> submaps), ``drop_site(site)``, ``lock`` (folder) and ``close()`` (PostgreSQL).
        budget_bytes: what the loaded sites may hold in memory together (0: no bound).
        kind, location: the store's kind ("folder", "postgresql") and where it is (for messages).
    """

    def __init__(self, make: Callable[[str], SubmapStore], shared, budget_bytes: int, kind: str, location: str):
        self._make, self.shared, self.budget, self.kind, self.location = make, shared, int(budget_bytes), kind, location
        self._lock = threading.RLock()
        self._write_lock = getattr(shared, "lock", None) or threading.RLock()
        self._loaded: OrderedDict[str, SubmapStore] = OrderedDict()
        self._loading: dict[str, threading.Lock] = {}
        self._per_submap = 0  # the estimate of one submap's memory, from the first store
        self.loads = 0
        self.evictions = 0

    def preload(self, store: SubmapStore) -> None:
        """Hold an already opened site's store (the one that opened the shared state, at start-up)."""
        with self._lock:
            self._loaded[store.site] = store
            self._per_submap = store.bytes_per_submap
            self._evict(keep=store.site)

    # -- the sites ------------------------------------------------------------------------
    def loaded(self, site: str) -> SubmapStore | None:
        """The site's store when its index is in memory (marked as used), else None; never loads."""
        with self._lock:
            store = self._loaded.get(site)
            if store is not None:
                self._loaded.move_to_end(site)
            return store

    def get(self, site: str | None = DEFAULT_SITE) -> SubmapStore:
        """The site's store, loaded from the stored copy when it is not in memory (blocking: call it off the event loop
        unless :meth:`loaded` says it is there). A site with no submaps is an empty store."""
        site = check_site(site)
        store = self.loaded(site)
        if store is not None:
            return store
        with self._lock:
            gate = self._loading.setdefault(site, threading.Lock())
        with gate:  # one load per site; the others wait for it
            store = self.loaded(site)
            if store is not None:
                return store
            # what building its index holds at once: the site twice (FAISS grows its array by copying) and a batch of rows
            # with its stacked copy
            count = int(self.shared.counts.get(site, 0))
            incoming = (2 * count + LOAD_BATCHES * min(count, BUILD_CHUNK)) * self._per_submap
            with self._lock:  # room first, so the site being read never sits beside what it will displace
                evicted = self._evict(keep=site, incoming=incoming)
            if evicted:
                give_back_memory()
            t0 = time.monotonic()
            with self._write_lock:
                store = self._make(site)
            seconds = time.monotonic() - t0
            with self._lock:
                self._loaded[site] = store
                self._loading.pop(site, None)
                self.loads += 1
                evicted = self._evict(keep=site)
            if evicted:
                give_back_memory()
        log.info("sites: loaded %r (%d submaps, %.1f MB) in %.2f s; %d sites in memory, %.1f MB", site, len(store), store.memory_bytes / 2**20,
                 seconds, len(self._loaded), self.memory_bytes / 2**20)  # fmt: skip
        return store

    def _evict(self, keep: str, incoming: int = 0) -> int:
        """Evict the least recently used sites but ``keep`` until the loaded ones and ``incoming`` bytes (a site about
        to load) fit the budget; returns how many."""
        if self.budget <= 0:
            return 0
        evicted = 0
        while self.memory_bytes + incoming > self.budget and any(k != keep for k in self._loaded):
            site = next(iter(self._loaded))
            if site == keep:
                self._loaded.move_to_end(site)
                continue
            store = self._loaded.pop(site)
            self._release(store)
            self.evictions += 1
            evicted += 1
            log.info("sites: evicted %r (%.1f MB) to stay within %.0f MB", site, store.memory_bytes / 2**20, self.budget / 2**20)
        if self.memory_bytes > self.budget:
            log.warning("sites: site %r alone holds %.1f MB, over the index memory budget of %.0f MB (LCD_INDEX_MEMORY_MB)", keep,
                        self.memory_bytes / 2**20, self.budget / 2**20)  # fmt: skip
        return evicted

    @staticmethod
    def _release(store: SubmapStore) -> None:
        release = getattr(store.shared, "release", None)
        if release is not None:
            release(store)  # PostgreSQL: its notifications are no longer applied to it

    @property
    def memory_bytes(self) -> int:
        """What the loaded sites hold in memory (their estimate)."""
        with self._lock:
            return sum(s.memory_bytes for s in self._loaded.values())

    @property
    def in_memory(self) -> list[str]:
        """The loaded sites, least recently used first."""
        with self._lock:
            return list(self._loaded)

    def counts(self) -> dict[str, int]:
        """Every site that holds submaps, with how many (PostgreSQL: read from the database now, blocking)."""
        read = getattr(self.shared, "site_counts", None)
        counts = read() if read is not None else dict(self.shared.counts)
        return {site: n for site, n in sorted(counts.items()) if n > 0}

    def total(self) -> int:
        """Submaps of every site, as last known here (no I/O)."""
        return sum(self.shared.counts.values())

    # -- writes ---------------------------------------------------------------------------
    def write(self, site: str, fn: Callable[[SubmapStore], T]) -> T:
        """``fn(store)`` on the site's current store, under the store's write lock (blocking)."""
        with self._write_lock:
            out = fn(self.get(site))
        with self._lock:
            evicted = self._evict(keep=check_site(site))  # the site grew: the others make room
        if evicted:
            give_back_memory()
        return out

    def drop(self, site: str) -> int:
        """Delete a site: every submap of it, in the stored copy and in memory. Returns how many submaps it held."""
        site = check_site(site)
        with self._write_lock:
            with self._lock:
                store = self._loaded.pop(site, None)
            if store is not None:
                self._release(store)
            return self.shared.drop_site(site)

    def close(self, timeout: float | None = 30.0) -> None:
        """Let the loaded sites' index rebuilds finish, then close what they share."""
        with self._lock:
            stores = list(self._loaded.values())
        for store in stores:
            store.vlads.wait(timeout)
        close = getattr(self.shared, "close", None)
        if close is not None:
            close()

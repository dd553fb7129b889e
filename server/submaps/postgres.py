"""A submap store that many replicas share: PostgreSQL is the source of truth.

Chosen by ``LCD_SUBMAP_STORE=postgresql://user:password@host:5432/db`` (a libpq URL;
``sslmode``, ``options=-csearch_path=...`` and the like pass through). Tables, created
if missing (under an advisory lock, so replicas that start together do not race)::

    lcd_store    one row: meta (jsonb: format, model, sizes, vocabulary hash),
                 dictionary (bytea: (C, D) float32 little-endian; NULL until the first submap; every site's),
                 version (bigint: the last write's)
    lcd_submaps  site (text), id (text), primary key (site, id); record (jsonb), vlad (bytea, C*D float32),
                 descriptors (bytea, K*D float32), keypoints (bytea, K*3 float32),
                 num_descriptors (int), version (bigint); for a submap built from
                 keyframes also feature_xyz (bytea, F*3 float32), feature_descriptors
                 (bytea, F*Df float32) and feature_dim (int), NULL otherwise; cloud
                 (bytea, N*6 float32: the registration cloud of an RGB-D query), NULL
                 for a submap stored without one; views (bytea: an npz of the keyframes' views,
                 :func:`~lcd.server.submaps.store.views_blob`), NULL without
                 (columns added to an older table at start-up)
    lcd_sites    site (text, primary key), submaps (int): how many submaps each site holds, kept by the writes

A database of the release before sites (``lcd-submaps/1``: ``lcd_submaps`` keyed by id alone) is migrated on open,
in the schema transaction: the ``site`` column is added with the value ``default`` for every row, the primary key
becomes (site, id), ``lcd_sites`` is counted from the rows, and the meta says ``lcd-submaps/2``. Every replica of a
deployment must run the same release (an older one cannot write the new table).

Writes, one transaction each: lock the ``lcd_store`` row (``SELECT ... FOR UPDATE``:
the writers of every replica take turns, so versions follow commit order, and a store
without a dictionary gets exactly one, fitted inside the lock by whichever replica
writes first), upsert the submap's row (record, VLAD and descriptors together: an id
written twice in a site keeps one row, the later), count it in ``lcd_sites``, take the next version, and ``NOTIFY
lcd_submaps``; PostgreSQL delivers the notification only if the transaction commits.
A replica killed mid-write leaves no row and no part of one.

Replicas in step: each replica listens on ``lcd_submaps`` on a connection and thread of
its own (:class:`PostgresShared`, one per replica whatever the number of sites). A notification names its site:
``put <version> <count> <site> <id>`` makes a replica that holds that site's index read the row and index it (an
older version than the one it holds is ignored); ``delete ...`` drops it; ``drop <version> 0 <site> -`` (the site
deleted) evicts the site; a replica that has not loaded the site only notes its count. On every (re)connect, and
every ``resync_s`` seconds, it compares the table's (id, version) pairs of the sites it holds with its own in one
snapshot and catches up, so a notification lost with a dropped connection costs at most ``resync_s``. A site's index
is loaded from the table when the site is first used (never from local files), then compared once more, so a write
that committed during the load is not missed.

Errors: a database that cannot be reached fails start-up (:class:`StoreError`); during
serving, a write or a read of stored descriptors it cannot complete is
:class:`~lcd.errors.Unavailable` (503 / UNAVAILABLE), and searches keep answering from
the replica's indexes.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from typing import Any, Callable, Iterator, TypeVar

import numpy as np

from lcd.errors import Unavailable
from lcd.maps import LiftedFeatures
from lcd.relocalize import MapData
from lcd.vlad import vlad

from .store import DEFAULT_SITE, Dictionary, StoreError, SubmapStore, check_site, views_blob, views_of_blob

log = logging.getLogger("lcd.server")
T = TypeVar("T")

CHANNEL = "lcd_submaps"
SCHEMA_LOCK = 0x6C63645F  # pg_advisory_xact_lock key of the schema creation ("lcd_")
LISTEN_POLL_S = 0.5  # the listener checks for shutdown this often
SCHEMA = """
CREATE TABLE IF NOT EXISTS lcd_store (
    singleton boolean PRIMARY KEY DEFAULT true CHECK (singleton),
    meta jsonb NOT NULL,
    dictionary bytea,
    version bigint NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS lcd_submaps (
    site text NOT NULL DEFAULT 'default',
    id text NOT NULL,
    record jsonb NOT NULL,
    vlad bytea NOT NULL,
    descriptors bytea NOT NULL,
    keypoints bytea NOT NULL,
    num_descriptors integer NOT NULL,
    version bigint NOT NULL,
    PRIMARY KEY (site, id)
);
CREATE SEQUENCE IF NOT EXISTS lcd_submap_version;
ALTER TABLE lcd_submaps ADD COLUMN IF NOT EXISTS feature_xyz bytea;
ALTER TABLE lcd_submaps ADD COLUMN IF NOT EXISTS feature_descriptors bytea;
ALTER TABLE lcd_submaps ADD COLUMN IF NOT EXISTS feature_dim integer;
ALTER TABLE lcd_submaps ADD COLUMN IF NOT EXISTS cloud bytea;
ALTER TABLE lcd_submaps ADD COLUMN IF NOT EXISTS views bytea;
ALTER TABLE lcd_submaps ADD COLUMN IF NOT EXISTS site text NOT NULL DEFAULT 'default';
ALTER TABLE lcd_submaps ALTER COLUMN vlad SET STORAGE EXTERNAL;
ALTER TABLE lcd_submaps ALTER COLUMN descriptors SET STORAGE EXTERNAL;
"""
PRIMARY_KEY = """
SELECT c.conname, array_agg(a.attname::text ORDER BY a.attname)
FROM pg_constraint c JOIN pg_attribute a ON a.attrelid = c.conrelid AND a.attnum = ANY(c.conkey)
WHERE c.conrelid = 'lcd_submaps'::regclass AND c.contype = 'p' GROUP BY c.conname
"""
SITES_TABLE = "CREATE TABLE lcd_sites (site text PRIMARY KEY, submaps integer NOT NULL)"


def is_postgres_url(location: str) -> bool:
    return location.startswith(("postgresql://", "postgres://"))


def redact(url: str) -> str:
    """The URL with its password replaced, for logs and messages."""
    return re.sub(r"(://[^:/@]+:)[^@]*@", r"\1***@", url)


def _blob(x: np.ndarray) -> bytes:
    return np.ascontiguousarray(x, dtype="<f4").tobytes()


def _array(data: bytes | memoryview, cols: int) -> np.ndarray:
    return np.frombuffer(bytes(data), dtype="<f4").reshape(-1, cols).astype(np.float32)


class PostgresShared:
    """What the sites of one PostgreSQL store share in a replica: the connections (write, read, listen), the listener
    thread, the dictionary, the sites whose indexes are loaded (``stores``) and every site's count.

    Opening it creates or migrates the tables (``first``: the first site's store, whose settings say what is
    expected) and starts the listener.
    """

    def __init__(self, url: str, first: "PostgresStore", resync_s: float = 30.0, connect_timeout_s: float = 10.0):
        import psycopg  # lazy: only this store needs it

        self._psycopg = psycopg
        self.url = url
        self.resync_s = float(resync_s)
        self.dictionary: Dictionary = first._dictionary
        self._connect_kw = {} if "connect_timeout" in url else {"connect_timeout": max(1, int(connect_timeout_s))}
        self._conns: dict[str, Any] = {}
        self._conn_locks = {"write": threading.Lock(), "read": threading.Lock()}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._horizon = -1  # the lcd_store version of the last full comparison
        self.stores: dict[str, PostgresStore] = {}  # the sites loaded in this replica
        self.counts: dict[str, int] = {}
        self.applied = 0  # remote changes applied (tests, logs)
        try:
            self._open(first)
        except psycopg.Error as exc:
            self.close()
            raise StoreError(f"cannot open the submap store at {redact(url)}: {type(exc).__name__}: {str(exc).strip()}") from None
        except BaseException:
            self.close()
            raise
        self._listener = threading.Thread(target=self._listen, name="lcd-store-listen", daemon=True)
        self._listener.start()

    # -- connections -------------------------------------------------------------------
    def _connect(self, autocommit: bool = True):
        return self._psycopg.connect(self.url, autocommit=autocommit, **self._connect_kw)

    def run(self, which: str, fn: Callable[[Any], T], what: str) -> T:
        """``fn(connection)`` on the write or read connection, reconnecting once if it broke."""
        with self._conn_locks[which]:
            for attempt in (0, 1):
                conn = self._conns.get(which)
                try:
                    if conn is None or conn.closed or conn.broken:
                        conn = self._conns[which] = self._connect()
                    return fn(conn)
                except self._psycopg.OperationalError as exc:
                    self._conns.pop(which, None)
                    if attempt == 1 or self._stop.is_set():
                        raise Unavailable(f"the submap database could not {what}: {type(exc).__name__}: {str(exc).strip()}", 1.0) from None
                except self._psycopg.Error as exc:
                    raise Unavailable(f"the submap database could not {what}: {type(exc).__name__}: {str(exc).strip()}", 1.0) from None
        raise AssertionError("unreachable")

    # -- start-up ----------------------------------------------------------------------
    def _open(self, first: "PostgresStore") -> None:
        from psycopg.types.json import Jsonb

        conn = self._conns["write"] = self._connect()
        with conn.transaction():
            conn.execute("SELECT pg_advisory_xact_lock(%s)", (SCHEMA_LOCK,))
            conn.execute(SCHEMA)
            for name, columns in conn.execute(PRIMARY_KEY).fetchall():
                if columns == ["id"]:  # the release before sites: ids were unique store-wide
                    conn.execute(f'ALTER TABLE lcd_submaps DROP CONSTRAINT "{name}", ADD PRIMARY KEY (site, id)')
                    log.info("submaps: %s: the submaps table now has sites (every existing submap is in %r)", redact(self.url), DEFAULT_SITE)
            if conn.execute("SELECT to_regclass('lcd_sites')").fetchone()[0] is None:
                conn.execute(SITES_TABLE)
                conn.execute("INSERT INTO lcd_sites SELECT site, count(*) FROM lcd_submaps GROUP BY site")
            dictionary = _blob(self.dictionary.centers) if first.vocabulary_given else None
            conn.execute("INSERT INTO lcd_store (meta, dictionary) VALUES (%s, %s) ON CONFLICT DO NOTHING", (Jsonb(first.expected_meta()), dictionary))
            meta, stored = conn.execute("SELECT meta, dictionary FROM lcd_store").fetchone()
            if first.check_meta(meta, redact(self.url)):
                conn.execute("UPDATE lcd_store SET meta = %s", (Jsonb(first.expected_meta()),))
            self.counts = dict(conn.execute("SELECT site, submaps FROM lcd_sites WHERE submaps > 0").fetchall())
        if stored is not None and not first.vocabulary_given:
            self.dictionary.centers = _array(stored, first.dim)
        listen = self._conns["listen"] = self._connect()
        listen.execute(f"LISTEN {CHANNEL}")  # before any site loads: no change can fall between the two
        self._conns["read"] = self._connect()

    def load_dictionary(self, dim: int) -> None:
        stored = self.run("read", lambda conn: conn.execute("SELECT dictionary FROM lcd_store").fetchone()[0], "read the dictionary")
        if stored is not None and self.dictionary.centers is None:
            self.dictionary.centers = _array(stored, dim)

    # -- the sites -----------------------------------------------------------------------
    def register(self, store: "PostgresStore") -> None:
        with self._lock:
            self.stores[store.site] = store

    def release(self, store: "PostgresStore") -> None:
        """A site's index evicted: its notifications are no longer applied here."""
        with self._lock:
            if self.stores.get(store.site) is store:
                del self.stores[store.site]

    def site_counts(self) -> dict[str, int]:
        """Every site of the table with its submap count (read now)."""
        rows = self.run("read", lambda conn: conn.execute("SELECT site, submaps FROM lcd_sites WHERE submaps > 0").fetchall(), "list the sites")
        self.counts = dict(rows)
        return dict(self.counts)

    def drop_site(self, site: str) -> int:
        """Delete every submap of a site, in one transaction; returns how many there were."""
        site = check_site(site)

        def drop(conn):
            with conn.transaction():
                conn.execute("SELECT 1 FROM lcd_store FOR UPDATE")
                conn.execute("DELETE FROM lcd_submaps WHERE site = %s", (site,))
                row = conn.execute("DELETE FROM lcd_sites WHERE site = %s RETURNING submaps", (site,)).fetchone()
                version = conn.execute("SELECT nextval('lcd_submap_version')").fetchone()[0]
                conn.execute("UPDATE lcd_store SET version = %s", (version,))
                conn.execute("SELECT pg_notify(%s, %s)", (CHANNEL, f"drop {version} 0 {site} -"))
            return 0 if row is None else int(row[0])

        count = self.run("write", drop, f"delete site {site!r}")
        self.counts.pop(site, None)
        store = self.stores.get(site)
        if store is not None:
            store.clear()
        return count

    # -- keeping in step ---------------------------------------------------------------
    def _listen(self) -> None:
        """The listener thread: notifications as they come, a full comparison every ``resync_s``."""
        next_sync = time.monotonic() + self.resync_s
        while not self._stop.is_set():
            try:
                conn = self._conns.get("listen")
                if conn is None or conn.closed or conn.broken:
                    conn = self._conns["listen"] = self._connect()
                    conn.execute(f"LISTEN {CHANNEL}")
                    self.resync()  # what was missed while disconnected
                for note in conn.notifies(timeout=LISTEN_POLL_S):
                    self._on_notify(note.payload)
                    if self._stop.is_set():
                        return
                if time.monotonic() >= next_sync:
                    self.resync()
                    next_sync = time.monotonic() + self.resync_s
            except Exception as exc:  # noqa: BLE001 - a dropped connection: retry, never die
                if self._stop.is_set():
                    return
                log.warning("submaps: the store listener lost %s (%s: %s); reconnecting", redact(self.url), type(exc).__name__, str(exc).strip())
                self._conns.pop("listen", None)
                self._stop.wait(1.0)

    def _on_notify(self, payload: str) -> None:
        parts = payload.split(" ", 4)
        try:
            op, version, count, site, sid = parts[0], int(parts[1]), int(parts[2]), parts[3], parts[4]
        except (IndexError, ValueError):
            log.warning("submaps: ignoring a malformed notification %r", payload[:200])
            return
        if count > 0:
            self.counts[site] = count
        else:
            self.counts.pop(site, None)
        store = self.stores.get(site)
        if store is None:
            return
        if op == "drop":
            store.clear()  # still registered: writes to the site from now on reach it
        elif op == "delete":
            store._drop_older(sid, version)
        elif op == "put" and store._versions.get(sid, -1) < version:
            store._fetch([sid])

    def resync(self) -> int:
        """Compare the table's (id, version) pairs of the loaded sites with their indexes in one snapshot and catch up;
        returns the changes."""
        with self._lock:
            stores = dict(self.stores)

        def snapshot(conn):
            with conn.transaction():
                conn.execute("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ")
                horizon = conn.execute("SELECT version FROM lcd_store").fetchone()[0]
                if horizon == self._horizon:
                    return horizon, None, None
                rows = conn.execute("SELECT site, id, version FROM lcd_submaps WHERE site = ANY(%s)", (list(stores),)).fetchall()
                counts = dict(conn.execute("SELECT site, submaps FROM lcd_sites WHERE submaps > 0").fetchall())
                return horizon, rows, counts

        horizon, rows, counts = self.run("read", snapshot, "compare submaps")
        if rows is None:
            return 0
        tables: dict[str, dict[str, int]] = {site: {} for site in stores}
        for site, sid, version in rows:
            tables[site][sid] = version
        changes = sum(store.catch_up(tables[site], horizon) for site, store in stores.items())
        self.counts = counts
        self._horizon = horizon
        return changes

    def close(self) -> None:
        self._stop.set()
        listener = getattr(self, "_listener", None)
        if listener is not None and listener is not threading.current_thread():
            listener.join()
        for conn in list(self._conns.values()):
            try:
                conn.close()
            except Exception:  # noqa: BLE001
                pass
        self._conns.clear()


class PostgresStore(SubmapStore):
    """The submaps of one site of a PostgreSQL database shared by replicas; see the module docstring.

    Args:
        url: the libpq connection URL (its password is never logged).
        resync_s: seconds between full (id, version) comparisons with the table.
        connect_timeout_s: libpq's connect_timeout when the URL gives none.
        shared: the replica's :class:`PostgresShared` (None: opened here, and closed with this store).
        the rest: as :class:`~lcd.server.submaps.store.SubmapStore`.
    """

    kind = "postgresql"

    def __init__(self, url: str, descriptor_dim: int, model_id: dict[str, str], clusters: int = 64, seed: int = 0, *,
                 resync_s: float = 30.0, connect_timeout_s: float = 10.0, shared: PostgresShared | None = None, **kw):  # fmt: skip
        super().__init__(descriptor_dim, model_id, clusters, seed, dictionary=shared.dictionary if shared is not None else None, **kw)
        self._owns_shared = shared is None
        self.shared = shared if shared is not None else PostgresShared(url, self, resync_s, connect_timeout_s)
        self.url = self.shared.url
        try:
            count = self._load()
            self.shared.register(self)
            self._compare()  # what committed between the load's snapshot and the registration
        except BaseException:
            if self._owns_shared:
                self.shared.close()
            raise
        log.info("submaps: site %r: %d loaded from %s (%s index)", self.site, count, redact(self.url), self.index.kind)

    @property
    def location(self) -> str:
        return redact(self.url)

    @property
    def _conns(self) -> dict[str, Any]:
        return self.shared._conns

    @property
    def applied(self) -> int:
        return self.shared.applied

    def _run(self, which: str, fn: Callable[[Any], T], what: str) -> T:
        return self.shared.run(which, fn, what)

    # -- loading and keeping in step ------------------------------------------------------
    def _load(self) -> int:
        """Every (id, record, VLAD, version) of the site into the index, in one snapshot, streamed: at most one cursor
        batch of rows is held besides the index being built."""
        if self.centers is None:
            self.shared.load_dictionary(self.dim)

        def read(conn):
            with conn.transaction():
                conn.execute("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ")
                count = conn.execute("SELECT count(*) FROM lcd_submaps WHERE site = %s", (self.site,)).fetchone()[0]
                with conn.cursor(name="lcd_load") as cur:
                    cur.itersize = 256
                    # a fair sample first (an IVF build fits its PCA on the first vectors)
                    cur.execute("SELECT id, record, vlad, version FROM lcd_submaps WHERE site = %s ORDER BY md5(id)", (self.site,))

                    def items():
                        for sid, record, vector, version in cur:
                            self._records[sid], self._versions[sid] = record, version
                            yield sid, np.frombuffer(vector, "<f4")

                    self.vlads.load(items(), count)
            return count

        return self._run("read", read, f"load site {self.site!r}")

    def _compare(self) -> int:
        def read(conn):
            with conn.transaction():
                conn.execute("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ")
                horizon = conn.execute("SELECT version FROM lcd_store").fetchone()[0]
                return horizon, dict(conn.execute("SELECT id, version FROM lcd_submaps WHERE site = %s", (self.site,)).fetchall())

        horizon, table = self._run("read", read, f"compare site {self.site!r}")
        return self.catch_up(table, horizon)

    def catch_up(self, table: dict[str, int], horizon: int) -> int:
        """Index the rows of ``table`` ({id: version}, a snapshot at ``horizon``) newer than held, drop what it lacks."""
        with self._lock:
            held = dict(self._versions)
        stale = [sid for sid, v in table.items() if held.get(sid, -1) < v]
        # an id held but absent from the snapshot was deleted, unless it was written after the snapshot
        gone = [sid for sid, v in held.items() if sid not in table and v <= horizon]
        for start in range(0, len(stale), 256):
            self._fetch(stale[start : start + 256])
        for sid in gone:
            self._drop_older(sid, horizon + 1)
        if stale or gone:
            log.info("submaps: site %r caught up with %s: %d written, %d deleted elsewhere", self.site, redact(self.url), len(stale), len(gone))
        return len(stale) + len(gone)

    def resync(self) -> int:
        """The replica's comparison with the table (every loaded site); returns the changes."""
        return self.shared.resync()

    def _fetch(self, ids: list[str]) -> None:
        """Read these ids' rows and index them (missing rows: deleted since; their delete notification follows)."""

        def read(conn):
            return conn.execute("SELECT record, vlad, version FROM lcd_submaps WHERE site = %s AND id = ANY(%s)", (self.site, ids)).fetchall()

        rows = self._run("read", read, "read submaps")
        if rows and self.centers is None:
            self.shared.load_dictionary(self.dim)
        for record, vector, version in rows:
            if self._put(record, np.frombuffer(bytes(vector), "<f4").astype(np.float32), version):
                self.shared.applied += 1

    def _drop_older(self, submap_id: str, version: int) -> None:
        with self._lock:
            held = self._versions.get(submap_id)
            if held is not None and held < version:
                self._drop(submap_id)
                self.shared.applied += 1

    def clear(self) -> None:
        """Forget every submap held (the site was deleted)."""
        with self._lock:
            for sid in list(self._records):
                self._drop(sid)

    # -- API ---------------------------------------------------------------------------
    def add(self, submap_id: str, descriptors: np.ndarray, keypoints: np.ndarray, metadata: dict, num_points: int, extra: dict | None = None,
            features: LiftedFeatures | None = None, cloud: np.ndarray | None = None, views: list[dict] | None = None) -> dict:  # fmt: skip
        from psycopg.types.json import Jsonb

        self._check_descriptors(submap_id, descriptors)
        self._check_features(submap_id, features)
        cloud = self._check_cloud(submap_id, cloud)
        record = self._record(submap_id, metadata, num_points, len(descriptors), extra, features, cloud, views)
        blobs = (_blob(descriptors), _blob(keypoints))
        fblobs = (None, None, None) if features is None else (_blob(features.xyz), _blob(features.descriptors), int(features.descriptors.shape[1]))
        vblob = views_blob(views)
        site = self.site

        def write(conn):
            with conn.transaction():
                stored = conn.execute("SELECT dictionary FROM lcd_store FOR UPDATE").fetchone()[0]
                if self.vocabulary_given:
                    centers = self.centers
                elif stored is not None:
                    centers = _array(stored, self.dim)
                else:  # the first submap of the store, on whichever replica writes first
                    centers = self._fit_dictionary(submap_id, descriptors)
                    conn.execute("UPDATE lcd_store SET dictionary = %s", (_blob(centers),))
                    log.info("submaps: fitted the %d-word dictionary on %r (%d descriptors)", self.clusters, submap_id, len(descriptors))
                vector = vlad(descriptors, centers)
                version = conn.execute("SELECT nextval('lcd_submap_version')").fetchone()[0]
                inserted = conn.execute(
                    "INSERT INTO lcd_submaps (site, id, record, vlad, descriptors, keypoints, num_descriptors, version, feature_xyz, feature_descriptors, feature_dim, cloud, views) "
                    "VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s) ON CONFLICT (site, id) DO UPDATE SET record = EXCLUDED.record, "
                    "vlad = EXCLUDED.vlad, descriptors = EXCLUDED.descriptors, keypoints = EXCLUDED.keypoints, "
                    "num_descriptors = EXCLUDED.num_descriptors, version = EXCLUDED.version, feature_xyz = EXCLUDED.feature_xyz, "
                    "feature_descriptors = EXCLUDED.feature_descriptors, feature_dim = EXCLUDED.feature_dim, cloud = EXCLUDED.cloud, views = EXCLUDED.views "
                    "RETURNING (xmax = 0)",
                    (site, submap_id, Jsonb(record), _blob(vector), *blobs, len(descriptors), version, *fblobs, None if cloud is None else _blob(cloud), vblob),
                ).fetchone()[0]  # fmt: skip
                step = 1 if inserted else 0  # xmax = 0: a new row, not an update
                count = conn.execute("INSERT INTO lcd_sites VALUES (%s, %s) ON CONFLICT (site) DO UPDATE SET submaps = lcd_sites.submaps + %s RETURNING submaps",
                                     (site, step, step)).fetchone()[0]  # fmt: skip
                conn.execute("UPDATE lcd_store SET version = %s", (version,))
                conn.execute("SELECT pg_notify(%s, %s)", (CHANNEL, f"put {version} {count} {site} {submap_id}"))
            return centers, vector, version, count

        centers, vector, version, count = self._run("write", write, f"store submap {submap_id!r}")
        if self.centers is None:
            self.centers = centers
        self.shared.counts[site] = count
        self._put(record, vector, version)
        return record

    def remove(self, submap_id: str) -> None:
        self.get(submap_id)
        site = self.site

        def delete(conn):
            with conn.transaction():
                conn.execute("SELECT 1 FROM lcd_store FOR UPDATE")
                gone = conn.execute("DELETE FROM lcd_submaps WHERE site = %s AND id = %s RETURNING id", (site, submap_id)).fetchone()
                row = conn.execute("UPDATE lcd_sites SET submaps = submaps - %s WHERE site = %s RETURNING submaps", (1 if gone else 0, site)).fetchone()
                count = 0 if row is None else int(row[0])
                if count <= 0:
                    conn.execute("DELETE FROM lcd_sites WHERE site = %s", (site,))
                version = conn.execute("SELECT nextval('lcd_submap_version')").fetchone()[0]
                conn.execute("UPDATE lcd_store SET version = %s", (version,))
                conn.execute("SELECT pg_notify(%s, %s)", (CHANNEL, f"delete {version} {count} {site} {submap_id}"))
            return gone is not None, version, count

        existed, version, count = self._run("write", delete, f"delete submap {submap_id!r}")
        if count > 0:
            self.shared.counts[site] = count
        else:
            self.shared.counts.pop(site, None)
        self._drop_older(submap_id, version)
        if not existed:
            raise self.not_found(submap_id)

    def _row(self, submap_id: str, columns: str, what: str) -> tuple:
        """One row's ``columns`` of a submap (the names are ours, never a request's). Raises NotFound."""

        def read(conn):
            return conn.execute(f"SELECT {columns} FROM lcd_submaps WHERE site = %s AND id = %s", (self.site, submap_id)).fetchone()

        row = self._run("read", read, f"read {what} of submap {submap_id!r}")
        if row is None:  # deleted elsewhere since get()
            raise self.not_found(submap_id)
        return row

    def arrays(self, submap_id: str) -> tuple[np.ndarray, np.ndarray]:
        self.get(submap_id)
        row = self._row(submap_id, "descriptors, keypoints", "the descriptors")
        return _array(row[0], self.dim), _array(row[1], 3)

    def map_data(self, submap_id: str, with_cloud: bool = False) -> MapData:
        """One row read: the descriptors, keypoints and features (and with_cloud the cloud) of the same write."""
        record = self.get(submap_id)
        row = self._row(submap_id, "descriptors, keypoints, feature_xyz, feature_descriptors, feature_dim, " + ("cloud" if with_cloud else "NULL"), "the arrays")
        features = None
        if row[2] is not None:
            features = LiftedFeatures(record.get("features", {}).get("kind", "sift"), _array(row[2], 3), _array(row[3], int(row[4])))
        cloud = None if row[5] is None else _array(row[5], 6)
        return MapData(_array(row[0], self.dim), _array(row[1], 3), features, record.get("nominal_depth"), cloud)

    def cloud(self, submap_id: str) -> np.ndarray | None:
        self.get(submap_id)
        row = self._row(submap_id, "cloud", "the cloud")
        return None if row[0] is None else _array(row[0], 6)

    def views(self, submap_id: str) -> list[dict]:
        self.get(submap_id)
        return views_of_blob(self._row(submap_id, "views", "the keyframe views")[0])

    def features(self, submap_id: str) -> LiftedFeatures | None:
        record = self.get(submap_id)
        row = self._row(submap_id, "feature_xyz, feature_descriptors, feature_dim", "the features")
        if row[0] is None:
            return None
        return LiftedFeatures(record.get("features", {}).get("kind", "sift"), _array(row[0], 3), _array(row[1], int(row[2])))

    def _read_vlads(self, ids: list[str]) -> Iterator[tuple[str, np.ndarray]]:
        def read(conn):
            return conn.execute("SELECT id, vlad FROM lcd_submaps WHERE site = %s AND id = ANY(%s)", (self.site, ids)).fetchall()

        for sid, vector in self._run("read", read, "read VLADs"):
            yield sid, np.frombuffer(bytes(vector), "<f4").astype(np.float32)

    def close(self, timeout: float | None = 30.0) -> None:
        """Let a running index rebuild finish; a store opened alone also stops its listener and closes its connections."""
        self.shared.release(self)
        super().close(timeout)
        if self._owns_shared:
            self.shared.close()

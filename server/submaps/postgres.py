"""A submap store that many replicas share: PostgreSQL is the source of truth.

Chosen by ``LCD_SUBMAP_STORE=postgresql://user:password@host:5432/db`` (a libpq URL;
``sslmode``, ``options=-csearch_path=...`` and the like pass through). Tables, created
if missing (under an advisory lock, so replicas that start together do not race)::

    lcd_store    one row: meta (jsonb: format, model, sizes, vocabulary hash),
                 dictionary (bytea: (C, D) float32 little-endian; NULL until the first submap),
                 version (bigint: the last write's)
    lcd_submaps  id (text, primary key), record (jsonb), vlad (bytea, C*D float32),
                 descriptors (bytea, K*D float32), keypoints (bytea, K*3 float32),
                 num_descriptors (int), version (bigint); for a submap built from
                 keyframes also feature_xyz (bytea, F*3 float32), feature_descriptors
                 (bytea, F*Df float32) and feature_dim (int), NULL otherwise; cloud
                 (bytea, N*6 float32: the registration cloud of an RGB-D query), NULL
                 for a submap stored without one; views (bytea: an npz of the keyframes' views,
                 :func:`~lcd.server.submaps.store.views_blob`), NULL without
                 (columns added to an older table at start-up)

Writes, one transaction each: lock the ``lcd_store`` row (``SELECT ... FOR UPDATE``:
the writers of every replica take turns, so versions follow commit order, and a store
without a dictionary gets exactly one, fitted inside the lock by whichever replica
writes first), upsert the submap's row (record, VLAD and descriptors together: an id
written twice keeps one row, the later), take the next version, and ``NOTIFY
lcd_submaps``; PostgreSQL delivers the notification only if the transaction commits.
A replica killed mid-write leaves no row and no part of one.

Replicas in step: each replica listens on ``lcd_submaps`` on a connection and thread of
its own. A ``put <version> <id>`` notification makes it read that row and index it (an
older version than the one it holds is ignored); ``delete <version> <id>`` drops it.
On every (re)connect, and every ``resync_s`` seconds, it compares the table's (id,
version) pairs with its own in one snapshot and catches up, so a notification lost
with a dropped connection costs at most ``resync_s``. A starting replica LISTENs first
and then loads every (id, record, VLAD, version) from the table, never from local files.

Errors: a database that cannot be reached fails start-up (:class:`StoreError`); during
serving, a write or a read of stored descriptors it cannot complete is
:class:`~lcd.errors.Unavailable` (503 / UNAVAILABLE), and searches keep answering from
the replica's index.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from typing import Any, Callable, Iterator, TypeVar

import numpy as np

from lcd.errors import NotFound, Unavailable
from lcd.maps import LiftedFeatures
from lcd.relocalize import MapData
from lcd.vlad import vlad

from .store import StoreError, SubmapStore, views_blob, views_of_blob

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
    id text PRIMARY KEY,
    record jsonb NOT NULL,
    vlad bytea NOT NULL,
    descriptors bytea NOT NULL,
    keypoints bytea NOT NULL,
    num_descriptors integer NOT NULL,
    version bigint NOT NULL
);
CREATE SEQUENCE IF NOT EXISTS lcd_submap_version;
ALTER TABLE lcd_submaps ADD COLUMN IF NOT EXISTS feature_xyz bytea;
ALTER TABLE lcd_submaps ADD COLUMN IF NOT EXISTS feature_descriptors bytea;
ALTER TABLE lcd_submaps ADD COLUMN IF NOT EXISTS feature_dim integer;
ALTER TABLE lcd_submaps ADD COLUMN IF NOT EXISTS cloud bytea;
ALTER TABLE lcd_submaps ADD COLUMN IF NOT EXISTS views bytea;
"""


def is_postgres_url(location: str) -> bool:
    return location.startswith(("postgresql://", "postgres://"))


def redact(url: str) -> str:
    """The URL with its password replaced, for logs and messages."""
    return re.sub(r"(://[^:/@]+:)[^@]*@", r"\1***@", url)


def _blob(x: np.ndarray) -> bytes:
    return np.ascontiguousarray(x, dtype="<f4").tobytes()


def _array(data: bytes | memoryview, cols: int) -> np.ndarray:
    return np.frombuffer(bytes(data), dtype="<f4").reshape(-1, cols).astype(np.float32)


class PostgresStore(SubmapStore):
    """Submaps in a PostgreSQL database shared by replicas; see the module docstring.

    Args:
        url: the libpq connection URL (its password is never logged).
        resync_s: seconds between full (id, version) comparisons with the table.
        connect_timeout_s: libpq's connect_timeout when the URL gives none.
        the rest: as :class:`~lcd.server.submaps.store.SubmapStore`.
    """

    kind = "postgresql"

    def __init__(self, url: str, descriptor_dim: int, model_id: dict[str, str], clusters: int = 64, seed: int = 0, *,
                 resync_s: float = 30.0, connect_timeout_s: float = 10.0, **kw):  # fmt: skip
        import psycopg  # lazy: only this store needs it

        super().__init__(descriptor_dim, model_id, clusters, seed, **kw)
        self._psycopg = psycopg
        self.url = url
        self.resync_s = float(resync_s)
        self._connect_kw = {} if "connect_timeout" in url else {"connect_timeout": max(1, int(connect_timeout_s))}
        self._conns: dict[str, Any] = {}
        self._conn_locks = {"write": threading.Lock(), "read": threading.Lock()}
        self._stop = threading.Event()
        self._horizon = -1  # the lcd_store version of the last full comparison
        self.applied = 0  # remote changes applied (tests, logs)
        try:
            self._open()
        except psycopg.Error as exc:
            self.close()
            raise StoreError(f"cannot open the submap store at {redact(url)}: {type(exc).__name__}: {str(exc).strip()}") from None
        except BaseException:
            self.close()
            raise
        self._listener = threading.Thread(target=self._listen, name="lcd-store-listen", daemon=True)
        self._listener.start()

    @property
    def location(self) -> str:
        return redact(self.url)

    # -- connections -------------------------------------------------------------------
    def _connect(self, autocommit: bool = True):
        return self._psycopg.connect(self.url, autocommit=autocommit, **self._connect_kw)

    def _run(self, which: str, fn: Callable[[Any], T], what: str) -> T:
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
    def _open(self) -> None:
        from psycopg.types.json import Jsonb

        conn = self._conns["write"] = self._connect()
        with conn.transaction():
            conn.execute("SELECT pg_advisory_xact_lock(%s)", (SCHEMA_LOCK,))
            conn.execute(SCHEMA)
            dictionary = _blob(self.centers) if self.centers is not None else None
            conn.execute("INSERT INTO lcd_store (meta, dictionary) VALUES (%s, %s) ON CONFLICT DO NOTHING", (Jsonb(self.expected_meta()), dictionary))
            meta, stored = conn.execute("SELECT meta, dictionary FROM lcd_store").fetchone()
        self.check_meta(meta, redact(self.url))
        if stored is not None and not self.vocabulary_given:
            self.centers = _array(stored, self.dim)
        listen = self._conns["listen"] = self._connect()
        listen.execute(f"LISTEN {CHANNEL}")  # before the load: no change can fall between the two
        self._conns["read"] = self._connect()
        count = self._load()
        log.info("submaps: %d loaded from %s (%s index)", count, redact(self.url), self.index.kind)

    def _load(self) -> int:
        """Every (id, record, VLAD, version) of the table into the index, in one snapshot."""
        conn = self._conns["read"]
        with conn.transaction():
            conn.execute("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ")
            self._horizon = conn.execute("SELECT version FROM lcd_store").fetchone()[0]
            items: list[tuple[str, np.ndarray]] = []
            with conn.cursor(name="lcd_load") as cur:
                cur.itersize = 256
                cur.execute("SELECT id, record, vlad, version FROM lcd_submaps ORDER BY md5(id)")  # a fair sample first (IVF fit)
                for sid, record, vector, version in cur:
                    self._records[sid], self._versions[sid] = record, version
                    items.append((sid, np.frombuffer(bytes(vector), "<f4").astype(np.float32)))
        self.vlads.load(iter(items), len(items))
        return len(items)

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
        op, _, rest = payload.partition(" ")
        version_s, _, sid = rest.partition(" ")
        try:
            version = int(version_s)
        except ValueError:
            log.warning("submaps: ignoring a malformed notification %r", payload[:200])
            return
        if op == "delete":
            self._drop_older(sid, version)
        elif op == "put" and self._versions.get(sid, -1) < version:
            self._fetch([sid])

    def _fetch(self, ids: list[str]) -> None:
        """Read these ids' rows and index them (missing rows: deleted since; their delete notification follows)."""

        def read(conn):
            return conn.execute("SELECT record, vlad, version FROM lcd_submaps WHERE id = ANY(%s)", (ids,)).fetchall()

        rows = self._run("read", read, "read submaps")
        if rows and self.centers is None:
            self._load_dictionary()
        for record, vector, version in rows:
            if self._put(record, np.frombuffer(bytes(vector), "<f4").astype(np.float32), version):
                self.applied += 1

    def _drop_older(self, submap_id: str, version: int) -> None:
        with self._lock:
            held = self._versions.get(submap_id)
            if held is not None and held < version:
                self._drop(submap_id)
                self.applied += 1

    def _load_dictionary(self) -> None:
        stored = self._run("read", lambda conn: conn.execute("SELECT dictionary FROM lcd_store").fetchone()[0], "read the dictionary")
        if stored is not None and self.centers is None:
            self.centers = _array(stored, self.dim)

    def resync(self) -> int:
        """Compare the table's (id, version) pairs with the index's in one snapshot and catch up; returns the changes."""

        def snapshot(conn):
            with conn.transaction():
                conn.execute("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ")
                horizon = conn.execute("SELECT version FROM lcd_store").fetchone()[0]
                if horizon == self._horizon:
                    return horizon, None
                return horizon, dict(conn.execute("SELECT id, version FROM lcd_submaps").fetchall())

        horizon, table = self._run("read", snapshot, "compare submaps")
        if table is None:
            return 0
        with self._lock:
            held = dict(self._versions)
        stale = [sid for sid, v in table.items() if held.get(sid, -1) < v]
        # an id held but absent from the snapshot was deleted, unless it was written after the snapshot
        gone = [sid for sid, v in held.items() if sid not in table and v <= horizon]
        for start in range(0, len(stale), 256):
            self._fetch(stale[start : start + 256])
        for sid in gone:
            self._drop_older(sid, horizon + 1)
        self._horizon = horizon
        if stale or gone:
            log.info("submaps: caught up with %s: %d written, %d deleted elsewhere", redact(self.url), len(stale), len(gone))
        return len(stale) + len(gone)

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
                conn.execute(
                    "INSERT INTO lcd_submaps (id, record, vlad, descriptors, keypoints, num_descriptors, version, feature_xyz, feature_descriptors, feature_dim, cloud, views) "
                    "VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s) ON CONFLICT (id) DO UPDATE SET record = EXCLUDED.record, "
                    "vlad = EXCLUDED.vlad, descriptors = EXCLUDED.descriptors, keypoints = EXCLUDED.keypoints, "
                    "num_descriptors = EXCLUDED.num_descriptors, version = EXCLUDED.version, feature_xyz = EXCLUDED.feature_xyz, "
                    "feature_descriptors = EXCLUDED.feature_descriptors, feature_dim = EXCLUDED.feature_dim, cloud = EXCLUDED.cloud, views = EXCLUDED.views",
                    (submap_id, Jsonb(record), _blob(vector), *blobs, len(descriptors), version, *fblobs, None if cloud is None else _blob(cloud), vblob),
                )  # fmt: skip
                conn.execute("UPDATE lcd_store SET version = %s", (version,))
                conn.execute("SELECT pg_notify(%s, %s)", (CHANNEL, f"put {version} {submap_id}"))
            return centers, vector, version

        centers, vector, version = self._run("write", write, f"store submap {submap_id!r}")
        if self.centers is None:
            self.centers = centers
        self._put(record, vector, version)
        return record

    def remove(self, submap_id: str) -> None:
        self.get(submap_id)

        def delete(conn):
            with conn.transaction():
                conn.execute("SELECT 1 FROM lcd_store FOR UPDATE")
                gone = conn.execute("DELETE FROM lcd_submaps WHERE id = %s RETURNING id", (submap_id,)).fetchone()
                version = conn.execute("SELECT nextval('lcd_submap_version')").fetchone()[0]
                conn.execute("UPDATE lcd_store SET version = %s", (version,))
                conn.execute("SELECT pg_notify(%s, %s)", (CHANNEL, f"delete {version} {submap_id}"))
            return gone is not None, version

        existed, version = self._run("write", delete, f"delete submap {submap_id!r}")
        self._drop_older(submap_id, version)
        if not existed:
            raise NotFound(f"no submap with id {submap_id!r}")

    def _row(self, submap_id: str, columns: str, what: str) -> tuple:
        """One row's ``columns`` of a submap (the names are ours, never a request's). Raises NotFound."""

        def read(conn):
            return conn.execute(f"SELECT {columns} FROM lcd_submaps WHERE id = %s", (submap_id,)).fetchone()

        row = self._run("read", read, f"read {what} of submap {submap_id!r}")
        if row is None:  # deleted elsewhere since get()
            raise NotFound(f"no submap with id {submap_id!r}")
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
            return conn.execute("SELECT id, vlad FROM lcd_submaps WHERE id = ANY(%s)", (ids,)).fetchall()

        for sid, vector in self._run("read", read, "read VLADs"):
            yield sid, np.frombuffer(bytes(vector), "<f4").astype(np.float32)

    def close(self, timeout: float | None = 30.0) -> None:
        """Stop the listener, let a running index rebuild finish, close the connections."""
        self._stop.set()
        listener = getattr(self, "_listener", None)
        if listener is not None:
            listener.join(timeout if timeout is not None else None)
        super().close(timeout)
        for conn in list(self._conns.values()):
            try:
                conn.close()
            except Exception:  # noqa: BLE001
                pass
        self._conns.clear()

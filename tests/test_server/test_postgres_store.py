"""PostgresStore on a real PostgreSQL server: one transaction a write, replicas in step, one dictionary.

Every test gets a fresh database on the session's server (``pg_url``, started from the
machine's binaries; skipped with the reason where none can start). Two store objects
on one database stand for two replicas; the replica processes are test_replicas.py.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from lcd.errors import InvalidInput, NotFound
from lcd.server.submaps import FolderStore, StoreError
from lcd.server.submaps.postgres import PostgresStore, redact
from lcd.vlad import vlad
from lcdtest.helpers import wait_for

D = 16
MODEL = {"model": "m", "point_encoder_sha256": "abc"}


def unit(rng, n: int, d: int = D) -> np.ndarray:
    x = rng.standard_normal((n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def pg(url: str, **kw) -> PostgresStore:
    return PostgresStore(url, D, kw.pop("model", MODEL), clusters=8, seed=0, resync_s=kw.pop("resync_s", 30.0), **kw)


def add(s, sid: str, desc: np.ndarray, meta: dict | None = None) -> dict:
    return s.add(sid, desc, np.arange(3 * len(desc), dtype=np.float32).reshape(-1, 3), meta or {}, num_points=10 * len(desc))


@pytest.fixture
def views():
    rng = np.random.default_rng(1)
    return {f"room-{i}": unit(rng, 40 + 5 * i) for i in range(5)}


class TestOneStore:
    def test_same_answers_as_the_folder_store(self, pg_url, tmp_path, views):
        """Dictionary, VLADs, search scores, records and arrays equal the folder store's for the same writes."""
        a, b = pg(pg_url), FolderStore(tmp_path, D, MODEL, clusters=8, seed=0)
        try:
            for sid, desc in views.items():
                add(a, sid, desc, {"floor": sid})
                add(b, sid, desc, {"floor": sid})
            np.testing.assert_array_equal(a.centers, b.centers)
            query = views["room-3"][::2]
            hits_a, hits_b = a.search(query, 5), b.search(query, 5)
            assert [h["id"] for h in hits_a] == [h["id"] for h in hits_b] and hits_a[0]["id"] == "room-3"
            np.testing.assert_allclose([h["score"] for h in hits_a], [h["score"] for h in hits_b], atol=1e-6)
            desc, kp = a.arrays("room-2")
            np.testing.assert_array_equal(desc, views["room-2"])
            assert kp.shape == (len(desc), 3) and kp[1, 0] == 3.0
            assert a.get("room-1")["metadata"] == {"floor": "room-1"} and [r["id"] for r in a.list()] == sorted(views)
            a.remove("room-1")
            assert "room-1" not in a and len(a) == 4
            with pytest.raises(NotFound):
                a.arrays("room-1")
            with pytest.raises(NotFound):
                a.remove("room-1")
        finally:
            a.close()

    def test_reopen_loads_from_the_table(self, pg_url, views):
        a = pg(pg_url)
        for sid, desc in views.items():
            add(a, sid, desc)
        centers = a.centers.copy()
        a.close()
        b = pg(pg_url)
        try:
            assert sorted(r["id"] for r in b.list()) == sorted(views) and b.index_info["size"] == 5
            np.testing.assert_array_equal(b.centers, centers)
            assert b.search(views["room-0"], 1)[0]["id"] == "room-0"
        finally:
            b.close()

    def test_features_are_stored_in_the_same_row(self, pg_url, views):
        from lcd.maps import LiftedFeatures

        rng = np.random.default_rng(2)
        feats = LiftedFeatures("sift", rng.random((25, 3)).astype(np.float32), rng.random((25, 128)).astype(np.float32))
        a = pg(pg_url)
        try:
            a.add("kf", views["room-0"], np.zeros((len(views["room-0"]), 3), np.float32), {}, num_points=5, features=feats)
            add(a, "bare", views["room-1"])
        finally:
            a.close()
        b = pg(pg_url)  # another replica, after a restart: everything comes from the table
        try:
            data = b.map_data("kf")
            np.testing.assert_array_equal(data.features.xyz, feats.xyz)
            np.testing.assert_array_equal(data.features.descriptors, feats.descriptors)
            np.testing.assert_array_equal(data.descriptors, views["room-0"])
            assert b.get("kf")["features"] == {"kind": "sift", "count": 25, "dim": 128}
            assert b.features("bare") is None and b.map_data("bare").features is None
            add(b, "kf", views["room-2"])  # replaced by a bare cloud: the features go with the old row
            assert b.features("kf") is None
        finally:
            b.close()

    def test_the_registration_cloud_is_stored_in_the_same_row(self, pg_url, views):
        cloud = np.c_[np.random.default_rng(3).random((400, 6))].astype(np.float32)
        a = pg(pg_url)
        try:
            record = a.add("c", views["room-0"], np.zeros((len(views["room-0"]), 3), np.float32), {}, num_points=400, cloud=cloud)
            assert record["cloud"] == {"count": 400}
        finally:
            a.close()
        b = pg(pg_url)  # another replica: the table holds it
        try:
            np.testing.assert_array_equal(b.cloud("c"), cloud)
            np.testing.assert_array_equal(b.map_data("c", with_cloud=True).cloud, cloud)
            assert b.map_data("c").cloud is None and b.get("c")["cloud"] == {"count": 400}
            add(b, "c", views["room-1"])  # replaced without one: the cloud goes with the old row
            assert b.cloud("c") is None
        finally:
            b.close()

    def test_who_wrote_a_submap_last_is_stored(self, pg_url, views):
        """The service passes the writing key's fingerprint (lcd.server.auth) as written_by; the row's record keeps it."""
        a = pg(pg_url)
        try:
            kp = np.zeros((len(views["room-0"]), 3), np.float32)
            a.add("w", views["room-0"], kp, {}, num_points=1, extra={"written_by": "sha256:aaaaaaaaaaaa"})
            a.add("w", views["room-0"], kp, {}, num_points=1, extra={"written_by": "sha256:bbbbbbbbbbbb"})
        finally:
            a.close()
        b = pg(pg_url)
        try:
            assert b.get("w")["written_by"] == "sha256:bbbbbbbbbbbb"
        finally:
            b.close()

    def test_first_submap_needs_enough_descriptors_and_nothing_is_stored(self, pg_url):
        a = pg(pg_url)
        try:
            with pytest.raises(InvalidInput, match="at least 8"):
                add(a, "tiny", unit(np.random.default_rng(0), 5))
            assert len(a) == 0 and a.centers is None
            b = pg(pg_url)
            assert len(b) == 0 and b.centers is None  # the failed transaction left no dictionary either
            b.close()
        finally:
            a.close()

    def test_another_model_is_refused(self, pg_url, views):
        a = pg(pg_url)
        add(a, "room-0", views["room-0"])
        a.close()
        with pytest.raises(StoreError, match="another model"):
            pg(pg_url, model={"model": "other", "point_encoder_sha256": "def"})

    def test_vocabulary_is_the_dictionary(self, pg_url, views):
        vocab = unit(np.random.default_rng(5), 8)
        a = pg(pg_url, vocabulary=vocab)
        try:
            add(a, "small", views["room-0"][:3])  # fewer descriptors than words: fine with a vocabulary
            np.testing.assert_array_equal(a.centers, vocab)
        finally:
            a.close()
        b = pg(pg_url)  # opened without it, the store's stored dictionary is that vocabulary
        try:
            np.testing.assert_array_equal(b.centers, vocab)
        finally:
            b.close()
        with pytest.raises(StoreError, match="another model, vocabulary"):
            pg(pg_url, vocabulary=unit(np.random.default_rng(6), 8)).close()

    def test_unreachable_database_names_it_without_the_password(self, postgres):
        url = f"postgresql://someone:s3cret@127.0.0.1:{postgres.port}/no_such_db"
        with pytest.raises(StoreError) as info:
            pg(url)
        assert "no_such_db" in str(info.value) and "s3cret" not in str(info.value) and "***" in str(info.value)
        assert redact("postgresql://u:p@h/db") == "postgresql://u:***@h/db"


class TestReplicas:
    """Two stores on one database: each keeps its own index in step with the table."""

    def test_writes_and_deletes_reach_the_other_replica(self, pg_url, views):
        a, b = pg(pg_url), pg(pg_url)
        try:
            add(a, "room-0", views["room-0"], {"by": "a"})
            wait_for(lambda: "room-0" in b, what="room-0 on replica b")
            assert b.get("room-0")["metadata"] == {"by": "a"} and b.search(views["room-0"], 1)[0]["id"] == "room-0"
            np.testing.assert_array_equal(b.centers, a.centers)  # b learnt the dictionary from the table
            add(b, "room-1", views["room-1"])
            wait_for(lambda: "room-1" in a, what="room-1 on replica a")
            np.testing.assert_array_equal(a.arrays("room-1")[0], views["room-1"])
            add(a, "room-0", views["room-2"], {"by": "a again"})  # a replacement
            wait_for(lambda: b.get("room-0")["metadata"] == {"by": "a again"}, what="the replacement on b")
            assert b.search(views["room-2"], 1)[0]["id"] == "room-0"
            b.remove("room-0")
            wait_for(lambda: "room-0" not in a, what="the delete on a")
            assert [h["id"] for h in a.search(views["room-2"], 5)] == ["room-1"]
        finally:
            a.close()
            b.close()

    def test_one_dictionary_when_two_replicas_write_first_together(self, pg_url, views):
        a, b = pg(pg_url), pg(pg_url)
        try:
            barrier = threading.Barrier(2)
            errors = []

            def write(store, sid):
                barrier.wait()
                try:
                    add(store, sid, views[sid])
                except Exception as exc:  # noqa: BLE001
                    errors.append(exc)

            threads = [threading.Thread(target=write, args=(a, "room-0")), threading.Thread(target=write, args=(b, "room-1"))]
            [t.start() for t in threads]
            [t.join(60) for t in threads]
            assert not errors
            wait_for(lambda: len(a) == len(b) == 2, what="both submaps on both replicas")
            np.testing.assert_array_equal(a.centers, b.centers)
            import psycopg

            with psycopg.connect(pg_url) as conn:
                stored = np.frombuffer(conn.execute("SELECT dictionary FROM lcd_store").fetchone()[0], "<f4").reshape(8, D)
                rows = dict(conn.execute("SELECT id, vlad FROM lcd_submaps").fetchall())
            np.testing.assert_array_equal(stored, a.centers)
            for sid in ("room-0", "room-1"):  # each stored VLAD is over that one dictionary
                np.testing.assert_allclose(np.frombuffer(rows[sid], "<f4"), vlad(views[sid], stored), atol=1e-6)
        finally:
            a.close()
            b.close()

    def test_one_id_written_on_both_keeps_one_submap(self, pg_url, views):
        a, b = pg(pg_url), pg(pg_url)
        try:
            add(a, "seed", views["room-4"])
            barrier = threading.Barrier(2)

            def write(store, name, desc):
                barrier.wait()
                for i in range(10):
                    add(store, "same", desc, {"by": name, "i": i})

            threads = [threading.Thread(target=write, args=(a, "a", views["room-0"])), threading.Thread(target=write, args=(b, "b", views["room-1"]))]
            [t.start() for t in threads]
            [t.join(120) for t in threads]
            import psycopg

            with psycopg.connect(pg_url) as conn:
                rows = conn.execute("SELECT record, num_descriptors, length(descriptors), length(keypoints), version FROM lcd_submaps WHERE id = 'same'").fetchall()
            assert len(rows) == 1
            record, n, desc_bytes, kp_bytes, version = rows[0]
            assert desc_bytes == 4 * D * n and kp_bytes == 12 * n and record["num_descriptors"] == n and record["metadata"]["i"] == 9
            winner = views["room-0"] if record["metadata"]["by"] == "a" else views["room-1"]
            assert n == len(winner)
            wait_for(lambda: a._versions.get("same") == b._versions.get("same") == version, what="both replicas at the last version")
            for s in (a, b):
                assert s.get("same") == record and s.search(winner, 1)[0]["id"] == "same"
                np.testing.assert_array_equal(s.arrays("same")[0], winner)
        finally:
            a.close()
            b.close()

    def test_a_dropped_listener_catches_up(self, pg_url, views):
        """Writes made while a replica's connections are cut reach it once it reconnects (resync)."""
        import psycopg

        a, b = pg(pg_url), pg(pg_url)
        try:
            add(a, "room-0", views["room-0"])
            wait_for(lambda: "room-0" in b, what="room-0 on b")
            with psycopg.connect(pg_url, autocommit=True) as admin:  # cut b's connections, as a network blip would
                pids = [b._conns[k].info.backend_pid for k in ("listen", "read")]
                for pid in pids:
                    admin.execute("SELECT pg_terminate_backend(%s)", (pid,))
            add(a, "room-1", views["room-1"])
            a.remove("room-0")
            wait_for(lambda: "room-1" in b and "room-0" not in b, timeout=20, what="b caught up after reconnecting")
            assert b.search(views["room-1"], 1)[0]["id"] == "room-1"
        finally:
            a.close()
            b.close()

    def test_resync_finds_changes_without_notifications(self, pg_url, views):
        """A row changed behind the replicas' backs (no NOTIFY) is picked up by the periodic comparison."""
        import psycopg

        a = pg(pg_url)
        b = pg(pg_url, resync_s=0.2)
        try:
            add(a, "room-0", views["room-0"])
            add(a, "room-1", views["room-1"])
            wait_for(lambda: len(b) == 2, what="both on b")
            with psycopg.connect(pg_url) as conn:  # a manual delete, bumping the store version as writers do
                conn.execute("DELETE FROM lcd_submaps WHERE id = 'room-1'")
                conn.execute("UPDATE lcd_store SET version = nextval('lcd_submap_version')")
            wait_for(lambda: "room-1" not in b, timeout=10, what="the silent delete on b")
            assert "room-1" in a  # a compares only every 30 s: it still holds it
        finally:
            a.close()
            b.close()

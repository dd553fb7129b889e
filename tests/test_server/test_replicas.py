"""Two ``lcd serve`` replicas on one real PostgreSQL store (``LCD_SUBMAP_STORE``).

- a submap added through replica A is listed, fetched and found by a search on replica B;
  a delete on B reaches A; a replica started later loads everything from the table;
- the same id written through both at once keeps one complete submap, the same on both;
- replica A SIGKILLed in the middle of a write load leaves no half-written row: every
  row is complete, every acknowledged write is there, and B and a restarted A agree
  with the table.

The time a write takes to reach the other replica is a benchmark figure
(``benchmarks/bench_replicas.py``), not an assertion here.
"""

from __future__ import annotations

import signal
import threading

import httpx
import numpy as np
import pytest

from lcd import arrays
from lcdtest.helpers import crop, wait_for
from lcdtest.servers import ServerProcess

ROUNDS = 5
REPLICA = {"LCD_CHUNK_TUNE_S": "0", "LCD_VLAD_CLUSTERS": "8", "LCD_SUBMAP_VOXEL_SIZE": "0.3", "LCD_SUBMAP_RESYNC_S": "2"}


def enc(x):
    return arrays.encode(np.ascontiguousarray(x))


def start(bundle_dir, url, root, name):
    return ServerProcess(bundle_dir, root / f"data-{name}", root / f"serve-{name}.log", {**REPLICA, "LCD_SUBMAP_STORE": url}).wait_ready(120)


def table(url: str) -> dict[str, tuple]:
    """id -> (record, num_descriptors, descriptor bytes, keypoint bytes, vlad bytes) straight from the database."""
    import psycopg

    with psycopg.connect(url) as conn:
        rows = conn.execute("SELECT id, record, num_descriptors, length(descriptors), length(keypoints), length(vlad) FROM lcd_submaps").fetchall()
    return {r[0]: r[1:] for r in rows}


def listed(srv) -> dict[str, dict]:
    return {s["id"]: s for s in httpx.get(srv.url + "/submaps", timeout=30).json()["submaps"]}


@pytest.fixture
def pair(bundle_dir, pg_url, tmp_path):
    a = start(bundle_dir, pg_url, tmp_path, "a")
    b = start(bundle_dir, pg_url, tmp_path, "b")
    yield a, b
    for srv in (a, b):
        code = srv.stop()
        assert code in (0, -signal.SIGKILL), srv.log()


@pytest.mark.slow
class TestTwoReplicas:
    def test_a_write_on_a_is_found_on_b(self, pair, pg_url, clouds, scene, bundle_dir, tmp_path):
        a, b = pair
        cloud = crop(clouds[1], 0.8)
        r = httpx.post(a.url + "/submaps", json={"id": "kitchen", "cloud": enc(cloud), "metadata": {"floor": 1}}, timeout=120)
        assert r.status_code == 200, r.text
        record = r.json()
        wait_for(lambda: "kitchen" in listed(b), timeout=10, what="kitchen on replica b")
        assert httpx.get(b.url + "/submaps/kitchen", timeout=30).json() == record
        hits = httpx.post(b.url + "/submaps/search", json={"image": enc(scene.colors[1]), "k": 3}, timeout=120).json()
        assert [h["id"] for h in hits] == ["kitchen"] and hits[0]["metadata"] == {"floor": 1}
        rows = table(pg_url)
        assert set(rows) == {"kitchen"} and rows["kitchen"][0] == record  # the database is the source of truth
        # B describes an image against A's submap: the descriptors come from the table
        loc = httpx.post(b.url + "/localize", json={"image": enc(scene.colors[1]), "intrinsics": {"fx": 100.0, "fy": 100.0, "cx": 80.0, "cy": 60.0},
                                                    "submap_id": "kitchen"}, timeout=120)  # fmt: skip
        assert loc.status_code == 200 and "success" in loc.json(), loc.text
        # a delete on B reaches A; a third replica started now loads from the table
        r = httpx.post(b.url + "/submaps", json={"id": "hall", "cloud": enc(crop(clouds[3], 0.8))}, timeout=120)
        assert r.status_code == 200, r.text
        assert httpx.delete(b.url + "/submaps/kitchen", timeout=30).status_code == 200
        wait_for(lambda: set(listed(a)) == {"hall"}, timeout=10, what="the delete and the write on replica a")
        c = start(bundle_dir, pg_url, tmp_path, "c")
        try:
            assert set(listed(c)) == {"hall"} and not list((tmp_path / "data-c").glob("submaps/*.npz"))
            assert httpx.get(c.url + "/metrics", timeout=30).text.count("lcd_submaps 1.0") == 1
        finally:
            assert c.stop() == 0

    def test_one_id_written_through_both_keeps_one_submap(self, pair, pg_url, clouds):
        a, b = pair
        first, second = crop(clouds[1], 0.8), crop(clouds[3], 0.8)
        barrier = threading.Barrier(2)
        codes = []

        def write(srv, cloud, name):
            with httpx.Client(base_url=srv.url, timeout=120) as c:
                barrier.wait()
                for i in range(4):
                    codes.append(c.post("/submaps", json={"id": "same", "cloud": enc(cloud), "metadata": {"by": name, "i": i}}).status_code)

        threads = [threading.Thread(target=write, args=(a, first, "a")), threading.Thread(target=write, args=(b, second, "b"))]
        [t.start() for t in threads]
        [t.join(300) for t in threads]
        assert codes == [200] * 8
        rows = table(pg_url)
        assert set(rows) == {"same"}
        record, n, desc_bytes, kp_bytes, vlad_bytes = rows["same"]
        assert record["num_descriptors"] == n and kp_bytes == 12 * n and desc_bytes % n == 0 and vlad_bytes == 8 * (desc_bytes // n)
        wait_for(lambda: listed(a).get("same") == listed(b).get("same") == record, timeout=10, what="both replicas on the last write")


WRITE_IN_PROGRESS = """
SELECT backend_xid::text FROM pg_stat_activity
WHERE datname = current_database() AND backend_xid IS NOT NULL AND state IN ('active', 'idle in transaction')
  AND (query LIKE 'SELECT dictionary FROM lcd_store FOR UPDATE%' OR query LIKE 'SELECT nextval%' OR query LIKE 'INSERT INTO lcd_submaps%')
"""


def kill_mid_transaction(srv, url: str, timeout: float = 60.0) -> str | None:
    """SIGKILL ``srv`` the moment one of its write transactions is seen open; returns that transaction's id."""
    import time

    import psycopg

    with psycopg.connect(url, autocommit=True) as conn:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            row = conn.execute(WRITE_IN_PROGRESS).fetchone()
            if row is not None:
                srv.proc.send_signal(signal.SIGKILL)
                return row[0]
        srv.proc.send_signal(signal.SIGKILL)
    return None


def transaction_status(url: str, xid: str) -> str:
    import psycopg

    with psycopg.connect(url) as conn:  # a fresh cluster is in xid epoch 0: the 64-bit id is the 32-bit one
        return conn.execute("SELECT txid_status(%s::bigint)", (int(xid),)).fetchone()[0]


@pytest.mark.slow
def test_sigkill_mid_write_leaves_no_half_written_submap(bundle_dir, pg_url, clouds, tmp_path):
    """A is killed while one of its write transactions is open (seen in pg_stat_activity), up to
    ROUNDS times until one such transaction is confirmed aborted; after every kill, every row
    is whole, every acknowledged write is stored, and B and a restarted A agree with the table."""
    rng = np.random.default_rng(20261215)
    base = crop(clouds[1], 0.8)
    b = start(bundle_dir, pg_url, tmp_path, "b")
    acked: set[str] = set()
    outcomes = []
    try:
        for round_ in range(ROUNDS):
            a = start(bundle_dir, pg_url, tmp_path, f"a{round_}")
            stop = threading.Event()

            def writer(seed: int, a=a, stop=stop) -> None:
                r = np.random.default_rng(seed)
                with httpx.Client(base_url=a.url, timeout=60) as c:
                    i = 0
                    while not stop.is_set():
                        i += 1
                        sid = f"w{seed % 1000}-{i:03d}"
                        cloud = base.copy()
                        cloud[:, :3] += r.normal(scale=0.02, size=3).astype(np.float32)
                        try:
                            resp = c.post("/submaps", json={"id": sid, "cloud": enc(cloud)})
                        except httpx.HTTPError:
                            return  # killed mid-request: unacknowledged
                        if resp.status_code == 200:
                            acked.add(sid)

            threads = [threading.Thread(target=writer, args=(int(rng.integers(2**31)),)) for _ in range(3)]
            [t.start() for t in threads]
            target = len(acked) + int(rng.integers(1, 4))  # a seeded moment: after 1-3 more acknowledged writes
            wait_for(lambda: len(acked) >= target, timeout=240, what=f"{target} acknowledged writes")
            xid = kill_mid_transaction(a, pg_url)
            a.proc.wait(30)
            stop.set()
            [t.join(60) for t in threads]
            a.stop()
            outcomes.append(transaction_status(pg_url, xid) if xid is not None else "not seen")
            rows = table(pg_url)
            assert acked <= set(rows), acked - set(rows)  # every acknowledged write is stored
            for sid, (record, n, desc_bytes, kp_bytes, vlad_bytes) in rows.items():  # and every stored row is whole
                assert record["id"] == sid and record["num_descriptors"] == n > 0 and kp_bytes == 12 * n and desc_bytes % n == 0, sid
                assert vlad_bytes == 8 * (desc_bytes // n), sid
            wait_for(lambda: set(listed(b)) == set(rows), timeout=15, what="replica b in step with the table")
            if "aborted" in outcomes:
                break
        a2 = start(bundle_dir, pg_url, tmp_path, "restarted")
        try:
            assert set(listed(a2)) == set(table(pg_url))
            assert httpx.get(a2.url + "/submaps", timeout=30).json()["index"]["size"] == len(table(pg_url))
        finally:
            assert a2.stop() == 0
        print(f"\nkills of replica a with a write transaction open: {outcomes}; {len(acked)} acknowledged writes, {len(table(pg_url))} rows, all whole")
        assert "aborted" in outcomes, outcomes  # at least one kill landed inside a write, which left nothing behind
    finally:
        assert b.stop() == 0, b.log()

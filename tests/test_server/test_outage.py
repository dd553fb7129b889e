"""A PostgreSQL outage under load: two ``lcd serve`` replicas on one store, the database stopped and started again.

While the database is down, writes on replica A are 503 / ``UNAVAILABLE`` naming the
database (never a 500 or a hang), searches on replica B keep answering from its index,
and nothing acknowledged before is lost. When it returns, writes succeed again without
a restart, and B catches up with the table (its listener reconnects). The figures the
security guide quotes (writes refused, time to the first write after the return) are
printed, not asserted on.
"""

from __future__ import annotations

import signal
import threading
import time

import httpx
import numpy as np
import pytest

from lcd import arrays
from lcdtest.helpers import crop, wait_for
from lcdtest.servers import ServerProcess

REPLICA = {"LCD_CHUNK_TUNE_S": "0", "LCD_VLAD_CLUSTERS": "8", "LCD_SUBMAP_VOXEL_SIZE": "0.3", "LCD_SUBMAP_RESYNC_S": "2"}
OUTAGE_S = 4.0


def enc(x):
    return arrays.encode(np.ascontiguousarray(x))


def table_ids(url: str) -> set[str]:
    import psycopg

    with psycopg.connect(url) as conn:
        return {r[0] for r in conn.execute("SELECT id FROM lcd_submaps").fetchall()}


def listed(srv) -> set[str]:
    return {s["id"] for s in httpx.get(srv.url + "/submaps", timeout=30).json()["submaps"]}


@pytest.fixture
def outage_db():
    """A PostgreSQL cluster of this test's own, so stopping it leaves the session's server alone."""
    from lcdtest.postgres import PostgresServer, unavailable

    why = unavailable()
    if why is not None:
        pytest.skip(f"the outage test needs a PostgreSQL server: {why}")
    server = PostgresServer().start()
    yield server, server.create_database("outage")
    server.stop()


@pytest.mark.slow
def test_writes_are_503_during_an_outage_and_resume_after(bundle_dir, outage_db, clouds, scene, tmp_path):
    db, url = outage_db
    a = ServerProcess(bundle_dir, tmp_path / "a", tmp_path / "a.log", {**REPLICA, "LCD_SUBMAP_STORE": url}).wait_ready(120)
    b = ServerProcess(bundle_dir, tmp_path / "b", tmp_path / "b.log", {**REPLICA, "LCD_SUBMAP_STORE": url}).wait_ready(120)
    base = crop(clouds[1], 0.8)
    image = enc(scene.colors[1])
    writes: list[tuple[float, str, int, dict | None]] = []  # (time, id, status, error body)
    searches: list[tuple[float, int]] = []
    stop = threading.Event()

    def writer() -> None:
        rng = np.random.default_rng(20261222)
        with httpx.Client(base_url=a.url, timeout=60) as c:
            i = 0
            while not stop.is_set():
                i += 1
                cloud = base.copy()
                cloud[:, :3] += rng.normal(scale=0.02, size=3).astype(np.float32)
                sid = f"w{i:03d}"
                r = c.post("/submaps", json={"id": sid, "cloud": enc(cloud)})
                writes.append((time.monotonic(), sid, r.status_code, r.json().get("error") if r.status_code != 200 else None))
                if r.status_code != 200:
                    time.sleep(0.1)

    def searcher() -> None:
        with httpx.Client(base_url=b.url, timeout=60) as c:
            while not stop.is_set():
                searches.append((time.monotonic(), c.post("/submaps/search", json={"image": image, "k": 3}).status_code))
                time.sleep(0.05)

    try:
        w = threading.Thread(target=writer)
        w.start()
        wait_for(lambda: sum(s == 200 for _, _, s, _ in writes) >= 3, timeout=240, what="3 acknowledged writes before the outage")
        s = threading.Thread(target=searcher)
        s.start()
        acked_before = {sid for _, sid, code, _ in writes if code == 200}
        down = time.monotonic()
        db.halt()
        time.sleep(OUTAGE_S)
        wait_for(lambda: any(t > down and code == 503 for t, _, code, _ in writes), timeout=120, what="a write refused during the outage")
        back = time.monotonic()
        db.resume()
        wait_for(lambda: any(t > back and code == 200 for t, _, code, _ in writes), timeout=120, what="a write acknowledged after the return")
        stop.set()
        w.join(120)
        s.join(120)

        codes = {code for _, _, code, _ in writes}
        assert codes <= {200, 503}, writes  # refused with 503, never a 500 or another error
        refused = [(sid, err) for t, sid, code, err in writes if code == 503]
        for _, err in refused:
            assert err["code"] == "UNAVAILABLE" and "submap database" in err["message"], err
        during = [code for t, code in searches if down + 0.5 < t < back]
        assert during and set(during) == {200}, searches  # B answers searches from its index while the database is down
        acked = {sid for _, sid, code, _ in writes if code == 200}
        stored = table_ids(url)
        assert acked_before <= stored and acked <= stored, acked - stored  # nothing acknowledged is lost
        assert not {sid for sid, _ in refused} & stored - acked  # a refused write left nothing behind unless a retry of it was acknowledged
        wait_for(lambda: listed(b) == stored and listed(a) == stored, timeout=30, what="both replicas in step with the table")
        first_after = min(t for t, _, code, _ in writes if t > back and code == 200) - back
        print(f"\nPostgreSQL outage of {back - down:.1f} s under a write load: {len(acked)} writes acknowledged, 0 lost; "
              f"{len(refused)} refused with 503 UNAVAILABLE, no other status; {len(during)} searches on the other replica "
              f"during the outage, all 200; the first write {first_after:.2f} s after the database was back")  # fmt: skip
    finally:
        stop.set()
        for srv in (a, b):
            code = srv.stop()
            assert code in (0, -signal.SIGKILL), srv.log()[-3000:]

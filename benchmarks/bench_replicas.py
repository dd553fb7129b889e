"""Two ``lcd serve`` replicas on one PostgreSQL submap store: how soon a write on A is seen on B.

    python benchmarks/bench_replicas.py                 # starts a throw-away PostgreSQL (initdb/pg_ctl)
    python benchmarks/bench_replicas.py --store postgresql://user:pw@host/db --writes 50

For each of ``--writes`` submaps added through replica A (REST), it measures from A's
acknowledgement:

- search after write: one ``POST /submaps/search`` sent to B at once: its latency and
  whether its answer already holds the new submap;
- visibility: then until ``GET /submaps/{id}`` on replica B answers 200 (polled every
  2 ms; at least the search's time, since it is measured after it).

It prints figures (p50, p90, max); it is not a test. Needs the server extra and, without
``--store``, PostgreSQL's server binaries (see tests/lcdtest/postgres.py).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the test harness: ServerProcess, PostgresServer

from lcdtest.postgres import bench_database  # noqa: E402
from lcdtest.servers import DEFAULT_BUNDLE, ServerProcess  # noqa: E402

from lcd import arrays  # noqa: E402


def percentiles(xs: list[float]) -> str:
    a = np.asarray(xs) * 1e3
    return f"p50 {np.percentile(a, 50):7.1f} ms   p90 {np.percentile(a, 90):7.1f} ms   max {a.max():7.1f} ms"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=None, help="bundle folder (default: the untrained placeholder, fast to describe)")
    ap.add_argument("--store", default=None, help="postgresql:// URL of an empty database (default: start a throw-away server)")
    ap.add_argument("--writes", type=int, default=30)
    args = ap.parse_args(argv)

    from lcd.patches import cloud_from_frame
    from lcd.synthetic import make_scene

    model = args.model or DEFAULT_BUNDLE
    scene = make_scene(seed=0, width=160, height=120, num_frames=4)
    cloud = cloud_from_frame(scene.frame(1), stride=1)
    image = arrays.encode(np.ascontiguousarray(scene.colors[1]))
    url, pg = bench_database(args.store, "bench")
    tmp = Path(tempfile.mkdtemp(prefix="lcd-bench-replicas-"))
    env = {"LCD_CHUNK_TUNE_S": "0", "LCD_VLAD_CLUSTERS": "8", "LCD_SUBMAP_VOXEL_SIZE": "0.3", "LCD_SUBMAP_STORE": url}
    a = ServerProcess(model, tmp / "a", tmp / "a.log", env).wait_ready(120)
    b = ServerProcess(model, tmp / "b", tmp / "b.log", env).wait_ready(120)
    visible, searched, found = [], [], 0
    try:
        with httpx.Client(base_url=a.url, timeout=120) as ca, httpx.Client(base_url=b.url, timeout=120) as cb:
            for i in range(args.writes):
                sid = f"bench-{i:04d}"
                moved = cloud.copy()
                moved[:, :3] += np.float32(0.01 * i)
                r = ca.post("/submaps", json={"id": sid, "cloud": arrays.encode(moved)})
                r.raise_for_status()
                t_ack = time.perf_counter()
                hits = cb.post("/submaps/search", json={"image": image, "k": args.writes}).json()
                searched.append(time.perf_counter() - t_ack)
                found += any(h["id"] == sid for h in hits)
                while cb.get(f"/submaps/{sid}").status_code != 200:
                    time.sleep(0.002)
                    if time.perf_counter() - t_ack > 30:
                        raise SystemExit(f"{sid} not on replica b after 30 s")
                visible.append(time.perf_counter() - t_ack)
        print(f"model {Path(model).name}; two replicas on PostgreSQL ({'throw-away server' if pg else 'given store'}); {args.writes} writes on A")
        print(f"search on B sent at A's ack:                  {percentiles(searched)}; held the new submap {found}/{args.writes}")
        print(f"GET /submaps/id on B answers 200 (after it):  {percentiles(visible)}")
    finally:
        a.stop()
        b.stop()
        if pg is not None:
            pg.stop()


if __name__ == "__main__":
    main()

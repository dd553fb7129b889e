"""Many sites on one PostgreSQL store, a replica's memory bounded: search in a loaded site, first search in an evicted one.

    python benchmarks/bench_sites.py                        # 200 sites x 500 submaps, a budget of 20 sites
    python benchmarks/bench_sites.py --sites 50 --per-site 200 --hold 10 --store postgresql://...

1. Fills the store's tables with synthetic submaps: per site ``--per-site`` VLAD-like vectors of the served model's
   real size (C x D = 64 x 256 = 16,384 float32, every 256-block L2-normalised, then the whole; around a per-site
   mean, so a site's submaps resemble each other), one descriptor each, no keyframes. The schema is the store's own
   (a ``PostgresStore`` opens it first); rows go in with ``COPY``, into an UNLOGGED table (loading speed only: reads
   are the same).
2. In process, the replica's own classes (:func:`lcd.server.submaps.open_sites`, ``LCD_INDEX_MEMORY_MB`` from
   ``--hold`` sites): searches (300 query descriptors, an image grid's worth) in sites already loaded, and first searches
   in sites not in memory (the load from PostgreSQL included), in a seeded random order over every site.
3. Served: a real ``lcd serve`` replica on the same store with the same budget and the release model; its peak RSS
   (``VmHWM``) after start-up and three searches in the empty site ``default`` (the model at work) and after a first
   search in every site
   (``POST /sites/{site}/submaps/search``, whose time also holds describing the image: shown beside it, for one site).

Prints measured figures; it is not a test. Needs PostgreSQL's server binaries (tests/lcdtest/postgres.py) unless
``--store`` names an empty database, and about 70 KB of disk per submap.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the test harness: ServerProcess, PostgresServer

from lcdtest.postgres import bench_database  # noqa: E402
from lcdtest.servers import ServerProcess  # noqa: E402

from lcd import arrays  # noqa: E402

QUERY_DESCRIPTORS = 300


def pct(xs, q) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


def line(name: str, xs: list[float]) -> str:
    return f"{name:<44} p50 {pct(xs, 50):8.1f} ms   p90 {pct(xs, 90):8.1f} ms   max {max(xs) * 1e3:8.1f} ms   (n={len(xs)})"


def vlad_like(rng: np.random.Generator, n: int, clusters: int, dim: int) -> np.ndarray:
    """(n, clusters * dim) float32 unit vectors, intra-normalised per block like a VLAD, around a shared mean."""
    mean = rng.standard_normal((1, clusters, dim), dtype=np.float32)
    x = mean + 0.7 * rng.standard_normal((n, clusters, dim), dtype=np.float32)
    x /= np.linalg.norm(x, axis=2, keepdims=True)
    x = x.reshape(n, clusters * dim)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x


def fill(url: str, sites: int, per_site: int, clusters: int, dim: int, seed: int) -> tuple[float, int]:
    """COPY the synthetic submaps in; returns (seconds, table bytes)."""
    import psycopg
    from psycopg.types.json import Jsonb

    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    version = 0
    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute("ALTER TABLE lcd_submaps SET UNLOGGED")
        for s in range(sites):
            site = f"site-{s:04d}"
            vectors = vlad_like(rng, per_site, clusters, dim)
            descriptor = np.zeros((1, dim), "<f4").tobytes()
            keypoint = np.zeros((1, 3), "<f4").tobytes()
            with conn.cursor() as cur, cur.copy("COPY lcd_submaps (site, id, record, vlad, descriptors, keypoints, num_descriptors, version) FROM STDIN") as copy:
                for i in range(per_site):
                    version += 1
                    sid = f"submap-{i:05d}"
                    record = {"id": sid, "site": site, "metadata": {"i": i}, "num_points": 1, "num_descriptors": 1, "created": "2026-12-24T00:00:00Z"}
                    copy.write_row((site, sid, Jsonb(record), vectors[i].astype("<f4").tobytes(), descriptor, keypoint, 1, version))
            conn.execute("INSERT INTO lcd_sites VALUES (%s, %s) ON CONFLICT (site) DO UPDATE SET submaps = EXCLUDED.submaps", (site, per_site))
            if (s + 1) % 20 == 0:
                print(f"  filled {s + 1}/{sites} sites ({time.perf_counter() - t0:.0f} s)", flush=True)
        conn.execute("SELECT setval('lcd_submap_version', %s)", (version,))
        conn.execute("UPDATE lcd_store SET version = %s", (version,))
        conn.execute("ANALYZE lcd_submaps")
        size = conn.execute("SELECT pg_total_relation_size('lcd_submaps')").fetchone()[0]
    return time.perf_counter() - t0, int(size)


def vm(pid: int, field: str) -> int:
    for row in Path(f"/proc/{pid}/status").read_text().splitlines():
        if row.startswith(field + ":"):
            return int(row.split()[1]) * 1024
    raise KeyError(field)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "lcd-d256", help="the served bundle (its vocabulary sets C x D)")
    ap.add_argument("--store", default=None, help="postgresql:// URL of an empty database (default: start a throw-away server)")
    ap.add_argument("--sites", type=int, default=200)
    ap.add_argument("--per-site", type=int, default=500)
    ap.add_argument("--hold", type=int, default=20, help="sites the memory budget holds")
    ap.add_argument("--searches", type=int, default=400, help="searches in loaded sites")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-served", action="store_true", help="skip the real replica (step 3)")
    args = ap.parse_args(argv)

    from lcd.bundle import load_bundle
    from lcd.server.settings import Settings
    from lcd.server.submaps import open_sites
    from lcd.server.submaps.postgres import PostgresStore
    from lcd.server.submaps.index import BUILD_CHUNK
    from lcd.server.submaps.sites import LOAD_BATCHES
    from lcd.server.submaps.store import RECORD_BYTES

    bundle = load_bundle(args.model)
    vocabulary = bundle.vocabulary
    clusters, dim = vocabulary.shape
    model_id = {"model": bundle.name, "point_encoder_sha256": bundle.graphs["point_encoder"].sha256}
    per_submap = 4 * clusters * dim + 16 + RECORD_BYTES
    # `hold` sites once a load is done, and while one runs `hold - 1` beside what it holds: the site twice and a batch of
    # rows (lcd.server.submaps.sites)
    budget_mb = int(np.ceil(((args.hold + 1) * args.per_site + LOAD_BATCHES * BUILD_CHUNK) * per_submap / 2**20))
    url, pg = bench_database(args.store, "bench_sites")
    try:
        PostgresStore(url, dim, model_id, clusters, vocabulary=vocabulary).close()  # the store's own schema and meta
        n = args.sites * args.per_site
        print(f"{args.sites} sites x {args.per_site} submaps = {n} submaps of {clusters * dim}-D VLADs; budget {budget_mb} MiB (LCD_INDEX_MEMORY_MB) = {args.hold} sites")
        seconds, table_bytes = fill(url, args.sites, args.per_site, clusters, dim, args.seed)
        print(f"filled in {seconds:.0f} s; table {table_bytes / 2**30:.2f} GiB ({table_bytes / n / 1024:.1f} KiB a submap)")

        # -- 2. in process ------------------------------------------------------------------
        settings = Settings(submap_store=url, index_memory_mb=budget_mb)
        import faiss

        faiss.omp_set_num_threads(settings.faiss_threads)  # as the service does (one thread a search)
        t0 = time.perf_counter()
        sites = open_sites(settings, dim, model_id, vocabulary)
        start_s = time.perf_counter() - t0
        rng = np.random.default_rng(args.seed + 1)
        query = rng.standard_normal((QUERY_DESCRIPTORS, dim), dtype=np.float32)
        query /= np.linalg.norm(query, axis=1, keepdims=True)
        names = [f"site-{s:04d}" for s in range(args.sites)]
        first: list[float] = []
        for site in names[: args.hold]:  # the first `hold` sites: loaded once each
            t = time.perf_counter()
            hits = sites.get(site).search(query, 5)
            first.append(time.perf_counter() - t)
            assert len(hits) == 5 and all(h["metadata"]["i"] < args.per_site for h in hits)
        loaded = [s for s in names[: args.hold] if sites.loaded(s) is not None]
        warm: list[float] = []
        for _ in range(args.searches):
            site = loaded[int(rng.integers(len(loaded)))]
            t = time.perf_counter()
            sites.get(site).search(query, 5)
            warm.append(time.perf_counter() - t)
        cold: list[float] = []
        for site in rng.permutation(names[args.hold :]):  # every other site, each first used now: loads evict the oldest
            t = time.perf_counter()
            sites.get(str(site)).search(query, 5)
            cold.append(time.perf_counter() - t)
        print(f"\nin process (open_sites start-up {start_s * 1e3:.0f} ms; {len(sites.in_memory)} sites in memory, {sites.memory_bytes / 2**20:.0f} MiB, "
              f"{sites.evictions} evictions, {sites.loads} loads)")  # fmt: skip
        print(line("search, site loaded", warm))
        print(line("first search, site loaded by it (first 20)", first))
        print(line("first search, site evicted or never loaded", cold))
        sites.close()

        # -- 3. a real replica ----------------------------------------------------------------
        if not args.no_served:
            tmp = Path(tempfile.mkdtemp(prefix="lcd-bench-sites-"))
            env = {"LCD_CHUNK_TUNE_S": "0", "LCD_SUBMAP_STORE": url, "LCD_INDEX_MEMORY_MB": str(budget_mb), "LCD_REGISTRATION_WARM": "false"}
            srv = ServerProcess(args.model, tmp / "data", tmp / "serve.log", env).wait_ready(300)
            try:
                image = arrays.encode(np.ascontiguousarray((np.random.default_rng(3).random((96, 128, 3)) * 255).astype(np.uint8)))
                served_cold, served_warm = [], []
                with httpx.Client(base_url=srv.url, timeout=120) as c:
                    for _ in range(3):  # the model at work: searches in the empty site default describe the image too
                        c.post("/submaps/search", json={"image": image, "k": 5}).raise_for_status()
                    base_peak = vm(srv.proc.pid, "VmHWM")
                    for site in rng.permutation(names):
                        t = time.perf_counter()
                        r = c.post(f"/sites/{site}/submaps/search", json={"image": image, "k": 5})
                        served_cold.append(time.perf_counter() - t)
                        r.raise_for_status()
                    held = [s["site"] for s in c.get("/sites").json()["sites"] if s["loaded"]]
                    for i in range(60):
                        t = time.perf_counter()
                        c.post(f"/sites/{held[i % len(held)]}/submaps/search", json={"image": image, "k": 5}).raise_for_status()
                        served_warm.append(time.perf_counter() - t)
                    metrics = c.get("/metrics").text
                peak, rss = vm(srv.proc.pid, "VmHWM"), vm(srv.proc.pid, "VmRSS")
                index_mb = next((float(m.split()[-1]) for m in metrics.splitlines() if m.startswith("lcd_index_memory_bytes ")), float("nan")) / 2**20
                print(f"\nserved (lcd serve, {args.model.name}; the search describes a 128x96 image: its grid is most of a loaded site's time)")
                print(line("POST /sites/{site}/submaps/search, loaded", served_warm))
                print(line("POST /sites/{site}/submaps/search, first use", served_cold))
                print(f"RSS after start-up and 3 searches in the empty default site (the model at work) {base_peak / 2**20:.0f} MiB; peak "
                      f"{peak / 2**20:.0f} MiB, now {rss / 2**20:.0f} MiB; peak - that {(peak - base_peak) / 2**20:.0f} MiB against the budget of {budget_mb} MiB; indexes held {index_mb:.0f} MiB "
                      f"({len(held)} sites)")  # fmt: skip
            finally:
                srv.stop()
    finally:
        if pg is not None:
            pg.stop()
    print(json.dumps({"sites": args.sites, "per_site": args.per_site, "budget_mb": budget_mb}))


if __name__ == "__main__":
    main()

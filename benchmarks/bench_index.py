"""Benchmark of the submap store's index choice on synthetic VLAD-like vectors; prints figures (not a test).

For each database size N: the index :class:`lcd.server.submaps.SubmapStore` would
build (``choose_kind``), then BOTH candidates built with the store's own
``build_index`` (exact ``flat``, and PCA + IVF ``ivf`` as used from the threshold
on): build time (wall and CPU seconds), single-query latency (p50 / p99 wall ms
over the queries, one query per call as the service searches, and mean CPU ms: the
cost on an idle core, robust to other work on the machine), and the IVF's recall against exact search:
recall@1 = the exact nearest neighbour is the IVF's first hit; recall@10 = the
share of the exact top 10 found in the IVF's top 10; at several nprobe.

Vectors: ``places`` = N / ``views`` clustered "places", each observed ``views``
times: latent (L = 1024) = place centre + per-view noise, with a power-law
spectrum (scale i^-0.5, so no small subspace holds everything), mapped to ``dim``
by a fixed random basis plus isotropic noise, then normalised as VLADs are (signed
square root, L2 per word block of dim / 64, global L2). Queries are fresh views
of random places, so their exact neighbours are the stored views of that place.

    python benchmarks/bench_index.py [--dim 4096] [--n 20000 50000] [--queries 200] [--threads 1]

Memory: N x dim float32 (120k x 16384 = 7.9 GB; the default dim 4096 keeps 120k at 2 GB).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import faiss
import numpy as np

from lcd.server.submaps import BUILD_CHUNK, build_index, choose_kind, index_confs

LATENT = 1024
WORDS = 64


class VladLike:
    """Seeded generator of clustered, VLAD-normalised unit vectors (see the module docstring)."""

    def __init__(self, dim: int, places: int, seed: int = 0, spread: float = 0.6, iso: float = 0.3):
        if dim % WORDS:
            raise ValueError(f"--dim must be a multiple of {WORDS} (word blocks), got {dim}")
        rng = np.random.default_rng(seed)
        self.dim, self.spread, self.iso = dim, spread, iso
        self.scales = (np.arange(1, LATENT + 1) ** -0.5).astype(np.float32)
        self.centres = (rng.standard_normal((places, LATENT)) * self.scales).astype(np.float32)
        self.basis = (rng.standard_normal((LATENT, dim)) / np.sqrt(LATENT)).astype(np.float32)

    def views(self, place_ids: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(n,) place ids -> (n, dim) float32 unit vectors."""
        z = self.centres[place_ids] + self.spread * rng.standard_normal((len(place_ids), LATENT)).astype(np.float32) * self.scales
        x = z @ self.basis + self.iso * np.float32(np.sqrt(1.0 / self.dim)) * rng.standard_normal((len(place_ids), self.dim)).astype(np.float32)
        x = np.sign(x) * np.sqrt(np.abs(x))
        blocks = x.reshape(len(x), WORDS, -1)
        blocks /= np.maximum(np.linalg.norm(blocks, axis=2, keepdims=True), 1e-12)
        x = blocks.reshape(len(x), -1)
        return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def make_database(n: int, dim: int, views: int, queries: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    gen = VladLike(dim, max(1, n // views), seed)
    rng = np.random.default_rng(seed + 1)
    xb = np.empty((n, dim), np.float32)
    ids = np.arange(n) % max(1, n // views)
    for s in range(0, n, 8192):
        xb[s : s + 8192] = gen.views(ids[s : s + 8192], rng)
    xq = gen.views(rng.integers(0, max(1, n // views), queries), rng)
    return xb, xq


def latency_ms(index, xq: np.ndarray, k: int = 10) -> tuple[float, float, float, np.ndarray]:
    """p50, p99 wall ms and mean CPU ms (this process) of one-query searches, and the (Q, k) labels found.

    The CPU time is what a query costs on an idle core; on a machine shared with other
    work the wall figures include waiting for a core."""
    times, labels = [], []
    c = time.process_time()
    for q in xq:
        t = time.perf_counter()
        _, lab = index.search(q[None], k)
        times.append(time.perf_counter() - t)
        labels.append(lab[0])
    cpu = (time.process_time() - c) / len(xq)
    return float(np.percentile(times, 50) * 1e3), float(np.percentile(times, 99) * 1e3), cpu * 1e3, np.stack(labels)


def recalls(found: np.ndarray, exact: np.ndarray) -> tuple[float, float]:
    """recall@1 (exact NN ranked first) and recall@10 (share of the exact top 10 in the found top 10)."""
    r1 = float(np.mean(found[:, 0] == exact[:, 0]))
    r10 = float(np.mean([len(set(f[:10]) & set(e[:10])) / 10.0 for f, e in zip(found, exact)]))
    return r1, r10


def chunks_of(xb: np.ndarray, rng: np.random.Generator):
    """(labels, vectors) in a random order, as the store streams them to build_index."""
    order = rng.permutation(len(xb))
    for s in range(0, len(xb), BUILD_CHUNK):
        pick = np.sort(order[s : s + BUILD_CHUNK])
        yield pick.astype(np.int64), xb[pick]


def bench_size(n: int, args: argparse.Namespace) -> None:
    conf = {**index_confs["default"], "ivf_threshold": args.threshold}
    t = time.perf_counter()
    xb, xq = make_database(n, args.dim, args.views, args.queries, args.seed)
    t_gen = time.perf_counter() - t
    _, exact = faiss.knn(xq, xb, 10, metric=faiss.METRIC_INNER_PRODUCT)
    chosen = choose_kind(n, None, args.threshold)
    print(f"\nN = {n} ({args.dim}-D, {n * args.dim * 4 / 2**30:.2f} GiB of vectors, generated in {t_gen:.1f} s): the store would use '{chosen}'")
    rows = []
    for kind in ("flat", "ivf"):
        t, c = time.perf_counter(), time.process_time()
        index = build_index(kind, args.dim, chunks_of(xb, np.random.default_rng(args.seed)), conf, args.seed)
        t_build, c_build = time.perf_counter() - t, time.process_time() - c
        probes = [index.nprobe] + [p for p in args.nprobe if p != index.nprobe] if kind == "ivf" else [None]
        for p in probes:
            if p is not None:
                index.nprobe = p
            p50, p99, cpu, found = latency_ms(index, xq)
            r1, r10 = recalls(found, exact)
            extra = f"PCA {index.reduced_dim}-D, nlist {index.nlist}, nprobe {index.nprobe}" if kind == "ivf" else "exact"
            rows.append((kind, extra, t_build, c_build, p50, p99, cpu, r1, r10))
        del index
    print(f"{'index':6s} {'settings':34s} {'build s':>8s} {'build cpu s':>11s} {'p50 ms':>8s} {'p99 ms':>8s} {'cpu ms':>8s} {'recall@1':>9s} {'recall@10':>10s}")
    for kind, extra, tb, cb, p50, p99, cpu, r1, r10 in rows:
        print(f"{kind:6s} {extra:34s} {tb:8.1f} {cb:11.1f} {p50:8.2f} {p99:8.2f} {cpu:8.2f} {r1:9.3f} {r10:10.3f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dim", type=int, default=4096, help="vector size (the release model's VLADs are 64 x 256 = 16384)")
    p.add_argument("--n", type=int, nargs="+", default=[20000, 50000], help="database sizes")
    p.add_argument("--queries", type=int, default=200)
    p.add_argument("--views", type=int, default=10, help="stored vectors per synthetic place")
    p.add_argument("--threshold", type=int, default=index_confs["default"]["ivf_threshold"], help="the store's ivf_threshold (only decides the printed choice)")
    p.add_argument("--nprobe", type=int, nargs="*", default=[32, 64, 256], help="extra nprobe values to measure (the default is always measured)")
    p.add_argument("--threads", type=int, default=1, help="FAISS threads (the service's default faiss_threads is 1)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    faiss.omp_set_num_threads(args.threads)
    print(f"bench_index: faiss {faiss.__version__}, {args.threads} FAISS thread(s), {os.cpu_count()} CPUs ({platform.processor() or platform.machine()}), "
          f"{args.queries} queries, {args.views} views per place, store defaults {index_confs['default']}")
    for n in args.n:
        bench_size(n, args)


if __name__ == "__main__":
    main()

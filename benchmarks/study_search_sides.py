"""Place recognition against image-less submaps: which patch sides should a search image be described at?

    python benchmarks/study_search_sides.py --model models/lcd-d256 \
        --scan ../shared/data/sun3d-studyroom/fragment-1 ../shared/data/sun3d-studyroom/fragment-2 ../shared/data/apc-desk

The protocol of ``lcd eval place-recognition`` (its submaps, queries and ground truth; by default 10-frame submaps
every 5 frames and every other frame a query, as docs/guides/place-recognition.md uses), with the query photos
described once per (side, grid step) and then scored: each side alone, several sides in one VLAD (what the service
does with ``LCD_SEARCH_PATCH_PX``), and the best score over the sides. Prints recall@1, the right-scan share and both
per scan for every row (clean photos; the bundle's vocabulary).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from lcd.describe import grid_scales
from lcd.evaluation.common import format_table, load_encoders
from lcd.evaluation.place import describe_scans, image_descriptors
from lcd.scans import open_scan
from lcd.vlad import vlad

SIDES = [(64, 32), (96, 32), (128, 32), (192, 32), (192, 48), (256, 64)]
SETS = [[64], [96, 192], [96, 192, 256], [96, 128, 192], [128, 192], [64, 128, 256]]  # each side on grid_scales' grid


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True, type=Path)
    p.add_argument("--scan", required=True, type=Path, nargs="+")
    p.add_argument("--frames", default=None, nargs="+", help="one range for every scan, or one per scan")
    p.add_argument("--submap-frames", type=int, default=10)
    p.add_argument("--submap-stride", type=int, default=5)
    p.add_argument("--query-every", type=int, default=2)
    p.add_argument("--query-offset", type=int, default=1)
    args = p.parse_args()

    t0 = time.perf_counter()
    enc = load_encoders(args.model)
    scans = [open_scan(s) for s in args.scan]
    conf = {"submap_frames": args.submap_frames, "submap_stride": args.submap_stride, "query_every": args.query_every,
            "query_offset": args.query_offset, "oracle": False, "patch_size": 64}  # fmt: skip
    d = describe_scans(scans, enc, args.frames, conf)
    photos = [scans[s].frame(int(f)).color for s, f in zip(d.query_scan, d.query_frame)]
    grids = {g for g in SIDES} | {g for sides in SETS for g in grid_scales(32, sides)}
    described = {g: [image_descriptors(enc, c, g[1], g[0]) for c in photos] for g in sorted(grids)}
    centers = enc.bundle.vocabulary
    database = np.stack([vlad(x, centers) for x in d.submap_desc])
    has = d.positives.any(axis=1)

    def row(name: str, sims: np.ndarray) -> list:
        order = np.argsort(-sims, axis=1, kind="stable")
        hit = np.take_along_axis(d.positives, order[:, :1], axis=1)[:, 0]
        right = d.submap_scan[order[:, 0]] == d.query_scan
        per = [f"{hit[(d.query_scan == s) & has].mean():.2f} / {right[d.query_scan == s].mean():.2f}" for s in range(len(d.scans))]
        return [name, f"{hit[has].mean():.3f}", f"{right.mean():.3f}", *per]

    def similarities(grid_list: list[tuple[int, int]], best: bool) -> np.ndarray:
        if best:
            return np.max([[database @ vlad(described[g][q], centers) for q in range(len(photos))] for g in grid_list], axis=0)
        return np.stack([database @ vlad(np.concatenate([described[g][q] for g in grid_list]), centers) for q in range(len(photos))])

    rows = [row(f"{side} px every {step}", similarities([(side, step)], False)) for side, step in SIDES]
    for sides in SETS[1:]:
        grid_list = grid_scales(32, sides)
        label = " + ".join(f"{s}/{g}" for s, g in grid_list)
        rows.append(row(f"one VLAD: {label}", similarities(grid_list, False)))
        rows.append(row(f"best of:  {label}", similarities(grid_list, True)))
    names = [Path(s).name for s in d.scans]
    print(format_table(["query sides (px every px)", "recall@1", "right scan", *(f"{n} r@1 / right" for n in names)], rows))
    print(f"{len(photos)} photos against {len(database)} submaps of {len(scans)} scans, {args.model}; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()

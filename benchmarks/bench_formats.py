"""Every capture format against the research layout on the same real frames: the same queries localized in each.

    python benchmarks/bench_formats.py --scan ../shared/data/apc-desk --frames 0:50 [--queries 10 --exclude 2]

The scan's frames are written in each phone-app / dataset format by the test suite's writers
(``tests/lcdtest/captures.py``, written from each format's published description: Stray's video, Record3D's LZFSE
depth, ScanNet's 640x480 depth beside 1296x968 colour ...), and in the 3DMatch layout as the reference. Each is then
evaluated as ``lcd eval localization --protocol retrieval`` does (the same query frames, maps of the other frames, retrieval then a pose), and
the table prints each format's share of queries within (0.05 m, 5 deg) and its median errors. The issue's goal: no
format loses more than one query in ten against the 3DMatch layout.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the writers live with the tests that check the readers against them

from lcd.evaluation.relocalization import evaluate_relocalization  # noqa: E402
from lcd.scans import open_scan, parse_frames  # noqa: E402
from lcd.synthetic import write_scene  # noqa: E402
from lcdtest import captures  # noqa: E402


class _Frames(SimpleNamespace):
    def __len__(self) -> int:
        return len(self.poses)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scan", required=True, type=Path)
    p.add_argument("--frames", default="0:50", help="the frames written in every format (all in memory at once: keep it short)")
    p.add_argument("--model", type=Path, default=ROOT / "models" / "lcd-d256")
    p.add_argument("--queries", type=int, default=10)
    p.add_argument("--exclude", type=int, default=1, help="frames on each side of a query left out of the map")
    p.add_argument("--submap-frames", type=int, default=10)
    p.add_argument("--overlap", type=int, default=3)
    p.add_argument("--out", type=Path, default=None, help="folder for the captures (default: a temporary one)")
    args = p.parse_args()

    scan = open_scan(args.scan)
    idx = [i for i in range(len(scan))[parse_frames(args.frames)] if scan.valid[i]]
    frames = _Frames(intrinsics=scan.intrinsics, poses=scan.poses[idx], colors=np.stack([scan.color(i) for i in idx]),
                     depths=np.stack([scan.depth(i) for i in idx]))  # fmt: skip
    out = args.out or Path(tempfile.mkdtemp(prefix="lcd-formats-"))
    paths = {"3dmatch": write_scene(frames, out / "3dmatch", "3dmatch")}
    paths.update({name: write(frames, out / name) for name, write in captures.CAPTURE_WRITERS.items()})
    print(f"{len(idx)} frames of {args.scan} written in {len(paths)} formats under {out}", file=sys.stderr)
    rows = []
    for name, path in paths.items():
        res = evaluate_relocalization(path, args.model, conf={"queries": args.queries, "exclude": args.exclude, "submap_frames": args.submap_frames,
                                                              "overlap": args.overlap, "keyframe_stride": 2}, seed=0)  # fmt: skip
        m = res["methods"][res["order"][0]]
        rows.append((name, round(m["localized"]["0.05m_5deg"] * m["queries"]), m["queries"], m["median_rotation_deg"], m["median_translation_m"]))
    base = rows[0][1]
    print(f"{'format':<12} {'within 0.05 m, 5 deg':>22} {'median deg':>11} {'median m':>9}  vs 3dmatch")
    for name, ok, n, rot, trans in rows:
        print(f"{name:<12} {f'{ok} / {n}':>22} {rot if rot is None else f'{rot:.2f}':>11} {trans if trans is None else f'{trans:.3f}':>9}  {ok - base:+d}")


if __name__ == "__main__":
    main()

"""The ``lcd`` command line: one entry point, one subcommand per job.

Every handler imports its implementation lazily, so ``lcd serve`` and the client
commands work on an install without torch, and ``lcd --help`` is instant.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _dataset(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dataset", help="build 2D-3D correspondence datasets from RGB-D scans")
    dsub = p.add_subparsers(dest="dataset_command", required=True)
    b = dsub.add_parser("build", help="sample 2D-3D patch pairs from scans into an official-format h5")
    b.add_argument("--scan", action="append", required=True, type=Path, help="scan folder (3DMatch, Redwood or TUM layout); repeatable")
    b.add_argument("--out", required=True, type=Path, help="output .h5 file")
    b.add_argument("--pairs", type=int, required=True, help="number of correspondences to write")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--min-distance", type=float, default=0.5, help="minimum camera distance between frames i and j (m)")
    b.add_argument("--frames", default=None, help="frame range to sample from, e.g. 0:450 (python slice, applies to every scan)")
    b.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    b.set_defaults(func=_run_dataset_build)
    s = dsub.add_parser("sheet", help="save a PNG contact sheet of pairs from an h5 file")
    s.add_argument("data", type=Path)
    s.add_argument("--out", required=True, type=Path)
    s.add_argument("--count", type=int, default=16)
    s.set_defaults(func=_run_dataset_sheet)


def _run_dataset_build(args: argparse.Namespace) -> None:
    from lcd.training import build

    build.main(args)


def _run_dataset_sheet(args: argparse.Namespace) -> None:
    from lcd.training import build

    build.sheet_main(args)


def _train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the LCD dual auto-encoder")
    p.add_argument("--data", nargs="+", required=True, type=Path, help="official-format h5 files")
    p.add_argument("--config", default="lcd-d256", help="preset: lcd-d256, lcd-d128, lcd-d64, tiny")
    p.add_argument("--out", required=True, type=Path, help="run folder (checkpoints, TensorBoard logs)")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None, help="DataLoader workers")
    p.add_argument("--val-data", nargs="*", type=Path, default=None, help="validation h5 files (default: a split of --data)")
    p.set_defaults(func=_run_train)


def _run_train(args: argparse.Namespace) -> None:
    from lcd.training import train

    train.main(args)


def _export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a checkpoint to four ONNX graphs + model.json")
    p.add_argument("--checkpoint", required=True, type=Path)
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--name", default=None, help="model name in model.json")
    p.add_argument("--opset", type=int, default=17)
    p.set_defaults(func=_run_export)


def _run_export(args: argparse.Namespace) -> None:
    from lcd.training import export

    export.main(args)


def _bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmarks that print measured figures")
    bsub = p.add_subparsers(dest="bench_command", required=True)
    t = bsub.add_parser("train-step", help="training-step throughput")
    t.add_argument("--batch", type=int, default=64)
    t.add_argument("--steps", type=int, default=10)
    t.add_argument("--config", default="lcd-d256")
    t.add_argument("--reference", action="store_true", help="also time the reference (official-style) loss math")
    t.set_defaults(func=_run_bench_train_step)


def _run_bench_train_step(args: argparse.Namespace) -> None:
    from lcd.training import bench

    bench.main(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lcd", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_dataset, _train, _export, _bench):
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main(sys.argv[1:])

"""``lcd`` commands of the training subsystem (registered through the ``lcd.commands`` entry point)."""

from __future__ import annotations

import argparse
import functools
from pathlib import Path

AXES = ("world", "camera", "gravity")  # lcd.pairs.AXES, not imported here: building the parser stays light (a test checks they agree)


def _dataset(commands) -> None:
    p = commands.add("dataset", help="build 2D-3D correspondence datasets from RGB-D scans")
    dsub = p.add_subparsers(dest="dataset_command", required=True)
    b = dsub.add_parser("build", help="sample 2D-3D patch pairs from scans into an official-format h5")
    b.add_argument("--scan", action="append", required=True, type=Path, help="scan folder or capture file (any format of docs/guides/captures.md); repeatable")
    b.add_argument("--out", required=True, type=Path, help="output .h5 file")
    b.add_argument("--pairs", type=int, required=True, help="number of correspondences to write")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--min-distance", type=float, default=None, help="minimum camera distance between frames i and j (m; default: the preset's, 0.5)")
    b.add_argument("--conf", default="default", choices=["default", "official"], help="sampling preset (lcd.training.build.confs)")
    b.add_argument("--pairing", default=None, choices=["cross-view", "same-frame"], help="2D patch from another frame (cross-view) or the 3D patch's own frame")
    b.add_argument("--axes", default=None, choices=AXES, help="axes the 3D patches are cut and expressed in")
    b.add_argument("--frames", default=None, help="frame range to sample from, e.g. 0:450 (python slice, applies to every scan)")
    b.add_argument("--fuse-frames", type=int, default=None, help="3D patches fused from frame i and up to this many frames on each side (default 0: frame i's depth only); a cross-view pair fuses only frames at least --min-distance from its 2D patch's camera")
    b.add_argument("--fuse-stride", type=int, default=None, help="frame step between the fused frames (default 3)")
    b.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    b.set_defaults(func=_run_dataset_build)
    y = dsub.add_parser("synth", help="render random rooms textured with real photographs (3DMatch layout)")
    y.add_argument("--photos", action="append", required=True, type=Path, help="scan whose frames texture the rooms; repeatable")
    y.add_argument("--photo-frames", default=None, help="frame range of the photo scans, e.g. 0:450 (keep validation frames out)")
    y.add_argument("--photo-stride", type=int, default=10, help="every n-th frame of the range is a photo")
    y.add_argument("--rooms", type=int, required=True)
    y.add_argument("--frames-per-room", type=int, default=40)
    y.add_argument("--seed", type=int, default=0)
    y.add_argument("--out", required=True, type=Path)
    y.set_defaults(func=_run_dataset_synth)
    s = dsub.add_parser("sheet", help="save a PNG contact sheet of pairs from an h5 file")
    s.add_argument("data", type=Path)
    s.add_argument("--out", required=True, type=Path)
    s.add_argument("--count", type=int, default=16)
    s.set_defaults(func=_run_dataset_sheet)


def _run_dataset_build(args: argparse.Namespace) -> None:
    from lcd.training import build

    build.main(args)


def _run_dataset_synth(args: argparse.Namespace) -> None:
    from lcd.training import build

    build.synth_main(args)


def _run_dataset_sheet(args: argparse.Namespace) -> None:
    from lcd.training import build

    build.sheet_main(args)


def _train(commands) -> None:
    p = commands.add("train", help="train the LCD dual auto-encoder")
    p.add_argument("--data", nargs="+", required=True, type=Path, help="official-format h5 files")
    p.add_argument("--config", default="lcd-d256", help="preset: lcd-d256, lcd-d128, lcd-d64 (official), release-d256 (shipped model), tiny")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="override preset settings, e.g. lr=0.01 mining=all")
    p.add_argument("--out", required=True, type=Path, help="run folder (checkpoints, TensorBoard logs)")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N or auto")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None, help="DataLoader workers")
    p.add_argument("--val-data", nargs="*", type=Path, default=None, help="validation h5 files (default: a split of --data)")
    p.add_argument("--init", type=Path, default=None, help="start from these weights: a .pth checkpoint or an exported bundle folder, e.g. models/lcd-d256 (a fresh optimizer and step count)")
    p.set_defaults(func=_run_train)


def _run_train(args: argparse.Namespace) -> None:
    from lcd.training import train

    train.main(args)


def _adapt(commands) -> None:
    p = commands.add(
        "adapt",
        help="fine-tune a bundle on the RGB-D scan of one room; keeps it only when held-out frames say it is better",
        description="Splits the scan's frames (--holdout of them held out in --blocks runs spread over the scan), builds pairs, scores the base "
        "bundle on the held-out frames, fine-tunes it within the time budget, scores the result on the same pools, and keeps the fine-tuned "
        "graphs only when neither same-frame nor cross-view top-1 is worse beyond its 95%% interval and one is better beyond it; writes "
        "a complete bundle either way (graphs, vocabulary, model.json, README.md card with the decision). Needs the train extra.",
    )
    p.add_argument("--scan", required=True, type=Path, help="scan folder or capture file with depth and poses (any format of docs/guides/captures.md)")
    p.add_argument("--model", required=True, type=Path, help="base bundle folder, e.g. models/lcd-d256")
    p.add_argument("--out", required=True, type=Path, help="bundle folder to write")
    p.add_argument("--minutes", type=float, default=15.0, help="wall-clock budget of the whole run (default 15)")
    p.add_argument("--max-steps", type=int, default=None, help="also stop fine-tuning after this many steps")
    p.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N or auto")
    p.add_argument("--frames", default=None, help="frames of the scan to use at all, e.g. 0:400 (the rest stay untouched for a later test)")
    p.add_argument("--holdout", type=float, default=0.2, help="fraction of the usable frames held out (default 0.2)")
    p.add_argument("--blocks", type=int, default=4, help="runs the held-out frames come in, spread evenly over the scan (default 4)")
    p.add_argument("--gap", type=float, default=0.05, help="fraction of the frames left unused beside the held-out runs, shared between their sides, at least 1 a side (default 0.05)")
    p.add_argument("--pairs", type=int, default=6000, help="training pairs (default 6000)")
    p.add_argument("--val-pairs", type=int, default=1000, help="held-out pairs of each pairing (default 1000)")
    p.add_argument("--min-distance", type=float, default=0.2, help="metres between the cameras of a held-out cross-view pair (default 0.2)")
    p.add_argument("--queries", type=int, default=3, help="held-out frames localized before and after (default 3; 0 skips; about a minute each on 2 cores)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="training settings over the recipe (lr=1e-4 color_jitter=0.2 white_balance=0.1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None, help="pair-building processes (default: all cores)")
    p.add_argument("--name", default=None, help="model name (default: the --out folder name)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.set_defaults(func=_run_adapt)


def _run_adapt(args: argparse.Namespace) -> None:
    try:
        from lcd.training import adapt
        from lcd.training.train import parse_overrides
    except ImportError as exc:  # torch: the train extra
        raise SystemExit(f"lcd adapt: needs the train extra (pip install 'lcd-service[train]'): {exc}") from None
    try:
        conf = adapt.AdaptConf(minutes=args.minutes, max_steps=args.max_steps, frames=args.frames, holdout=args.holdout, blocks=args.blocks, gap=args.gap, pairs=args.pairs,
                               val_pairs=args.val_pairs, min_distance=args.min_distance, queries=args.queries, overrides=parse_overrides(args.set),
                               seed=args.seed, device=args.device, workers=args.workers, name=args.name)  # fmt: skip
        record = adapt.adapt(args.scan, args.model, args.out, conf, overwrite=args.overwrite)
    except (adapt.AdaptError, ValueError) as exc:
        raise SystemExit(f"lcd adapt: {exc}") from None
    print(f"wrote {args.out}: kept the {'fine-tuned' if record['kept'] == 'adapted' else 'base'} graphs after {record['steps']} steps; "
          f"{record['decision']}")  # fmt: skip


def _export(commands) -> None:
    p = commands.add(
        "export",
        help="export a checkpoint to four ONNX graphs + model.json; `lcd export triton`: a Triton model repository of a bundle",
        description="lcd export --checkpoint CKPT --out BUNDLE writes an LCD bundle; "
        "lcd export triton --model BUNDLE --out DIR writes a Triton model repository of one.",
    )
    p.add_argument("--checkpoint", type=Path, default=None, help='{"patchnet", "pointnet"} .pth (ours or official)')
    # required for the bundle export, checked in _run_export: `lcd export triton` brings its own --out
    p.add_argument("--out", type=Path, default=None, help="bundle folder to write (required)")
    p.add_argument("--name", default=None, help="model name in model.json (default: the --out folder name)")
    p.add_argument("--opset", type=int, default=17)
    p.add_argument(
        "--point-axes",
        choices=AXES,
        default=None,
        help="axes the checkpoint's 3D patches were cut in (default: its run.json's; 'world' for a bare checkpoint)",
    )
    p.add_argument("--untrained", action="store_true", help="export a seeded random-weight placeholder instead")
    p.add_argument("--dim", type=int, default=256, help="descriptor size for --untrained")
    p.add_argument("--seed", type=int, default=0, help="torch.manual_seed for --untrained")
    p.set_defaults(func=functools.partial(_run_export, parser=p))
    sub = p.add_subparsers(dest="export_command", title="other exports", metavar="{triton,vocabulary}")
    commands.share("export", sub)  # `lcd export triton` is the server's (lcd.server.cli)
    v = sub.add_parser("vocabulary", help="fit the VLAD vocabulary of a bundle on training pairs (both domains) and ship it in the bundle",
                       description="Writes BUNDLE/vocabulary.npy and lists it (sha256, words, domains, seed, data) in BUNDLE/model.json.")
    v.add_argument("--model", type=Path, required=True, help="bundle folder to add the vocabulary to")
    v.add_argument("--data", type=Path, nargs="+", required=True, help="training h5 pair files (official LCD format)")
    v.add_argument("--words", type=int, default=64, help="dictionary size C")
    v.add_argument("--domains", choices=["both", "points", "images"], default="both", help="descriptors fitted on: 2D + 3D, or one domain")
    v.add_argument("--rows", type=int, default=4096, help="pairs drawn (seeded) from the files")
    v.add_argument("--seed", type=int, default=0, help="the draw and the k-means seed")
    v.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    v.set_defaults(func=_run_export_vocabulary)


def _run_export(args: argparse.Namespace, parser: argparse.ArgumentParser | None = None) -> None:
    if args.out is None:
        message = "the following arguments are required: --out"
        if parser is None:
            raise SystemExit(f"lcd export: error: {message}")
        parser.error(message)
    from lcd.training import export

    export.main(args)


def _run_export_vocabulary(args: argparse.Namespace) -> None:
    from lcd.vocabulary import VocabularyError, fit_vocabulary, write_vocabulary

    if args.checkpoint is not None or args.untrained:
        raise SystemExit("lcd export vocabulary: --checkpoint/--untrained belong to `lcd export`; vocabulary takes --model BUNDLE")
    try:
        centers, info = fit_vocabulary(args.model, args.data, args.words, args.domains, args.rows, args.seed, args.threads)
        path = write_vocabulary(args.model, centers, info)
    except VocabularyError as exc:
        raise SystemExit(f"lcd export vocabulary: {exc}") from None
    print(f"wrote {path}: {info['words']} words fitted on {info['descriptors']} descriptors ({info['domains']}) of {info['rows']} pairs; listed in {args.model / 'model.json'}")


def _quantize(commands) -> None:
    p = commands.add("quantize", help="int8 encoders (static QDQ or QOperator, int8 or uint8 activations) of a bundle, calibrated on training pairs")
    p.add_argument("--model", required=True, type=Path, help="fp32 bundle folder")
    p.add_argument("--calibration", required=True, nargs="+", type=Path, help="official-format h5 pairs (training split)")
    p.add_argument("--out", required=True, type=Path, help="new bundle folder (decoders are referenced, not copied)")
    p.add_argument("--count", type=int, default=512, help="calibration rows per encoder")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--name", default=None, help="model name (default: the --out folder name)")
    p.add_argument("--activations", nargs="+", choices=["int8", "uint8", "fp32"], default=["int8"],
                   help="activation type: one, or one per encoder (patch, point); fp32 leaves that encoder in float")
    p.add_argument("--form", nargs="+", choices=["qdq", "qoperator"], default=["qdq"], help="QDQ or QOperator graphs: one, or one per encoder (patch, point)")
    p.add_argument("--calibrate", choices=["minmax", "percentile"], default="minmax",
                   help="activation ranges: the observed extremes (minmax) or the 99.999th percentile (percentile)")
    p.add_argument("--int8-first-layer", action="store_true", help="quantize each encoder's first convolution too (kept float by default: it costs accuracy, not speed)")
    p.set_defaults(func=_run_quantize)


def _run_quantize(args: argparse.Namespace) -> None:
    from lcd.training import quantize

    try:
        quantize.main(args)
    except ValueError as exc:
        raise SystemExit(f"lcd quantize: {exc}") from None


def _bench(commands) -> None:
    t = commands.group("bench", help="benchmarks that print measured figures").add_parser("train-step", help="training-step throughput")
    t.add_argument("--batch", type=int, default=64)
    t.add_argument("--steps", type=int, default=10)
    t.add_argument("--config", default="lcd-d256")
    t.add_argument("--reference", action="store_true", help="also time the reference (official-style) loss math")
    t.add_argument("--bf16", action="store_true", help="also time the step under bf16 autocast")
    t.add_argument("--channels-last", action="store_true", help="also time the 2D network in channels_last memory format")
    t.set_defaults(func=_run_bench_train_step)


def _run_bench_train_step(args: argparse.Namespace) -> None:
    from lcd.training import bench

    bench.main(args)




def register(commands) -> None:
    """The training subsystem's commands: dataset, train, adapt, export (and export triton), quantize, bench train-step."""
    for add in (_dataset, _train, _adapt, _export, _quantize, _bench):
        add(commands)

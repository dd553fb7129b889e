"""``lcd serve``, registered through the ``lcd.commands`` entry point."""

from __future__ import annotations

import argparse
from pathlib import Path

def register(commands) -> None:
    """``lcd serve``."""
    p = commands.add("serve", help="serve the descriptor service (REST + gRPC) on a model bundle")
    # defaults are None so that unset flags leave the LCD_* environment / built-in defaults in charge
    p.add_argument("--host", default=None, help="bind address (LCD_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="REST port (LCD_PORT, default 8000)")
    p.add_argument("--grpc-port", type=int, default=None, help="gRPC port (LCD_GRPC_PORT, default 50051)")
    p.add_argument("--model", type=Path, default=None, help="model bundle folder (LCD_MODEL, default models/lcd-d256)")
    p.add_argument("--data-dir", type=Path, default=None, help="submap store folder (LCD_DATA_DIR, default ./lcd-data)")
    p.set_defaults(func=_run_serve)
    commands.after(lambda: _export_triton(commands.shared.get("export")))


def _export_triton(sub) -> None:
    """``lcd export triton``: under the training subsystem's ``lcd export`` (the batching numbers are this server's)."""
    if sub is None:
        return
    t = sub.add_parser("triton", help="a Triton model repository (config.pbtxt + 1/model.onnx per graph) of a bundle",
                       description="Batching numbers come from lcd serve's settings (LCD_* environment); flags override them.")
    t.add_argument("--model", type=Path, required=True, help="bundle folder (model.json + four graphs)")
    t.add_argument("--out", type=Path, required=True, help="repository folder to write")
    t.add_argument("--max-batch-size", type=int, default=None, help="rows per batch of every graph (default: LCD_MAX_BATCH_SIZE(S))")
    t.add_argument("--instances", type=int, default=None, help="model instances per graph (default: LCD_INFERENCE_WORKERS)")
    t.add_argument("--kind", choices=["cpu", "gpu"], default="cpu", help="instance_group kind")
    t.add_argument("--backend", choices=["onnxruntime", "python"], default="onnxruntime",
                   help="Triton backend: onnxruntime (NGC images), or python (a model.py that runs the graph in onnxruntime)")
    t.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    t.set_defaults(func=_run_export_triton)


def _run_export_triton(args: argparse.Namespace) -> None:
    from lcd.server.settings import Settings
    from lcd.server.triton import TritonConf, TritonExportError, write_repository

    if getattr(args, "checkpoint", None) is not None or getattr(args, "untrained", False):
        raise SystemExit("lcd export triton: --checkpoint/--untrained belong to `lcd export`; triton takes --model BUNDLE")
    try:
        settings = Settings()
    except ValueError as exc:  # pydantic ValidationError: a bad LCD_* value
        raise SystemExit(f"lcd export triton: invalid settings: {exc}") from None
    try:
        conf = TritonConf.from_settings(settings, max_batch_size=args.max_batch_size, instances=args.instances, kind=args.kind)
        out = write_repository(args.model, args.out, conf, overwrite=args.overwrite, backend=args.backend)
    except TritonExportError as exc:
        raise SystemExit(f"lcd export triton: {exc}") from None
    print(f"wrote {out} (models: patch_encoder, patch_decoder, point_encoder, point_decoder); serve: tritonserver --model-repository={out}")


def _run_serve(args: argparse.Namespace) -> None:
    from lcd.server.app import main as serve_main
    from lcd.server.settings import Settings

    try:
        settings = Settings.from_overrides(host=args.host, port=args.port, grpc_port=args.grpc_port, model=args.model, data_dir=args.data_dir)
    except ValueError as exc:  # pydantic ValidationError: bad flag or LCD_* value
        raise SystemExit(f"lcd serve: invalid settings: {exc}") from None
    serve_main(settings)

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


def _run_serve(args: argparse.Namespace) -> None:
    from lcd.server.app import main as serve_main
    from lcd.server.settings import Settings

    try:
        settings = Settings.from_overrides(host=args.host, port=args.port, grpc_port=args.grpc_port, model=args.model, data_dir=args.data_dir)
    except ValueError as exc:  # pydantic ValidationError: bad flag or LCD_* value
        raise SystemExit(f"lcd serve: invalid settings: {exc}") from None
    serve_main(settings)

"""The ``lcd`` command line, assembled: each installed subsystem registers its own subcommands.

Subsystems declare themselves as ``lcd.commands`` entry points (``pyproject.toml``):
``lcd.training.cli`` (dataset, train, export [triton, vocabulary], quantize, bench train-step),
``lcd.evaluation.cli`` (eval, bench encoders), ``lcd.server.cli`` (serve) and
``lcd.client.cli`` (describe, match, submaps, localize, complete-depth). Each
``register(commands)`` adds parsers with argparse only and imports its implementation
inside the handler, so ``lcd --help`` is instant and an install without torch still
runs ``lcd serve`` and the client commands. This module imports none of them.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points

GROUP = "lcd.commands"
# the extra (pyproject.toml) that brings each optional import: a command run without it says which to install
EXTRAS = {"h5py": "data", "torch": "train", "onnx": "train", "onnxscript": "train", "matplotlib": "viewer", "viser": "viewer",
          "onnxruntime": "server", "cv2": "server", "scipy": "server", "faiss": "server", "fastapi": "server", "uvicorn": "server"}  # fmt: skip


class Commands:
    """What a subsystem's ``register`` receives: top-level commands, and groups that several subsystems share (``bench``)."""

    def __init__(self, sub: argparse._SubParsersAction):
        self.sub = sub
        self._groups: dict[str, argparse._SubParsersAction] = {}
        self.shared: dict[str, argparse._SubParsersAction] = {}  # a command's own subcommands, open to other subsystems
        self._after: list = []

    def add(self, name: str, **kwargs) -> argparse.ArgumentParser:
        """A top-level command ``lcd NAME``."""
        return self.sub.add_parser(name, **kwargs)

    def group(self, name: str, help: str) -> argparse._SubParsersAction:
        """The subcommands of ``lcd NAME`` (created by the first subsystem that asks)."""
        if name not in self._groups:
            self._groups[name] = self.sub.add_parser(name, help=help).add_subparsers(dest=f"{name}_command", required=True)
        return self._groups[name]


    def share(self, name: str, sub: argparse._SubParsersAction) -> None:
        """Let other subsystems add subcommands under ``lcd NAME`` (its owner made ``sub``)."""
        self.shared[name] = sub

    def after(self, fn) -> None:
        """Run ``fn()`` once every subsystem has registered (to add to a command another subsystem owns)."""
        self._after.append(fn)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lcd", description=__doc__.splitlines()[0])
    commands = Commands(parser.add_subparsers(dest="command", required=True))
    for ep in sorted(entry_points(group=GROUP), key=lambda e: e.name):
        ep.load()(commands)
    for fn in commands._after:
        fn()
    _scan_options(parser)
    return parser


def _parsers(parser: argparse.ArgumentParser):
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in dict.fromkeys(action.choices.values()):
                yield from _parsers(child)


def _scan_options(parser: argparse.ArgumentParser) -> None:
    """Every command that takes ``--scan`` reads every capture format: ``--layout`` forces one, ``--min-confidence`` sets its depth filter."""
    from lcd.scans import LAYOUTS

    for p in _parsers(parser):
        if any(a.dest == "scan" for a in p._actions):
            p.add_argument("--layout", choices=LAYOUTS, default=None,
                           help="the --scan's format (default: detected from its files; see docs/guides/captures.md)")  # fmt: skip
            p.add_argument("--min-confidence", type=int, choices=(0, 1, 2), default=1,
                           help="Stray Scanner / Record3D captures: the least depth confidence kept (0-2, default 1)")  # fmt: skip


def _open_scans(args: argparse.Namespace) -> None:
    """Open ``--scan`` (one path or a list) with the format options; a capture that cannot be read stops here, before any work."""
    from lcd.scans import ScanError, open_scan

    def one(path):
        options = {"min_confidence": args.min_confidence} if args.min_confidence != 1 else {}
        try:
            return open_scan(path, args.layout, **options)
        except ScanError as exc:
            command = " ".join(x for x in (args.command, getattr(args, f"{args.command}_command", None)) if isinstance(x, str))
            raise SystemExit(f"lcd {command}: --scan {path}: {exc}") from None  # printed to stderr, exit status 1

    if getattr(args, "scan", None) is not None and hasattr(args, "layout"):
        args.scan = [one(p) for p in args.scan] if isinstance(args.scan, list) else one(args.scan)


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    _open_scans(args)
    try:
        args.func(args)
    except ModuleNotFoundError as exc:
        extra = EXTRAS.get((exc.name or "").split(".")[0])
        if extra is None:
            raise
        command = " ".join(x for x in (args.command, getattr(args, f"{args.command}_command", None)) if isinstance(x, str))
        raise SystemExit(f"lcd {command}: needs {exc.name}, from the {extra} extra: pip install 'lcd-service[{extra}]'") from None


if __name__ == "__main__":
    main(sys.argv[1:])

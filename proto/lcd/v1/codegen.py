"""Regenerate ``lcd_pb2.py``, ``lcd_pb2.pyi`` and ``lcd_pb2_grpc.py`` from ``lcd.proto``.

    python -m lcd.v1.codegen            # rewrites the committed files next to lcd.proto
    python -m lcd.v1.codegen --out DIR  # writes DIR/lcd/v1/...

Equivalent to ``python -m grpc_tools.protoc -Iproto --python_out=proto --pyi_out=proto
--grpc_python_out=proto proto/lcd/v1/lcd.proto`` from the repository root. The proto is
compiled with the include root two folders above it, so the generated import reads
``from lcd.v1 import lcd_pb2``. Needs ``grpcio-tools`` (the ``dev`` extra).
"""

from __future__ import annotations

import argparse
from pathlib import Path

PROTO = Path(__file__).with_name("lcd.proto")
INCLUDE_ROOT = PROTO.parents[2]  # proto/ in the repository, site-packages/ when installed
GENERATED = ("lcd_pb2.py", "lcd_pb2.pyi", "lcd_pb2_grpc.py")


def compile_proto(proto: Path, out_root: Path, grpc: bool = True) -> None:
    """Run protoc on ``proto`` (a file under INCLUDE_ROOT) into ``out_root``: _pb2.py and .pyi, and _pb2_grpc.py when ``grpc``."""
    from importlib import resources

    from grpc_tools import protoc  # lazy: only the dev extra installs grpcio-tools

    out_root.mkdir(parents=True, exist_ok=True)
    well_known = resources.files("grpc_tools") / "_proto"  # google/protobuf/struct.proto, as `python -m grpc_tools.protoc` adds it
    args = ["grpc_tools.protoc", f"-I{INCLUDE_ROOT}", f"-I{well_known}", f"--python_out={out_root}", f"--pyi_out={out_root}"]
    if grpc:
        args.append(f"--grpc_python_out={out_root}")
    code = protoc.main([*args, str(proto)])
    if code != 0:
        raise RuntimeError(f"protoc failed with exit code {code} on {proto}")


def generate(out_root: Path | None = None) -> list[Path]:
    """Compile lcd.proto into ``out_root/lcd/v1/`` (default: next to lcd.proto); returns the files written."""
    out_root = Path(out_root) if out_root is not None else INCLUDE_ROOT
    compile_proto(PROTO, out_root)
    return [out_root / "lcd" / "v1" / name for name in GENERATED]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="output root (default: rewrite the committed files)")
    args = parser.parse_args(argv)
    for path in generate(args.out):
        print(path)


if __name__ == "__main__":
    main()

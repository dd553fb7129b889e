"""Regenerate ``inference_pb2.py`` and ``inference_pb2.pyi`` from ``inference.proto``.

    python -m lcd.oip.codegen            # rewrites the committed files next to inference.proto
    python -m lcd.oip.codegen --out DIR  # writes DIR/lcd/oip/...

protoc's output, with one change: the file is added to a descriptor pool of its own
(``POOL``) instead of the process-wide default one. Its package is ``inference``, as the
wire protocol requires, and so is that of tritonclient's full ``grpc_service.proto``;
two different files declaring ``inference.ModelInferRequest`` cannot share the default
pool, and a test process imports both. No gRPC stubs are generated: the server
registers generic handlers (lcd.server.oip.grpc). Needs ``grpcio-tools`` (the ``dev`` extra).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lcd.v1.codegen import INCLUDE_ROOT, compile_proto

PROTO = Path(__file__).with_name("inference.proto")
GENERATED = ("inference_pb2.py", "inference_pb2.pyi")
DEFAULT_POOL = "DESCRIPTOR = _descriptor_pool.Default().AddSerializedFile("
PRIVATE_POOL = "POOL = _descriptor_pool.DescriptorPool()  # lcd.oip.codegen: not the default pool\nDESCRIPTOR = POOL.AddSerializedFile("


def generate(out_root: Path | None = None) -> list[Path]:
    """Compile inference.proto into ``out_root/lcd/oip/`` (default: next to it); returns the files written."""
    out_root = Path(out_root) if out_root is not None else INCLUDE_ROOT
    compile_proto(PROTO, out_root, grpc=False)
    module = out_root / "lcd" / "oip" / GENERATED[0]
    text = module.read_text()
    if text.count(DEFAULT_POOL) != 1:
        raise RuntimeError(f"{module}: protoc's output changed shape; expected one {DEFAULT_POOL!r}")
    module.write_text(text.replace(DEFAULT_POOL, PRIVATE_POOL))
    return [out_root / "lcd" / "oip" / name for name in GENERATED]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="output root (default: rewrite the committed files)")
    args = parser.parse_args(argv)
    for path in generate(args.out):
        print(path)


if __name__ == "__main__":
    main()

"""proto/lcd/v1: the committed generated modules are what lcd.proto compiles to."""

from __future__ import annotations

from pathlib import Path

import pytest

from lcd.v1 import lcd_pb2

ROOT = Path(__file__).resolve().parents[1]
V1 = ROOT / "proto" / "lcd" / "v1"


class TestGenerate:
    def test_committed_files_are_current(self, tmp_path):
        pytest.importorskip("grpc_tools")
        from lcd.v1 import codegen

        written = codegen.generate(tmp_path)
        assert [p.name for p in written] == list(codegen.GENERATED)
        for path in written:
            committed = V1 / path.name
            assert committed.read_text() == path.read_text(), f"{committed} is stale: run python -m lcd.v1.codegen"

    def test_generated_import_is_absolute(self):
        text = (V1 / "lcd_pb2_grpc.py").read_text()
        assert "from lcd.v1 import lcd_pb2 as" in text


class TestService:
    def test_methods(self):
        service = lcd_pb2.DESCRIPTOR.services_by_name["LCD"]
        assert service.full_name == "lcd.v1.LCD"
        methods = {m.name: m for m in service.methods}
        assert {"DescribeImage", "DescribePoints", "Match", "Reconstruct", "AddSubmap", "SearchSubmaps",
                "ListSubmaps", "GetSubmap", "DeleteSubmap", "GetModel", "Localize", "CompleteDepth"} == set(methods)
        assert methods["DescribePoints"].client_streaming and methods["DescribePoints"].server_streaming
        assert not any(m.client_streaming or m.server_streaming for n, m in methods.items() if n != "DescribePoints")

    def test_tensor_fields(self):
        fields = {f.name: f for f in lcd_pb2.Tensor.DESCRIPTOR.fields}
        assert list(fields) == ["dtype", "shape", "data"]
        assert fields["shape"].is_repeated and fields["data"].type == fields["data"].TYPE_BYTES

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
                "ListSubmaps", "GetSubmap", "GetSubmapCloud", "GetSubmapKeyframes", "DeleteSubmap", "GetModel", "Localize", "CompleteDepth",
                "Track", "ListSites", "DeleteSite"} == set(methods)
        for name in ("DescribePoints", "Track"):
            assert methods[name].client_streaming and methods[name].server_streaming
        assert not any(m.client_streaming or m.server_streaming for n, m in methods.items() if n not in ("DescribePoints", "Track"))

    def test_tensor_fields(self):
        fields = {f.name: f for f in lcd_pb2.Tensor.DESCRIPTOR.fields}
        assert list(fields) == ["dtype", "shape", "data"]
        assert fields["shape"].is_repeated and fields["data"].type == fields["data"].TYPE_BYTES


class TestOpenInferenceProtocol:
    """proto/lcd/oip: our subset of the protocol is current, private, and wire-compatible with tritonclient's."""

    def test_committed_files_are_current(self, tmp_path):
        pytest.importorskip("grpc_tools")
        from lcd.oip import codegen

        for path in codegen.generate(tmp_path):
            committed = ROOT / "proto" / "lcd" / "oip" / path.name
            assert committed.read_text() == path.read_text(), f"{committed} is stale: run python -m lcd.oip.codegen"

    def test_private_pool(self):
        from google.protobuf import descriptor_pool

        from lcd.oip import inference_pb2

        assert inference_pb2.POOL is not descriptor_pool.Default()
        assert inference_pb2.ModelInferRequest.DESCRIPTOR.full_name == "inference.ModelInferRequest"

    def test_same_wire_format_as_tritonclient(self):
        """Every message, field (name, number, type, label) and method we declare is tritonclient's too."""
        theirs_pb2 = pytest.importorskip("tritonclient.grpc.service_pb2", reason="tritonclient (the dev extra) holds the reference protocol")
        from lcd.oip import inference_pb2

        ours, theirs = inference_pb2.DESCRIPTOR, theirs_pb2.DESCRIPTOR

        def fields(message):
            out = {}
            for f in message.fields:
                target = f.message_type.full_name if f.message_type is not None else None
                out[f.name] = (f.number, f.type, f.is_repeated, target)
            return out

        def walk(message):
            yield message
            for nested in message.nested_types:
                yield from walk(nested)

        checked = 0
        for top in ours.message_types_by_name.values():
            for message in walk(top):
                other = theirs.pool.FindMessageTypeByName(message.full_name)
                assert fields(message) == {k: v for k, v in fields(other).items() if k in fields(message)}, message.full_name
                assert set(fields(message)) <= set(fields(other))
                checked += 1
        assert checked >= 20
        service, other = ours.services_by_name["GRPCInferenceService"], theirs.services_by_name["GRPCInferenceService"]
        for m in service.methods:
            o = other.methods_by_name[m.name]
            assert (m.input_type.full_name, m.output_type.full_name) == (o.input_type.full_name, o.output_type.full_name)

"""LCDError and the client's copy of the server's error table."""

from __future__ import annotations

import pickle

import pytest

from lcd.client import LCDError
from lcd.client import errors as client_errors


class TestLCDError:
    def test_fields(self):
        err = LCDError(503, "UNAVAILABLE", "queue is full", retry_after=1.0)
        assert (err.status, err.code, err.message, err.retry_after) == (503, "UNAVAILABLE", "queue is full", 1.0)
        assert str(err) == "503 UNAVAILABLE: queue is full"

    def test_from_either_transport(self):
        assert LCDError.from_http(404, "unknown submap 'x'").code == "NOT_FOUND"
        assert LCDError.from_grpc("RESOURCE_EXHAUSTED", "too big").status == 413
        assert LCDError.from_http(400, "bad", code="INVALID_ARGUMENT").code == "INVALID_ARGUMENT"

    def test_retryable(self):
        assert LCDError.from_grpc("UNAVAILABLE", "x").retryable and LCDError.from_http(503, "x").retryable
        for status in (400, 404, 413, 429, 500, 504):
            assert not LCDError.from_http(status, "x").retryable

    def test_pickle(self):
        err = pickle.loads(pickle.dumps(LCDError(400, "INVALID_ARGUMENT", "bad shape", None)))
        assert (err.status, err.code, err.message) == (400, "INVALID_ARGUMENT", "bad shape")


class TestTable:
    def test_matches_the_servers_table(self):
        from lcd import errors as server_errors
        for cls in server_errors.ERRORS:
            assert client_errors.GRPC_TO_HTTP[cls.grpc_code] == cls.http_status, cls.__name__
        assert client_errors.HTTP_TO_GRPC == server_errors.HTTP_TO_GRPC
        for status in (400, 418, 500, 502, 599):
            assert client_errors.grpc_code_for_status(status) == server_errors.grpc_code_for_status(status)

    def test_every_grpc_code_has_a_status(self):
        grpc = pytest.importorskip("grpc")
        assert {c.name for c in grpc.StatusCode} == set(client_errors.GRPC_TO_HTTP)

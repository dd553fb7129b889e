"""The one error table shared by REST and gRPC."""

from __future__ import annotations

import grpc
import pytest

from lcd.errors import ERRORS, DeadlineExceeded, Internal, InvalidInput, NotFound, ServiceError, TooLarge, Unavailable, grpc_code_for_status


class TestTable:
    @pytest.mark.parametrize(
        "cls,status,code",
        [(InvalidInput, 400, "INVALID_ARGUMENT"), (NotFound, 404, "NOT_FOUND"), (TooLarge, 413, "RESOURCE_EXHAUSTED"),
         (Unavailable, 503, "UNAVAILABLE"), (DeadlineExceeded, 504, "DEADLINE_EXCEEDED"), (Internal, 500, "INTERNAL")],
    )
    def test_status_and_code(self, cls, status, code):
        err = cls("what was wrong")
        assert (err.http_status, err.grpc_code, err.message) == (status, code, "what was wrong")
        assert err.to_dict() == {"error": {"code": code, "message": "what was wrong"}}
        assert grpc_code_for_status(status) == code

    def test_codes_are_grpc_status_names(self):
        for cls in ERRORS:
            assert hasattr(grpc.StatusCode, cls.grpc_code)

    def test_invalid_input_is_a_value_error(self):
        assert issubclass(InvalidInput, ValueError) and issubclass(InvalidInput, ServiceError)
        assert str(NotFound("no submap 'x'")) == "no submap 'x'"

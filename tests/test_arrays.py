"""lcd.arrays: the NDArray JSON codec."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest

from lcd.arrays import DTYPES, ArrayFormatError, decode, dumps, encode, from_bytes


class TestDumps:
    """dumps: the JSON body with each array's base64 spliced in, the same document as json.dumps of encode()."""

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_same_document_as_json_dumps(self, dtype):
        x = np.array([[1, 2], [3, 4]], dtype=">u2").T.astype(dtype)  # a non-contiguous view
        body = {"patches": x, "empty": np.zeros((0, 3), np.float32), "text": 'a "quoted" \\ name', "n": 3, "none": None, "list": [0.5, 1]}
        expected = {k: encode(v) if isinstance(v, np.ndarray) else v for k, v in body.items()}
        assert json.loads(dumps(body)) == expected
        assert np.array_equal(decode(json.loads(dumps(body))["patches"]), x)

    def test_unsupported_dtype(self):
        with pytest.raises(ArrayFormatError, match="complex64"):
            dumps({"a": np.zeros(2, np.complex64)})


class TestEncode:
    @pytest.mark.parametrize("dtype", DTYPES)
    def test_round_trip(self, dtype):
        x = (np.arange(24).reshape(2, 3, 4) % 2).astype(dtype)
        payload = encode(x)
        assert payload["dtype"] == dtype and payload["shape"] == [2, 3, 4]
        y = decode(payload)
        assert y.dtype == x.dtype and np.array_equal(x, y)

    def test_little_endian_c_order(self):
        x = np.array([[1, 2], [3, 4]], dtype=">u2").T  # big-endian, Fortran-ordered view
        raw = base64.b64decode(encode(x)["b64"])
        assert raw == np.array([[1, 3], [2, 4]], "<u2").tobytes()

    def test_unsupported_dtype(self):
        with pytest.raises(ArrayFormatError, match="complex64"):
            encode(np.zeros(2, np.complex64))


class TestDecode:
    def test_nested_lists(self):
        x = decode([[1.5, 2.0], [3.0, 4.0]])
        assert x.shape == (2, 2) and x.dtype == np.float64

    def test_empty_shape(self):
        assert decode({"dtype": "float32", "shape": [0, 3], "b64": ""}).shape == (0, 3)

    @pytest.mark.parametrize(
        "payload,phrase",
        [
            ({"dtype": "float32", "shape": [2], "b64": "@@"}, "not valid base64"),
            ({"dtype": "float32", "shape": [2], "b64": base64.b64encode(b"\0" * 4).decode()}, "do not fit shape"),
            ({"dtype": "object", "shape": [1], "b64": ""}, "not supported"),
            ({"dtype": "float32", "shape": [-1], "b64": ""}, "non-negative"),
            ({"dtype": "float32", "shape": [1], "b64": "", "extra": 1}, "unknown fields"),
            ({"dtype": "float32", "shape": [1]}, "missing fields"),
            ([[1, 2], [3]], "rectangular"),
            ([["a"]], "numbers only"),
            ("text", "expected an NDArray"),
        ],
    )
    def test_exception_names_the_field(self, payload, phrase):
        with pytest.raises(ArrayFormatError, match=phrase) as err:
            decode(payload, "patches")
        assert str(err.value).startswith("patches")


class TestFromBytes:
    def test_native_byte_order(self):
        x = from_bytes(np.array([1.0, 2.0], "<f4").tobytes(), "float32", [2])
        assert x.dtype == np.float32 and x.dtype.isnative and x.tolist() == [1.0, 2.0]

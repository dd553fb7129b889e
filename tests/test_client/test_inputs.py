"""The SDK's input handling: its zlib PNG encoder, depth uploads, intrinsics, file inputs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lcd.client import inputs
from lcd.geometry import Intrinsics


def decode(data: bytes) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert image is not None, "OpenCV cannot read the PNG"
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if image.ndim == 3 else image


class TestEncodePng:
    @pytest.mark.parametrize("shape,dtype", [((7, 5, 3), np.uint8), ((4, 9), np.uint8), ((6, 3), np.uint16)])
    def test_lossless(self, shape, dtype):
        rng = np.random.default_rng(0)
        image = rng.integers(0, np.iinfo(dtype).max, shape, endpoint=True).astype(dtype)
        out = decode(inputs.encode_png(image))
        assert out.dtype == dtype and out.shape == shape
        np.testing.assert_array_equal(out, image)

    def test_non_contiguous(self):
        image = np.random.default_rng(1).integers(0, 255, (10, 12, 3), dtype=np.uint8)[::2, ::-1]
        np.testing.assert_array_equal(decode(inputs.encode_png(image)), image)

    def test_exception(self):
        with pytest.raises(ValueError, match=r"got \(4, 4, 4\) uint8"):
            inputs.encode_png(np.zeros((4, 4, 4), np.uint8))
        with pytest.raises(ValueError, match="float32"):
            inputs.encode_png(np.zeros((4, 4), np.float32))
        with pytest.raises(ValueError, match="non-empty"):
            inputs.encode_png(np.zeros((0, 4), np.uint8))


class TestDepthPng:
    def test_metres_become_millimetres(self):
        depth = np.array([[0.0, 1.2344], [2.5, np.nan]], np.float32)
        data, scale = inputs.depth_png(depth, None)
        assert scale == 1000.0
        np.testing.assert_array_equal(decode(data), [[0, 1234], [2500, 0]])  # NaN -> 0 (no depth)

    def test_raw_units_pass_through(self):
        raw = np.array([[0, 65535]], np.uint16)
        data, scale = inputs.depth_png(raw, 5000.0)
        assert scale == 5000.0 and decode(data).tolist() == [[0, 65535]]

    def test_exception(self):
        with pytest.raises(ValueError, match="16 bits"):
            inputs.depth_png(np.full((2, 2), 70.0, np.float32), None)  # 70 m in mm overflows


class TestIntrinsicsDict:
    def test_forms(self):
        want = {"fx": 500.0, "fy": 501.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480}
        assert inputs.intrinsics_dict(Intrinsics(500, 501, 319.5, 239.5, 640, 480)) == want
        assert inputs.intrinsics_dict(dict(want)) == want
        assert inputs.intrinsics_dict([500, 501, 319.5, 239.5, 640, 480]) == want
        # without a size the server uses the image's
        assert inputs.intrinsics_dict({"fx": 1, "fy": 2, "cx": 3, "cy": 4}) == {"fx": 1.0, "fy": 2.0, "cx": 3.0, "cy": 4.0}

    def test_exception(self):
        with pytest.raises(ValueError, match="missing"):
            inputs.intrinsics_dict({"fx": 1.0})
        with pytest.raises(TypeError):
            inputs.intrinsics_dict(3.0)


class TestReadBytes:
    def test_sources(self, tmp_path):
        (tmp_path / "x.bin").write_bytes(b"abc")
        assert inputs.read_bytes(b"abc", "x") == b"abc"
        assert inputs.read_bytes(tmp_path / "x.bin", "x") == b"abc" == inputs.read_bytes(str(tmp_path / "x.bin"), "x")
        assert inputs.read_bytes(np.zeros(3), "x") is None

    def test_exception(self):
        with pytest.raises(TypeError, match="image must be"):
            inputs.read_bytes(3, "image")

"""Tests for lcd.evaluation.common: the encoders of a real bundle, JSON, tables, plots."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lcd.evaluation.common import DEFAULT_BASELINE, load_encoders, format_table, plot_path, subsample_curve, write_json, write_plots


@pytest.fixture(scope="module")
def encoders():
    return load_encoders(DEFAULT_BASELINE, batch=4)


class TestLoadEncoders:
    def test_unit_descriptors(self, encoders):
        rng = np.random.default_rng(0)
        z2 = encoders.patches(rng.random((6, 64, 64, 3), dtype=np.float32))
        pts = np.concatenate([rng.uniform(-1, 1, (3, 1024, 3)), rng.random((3, 1024, 3))], axis=2).astype(np.float32)
        z3 = encoders.points(pts)
        assert z2.shape == (6, 256) and z3.shape == (3, 256)
        np.testing.assert_allclose(np.linalg.norm(z2, axis=1), 1.0, atol=1e-4)
        np.testing.assert_allclose(np.linalg.norm(z3, axis=1), 1.0, atol=1e-4)

    def test_batch_invariance(self, encoders):
        images = np.random.default_rng(1).random((7, 64, 64, 3), dtype=np.float32)
        whole = load_encoders(encoders.bundle, batch=64).patches(images)
        np.testing.assert_allclose(encoders.patches(images), whole, atol=1e-5)

    def test_exception(self, encoders):
        with pytest.raises(ValueError, match=r"\(N, 64, 64, 3\), got \(2, 32, 32, 3\)"):
            encoders.patches(np.zeros((2, 32, 32, 3), np.float32))
        with pytest.raises(ValueError, match="model.json"):
            load_encoders(Path("no-such-bundle"))


class TestWriteJson:
    def test_numpy_values(self, tmp_path):
        path = write_json(tmp_path / "a" / "r.json", {"x": np.float32(0.5), "y": np.arange(3), "p": Path("/q")})
        assert json.loads(path.read_text()) == {"x": 0.5, "y": [0, 1, 2], "p": "/q"}


class TestFormatTable:
    def test_cells(self):
        text = format_table(["method", "acc"], [["a", 0.12345], ["bb", None]])
        lines = text.splitlines()
        assert lines[0].split() == ["method", "acc"]
        assert lines[2].split() == ["a", "0.123"] and lines[3].split() == ["bb", "-"]
        assert len({len(line) for line in lines}) == 1


class TestSubsampleCurve:
    def test_keeps_ends(self):
        x, y = subsample_curve(np.arange(1000.0), np.arange(1000.0) * 2, points=11)
        assert len(x) == 11 and x[0] == 0 and x[-1] == 999 and y[-1] == 1998


class TestWritePlots:
    def test_next_to_the_json(self, tmp_path):
        assert plot_path(tmp_path / "tracking.json", "errors") == tmp_path / "tracking-errors.png"
        written = write_plots({tmp_path / "a.png": lambda p: p.write_bytes(b"png") and p})
        assert written == [tmp_path / "a.png"] and (tmp_path / "a.png").read_bytes() == b"png"

    def test_without_matplotlib_a_note(self, tmp_path, monkeypatch, capsys):
        import sys

        monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now raises ImportError
        assert write_plots({tmp_path / "r-errors.png": lambda p: 1 / 0}) == []
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "r-errors.png" in err and "pip install 'lcd-service[viewer]'" in err
        assert not (tmp_path / "r-errors.png").exists()

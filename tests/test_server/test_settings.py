"""Settings: LCD_* environment, CLI overrides, default bundle resolution."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from lcd.cli import build_parser
from lcd.server.settings import DEFAULT_MODEL, Settings, resolve_model_path


class TestSettings:
    def test_defaults(self, monkeypatch):
        for k in list(__import__("os").environ):
            if k.startswith("LCD_"):
                monkeypatch.delenv(k)
        s = Settings()
        assert (s.host, s.port, s.grpc_port, s.max_batch_size, s.max_queue_delay_ms) == ("127.0.0.1", 8000, 50051, 256, 2.0)
        assert s.grpc_max_receive_bytes == 64 * 2**20 and s.data_dir == Path("lcd-data")

    def test_environment(self, monkeypatch):
        monkeypatch.setenv("LCD_PORT", "9001")
        monkeypatch.setenv("LCD_MAX_QUEUE_DELAY_MS", "5")
        s = Settings()
        assert s.port == 9001 and s.max_queue_delay_s == pytest.approx(0.005)

    def test_flags_override_environment(self, monkeypatch):
        monkeypatch.setenv("LCD_PORT", "9001")
        monkeypatch.setenv("LCD_HOST", "0.0.0.0")
        args = build_parser().parse_args(["serve", "--port", "9002", "--data-dir", "/tmp/x"])
        s = Settings.from_overrides(host=args.host, port=args.port, grpc_port=args.grpc_port, model=args.model, data_dir=args.data_dir)
        assert (s.port, s.host, s.data_dir, s.grpc_port) == (9002, "0.0.0.0", Path("/tmp/x"), 50051)

    def test_bad_values_are_refused(self, monkeypatch):
        monkeypatch.setenv("LCD_MAX_BATCH_SIZE", "0")
        with pytest.raises(ValidationError, match="max_batch_size"):
            Settings()

    def test_per_graph_batch_sizes(self, monkeypatch):
        monkeypatch.setenv("LCD_MAX_BATCH_SIZES", '{"point_encoder": 4}')
        s = Settings()
        assert s.batch_size_for("point_encoder") == 4 and s.batch_size_for("patch_encoder") == 256
        with pytest.raises(ValidationError, match="max_batch_sizes"):
            Settings(max_batch_sizes={"pointnet": 4})

    def test_chunk_sizes_and_idle_dispatch(self, monkeypatch):
        assert Settings().dispatch_when_idle is True and Settings().chunk_sizes == {"point_encoder": 64, "point_decoder": 64}
        assert Settings().chunk_tune_s == 0.0  # fixed, measured chunks: no timing at start-up
        monkeypatch.setenv("LCD_CHUNK_SIZES", '{"point_encoder": 1}')
        monkeypatch.setenv("LCD_DISPATCH_WHEN_IDLE", "false")
        s = Settings()
        assert s.chunk_sizes == {"point_encoder": 1} and s.dispatch_when_idle is False
        with pytest.raises(ValidationError, match="chunk_sizes"):
            Settings(chunk_sizes={"point_encoder": 0})

    def test_localize_scales(self, monkeypatch):
        assert Settings().localize_scales == [0.7, 1.0, 1.4]
        monkeypatch.setenv("LCD_LOCALIZE_SCALES", "[1.0]")
        assert Settings().localize_scales == [1.0]
        for bad in ("[]", "[1.0, 1.0]", "[0.1]", "[1, 1.1, 1.2, 1.3, 1.4, 1.5]"):
            monkeypatch.setenv("LCD_LOCALIZE_SCALES", bad)
            with pytest.raises(ValidationError, match="localize_scales"):
                Settings()

    def test_search_patch_sides(self, monkeypatch):
        assert Settings().search_patch_px == [96, 192, 256]
        for value, sides in (("64", [64]), ("[64]", [64]), ("[96, 192]", [96, 192])):  # one number, as before, or a list
            monkeypatch.setenv("LCD_SEARCH_PATCH_PX", value)
            assert Settings().search_patch_px == sides
        for bad in ("[]", "[96, 96]", "[2]", "[8, 16, 32, 64, 128]", "[8192]"):
            monkeypatch.setenv("LCD_SEARCH_PATCH_PX", bad)
            with pytest.raises(ValidationError, match="search_patch_px"):
                Settings()

    def test_unknown_setting_is_refused(self):
        with pytest.raises(ValidationError):
            Settings(max_batch=3)


class TestResolveModelPath:
    def test_explicit_path_wins(self, tmp_path):
        assert resolve_model_path(tmp_path / "m") == tmp_path / "m"

    def test_default_found_from_the_working_directory(self, tmp_path, monkeypatch):
        (tmp_path / DEFAULT_MODEL).mkdir(parents=True)
        (tmp_path / DEFAULT_MODEL / "model.json").write_text("{}")
        monkeypatch.chdir(tmp_path)
        assert resolve_model_path(None) == tmp_path / DEFAULT_MODEL

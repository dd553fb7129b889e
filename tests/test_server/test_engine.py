"""Engine: onnxruntime sessions under the thread budget."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from lcd.bundle import load_bundle
from lcd.server.engine import Engine, EngineError, choose_providers, session_options
from lcd.server.settings import Settings


@pytest.fixture(scope="module")
def engine(bundle_dir):
    e = Engine(load_bundle(bundle_dir), Settings(threads=2, faiss_threads=1))
    yield e
    e.close()


class TestRun:
    @pytest.mark.parametrize("n", [1, 16, 33])
    def test_equals_onnxruntime(self, engine, reference, card, n):
        rng = np.random.default_rng(n)
        x = rng.random((n, card["num_points"], 6), dtype=np.float32)
        assert np.abs(engine.run("point_encoder", x) - reference("point_encoder", x)).max() <= 1e-5

    def test_arun_on_the_compute_thread(self, engine, card):
        x = np.zeros((2, card["descriptor_dim"]), np.float32)
        x[:, 0] = 1
        out = asyncio.run(engine.arun("patch_decoder", x))
        assert out.shape == (2, 64, 64, 3) and out.dtype == np.float32

    def test_wrong_shape(self, engine):
        with pytest.raises(ValueError, match=r"patch_encoder: expected a batch of shape \(N, 64, 64, 3\)"):
            engine.run("patch_encoder", np.zeros((1, 32, 32, 3), np.float32))


class TestChunking:
    def test_chunked_run_equals_onnxruntime(self, bundle_dir, reference, card):
        e = Engine(load_bundle(bundle_dir), Settings(threads=2, faiss_threads=1, chunk_sizes={"point_encoder": 4}))
        try:
            x = np.random.default_rng(7).random((11, card["num_points"], 6), dtype=np.float32)  # 4 + 4 + 3 rows
            assert e.chunk_sizes["point_encoder"] == 4
            assert np.abs(e.run("point_encoder", x) - reference("point_encoder", x)).max() <= 1e-5
        finally:
            e.close()

    def test_tune_picks_a_candidate_size_and_keeps_fixed_ones(self, bundle_dir):
        e = Engine(load_bundle(bundle_dir), Settings(threads=2, faiss_threads=1, chunk_sizes={"patch_decoder": 3}))
        try:
            chosen = e.tune_chunks(budget_s=0.2, sizes=(1, 2, 4), max_size=2)
            assert chosen["patch_decoder"] == 3
            assert all(chosen[g] in (1, 2) for g in ("patch_encoder", "point_encoder", "point_decoder"))
            assert e.chunk_sizes == chosen
        finally:
            e.close()

    def test_default_chunks_are_the_measured_settings(self, engine):
        """No timing at start-up: the 2D graphs run whole batches, the 3D ones chunks of 64 (the settings' measured defaults)."""
        assert engine.chunk_sizes == {"patch_encoder": 0, "patch_decoder": 0, "point_encoder": 64, "point_decoder": 64}


class TestThreadBudget:
    def test_workers_share_the_cores(self):
        for threads in (2, 4, 16):
            for workers in (1, 2):
                s = Settings(threads=threads, inference_workers=workers)
                assert s.ort_threads * workers <= threads and s.ort_threads >= 1
        assert Settings(threads=4, intra_op_threads=3).ort_threads == 3

    def test_two_workers_run_batches_at_once(self, bundle_dir, reference):
        import threading

        e = Engine(load_bundle(bundle_dir), Settings(threads=2, inference_workers=2))
        try:
            assert e.workers == 2 and e.threads == 1 and len(e.models) == 2
            x = np.random.default_rng(0).random((3, 64, 64, 3), dtype=np.float32)
            outs = [None, None]
            ts = [threading.Thread(target=lambda i=i: outs.__setitem__(i, e.run("patch_encoder", x))) for i in range(2)]
            for t in ts:
                t.start()
            for t in ts:
                t.join()
            for o in outs:
                np.testing.assert_allclose(o, reference("patch_encoder", x), atol=1e-5)
        finally:
            e.close()

    def test_session_options(self):
        so = session_options(3)
        assert so.intra_op_num_threads == 3 and so.inter_op_num_threads == 1
        assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"
        assert so.get_session_config_entry("session.inter_op.allow_spinning") == "0"

    def test_engine_uses_the_budget(self, engine):
        assert engine.threads == 2  # one worker: every core of the budget


class TestProviders:
    def test_cpu_and_auto(self):
        import onnxruntime as ort

        assert choose_providers("cpu") == ["CPUExecutionProvider"]
        expected = ["CUDAExecutionProvider", "CPUExecutionProvider"] if "CUDAExecutionProvider" in ort.get_available_providers() else ["CPUExecutionProvider"]
        assert choose_providers("auto") == expected

    def test_cuda_without_cuda_is_an_error(self):
        import onnxruntime as ort

        if "CUDAExecutionProvider" in ort.get_available_providers():
            pytest.skip("this onnxruntime has CUDA")
        with pytest.raises(EngineError, match="onnxruntime-gpu"):
            choose_providers("cuda")

"""Tests for lcd.training.quantize: an int8-encoder bundle of the untrained default, calibrated on synthetic pairs."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from lcd.cli import main as cli_main
from lcd.bundle import load_bundle
from lcd.evaluation.common import DEFAULT_BASELINE, load_encoders
from lcd.evaluation.bench import encoder_throughput
from lcd.training.quantize import QuantizeError, calibration_batches, quantize_bundle


@pytest.fixture(scope="module")
def int8(synthetic_h5, tmp_path_factory):
    return quantize_bundle(DEFAULT_BASELINE, [synthetic_h5], tmp_path_factory.mktemp("q") / "lcd-int8", count=32)


class TestQuantizeBundle:
    def test_loads_verified_with_int8_encoders_and_shared_decoders(self, int8):
        bundle = load_bundle(int8)  # sha256s checked
        src = load_bundle(DEFAULT_BASELINE)
        assert bundle.name == "lcd-int8" and bundle.card["quantization"]["source"] == src.name
        for graph in ("patch_decoder", "point_decoder"):
            assert bundle.graphs[graph].path == src.graphs[graph].path  # referenced, not copied
            assert not bundle.card["files"][graph]["path"].startswith("/")  # relative: the models/ folder can move
        for graph in ("patch_encoder", "point_encoder"):
            assert bundle.graphs[graph].path.parent == int8.resolve()
            assert bundle.graphs[graph].path.stat().st_size < 0.5 * src.graphs[graph].path.stat().st_size

    def test_descriptors_close_to_fp32(self, int8, synthetic_h5):
        with h5py.File(synthetic_h5) as h5:
            images, points = h5["images"][:32], h5["points"][:32]
        fp32, q = load_encoders(DEFAULT_BASELINE), load_encoders(int8)
        for a, b in ((fp32.patches(images), q.patches(images)), (fp32.points(points), q.points(points))):
            np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, atol=1e-4)
            assert np.mean(np.sum(a * b, axis=1)) > 0.9

    def test_first_convolution_stays_float_unless_asked(self, int8, synthetic_h5, tmp_path):
        """The default keeps each encoder's first Conv on float weights (an int8 one cost the release 23 points on TUM)."""
        import onnx

        def first_conv_weight_is_dequantized(path):
            graph = onnx.load(str(path)).graph
            producers = {o: n.op_type for n in graph.node for o in n.output}
            conv = next(n for n in graph.node if n.op_type == "Conv")
            return producers.get(conv.input[1]) == "DequantizeLinear"

        assert json.loads((int8 / "model.json").read_text())["quantization"]["first_layer"] == "fp32"
        for graph in ("patch_encoder", "point_encoder"):
            assert not first_conv_weight_is_dequantized(int8 / f"{graph}.int8.onnx")
        out = quantize_bundle(DEFAULT_BASELINE, [synthetic_h5], tmp_path / "all", count=16, first_layer_float=False, calibrate="percentile")
        card = json.loads((out / "model.json").read_text())["quantization"]
        assert card["first_layer"] == "int8" and card["calibration"]["method"] == "percentile" and "percentile" in card["method"]
        for graph in ("patch_encoder", "point_encoder"):
            assert first_conv_weight_is_dequantized(out / f"{graph}.int8.onnx")
        load_bundle(out)  # sha256s resolve
        with pytest.raises(QuantizeError, match="calibrate must be one of"):
            quantize_bundle(DEFAULT_BASELINE, [synthetic_h5], tmp_path / "x", calibrate="entropy")

    def test_uint8_activations_qoperator_per_encoder(self, synthetic_h5, tmp_path):
        """uint8 activations in QOperator form for the point encoder, the default for the patch encoder: the graph ops say so."""
        import onnx

        out = quantize_bundle(DEFAULT_BASELINE, [synthetic_h5], tmp_path / "mixed", count=16, activations={"patch_encoder": "int8", "point_encoder": "uint8"},
                              form={"patch_encoder": "qdq", "point_encoder": "qoperator"})  # fmt: skip
        card = json.loads((out / "model.json").read_text())["quantization"]["encoders"]
        assert card == {"patch_encoder": {"form": "qdq", "activations": "int8", "weights": "int8"}, "point_encoder": {"form": "qoperator", "activations": "uint8", "weights": "int8"}}
        point_ops = {n.op_type for n in onnx.load(str(out / "point_encoder.int8.onnx")).graph.node}
        patch_ops = {n.op_type for n in onnx.load(str(out / "patch_encoder.int8.onnx")).graph.node}
        assert {"QLinearConv", "QLinearMatMul"} & point_ops and "DequantizeLinear" in patch_ops and "QLinearConv" not in patch_ops
        with h5py.File(synthetic_h5) as h5:
            points = h5["points"][:16]
        a, b = load_encoders(DEFAULT_BASELINE).points(points), load_encoders(out).points(points)
        assert np.mean(np.sum(a * b, axis=1)) > 0.9
        with pytest.raises(QuantizeError, match="activations must be one of"):
            quantize_bundle(DEFAULT_BASELINE, [synthetic_h5], tmp_path / "x", activations="int4")

    def test_one_encoder_left_in_float(self, synthetic_h5, tmp_path):
        """activations fp32 for the point encoder: the source's float graph, referenced like the decoders."""
        cli_main(["quantize", "--model", str(DEFAULT_BASELINE), "--calibration", str(synthetic_h5), "--out", str(tmp_path / "p"), "--count", "8",
                  "--activations", "int8", "fp32"])  # fmt: skip
        bundle, src = load_bundle(tmp_path / "p"), load_bundle(DEFAULT_BASELINE)
        assert bundle.graphs["point_encoder"].path == src.graphs["point_encoder"].path and not (tmp_path / "p" / "point_encoder.int8.onnx").exists()
        assert bundle.graphs["patch_encoder"].path.name == "patch_encoder.int8.onnx"
        assert bundle.card["quantization"]["encoders"]["point_encoder"] == {"form": None, "activations": "fp32", "weights": "fp32"}
        with pytest.raises(QuantizeError, match="quantizes nothing"):
            quantize_bundle(DEFAULT_BASELINE, [synthetic_h5], tmp_path / "none", activations="fp32")

    def test_the_source_vocabulary_comes_along(self, synthetic_h5, tmp_path):
        """A source bundle's VLAD vocabulary is referenced by a relative path, so the int8 bundle searches submaps with the same words."""
        import shutil

        from lcd.vocabulary import write_vocabulary

        src = tmp_path / "models" / "src"
        shutil.copytree(DEFAULT_BASELINE, src)
        centers = np.random.default_rng(0).standard_normal((8, load_bundle(src).descriptor_dim)).astype(np.float32)
        write_vocabulary(src, centers, {"words": 8, "domains": "points"})
        out = quantize_bundle(src, [synthetic_h5], tmp_path / "models" / "q", count=8, activations={"patch_encoder": "int8", "point_encoder": "fp32"})
        assert json.loads((out / "model.json").read_text())["vocabulary"]["path"] == "../src/vocabulary.npy"
        np.testing.assert_array_equal(load_bundle(out).vocabulary, centers)

    def test_cli(self, synthetic_h5, tmp_path, capsys):
        cli_main(["quantize", "--model", str(DEFAULT_BASELINE), "--calibration", str(synthetic_h5), "--out", str(tmp_path / "m"), "--count", "8"])
        assert "wrote" in capsys.readouterr().out
        assert json.loads((tmp_path / "m" / "model.json").read_text())["quantization"]["calibration"]["rows_per_encoder"] == 8

    def test_exception(self, tmp_path):
        bad = tmp_path / "bad.h5"
        with h5py.File(bad, "w") as h5:
            h5.create_dataset("other", data=np.zeros(3))
        with pytest.raises(QuantizeError, match="no 'images' dataset"):
            quantize_bundle(DEFAULT_BASELINE, [bad], tmp_path / "out")
        with pytest.raises(QuantizeError, match="at least one calibration"):
            quantize_bundle(DEFAULT_BASELINE, [], tmp_path / "out")
        with pytest.raises(SystemExit, match="lcd quantize: .*no 'images' dataset"):
            cli_main(["quantize", "--model", str(DEFAULT_BASELINE), "--calibration", str(bad), "--out", str(tmp_path / "o")])


class TestCalibrationBatches:
    def test_seeded_subset_in_batches(self, synthetic_h5):
        a = calibration_batches([synthetic_h5, synthetic_h5], "points", 40, batch=16, seed=1)
        b = calibration_batches([synthetic_h5, synthetic_h5], "points", 40, batch=16, seed=1)
        assert [len(x) for x in a] == [16, 16, 8] and all(np.array_equal(x, y) for x, y in zip(a, b))
        assert a[0].shape[1:] == (1024, 6) and a[0].dtype == np.float32


class TestEncoderThroughput:
    def test_positive_rates(self):
        rates = encoder_throughput(DEFAULT_BASELINE, batch=4, repeats=1)
        assert set(rates) == {"patch_encoder", "point_encoder"} and min(rates.values()) > 0

    def test_cli(self, capsys):
        cli_main(["bench", "encoders", "--model", str(DEFAULT_BASELINE), "--batch", "2", "--repeats", "1"])
        assert "lcd-d256-untrained" in capsys.readouterr().out

"""Bundle loading: model.json schema and sha256 checks."""

from __future__ import annotations

import json
import shutil

import pytest

from lcd.bundle import GRAPHS, BundleError, load_bundle


@pytest.fixture()
def copy(bundle_dir, tmp_path):
    dst = tmp_path / "bundle"
    shutil.copytree(bundle_dir, dst)
    return dst


class TestLoadBundle:
    def test_smoke(self, bundle_dir, card):
        b = load_bundle(bundle_dir)
        assert set(b.graphs) == set(GRAPHS) and b.descriptor_dim == card["descriptor_dim"] and b.name == card["name"]
        assert all(g.path.is_file() for g in b.graphs.values())

    def test_sha256_mismatch_names_the_file(self, copy):
        with open(copy / "point_encoder.onnx", "ab") as f:
            f.write(b"\0")
        with pytest.raises(BundleError, match="point_encoder: sha256"):
            load_bundle(copy)

    def test_missing_folder_hints_at_the_default(self, tmp_path):
        with pytest.raises(BundleError, match="--model PATH"):
            load_bundle(tmp_path / "nowhere")

    def test_missing_graph_file(self, copy):
        (copy / "patch_decoder.onnx").unlink()
        with pytest.raises(BundleError, match="patch_decoder: file .* is missing"):
            load_bundle(copy)

    @pytest.mark.parametrize("field,value,phrase", [("format", "other/9", "format"), ("descriptor_dim", 0, "descriptor_dim"), ("files", [], "'files'")])
    def test_bad_card(self, copy, field, value, phrase):
        card = json.loads((copy / "model.json").read_text())
        card[field] = value
        (copy / "model.json").write_text(json.dumps(card))
        with pytest.raises(BundleError, match=phrase):
            load_bundle(copy)

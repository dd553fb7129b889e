"""The bundle's VLAD vocabulary: fitted on both domains, listed and sha256-checked, used by the stores.

Real h5 pairs (the synthetic session h5), the real ONNX encoders of the test bundle,
real files; a real ``lcd serve`` on a bundle with a vocabulary.
"""

from __future__ import annotations

import json
import shutil
import sys

import numpy as np
import pytest

from lcd.bundle import BundleError, load_bundle
from lcd.cli import main as cli
from lcd.server.submaps import FolderStore, StoreError
from lcd.vocabulary import VocabularyError, fit_vocabulary, sample_pairs, write_vocabulary
from lcd.vlad import fit_dictionary


@pytest.fixture
def bundle(bundle_dir, tmp_path):
    """A writable copy of the test bundle."""
    return shutil.copytree(bundle_dir, tmp_path / "bundle")


class TestFit:
    def test_both_domains_deterministic(self, bundle, synthetic_h5, reference):
        a, info = fit_vocabulary(bundle, [synthetic_h5], words=8, rows=40, seed=3)
        b, _ = fit_vocabulary(bundle, [synthetic_h5], words=8, rows=40, seed=3)
        np.testing.assert_array_equal(a, b)
        assert a.shape == (8, json.loads((bundle / "model.json").read_text())["descriptor_dim"]) and a.dtype == np.float32
        assert info == {"words": 8, "domains": "both", "rows": 40, "descriptors": 80, "seed": 3, "fitted_on": [synthetic_h5.name]}
        # the same k-means on the same 2D + 3D descriptors, computed here with onnxruntime directly
        images, points = sample_pairs([synthetic_h5], 40, 3)
        x = np.concatenate([reference("patch_encoder", images), reference("point_encoder", points)])
        np.testing.assert_allclose(a, fit_dictionary(x, 8, 3), atol=1e-5)

    def test_points_only_and_errors(self, bundle, synthetic_h5):
        _, info = fit_vocabulary(bundle, [synthetic_h5], words=4, domains="points", rows=20)
        assert info["descriptors"] == 20
        with pytest.raises(VocabularyError, match="domains"):
            fit_vocabulary(bundle, [synthetic_h5], domains="audio")
        with pytest.raises(VocabularyError, match="cannot fit"):
            fit_vocabulary(bundle, [synthetic_h5], words=100, domains="points", rows=20)


class TestBundle:
    def test_listed_and_checked(self, bundle, synthetic_h5):
        centers, info = fit_vocabulary(bundle, [synthetic_h5], words=8, rows=40)
        write_vocabulary(bundle, centers, info)
        card = json.loads((bundle / "model.json").read_text())
        assert card["vocabulary"]["path"] == "vocabulary.npy" and len(card["vocabulary"]["sha256"]) == 64 and card["vocabulary"]["words"] == 8
        np.testing.assert_array_equal(load_bundle(bundle).vocabulary, centers)
        for name in ("model.json", "vocabulary.npy"):  # readable by others, as a plain open() makes it (not mkstemp's 0600)
            assert (bundle / name).stat().st_mode & 0o044 == 0o044, oct((bundle / name).stat().st_mode)
        np.save(bundle / "vocabulary.npy", centers + 1)  # replaced behind model.json's back
        with pytest.raises(BundleError, match="sha256"):
            load_bundle(bundle).vocabulary

    def test_cli(self, bundle, synthetic_h5, capsys):
        cli(["export", "vocabulary", "--model", str(bundle), "--data", str(synthetic_h5), "--words", "8", "--rows", "40", "--seed", "1"])
        assert "8 words fitted on 80 descriptors" in capsys.readouterr().out
        assert load_bundle(bundle).vocabulary.shape[0] == 8

    def test_cli_without_h5py_names_the_extra(self, bundle, synthetic_h5, monkeypatch):
        # the service image has no h5py (the data extra): the command says what to install, no traceback
        monkeypatch.setitem(sys.modules, "h5py", None)
        with pytest.raises(SystemExit) as exc:
            cli(["export", "vocabulary", "--model", str(bundle), "--data", str(synthetic_h5), "--words", "8", "--rows", "40"])
        assert str(exc.value) == "lcd export vocabulary: needs h5py, from the data extra: pip install 'lcd-service[data]'"
        assert load_bundle(bundle).vocabulary is None  # nothing written

    def test_a_bundle_without_one(self, bundle_dir):
        assert load_bundle(bundle_dir).vocabulary is None


class TestStores:
    def test_a_store_refuses_another_dictionary(self, tmp_path):
        rng = np.random.default_rng(0)
        one, other = (rng.standard_normal((8, 16)).astype(np.float32) for _ in range(2))
        model = {"model": "m", "point_encoder_sha256": "abc"}
        store = FolderStore(tmp_path / "a", 16, model, vocabulary=one)
        desc = rng.standard_normal((3, 16)).astype(np.float32)  # fewer than 8: fine, the dictionary is given
        store.add("room", desc, np.zeros((3, 3), np.float32), {}, 3)
        np.testing.assert_array_equal(store.centers, one)
        FolderStore(tmp_path / "a", 16, model, vocabulary=one)  # the same vocabulary opens it
        with pytest.raises(StoreError, match="another model, vocabulary"):
            FolderStore(tmp_path / "a", 16, model, vocabulary=other)
        first = FolderStore(tmp_path / "b", 16, model, clusters=8)  # a store that fitted its own dictionary
        first.add("room", rng.standard_normal((20, 16)).astype(np.float32), np.zeros((20, 3), np.float32), {}, 20)
        with pytest.raises(StoreError, match="another model, vocabulary"):
            FolderStore(tmp_path / "b", 16, model, vocabulary=one)

    @pytest.mark.slow
    def test_the_service_uses_the_bundle_vocabulary(self, bundle, synthetic_h5, clouds_for_vocabulary, tmp_path):
        import httpx

        from lcd import arrays
        from lcdtest.servers import ServerProcess

        centers, info = fit_vocabulary(bundle, [synthetic_h5], words=8, rows=40)
        write_vocabulary(bundle, centers, info)
        srv = ServerProcess(bundle, tmp_path / "data", tmp_path / "serve.log", {"LCD_CHUNK_TUNE_S": "0", "LCD_SUBMAP_VOXEL_SIZE": "0.3"}).wait_ready()
        try:
            r = httpx.post(srv.url + "/submaps", json={"id": "small", "cloud": arrays.encode(clouds_for_vocabulary)}, timeout=120)
            assert r.status_code == 200, r.text
        finally:
            assert srv.stop() == 0
        meta = json.loads((tmp_path / "data" / "store.json").read_text())
        assert meta["clusters"] == 8 and meta["vocabulary_sha256"] and not (tmp_path / "data" / "dictionary.npy").exists()


@pytest.fixture
def clouds_for_vocabulary(synthetic_scene):
    """A small cloud (fewer voxel keypoints than 64 words would need without a vocabulary)."""
    from lcd.patches import cloud_from_frame

    cloud = cloud_from_frame(synthetic_scene.frame(0), stride=4)
    centre = cloud[len(cloud) // 2, :3]
    return np.ascontiguousarray(cloud[np.linalg.norm(cloud[:, :3] - centre, axis=1) < 0.6])

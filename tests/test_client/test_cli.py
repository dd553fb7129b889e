"""The client commands of ``lcd`` (describe, match, submaps) against a real server."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from lcd.cli import main

from lcdtest.helpers import crop, image_patches, point_patches


@pytest.fixture(params=["http", "grpc"])
def server_url(request, server):
    return server.url if request.param == "http" else f"grpc://127.0.0.1:{server.grpc_port}"


def run(capsys, *argv) -> dict | list:
    main([str(a) for a in argv])
    return json.loads(capsys.readouterr().out)


class TestDescribe:
    def test_image_keypoints(self, capsys, tmp_path, scene, server_url, http_client):
        color = scene.frame(0).color
        cv2.imwrite(str(tmp_path / "scene.png"), cv2.cvtColor(color, cv2.COLOR_RGB2BGR))
        kp = [[40.0, 30.0], [90.0, 70.0], [1.0, 1.0]]
        (tmp_path / "kp.json").write_text(json.dumps(kp))
        out = run(capsys, "describe", tmp_path / "scene.png", "--keypoints", tmp_path / "kp.json", "--patch-size", 24,
                  "--server", server_url, "--out", tmp_path / "d.npz")
        assert out["valid"] == 2 and out["descriptors"][0] == 3
        saved = np.load(tmp_path / "d.npz")
        want, valid = http_client.describe_image(image=color, keypoints=np.array(kp, np.float32), patch_size=24)
        np.testing.assert_array_equal(saved["valid"], valid)
        np.testing.assert_allclose(saved["descriptors"], want, atol=1e-5)

    def test_patches_npy(self, capsys, tmp_path, server_url, reference):
        np.save(tmp_path / "img.npy", image_patches(3))
        np.save(tmp_path / "pts.npy", point_patches(2))
        assert run(capsys, "describe", tmp_path / "img.npy", "--server", server_url, "--out", tmp_path / "di.npy")["descriptors"][0] == 3
        run(capsys, "describe", tmp_path / "pts.npy", "--server", server_url, "--out", tmp_path / "dp.npy")
        np.testing.assert_allclose(np.load(tmp_path / "dp.npy"), reference("point_encoder", point_patches(2)), atol=1e-5)

    def test_cloud_voxels(self, capsys, tmp_path, clouds, server_url):
        np.save(tmp_path / "cloud.npy", crop(clouds[1], 0.6))
        out = run(capsys, "describe", tmp_path / "cloud.npy", "--voxel-size", 0.3, "--server", server_url)
        assert out["keypoints"] == out["descriptors"][0] > 0

    def test_exception(self, capsys, tmp_path, server_url):
        np.save(tmp_path / "bad.npy", np.zeros((2, 10, 6), np.float32))
        with pytest.raises(SystemExit) as info:
            main(["describe", str(tmp_path / "bad.npy"), "--server", server_url])
        assert info.value.code == 1
        assert "400 INVALID_ARGUMENT" in capsys.readouterr().err


class TestMatch:
    def test_smoke(self, capsys, tmp_path, server_url):
        a = np.eye(5, dtype=np.float32)
        np.save(tmp_path / "a.npy", a)
        np.save(tmp_path / "b.npy", a[::-1].copy())
        out = run(capsys, "match", tmp_path / "a.npy", tmp_path / "b.npy", "--server", server_url)
        assert out["count"] == 5 and sorted(out["matches"]) == [[i, 4 - i] for i in range(5)]


class TestSubmaps:
    def test_lifecycle(self, capsys, tmp_path, clouds, scene, server_url, request):
        sid = f"cli-{request.node.callspec.id}"
        np.save(tmp_path / "cloud.npy", crop(clouds[3], 1.0))
        np.save(tmp_path / "query.npy", scene.frame(3).color)
        added = run(capsys, "submaps", "add", sid, tmp_path / "cloud.npy", "--metadata", '{"floor": 2}', "--server", server_url)
        assert added["id"] == sid and added["metadata"] == {"floor": 2}
        assert sid in {s["id"] for s in run(capsys, "submaps", "list", "--server", server_url)}
        assert run(capsys, "submaps", "get", sid, "--server", server_url)["num_descriptors"] == added["num_descriptors"]
        hits = run(capsys, "submaps", "search", tmp_path / "query.npy", "--k", 50, "--server", server_url)
        assert sid in {h["id"] for h in hits}
        assert run(capsys, "submaps", "delete", sid, "--server", server_url) == {"id": sid, "deleted": True}
        with pytest.raises(SystemExit):
            main(["submaps", "get", sid, "--server", server_url])
        assert "404 NOT_FOUND" in capsys.readouterr().err

"""REST API of a real ``lcd serve`` (subprocess, loopback), checked against onnxruntime run directly."""

from __future__ import annotations

import base64
import json
from concurrent.futures import ThreadPoolExecutor

import cv2
import httpx
import numpy as np
import pytest

from lcd import arrays
from lcd.matching import match_descriptors
from lcd.patches import CloudPatcher, image_patches, voxel_keypoints

enc = arrays.encode
dec = arrays.decode
TOL = 1e-5


def png(image: np.ndarray) -> bytes:
    """RGB (H, W, 3) uint8 or (H, W) uint16 -> PNG bytes."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", image)
    assert ok
    return buf.tobytes()


def ok_json(response: httpx.Response) -> dict:
    assert response.status_code == 200, response.text
    return response.json()


def metric(client: httpx.Client, name: str, **labels) -> float:
    """Value of one Prometheus sample (0 when absent)."""
    want = ",".join(f'{k}="{v}"' for k, v in sorted(labels.items()))
    for line in client.get("/metrics").text.splitlines():
        if line.startswith("#"):
            continue
        key, _, value = line.rpartition(" ")
        series, _, rest = key.partition("{")
        if series == name and ",".join(sorted(rest.rstrip("}").split(","))) == want:
            return float(value)
    return 0.0


def rand_image_patches(rng, n: int) -> np.ndarray:
    return rng.random((n, 64, 64, 3), dtype=np.float32)


def rand_point_patches(rng, n: int, num_points: int = 1024) -> np.ndarray:
    x = rng.uniform(-1, 1, (n, num_points, 6)).astype(np.float32)
    x[..., 3:] = (x[..., 3:] + 1) / 2
    return x


class TestHealth:
    def test_healthz(self, client):
        assert ok_json(client.get("/healthz")) == {"status": "ok"}

    def test_readyz(self, client, card):
        body = ok_json(client.get("/readyz"))
        assert body["ready"] is True and body["model"] == card["name"]

    def test_models_is_the_card(self, client, card):
        assert ok_json(client.get("/models")) == card

    def test_docs_and_openapi_list_every_path(self, client):
        assert client.get("/docs").status_code == 200
        paths = ok_json(client.get("/openapi.json"))["paths"]
        for p in ["/describe/image", "/describe/points", "/match", "/reconstruct", "/submaps", "/submaps/{submap_id}", "/submaps/search", "/healthz", "/readyz", "/metrics", "/models"]:
            assert p in paths, p
        assert "multipart/form-data" in paths["/describe/image"]["post"]["requestBody"]["content"]

    def test_metrics_exposition(self, client):
        client.get("/healthz")
        text = client.get("/metrics").text
        for name in ["lcd_http_requests_total", "lcd_inference_count_total", "lcd_inference_exec_count_total", "lcd_queue_duration_seconds_bucket",
                     "lcd_compute_duration_seconds_bucket", "lcd_queue_depth", "lcd_rejected_requests_total", "lcd_ready 1.0"]:
            assert name in text, name
        assert metric(client, "lcd_http_requests_total", route="/healthz", method="GET", status="200") >= 1


class TestDescribeImage:
    def test_float_patches_equal_onnxruntime(self, client, reference, card):
        x = rand_image_patches(np.random.default_rng(1), 5)
        body = ok_json(client.post("/describe/image", json={"patches": enc(x)}))
        d = dec(body["descriptors"])
        assert body["model"] == card["name"] and d.dtype == np.float32 and d.shape == (5, card["descriptor_dim"])
        assert np.abs(d - reference("patch_encoder", x)).max() <= TOL
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-4)
        assert "valid" not in body

    def test_uint8_patches_are_scaled(self, client, reference):
        x = np.random.default_rng(2).integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)
        d = dec(ok_json(client.post("/describe/image", json={"patches": enc(x)}))["descriptors"])
        assert np.abs(d - reference("patch_encoder", x.astype(np.float32) / 255)).max() <= TOL

    def test_multipart_image_with_patch_size(self, client, reference, scene):
        image = scene.colors[0]
        kp = np.array([[40.0, 30.0], [80.5, 60.2], [2.0, 2.0], [120.0, 90.0]])
        files = {"image": ("f.png", png(image), "image/png")}
        body = ok_json(client.post("/describe/image", files=files, data={"keypoints": json.dumps(kp.tolist()), "patch_size": "32"}))
        patches, valid = image_patches(image, kp.astype(np.float32), patch_size_px=32)
        assert body["valid"] == valid.tolist() and valid.tolist() == [True, True, False, True]
        d = dec(body["descriptors"])
        assert np.abs(d[valid] - reference("patch_encoder", patches[valid])).max() <= TOL
        assert not d[~valid].any()

    def test_multipart_image_with_depth(self, client, reference, scene):
        image, depth = scene.colors[1], scene.depths[1]
        raw = np.round(depth * 1000).astype(np.uint16)
        intr = scene.intrinsics
        kp = np.array([[80.0, 60.0], [40.0, 70.0], [1.0, 60.0]], np.float32)
        files = {"image": ("c.png", png(image), "image/png"), "depth": ("d.png", png(raw), "image/png")}
        data = {"keypoints": json.dumps(kp.tolist()), "intrinsics": json.dumps({"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy}), "depth_scale": "1000"}
        body = ok_json(client.post("/describe/image", files=files, data=data))
        metres = raw.astype(np.float32) / np.float32(1000)
        z = metres[np.round(kp[:, 1]).astype(int), np.round(kp[:, 0]).astype(int)]
        patches, valid = image_patches(image, kp, z, intr)
        assert body["valid"] == valid.tolist() and valid[:2].all() and not valid[2]
        assert np.abs(dec(body["descriptors"])[valid] - reference("patch_encoder", patches[valid])).max() <= TOL

    def test_json_image_array(self, client, reference, scene):
        image = scene.colors[2]
        kp = np.array([[50.0, 50.0], [100.0, 40.0]], np.float32)
        body = ok_json(client.post("/describe/image", json={"image": enc(image), "keypoints": enc(kp), "patch_size": 48}))
        patches, valid = image_patches(image, kp, patch_size_px=48)
        assert np.abs(dec(body["descriptors"]) - reference("patch_encoder", patches)).max() <= TOL and all(body["valid"])


class TestDescribePoints:
    def test_patches_equal_onnxruntime(self, client, reference, card):
        x = rand_point_patches(np.random.default_rng(3), 7, card["num_points"])
        d = dec(ok_json(client.post("/describe/points", json={"patches": enc(x)}))["descriptors"])
        assert d.shape == (7, card["descriptor_dim"]) and np.abs(d - reference("point_encoder", x)).max() <= TOL

    def test_cloud_with_keypoints(self, client, reference, clouds):
        cloud = clouds[0]
        kp = cloud[::997, :3].astype(np.float32)
        body = ok_json(client.post("/describe/points", json={"cloud": enc(cloud), "keypoints": enc(kp)}))
        patches, valid = CloudPatcher(cloud).patches(kp.astype(np.float64), np.random.default_rng(0))
        assert valid.any()
        np.testing.assert_array_equal(dec(body["keypoints"]), kp[valid])
        assert np.abs(dec(body["descriptors"]) - reference("point_encoder", patches[valid])).max() <= TOL

    def test_cloud_with_voxel_size(self, client, clouds):
        cloud = clouds[1]
        body = ok_json(client.post("/describe/points", json={"cloud": enc(cloud), "voxel_size": 0.3}))
        used = dec(body["keypoints"])
        grid = voxel_keypoints(cloud, 0.3).astype(np.float32)
        _, valid = CloudPatcher(cloud).patches(grid.astype(np.float64), np.random.default_rng(0))
        np.testing.assert_array_equal(used, grid[valid])
        assert dec(body["descriptors"]).shape[0] == len(used) > 0

    @pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian"])
    def test_ply_upload_equals_json(self, client, clouds, fmt):
        cloud = clouds[2][::3]
        rgb8 = np.round(cloud[:, 3:] * 255).astype(np.uint8)
        header = f"ply\nformat {fmt} 1.0\nelement vertex {len(cloud)}\nproperty float x\nproperty float y\nproperty float z\n" \
                 "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
        if fmt == "ascii":
            rows = "".join(f"{x!r} {y!r} {z!r} {r} {g} {b}\n" for (x, y, z), (r, g, b) in zip(cloud[:, :3].tolist(), rgb8.tolist()))
            data = header.encode() + rows.encode()
        else:
            rec = np.zeros(len(cloud), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
            rec["x"], rec["y"], rec["z"] = cloud[:, 0], cloud[:, 1], cloud[:, 2]
            rec["r"], rec["g"], rec["b"] = rgb8.T
            data = header.encode() + rec.tobytes()
        kp = cloud[::50, :3]
        via_ply = ok_json(client.post("/describe/points", files={"cloud": ("c.ply", data)}, data={"keypoints": json.dumps(kp.tolist())}))
        same = np.concatenate([cloud[:, :3], rgb8.astype(np.float32) / np.float32(255)], axis=1).astype(np.float32)
        via_json = ok_json(client.post("/describe/points", json={"cloud": enc(same), "keypoints": enc(kp.astype(np.float32))}))
        assert np.abs(dec(via_ply["descriptors"]) - dec(via_json["descriptors"])).max() <= TOL


class TestBatchingOverHTTP:
    def test_concurrent_mixed_sizes_keep_order(self, client, server, reference, card):
        """Requests of 1..150 patches at once (batches of 64: large ones split): each caller gets exactly its rows."""
        rng = np.random.default_rng(4)
        sizes = [1, 3, 17, 64, 150, 2, 100, 5]
        # large image requests as uint8 (4x smaller bodies): both dtypes go through one batcher
        jobs = [("patch_encoder", "/describe/image", rand_image_patches(rng, n) if n < 100 else rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8)) for n in sizes]
        point_sizes = [1, 3, 17, 70, 5]
        jobs += [("point_encoder", "/describe/points", rand_point_patches(rng, n, card["num_points"])) for n in point_sizes]
        before = {m: metric(client, "lcd_inference_count_total", model=m) for m in ("patch_encoder", "point_encoder")}

        def call(job):
            _, path, x = job
            with httpx.Client(base_url=server.url, timeout=120) as c:
                return dec(ok_json(c.post(path, json={"patches": enc(x)}))["descriptors"])

        with ThreadPoolExecutor(len(jobs)) as pool:
            results = list(pool.map(call, jobs))
        for (graph, _, x), d in zip(jobs, results):
            assert d.shape == (len(x), card["descriptor_dim"])
            ref = reference(graph, x.astype(np.float32) / 255 if x.dtype == np.uint8 else x)
            assert np.abs(d - ref).max() <= TOL
        # every patch sent was run exactly once
        assert metric(client, "lcd_inference_count_total", model="patch_encoder") - before["patch_encoder"] == sum(sizes)
        assert metric(client, "lcd_inference_count_total", model="point_encoder") - before["point_encoder"] == sum(point_sizes)


class TestMatch:
    def test_equals_library(self, client):
        rng = np.random.default_rng(5)
        a = rng.standard_normal((40, 16)).astype(np.float32)
        b = np.concatenate([a[:25] + 0.05 * rng.standard_normal((25, 16)), rng.standard_normal((10, 16))]).astype(np.float32)
        for opts in ({}, {"mutual": False}, {"ratio": 0.8}, {"max_distance": 0.5}):
            body = ok_json(client.post("/match", json={"a": enc(a), "b": enc(b), **opts}))
            m, dist = match_descriptors(a, b, **opts)
            assert body["matches"] == m.tolist()
            np.testing.assert_allclose(body["distances"], dist, atol=1e-6)
        body = ok_json(client.post("/match", json={"a": enc(a), "b": enc(b)}))
        assert [[i, i] for i in range(25)] == [p for p in body["matches"] if p[0] < 25]

    def test_nested_lists(self, client):
        assert ok_json(client.post("/match", json={"a": [[1.0, 0.0]], "b": [[0.0, 1.0], [0.9, 0.1]]}))["matches"] == [[0, 1]]


class TestReconstruct:
    @pytest.mark.parametrize("domain,graph", [("image", "patch_decoder"), ("points", "point_decoder")])
    def test_equals_onnxruntime(self, client, reference, card, domain, graph):
        d = np.random.default_rng(6).standard_normal((3, card["descriptor_dim"])).astype(np.float32)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        out = dec(ok_json(client.post("/reconstruct", json={"descriptors": enc(d), "domain": domain}))["patches"])
        shape = (3, 64, 64, 3) if domain == "image" else (3, card["num_points"], 6)
        assert out.shape == shape and np.abs(out - reference(graph, d)).max() <= TOL


class TestSubmaps:
    def test_add_get_list_search_delete(self, client, clouds, scene):
        for i, sid in ((0, "room-a"), (3, "room-b")):
            rec = ok_json(client.post("/submaps", json={"id": sid, "cloud": enc(clouds[i]), "metadata": {"frame": i}}))
            assert rec["id"] == sid and rec["metadata"] == {"frame": i} and rec["num_points"] == len(clouds[i]) and rec["num_descriptors"] > 0
        assert ok_json(client.get("/submaps/room-a"))["metadata"] == {"frame": 0}
        listing = ok_json(client.get("/submaps"))
        ids = [s["id"] for s in listing["submaps"]]
        assert {"room-a", "room-b"} <= set(ids)
        assert listing["index"]["kind"] == "flat" and listing["index"]["size"] == len(ids)  # exact search while small
        assert listing["index"]["threshold"] == 100_000

        files = {"image": ("q.png", png(scene.colors[0]), "image/png")}
        hits = ok_json(client.post("/submaps/search", files=files, data={"k": "2"}))
        assert len(hits) == 2 and {h["id"] for h in hits} <= set(ids)
        assert hits[0]["score"] >= hits[1]["score"] and all(-1.0 - 1e-5 <= h["score"] <= 1.0 + 1e-5 for h in hits)
        by_json = ok_json(client.post("/submaps/search", json={"image": enc(scene.colors[0]), "k": 2}))
        assert [h["id"] for h in by_json] == [h["id"] for h in hits]
        np.testing.assert_allclose([h["score"] for h in by_json], [h["score"] for h in hits], atol=1e-6)

        assert ok_json(client.delete("/submaps/room-b")) == {"id": "room-b", "deleted": True}
        assert client.get("/submaps/room-b").status_code == 404
        assert "room-b" not in [h["id"] for h in ok_json(client.post("/submaps/search", files=files, data={"k": "10"}))]

    def test_replace_keeps_one_entry(self, client, clouds):
        for meta in ({"v": 1}, {"v": 2}):
            ok_json(client.post("/submaps", json={"id": "again", "cloud": enc(clouds[1]), "metadata": meta}))
        assert ok_json(client.get("/submaps/again"))["metadata"] == {"v": 2}
        assert [s["id"] for s in ok_json(client.get("/submaps"))["submaps"]].count("again") == 1

    def test_unknown_id_is_404(self, client):
        for r in (client.get("/submaps/nope"), client.delete("/submaps/nope")):
            assert r.status_code == 404 and r.json()["error"]["code"] == "NOT_FOUND" and "nope" in r.json()["error"]["message"]


def _patch_body(x):
    return {"patches": enc(x)}


BAD_INPUTS = [
    # (name, method, path, kwargs, status, code, phrase in message)
    ("bad base64", "/describe/image", {"json": {"patches": {"dtype": "float32", "shape": [1, 64, 64, 3], "b64": "@@not base64@@"}}}, 400, "not valid base64"),
    ("size mismatch", "/describe/image", {"json": {"patches": {"dtype": "float32", "shape": [2, 64, 64, 3], "b64": base64.b64encode(np.zeros((1, 64, 64, 3), np.float32).tobytes()).decode()}}}, 400, "do not fit shape"),
    ("unsupported dtype", "/describe/image", {"json": {"patches": {"dtype": "complex64", "shape": [1], "b64": ""}}}, 400, "not supported"),
    ("wrong dtype", "/describe/image", {"json": _patch_body(np.zeros((1, 64, 64, 3), np.int32))}, 400, "uint8, or float32"),
    ("NaN", "/describe/image", {"json": _patch_body(np.full((1, 64, 64, 3), np.nan, np.float32))}, 400, "NaN or Inf"),
    ("Inf", "/describe/points", {"json": _patch_body(np.full((1, 1024, 6), np.inf, np.float32))}, 400, "NaN or Inf"),
    ("out of range", "/describe/image", {"json": _patch_body(np.full((1, 64, 64, 3), 2.0, np.float32))}, 400, "[0, 1]"),
    ("wrong patch size", "/describe/image", {"json": _patch_body(np.zeros((1, 32, 32, 3), np.float32))}, 400, "(N, 64, 64, 3)"),
    ("wrong point count", "/describe/points", {"json": _patch_body(np.zeros((1, 512, 6), np.float32))}, 400, "(N, 1024, 6)"),
    ("empty patches", "/describe/image", {"json": _patch_body(np.zeros((0, 64, 64, 3), np.float32))}, 400, "empty"),
    ("empty cloud", "/describe/points", {"json": {"cloud": enc(np.zeros((0, 6), np.float32)), "voxel_size": 0.1}}, 400, "empty"),
    ("unknown field", "/describe/image", {"json": {**_patch_body(np.zeros((1, 64, 64, 3), np.float32)), "colour": 1}}, 400, "colour: Extra inputs"),
    ("unknown NDArray field", "/match", {"json": {"a": {"dtype": "float32", "shape": [1], "b64": "AAAAAA==", "x": 1}, "b": [[1.0]]}}, 400, "unknown fields"),
    ("not JSON", "/match", {"content": b"{not json", "headers": {"content-type": "application/json"}}, 400, "JSON"),
    ("non-image upload", "/describe/image", {"files": {"image": ("x.png", b"this is not an image")}, "data": {"keypoints": "[[1, 1]]", "patch_size": "8"}}, 400, "not a PNG or JPEG"),
    ("unknown form field", "/describe/image", {"files": {"image": ("x.png", b"x")}, "data": {"colour": "1"}}, 400, "unknown form field"),
    ("not a PLY", "/describe/points", {"files": {"cloud": ("c.ply", b"hello")}, "data": {"voxel_size": "0.1"}}, 400, "not a PLY"),
    ("both inputs", "/describe/image", {"json": {**_patch_body(np.zeros((1, 64, 64, 3), np.float32)), "image": enc(np.zeros((8, 8, 3), np.uint8))}}, 400, "either"),
    ("no footprint", "/describe/image", {"json": {"image": enc(np.zeros((8, 8, 3), np.uint8)), "keypoints": [[1.0, 1.0]]}}, 400, "patch_size"),
    ("cloud rgb range", "/describe/points", {"json": {"cloud": [[0.0, 0.0, 0.0, 255.0, 0.0, 0.0]], "voxel_size": 0.1}}, 400, "rgb must lie in [0, 1]"),
    ("descriptor size", "/reconstruct", {"json": {"descriptors": [[1.0, 0.0, 0.0]], "domain": "image"}}, 400, "descriptors must have shape"),
    ("bad domain", "/reconstruct", {"json": {"descriptors": [[1.0]], "domain": "audio"}}, 400, "domain"),
    ("match D mismatch", "/match", {"json": {"a": [[1.0, 0.0]], "b": [[1.0, 0.0, 0.0]]}}, 400, "same descriptor size"),
    ("match Inf", "/match", {"json": {"a": enc(np.array([[np.inf, 0.0]], np.float32)), "b": [[1.0, 0.0]]}}, 400, "NaN or Inf"),
    ("bad ratio", "/match", {"json": {"a": [[1.0, 0.0]], "b": [[1.0, 0.0]], "ratio": 3}}, 400, "ratio"),
    ("bad submap id", "/submaps", {"json": {"id": "../etc", "cloud": [[0.0, 0.0, 0.0, 0.5, 0.5, 0.5]]}}, 400, "submap id"),
    ("bad metadata", "/submaps", {"json": {"id": "m", "cloud": [[0.0, 0.0, 0.0, 0.5, 0.5, 0.5]], "metadata": [1]}}, 400, "metadata"),
    ("bad k", "/submaps/search", {"json": {"image": enc(np.zeros((64, 64, 3), np.uint8)), "k": 0}}, 400, "k must be"),
    ("bad timeout header", "/match", {"json": {"a": [[1.0]], "b": [[1.0]]}, "headers": {"X-Request-Timeout": "soon"}}, 400, "X-Request-Timeout"),
    ("body over the limit", "/describe/image", {"content": b"x" * (17 * 2**20), "headers": {"content-type": "application/json"}}, 413, "exceeds the limit"),
]


class TestBadInput:
    @pytest.mark.parametrize("name,path,kwargs,status,phrase", BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
    def test_clear_4xx(self, client, name, path, kwargs, status, phrase):
        r = client.post(path, **kwargs)
        assert r.status_code == status, r.text
        err = r.json()["error"]
        assert err["code"] == {400: "INVALID_ARGUMENT", 413: "RESOURCE_EXHAUSTED"}[status]
        assert phrase in err["message"], err["message"]

    def test_streamed_body_over_the_limit(self, client):
        def chunks():
            for _ in range(17):
                yield b"x" * 2**20

        r = client.post("/describe/image", content=chunks(), headers={"content-type": "application/json"})
        assert r.status_code == 413 and r.json()["error"]["code"] == "RESOURCE_EXHAUSTED"

    def test_server_keeps_serving(self, client, reference):
        x = rand_image_patches(np.random.default_rng(7), 2)
        d = dec(ok_json(client.post("/describe/image", json={"patches": enc(x)}))["descriptors"])
        assert np.abs(d - reference("patch_encoder", x)).max() <= TOL
        assert metric(client, "lcd_http_requests_total", route="/describe/image", method="POST", status="500") == 0

    def test_unknown_route_and_method(self, client):
        r = client.get("/nope")
        assert r.status_code == 404 and r.json()["error"]["code"] == "NOT_FOUND"
        r = client.get("/match")
        assert r.status_code == 405 and r.json()["error"]["code"] == "UNIMPLEMENTED"


class TestDeadline:
    def test_expired_deadline_is_504(self, client, card):
        x = np.zeros((4, card["num_points"], 6), np.float32)
        r = client.post("/describe/points", json={"patches": enc(x)}, headers={"X-Request-Timeout": "0.000001"})
        assert r.status_code == 504, r.text
        assert r.json()["error"]["code"] == "DEADLINE_EXCEEDED" and "deadline" in r.json()["error"]["message"]

    def test_generous_deadline_passes(self, client, card):
        x = np.zeros((4, card["num_points"], 6), np.float32)
        assert client.post("/describe/points", json={"patches": enc(x)}, headers={"X-Request-Timeout": "30"}).status_code == 200

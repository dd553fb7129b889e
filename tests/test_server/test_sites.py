"""Sites: isolation over REST and gRPC with site-scoped keys on both stores, the memory-bounded site indexes, and the
migration of what the release before sites wrote (tests/data/pre-sites, written by that release's own server).

Real parts: ``lcd serve`` on loopback ports (folder store, and PostgreSQL), httpx, raw gRPC stubs, the /track WebSocket,
FAISS, files, a real PostgreSQL restored from a ``pg_dump`` with psql.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import shutil
import subprocess
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest

from lcd import arrays
from lcd.v1 import lcd_pb2, lcd_pb2_grpc
from lcdtest.helpers import crop, wait_for
from lcdtest.servers import ServerProcess

FIXTURES = Path(__file__).resolve().parents[1] / "data" / "pre-sites"
KEYS = "key-alpha:write:alpha,key-beta:write:beta,key-read:read:alpha+beta,key-all:write"
SERVE = {"LCD_CHUNK_TUNE_S": "0", "LCD_VLAD_CLUSTERS": "8", "LCD_SUBMAP_VOXEL_SIZE": "0.3", "LCD_REGISTRATION_WARM": "false"}
INTRINSICS = {"fx": 100.0, "fy": 100.0, "cx": 80.0, "cy": 60.0}


def enc(x):
    return arrays.encode(np.ascontiguousarray(x))


def auth(key: str) -> dict:
    return {"Authorization": f"Bearer {key}"}


def sha(x: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(x, "<f4").tobytes()).hexdigest()


# --------------------------------------------------------------------------- isolation, on both stores
@pytest.fixture(scope="module", params=["folder", "postgresql"])
def served(request, bundle_dir, tmp_path_factory, clouds):
    """A server with site-scoped keys, and in it the same submap "room" in sites alpha and beta, plus "hall" in beta."""
    root = tmp_path_factory.mktemp(f"sites-{request.param}")
    env = {**SERVE, "LCD_API_KEYS": KEYS}
    if request.param == "postgresql":
        env["LCD_SUBMAP_STORE"] = request.getfixturevalue("postgres").create_database(f"sites_{root.name.replace('-', '_')}")
    srv = ServerProcess(bundle_dir, root / "data", root / "serve.log", env).wait_ready(120)
    room = enc(crop(clouds[1], 0.8))
    with httpx.Client(base_url=srv.url, timeout=120) as c:
        for site, key in (("alpha", "key-alpha"), ("beta", "key-beta")):
            r = c.post(f"/sites/{site}/submaps", json={"id": "room", "cloud": room, "metadata": {"owner": site}}, headers=auth(key))
            assert r.status_code == 200, r.text
        r = c.post("/sites/beta/submaps", json={"id": "hall", "cloud": enc(crop(clouds[3], 0.8)), "metadata": {"owner": "beta"}}, headers=auth("key-beta"))
        assert r.status_code == 200, r.text
    yield srv
    assert srv.stop() == 0, srv.log()


class TestIsolationRest:
    def test_an_identical_submap_in_two_sites_is_found_only_in_its_own(self, served, scene):
        with httpx.Client(base_url=served.url, timeout=120) as c:
            for site, key in (("alpha", "key-alpha"), ("beta", "key-beta")):
                record = c.get(f"/sites/{site}/submaps/room", headers=auth(key)).json()
                assert record["metadata"] == {"owner": site} and record["site"] == site
                hits = c.post(f"/sites/{site}/submaps/search", json={"image": enc(scene.colors[1]), "k": 10}, headers=auth(key)).json()
                assert {h["id"] for h in hits} == ({"room"} if site == "alpha" else {"room", "hall"})
                assert all(h["metadata"] == {"owner": site} for h in hits)
                listed = c.get(f"/sites/{site}/submaps", headers=auth(key)).json()
                assert [s["id"] for s in listed["submaps"]] == (["room"] if site == "alpha" else ["hall", "room"]) and listed["index"]["size"] == len(listed["submaps"])
                loc = c.post(f"/sites/{site}/localize", json={"image": enc(scene.colors[1]), "intrinsics": INTRINSICS}, headers=auth(key)).json()
                assert {cand["submap_id"] for cand in loc["candidates"]} <= ({"room"} if site == "alpha" else {"room", "hall"})
            # the unprefixed routes are the site "default", which holds nothing here
            assert c.get("/submaps", headers=auth("key-all")).json()["submaps"] == []
            r = c.post("/localize", json={"image": enc(scene.colors[1]), "intrinsics": INTRINSICS}, headers=auth("key-all"))
            assert r.status_code == 404 and "no submaps" in r.json()["error"]["message"]

    @pytest.mark.parametrize("method, path, body", [
        ("GET", "/sites/beta/submaps", None),
        ("GET", "/sites/beta/submaps/room", None),
        ("GET", "/sites/beta/submaps/room/cloud", None),
        ("GET", "/sites/beta/submaps/room/keyframes", None),
        ("POST", "/sites/beta/submaps/search", "search"),
        ("POST", "/sites/beta/localize", "localize"),
        ("POST", "/sites/beta/submaps", "add"),
        ("DELETE", "/sites/beta/submaps/room", None),
        ("DELETE", "/sites/beta?confirm=beta", None),
        ("GET", "/submaps", None),  # the site default
        ("POST", "/submaps/search", "search"),
    ])  # fmt: skip
    def test_a_key_of_one_site_cannot_touch_another(self, served, scene, clouds, method, path, body):
        payload = {"search": {"image": enc(scene.colors[1])}, "localize": {"image": enc(scene.colors[1]), "intrinsics": INTRINSICS},
                   "add": {"id": "intruder", "cloud": enc(crop(clouds[0], 0.8))}}.get(body)  # fmt: skip
        r = httpx.request(method, served.url + path, json=payload, headers=auth("key-alpha"), timeout=60)
        site = "default" if not path.startswith("/sites/") else "beta"
        assert r.status_code == 403 and f"site {site!r}" in r.json()["error"]["message"], r.text
        assert r.json()["error"]["code"] == "PERMISSION_DENIED"
        with httpx.Client(base_url=served.url, timeout=60) as c:  # nothing changed in beta
            assert sorted(s["id"] for s in c.get("/sites/beta/submaps", headers=auth("key-beta")).json()["submaps"]) == ["hall", "room"]

    def test_a_read_key_of_both_sites_reads_both_and_writes_neither(self, served, clouds):
        with httpx.Client(base_url=served.url, timeout=60) as c:
            for site in ("alpha", "beta"):
                assert c.get(f"/sites/{site}/submaps/room", headers=auth("key-read")).status_code == 200
                r = c.post(f"/sites/{site}/submaps", json={"id": "x", "cloud": enc(crop(clouds[0], 0.8))}, headers=auth("key-read"))
                assert r.status_code == 403 and "'write' role" in r.json()["error"]["message"]
            r = c.get("/sites/gamma/submaps", headers=auth("key-read"))
            assert r.status_code == 403 and "site 'gamma'" in r.json()["error"]["message"]

    def test_sites_lists_only_the_keys_sites(self, served):
        with httpx.Client(base_url=served.url, timeout=60) as c:
            assert c.get("/sites", headers=auth("key-alpha")).json()["sites"] == [{"site": "alpha", "submaps": 1, "loaded": True}]
            assert [(s["site"], s["submaps"]) for s in c.get("/sites", headers=auth("key-all")).json()["sites"]] == [("alpha", 1), ("beta", 2)]
            assert c.get("/sites").status_code == 401

    @pytest.mark.parametrize("name", ["Upper", "-dash", "a" * 64, "sp%20ace", "%C3%A9", "_under", "a%2Fb", "%2E%2E"])
    def test_bad_site_names_are_400(self, served, name):
        for method, path in (("GET", f"/sites/{name}/submaps"), ("POST", f"/sites/{name}/submaps/search"), ("DELETE", f"/sites/{name}?confirm=x")):
            r = httpx.request(method, served.url + path, json={"image": enc(np.zeros((8, 8, 3), np.uint8))}, headers=auth("key-all"), timeout=30)
            assert r.status_code == 400 and r.json()["error"]["code"] == "INVALID_ARGUMENT" and "site" in r.json()["error"]["message"], (path, r.text)

    def test_the_track_stream_stays_in_its_site(self, served):
        import websockets.sync.client as wsc

        base = served.url.replace("http://", "ws://")
        for path, config in (("/sites/beta/track", {}), ("/track", {"site": "beta"}), ("/track", {})):
            with wsc.connect(base + path) as ws:
                ws.send(json.dumps({"intrinsics": {**INTRINSICS, "width": 160, "height": 120}, "api_key": "key-alpha", **config}))
                reply = json.loads(ws.recv(timeout=30))
                assert reply["error"]["code"] == "PERMISSION_DENIED" and ("'beta'" in reply["error"]["message"] or "'default'" in reply["error"]["message"])
        with wsc.connect(base + "/sites/alpha/track") as ws:  # its own site: the stream opens
            ws.send(json.dumps({"intrinsics": {**INTRINSICS, "width": 160, "height": 120}, "api_key": "key-alpha", "site": "beta"}))
            reply = json.loads(ws.recv(timeout=30))
            assert reply["error"]["code"] == "INVALID_ARGUMENT" and "site 'beta' on the stream of site 'alpha'" in reply["error"]["message"]


class TestIsolationGrpc:
    @pytest.fixture
    def stub(self, served):
        with grpc.insecure_channel(f"127.0.0.1:{served.grpc_port}", options=[("grpc.max_receive_message_length", -1)]) as ch:
            yield lcd_pb2_grpc.LCDStub(ch)

    def test_each_site_answers_with_its_own(self, stub, scene):
        image = cv_png(scene.colors[1])
        for site, key in (("alpha", "key-alpha"), ("beta", "key-beta")):
            md = (("authorization", f"Bearer {key}"),)
            submap = stub.GetSubmap(lcd_pb2.GetSubmapRequest(id="room", site=site), metadata=md)
            assert submap.site == site and dict(submap.metadata) == {"owner": site}
            hits = stub.SearchSubmaps(lcd_pb2.SearchSubmapsRequest(image=image, k=10, site=site), metadata=md).hits
            assert {h.id for h in hits} == ({"room"} if site == "alpha" else {"room", "hall"}) and all(dict(h.metadata) == {"owner": site} for h in hits)
            assert [s.id for s in stub.ListSubmaps(lcd_pb2.ListSubmapsRequest(site=site), metadata=md).submaps] == (["room"] if site == "alpha" else ["hall", "room"])
        sites = stub.ListSites(lcd_pb2.ListSitesRequest(), metadata=(("authorization", "Bearer key-beta"),)).sites
        assert [(s.site, s.submaps) for s in sites] == [("beta", 2)]

    def test_a_key_of_one_site_is_denied_on_another(self, stub, scene, clouds):
        md = (("authorization", "Bearer key-alpha"),)
        image = cv_png(scene.colors[1])
        calls = [
            lambda: stub.ListSubmaps(lcd_pb2.ListSubmapsRequest(site="beta"), metadata=md),
            lambda: stub.GetSubmap(lcd_pb2.GetSubmapRequest(id="room", site="beta"), metadata=md),
            lambda: stub.GetSubmapCloud(lcd_pb2.GetSubmapCloudRequest(id="room", site="beta"), metadata=md),
            lambda: stub.GetSubmapKeyframes(lcd_pb2.GetSubmapKeyframesRequest(id="room", site="beta"), metadata=md),
            lambda: stub.SearchSubmaps(lcd_pb2.SearchSubmapsRequest(image=image, site="beta"), metadata=md),
            lambda: stub.Localize(lcd_pb2.LocalizeRequest(image=image, intrinsics=lcd_pb2.Intrinsics(**INTRINSICS), site="beta"), metadata=md),
            lambda: stub.AddSubmap(lcd_pb2.AddSubmapRequest(id="intruder", cloud=_tensor(crop(clouds[0], 0.8)), site="beta"), metadata=md),
            lambda: stub.DeleteSubmap(lcd_pb2.DeleteSubmapRequest(id="room", site="beta"), metadata=md),
            lambda: stub.DeleteSite(lcd_pb2.DeleteSiteRequest(site="beta", confirm="beta"), metadata=md),
            lambda: stub.ListSubmaps(lcd_pb2.ListSubmapsRequest(), metadata=md),  # empty: the site default
            lambda: list(stub.Track(iter([lcd_pb2.TrackRequest(config=lcd_pb2.TrackConfig(intrinsics=lcd_pb2.Intrinsics(**INTRINSICS), site="beta"))]),
                                    metadata=md)),  # fmt: skip
        ]
        for call in calls:
            with pytest.raises(grpc.RpcError) as err:
                call()
            assert err.value.code() == grpc.StatusCode.PERMISSION_DENIED and ("site 'beta'" in err.value.details() or "site 'default'" in err.value.details())
        md_beta = (("authorization", "Bearer key-beta"),)
        assert len(stub.ListSubmaps(lcd_pb2.ListSubmapsRequest(site="beta"), metadata=md_beta).submaps) == 2

    def test_bad_site_names_are_invalid_argument(self, stub):
        md = (("authorization", "Bearer key-all"),)
        for name in ("Upper", "a" * 64, "../x"):
            with pytest.raises(grpc.RpcError) as err:
                stub.ListSubmaps(lcd_pb2.ListSubmapsRequest(site=name), metadata=md)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "site" in err.value.details()


class TestDeleteSite:
    def test_needs_confirmation_and_removes_only_that_site(self, served, clouds):
        with httpx.Client(base_url=served.url, timeout=120) as c:
            r = c.post("/sites/gamma/submaps", json={"id": "room", "cloud": enc(crop(clouds[2], 0.8))}, headers=auth("key-all"))
            assert r.status_code == 200, r.text
            r = c.delete("/sites/gamma", headers=auth("key-all"))
            assert r.status_code == 400 and "confirm='gamma'" in r.json()["error"]["message"]
            assert c.delete("/sites/gamma?confirm=gamma", headers=auth("key-read")).status_code == 403
            r = c.delete("/sites/gamma?confirm=gamma", headers=auth("key-all"))
            assert r.status_code == 200 and r.json() == {"site": "gamma", "deleted": 1}
            assert c.get("/sites/gamma/submaps", headers=auth("key-all")).json()["submaps"] == []
            assert "gamma" not in {s["site"] for s in c.get("/sites", headers=auth("key-all")).json()["sites"]}
            assert len(c.get("/sites/alpha/submaps", headers=auth("key-all")).json()["submaps"]) == 1  # untouched


def cv_png(image: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    assert ok
    return buf.tobytes()


def _tensor(x: np.ndarray):
    from lcd.codec import to_tensor

    return to_tensor(np.ascontiguousarray(x, np.float32))


# --------------------------------------------------------------------------- the memory-bounded site indexes
D, C = 16, 8
MODEL = {"model": "test", "point_encoder_sha256": "abc"}


def unit(rng, n):
    x = rng.normal(size=(n, D)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def folder_sites(root: Path, budget: int):
    from lcd.server.submaps import FolderStore, Sites

    first = FolderStore(root, D, MODEL, clusters=C, seed=0)
    sites = Sites(lambda site: FolderStore(root, D, MODEL, clusters=C, seed=0, site=site, shared=first.shared), first.shared, budget, "folder", str(root))
    sites.preload(first)
    return sites


def fill(sites, names, per_site: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    sets = {}
    for site in names:
        for i in range(per_site):
            desc = unit(rng, 40)
            sets[(site, f"s{i}")] = desc
            sites.write(site, lambda st, sid=f"s{i}", d=desc: st.add(sid, d, np.zeros((len(d), 3), np.float32), {"site": site}, 10))
    return sets


class TestSiteIndexes:
    def test_least_recently_used_sites_are_evicted_and_reload_the_same(self, tmp_path):
        probe = folder_sites(tmp_path / "probe", 0)
        fill(probe, ["a"], 4)
        per_site = probe.get("a").memory_bytes
        sites = folder_sites(tmp_path / "data", int(2.5 * per_site))  # room for two sites of four submaps (and the empty default)
        sets = fill(sites, ["a", "b", "c", "d"], 4)
        assert len(sites.in_memory) <= 3 and sites.memory_bytes <= 2.5 * per_site and sites.evictions >= 2
        assert "a" not in sites.in_memory  # the least recently used went first
        for (site, sid), desc in sets.items():  # each site, reloaded as needed, finds its own and only its own
            hits = sites.get(site).search(desc, k=10)
            assert hits[0]["id"] == sid and len(hits) == 4 and all(h["metadata"] == {"site": site} for h in hits)
        assert sites.counts() == {"a": 4, "b": 4, "c": 4, "d": 4} and sites.total() == 16
        assert sites.memory_bytes <= 2.5 * per_site

    def test_a_write_to_an_evicted_site_is_there_when_it_reloads(self, tmp_path):
        sites = folder_sites(tmp_path, 1)  # every load evicts the others
        sets = fill(sites, ["a", "b"], 2)
        assert "a" not in sites.in_memory
        rng = np.random.default_rng(9)
        new = unit(rng, 40)
        sites.write("a", lambda st: st.add("late", new, np.zeros((40, 3), np.float32), {}, 10))
        sites.get("b")
        assert sites.get("a").search(new, k=1)[0]["id"] == "late" and len(sites.get("a")) == 3
        assert sites.drop("a") == 3 and len(sites.get("a")) == 0 and sites.get("b").search(sets[("b", "s0")], k=1)[0]["id"] == "s0"
        assert not (tmp_path / "sites" / "a").exists()

    def test_postgres_replicas_follow_each_others_sites(self, pg_url):
        from lcd.server.submaps import Sites
        from lcd.server.submaps.postgres import PostgresStore

        def replica(budget: int) -> Sites:
            first = PostgresStore(pg_url, D, MODEL, clusters=C, seed=0, resync_s=30.0)
            first._owns_shared = False
            make = lambda site: PostgresStore(pg_url, D, MODEL, clusters=C, seed=0, site=site, shared=first.shared)  # noqa: E731
            sites = Sites(make, first.shared, budget, "postgresql", pg_url)
            sites.preload(first)
            return sites

        a, b = replica(0), replica(0)
        try:
            sets = fill(a, ["north", "south"], 3)
            b.get("north")  # b holds north's index; south only as a count
            extra = unit(np.random.default_rng(5), 40)
            a.write("north", lambda st: st.add("s9", extra, np.zeros((40, 3), np.float32), {"site": "north"}, 10))
            wait_for(lambda: "s9" in b.loaded("north"), timeout=10, what="north's new submap on replica b")
            wait_for(lambda: b.shared.counts.get("south") == 3, timeout=10, what="south's count on replica b")
            assert b.get("north").search(extra, k=1)[0]["id"] == "s9"
            assert {h["id"] for h in b.get("south").search(sets[("south", "s0")], k=10)} == {"s0", "s1", "s2"}  # loaded on first use
            a.write("north", lambda st: st.add("s0", sets[("south", "s1")], np.zeros((40, 3), np.float32), {"site": "north", "replaced": True}, 10))
            wait_for(lambda: b.loaded("north").get("s0")["metadata"].get("replaced"), timeout=10, what="the replaced s0 on b")
            assert b.get("south").get("s0")["metadata"] == {"site": "south"}  # the same id in another site is another submap
            assert a.drop("north") == 4
            wait_for(lambda: len(b.loaded("north")) == 0, timeout=10, what="north dropped on b")
            assert b.counts() == {"south": 3} and len(b.get("south")) == 3
        finally:
            a.close()
            b.close()


# --------------------------------------------------------------------------- migration of the release before sites
@pytest.fixture(scope="module")
def expected() -> dict:
    return json.loads((FIXTURES / "expected.json").read_text())


def check_migrated(srv: ServerProcess, part: dict, scene) -> None:
    """What the old release's own server read back (``part``) is what this one serves, in the site default."""
    with httpx.Client(base_url=srv.url, timeout=120) as c:
        listed = c.get("/submaps").json()
        assert [s["id"] for s in listed["submaps"]] == part["store"]["ids"] and listed["index"]["size"] == 3
        assert [s["id"] for s in c.get("/sites/default/submaps").json()["submaps"]] == part["store"]["ids"]
        assert c.get("/sites").json()["sites"] == [{"site": "default", "submaps": 3, "loaded": True}]
        for sid, want in part["submaps"].items():
            got = c.get(f"/submaps/{sid}").json()
            assert got == want["rest_record"], sid
            views = c.get(f"/sites/default/submaps/{sid}/keyframes").json()["keyframes"]
            import base64

            assert [hashlib.sha256(base64.b64decode(v["thumbnail"])).hexdigest() for v in views] == want["views"]["thumbnail_sha256"], sid
            assert [v["pose"] for v in views] == want["views"]["poses"], sid
            cloud = c.get(f"/submaps/{sid}/cloud", params={"max_points": 100000}).json()
            assert cloud["total"] == (want["cloud"] or {"count": want["keypoints"]["count"]})["count"]
        search = part["search"]["request"]
        hits = c.post("/submaps/search", json={"image": enc(scene.colors[3]), "k": search["k"], "patch_size": search["patch_size"],
                                               "grid_step": search["grid_step"]}).json()  # fmt: skip
        want_hits = part["search"]["hits"]
        assert [h["id"] for h in hits] == [h["id"] for h in want_hits] and np.allclose([h["score"] for h in hits], [h["score"] for h in want_hits], atol=1e-5)


def check_arrays(store, part: dict) -> None:
    """Every stored array of every submap, byte for byte what the old release stored."""
    for sid, want in part["submaps"].items():
        descriptors, keypoints = store.arrays(sid)
        assert sha(descriptors) == want["descriptors"]["sha256"] and sha(keypoints) == want["keypoints"]["sha256"], sid
        cloud = store.cloud(sid)
        assert (cloud is None and want["cloud"] is None) or sha(cloud) == want["cloud"]["sha256"], sid
        features = store.features(sid)
        assert (features is None) == (want["features"] is None), sid
        if features is not None:
            assert sha(features.xyz) == want["features"]["xyz_sha256"] and sha(features.descriptors) == want["features"]["descriptors_sha256"], sid
        assert len(store.views(sid)) == want["views"]["count"]


class TestMigration:
    def test_a_data_folder_of_the_release_before_sites(self, tmp_path, bundle_dir, expected, scene):
        from lcd.server.submaps import FolderStore

        part = expected["folder"]
        data = tmp_path / "data"
        shutil.copytree(FIXTURES / "folder", data)
        srv = ServerProcess(bundle_dir, data, tmp_path / "serve.log", {"LCD_CHUNK_TUNE_S": "0", "LCD_REGISTRATION_WARM": "false"}).wait_ready(120)
        try:
            check_migrated(srv, part, scene)
        finally:
            assert srv.stop() == 0, srv.log()
        assert not (data / "submaps").exists() and sorted(p.name for p in (data / "sites" / "default").glob("*.npz")) == sorted(part["submap_files"].values())
        assert json.loads((data / "store.json").read_text())["format"] == "lcd-submaps/2"
        card = json.loads((Path(bundle_dir) / "model.json").read_text())
        store = FolderStore(data, card["descriptor_dim"], {"model": card["name"], "point_encoder_sha256": card["files"]["point_encoder"]["sha256"]})
        for sid, want in part["submaps"].items():
            with np.load(store._files[sid]) as z:
                assert sha(z["vlad"]) == want["vlad"]["sha256"], sid
        check_arrays(store, part)

    def test_a_database_of_the_release_before_sites(self, tmp_path, bundle_dir, expected, scene, postgres):
        import psycopg

        from lcd.server.submaps.postgres import PostgresStore

        part = expected["postgres"]
        url = postgres.create_database("pre_sites_restore")
        psql = shutil.which("psql") or "/usr/lib/postgresql/15/bin/psql"
        dump = gzip.decompress((FIXTURES / "postgres.sql.gz").read_bytes())
        subprocess.run([psql, "-X", "-q", "-v", "ON_ERROR_STOP=1", "--dbname", url], input=dump, check=True, capture_output=True, timeout=120)
        srv = ServerProcess(bundle_dir, tmp_path / "data", tmp_path / "serve.log", {"LCD_CHUNK_TUNE_S": "0", "LCD_REGISTRATION_WARM": "false",
                                                                                   "LCD_SUBMAP_STORE": url}).wait_ready(120)  # fmt: skip
        try:
            check_migrated(srv, part, scene)
        finally:
            assert srv.stop() == 0, srv.log()
        with psycopg.connect(url) as conn:
            rows = conn.execute("SELECT site, id, vlad FROM lcd_submaps ORDER BY id").fetchall()
            assert [(r[0], r[1]) for r in rows] == [("default", sid) for sid in sorted(part["submaps"])]
            for _, sid, vector in rows:
                assert hashlib.sha256(bytes(vector)).hexdigest() == part["submaps"][sid]["vlad"]["sha256"], sid
            assert conn.execute("SELECT site, submaps FROM lcd_sites").fetchall() == [("default", 3)]
            assert conn.execute("SELECT meta->>'format' FROM lcd_store").fetchone()[0] == "lcd-submaps/2"
        card = json.loads((Path(bundle_dir) / "model.json").read_text())
        store = PostgresStore(url, card["descriptor_dim"], {"model": card["name"], "point_encoder_sha256": card["files"]["point_encoder"]["sha256"]})
        try:
            check_arrays(store, part)
        finally:
            store.close()

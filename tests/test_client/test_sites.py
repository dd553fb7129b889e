"""Sites in the SDK and the CLI: submaps in named namespaces, over REST and gRPC, against one real ``lcd serve``.

The server of this module has API keys on: ``writer`` (write, every site) and ``reader`` (read, site ``a`` only), so
the same server shows both the namespaces and the keys that hold some of them. Every site a test writes is its own
(named after the test and the transport), except ``a``, which the module fixture fills once for the reader.
"""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest

from lcd.cli import main
from lcd.client import AsyncLCDClient, LCDClient, LCDError, LCDGrpcClient
from lcd.client.calls import Call
from lcd.client.grpc_client import encode as grpc_encode
from lcd.client.http import encode as http_encode
from lcd.client.track import ws_url

from lcdtest.helpers import crop
from lcdtest.servers import ServerProcess

KEYS = "writer:write,reader:read:a"
TRANSPORTS = ["http", "grpc"]


@pytest.fixture(scope="module")
def srv(bundle_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("sites-server")
    s = ServerProcess(bundle_dir, root / "data", root / "serve.log", {"LCD_API_KEYS": KEYS}).wait_ready()
    yield s
    assert s.stop() == 0, s.log()


def _make(transport: str, srv, key: str, **kw):
    if transport == "http":
        return LCDClient(srv.url, api_key=key, timeout=120.0, retries=0, **kw)
    return LCDGrpcClient(f"127.0.0.1:{srv.grpc_port}", api_key=key, timeout=120.0, retries=0, **kw)


@pytest.fixture(scope="module")
def writers(srv, clouds):
    clients = {t: _make(t, srv, "writer") for t in TRANSPORTS}
    # the store's first submap fits the VLAD dictionary (64+ descriptors); it also gives the reader's site "a" a submap
    clients["http"].add_submap("a-room", crop(clouds[3], 1.0), {"who": "a"}, site="a")
    yield clients
    for c in clients.values():
        c.close()


@pytest.fixture(params=TRANSPORTS)
def transport(request) -> str:
    return request.param


@pytest.fixture
def writer(writers, transport):
    return writers[transport]


@pytest.fixture
def two_sites(writer, transport, clouds, request):
    """Sites ``<test>-<transport>-a`` and ``...-b``, each with a submap ``room`` of its own metadata (b's a different cloud)."""
    name = request.node.originalname.removeprefix("test_").replace("_", "-")[:40]
    a, b = f"{name}-{transport}-a", f"{name}-{transport}-b"
    writer.add_submap("room", crop(clouds[3], 1.0), {"who": "a"}, site=a)
    writer.add_submap("room", crop(clouds[1], 1.0), {"who": "b"}, site=b)
    yield a, b
    for site in (a, b):
        writer.delete_site(site, confirm=site)


# --------------------------------------------------------------------------- the wire, without a server
class TestEncode:
    def test_http_routes(self):
        assert http_encode(Call("list_submaps", {"site": None}), None)["url"] == "/submaps"  # no site: the route old servers have
        assert http_encode(Call("list_submaps", {"site": "lab"}), None)["url"] == "/sites/lab/submaps"
        assert http_encode(Call("get_submap", {"id": "r 1", "site": "x y"}), None)["url"] == "/sites/x%20y/submaps/r%201"
        assert http_encode(Call("list_submaps", {"site": ".."}), None)["url"] == "/sites/%2E%2E/submaps"  # never resolved away
        assert http_encode(Call("list_sites"), None)["url"] == "/sites"
        out = http_encode(Call("delete_site", {"site": "lab", "confirm": "lab"}), None)
        assert (out["method"], out["url"], out["params"]) == ("DELETE", "/sites/lab", {"confirm": "lab"})

    def test_grpc_requests(self):
        rpc, request = grpc_encode(Call("search_submaps", {"image": b"png", "site": "lab"}))
        assert rpc == "SearchSubmaps" and request.site == "lab"
        assert grpc_encode(Call("list_submaps", {"site": None}))[1].site == ""
        rpc, request = grpc_encode(Call("delete_site", {"site": "lab", "confirm": "lab"}))
        assert rpc == "DeleteSite" and (request.site, request.confirm) == ("lab", "lab")

    def test_ws_url(self):
        assert ws_url("http://h:1") == "ws://h:1/track"
        assert ws_url("https://h:1", "lab") == "wss://h:1/sites/lab/track"

    def test_default_and_override(self):
        """The client's site is every call's default; a call's ``site=`` wins; ``""`` is the server's default site."""
        seen = []

        def handler(request: httpx.Request) -> httpx.Response:
            seen.append(request.url.path)
            return httpx.Response(200, json={"submaps": [], "index": {}})

        with LCDClient("http://test", site="lab", transport=httpx.MockTransport(handler)) as c:
            c.list_submaps()
            c.list_submaps(site="hall")
            c.list_submaps(site="")
        with LCDClient("http://test", transport=httpx.MockTransport(handler)) as c:
            c.list_submaps()
        assert seen == ["/sites/lab/submaps", "/sites/hall/submaps", "/submaps", "/submaps"]

    def test_delete_site_needs_confirm(self):
        with LCDClient("http://test", transport=httpx.MockTransport(lambda r: httpx.Response(500))) as c:
            with pytest.raises(TypeError, match="confirm"):
                c.delete_site("lab")  # noqa - the point: confirm is a required keyword
            with pytest.raises(ValueError, match="name of the site"):
                c.delete_site("", confirm="")


# --------------------------------------------------------------------------- a real server
class TestSubmapsPerSite:
    def test_same_id_in_two_sites(self, writer, two_sites, srv, transport):
        a, b = two_sites
        for site, who in ((a, "a"), (b, "b")):
            [record] = writer.list_submaps(site=site)
            assert record["id"] == "room" and record["site"] == site and record["metadata"] == {"who": who}
            assert writer.get_submap("room", site=site)["metadata"] == {"who": who}
            assert len(writer.submap_cloud("room", max_points=100, site=site)) == 100
            assert writer.submap_keyframes("room", site=site) == []  # a cloud submap
        assert "room" not in {r["id"] for r in writer.list_submaps()}  # the default site has neither
        with _make(transport, srv, "writer", site=b) as on_b:  # the client's default site, and a call's own
            assert on_b.get_submap("room")["metadata"] == {"who": "b"}
            assert on_b.get_submap("room", site=a)["metadata"] == {"who": "a"}

    def test_search_stays_in_its_site(self, writer, two_sites, scene, clouds):
        a, b = two_sites
        writer.add_submap("only-b", crop(clouds[3], 1.0), {"who": "b"}, site=b)
        hits = writer.search_submaps(scene.frame(3).color, k=50, site=a)
        assert [h["id"] for h in hits] == ["room"] and hits[0]["metadata"] == {"who": "a"}
        assert {h["id"] for h in writer.search_submaps(scene.frame(3).color, k=50, site=b)} == {"room", "only-b"}

    def test_delete_in_one_site_leaves_the_other(self, writer, two_sites):
        a, b = two_sites
        writer.delete_submap("room", site=a)
        assert writer.list_submaps(site=a) == []
        assert writer.get_submap("room", site=b)["metadata"] == {"who": "b"}
        with pytest.raises(LCDError) as info:
            writer.get_submap("room", site=a)
        assert info.value.status == 404

    def test_localize_in_a_site(self, writer, two_sites, scene):
        a, b = two_sites
        loc = writer.localize(scene.frame(3).color, scene.intrinsics, method="lcd", candidates=3, site=b)
        assert [c["submap_id"] for c in loc.candidates] == ["room"] and loc.submap_id in (None, "room")


class TestSiteList:
    def test_counts(self, writer, two_sites, clouds):
        a, b = two_sites
        writer.add_submap("second", crop(clouds[1], 1.0), site=b)
        sites = {s["site"]: s for s in writer.list_sites()}
        assert sites[a]["submaps"] == 1 and sites[b]["submaps"] == 2 and sites["a"]["submaps"] >= 1
        assert all(isinstance(s["loaded"], bool) for s in sites.values())

    def test_delete_site(self, writer, transport, clouds):
        site = f"gone-{transport}"
        for sid in ("one", "two"):
            writer.add_submap(sid, crop(clouds[3], 1.0), site=site)
        with pytest.raises(LCDError) as info:
            writer.delete_site(site, confirm="not-it")
        assert info.value.status == 400 and info.value.code == "INVALID_ARGUMENT" and "confirm" in info.value.message
        assert len(writer.list_submaps(site=site)) == 2  # a wrong confirm deletes nothing
        assert writer.delete_site(site, confirm=site) == 2
        assert site not in {s["site"] for s in writer.list_sites()} and writer.list_submaps(site=site) == []


class TestKeys:
    @pytest.fixture
    def reader(self, srv, writers, transport):
        with _make(transport, srv, "reader") as c:
            yield c

    def test_other_site_is_permission_denied(self, reader):
        assert [r["id"] for r in reader.list_submaps(site="a")] == ["a-room"]
        for call, site in ((lambda: reader.list_submaps(site="b"), "b"), (lambda: reader.get_submap("a-room", site="b"), "b"),
                           (lambda: reader.list_submaps(), "default")):  # fmt: skip
            with pytest.raises(LCDError) as info:
                call()
            assert info.value.status == 403 and info.value.code == "PERMISSION_DENIED" and f"site {site!r}" in info.value.message

    def test_list_sites_shows_only_its_own(self, reader, writer):
        assert [s["site"] for s in reader.list_sites()] == ["a"]
        assert len(writer.list_sites()) >= 1 and "a" in {s["site"] for s in writer.list_sites()}

    def test_read_key_cannot_delete_its_site(self, reader):
        with pytest.raises(LCDError) as info:
            reader.delete_site("a", confirm="a")
        assert info.value.status == 403 and "write" in info.value.message

    def test_track_on_other_site_is_refused(self, reader, scene):
        with pytest.raises(LCDError) as info:
            list(reader.track([scene.frame(0).color], scene.intrinsics, site="b", timeout=60))
        assert info.value.status == 403 and "site 'b'" in info.value.message

    def test_async_client_site(self, srv, writers):
        import asyncio

        async def run():
            async with AsyncLCDClient(srv.url, api_key="reader", site="a", retries=0) as c:
                return [r["id"] for r in await c.list_submaps()], await c.list_sites()

        ids, sites = asyncio.run(run())
        assert ids == ["a-room"] and [s["site"] for s in sites] == ["a"]


class TestBadName:
    @pytest.mark.parametrize("name", ["Lab", "..", "-x", "x" * 64])
    def test_invalid_argument(self, writer, name):
        with pytest.raises(LCDError) as info:
            writer.list_submaps(site=name)
        assert info.value.status == 400 and info.value.code == "INVALID_ARGUMENT" and "site" in info.value.message


# --------------------------------------------------------------------------- the CLI
def cli(capsys, *argv):
    main([str(a) for a in argv])
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    from lcd.synthetic import make_scene, write_scene

    scene = make_scene(seed=3, width=320, height=240, num_frames=8)
    return write_scene(scene, tmp_path_factory.mktemp("sites-scan") / "room", "3dmatch")


class TestCLI:
    @pytest.fixture(autouse=True)
    def key(self, monkeypatch, writers):
        monkeypatch.setenv("LCD_API_KEY", "writer")
        monkeypatch.delenv("LCD_SITE", raising=False)

    @pytest.mark.parametrize("server", TRANSPORTS)
    def test_build_list_localize_track_delete(self, capsys, srv, room, server, monkeypatch):
        from lcd.scans import open_scan

        url = srv.url if server == "http" else f"grpc://127.0.0.1:{srv.grpc_port}"
        site = f"cli-{server}"
        built = cli(capsys, "map", "build", "--scan", room, "--name", "room", "--submap-frames", 8, "--overlap", 0, "--keyframe-stride", 2,
                    "--quiet", "--site", site, "--server", url)  # fmt: skip
        assert built["ids"] == ["room-000"]
        listed = {s["site"]: s["submaps"] for s in cli(capsys, "sites", "list", "--server", url)}
        assert listed[site] == 1
        assert [r["id"] for r in cli(capsys, "submaps", "list", "--site", site, "--server", url)] == ["room-000"]
        monkeypatch.setenv("LCD_SITE", site)  # the default of --site
        assert [r["site"] for r in cli(capsys, "submaps", "list", "--server", url)] == [site]
        assert "room-000" not in {r["id"] for r in cli(capsys, "submaps", "list", "--site", "", "--server", url)}  # '': the default site
        monkeypatch.delenv("LCD_SITE")

        scan = open_scan(room)
        K = json.dumps({k: getattr(scan.intrinsics, k) for k in ("fx", "fy", "cx", "cy")})
        loc = cli(capsys, "localize", scan.color_paths[3], "--intrinsics", K, "--site", site, "--server", url)
        assert loc["success"] and loc["submap_id"] == "room-000" and loc["method"] == "features"
        tracked = cli(capsys, "track", "--scan", room, "--frames", "2:5", "--quiet", "--site", site, "--server", url)
        assert tracked["frames"] == 3 and tracked["with_pose"] >= 1

        with pytest.raises(SystemExit) as info:  # no --yes: nothing deleted, and it says what would be
            main(["sites", "delete", site, "--server", url])
        assert "holds 1 submaps" in str(info.value.code) and "--yes" in str(info.value.code)
        assert cli(capsys, "sites", "delete", site, "--yes", "--server", url) == {"site": site, "deleted": 1}
        assert site not in {s["site"] for s in cli(capsys, "sites", "list", "--server", url)}

    def test_errors_exit_1(self, capsys, srv):
        with pytest.raises(SystemExit) as info:
            main(["submaps", "list", "--site", "Bad", "--server", srv.url])
        assert info.value.code == 1 and "400 INVALID_ARGUMENT" in capsys.readouterr().err

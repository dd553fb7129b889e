"""A refusal answered before the body is read reaches a client that sends its whole body before it reads.

Python's ``urllib`` (and many embedded HTTP stacks) write the whole request, then read the reply. A server
that answers 401 / 403 / 413 without reading the body and closes leaves unread bytes in its socket: the
kernel resets the connection and the client sees ``Broken pipe`` or, over TLS, ``EOF occurred in violation
of protocol`` instead of the status. The server reads and discards the rest of the body first, up to
``LCD_REFUSAL_DRAIN_BYTES`` within ``LCD_REFUSAL_DRAIN_S`` (nginx's lingering close), counting what it
drained, and its memory does not grow with it. Each case is tried 15 times against a real ``lcd serve``
over plain HTTP and over TLS.
"""

from __future__ import annotations

import json
import ssl
import urllib.error
import urllib.request

import pytest

from lcdtest.certs import make_certs
from lcdtest.servers import ServerProcess

TRIES = 15
LIMIT = 8 * 2**20  # the servers' body limit here: the 22 MB body is over it


@pytest.fixture(scope="module")
def servers(bundle_dir, tmp_path_factory):
    certs = make_certs(tmp_path_factory.mktemp("certs"))
    env = {"LCD_API_KEYS": "reader-key:read,writer-key", "LCD_MAX_REQUEST_BYTES": str(LIMIT)}
    out = {}
    for name, extra in (("http", {}), ("tls", {"LCD_TLS_CERT": str(certs.server.cert), "LCD_TLS_KEY": str(certs.server.key)})):
        root = tmp_path_factory.mktemp(f"refusals-{name}")
        out[name] = ServerProcess(bundle_dir, root / "data", root / "serve.log", {**env, **extra}).wait_ready()
    context = ssl.create_default_context(cafile=str(certs.ca.cert))
    yield out, context
    for s in out.values():
        assert s.stop() == 0, s.log()


def post(url: str, body: bytes, key: str | None, context) -> tuple[int | str, dict]:
    """One urllib POST: (the status, its JSON body), or (the error text, {}) when no reply came."""
    headers = {"Content-Type": "application/json"}
    if key:
        headers["Authorization"] = f"Bearer {key}"
    req = urllib.request.Request(url, data=body, headers=headers, method="POST")
    try:
        with urllib.request.urlopen(req, timeout=60, context=context) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read() or b"{}")
    except (urllib.error.URLError, OSError) as exc:
        return f"{type(exc).__name__}: {exc}", {}


def submap_body(size: int) -> bytes:
    """A JSON submap write of about ``size`` bytes (a cloud of zeros: never parsed, the request is refused first)."""
    pad = max(0, size - 64)
    return b'{"id": "refused", "cloud": [' + b"0," * (pad // 2) + b'0], "metadata": {}}'


def rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


def drained(srv, context=None) -> float:
    """lcd_refusal_drained_bytes_total from the server's /metrics (a read key; TLS where the server has it)."""
    req = urllib.request.Request(srv.url + "/metrics", headers={"Authorization": "Bearer reader-key"})
    with urllib.request.urlopen(req, timeout=30, context=context if srv.url.startswith("https") else None) as r:
        text = r.read().decode()
    return sum(float(line.split()[-1]) for line in text.splitlines() if line.startswith("lcd_refusal_drained_bytes_total"))


@pytest.mark.parametrize("transport", ["http", "tls"])
class TestRefusalsReachUrllib:
    @pytest.mark.parametrize("size", [48_000, 6_400_000])
    @pytest.mark.parametrize("key,status", [(None, 401), ("reader-key", 403)])
    def test_key_refusals(self, servers, transport, size, key, status):
        srvs, context = servers
        srv = srvs[transport]
        body = submap_body(size)
        before = drained(srv, context)
        got = [post(srv.url + "/submaps", body, key, context if transport == "tls" else None) for _ in range(TRIES)]
        assert [g[0] for g in got] == [status] * TRIES, got[:3]
        assert all(g[1]["error"]["code"] in ("UNAUTHENTICATED", "PERMISSION_DENIED") for g in got)
        assert drained(srv, context) - before >= TRIES * len(body) * 0.99  # every body was read and dropped

    def test_over_the_limit(self, servers, transport):
        srvs, context = servers
        srv = srvs[transport]
        body = submap_body(22_000_000)
        got = [post(srv.url + "/submaps", body, "writer-key", context if transport == "tls" else None) for _ in range(TRIES)]
        assert [g[0] for g in got] == [413] * TRIES, got[:3]
        assert "max_request_bytes" in got[0][1]["error"]["message"]

    def test_memory_does_not_grow_with_what_is_drained(self, servers, transport):
        srvs, context = servers
        srv = srvs[transport]
        body = submap_body(22_000_000)
        ctx = context if transport == "tls" else None
        post(srv.url + "/submaps", body, "reader-key", ctx)  # warm: the first large read sizes the buffers
        start, before = rss_kb(srv.proc.pid), drained(srv, context)
        for _ in range(TRIES):
            assert post(srv.url + "/submaps", body, "reader-key", ctx)[0] == 403
        grown = (rss_kb(srv.proc.pid) - start) / 1024
        assert drained(srv, context) - before >= TRIES * len(body) * 0.99  # 330 MB drained ...
        assert grown < 40, f"RSS grew {grown:.0f} MiB while draining {TRIES * len(body) / 2**20:.0f} MiB"  # ... in a bounded buffer


def test_the_drain_is_bounded(bundle_dir, tmp_path):
    """Past LCD_REFUSAL_DRAIN_BYTES the server stops reading and closes: a refusal never costs more than the bound."""
    root = tmp_path / "bounded"
    root.mkdir()
    srv = ServerProcess(bundle_dir, root / "data", root / "serve.log", {"LCD_API_KEYS": "reader-key:read", "LCD_REFUSAL_DRAIN_BYTES": str(2**20)}).wait_ready()
    try:
        post(srv.url + "/submaps", submap_body(20_000_000), "reader-key", None)  # refused; the client may see a reset past the bound
        assert 2**20 <= drained(srv) <= 2**20 + 2**18  # the bound, plus at most one read
        assert post(srv.url + "/submaps", submap_body(48_000), "reader-key", None)[0] == 403  # small bodies are still drained whole
    finally:
        assert srv.stop() == 0, srv.log()

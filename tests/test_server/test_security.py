"""Safe off loopback: TLS and mutual TLS on both transports, keys with roles, the audit trail, key rotation on SIGHUP.

Every test runs real ``lcd serve`` processes with certificates made at run time
(:mod:`lcdtest.certs`: a CA, a server certificate for 127.0.0.1, client certificates, and an
unrelated CA) and real clients: the SDK over REST and gRPC, tritonclient over HTTP and gRPC,
and httpx.
"""

from __future__ import annotations

import json
import os
import signal
import ssl
import threading
import time

import grpc
import httpx
import numpy as np
import pytest

from lcd.client import LCDClient, LCDError, LCDGrpcClient
from lcd.codec import to_tensor
from lcd.v1 import lcd_pb2, lcd_pb2_grpc
from lcdtest.certs import make_certs
from lcdtest.helpers import crop, point_patches, wait_for
from lcdtest.servers import ServerProcess, free_port


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    return make_certs(tmp_path_factory.mktemp("certs"))


def start(bundle_dir, root, env):
    return ServerProcess(bundle_dir, root / "data", root / "serve.log", env).wait_ready()


@pytest.fixture(scope="module")
def tls_server(bundle_dir, certs, tmp_path_factory):
    s = start(bundle_dir, tmp_path_factory.mktemp("tls"), {"LCD_TLS_CERT": str(certs.server.cert), "LCD_TLS_KEY": str(certs.server.key)})
    yield s
    assert s.stop() == 0, s.log()


@pytest.fixture(scope="module")
def mtls_server(bundle_dir, certs, tmp_path_factory):
    env = {"LCD_TLS_CERT": str(certs.server.cert), "LCD_TLS_KEY": str(certs.server.key), "LCD_TLS_CLIENT_CA": str(certs.ca.cert),
           "LCD_API_KEYS": "reader-key:read,writer-key"}  # fmt: skip
    s = start(bundle_dir, tmp_path_factory.mktemp("mtls"), env)
    yield s
    assert s.stop() == 0, s.log()


def tls_ctx(ca, cert=None, key=None) -> ssl.SSLContext:
    ctx = ssl.create_default_context(cafile=str(ca))
    if cert is not None:
        ctx.load_cert_chain(str(cert), str(key))
    return ctx


def patches():
    return point_patches(2)


class TestTLS:
    def test_every_client_works(self, tls_server, certs):
        x = patches()
        with LCDClient(tls_server.url, ca=certs.ca.cert, timeout=60) as c:
            a = c.describe_points(patches=x)
        with LCDGrpcClient(f"grpcs://127.0.0.1:{tls_server.grpc_port}", ca=certs.ca.cert, timeout=60) as c:
            b = c.describe_points(patches=x)
        np.testing.assert_array_equal(a, b)
        r = httpx.get(tls_server.url + "/readyz", verify=tls_ctx(certs.ca.cert), timeout=30)
        assert r.status_code == 200 and r.json()["ready"]
        import tritonclient.grpc as tg
        import tritonclient.http as th

        inp = th.InferInput("points", list(x.shape), "FP32")
        inp.set_data_from_numpy(x)
        h = th.InferenceServerClient(f"127.0.0.1:{tls_server.port}", ssl=True, ssl_context_factory=lambda: tls_ctx(certs.ca.cert))
        np.testing.assert_array_equal(h.infer("point_encoder", [inp]).as_numpy("descriptors"), a)
        h.close()
        inp = tg.InferInput("points", list(x.shape), "FP32")
        inp.set_data_from_numpy(x)
        with tg.InferenceServerClient(f"127.0.0.1:{tls_server.grpc_port}", ssl=True, root_certificates=str(certs.ca.cert)) as g:
            np.testing.assert_array_equal(g.infer("point_encoder", [inp]).as_numpy("descriptors"), a)

    def test_plain_text_is_refused(self, tls_server):
        with pytest.raises(httpx.HTTPError):
            httpx.get(f"http://127.0.0.1:{tls_server.port}/readyz", timeout=10)
        with grpc.insecure_channel(f"127.0.0.1:{tls_server.grpc_port}") as ch:
            with pytest.raises(grpc.RpcError) as info:
                lcd_pb2_grpc.LCDStub(ch).GetModel(lcd_pb2.GetModelRequest(), timeout=10)
        assert info.value.code() == grpc.StatusCode.UNAVAILABLE

    def test_a_wrong_ca_is_refused(self, tls_server, certs):
        with pytest.raises(httpx.ConnectError, match="CERTIFICATE_VERIFY_FAILED"):
            httpx.get(tls_server.url + "/readyz", verify=tls_ctx(certs.other_ca.cert), timeout=10)
        with LCDGrpcClient(f"grpcs://127.0.0.1:{tls_server.grpc_port}", ca=certs.other_ca.cert, timeout=10, retries=0) as c:
            with pytest.raises(LCDError) as info:
                c.model_card()
        assert info.value.code == "UNAVAILABLE"

    def test_the_health_port_is_plain_http(self, tls_server):
        assert httpx.get(tls_server.health_url + "/readyz", timeout=10).json()["ready"]
        assert httpx.get(tls_server.health_url + "/healthz", timeout=10).status_code == 200
        assert httpx.get(tls_server.health_url + "/models", timeout=10).status_code == 404  # health only


class TestMutualTLS:
    def test_every_client_works_with_a_client_certificate(self, mtls_server, certs):
        x, key = patches(), "reader-key"
        mine = {"ca": certs.ca.cert, "cert": certs.client.cert, "key": certs.client.key}
        with LCDClient(mtls_server.url, api_key=key, timeout=60, **mine) as c:
            a = c.describe_points(patches=x)
        with LCDGrpcClient(f"grpcs://127.0.0.1:{mtls_server.grpc_port}", api_key=key, timeout=60, **mine) as c:
            np.testing.assert_array_equal(c.describe_points(patches=x), a)
        import tritonclient.grpc as tg
        import tritonclient.http as th

        inp = th.InferInput("points", list(x.shape), "FP32")
        inp.set_data_from_numpy(x)
        h = th.InferenceServerClient(f"127.0.0.1:{mtls_server.port}", ssl=True,
                                     ssl_context_factory=lambda: tls_ctx(certs.ca.cert, certs.client.cert, certs.client.key))  # fmt: skip
        np.testing.assert_array_equal(h.infer("point_encoder", [inp], headers={"Authorization": f"Bearer {key}"}).as_numpy("descriptors"), a)
        h.close()
        inp = tg.InferInput("points", list(x.shape), "FP32")
        inp.set_data_from_numpy(x)
        with tg.InferenceServerClient(f"127.0.0.1:{mtls_server.grpc_port}", ssl=True, root_certificates=str(certs.ca.cert),
                                      private_key=str(certs.client.key), certificate_chain=str(certs.client.cert)) as g:  # fmt: skip
            np.testing.assert_array_equal(g.infer("point_encoder", [inp], headers={"authorization": f"Bearer {key}"}).as_numpy("descriptors"), a)

    def test_the_cli_reads_its_certificates_from_the_environment(self, mtls_server, certs, tmp_path, monkeypatch, capsys):
        """``lcd`` commands over https:// and grpcs:// with LCD_TLS_CA / LCD_TLS_CLIENT_CERT / LCD_TLS_CLIENT_KEY / LCD_API_KEY."""
        from lcd.cli import main

        x = patches()
        np.save(tmp_path / "pts.npy", x)
        with LCDClient(mtls_server.url, api_key="reader-key", timeout=60, ca=certs.ca.cert, cert=certs.client.cert, key=certs.client.key) as c:
            want = c.describe_points(patches=x)
        monkeypatch.setenv("LCD_API_KEY", "reader-key")
        monkeypatch.setenv("LCD_TLS_CA", str(certs.ca.cert))
        monkeypatch.setenv("LCD_TLS_CLIENT_CERT", str(certs.client.cert))
        monkeypatch.setenv("LCD_TLS_CLIENT_KEY", str(certs.client.key))
        for url in (mtls_server.url, f"grpcs://127.0.0.1:{mtls_server.grpc_port}"):
            main(["describe", str(tmp_path / "pts.npy"), "--server", url, "--out", str(tmp_path / "d.npy")])
            capsys.readouterr()
            np.testing.assert_array_equal(np.load(tmp_path / "d.npy"), want)
        monkeypatch.delenv("LCD_TLS_CLIENT_CERT")
        monkeypatch.delenv("LCD_TLS_CLIENT_KEY")
        with pytest.raises(SystemExit) as info:  # the server asks for a client certificate: a clear error, exit 1
            main(["describe", str(tmp_path / "pts.npy"), "--server", mtls_server.url, "--timeout", "10"])
        assert info.value.code == 1
        assert capsys.readouterr().err.strip()

    def test_no_client_certificate_is_refused(self, mtls_server, certs):
        with pytest.raises(httpx.HTTPError):
            httpx.get(mtls_server.url + "/readyz", verify=tls_ctx(certs.ca.cert), timeout=10).raise_for_status()
        with LCDGrpcClient(f"grpcs://127.0.0.1:{mtls_server.grpc_port}", ca=certs.ca.cert, api_key="reader-key", timeout=10, retries=0) as c:
            with pytest.raises(LCDError) as info:
                c.model_card()
        assert info.value.code == "UNAVAILABLE"

    def test_a_certificate_of_another_ca_is_refused(self, mtls_server, certs):
        with pytest.raises(httpx.HTTPError):
            httpx.get(mtls_server.url + "/readyz", verify=tls_ctx(certs.ca.cert, certs.stranger.cert, certs.stranger.key), timeout=10).raise_for_status()

    def test_probes_use_the_health_port(self, mtls_server):
        assert httpx.get(mtls_server.health_url + "/readyz", timeout=10).status_code == 200


class TestStartUp:
    @pytest.mark.parametrize("case", ["missing cert", "key of another certificate", "key only", "client CA without a certificate", "not PEM"])
    def test_bad_tls_settings_stop_start_up_saying_why(self, bundle_dir, certs, tmp_path, case):
        import subprocess
        import sys

        (tmp_path / "junk.pem").write_text("not a certificate")
        env = {
            "missing cert": {"LCD_TLS_CERT": str(tmp_path / "nope.crt"), "LCD_TLS_KEY": str(certs.server.key)},
            "key of another certificate": {"LCD_TLS_CERT": str(certs.server.cert), "LCD_TLS_KEY": str(certs.client.key)},
            "key only": {"LCD_TLS_KEY": str(certs.server.key)},
            "client CA without a certificate": {"LCD_TLS_CLIENT_CA": str(certs.ca.cert)},
            "not PEM": {"LCD_TLS_CERT": str(tmp_path / "junk.pem"), "LCD_TLS_KEY": str(certs.server.key)},
        }[case]
        says = {"missing cert": "does not exist", "key of another certificate": "cannot be used together", "key only": "needs both",
                "client CA without a certificate": "LCD_TLS_CLIENT_CA is set", "not PEM": "is not a PEM file"}[case]  # fmt: skip
        full = {k: v for k, v in os.environ.items() if not k.startswith("LCD_")} | env | {"LCD_PORT": str(free_port()), "LCD_GRPC_PORT": str(free_port())}
        r = subprocess.run([sys.executable, "-m", "lcd.cli", "serve", "--model", str(bundle_dir), "--data-dir", str(tmp_path / "d")], env=full,
                           capture_output=True, text=True, timeout=120)  # fmt: skip
        assert r.returncode == 1 and says in r.stderr, r.stderr[-2000:]


@pytest.fixture(scope="module")
def keyed(bundle_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("roles")
    keys = root / "keys.txt"
    keys.write_text("# role per key\nreader-1:read\nwriter-1:write\nbare-key\n")
    s = start(bundle_dir, root, {"LCD_API_KEYS_FILE": str(keys)})
    s.keys_file = keys
    yield s
    assert s.stop() == 0, s.log()


class TestRoles:
    def test_read_keys_read_and_cannot_write(self, keyed, clouds, scene):
        cloud = crop(clouds[3], 1.0)
        with LCDClient(keyed.url, api_key="writer-1", timeout=60) as w:
            w.add_submap("roles-a", cloud)
        for make in (lambda k: LCDClient(keyed.url, api_key=k, timeout=60, retries=0), lambda k: LCDGrpcClient(f"127.0.0.1:{keyed.grpc_port}", api_key=k, timeout=60, retries=0)):
            with make("reader-1") as r:
                assert r.describe_points(patches=point_patches(1)).shape[0] == 1
                assert r.search_submaps(scene.frame(3).color, k=1)[0]["id"] == "roles-a" and r.get_submap("roles-a")["id"] == "roles-a"
                for write in (lambda: r.add_submap("roles-b", cloud), lambda: r.delete_submap("roles-a")):
                    with pytest.raises(LCDError) as info:
                        write()
                    assert info.value.status == 403 and info.value.code == "PERMISSION_DENIED"
                    assert "'write' role" in info.value.message and "'read' role" in info.value.message
            with make("bare-key") as b:  # a key without a role is a write key, as before roles
                b.add_submap("roles-bare", cloud)
                b.delete_submap("roles-bare")
        assert "roles-a" in {x["id"] for x in LCDClient(keyed.url, api_key="reader-1").list_submaps()}

    def test_the_open_inference_protocol_takes_read_keys(self, keyed):
        import tritonclient.http as th

        x = point_patches(1)
        inp = th.InferInput("points", list(x.shape), "FP32")
        inp.set_data_from_numpy(x)
        c = th.InferenceServerClient(f"127.0.0.1:{keyed.port}")
        assert c.infer("point_encoder", [inp], headers={"Authorization": "Bearer reader-1"}).as_numpy("descriptors").shape == (1, 256)
        c.close()

    def test_audit_lines_and_written_by(self, keyed, clouds):
        from lcd.server.auth import fingerprint

        cloud = crop(clouds[1], 1.0)
        with LCDClient(keyed.url, api_key="writer-1", timeout=60) as w:
            record = w.add_submap("audited", cloud)
            w.delete_submap("audited")
        with LCDGrpcClient(f"127.0.0.1:{keyed.grpc_port}", api_key="reader-1", timeout=60, retries=0) as r:
            with pytest.raises(LCDError):
                r.delete_submap("audited")
        assert record["written_by"] == fingerprint("writer-1")
        time.sleep(0.3)
        lines = [json.loads(line.split("lcd.audit: ", 1)[1]) for line in keyed.log().splitlines() if "lcd.audit: " in line]
        mine = [x for x in lines if x["submap_id"] == "audited"]
        assert [(x["transport"], x["route"], x["outcome"]) for x in mine] == [
            ("rest", "POST /submaps", 200), ("rest", "DELETE /submaps/{id}", 200), ("grpc", "/lcd.v1.LCD/DeleteSubmap", "PERMISSION_DENIED")]
        assert all(x["key"].startswith("sha256:") and x["client"] and x["time"].endswith("Z") for x in mine)
        assert "writer-1" not in keyed.log() and "reader-1" not in keyed.log()  # keys are never logged
        metrics = httpx.get(keyed.url + "/metrics", headers={"Authorization": "Bearer reader-1"}).text
        assert 'lcd_auth_requests_total{outcome="permission_denied",role="read"}' in metrics
        assert 'lcd_submap_writes_total{outcome="200",route="POST /submaps"}' in metrics


class TestRotation:
    def test_sighup_swaps_keys_without_dropping_a_call(self, bundle_dir, tmp_path, scene):
        keys = tmp_path / "keys.txt"
        keys.write_text("old-key:write\n")
        srv = start(bundle_dir, tmp_path, {"LCD_API_KEYS_FILE": str(keys)})
        try:
            result = {}

            def slow():  # a large request in flight while the keys change
                with LCDClient(srv.url, api_key="old-key", timeout=120) as c:
                    result["depth"] = c.complete_depth(scene.frame(0).color, np.array([[40.0, 30.0]], np.float32), np.array([1.5], np.float32),
                                                       scene.intrinsics, grid=40)  # fmt: skip

            t = threading.Thread(target=slow)
            t.start()
            time.sleep(0.2)
            keys.write_text("new-key:read\n")
            os.kill(srv.proc.pid, signal.SIGHUP)
            t.join(120)
            assert result["depth"].shape == scene.frame(0).depth.shape  # the call that was in flight completed
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and httpx.get(srv.url + "/models", headers={"Authorization": "Bearer new-key"}).status_code != 200:
                time.sleep(0.1)
            assert httpx.get(srv.url + "/models", headers={"Authorization": "Bearer new-key"}).status_code == 200
            assert httpx.get(srv.url + "/models", headers={"Authorization": "Bearer old-key"}).status_code == 401
            assert httpx.delete(srv.url + "/submaps/x", headers={"Authorization": "Bearer new-key"}).status_code == 403
            keys.write_text("broken:READ\n")  # a bad file keeps the keys in force
            os.kill(srv.proc.pid, signal.SIGHUP)
            time.sleep(0.5)
            assert httpx.get(srv.url + "/models", headers={"Authorization": "Bearer new-key"}).status_code == 200
            assert "API keys not reloaded" in srv.log() and "API keys reloaded (1 keys)" in srv.log()
        finally:
            assert srv.stop() == 0, srv.log()

    def test_an_empty_keys_file_filled_later_guards_grpc_too(self, bundle_dir, tmp_path):
        """A keys file with no keys yet leaves the server open; once keys are added and SIGHUP sent, gRPC asks for them
        as REST does (the gRPC auth interceptor is installed whenever keys are configured, even while none are in force)."""
        keys = tmp_path / "keys.txt"
        keys.write_text("# no keys yet\n")
        srv = start(bundle_dir, tmp_path, {"LCD_API_KEYS_FILE": str(keys)})
        try:
            url = f"127.0.0.1:{srv.grpc_port}"
            with LCDGrpcClient(url, timeout=30, retries=0) as c:
                assert c.model_card()["name"]
            keys.write_text("late-key:read\n")
            os.kill(srv.proc.pid, signal.SIGHUP)
            wait_for(lambda: "API keys reloaded (1 keys)" in srv.log(), 10)
            with LCDGrpcClient(url, timeout=30, retries=0) as c:
                with pytest.raises(LCDError) as info:
                    c.model_card()
            assert info.value.code == "UNAUTHENTICATED"
            with LCDGrpcClient(url, api_key="late-key", timeout=30, retries=0) as c:
                assert c.model_card()["name"]
        finally:
            assert srv.stop() == 0, srv.log()

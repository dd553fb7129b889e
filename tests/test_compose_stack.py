"""The compose deployment built and run for real: deploy/compose.replicas.yaml with its offline
override (deploy/compose.offline.yaml) under podman-compose, on the images deploy/offline-images.sh
builds with no container registry (a Debian base by debootstrap, Debian's postgresql-15 and nginx).

- ``/readyz`` and gRPC health answer through nginx on 127.0.0.1;
- a submap written through nginx is read back 20 times, and both replicas answer (nginx's
  ``X-LCD-Upstream`` header against the containers' addresses on the compose network);
- one replica container killed: reads through nginx keep answering, from the other one;
- ``down`` and ``up`` again with the volumes kept: the submap is still there;
- the service image runs as a non-root user, its health check passes, it has no torch, and its
  size is reported (with the build and start-up times) at the end of the run.

One compose project of the test's own on free loopback ports, and only 127.0.0.1 is called;
``down -v`` at the end, also when a test fails. Skipped, saying why, where podman or podman-compose
is missing or cannot run a container (the script's exit status 3). ``-m "not compose"`` deselects it.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import subprocess
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from lcd import arrays
from lcdtest.servers import free_port

pytestmark = [pytest.mark.compose, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "deploy" / "offline-images.sh"
FILES = ["-f", "deploy/compose.replicas.yaml", "-f", "deploy/compose.offline.yaml"]
SERVICE_IMAGE = "localhost/lcd-service:latest"
REPLICAS = ("lcd-a", "lcd-b")
READS = 20
BUILD_TIMEOUT_S = 1800  # a cold machine: debootstrap, then every package from the mirrors
READY_TIMEOUT_S = 240
# the goal (issue 43): what docker/Dockerfile leaves out keeps it below (torch alone would add about 800 MB)
MAX_IMAGE_MB = 700


class Stack:
    """One compose project: its commands, containers and the URL nginx publishes on 127.0.0.1."""

    def __init__(self, env: dict[str, str]):
        self.env = env
        self.project = f"lcd-compose-test-{os.getpid()}"
        self.url = f"http://127.0.0.1:{env['LCD_LB_REST_PORT']}"
        self.grpc_target = f"127.0.0.1:{env['LCD_LB_GRPC_PORT']}"
        # no proxy from the environment: every request goes to nginx on 127.0.0.1
        self.http = httpx.Client(base_url=self.url, trust_env=False, timeout=30)
        self.figures: dict[str, str] = {}

    def run(self, *cmd: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess:
        out = subprocess.run(cmd, cwd=ROOT, env=self.env, capture_output=True, text=True, timeout=timeout)
        if check and out.returncode != 0:
            raise AssertionError(f"{' '.join(cmd)}: exit {out.returncode}\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
        return out

    def compose(self, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
        return self.run("podman-compose", "-p", self.project, *FILES, *args, timeout=timeout)

    def container(self, service: str) -> str:
        """The container of a compose service (podman-compose's labels), running or not."""
        names = self.run("podman", "ps", "-a", "--format", "{{.Names}}", "--filter", f"label=io.podman.compose.project={self.project}",
                         "--filter", f"label=io.podman.compose.service={service}").stdout.split()  # fmt: skip
        assert len(names) == 1, f"{service}: containers {names}"
        return names[0]

    def address(self, service: str) -> str:
        """The service's REST address on the compose network, as nginx's $upstream_addr names it."""
        nets = json.loads(self.run("podman", "inspect", "--format", "{{json .NetworkSettings.Networks}}", self.container(service)).stdout)
        ips = [n["IPAddress"] for n in nets.values() if n.get("IPAddress")]
        assert len(ips) == 1, f"{service}: addresses {ips}"
        return f"{ips[0]}:8000"

    def healthy(self, service: str) -> bool:
        """Runs the container's health check (podman schedules them with systemd timers: without systemd
        they run only when asked) and says whether it passed."""
        return self.run("podman", "healthcheck", "run", self.container(service), timeout=60, check=False).returncode == 0

    def wait_ready(self) -> float:
        """Seconds until both replicas pass their health check and nginx has answered /readyz from each.
        podman-compose starts every container at once with podman < 4.6 (it cannot wait for
        `service_healthy`), so nginx may try a replica before it listens and set it aside for its
        fail_timeout (10 s): this is where the stack's start-up is waited for."""
        t0, last, answered = time.monotonic(), "no answer", set()
        while time.monotonic() - t0 < READY_TIMEOUT_S:
            try:
                r = self.http.get("/readyz", timeout=5)
                last = f"{r.status_code} {r.text[:200]}"
                upstream = r.headers.get("x-lcd-upstream", "")
                if r.status_code == 200 and "," not in upstream:
                    answered.add(upstream)
                if answered == {self.address(s) for s in REPLICAS} and all(self.healthy(s) for s in REPLICAS):
                    return time.monotonic() - t0
            except httpx.HTTPError as e:
                last = repr(e)
            time.sleep(0.5)
        logs = {s: self.run("podman", "logs", "--tail", "30", self.container(s), check=False).stderr[-2000:] for s in ("postgres", *REPLICAS, "lb")}
        raise AssertionError(f"not ready after {READY_TIMEOUT_S} s (answered by {sorted(answered)}, last /readyz: {last})\n{logs}")


def build_images(env: dict[str, str]) -> tuple[str | None, float]:
    """Runs deploy/offline-images.sh; returns the CONTAINERS_CONF it chose (or None) and its seconds.
    Skips the module when the script says this machine cannot build or run containers."""
    t0 = time.monotonic()
    out = subprocess.run(["bash", str(SCRIPT)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=BUILD_TIMEOUT_S)
    took = time.monotonic() - t0
    if out.returncode == 3:
        pytest.skip(f"the compose stack cannot be built here: {(out.stderr.strip().splitlines() or ['exit status 3'])[-1]}")
    assert out.returncode == 0, f"deploy/offline-images.sh: exit {out.returncode}\n{out.stdout[-4000:]}\n{out.stderr[-4000:]}"
    chosen = re.search(r"using CONTAINERS_CONF=(\S+)", out.stdout)
    return (chosen[1] if chosen else None), took


def remove_leftovers(env: dict[str, str]) -> None:
    """Takes down the stacks of earlier runs of this test that were killed before their own ``down -v``
    (their pid is gone): their containers would hold memory, volumes and the network."""
    projects = subprocess.run(["podman", "ps", "-a", "--format", '{{index .Labels "io.podman.compose.project"}}'],
                              env=env, capture_output=True, text=True, timeout=60).stdout.split()  # fmt: skip
    for project in set(projects):
        m = re.fullmatch(r"lcd-compose-test-(\d+)", project)
        if m and not Path(f"/proc/{m[1]}").exists():
            subprocess.run(["podman-compose", "-p", project, *FILES, "down", "-v"], cwd=ROOT, env=env, capture_output=True, timeout=300)


@pytest.fixture(scope="module")
def stack(request) -> Stack:
    if shutil.which("podman") is None:
        pytest.skip("podman is not installed (apt-get install podman runc debootstrap): the compose stack is not run")
    if shutil.which("podman-compose") is None:
        pytest.skip("podman-compose is not installed (pip install podman-compose, or the dev extra): the compose stack is not run")
    env = dict(os.environ)
    # ports of the test's own, and a database password that is not the default one
    env.update(LCD_LB_REST_PORT=str(free_port()), LCD_LB_GRPC_PORT=str(free_port()), LCD_PG_PASSWORD=secrets.token_hex(8), LCD_API_KEYS="")
    conf, built_s = build_images(env)
    if conf and not env.get("CONTAINERS_CONF"):
        env["CONTAINERS_CONF"] = conf
    remove_leftovers(env)
    s = Stack(env)
    s.figures["images built (deploy/offline-images.sh)"] = f"{built_s:.0f} s"

    def down():
        s.http.close()
        t0 = time.monotonic()
        s.compose("down", "-v", timeout=300)
        s.figures["down -v"] = f"{time.monotonic() - t0:.0f} s"
        left = s.run("podman", "ps", "-a", "-q", "--filter", f"label=io.podman.compose.project={s.project}").stdout.split()
        assert not left, f"containers left after down -v: {left}"
        # the figures go to the terminal past pytest's capture, also under -q
        plugins = request.config.pluginmanager
        reporter, capture = plugins.get_plugin("terminalreporter"), plugins.get_plugin("capturemanager")
        if reporter is not None and capture is not None:
            with capture.global_and_fixture_disabled():
                reporter.write_line("\ncompose stack: " + ", ".join(f"{k} {v}" for k, v in s.figures.items()))

    request.addfinalizer(down)  # before `up`: a stack that comes up half-way is taken down too
    t0 = time.monotonic()
    s.compose("up", "-d")
    ready = s.wait_ready()
    s.figures["up -d"] = f"{time.monotonic() - t0 - ready:.0f} s"
    s.figures["then ready through nginx"] = f"{ready:.0f} s"
    return s


@pytest.fixture(scope="module")
def submap(stack, scene) -> dict:
    """A submap written through nginx: its record as the write answered it."""
    from lcd.patches import cloud_from_frame

    cloud = cloud_from_frame(scene.frame(0), stride=1)  # (M, 6) float32
    r = stack.http.post("/submaps", json={"id": "compose-room", "cloud": arrays.encode(np.ascontiguousarray(cloud)), "metadata": {"floor": 2}}, timeout=180)
    assert r.status_code == 200, r.text
    record = r.json()
    assert record["id"] == "compose-room" and record["num_points"] == len(cloud) and record["num_descriptors"] > 0
    return record


def read(stack: Stack, submap_id: str) -> tuple[int | None, str, dict | None]:
    """(status or None on a transport error, nginx's X-LCD-Upstream, JSON body)."""
    try:
        r = stack.http.get(f"/submaps/{submap_id}")
    except httpx.HTTPError as e:
        return None, repr(e), None
    return r.status_code, r.headers.get("x-lcd-upstream", ""), r.json() if r.status_code == 200 else None


class TestStack:
    def test_ready_through_nginx(self, stack):
        r = stack.http.get("/readyz")
        assert r.status_code == 200 and r.json()["ready"] is True and r.json()["model"] == "lcd-d256"
        assert r.headers["x-lcd-upstream"] in {stack.address(s) for s in REPLICAS}

    def test_grpc_health_through_nginx(self, stack):
        import grpc
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        with grpc.insecure_channel(stack.grpc_target, options=[("grpc.enable_http_proxy", 0)]) as channel:
            reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
        assert reply.status == health_pb2.HealthCheckResponse.SERVING

    def test_service_image(self, stack):
        container = stack.container("lcd-a")
        image = json.loads(stack.run("podman", "image", "inspect", SERVICE_IMAGE).stdout)[0]
        assert image["Config"]["User"] not in ("", "root", "0")
        assert stack.run("podman", "exec", container, "id", "-u").stdout.strip() != "0"
        assert "/readyz" in " ".join(image["Healthcheck"]["Test"])  # kept: built in the docker format
        no_torch = "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)"
        stack.run("podman", "exec", container, "python", "-c", no_torch)
        stack.run("podman", "exec", container, "test", "-f", "/app/models/lcd-d256/model.json")
        size_mb = image["Size"] / 1e6
        stack.figures["service image"] = f"{size_mb:.0f} MB"
        assert size_mb <= MAX_IMAGE_MB, f"{SERVICE_IMAGE} is {size_mb:.0f} MB"

    def test_every_health_check_passes(self, stack):
        for service in ("postgres", *REPLICAS, "lb"):
            assert stack.healthy(service), service
            status = stack.run("podman", "inspect", "--format", "{{.State.Health.Status}}", stack.container(service)).stdout.strip()
            assert status == "healthy", service

    def test_a_submap_is_read_back_from_both_replicas(self, stack, submap):
        answers = [read(stack, submap["id"]) for _ in range(READS)]
        assert [status for status, _, _ in answers] == [200] * READS, answers
        assert all(body == submap for _, _, body in answers)
        assert {upstream for _, upstream, _ in answers} == {stack.address(s) for s in REPLICAS}

    def test_reads_go_on_when_a_replica_is_killed(self, stack, submap):
        survivor, killed = stack.address("lcd-a"), stack.container("lcd-b")
        stack.run("podman", "kill", killed)
        t0 = time.monotonic()
        answers = [read(stack, submap["id"]) for _ in range(READS)]
        stack.figures[f"{READS} reads after a replica was killed"] = f"{time.monotonic() - t0:.1f} s"
        # still down (a killed container is not restarted), so every answer below is the survivor's
        assert stack.run("podman", "inspect", "--format", "{{.State.Status}}", killed).stdout.strip() == "exited"
        failed = [a for a in answers if a[0] != 200]
        assert len(failed) <= 1, failed
        # every answer came from the survivor, some of them after nginx tried the dead one first
        assert all(upstream.split(", ")[-1] == survivor and body == submap for status, upstream, body in answers if status == 200), answers

    def test_the_submap_survives_down_and_up(self, stack, submap):
        volumes = ["podman", "volume", "ls", "-q", "--filter", f"label=io.podman.compose.project={stack.project}"]
        before = set(stack.run(*volumes).stdout.split())
        stack.compose("down", timeout=300)
        assert set(stack.run(*volumes).stdout.split()) == before and len(before) == 3  # pg-data and each replica's
        t0 = time.monotonic()
        stack.compose("up", "-d")
        ready = stack.wait_ready()
        stack.figures["up again"] = f"{time.monotonic() - t0:.0f} s"
        answers = [read(stack, submap["id"]) for _ in range(4)]
        assert [body for _, _, body in answers] == [submap] * 4, answers
        assert {upstream for _, upstream, _ in answers} == {stack.address(s) for s in REPLICAS}
        assert ready < READY_TIMEOUT_S

"""Static checks of deploy/: the replicas compose file, its nginx load balancer and the Kubernetes manifests.

No Docker engine, nginx or cluster runs here. Ports, paths, limits and timeouts are read from
the server's Settings defaults and from docker/Dockerfile, so the deployment files cannot drift
from the service silently.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path, PurePosixPath
from urllib.parse import urlsplit

import pytest

yaml = pytest.importorskip("yaml")

from lcd.server.settings import Settings  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
COMPOSE = DEPLOY / "compose.replicas.yaml"
OFFLINE = DEPLOY / "compose.offline.yaml"
SCRIPT = DEPLOY / "offline-images.sh"
NGINX = DEPLOY / "nginx.conf"
K8S = DEPLOY / "kubernetes"
DOCKERFILE = ROOT / "docker" / "Dockerfile"
# every file under deploy/, and the test class that checks it
COVERED = {
    "compose.replicas.yaml": "TestCompose",
    "compose.offline.yaml": "TestComposeOffline",
    "offline-images.sh": "TestOfflineImages",
    "offline/python.Containerfile": "TestOfflineImages",
    "offline/postgres.Containerfile": "TestPostgresStandIn",
    "offline/postgres-entrypoint.sh": "TestPostgresStandIn",
    "offline/nginx.Containerfile": "TestNginxStandIn",
    "offline/containers.conf": "TestOfflineImages",
    "nginx.conf": "TestNginx",
    "kubernetes/deployment.yaml": "TestDeployment",
    "kubernetes/service.yaml": "TestService",
    "kubernetes/hpa.yaml": "TestHPA",
    "kubernetes/secret.example.yaml": "TestSecret",
    "kubernetes/tls-secret.example.yaml": "TestTlsSecret",
    "kubernetes/inferenceservice.yaml": "TestInferenceService",
}


def default(name: str):
    """A Settings field's default, not the environment's value."""
    return Settings.model_fields[name].get_default(call_default_factory=True)


def seconds(value: str) -> float:
    """nginx / compose durations: 30s, 10m, 1h or a bare number of seconds."""
    m = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|m|h)?", str(value))
    assert m, f"not a duration: {value!r}"
    return float(m[1]) * {"ms": 1e-3, "s": 1, None: 1, "m": 60, "h": 3600}[m[2]]


def nbytes(value: str) -> int:
    m = re.fullmatch(r"(\d+)([kKmMgG])?", value)
    assert m, f"not a size: {value!r}"
    return int(m[1]) * {None: 1, "k": 2**10, "m": 2**20, "g": 2**30}[m[2] and m[2].lower()]


def published(port) -> tuple[int, int]:
    """(host port, container port) of a compose `ports` entry; a host port `${NAME:-N}` gives its default N."""
    *_, host, container = re.sub(r"\$\{(\w+):-(\d+)\}", r"\2", str(port)).split(":")
    return int(host), int(container)


def script_vars() -> dict[str, str]:
    """The plain assignments of deploy/offline-images.sh (name=value, $name expanded), e.g. the image tags."""
    found: dict[str, str] = {}
    for name, value in re.findall(r"^(\w+)=([^\s$({]*(?:\$\w+[^\s$({]*)*)$", SCRIPT.read_text(), re.M):
        if all(ref in found for ref in re.findall(r"\$(\w+)", value)):  # those built on ${...} defaults are left out
            found[name] = re.sub(r"\$(\w+)", lambda m: found[m[1]], value)
    return found


def workdir() -> PurePosixPath:
    """WORKDIR of the Dockerfile's runtime (last) stage."""
    runtime = DOCKERFILE.read_text().split("\nFROM ")[-1]
    return PurePosixPath(re.findall(r"^WORKDIR\s+(\S+)", runtime, re.M)[-1])


def image_uid() -> int:
    return int(re.search(r"useradd\b.*--uid (\d+)", DOCKERFILE.read_text())[1])


def check_lcd_env(names_values: dict[str, str | None]) -> None:
    """LCD_* names are Settings fields (LCD_X -> x) and the plain values parse as Settings."""
    fields = set(Settings.model_fields)
    for key in names_values:
        assert key.startswith("LCD_"), key
        if key == "LCD_SUBMAP_STORE" and "submap_store" not in fields:
            continue  # checked (or skipped, saying why) by the test_submap_store_is_a_setting tests
        assert key[4:].lower() in fields, f"{key} is not a setting of lcd.server.settings.Settings"
    plain = {k[4:].lower(): v for k, v in names_values.items() if v is not None and "${" not in str(v) and k[4:].lower() in fields}
    Settings(**plain)


def submap_store_field_or_skip() -> None:
    if "submap_store" not in Settings.model_fields:
        pytest.skip("lcd.server.settings.Settings has no submap_store field yet (issue 13 item 3): LCD_SUBMAP_STORE is not checked as a setting")


# --- nginx.conf: a small parser of its block structure ---------------------------------


def parse_nginx(text: str) -> list:
    """Directives as (name, args, children or None); comments dropped, quotes kept as one token."""
    tokens = re.findall(r'"[^"]*"|\'[^\']*\'|[{};]|[^\s{};"\']+', re.sub(r"(?m)#.*$", "", text))
    stack: list[list] = [[]]
    words: list[str] = []
    for tok in tokens:
        if tok == ";":
            stack[-1].append((words[0], words[1:], None))
            words = []
        elif tok == "{":
            block: list = []
            stack[-1].append((words[0], words[1:], block))
            stack.append(block)
            words = []
        elif tok == "}":
            assert not words, f"directive without ';' before '}}': {words}"
            stack.pop()
        else:
            words.append(tok)
    assert len(stack) == 1 and not words, "unbalanced braces in nginx.conf"
    return stack[0]


def find(block: list, name: str) -> list:
    return [d for d in block if d[0] == name]


def one(block: list, name: str):
    found = find(block, name)
    assert len(found) == 1, f"{name}: {len(found)} directives"
    return found[0]


# --- fixtures ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


@pytest.fixture(scope="module")
def services(compose) -> dict:
    return compose["services"]


@pytest.fixture(scope="module")
def replicas(services) -> dict:
    """The `lcd serve` services: those built from docker/Dockerfile."""
    found = {name: s for name, s in services.items() if "build" in s and (COMPOSE.parent / s["build"]["context"] / s["build"]["dockerfile"]).resolve() == DOCKERFILE}
    assert found, "no service is built from docker/Dockerfile"
    return found


@pytest.fixture(scope="module")
def lb(services) -> tuple[str, dict]:
    found = [(name, s) for name, s in services.items() if "nginx" in str(s.get("image", ""))]
    assert len(found) == 1, "one nginx load balancer"
    return found[0]


@pytest.fixture(scope="module")
def http() -> list:
    return one(parse_nginx(NGINX.read_text()), "http")[2]


@pytest.fixture(scope="module")
def manifests() -> dict[str, list[dict]]:
    return {p.name: [d for d in yaml.safe_load_all(p.read_text()) if d] for p in sorted(K8S.glob("*.yaml"))}


def by_kind(manifests, kind: str) -> dict:
    found = [d for docs in manifests.values() for d in docs if d["kind"] == kind]
    assert len(found) == 1, f"{kind}: {len(found)} objects"
    return found[0]


@pytest.fixture(scope="module")
def deployment(manifests) -> dict:
    return by_kind(manifests, "Deployment")


@pytest.fixture(scope="module")
def container(deployment) -> dict:
    containers = deployment["spec"]["template"]["spec"]["containers"]
    assert len(containers) == 1
    return containers[0]


@pytest.fixture(scope="module")
def container_ports(container) -> dict[str, int]:
    return {p["name"]: p["containerPort"] for p in container["ports"]}


def resolve_port(port, container_ports: dict[str, int]) -> int:
    """A probe's or Service's port (name or number) -> the container port number."""
    if isinstance(port, int):
        assert port in container_ports.values(), f"port {port} is not a container port"
        return port
    assert port in container_ports, f"port name {port!r} is not a container port ({sorted(container_ports)})"
    return container_ports[port]


def env_of(container) -> dict[str, dict]:
    return {e["name"]: e for e in container["env"]}


# --- tests -------------------------------------------------------------------------------


def test_every_deploy_file_is_covered():
    files = {p.relative_to(DEPLOY).as_posix() for p in DEPLOY.rglob("*") if p.is_file()}
    assert files == set(COVERED), f"not covered: {sorted(files - set(COVERED))}; missing: {sorted(set(COVERED) - files)}"
    for cls in COVERED.values():
        assert cls in globals(), cls


class TestCompose:
    def test_postgres(self, services, compose):
        pg = services["postgres"]
        assert str(pg["image"]).startswith("postgres:15")
        env = pg["environment"]
        assert env["POSTGRES_USER"] == env["POSTGRES_DB"] == "lcd" and env["POSTGRES_PASSWORD"]
        mounts = [str(v).split(":") for v in pg["volumes"]]
        assert any(src in (compose.get("volumes") or {}) and dst == "/var/lib/postgresql/data" for src, dst, *_ in mounts)
        assert "pg_isready" in " ".join(pg["healthcheck"]["test"])
        assert "ports" not in pg, "the database is for the replicas only"

    def test_two_or_more_replicas_on_the_postgres_store(self, replicas, services):
        assert len(replicas) >= 2
        pg = services["postgres"]["environment"]
        for name, s in replicas.items():
            url = urlsplit(s["environment"]["LCD_SUBMAP_STORE"])
            assert url.scheme in ("postgresql", "postgres"), name
            assert url.hostname == "postgres" and url.port == 5432 and url.path == f"/{pg['POSTGRES_DB']}", name
            assert url.username == pg["POSTGRES_USER"] and url.password == pg["POSTGRES_PASSWORD"], name
            assert s["depends_on"]["postgres"]["condition"] == "service_healthy", name

    def test_replicas_build_the_image(self, replicas):
        for name, s in replicas.items():
            assert (COMPOSE.parent / s["build"]["context"]).resolve() == ROOT, name

    def test_replicas_listen_on_all_interfaces_inside_the_network(self, replicas):
        for name, s in replicas.items():
            assert s["environment"]["LCD_HOST"] == "0.0.0.0", name
            assert "ports" not in s, f"{name}: only the load balancer publishes ports"

    def test_replica_environment_names_settings(self, replicas):
        for s in replicas.values():
            check_lcd_env(s["environment"])
            assert "LCD_API_KEYS" in s["environment"]

    def test_submap_store_is_a_setting(self):
        submap_store_field_or_skip()
        assert "submap_store" in Settings.model_fields

    def test_replica_healthcheck_and_drain(self, replicas):
        for name, s in replicas.items():
            test = " ".join(s["healthcheck"]["test"])
            assert "/readyz" in test and f":{default('port')}/" in test and "curl" not in test, name
            drain = float(s["environment"].get("LCD_DRAIN_TIMEOUT_S", default("drain_timeout_s")))
            assert seconds(s["stop_grace_period"]) > drain, name
            assert s["restart"] == "unless-stopped", name

    def test_replicas_do_not_share_a_data_folder(self, replicas, compose):
        data_dir = workdir() / default("data_dir").as_posix()
        sources = []
        for name, s in replicas.items():
            mounts = [str(v).split(":") for v in s.get("volumes", [])]
            at_data = [src for src, dst, *_ in mounts if PurePosixPath(dst) == data_dir]
            assert len(at_data) == 1 and at_data[0] in (compose.get("volumes") or {}), name
            sources += at_data
        assert len(set(sources)) == len(sources)

    def test_lb_depends_on_every_replica(self, lb, replicas):
        _, s = lb
        assert {r: s["depends_on"][r]["condition"] for r in replicas} == {r: "service_healthy" for r in replicas}

    def test_lb_publishes_one_rest_and_one_grpc_port_on_loopback(self, lb):
        _, s = lb
        assert all(str(p).startswith("127.0.0.1:") for p in s["ports"])
        pairs = {published(p) for p in s["ports"]}
        assert pairs == {(default("port"), default("port")), (default("grpc_port"), default("grpc_port"))}

    def test_lb_host_ports_can_be_moved(self, lb):
        # tests/test_compose_stack.py runs the stack on free ports beside other servers
        _, s = lb
        moved = {re.search(r"\$\{(\w+):-\d+\}", str(p))[1]: published(p)[1] for p in s["ports"]}
        assert moved == {"LCD_LB_REST_PORT": default("port"), "LCD_LB_GRPC_PORT": default("grpc_port")}

    def test_only_loopback_is_published(self, services, compose):
        for name, s in services.items():
            for p in s.get("ports", []):
                assert str(p).startswith("127.0.0.1:"), f"{name}: {p}"
        assert "set API keys" in COMPOSE.read_text()

    def test_lb_mounts_nginx_conf_read_only(self, lb):
        _, s = lb
        mounts = [str(v).split(":") for v in s["volumes"]]
        conf = [(src, dst, opts) for src, dst, *opts in mounts if dst == "/etc/nginx/nginx.conf"]
        assert len(conf) == 1 and (COMPOSE.parent / conf[0][0]).resolve() == NGINX and conf[0][2] == ["ro"]


class TestNginx:
    def upstream(self, http, name: str) -> set[str]:
        block = [d for d in find(http, "upstream") if d[1] == [name]]
        assert len(block) == 1, f"upstream {name}"
        return {d[1][0] for d in find(block[0][2], "server")}

    def servers(self, http) -> dict[str, dict]:
        """listen port -> {"listen": args, "pass": (directive, target)} of each server block."""
        out = {}
        for _, _, block in find(http, "server"):
            listen = one(block, "listen")[1]
            location = one(block, "location")
            passes = [(d[0], d[1][0]) for d in location[2] if d[0] in ("proxy_pass", "grpc_pass")]
            assert location[1] == ["/"] and len(passes) == 1
            out[listen[0]] = {"listen": listen, "pass": passes[0]}
        return out

    def test_http_upstream_lists_every_replica(self, http, replicas):
        servers = self.servers(http)
        directive, target = servers[str(default("port"))]["pass"]
        assert directive == "proxy_pass" and target.startswith("http://")
        assert self.upstream(http, target.removeprefix("http://")) == {f"{r}:{default('port')}" for r in replicas}

    def test_grpc_upstream_lists_every_replica_over_http2(self, http, replicas):
        servers = self.servers(http)
        grpc = servers[str(default("grpc_port"))]
        assert "http2" in grpc["listen"]
        directive, target = grpc["pass"]
        assert directive == "grpc_pass" and target.startswith("grpc://")
        assert self.upstream(http, target.removeprefix("grpc://")) == {f"{r}:{default('grpc_port')}" for r in replicas}

    def test_listens_on_the_published_ports(self, http, lb):
        _, s = lb
        containers = {published(p)[1] for p in s["ports"]}
        assert {int(port) for port in self.servers(http)} == containers

    def test_body_limit_matches_the_service(self, http):
        limit = nbytes(one(http, "client_max_body_size")[1][0])
        assert limit == default("max_request_bytes") and limit >= default("grpc_max_receive_bytes")

    def test_timeouts_cover_the_longest_deadline(self, http):
        for name in ("proxy_read_timeout", "proxy_send_timeout", "grpc_read_timeout", "grpc_send_timeout"):
            assert seconds(one(http, name)[1][0]) >= default("max_timeout_s"), name

    def test_a_vanished_replica_costs_little(self, http):
        # a connect to a killed replica's address is never answered: each request sent its way waits
        # the connect timeout before nginx tries the other one (tests/test_compose_stack.py kills one)
        for name in ("proxy_connect_timeout", "grpc_connect_timeout"):
            assert seconds(one(http, name)[1][0]) <= 2, name

    def test_rest_answers_name_the_replica(self, http):
        rest = next(block for _, _, block in find(http, "server") if one(block, "listen")[1][0] == str(default("port")))
        headers = [d[1] for d in one(rest, "location")[2] if d[0] == "add_header"]
        assert ["X-LCD-Upstream", "$upstream_addr", "always"] in headers



# --- the offline build: deploy/offline-images.sh, its Containerfiles and compose.offline.yaml -----


def containerfile(name: str) -> str:
    return (DEPLOY / "offline" / name).read_text()


def default_base(text: str) -> str:
    return re.search(r"^ARG BASE=(\S+)$", text, re.M)[1]


@pytest.fixture(scope="module")
def offline() -> dict:
    return yaml.safe_load(OFFLINE.read_text())["services"]


class TestComposeOffline:
    def test_only_swaps_images_and_build_arguments(self, offline, services):
        assert set(offline) <= set(services)
        for name, s in offline.items():
            assert set(s) <= {"image", "build"}, name
            assert set(s.get("build", {})) <= {"args"}, name

    def test_every_replica_builds_on_the_offline_python(self, offline, replicas):
        assert set(replicas) <= set(offline)
        for name in replicas:
            assert offline[name]["build"]["args"] == {"BASE": script_vars()["python_image"]}, name
        # the argument docker/Dockerfile takes for both of its stages
        text = DOCKERFILE.read_text()
        assert re.search(r"^ARG BASE=python:\$\{PYTHON_VERSION\}-slim$", text, re.M)
        assert re.findall(r"^FROM (\S+)", text, re.M) == ["${BASE}", "${BASE}"]

    def test_images_are_the_ones_the_script_tags(self, offline, services, lb):
        tags = script_vars()
        assert offline["postgres"]["image"] == tags["postgres_image"]
        assert offline[lb[0]]["image"] == tags["nginx_image"] and "nginx" in tags["nginx_image"]
        # podman finds an unqualified name under localhost/: the replicas' image is the one the script builds
        assert tags["service_image"] == "localhost/" + services["lcd-a"]["image"]
        script = SCRIPT.read_text()
        for var in ("python_image", "service_image", "postgres_image", "nginx_image"):
            assert f'-t "${var}"' in script, var


class TestOfflineImages:
    def test_the_script_is_strict_bash(self):
        assert os.access(SCRIPT, os.X_OK)
        assert "set -euo pipefail" in SCRIPT.read_text()
        bash = shutil.which("bash")
        if bash:
            assert subprocess.run([bash, "-n", str(SCRIPT)], capture_output=True).returncode == 0

    def test_the_base_is_cached_outside_the_repository(self):
        script = SCRIPT.read_text()
        assert "${LCD_OFFLINE_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/lcd-offline}" in script
        assert "debootstrap --variant=minbase" in script and "podman import" in script
        assert "podman image exists" in script  # a present base is reused, then a cached tarball

    def test_containerfiles_default_to_the_scripts_base(self):
        base = script_vars()["base"]
        for name in ("python.Containerfile", "postgres.Containerfile", "nginx.Containerfile"):
            assert default_base(containerfile(name)) == base, name

    def test_the_service_build_keeps_the_healthcheck_and_the_ignore_file(self):
        script = SCRIPT.read_text()
        service_build = next(line for line in script.splitlines() if line.startswith("service=("))
        assert "--ignorefile docker/Dockerfile.dockerignore" in service_build and '--build-arg BASE="$python_image"' in service_build
        assert 'build "${service[@]}" -t "$service_image" .' in script
        assert 'build "${service[@]}" --target builder -t "$builder_image" .' in script  # tagged: the prune keeps its cache
        assert "--format docker" in script.split("build() {")[1].split("}")[0]  # the OCI format drops HEALTHCHECK
        # the CA bundle and pip.conf are mounted for the build only (-v), never copied into a layer
        assert "-v /etc/ssl/certs:/etc/ssl/certs:ro" in script

    def test_python_is_the_one_the_dockerfile_expects(self):
        text = containerfile("python.Containerfile")
        for package in ("python3", "python3-venv", "python-is-python3"):
            assert re.search(rf"\b{package}\b", text), package
        # Debian bookworm's python3 is 3.11, the Dockerfile's PYTHON_VERSION
        assert re.search(r"^ARG PYTHON_VERSION=3\.11$", DOCKERFILE.read_text(), re.M) and script_vars()["suite"] == "bookworm"

    def test_podman_settings_for_sandboxed_machines(self):
        import tomllib

        conf = tomllib.loads(containerfile("containers.conf"))
        assert conf["engine"]["runtime"] == "runc" and conf["engine"]["cgroup_manager"] == "cgroupfs"
        assert conf["containers"]["default_ulimits"] == []


class TestPostgresStandIn:
    def test_same_major_version_as_the_compose_image(self, services):
        major = str(services["postgres"]["image"]).split(":")[1].split("-")[0]
        assert re.search(rf"\bpostgresql-{major}\b", containerfile("postgres.Containerfile"))
        assert f"/usr/lib/postgresql/{major}/bin" in containerfile("postgres.Containerfile")  # pg_isready, initdb on PATH

    def test_data_volume_where_the_compose_file_mounts_it(self, services):
        text = containerfile("postgres.Containerfile")
        mounts = [str(v).split(":")[1] for v in services["postgres"]["volumes"]]
        assert re.search(r"PGDATA=(\S+)", text)[1] in mounts
        assert f'VOLUME ["{mounts[0]}"]' in text

    def test_entrypoint_honours_the_official_variables(self, services):
        entry = containerfile("postgres-entrypoint.sh")
        for var in services["postgres"]["environment"]:
            assert f"${{{var}" in entry, var
        assert os.access(DEPLOY / "offline" / "postgres-entrypoint.sh", os.X_OK)
        # network logins need the password; the server never runs as root
        assert "scram-sha-256" in entry and "listen_addresses = '*'" in entry and "setpriv --reuid=postgres" in entry

    def test_healthcheck_command_is_installed(self, services):
        assert services["postgres"]["healthcheck"]["test"][1].split()[0] == "pg_isready"


class TestNginxStandIn:
    def test_installs_nginx_and_the_healthcheck_command(self, lb):
        _, s = lb
        text = containerfile("nginx.Containerfile")
        check = s["healthcheck"]["test"][1]
        assert re.search(r"install[^\n]*\bnginx\b", text) and re.search(rf"install[^\n]*\b{check}\b", text)

    def test_runs_the_mounted_conf_in_the_foreground(self, lb):
        _, s = lb
        assert any(str(v).split(":")[1] == "/etc/nginx/nginx.conf" for v in s["volumes"])
        assert 'CMD ["nginx", "-g", "daemon off;"]' in containerfile("nginx.Containerfile")


class TestDeployment:
    def test_replicas_and_labels(self, deployment):
        spec = deployment["spec"]
        assert deployment["apiVersion"] == "apps/v1" and deployment["metadata"]["name"] == "lcd"
        assert spec["replicas"] >= 2
        labels = spec["template"]["metadata"]["labels"]
        assert spec["selector"]["matchLabels"].items() <= labels.items()

    def test_ports(self, container, container_ports):
        health = int(env_of(container)["LCD_HEALTH_PORT"]["value"])
        assert container_ports == {"http": default("port"), "grpc": default("grpc_port"), "health": health}

    def test_probes(self, container, container_ports):
        """With TLS on the API ports, every probe goes to the plain health port (a kubelet presents no client certificate)."""
        health = int(env_of(container)["LCD_HEALTH_PORT"]["value"])
        ready = container["readinessProbe"]["httpGet"]
        assert ready["path"] == "/readyz" and resolve_port(ready["port"], container_ports) == health and ready.get("scheme", "HTTP") == "HTTP"
        live = container["livenessProbe"]["httpGet"]
        assert live["path"] == "/healthz" and resolve_port(live["port"], container_ports) == health
        start = container["startupProbe"]
        assert start["httpGet"]["path"] in ("/readyz", "/healthz") and start["failureThreshold"] * start["periodSeconds"] >= 60
        assert resolve_port(start["httpGet"]["port"], container_ports) == health

    def test_tls_from_the_mounted_secret(self, deployment, container, manifests):
        env = env_of(container)
        for name in ("tls_cert", "tls_key", "health_port"):
            assert name in Settings.model_fields, name
        mounts = {m["name"]: m for m in container["volumeMounts"]}
        volumes = {v["name"]: v for v in deployment["spec"]["template"]["spec"]["volumes"]}
        tls = mounts["tls"]
        assert tls["readOnly"] is True and volumes["tls"]["secret"]["secretName"] == "lcd-tls"
        for var, key in (("LCD_TLS_CERT", "tls.crt"), ("LCD_TLS_KEY", "tls.key")):
            assert env[var]["value"] == f"{tls['mountPath']}/{key}"

    def test_grace_period_covers_the_drain(self, deployment, container):
        env = env_of(container)
        drain = float(env["LCD_DRAIN_TIMEOUT_S"]["value"]) if "LCD_DRAIN_TIMEOUT_S" in env else default("drain_timeout_s")
        pre_stop = container.get("lifecycle", {}).get("preStop", {}).get("exec", {}).get("command", [])
        sleep = float(pre_stop[1]) if pre_stop[:1] == ["sleep"] else 0.0
        grace = deployment["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
        assert grace > drain + sleep and grace > Settings().drain_timeout_s

    def test_environment(self, container):
        env = env_of(container)
        assert env["LCD_HOST"]["value"] == "0.0.0.0"
        check_lcd_env({k: e.get("value") for k, e in env.items()})
        for name in ("LCD_SUBMAP_STORE", "LCD_API_KEYS"):
            assert "secretKeyRef" in env[name]["valueFrom"], f"{name} must come from a Secret"

    def test_submap_store_is_a_setting(self):
        submap_store_field_or_skip()
        assert "submap_store" in Settings.model_fields

    def test_secret_refs_exist_in_the_example(self, container, manifests):
        secret = manifests["secret.example.yaml"][0]
        for e in container["env"]:
            ref = e.get("valueFrom", {}).get("secretKeyRef")
            if ref:
                assert ref["name"] == secret["metadata"]["name"] and ref["key"] in secret["stringData"], e["name"]

    def test_threads_follow_the_cpu_limit(self, container):
        ref = env_of(container)["LCD_THREADS"]["valueFrom"]["resourceFieldRef"]
        assert ref["resource"] == "limits.cpu" and ref.get("containerName", container["name"]) == container["name"]
        assert "cpu" in container["resources"]["limits"]

    def test_resources(self, container):
        for part in ("requests", "limits"):
            assert {"cpu", "memory"} <= set(container["resources"][part]), part

    def test_security_context(self, deployment, container):
        pod = deployment["spec"]["template"]["spec"]
        assert pod["securityContext"]["runAsNonRoot"] is True and pod["securityContext"]["runAsUser"] == image_uid()
        sc = container["securityContext"]
        assert sc["readOnlyRootFilesystem"] is True and sc["allowPrivilegeEscalation"] is False and sc["capabilities"]["drop"] == ["ALL"]

    def test_writable_data_folder(self, deployment, container):
        # a read-only root needs the data folder (and /tmp) mounted
        mounts = {m["mountPath"]: m["name"] for m in container["volumeMounts"]}
        data_dir = (workdir() / default("data_dir").as_posix()).as_posix()
        assert data_dir in mounts and "/tmp" in mounts
        volumes = {v["name"] for v in deployment["spec"]["template"]["spec"]["volumes"]}
        assert set(mounts.values()) <= volumes


class TestTlsSecret:
    def test_a_tls_secret_with_placeholders_only(self):
        secret = yaml.safe_load((K8S / "tls-secret.example.yaml").read_text())
        assert secret["kind"] == "Secret" and secret["type"] == "kubernetes.io/tls" and secret["metadata"]["name"] == "lcd-tls"
        assert {"tls.crt", "tls.key"} <= set(secret["stringData"]) and all("CHANGE-ME" in v for v in secret["stringData"].values())


class TestService:
    def test_selects_the_deployments_pods(self, manifests, deployment):
        service = by_kind(manifests, "Service")
        selector = service["spec"]["selector"]
        assert selector.items() <= deployment["spec"]["template"]["metadata"]["labels"].items()
        assert selector == deployment["spec"]["selector"]["matchLabels"]

    def test_ports_match_the_container(self, manifests, container_ports):
        ports = {p["name"]: p for p in by_kind(manifests, "Service")["spec"]["ports"]}
        assert set(ports) == {"http", "grpc"}
        for name, p in ports.items():
            assert resolve_port(p["targetPort"], container_ports) == container_ports[name]
        assert (ports["http"]["port"], ports["grpc"]["port"]) == (default("port"), default("grpc_port"))

    def test_grpc_app_protocol(self, manifests):
        ports = {p["name"]: p for p in by_kind(manifests, "Service")["spec"]["ports"]}
        assert ports["grpc"]["appProtocol"] in ("kubernetes.io/h2c", "grpc")


class TestHPA:
    def test_targets_the_deployment(self, manifests, deployment):
        hpa = by_kind(manifests, "HorizontalPodAutoscaler")
        assert hpa["apiVersion"] == "autoscaling/v2"
        ref = hpa["spec"]["scaleTargetRef"]
        assert (ref["apiVersion"], ref["kind"], ref["name"]) == (deployment["apiVersion"], "Deployment", deployment["metadata"]["name"])
        assert hpa["spec"]["minReplicas"] >= 2 and hpa["spec"]["maxReplicas"] >= hpa["spec"]["minReplicas"]

    def test_cpu_utilization(self, manifests, container):
        metrics = by_kind(manifests, "HorizontalPodAutoscaler")["spec"]["metrics"]
        cpu = [m["resource"] for m in metrics if m["type"] == "Resource" and m["resource"]["name"] == "cpu"]
        assert len(cpu) == 1 and cpu[0]["target"]["type"] == "Utilization" and 0 < cpu[0]["target"]["averageUtilization"] <= 100
        assert "cpu" in container["resources"]["requests"], "utilization is relative to the CPU request"


class TestSecret:
    def test_placeholders_only(self, manifests):
        secret = manifests["secret.example.yaml"][0]
        assert secret["apiVersion"] == "v1" and secret["type"] == "Opaque"
        assert set(secret["stringData"]) == {"submap-store", "api-keys"}
        assert all("CHANGE-ME" in v for v in secret["stringData"].values())
        assert urlsplit(secret["stringData"]["submap-store"]).scheme == "postgresql"


class TestInferenceService:
    def test_serves_the_triton_repository(self, manifests):
        isvc = by_kind(manifests, "InferenceService")
        assert isvc["apiVersion"] == "serving.kserve.io/v1beta1"
        model = isvc["spec"]["predictor"]["model"]
        assert model["modelFormat"]["name"] == "triton" and model["protocolVersion"] == "v2"
        assert urlsplit(model["storageUri"]).scheme in ("s3", "gs", "pvc", "https", "hdfs", "azure")
        assert {"cpu", "memory"} <= set(model["resources"]["requests"]) and {"cpu", "memory"} <= set(model["resources"]["limits"])

    def test_names_the_export_command(self):
        assert "lcd export triton" in (K8S / "inferenceservice.yaml").read_text()

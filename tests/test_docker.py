"""Static checks of docker/Dockerfile and docker/compose.yaml (no Docker engine runs here).

Ports, the data folder and the model path are read from the server's Settings
defaults, so the image and the service cannot drift apart silently.
"""

from __future__ import annotations

import re
import shlex
import sys
from fnmatch import fnmatch
from pathlib import Path, PurePosixPath

import pytest

yaml = pytest.importorskip("yaml")

from lcd.server import settings as settings_module  # noqa: E402
from lcd.server.settings import Settings  # noqa: E402

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = ROOT / "docker" / "Dockerfile"
COMPOSE = ROOT / "docker" / "compose.yaml"


def default(name: str):
    """A Settings field's default, not the environment's value."""
    return Settings.model_fields[name].get_default(call_default_factory=True)


def parse_dockerfile(text: str) -> list[list[tuple[str, str]]]:
    """Stages, each a list of (INSTRUCTION, arguments); continuations joined, comments dropped."""
    lines, current = [], ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue  # Docker drops comment lines, also inside a continuation
        if line.endswith("\\"):
            current += line[:-1] + " "
            continue
        lines.append(current + line)
        current = ""
    stages: list[list[tuple[str, str]]] = []
    for line in lines:
        instruction, _, args = line.partition(" ")
        instruction = instruction.upper()
        if instruction == "FROM":
            stages.append([])
        if stages:
            stages[-1].append((instruction, args.strip()))
    return stages


def exec_form(args: str) -> list[str]:
    import json

    return json.loads(args) if args.startswith("[") else shlex.split(args)


@pytest.fixture(scope="module")
def stages():
    return parse_dockerfile(DOCKERFILE.read_text())


@pytest.fixture(scope="module")
def runtime(stages):
    return stages[-1]


@pytest.fixture(scope="module")
def workdir(runtime) -> PurePosixPath:
    dirs = [args for ins, args in runtime if ins == "WORKDIR"]
    assert dirs, "the runtime stage sets no WORKDIR"
    return PurePosixPath(dirs[-1])


@pytest.fixture(scope="module")
def compose():
    return yaml.safe_load(COMPOSE.read_text())


@pytest.fixture(scope="module")
def service(compose):
    return compose["services"]["lcd"]


@pytest.fixture(scope="module")
def compose_text():
    return COMPOSE.read_text()


class TestDockerfile:
    def test_builder_copies_every_package_folder(self):
        import tomllib

        folders = {v.split("/")[0] for v in tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"].values()}
        copied = {line.split()[1] for line in DOCKERFILE.read_text().splitlines() if line.startswith("COPY ") and "--from" not in line}
        assert folders <= copied, folders - copied

    def test_every_python_package_is_listed(self):
        """A non-editable install (the image) gets only the listed packages: every folder with an
        __init__.py under a mapped folder must be one of them."""
        import tomllib

        conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
        listed = set(conf["packages"])
        for name, folder in conf["package-dir"].items():
            for init in (ROOT / folder).rglob("__init__.py"):
                sub = init.parent.relative_to(ROOT / folder).parts
                if "__pycache__" in sub:
                    continue
                dotted = ".".join((name, *sub))
                owner = max((n for n, f in conf["package-dir"].items() if (init.parent.as_posix() + "/").startswith((ROOT / f).as_posix() + "/")), key=len)
                if owner == name:
                    assert dotted in listed, f"{dotted} ({init.parent.relative_to(ROOT)}) is not in [tool.setuptools] packages"

    def test_base_image_is_a_build_argument(self, stages):
        """Both stages start from BASE, python:3.11-slim unless given: deploy/offline-images.sh builds the
        same file on a Python image of its own, with no registry."""
        globals_ = DOCKERFILE.read_text().split("\nFROM ", 1)[0]
        args = dict(re.findall(r"^ARG (\w+)=(\S+)$", globals_, re.M))
        assert args["BASE"] == "python:${PYTHON_VERSION}-slim" and args["PYTHON_VERSION"] == "3.11"
        assert [stage[0][1].split()[0] for stage in stages] == ["${BASE}", "${BASE}"]

    def test_the_default_model_is_not_ignored(self):
        ignored = [line.strip() for line in (ROOT / "docker" / "Dockerfile.dockerignore").read_text().splitlines() if line.strip() and not line.startswith("#")]
        model = settings_module.DEFAULT_MODEL.as_posix()
        for pattern in ignored:
            assert not (fnmatch(model, pattern) or model.startswith(pattern.rstrip("/") + "/") or fnmatch(model + "/model.json", pattern)), pattern

    def test_multi_stage(self, stages):
        assert len(stages) >= 2
        assert re.search(r"\bAS\s+builder\b", stages[0][0][1], re.I)

    def test_builder_installs_the_server_extra(self, stages):
        runs = " ".join(args for ins, args in stages[0] if ins == "RUN")
        assert "[server]" in runs
        assert "[train" not in runs and "[dev" not in runs

    def test_server_extra_has_no_torch(self):
        extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
        server = extras["server"]
        assert server and not any(re.match(r"torch\b", req) for req in server)
        # and the base install (the SDK) has none of the heavy dependencies
        base = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
        assert not any(re.match(r"(torch|onnxruntime|fastapi)\b", req) for req in base)

    def test_runtime_installs_no_torch(self, runtime):
        for ins, args in runtime:
            if ins in ("RUN", "COPY", "ADD"):
                assert "torch" not in args, f"runtime stage: {ins} {args}"
            if ins == "RUN":
                assert "pip install" not in args, "the runtime stage must only copy the builder's virtualenv"

    def test_non_root_user(self, runtime):
        users = [args for ins, args in runtime if ins == "USER"]
        assert users, "the runtime stage has no USER"
        assert users[-1].split(":")[0] not in ("root", "0")
        runs = " ".join(args for ins, args in runtime if ins == "RUN")
        assert "useradd" in runs and users[-1].split(":")[0] in runs
        # USER comes before CMD, so the service never runs as root
        order = [ins for ins, _ in runtime]
        assert order.index("USER") < order.index("CMD")

    def test_exposes_the_default_ports(self, runtime):
        exposed = {int(p.split("/")[0]) for ins, args in runtime if ins == "EXPOSE" for p in args.split()}
        assert exposed == {default("port"), default("grpc_port")}

    def test_healthcheck_hits_readyz_without_curl(self, runtime):
        checks = [args for ins, args in runtime if ins == "HEALTHCHECK"]
        assert len(checks) == 1
        check = checks[0]
        assert "/readyz" in check and "urllib" in check and "curl" not in check
        assert f"'{default('port')}'" in check or f":{default('port')}/" in check

    def test_model_and_data_dir_match_settings(self, runtime, workdir):
        model = workdir / settings_module.DEFAULT_MODEL.as_posix()
        data_dir = workdir / default("data_dir").as_posix()
        copies = [args.split() for ins, args in runtime if ins == "COPY" and not args.startswith("--from")]
        targets = {workdir / dst if not dst.startswith("/") else PurePosixPath(dst) for *_, dst in copies}
        assert model.parent in targets, f"the default model {model} is not copied in (COPY targets: {targets})"
        assert [src for src, dst in copies if (workdir / dst) == model.parent] == [model.parent.name]
        volumes = [v for ins, args in runtime if ins == "VOLUME" for v in exec_form(args)]
        assert [PurePosixPath(v) for v in volumes] == [data_dir]
        # the service user owns the data folder (a fresh named volume copies that ownership)
        runs = " ".join(args for ins, args in runtime if ins == "RUN")
        assert f"chown lcd:lcd {data_dir}" in runs

    def test_default_model_ships(self):
        # the image copies models/ as it is, so the default bundle must be in the repository
        assert (ROOT / settings_module.DEFAULT_MODEL / "model.json").is_file()

    def test_serves_on_all_interfaces(self, runtime):
        cmd = exec_form([args for ins, args in runtime if ins == "CMD"][-1])
        assert cmd[:2] == ["lcd", "serve"]
        assert cmd[cmd.index("--host") + 1] == "0.0.0.0"
        assert default("host") == "127.0.0.1"  # so the image must override it


class TestCompose:
    def test_build_points_at_the_dockerfile(self, service):
        build = service["build"]
        context = (COMPOSE.parent / build["context"]).resolve()
        assert context == ROOT
        assert (context / build["dockerfile"]).resolve() == DOCKERFILE

    def test_ports(self, service):
        pairs = {tuple(int(x) for x in str(p).split(":")[-2:]) for p in service["ports"]}
        assert {container for _, container in pairs} == {default("port"), default("grpc_port")}

    def test_published_on_loopback_unless_keys_are_set(self, service, compose_text):
        # without API keys the ports must not reach other hosts; the file says how to open them safely
        assert all(str(p).startswith("127.0.0.1:") for p in service["ports"])
        assert "LCD_API_KEYS" in service["environment"] and "set API keys" in compose_text

    def test_named_volume_at_the_data_dir(self, compose, service, workdir):
        data_dir = workdir / default("data_dir").as_posix()
        mounts = [str(v).split(":") for v in service["volumes"]]
        named = [(src, PurePosixPath(dst)) for src, dst, *_ in mounts if src in (compose.get("volumes") or {})]
        assert named and named[0][1] == data_dir

    def test_healthcheck_on_readyz(self, service):
        test = " ".join(service["healthcheck"]["test"])
        assert "/readyz" in test and f":{default('port')}/" in test and "curl" not in test

    def test_restart_policy(self, service):
        assert service["restart"] == "unless-stopped"

    def test_environment_names_settings(self, service):
        env = service["environment"]
        assert env, "compose sets no LCD_* variables"
        for key in env:
            assert key.startswith("LCD_") and key[4:].lower() in Settings.model_fields, key
        # the values parse as settings
        Settings(**{k[4:].lower(): v for k, v in env.items() if "${" not in str(v)})

    def test_stop_grace_covers_the_drain(self, service):
        grace = service["stop_grace_period"]
        seconds = float(grace[:-1]) if grace.endswith("s") else float(grace)
        drain = float(service["environment"].get("LCD_DRAIN_TIMEOUT_S", default("drain_timeout_s")))
        assert seconds > drain


class TestComposeTls:
    """docker/compose.tls.yaml: the TLS override of compose.yaml."""

    @pytest.fixture(scope="class")
    def tls(self):
        return yaml.safe_load((ROOT / "docker" / "compose.tls.yaml").read_text())["services"]["lcd"]

    def test_overrides_the_same_service(self, tls, compose):
        assert set(yaml.safe_load((ROOT / "docker" / "compose.tls.yaml").read_text())["services"]) <= set(compose["services"])

    def test_tls_files_come_from_a_read_only_mount(self, tls):
        env = tls["environment"]
        for key in env:
            assert key.startswith("LCD_") and key[4:].lower() in Settings.model_fields, key
        mount = next(v for v in tls["volumes"] if v.endswith(":ro"))
        target = mount.split(":")[1]
        assert env["LCD_TLS_CERT"].startswith(target + "/") and env["LCD_TLS_KEY"].startswith(target + "/")

    def test_healthcheck_on_the_plain_health_port(self, tls):
        test = " ".join(tls["healthcheck"]["test"])
        assert f"http://127.0.0.1:{tls['environment']['LCD_HEALTH_PORT']}/readyz" in test and "curl" not in test

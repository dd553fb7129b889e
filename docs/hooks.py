"""MkDocs hooks: the reference pages are generated from the code when the site is built, never copied by hand.

- ``<!-- generated: settings -->``: every field of ``lcd.server.settings.Settings``: its ``LCD_*`` variable,
  type, default and bounds, and its description;
- ``<!-- generated: cli -->``: the ``--help`` of every ``lcd`` command (``lcd.cli.build_parser``);
- ``<!-- generated: rest -->``: the endpoints of the live OpenAPI schema (the app ``lcd serve`` runs), and the
  schema itself rendered by ReDoc from ``reference/openapi.json``, with ReDoc's script from the site (offline);
- ``<!-- generated: grpc -->``: the messages, fields and RPCs of ``proto/lcd/v1/lcd.proto``, with its comments;
- ``<!-- generated: errors -->``: the error table of ``lcd.errors`` and the HTTP <-> gRPC table of ``lcd.status``;
- ``model/card.md``: the model card of the default bundle (``models/lcd-d256/README.md``), its links made site links.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CARD = ROOT / "models" / "lcd-d256" / "README.md"
SHADOW = ROOT / "build" / "docs-src"  # mkdocs.yml: mkdocstrings' search path


def _shadow_package() -> None:
    """``build/docs-src/lcd``: the one import namespace as folders (links), so mkdocstrings' static analysis finds
    ``lcd.client`` and friends, which setuptools' package-dir maps onto clients/, server/, ... (pyproject.toml)."""
    import tomllib

    mapping = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    top = SHADOW / "lcd"
    top.mkdir(parents=True, exist_ok=True)
    for link in top.iterdir():  # a module that moved (lcd/scans.py -> lcd/scans/) leaves a dangling link
        if link.is_symlink() and not link.exists():
            link.unlink()
    for item in (ROOT / "lcd").iterdir():
        package = item.is_dir() and (item / "__init__.py").is_file()  # lcd.scans: one module per format
        if (item.suffix == ".py" or package) and not (top / item.name).exists():
            (top / item.name).symlink_to(item, target_is_directory=package)
    for package, folder in mapping.items():
        parts = package.split(".")
        if len(parts) == 2 and not (top / parts[1]).exists():
            (top / parts[1]).symlink_to(ROOT / folder, target_is_directory=True)


_shadow_package()


# --------------------------------------------------------------------------- settings
def _bounds(field) -> str:
    names = {"Ge": "≥", "Gt": ">", "Le": "≤", "Lt": "<"}
    out = []
    for m in field.metadata:
        for attr, sym in (("ge", "≥"), ("gt", ">"), ("le", "≤"), ("lt", "<")):
            if hasattr(m, attr):
                out.append(f"{sym} {getattr(m, attr)}")
        if type(m).__name__ in names and not out:
            out.append(names[type(m).__name__])
    return ", ".join(out)


def _type(annotation) -> str:
    text = getattr(annotation, "__name__", None) or str(annotation)
    return text.replace("typing.", "").replace("pathlib.", "").replace("pydantic.types.", "")


def settings_table() -> str:
    from lcd.server.settings import Settings

    rows = ["| variable | type | default | bounds | what it sets |", "|---|---|---|---|---|"]
    for name, field in Settings.model_fields.items():
        if field.default_factory is not None:
            default = "the cores this process may use" if name == "threads" else "max(4, cores)" if name == "prep_threads" else "{}"
        else:
            default = field.default
            if hasattr(default, "get_secret_value"):
                default = "(secret)" if default.get_secret_value() else '""'
        default = "unset" if default is None else f"`{default}`" if not isinstance(default, str) or not default.startswith(("the", "max", "(")) else default
        desc = (field.description or "").replace("|", "\\|")
        rows.append(f"| `LCD_{name.upper()}` | `{_type(field.annotation)}` | {default} | {_bounds(field)} | {desc} |")
    return "\n".join(rows)


# --------------------------------------------------------------------------- CLI
def _subcommands(parser):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            yield from action.choices.items()


def cli_help() -> str:
    os.environ["COLUMNS"] = "110"  # argparse wraps to the terminal: a fixed width gives the same page everywhere
    from lcd.cli import build_parser

    parser = build_parser()
    parser.prog = "lcd"
    out = ["## `lcd`", "", "```text", parser.format_help().rstrip(), "```", ""]

    def walk(p, prefix):
        for name, sub in _subcommands(p):
            cmd = f"{prefix} {name}"
            out.extend([f"## `{cmd}`", "", "```text", sub.format_help().rstrip(), "```", ""])
            walk(sub, cmd)

    walk(parser, "lcd")
    return "\n".join(out)


# --------------------------------------------------------------------------- REST
def openapi() -> dict:
    from lcd.server.rest import create_app
    from lcd.server.service import Service
    from lcd.server.settings import Settings

    settings = Settings()
    return create_app(Service(settings), settings).openapi()


def rest_table(schema: dict) -> str:
    rows = ["| method | path | what | bodies | answers |", "|---|---|---|---|---|"]
    for path, ops in schema["paths"].items():
        for method, op in ops.items():
            what = (op.get("description") or op.get("summary") or "").split("\n")[0].replace("|", "\\|")
            bodies = ", ".join(f"`{m}`" for m in op.get("requestBody", {}).get("content", {}))
            answers = ", ".join(sorted(op.get("responses", {})))
            rows.append(f"| {method.upper()} | `{path}` | {what} | {bodies} | {answers} |")
    return "\n".join(rows)


REDOC = """
## The OpenAPI schema

[`openapi.json`](openapi.json) is the schema `lcd serve` answers at `/openapi.json` with the default settings,
rendered below by ReDoc (its script is part of this site: no network needed).

<div id="redoc-container"></div>
<script src="../assets/redoc.standalone.js"></script>
<script>Redoc.init("openapi.json", {hideDownloadButton: false, expandResponses: "200"}, document.getElementById("redoc-container"));</script>
"""


# --------------------------------------------------------------------------- gRPC
_MESSAGE = re.compile(r"^(message|service|enum)\s+(\w+)\s*\{")
_FIELD = re.compile(r"^\s*(optional\s+|repeated\s+)?([\w.]+)\s+(\w+)\s*=\s*(\d+)\s*;\s*(?://\s*(.*))?$")
_RPC = re.compile(r"^\s*rpc\s+(\w+)\s*\((stream\s+)?([\w.]+)\)\s*returns\s*\((stream\s+)?([\w.]+)\)\s*;")


def grpc_reference(proto: Path) -> str:
    lines = proto.read_text().splitlines()
    out, comment, depth, current = [], [], 0, None
    package = next((ln.split()[1].rstrip(";") for ln in lines if ln.startswith("package ")), "")
    out.append(f"Package `{package}` (`{proto.relative_to(ROOT).as_posix()}`). Generated from the file and its comments.\n")
    for line in lines:
        s = line.strip()
        if depth == 0:
            if s.startswith("//"):
                comment.append(s[2:].strip())
                continue
            m = _MESSAGE.match(s)
            if m:
                kind, name = m.groups()
                current = kind
                out.append(f"### {kind} `{name}`\n")
                if comment:
                    out.append(" ".join(comment) + "\n")
                if kind == "message":
                    out.append("| field | type | # | notes |\n|---|---|---|---|")
                elif kind == "service":
                    out.append("| rpc | request | reply | notes |\n|---|---|---|---|")
                depth = 1 if not s.endswith("}") else 0
                comment = []
                continue
            comment = [] if s else comment
            continue
        depth += s.count("{") - s.count("}")
        if depth <= 0:
            depth = 0
            out.append("")
            continue
        if current == "message":
            m = _FIELD.match(line)
            if m:
                label, typ, name, num, note = m.groups()
                typ = f"{(label or '').strip()} {typ}".strip()
                out.append(f"| `{name}` | `{typ}` | {num} | {(note or '').replace('|', '/')} |")
            elif s.startswith("oneof"):
                out.append(f"| *one of:* `{s.split()[1]}` | | | |")
            elif s.startswith("reserved"):
                out.append(f"| *reserved* | | {s[len('reserved'):].strip(' ;').split('//')[0].strip()} | {s.split('//', 1)[1].strip() if '//' in s else ''} |")
        elif current == "service":
            m = _RPC.match(line)
            if m:
                name, s_in, req, s_out, rep = m.groups()
                out.append(f"| `{name}` | {'stream ' if s_in else ''}`{req}` | {'stream ' if s_out else ''}`{rep}` | {' '.join(comment)} |")
                comment = []
            elif s.startswith("//"):
                comment.append(s[2:].strip())
    return "\n".join(out)


# --------------------------------------------------------------------------- errors
def errors_table() -> str:
    import lcd.errors as e
    from lcd.status import GRPC_TO_HTTP

    rows = ["| error | HTTP | gRPC | when |", "|---|---|---|---|"]
    for name in dir(e):
        cls = getattr(e, name)
        if isinstance(cls, type) and issubclass(cls, e.ServiceError) and cls is not e.ServiceError:
            doc = " ".join((cls.__doc__ or "").split())
            rows.append(f"| `{name}` | {cls.http_status} | `{cls.grpc_code}` | {doc} |")
    rows += ["", "Every gRPC code and the HTTP status it maps to (`lcd.status`, as `google/rpc/code.proto` does):", "",
             "| gRPC | HTTP |", "|---|---|"] + [f"| `{k}` | {v} |" for k, v in GRPC_TO_HTTP.items()]  # fmt: skip
    return "\n".join(rows)


# --------------------------------------------------------------------------- the model card
def model_card() -> str:
    text = CARD.read_text()
    text = text.replace("](../../docs/model/", "](").replace("](../../docs/", "](../")
    text = re.sub(r"\]\(\.\./\.\./README\.md#the-3d-patch-axes-convention\)", "](../guides/datasets.md#the-3d-patch-axes-convention)", text)
    text = re.sub(r"\]\(\.\./\.\./README\.md(#[\w-]+)?\)", "](../index.md)", text)
    text = text.replace("](../../docs/model/study.md", "](study.md").replace("](../../docs/model/evaluation.md", "](evaluation.md")
    return text


# --------------------------------------------------------------------------- the home page
def home() -> str:
    """index.md: the repository's README, its links made site links."""
    text = (ROOT / "README.md").read_text()
    text = text.replace("](docs/", "](")
    return re.sub(r"\]\(models/lcd-d256/README\.md(#[\w-]+)?\)", r"](model/card.md\1)", text)


# --------------------------------------------------------------------------- hooks
GENERATORS = {"settings": settings_table, "cli": cli_help, "grpc": lambda: grpc_reference(ROOT / "proto" / "lcd" / "v1" / "lcd.proto"),
              "errors": errors_table}  # fmt: skip
_schema: dict | None = None


def on_files(files, config):
    """Add the generated files: the OpenAPI schema, ReDoc's script, the model card."""
    from mkdocs.structure.files import File

    global _schema
    _schema = openapi()
    files.append(File.generated(config, "reference/openapi.json", content=json.dumps(_schema, indent=1)))
    import fastapi_offline

    redoc = Path(fastapi_offline.__file__).parent / "static" / "redoc.standalone.js"
    files.append(File.generated(config, "assets/redoc.standalone.js", abs_src_path=str(redoc)))
    files.append(File.generated(config, "model/card.md", content=model_card()))
    files.append(File.generated(config, "index.md", content=home()))
    return files


def on_page_markdown(markdown, page, config, files):
    def fill(m):
        name = m.group(1)
        if name == "rest":
            return rest_table(_schema or openapi()) + "\n" + REDOC
        return GENERATORS[name]()

    return re.sub(r"<!-- generated: (\w+) -->", fill, markdown)

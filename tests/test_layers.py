"""Who imports whom: the layer rules of the package layout (README, "Package layout").

    lcd (domain: numpy, SciPy, OpenCV; onnxruntime only in lcd.runtime)
     ^-- lcd.training (torch)      ^-- lcd.evaluation (no torch)
     ^-- lcd.server (onnxruntime, FastAPI, gRPC)      ^-- lcd.client (the SDK)

Every import statement of every module is read with ``ast`` (also the lazy ones inside
functions), so a rule cannot be broken by an import that tests do not happen to run.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"lcd": "lcd", "training": "lcd.training", "evaluation": "lcd.evaluation", "server": "lcd.server", "clients": "lcd.client"}
FORBIDDEN = {
    "lcd": ("lcd.server", "lcd.training", "lcd.client", "lcd.evaluation", "torch", "fastapi", "uvicorn", "grpc_health"),
    "lcd.training": ("lcd.server", "lcd.client"),
    "lcd.evaluation": ("lcd.server", "lcd.training", "lcd.client", "torch"),
    "lcd.server": ("lcd.training", "lcd.evaluation", "lcd.client", "torch"),
    "lcd.client": ("lcd.server", "lcd.training", "lcd.evaluation", "torch", "onnxruntime", "fastapi", "cv2", "faiss", "scipy"),
}
# named exceptions: (file, module) -> why
ALLOWED: dict[tuple[str, str], str] = {}


def imports(path: Path, package: str) -> set[str]:
    """Every module an import statement of ``path`` names (relative imports resolved against ``package``)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # `package` is the module's own package (an __init__'s is itself)
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                out.add(".".join(base + ([node.module] if node.module else [])))
            else:
                out.add(node.module)
    return out


def modules():
    for folder, package in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            sub = path.relative_to(ROOT / folder).with_suffix("").parts
            pkg = ".".join([package, *sub[:-1]])
            yield package, pkg, path


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_layer_rules(layer):
    broken = []
    for package, pkg, path in modules():
        if package != layer:
            continue
        for name in imports(path, pkg):
            if (path.relative_to(ROOT).as_posix(), name) in ALLOWED:
                continue
            if any(name == f or name.startswith(f + ".") for f in FORBIDDEN[layer]):
                broken.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not broken, "\n".join(broken)


def test_onnxruntime_only_in_the_runtime_and_its_users():
    users = {p.relative_to(ROOT).as_posix() for _, pkg, p in modules() if "onnxruntime" in imports(p, pkg)}
    assert users <= {"lcd/runtime.py", "training/export.py", "training/quantize.py"}, users


def test_no_import_cycles():
    """No two modules of the package import each other, directly or around a loop (every import statement, lazy ones too)."""
    graph: dict[str, set[str]] = {}
    names = {}
    for package, pkg, path in modules():
        sub = path.relative_to(ROOT / next(f for f, p in FOLDERS.items() if p == package)).with_suffix("").parts
        name = ".".join([package, *sub]) if sub[-1] != "__init__" else ".".join([package, *sub[:-1]])
        names[name] = path
        graph[name] = imports(path, pkg)
    known = set(graph)
    edges = {m: {t for t in targets if t in known and t != m} for m, targets in graph.items()}
    cycles, state = [], {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = "open"
        for nxt in sorted(edges[node]):
            if state.get(nxt) == "open":
                cycles.append(stack[stack.index(nxt):] + [nxt] if nxt in stack else [node, nxt])
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = "done"

    for node in sorted(edges):
        if node not in state:
            visit(node, [node])
    # a package's __init__ re-exporting its own submodules is not a cycle worth breaking
    real = [c for c in cycles if not any(a.startswith(b + ".") or b.startswith(a + ".") for a, b in zip(c, c[1:]))]
    assert not real, "\n".join(" -> ".join(c) for c in real)

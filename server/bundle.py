"""Model bundles: a folder with the four ONNX graphs of an export and its ``model.json``.

``model.json`` (format ``lcd-onnx/1``, written by ``lcd export``) names each graph's
file, sha256 and input/output names; :func:`load_bundle` checks all of it before
any session is created, so a truncated or swapped file fails at start-up with a
message naming the file.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

FORMAT = "lcd-onnx/1"
GRAPHS = ("patch_encoder", "patch_decoder", "point_encoder", "point_decoder")
# Default tensor names of the export, used when model.json does not name them.
DEFAULT_IO = {
    "patch_encoder": ("patches", "descriptors"),
    "patch_decoder": ("descriptors", "patches"),
    "point_encoder": ("points", "descriptors"),
    "point_decoder": ("descriptors", "points"),
}


class BundleError(ValueError):
    """A model folder that cannot be served; the message says which file and why."""


@dataclass(frozen=True)
class Graph:
    """One ONNX graph of the bundle: ``path``, its tensor names and verified sha256."""

    name: str
    path: Path
    input: str
    output: str
    sha256: str


@dataclass(frozen=True)
class Bundle:
    """A verified model folder.

    Attributes:
        root: the folder.
        card: the parsed ``model.json`` (served as the model card).
        graphs: graph name (one of :data:`GRAPHS`) -> :class:`Graph`.
    """

    root: Path
    card: dict[str, Any]
    graphs: dict[str, Graph]

    @property
    def name(self) -> str:
        return str(self.card.get("name", self.root.name))

    @property
    def descriptor_dim(self) -> int:
        return int(self.card["descriptor_dim"])

    @property
    def patch_size(self) -> int:
        return int(self.card.get("patch_size", 64))

    @property
    def num_points(self) -> int:
        return int(self.card.get("num_points", 1024))

    @property
    def radius(self) -> float:
        return float(self.card.get("radius", 0.15))


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def load_bundle(root: str | Path, verify: bool = True) -> Bundle:
    """Read and check a bundle folder.

    Args:
        root: folder holding ``model.json`` and the four ``.onnx`` files.
        verify: compare every file's sha256 with ``model.json`` (on by default).

    Raises:
        BundleError: missing folder/file, wrong format, bad fields or a sha256 mismatch.
    """
    root = Path(root)
    card_path = root / "model.json"
    if not card_path.is_file():
        hint = " (the default bundle ships in models/; pass --model PATH or set LCD_MODEL)" if not root.exists() else ""
        raise BundleError(f"no model.json in {root}{hint}")
    try:
        card = json.loads(card_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise BundleError(f"{card_path}: not valid JSON ({exc})") from None
    if not isinstance(card, dict):
        raise BundleError(f"{card_path}: expected a JSON object")
    if card.get("format") != FORMAT:
        raise BundleError(f"{card_path}: format {card.get('format')!r} is not {FORMAT!r}")
    dim = card.get("descriptor_dim")
    if not isinstance(dim, int) or isinstance(dim, bool) or dim <= 0:
        raise BundleError(f"{card_path}: descriptor_dim must be a positive integer, got {dim!r}")
    files = card.get("files")
    if not isinstance(files, dict):
        raise BundleError(f"{card_path}: 'files' must map {', '.join(GRAPHS)} to their files")
    graphs = {}
    for name in GRAPHS:
        entry = files.get(name)
        if not isinstance(entry, dict) or not isinstance(entry.get("path"), str):
            raise BundleError(f"{card_path}: files.{name} must be an object with a 'path'")
        path = (root / entry["path"]).resolve()
        if not path.is_file():
            raise BundleError(f"{name}: file {path} is missing")
        digest = entry.get("sha256")
        if verify:
            if not isinstance(digest, str):
                raise BundleError(f"{card_path}: files.{name} has no sha256")
            actual = sha256_file(path)
            if actual != digest.lower():
                raise BundleError(f"{name}: sha256 of {path} is {actual}, model.json says {digest} (corrupt or replaced file)")
        default_in, default_out = DEFAULT_IO[name]
        graphs[name] = Graph(name, path, entry.get("input", default_in), entry.get("output", default_out), str(digest))
    return Bundle(root.resolve(), card, graphs)

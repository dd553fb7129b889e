"""Model bundles: a folder with the four ONNX graphs of an export and its ``model.json``.

The bundle format is the contract between export (``lcd.training.export``) and
serving (``lcd.server``) and evaluation: ``model.json`` (format ``lcd-onnx/1``) names
each graph's file, sha256 and input/output names, the descriptor size, patch size,
points per patch, cube radius and the axes 3D patches are cut in; :func:`load_bundle`
checks all of it before any session is created, so a truncated or swapped file fails
at start-up with a message naming the file. :class:`ModelSpec` is what the pipelines
need to know about a model (no files, no sessions).

Graph item shapes (one row; the batch dimension N is dynamic)::

    patch_encoder  (P, P, 3) float32 RGB in [0, 1] -> (D,) unit descriptor
    patch_decoder  (D,)                           -> (P, P, 3)
    point_encoder  (NP, 6) xyz / radius + rgb     -> (D,)
    point_decoder  (D,)                           -> (NP, 6)
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

FORMAT = "lcd-onnx/1"
GRAPHS = ("patch_encoder", "patch_decoder", "point_encoder", "point_decoder")
# Default tensor names of the export, used when model.json does not name them.
DEFAULT_IO = {
    "patch_encoder": ("patches", "descriptors"),
    "patch_decoder": ("descriptors", "patches"),
    "point_encoder": ("points", "descriptors"),
    "point_decoder": ("descriptors", "points"),
}


@dataclass(frozen=True)
class ModelSpec:
    """What a pipeline needs to know about a model: sizes and conventions, no weights.

    descriptor_dim D; patch_size P (pixels); num_points NP per 3D patch; radius (m) of
    the patch cube; point_axes: "world", "camera" or "gravity" (see :mod:`lcd.patches`).
    """

    descriptor_dim: int
    patch_size: int = 64
    num_points: int = 1024
    radius: float = 0.15
    point_axes: str = "world"

    def item_shapes(self) -> dict[str, tuple[tuple[int, ...], tuple[int, ...]]]:
        """graph -> (input item shape, output item shape)."""
        d, p, n = self.descriptor_dim, self.patch_size, self.num_points
        return {
            "patch_encoder": ((p, p, 3), (d,)),
            "patch_decoder": ((d,), (p, p, 3)),
            "point_encoder": ((n, 6), (d,)),
            "point_decoder": ((d,), (n, 6)),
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

    @property
    def point_axes(self) -> str:
        """The axes the model's 3D patches are cut in: "world", "camera" or "gravity" (lcd.patches)."""
        return str(self.card.get("point_axes", "world"))

    @property
    def vocabulary(self) -> "np.ndarray | None":
        """The (C, D) float32 VLAD dictionary the bundle ships (``model.json`` ``vocabulary``: path, sha256), or None.

        Raises BundleError when the file is missing, its sha256 differs, or its shape is not (C, D).
        """
        entry = self.card.get("vocabulary")
        if not entry:
            return None
        import numpy as np

        path = self.root / str(entry.get("path", ""))
        if not path.is_file():
            raise BundleError(f"{self.root / 'model.json'}: vocabulary file {path.name!r} is missing")
        if entry.get("sha256") and sha256_file(path) != entry["sha256"]:
            raise BundleError(f"{path}: sha256 differs from model.json (a damaged or replaced vocabulary)")
        centers = np.load(path, allow_pickle=False)
        if centers.ndim != 2 or centers.shape[1] != self.descriptor_dim:
            raise BundleError(f"{path}: shape {centers.shape}, expected (C, {self.descriptor_dim})")
        return centers.astype(np.float32)

    @property
    def spec(self) -> ModelSpec:
        return ModelSpec(self.descriptor_dim, self.patch_size, self.num_points, self.radius, self.point_axes)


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

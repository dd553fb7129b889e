"""The VLAD vocabulary that ships with a model: ``lcd export vocabulary``.

Place recognition (the submap store, ``lcd eval place-recognition``) aggregates a
submap's 3D descriptors and a query image's 2D descriptors into VLAD vectors over one
dictionary of C words. Fitted on the first submap a store receives, that dictionary
knows one room and one domain; fitted here, it comes from the training scenes and from
both domains, with a fixed seed, and it travels with the model:

    bundle/vocabulary.npy      (C, D) float32 k-means centres
    bundle/model.json          "vocabulary": {"path", "sha256", "words", "domains",
                               "rows", "descriptors", "seed", "fitted_on": [h5 names]}

Descriptors: ``rows`` pairs drawn uniformly (seeded) from the training h5 files, each
pair's 64x64 image patch through the bundle's patch encoder and its 3D patch through
the point encoder (``domains="both"``: 2 x rows descriptors; ``"points"``: the 3D ones
only), then FAISS k-means (:func:`lcd.vlad.fit_dictionary`, the same seed). A store
opened on the bundle uses this dictionary and refuses one written with another.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

from lcd.vlad import fit_dictionary

DOMAINS = ("both", "points", "images")
CHUNK_ROWS = 256  # rows per encoder run while fitting
FILE = "vocabulary.npy"


class VocabularyError(ValueError):
    """Bad arguments or data for a vocabulary."""


def sample_pairs(files: Sequence[str | Path], rows: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``rows`` pairs drawn uniformly without replacement across ``files`` (official LCD h5 layout).

    Returns images (rows, 64, 64, 3) float32 in [0, 1] and points (rows, 1024, 6) float32.
    """
    import h5py

    counts = []
    for f in files:
        with h5py.File(f, "r") as h5:
            if "images" not in h5 or "points" not in h5:
                raise VocabularyError(f"{f}: not an LCD pair file (needs 'images' and 'points')")
            counts.append(len(h5["images"]))
    total = int(sum(counts))
    if total == 0:
        raise VocabularyError("the training files hold no pairs")
    rows = min(int(rows), total)
    pick = np.sort(np.random.default_rng(seed).choice(total, rows, replace=False))
    images, points = [], []
    start = 0
    for f, n in zip(files, counts):
        mine = pick[(pick >= start) & (pick < start + n)] - start
        start += n
        if len(mine) == 0:
            continue
        with h5py.File(f, "r") as h5:
            img = h5["images"][mine]
            images.append(img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32))
            points.append(h5["points"][mine].astype(np.float32))
    return np.concatenate(images), np.concatenate(points)


def fit_vocabulary(model, files: Sequence[str | Path], words: int = 64, domains: str = "both", rows: int = 4096, seed: int = 0,
                   threads: int | None = None) -> tuple[np.ndarray, dict]:  # fmt: skip
    """The dictionary (words, D) float32 and its model.json entry (less path and sha256).

    model: a bundle folder, or encoders with ``patches(images)`` / ``points(points)``.
    """
    if domains not in DOMAINS:
        raise VocabularyError(f"domains must be one of {', '.join(DOMAINS)}, got {domains!r}")
    if words < 1 or rows < 1:
        raise VocabularyError(f"need words >= 1 and rows >= 1, got {words} and {rows}")
    if not files:
        raise VocabularyError("no training files")
    encoders = model
    if isinstance(model, (str, Path)):
        from lcd.runtime import Model

        # lcd.runtime: the one onnxruntime wrapper. Chunks of 256 rows: the point encoder holds an
        # (N, 1024, 1024) activation, so 4096 rows in one run would take ~17 GB.
        chunks = {"patch_encoder": CHUNK_ROWS, "point_encoder": CHUNK_ROWS}
        encoders = Model(model, graphs=("patch_encoder", "point_encoder"), threads=threads, chunk_sizes=chunks)
    images, points = sample_pairs(files, rows, seed)
    parts = []
    if domains in ("both", "images"):
        parts.append(np.asarray(encoders.patches(images), np.float32))
    if domains in ("both", "points"):
        parts.append(np.asarray(encoders.points(points), np.float32))
    x = np.concatenate(parts)
    if len(x) < words:
        raise VocabularyError(f"{len(x)} descriptors cannot fit {words} words; use more rows")
    centers = fit_dictionary(x, words, seed)
    info = {"words": int(words), "domains": domains, "rows": int(len(images)), "descriptors": int(len(x)), "seed": int(seed),
            "fitted_on": [Path(f).name for f in files]}  # fmt: skip
    return centers, info


def _atomic(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it 0600; a bundle is read by other users (e.g. a container's)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_vocabulary(bundle_dir: str | Path, centers: np.ndarray, info: dict) -> Path:
    """Write ``vocabulary.npy`` into a bundle and list it (path, sha256, ``info``) in its model.json."""
    import io

    root = Path(bundle_dir)
    card_path = root / "model.json"
    card = json.loads(card_path.read_text())
    centers = np.ascontiguousarray(centers, np.float32)
    if centers.ndim != 2 or centers.shape[1] != int(card["descriptor_dim"]):
        raise VocabularyError(f"a vocabulary of {card['name']} must be (C, {card['descriptor_dim']}), got {centers.shape}")
    buf = io.BytesIO()
    np.save(buf, centers, allow_pickle=False)
    data = buf.getvalue()
    _atomic(root / FILE, data)
    card["vocabulary"] = {"path": FILE, "sha256": hashlib.sha256(data).hexdigest(), **info}
    _atomic(card_path, (json.dumps(card, indent=2) + "\n").encode())
    return root / FILE

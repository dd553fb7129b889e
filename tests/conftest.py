"""Shared fixtures: one synthetic RGB-D scene per session, written to disk and built into an h5.

- ``synthetic_scene``: the :class:`lcd.synthetic.Scene` (seed 0, 320x240, 20 frames)
- ``synthetic_scan``: that scene in the 3DMatch layout, the scan folder Path
- ``synthetic_h5``: 64 pairs built from ``synthetic_scan`` (seed 0, one worker), the h5 Path

Tests never read /work/shared: a clean clone has no real data.
"""

from __future__ import annotations

from pathlib import Path

import pytest

SYNTHETIC_PAIRS = 64


@pytest.fixture(scope="session")
def synthetic_scene():
    from lcd.synthetic import make_scene

    return make_scene(seed=0)


@pytest.fixture(scope="session")
def synthetic_scan(synthetic_scene, tmp_path_factory) -> Path:
    from lcd.synthetic import write_scene

    return write_scene(synthetic_scene, tmp_path_factory.mktemp("scans") / "synthetic-room", layout="3dmatch")


@pytest.fixture(scope="session")
def synthetic_h5(synthetic_scan, tmp_path_factory) -> Path:
    from lcd.training.build import build_dataset

    out = tmp_path_factory.mktemp("h5") / "synthetic.h5"
    return build_dataset([synthetic_scan], out, SYNTHETIC_PAIRS, seed=0, workers=1, progress=False)

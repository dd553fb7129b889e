"""Shared fixtures: one synthetic RGB-D scene per session, written to disk and built into an h5.

- ``synthetic_scene``: the :class:`lcd.synthetic.Scene` (seed 0, 320x240, 20 frames)
- ``synthetic_scan``: that scene in the 3DMatch layout, the scan folder Path
- ``synthetic_h5``: 64 pairs built from ``synthetic_scan`` (seed 0, one worker), the h5 Path
- ``bundle_dir``: the shipped untrained placeholder (models/lcd-d256-untrained: fixed, seeded) when it
  exists, else a stand-in with the same I/O (:mod:`lcdtest.standin`); ``card``: its model.json;
  ``reference(graph, batch)``: its ONNX graphs run by onnxruntime directly
- ``scene``: a small synthetic scene (160x120, 4 frames) for the server and SDK tests
- ``postgres``: a real PostgreSQL server started from the machine's binaries (:mod:`lcdtest.postgres`);
  ``pg_url``: a fresh empty database on it for one test. Where no server can start, the tests
  that need one are skipped, saying why

Tests never read /work/shared: a clean clone has no real data.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lcdtest.servers import DEFAULT_BUNDLE
from lcdtest.standin import make_standin_bundle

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


@pytest.fixture(scope="session")
def bundle_dir(tmp_path_factory) -> Path:
    if (DEFAULT_BUNDLE / "model.json").is_file():
        return DEFAULT_BUNDLE
    return make_standin_bundle(tmp_path_factory.mktemp("bundle"))


@pytest.fixture(scope="session")
def card(bundle_dir) -> dict:
    return json.loads((bundle_dir / "model.json").read_text())


@pytest.fixture(scope="session")
def reference(bundle_dir, card):
    """Run a bundle graph with onnxruntime directly: ``reference(name, batch) -> array``."""
    import onnxruntime as ort

    sessions = {name: ort.InferenceSession(str(bundle_dir / entry["path"]), providers=["CPUExecutionProvider"]) for name, entry in card["files"].items()}

    def run(name: str, batch: np.ndarray) -> np.ndarray:
        entry = card["files"][name]
        return sessions[name].run([entry["output"]], {entry["input"]: np.asarray(batch, np.float32)})[0]

    return run


@pytest.fixture(scope="session")
def scene():
    """A small synthetic RGB-D scene (deterministic)."""
    from lcd.synthetic import make_scene

    return make_scene(seed=0, width=160, height=120, num_frames=4)


@pytest.fixture(scope="session")
def postgres():
    """A PostgreSQL server for the session (initdb + pg_ctl on a temp folder and a free port)."""
    from lcdtest.postgres import PostgresServer, unavailable

    why = unavailable()
    if why is not None:
        pytest.skip(f"PostgreSQL store tests need a PostgreSQL server: {why}")
    server = PostgresServer().start()
    yield server
    server.stop()


@pytest.fixture
def pg_url(postgres, request) -> str:
    """A new empty database for this test; its URL."""
    import hashlib

    name = "t_" + hashlib.sha256(request.node.nodeid.encode()).hexdigest()[:16]
    return postgres.create_database(name)

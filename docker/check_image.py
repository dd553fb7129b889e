"""The service image's build check: what docker/Dockerfile removed to keep the image small took nothing the service uses.

Run by the Dockerfile's runtime stage (a failure fails the build), and by hand with
``podman run --rm lcd-service python /app/check_image.py``. It imports every module of the
installed package that ``lcd serve`` and the client commands can load (training and the
evaluations are not in the image's job), runs each graph of the bundled models, and calls
the native code the pipelines call: SciPy's k-d tree, Delaunay interpolation and filters,
OpenCV's codecs, PnP, optical flow and SIFT, FAISS. Prints one line per part.
"""

from __future__ import annotations

import importlib
import importlib.util
import pkgutil
import sys
from pathlib import Path

import numpy as np

# lcd's packages (pyproject.toml maps them onto several folders, so an editable install cannot walk them from lcd alone)
PACKAGES = ("lcd", "lcd.scans", "lcd.server", "lcd.server.rest", "lcd.server.oip", "lcd.server.submaps", "lcd.client", "lcd.v1", "lcd.oip")
SKIP = ("lcd.training", "lcd.evaluation")  # need torch / h5py, which the image leaves out on purpose
ABSENT = ("torch", "h5py")


def modules() -> list[str]:
    names = []
    for package in PACKAGES:
        names.append(package)
        for info in pkgutil.iter_modules(importlib.import_module(package).__path__, package + "."):
            if not info.ispkg and not info.name.startswith(SKIP):
                names.append(info.name)
    for name in names:
        importlib.import_module(name)
    return sorted(set(names))


def models(root: Path) -> list[str]:
    from lcd.runtime import Model

    done, rng = [], np.random.default_rng(0)
    for folder in sorted(p.parent for p in root.glob("*/model.json")):
        model = Model(folder, graphs=_graphs(folder))
        for name in model.sessions:
            out = model.run(name, model.example(name, 2, rng))
            assert out.shape[0] == 2 and np.isfinite(out).all(), (folder.name, name)
            done.append(f"{folder.name}/{name}")
    assert done, f"no bundle under {root}"
    return done


def _graphs(folder: Path) -> list[str]:
    from lcd.bundle import load_bundle

    return list(load_bundle(folder).graphs)


def native() -> None:
    import cv2
    import faiss
    from scipy.interpolate import griddata
    from scipy.ndimage import distance_transform_edt, minimum_filter
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    xyz = rng.random((2000, 3))
    tree = cKDTree(xyz)
    d, i = tree.query(xyz[:10], k=4, distance_upper_bound=0.5)
    assert (i[:, 0] == np.arange(10)).all() and (d[:, 0] == 0).all()
    assert all(len(b) >= 1 for b in tree.query_ball_point(xyz[:10], r=0.1, p=np.inf, return_sorted=True))
    z = griddata(xyz[:, :2], xyz[:, 0], np.array([[0.5, 0.5]]), method="linear")
    assert abs(float(z[0]) - 0.5) < 1e-6
    assert minimum_filter(np.arange(25.0).reshape(5, 5), size=3)[2, 2] == 6.0
    assert distance_transform_edt(np.eye(5) == 0)[0, 4] > 2.0

    image = (rng.random((64, 80, 3)) * 255).astype(np.uint8)
    ok, png = cv2.imencode(".png", image)
    assert ok and (cv2.imdecode(png, cv2.IMREAD_COLOR) == image).all()
    ok, jpg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok and cv2.imdecode(jpg, cv2.IMREAD_COLOR).shape == image.shape
    gray = cv2.cvtColor(cv2.resize(image, (160, 128), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
    cv2.SIFT_create().detectAndCompute(gray, None)
    pts = np.float32([[40, 40], [80, 60]]).reshape(-1, 1, 2)
    cv2.calcOpticalFlowPyrLK(gray, gray, pts, None)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    world = rng.random((30, 3)) + [0, 0, 2]
    uv = world @ K.T
    uv = (uv[:, :2] / uv[:, 2:]).astype(np.float64)
    ok, rvec, tvec, _ = cv2.solvePnPRansac(world, uv, K, None, flags=cv2.SOLVEPNP_SQPNP)
    assert ok and np.abs(tvec).max() < 1e-3, tvec

    index = faiss.IndexFlatL2(16)
    v = rng.random((100, 16)).astype(np.float32)
    index.add(v)
    assert (index.search(v[:5], 1)[1][:, 0] == np.arange(5)).all()


def main() -> None:
    names = modules()
    print(f"imported {len(names)} modules of lcd")
    present = [m for m in ABSENT if importlib.util.find_spec(m) is not None]
    assert not present, f"the image should not hold {present}"
    print(f"absent, as meant: {', '.join(ABSENT)}")
    root = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("models")
    print(f"ran {', '.join(models(root))}")
    native()
    print("scipy (cKDTree, griddata, ndimage), OpenCV (codecs, PnP, flow, SIFT), FAISS: ok")


if __name__ == "__main__":
    main()

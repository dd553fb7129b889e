"""How fast a real ``lcd serve`` refuses the requests that once took it down; prints figures (not a test).

The three hostile requests of ``tests/test_server/test_limits.py``, each sent ``--repeats`` times
against the default settings: ``radius`` 5 m on a 100k-point cloud (``max_radius_factor``), a
20,000 x 20,000 match (``max_match_pairs``) and a 16,000 x 16,000 PNG of under 1 MB
(``max_image_pixels``). Printed per request: the status, the body size sent, and the median and
worst wall time from sending to the 413 (upload and JSON parsing included), beside one normal
request of the same route for scale.

    python benchmarks/bench_limits.py [--model models/lcd-d256] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # lcdtest: the real servers and the PNG helper of the test suite


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, default=REPO / "models" / "lcd-d256")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()

    import httpx

    from lcd.arrays import dumps, encode
    from lcdtest.helpers import big_png
    from lcdtest.servers import ServerProcess

    rng = np.random.default_rng(0)
    cloud = rng.uniform(0, 1, (100_000, 6)).astype(np.float32)
    cloud[:, :3] *= 10.0
    a = rng.normal(size=(20_000, 8)).astype(np.float32)
    png = big_png(16_000, 16_000)
    small = np.ascontiguousarray(cloud[:2000])
    cases = {
        "radius 5 m, 100k-point cloud": dict(url="/describe/points", content=dumps({"cloud": encode(cloud), "keypoints": encode(cloud[:256, :3]), "radius": 5.0})),
        "20,000 x 20,000 match": dict(url="/match", content=dumps({"a": encode(a), "b": encode(a)})),
        "16,000 x 16,000 PNG": dict(url="/describe/image", files={"image": ("big.png", png)}, data={"keypoints": "[[10, 10]]", "patch_size": "8"}),
        "normal: 2,000-point cloud, 4 keypoints": dict(url="/describe/points", content=dumps({"cloud": encode(small), "keypoints": encode(small[:4, :3])})),
    }
    tmp = Path(tempfile.mkdtemp(prefix="bench-limits-"))
    srv = ServerProcess(args.model, tmp / "data", tmp / "serve.log").wait_ready()
    print(f"lcd serve on {args.model.name}, default limits; {args.repeats} repeats each\n")
    print("| request | body | status | the setting the message names | median / worst ms |\n|---|---|---|---|---|")
    try:
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            for name, kw in cases.items():
                kw = dict(kw)
                if "content" in kw:
                    kw["headers"] = {"content-type": "application/json"}
                size = len(kw["content"]) if "content" in kw else len(png)
                times, status = [], None
                for _ in range(args.repeats):
                    t = time.perf_counter()
                    r = c.post(**kw)
                    times.append(1000 * (time.perf_counter() - t))
                    status = r.status_code
                found = re.search(r"\b(max_[a-z_]+)", json.loads(r.text).get("error", {}).get("message", "")) if status >= 400 else None
                print(f"| {name} | {size / 2**20:.1f} MiB | {status} | {found.group(1) if found else ''} | {np.median(times):.0f} / {max(times):.0f} |")
    finally:
        srv.stop()


if __name__ == "__main__":
    main()

"""Write the pre-sites storage fixtures: a data folder and a PostgreSQL dump as the release before "sites" wrote them.

Run from a checkout of commit 06c976a (the release whose storage layout these files freeze), with THAT checkout's
``lcd`` (``lcd.server``, ``lcd.client``) on the import path, e.g.::

    git worktree add /work/scratch/oldrel 06c976a && cd /work/scratch/oldrel
    python -m venv --system-site-packages /work/scratch/oldvenv
    /work/scratch/oldvenv/bin/pip install --no-deps -e /work/scratch/oldrel
    /work/scratch/oldvenv/bin/python tests/data/pre-sites/make.py --out /path/to/checkout/tests/data/pre-sites

(the script refuses to run when ``lcd`` resolves outside the current folder, or the current folder is not at 06c976a).

What it does, through the old code's real write path only:

1. the synthetic room of tests/conftest.py's ``scene`` fixture (``make_scene(seed=0, width=160, height=120, num_frames=4)``);
2. starts the old ``lcd serve`` (tests/lcdtest/servers.py's ``ServerProcess``: ``python -m lcd.cli serve``) with the
   bundle models/lcd-d256-untrained, first on an empty data folder (the default folder store), then on an empty
   PostgreSQL database (``LCD_SUBMAP_STORE=postgresql://...``, a throw-away server from tests/lcdtest/postgres.py);
3. posts through the old SDK (``lcd.client.LCDClient``, POST /submaps) three submaps: "kf-room" (keyframes 0-2:
   colour + depth + pose + intrinsics), "cloud-room" (a fused cloud of the scene), "Cloud-Room" (another fused cloud;
   an id differing only in case), each with metadata; reads back GET /submaps, GET /submaps/{id},
   GET /submaps/{id}/keyframes and /cloud, and POST /submaps/search (k=3, patch_size=32, grid_step=16) with frame 3's image;
4. stops the server (SIGTERM), re-opens the store with the old code (``lcd.server.submaps.open_store``, as the service
   does) and records what it holds: ``expected.json``;
5. saves ``folder/`` (the whole data folder as written) and ``postgres.sql.gz`` (``pg_dump --no-owner --no-privileges``,
   ``gzip -n -9``), then checks both: the dump restored with psql into a fresh database (row counts, and the old
   store opened on it gives the same expected.json section), the saved folder re-opened with the old store (3 submaps,
   the same section).

Hashes in expected.json are sha256 hex of C-order little-endian bytes: float32 for descriptors (K, D), keypoints
(K, 3), the VLAD (C * D), lifted-feature xyz (F, 3) / descriptors (F, Df) and the cloud (N, 6); the JPEG bytes as
stored for each thumbnail.
"""

from __future__ import annotations

import argparse
import copy
import gzip
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

COMMIT = "06c976a"
REPO = Path.cwd().resolve()
sys.path.insert(0, str(REPO / "tests"))  # lcdtest (the old checkout's test helpers)

import lcd  # noqa: E402
import lcd.client  # noqa: E402
import lcd.server  # noqa: E402

# server settings beyond the defaults: smaller arrays so that the fixtures stay small (the layout is the same)
SERVER_ENV = {
    "LCD_SUBMAP_MAX_KEYPOINTS": "88",  # LCD keypoints per submap (a seeded subsample, before the empty cubes go); the first needs 64 descriptors
    "LCD_SUBMAP_FEATURES_PER_KEYFRAME": "60",  # SIFT keypoints per keyframe before lifting
    "LCD_SUBMAP_CLOUD_VOXEL": "0.15",  # metres: the stored registration cloud
    "LCD_SUBMAP_THUMBNAIL_PX": "96",  # keyframe thumbnails, longest side (a resized view: its intrinsics differ from the frame's)
    "LCD_REGISTRATION_WARM": "false",  # no background preparation of the stored clouds (not needed here)
}
KEYFRAMES = (0, 1, 2)  # frames of "kf-room"
QUERY_FRAME = 3  # the search query's image (not a keyframe of "kf-room")
# the search's patch grid: with the server's defaults two hits tie at 0.0 here (the untrained bundle's 2D descriptors
# fall in none of the few populated words of "kf-room", whose 74 descriptors fitted the 64-word dictionary)
SEARCH = {"k": 3, "patch_size": 32, "grid_step": 16}
METADATA = {
    "kf-room": {"map": "room", "kind": "keyframes", "frames": list(KEYFRAMES), "note": "pré-sites ✓", "nested": {"floor": 1, "tags": ["a", "b"]}},
    "cloud-room": {"map": "room", "kind": "cloud", "frames": [0, 1, 2, 3]},
    "Cloud-Room": {"map": "Room", "kind": "cloud", "frames": [2, 3], "case": "upper"},
}


def sha(a) -> str:
    if isinstance(a, (bytes, bytearray, memoryview)):
        return hashlib.sha256(bytes(a)).hexdigest()
    return hashlib.sha256(np.ascontiguousarray(a, dtype="<f4").tobytes()).hexdigest()


def check_checkout() -> str:
    for mod in (lcd, lcd.server, lcd.client):
        path = Path(mod.__file__).resolve()
        if REPO not in path.parents:
            sys.exit(f"{mod.__name__} resolves to {path}, outside {REPO}: run with the checkout of {COMMIT}'s own lcd on the path")
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
    if not head.startswith(COMMIT):
        sys.exit(f"{REPO} is at {head}, not {COMMIT}")
    return head


def inputs(scene):
    from lcd.maps import Keyframe, fuse

    intr = scene.intrinsics.to_dict()
    kfs = [{"color": scene.colors[i], "depth": scene.depths[i], "pose": scene.poses[i], "intrinsics": intr} for i in KEYFRAMES]

    def fused(frames):
        return fuse([Keyframe(scene.colors[i], scene.depths[i], scene.poses[i], scene.intrinsics) for i in frames], {"cloud_voxel": 0.03})

    return {"kf-room": {"keyframes": kfs}, "cloud-room": {"cloud": fused([0, 1, 2, 3])}, "Cloud-Room": {"cloud": fused([2, 3])}}


def write_through_server(bundle: Path, data_dir: Path, log: Path, env: dict, scene, posts) -> dict:
    """The old lcd serve on this store: the three submaps posted, what the REST API answers about them."""
    from lcd.client import LCDClient
    from lcdtest.servers import ServerProcess

    srv = ServerProcess(bundle, data_dir, log, {**SERVER_ENV, **env}).wait_ready(180)
    try:
        with LCDClient(srv.url, timeout=300, retries=0) as c:
            added = {sid: c.add_submap(sid, metadata=METADATA[sid], **posts[sid]) for sid in posts}
            listed = c.list_submaps()
            got = {sid: c.get_submap(sid) for sid in posts}
            views = {sid: c.submap_keyframes(sid) for sid in posts}
            clouds = {sid: c.submap_cloud(sid, max_points=1_000_000) for sid in posts}
            hits = c.search_submaps(scene.colors[QUERY_FRAME], **SEARCH)
            import httpx

            index = httpx.get(srv.url + "/submaps", timeout=60).json()["index"]
    finally:
        rc = srv.stop()
    if rc != 0:
        raise RuntimeError(f"lcd serve exited with {rc}:\n{srv.log()[-4000:]}")
    for sid in posts:
        assert added[sid] == got[sid], (sid, added[sid], got[sid])
    assert [r["id"] for r in listed] == sorted(posts), listed
    scores = [h["score"] for h in hits]
    assert len(hits) == 3 and all(a > b for a, b in zip(scores, scores[1:])), f"top-3 not strictly ordered: {hits}"
    return {"records": got, "listed": listed, "index": index, "rest_views": views, "rest_clouds": clouds,
            "search": [{"id": h["id"], "score": h["score"], "metadata": h["metadata"]} for h in hits]}  # fmt: skip


def open_old_store(bundle: Path, **settings):
    """The store as the old service opens it (server/service.py: _load)."""
    from lcd.bundle import load_bundle
    from lcd.server.settings import Settings
    from lcd.server.submaps import open_store

    b = load_bundle(bundle)
    model_id = {"model": b.name, "point_encoder_sha256": b.graphs["point_encoder"].sha256}
    return open_store(Settings(model=bundle, **settings), b.descriptor_dim, model_id, b.vocabulary)


def summarize(store) -> dict:
    """What the old store holds, read back through its own API (arrays(), features(), cloud(), views(), stored VLADs)."""
    out = {"kind": store.kind, "count": len(store), "ids": [r["id"] for r in store.list()], "dictionary_sha256": sha(store.centers), "submaps": {}}
    vlads = dict(store._read_vlads([r["id"] for r in store.list()]))
    for record in store.list():
        sid = record["id"]
        descriptors, keypoints = store.arrays(sid)
        features = store.features(sid)
        cloud = store.cloud(sid)
        views = store.views(sid)
        out["submaps"][sid] = {
            "record": record,  # as the store holds it
            "vlad": {"dim": int(vlads[sid].size), "sha256": sha(vlads[sid])},
            "descriptors": {"count": len(descriptors), "shape": list(descriptors.shape), "sha256": sha(descriptors)},
            "keypoints": {"count": len(keypoints), "shape": list(keypoints.shape), "sha256": sha(keypoints)},
            "features": None if features is None else {"kind": features.kind, "count": len(features), "descriptor_dim": int(features.descriptors.shape[1]),
                                                        "xyz_sha256": sha(features.xyz), "descriptors_sha256": sha(features.descriptors)},
            "cloud": None if cloud is None else {"count": len(cloud), "shape": list(cloud.shape), "sha256": sha(cloud)},
            "views": {"count": len(views), "poses": [np.asarray(v["pose"], np.float64).tolist() for v in views],
                      "intrinsics": [v["intrinsics"] for v in views], "thumbnail_sha256": [sha(v["thumbnail"]) for v in views],
                      "thumbnail_bytes": [len(v["thumbnail"]) for v in views]},
        }  # fmt: skip
    return out


def check_rest_against_store(rest: dict, held: dict) -> None:
    """The REST answers and the stored copy agree (records, keyframe views, cloud sizes)."""
    for sid, s in held["submaps"].items():
        assert rest["records"][sid]["id"] == s["record"]["id"] and rest["records"][sid]["metadata"] == s["record"]["metadata"], sid
        rv = rest["rest_views"][sid]
        assert [sha(v["thumbnail"]) for v in rv] == s["views"]["thumbnail_sha256"], sid
        assert all(np.array_equal(np.asarray(v["pose"]), np.asarray(p)) for v, p in zip(rv, s["views"]["poses"])), sid
        total = s["cloud"]["count"] if s["cloud"] is not None else s["keypoints"]["count"]
        assert len(rest["rest_clouds"][sid]) == total, (sid, len(rest["rest_clouds"][sid]), total)


def section(rest: dict, held: dict, **more) -> dict:
    check_rest_against_store(rest, held)
    submaps = copy.deepcopy(held["submaps"])
    for sid, s in submaps.items():  # the record as GET /submaps/{id} returned it, beside the stored one
        s["rest_record"] = rest["records"][sid]
    return {**more, "store": {k: held[k] for k in ("kind", "count", "ids", "dictionary_sha256")}, "index": rest["index"],
            "submaps": submaps, "search": {"request": {"image": f"scene.colors[{QUERY_FRAME}] (160x120 uint8 RGB, sent by the SDK as an array)", **SEARCH}, "hits": rest["search"]}}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent, help="the fixture folder (default: this script's)")
    args = ap.parse_args()
    head = check_checkout()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    for old in ("folder", "postgres.sql.gz", "expected.json"):
        p = out / old
        shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)

    from lcd.synthetic import make_scene
    from lcdtest.postgres import PostgresServer

    bundle = REPO / "models" / "lcd-d256-untrained"
    scene = make_scene(seed=0, width=160, height=120, num_frames=4)
    posts = inputs(scene)
    work = Path(tempfile.mkdtemp(prefix="pre-sites-"))
    expected = {
        "about": "what the pre-sites release (commit 06c976a) wrote and read back; see make.py",
        "commit": head, "bundle": "models/lcd-d256-untrained", "server_env": SERVER_ENV,
        "scene": {"make_scene": {"seed": 0, "width": 160, "height": 120, "num_frames": 4}, "keyframes_of_kf-room": list(KEYFRAMES),
                  "clouds": {"cloud-room": "lcd.maps.fuse of frames 0-3, cloud_voxel 0.03", "Cloud-Room": "lcd.maps.fuse of frames 2-3, cloud_voxel 0.03"}},
        "metadata": METADATA,
        "hashes": "sha256 hex of C-order little-endian float32 bytes (descriptors, keypoints, vlad, features, cloud, dictionary); JPEG bytes as stored (thumbnails)",
    }  # fmt: skip

    # ---- the data folder --------------------------------------------------------------
    data = work / "data"
    rest = write_through_server(bundle, data, work / "serve-folder.log", {}, scene, posts)
    store = open_old_store(bundle, data_dir=data)
    held = summarize(store)
    store.close()
    shutil.copytree(data, out / "folder")
    files = sorted(str(p.relative_to(out / "folder")) for p in (out / "folder").rglob("*") if p.is_file())
    names = {sid: Path(store._files[sid]).name for sid in held["ids"]}
    expected["folder"] = section(rest, held, files=files, submap_files=names, store_json=json.loads((data / "store.json").read_text()))
    again = open_old_store(bundle, data_dir=out / "folder")  # the saved copy, re-opened
    reopened = summarize(again)
    again.close()
    assert reopened == held and reopened["count"] == 3 and reopened["ids"] == ["Cloud-Room", "cloud-room", "kf-room"], reopened["ids"]
    print(f"folder: {reopened['count']} submaps re-opened from {out / 'folder'}: {reopened['ids']}")

    # ---- PostgreSQL -------------------------------------------------------------------
    pg = PostgresServer().start()
    try:
        url = pg.create_database("lcd_pre_sites")
        rest = write_through_server(bundle, work / "unused-data", work / "serve-pg.log", {"LCD_SUBMAP_STORE": url}, scene, posts)
        store = open_old_store(bundle, data_dir=work / "unused-data", submap_store=url)
        held = summarize(store)
        store.close()
        dump = subprocess.run([str(pg.bin / "pg_dump"), "--no-owner", "--no-privileges", "--dbname", url], capture_output=True, check=True).stdout
        (out / "postgres.sql.gz").write_bytes(gzip.compress(dump, 9, mtime=0))
        import psycopg

        with psycopg.connect(url) as conn:
            rows = {t: conn.execute(f"SELECT count(*) FROM {t}").fetchone()[0] for t in ("lcd_store", "lcd_submaps")}
            meta = conn.execute("SELECT meta FROM lcd_store").fetchone()[0]
        expected["postgres"] = section(rest, held, database="lcd_pre_sites", rows=rows, lcd_store_meta=meta,
                                       dump=f"{pg.bin / 'pg_dump'} --no-owner --no-privileges (PostgreSQL {pg.bin.parent.name}), gzip -n -9")  # fmt: skip

        # restore into a fresh database with psql, count, and open it with the old store
        restored = pg.create_database("lcd_restored")
        psql = subprocess.run(f"gunzip -c {out / 'postgres.sql.gz'} | {pg.bin / 'psql'} -X -q -v ON_ERROR_STOP=1 --dbname '{restored}'",
                              shell=True, capture_output=True, text=True)  # fmt: skip
        if psql.returncode != 0:
            raise RuntimeError(f"psql restore failed ({psql.returncode}):\n{psql.stdout}\n{psql.stderr}")
        with psycopg.connect(restored) as conn:
            rows2 = {t: conn.execute(f"SELECT count(*) FROM {t}").fetchone()[0] for t in ("lcd_store", "lcd_submaps")}
        assert rows2 == rows == {"lcd_store": 1, "lcd_submaps": 3}, (rows, rows2)
        again = open_old_store(bundle, data_dir=work / "unused-data", submap_store=restored)
        reopened = summarize(again)
        again.close()
        assert reopened == held, "the restored database reads differently"
        print(f"postgres: restored into a fresh database: rows {rows2}; {reopened['count']} submaps: {reopened['ids']}")
    finally:
        pg.stop()

    (out / "expected.json").write_text(json.dumps(expected, indent=1, ensure_ascii=False) + "\n")
    shutil.rmtree(work, ignore_errors=True)
    same = {k: expected["folder"]["submaps"][sid][k] == expected["postgres"]["submaps"][sid][k]
            for sid in held["ids"] for k in ("vlad", "descriptors", "keypoints", "features", "cloud")}  # fmt: skip
    print("folder and postgres arrays identical:", all(same.values()))
    for p in sorted(out.rglob("*")):
        if p.is_file():
            print(f"{p.stat().st_size:>9}  {p.relative_to(out)}")


if __name__ == "__main__":
    main()

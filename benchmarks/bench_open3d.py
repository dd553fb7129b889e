"""Our hand-written registration stages against Open3D's on the same pairs: FPFH + RANSAC, then colored ICP.

The pairs are the ``rgbd-clouds`` protocol's (:mod:`lcd.evaluation.rgbd`): each held-out RGB-D query frame's depth
cloud (camera axes, 1 cm) against the bare-cloud submap holding the keyframe nearest its true camera (the oracle).
Per pair and per stage, both implementations get identical inputs:

- **global**: FPFH on a 5 cm grid (normals within 0.10 m, features within 0.25 m) and feature RANSAC at 7.5 cm
  (3-point samples, edge-length check 0.9): ``lcd.registration`` against Open3D's ``compute_fpfh_feature`` and
  ``registration_ransac_based_on_feature_matching``;
- **refine**: colored ICP at 4, 2, 1 cm (correspondences within 1.5 voxels) from the *same* initial pose (ours
  from our RANSAC's, Open3D's from Open3D's, and each from the other's): ``lcd.icp`` against
  ``registration_colored_icp``.

Prints the share of pairs within (0.10 m, 5 deg) after each stage, median errors and milliseconds (2 cores here; both
run on all cores). Open3D is not a dependency of the project: run this where ``pip install open3d-cpu`` is done
(it brings about 300 MB and dash / flask / plotly). Usage::

    python benchmarks/bench_open3d.py --scan ../shared/data/apc-desk --queries 10 --exclude 2
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scan", action="append", required=True, help="scan folder (repeatable: rooms pooled into one map)")
    p.add_argument("--model", default="models/lcd-d256")
    p.add_argument("--queries", type=int, default=10)
    p.add_argument("--exclude", type=int, default=2)
    p.add_argument("--submap-frames", type=int, default=10)
    p.add_argument("--overlap", type=int, default=3)
    p.add_argument("--keyframe-stride", type=int, default=2)
    args = p.parse_args()
    try:
        import open3d as o3d
    except ImportError:
        raise SystemExit("bench_open3d needs Open3D: pip install open3d-cpu (not a dependency of the project)") from None

    from lcd import icp
    from lcd.evaluation.common import load_encoders
    from lcd.evaluation.localization import query_frames
    from lcd.evaluation.relocalization import oracle_submap
    from lcd.evaluation.rgbd import cloud_maps, confs
    from lcd.localize import pose_error
    from lcd.matching import match_descriptors
    from lcd.registration import ransac
    from lcd.rgbd import RGBDQuery, prepare_map
    from lcd.scans import open_scan

    reg = o3d.pipelines.registration
    scans = [open_scan(x) for x in args.scan]
    enc = load_encoders(args.model)
    conf = {**confs["default"], "submap_frames": args.submap_frames, "overlap": args.overlap, "keyframe_stride": args.keyframe_stride}
    queries = [query_frames(s.valid, None, args.queries) for s in scans]
    held = [{i for q in qs for i in range(q - args.exclude, q + args.exclude + 1)} for qs in queries]
    maps, _, plans_of, _, _ = cloud_maps(scans, enc, conf, held)

    def pcd(cloud):
        out = o3d.geometry.PointCloud()
        out.points = o3d.utility.Vector3dVector(np.asarray(cloud[:, :3], np.float64))
        out.colors = o3d.utility.Vector3dVector(np.asarray(cloud[:, 3:6], np.float64))
        return out

    def o3d_fpfh(cloud):
        down = pcd(cloud).voxel_down_sample(0.05)
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.10, max_nn=30))
        return down, reg.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=0.25, max_nn=100))

    def o3d_icp(src, tgt, init):
        T = init
        for v, it in zip((0.04, 0.02, 0.01), (30, 20, 12)):
            s, t = src.voxel_down_sample(v), tgt.voxel_down_sample(v)
            for c in (s, t):
                c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
            try:
                r = reg.registration_colored_icp(s, t, 1.5 * v, T, reg.TransformationEstimationForColoredICP(),
                                                 reg.ICPConvergenceCriteria(relative_fitness=1e-5, relative_rmse=1e-5, max_iteration=it))  # fmt: skip
            except RuntimeError:  # "No correspondences found": the start is too far off; the pose stays where it is
                return T
            T = r.transformation
        return T

    rows = []
    for r, s in enumerate(scans):
        plans, ids = plans_of[r]
        for q in queries[r]:
            frame = s.frame(q)
            data = maps[ids[oracle_submap(frame.pose, plans, s.poses)]]
            query = RGBDQuery(enc, enc.spec, frame.color, frame.depth, frame.intrinsics)
            row = {"scan": s.name, "frame": q}
            t = time.perf_counter()
            prepared = prepare_map(data.cloud)
            row["ours_prepare_ms"] = 1e3 * (time.perf_counter() - t)
            t = time.perf_counter()
            kp, f = query.fpfh
            m, _ = match_descriptors(f, prepared.fpfh, mutual=False)
            ours = ransac(kp[m[:, 0]], prepared.keypoints[m[:, 1]], 0.075, 100_000, 0.999, 0.9, seed=0).transform
            row["ours_global_ms"] = 1e3 * (time.perf_counter() - t)
            t = time.perf_counter()
            src_down, src_f = o3d_fpfh(query.cloud)
            tgt_down, tgt_f = o3d_fpfh(data.cloud)
            theirs = reg.registration_ransac_based_on_feature_matching(
                src_down, tgt_down, src_f, tgt_f, False, 0.075, reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(0.075)],
                reg.RANSACConvergenceCriteria(100_000, 0.999),
            ).transformation  # fmt: skip
            row["o3d_global_ms"] = 1e3 * (time.perf_counter() - t)  # its FPFH of both clouds included
            src, tgt = pcd(query.cloud), pcd(data.cloud)
            for name, init in (("ours", ours), ("o3d", theirs)):
                row[f"{name}_global"] = pose_error(init, frame.pose)
                t = time.perf_counter()
                row[f"{name}_init+ours_icp"] = pose_error(icp.icp(query.cloud, prepared.targets, init).transform, frame.pose)
                row[f"ours_icp_ms_{name}"] = 1e3 * (time.perf_counter() - t)
                t = time.perf_counter()
                row[f"{name}_init+o3d_icp"] = pose_error(o3d_icp(src, tgt, init), frame.pose)
                row[f"o3d_icp_ms_{name}"] = 1e3 * (time.perf_counter() - t)
            rows.append(row)
            print(f"{s.name} {q}: " + ", ".join(f"{k} {v[1]:.3f} m / {v[0]:.1f} deg" for k, v in row.items() if isinstance(v, tuple)), flush=True)

    def within(key):
        return np.mean([(r[key][1] < 0.10) & (r[key][0] < 5.0) for r in rows])

    print(f"\n{len(rows)} pairs (query frame, oracle submap) of {', '.join(s.name for s in scans)}; within (0.10 m, 5 deg), median error, ms")
    for key, ms in (("ours_global", "ours_global_ms"), ("o3d_global", "o3d_global_ms"), ("ours_init+ours_icp", "ours_icp_ms_ours"),
                    ("ours_init+o3d_icp", "o3d_icp_ms_ours"), ("o3d_init+ours_icp", "ours_icp_ms_o3d"), ("o3d_init+o3d_icp", "o3d_icp_ms_o3d")):  # fmt: skip
        errs = np.array([r[key] for r in rows])
        print(f"  {key:22s} {within(key):.2f}   {np.median(errs[:, 1]):.3f} m / {np.median(errs[:, 0]):.2f} deg   {np.median([r[ms] for r in rows]):7.1f} ms")
    print(f"  ours: preparing a submap cloud (normals, gradients, FPFH; once per submap, cached) {np.median([r['ours_prepare_ms'] for r in rows]):.0f} ms")


if __name__ == "__main__":
    main()

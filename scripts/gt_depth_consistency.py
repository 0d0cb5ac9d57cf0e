#!/usr/bin/env python3
"""How far a sequence's ground truth is from what its own depth registers to.

A depth-based tracker can only be as close to the ground truth as the depth
images agree with it. This script measures that agreement, independently of
s3slam, with Open3D:

1. Every frame's depth becomes a point cloud (``--voxel`` downsampling,
   normals from 5 cm neighbourhoods, depth beyond ``--depth-trunc`` dropped).
2. For each frame pair (i, i + g), g in ``--gaps`` (and, with
   ``--loop-every K``, every pair of K-th frames further apart, where their
   views overlap), point-to-plane ICP starts
   at the *ground truth's* relative pose and refines it (3 cm, then 1 cm
   correspondences). Pairs with an inlier fraction under ``--min-fitness``
   are left out.
3. A pose graph over all those pairs (Open3D's Levenberg-Marquardt global
   optimisation, frame 0 fixed) starts at the ground truth and settles on the
   trajectory the depth registers to nearest it: the *depth-consistent*
   trajectory.

It prints:

* the ATE RMSE of the depth-consistent trajectory against the ground truth
  (rigid alignment, no scale, as the TUM benchmark and ``s3slam eval``);
  with ``--sim3`` also the scale-aligned one;
* per camera axis, the slope of the pairs' ICP rotation on the ground
  truth's (rotation vectors in the first camera of each pair, least squares
  through 0): 1 when the depth agrees with the ground truth's rotation rates;
* for each ``--compare`` trajectory (TUM format, e.g. an s3slam run's
  ``trajectory.txt``): its ATE against the ground truth and against the
  depth-consistent trajectory, matched by timestamp (within 0.02 s) on TUM
  and by line number on the layouts without timestamps.

On synthetic data (``s3slam synth``) the depth-consistent trajectory is within
millimetres of the ground truth; where it is not, the ground truth and the
depth disagree, and no tracker that trusts the depth gets closer than that
on average.

Usage::

    OMP_NUM_THREADS=2 python scripts/gt_depth_consistency.py DATASET \\
        [--max-frames N] [--gaps 1,3,10,30] [--loop-every 10] [--compare RUN/trajectory.txt ...] \\
        [--out-traj FILE] [--json]

DATASET is any layout ``open3d_odometry.py`` reads (TUM, Replica / s3slam
synth, 7-Scenes / 3DMatch). Needs ``open3d==0.19.0`` and ``numpy``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import open3d as o3d

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from open3d_odometry import (  # noqa: E402  (the sibling script is the layout reader)
    ImageLoader, open_sequence, pose_from_tum_fields, position_ate, read_stamped_list, write_tum_trajectory,
)

REG = o3d.pipelines.registration
MAX_MATCH_DT = 0.02


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Axis times angle of a rotation matrix (angles below pi)."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = np.sin(angle)
    return axis * (0.5 if s < 1e-9 else angle / (2.0 * s))


def depth_cloud(loader: ImageLoader, frame, seq, args) -> o3d.geometry.PointCloud:
    depth = loader.load_depth(frame)
    image = o3d.geometry.Image(depth)
    cloud = o3d.geometry.PointCloud.create_from_depth_image(
        image, seq.camera.o3d_intrinsic(), depth_scale=seq.depth_scale, depth_trunc=args.depth_trunc)
    cloud = cloud.voxel_down_sample(args.voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
    return cloud


def read_tum_poses(path: str) -> list[tuple[float, np.ndarray]]:
    poses = []
    for t, fields in read_stamped_list(path):
        if len(fields) < 7:
            sys.exit(f"{path}: a line at t={t} has {len(fields)} pose fields, expected 7 (tx ty tz qx qy qz qw)")
        poses.append((t, pose_from_tum_fields(fields)))
    return poses


def match_poses(traj: list[tuple[float, np.ndarray]], stamps: np.ndarray | None) -> list[tuple[int, np.ndarray]]:
    """(frame index, world_from_cam) for each trajectory pose: the frame whose timestamp is within
    MAX_MATCH_DT (TUM), or the frame of the same line number when the layout has no timestamps (stamps None)."""
    if stamps is None:
        return [(k, T) for k, (_, T) in enumerate(traj)]
    out = []
    for t, T in traj:
        k = int(np.argmin(np.abs(stamps - t)))
        if abs(stamps[k] - t) < MAX_MATCH_DT:
            out.append((k, T))
    return out


def match_positions(traj: list[tuple[float, np.ndarray]], stamps: np.ndarray | None) -> list[tuple[int, np.ndarray]]:
    """As match_poses, with each pose's position only."""
    return [(k, T[:3, 3]) for k, T in match_poses(traj, stamps)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", help="TUM RGB-D, Replica (s3slam synth) or 7-Scenes / 3DMatch folder")
    ap.add_argument("--camera", default=None, help="TUM camera fr1|fr2|fr3 (as open3d_odometry.py)")
    ap.add_argument("--max-frames", type=int, default=None, help="use only the first N frames")
    ap.add_argument("--gaps", default="1,3,10,30", help="frame gaps of the ICP pairs")
    ap.add_argument("--loop-every", type=int, default=0,
                    help="also pair every K-th frame with every K-th frame further than the largest gap "
                         "(long-range constraints where views overlap; 0: none)")
    ap.add_argument("--voxel", type=float, default=0.015, help="cloud downsampling (m)")
    ap.add_argument("--depth-trunc", type=float, default=3.5, help="ignore depth beyond this (m)")
    ap.add_argument("--min-fitness", type=float, default=0.3, help="least inlier fraction of a kept pair")
    ap.add_argument("--sim3", action="store_true", help="also report the scale-aligned ATE")
    ap.add_argument("--compare", nargs="*", default=[], help="TUM-format trajectories to score against both")
    ap.add_argument("--out-traj", default=None, help="write the depth-consistent trajectory (TUM format)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    try:
        gaps = sorted({int(g) for g in args.gaps.split(",") if g.strip()})
    except ValueError:
        sys.exit(f"--gaps {args.gaps!r}: expected comma-separated positive integers")
    if not gaps or gaps[0] < 1:
        sys.exit(f"--gaps {args.gaps!r}: expected comma-separated positive integers")

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    start = time.perf_counter()
    seq = open_sequence(args.dataset, args.camera)
    frames = [f for f in seq.frames[: args.max_frames] if f.world_from_cam_gt is not None]
    if len(frames) < 3:
        sys.exit(f"{args.dataset}: fewer than three frames with ground truth")
    loader = ImageLoader(seq.camera, seq.invalid_raw_depth)
    clouds = [depth_cloud(loader, f, seq, args) for f in frames]
    gt = [f.world_from_cam_gt for f in frames]

    graph = REG.PoseGraph()
    for pose in gt:
        graph.nodes.append(REG.PoseGraphNode(pose))
    rot_icp, rot_gt, skipped = [], [], 0
    for i in range(len(frames)):
        if i % 50 == 0:
            print(f"registering pairs from frame {i} of {len(frames)} ({time.perf_counter() - start:.0f} s)",
                  file=sys.stderr, flush=True)
        partners = [i + g for g in gaps]
        if args.loop_every > 0 and i % args.loop_every == 0:
            partners += list(range(i + args.loop_every * (gaps[-1] // args.loop_every + 1), len(frames),
                                   args.loop_every))
        for j in partners:
            g = j - i
            if j >= len(frames):
                continue
            i_from_j_gt = np.linalg.inv(gt[i]) @ gt[j]
            coarse = REG.registration_icp(clouds[j], clouds[i], 0.03, i_from_j_gt,
                                          REG.TransformationEstimationPointToPlane(),
                                          REG.ICPConvergenceCriteria(max_iteration=50))
            fine = REG.registration_icp(clouds[j], clouds[i], 0.01, coarse.transformation,
                                        REG.TransformationEstimationPointToPlane(),
                                        REG.ICPConvergenceCriteria(max_iteration=50))
            if fine.fitness < args.min_fitness:
                skipped += 1
                continue
            info = REG.get_information_matrix_from_point_clouds(clouds[j], clouds[i], 0.01, fine.transformation)
            graph.edges.append(REG.PoseGraphEdge(j, i, fine.transformation, info, uncertain=False))
            if g >= 5:
                rot_icp.append(rotation_vector(fine.transformation[:3, :3]))
                rot_gt.append(rotation_vector(i_from_j_gt[:3, :3]))
    if not graph.edges:
        sys.exit(f"{args.dataset}: no frame pair registered with fitness >= {args.min_fitness}")
    print(f"pose graph: {len(frames)} nodes, {len(graph.edges)} edges ({time.perf_counter() - start:.0f} s)",
          file=sys.stderr, flush=True)
    REG.global_optimization(
        graph, REG.GlobalOptimizationLevenbergMarquardt(), REG.GlobalOptimizationConvergenceCriteria(),
        REG.GlobalOptimizationOption(max_correspondence_distance=0.01, edge_prune_threshold=0.25,
                                     reference_node=0))
    consistent = np.array([node.pose[:3, 3] for node in graph.nodes])
    gt_pos = np.array([pose[:3, 3] for pose in gt])
    ate_rigid, _ = position_ate(consistent, gt_pos)
    result = {
        "dataset": args.dataset, "layout": seq.layout, "frames": len(frames), "gaps": gaps,
        "pairs": len(graph.edges), "pairs_skipped": skipped,
        "consistent_vs_gt_ate_rmse_m": ate_rigid,
        "open3d_version": o3d.__version__,
    }
    if args.sim3:
        result["consistent_vs_gt_sim3_ate_rmse_m"], result["consistent_vs_gt_sim3_scale"] = position_ate(
            consistent, gt_pos, with_scale=True)
    if rot_icp:
        a, b = np.array(rot_icp), np.array(rot_gt)
        result["icp_on_gt_rotation_slope_xyz"] = [
            float((a[:, k] * b[:, k]).sum() / max((b[:, k] ** 2).sum(), 1e-30)) for k in range(3)]
    # Replica and 7-Scenes frames have no timestamps of their own: their poses pair by line number.
    stamps = np.array([f.timestamp for f in frames]) if seq.layout == "tum" else None
    result["compare"] = []
    for path in args.compare:
        matched = [(k, p) for k, p in match_positions(read_tum_poses(path), stamps) if k < len(frames)]
        if len(matched) < 3:
            sys.exit(f"{path}: fewer than three poses match the sequence's timestamps within {MAX_MATCH_DT} s")
        idx = [k for k, _ in matched]
        est = np.array([p for _, p in matched])
        result["compare"].append({
            "trajectory": path, "matched": len(idx),
            "vs_gt_ate_rmse_m": position_ate(est, gt_pos[idx])[0],
            "vs_consistent_ate_rmse_m": position_ate(est, consistent[idx])[0],
        })
    result["wall_s"] = round(time.perf_counter() - start, 1)
    if args.out_traj:
        write_tum_trajectory(args.out_traj, [node.pose for node in graph.nodes], frames,
                             note="depth-consistent, nearest the ground truth")
    if args.json:
        print(json.dumps(result))
        return
    print(f"{args.dataset}: {len(frames)} frames, {len(graph.edges)} ICP pairs (gaps {gaps}, {skipped} skipped), "
          f"{result['wall_s']} s, open3d {o3d.__version__}")
    print(f"depth-consistent trajectory vs ground truth: ATE RMSE {100 * ate_rigid:.2f} cm")
    if args.sim3:
        print(f"  with scale: {100 * result['consistent_vs_gt_sim3_ate_rmse_m']:.2f} cm, "
              f"scale {result['consistent_vs_gt_sim3_scale']:.4f}")
    if rot_icp:
        slopes = result["icp_on_gt_rotation_slope_xyz"]
        print("ICP rotation on the ground truth's, per camera axis x / y / z (gaps >= 5): "
              + " / ".join(f"{s:.3f}" for s in slopes))
    for c in result["compare"]:
        print(f"{c['trajectory']}: {c['matched']} poses, ATE {100 * c['vs_gt_ate_rmse_m']:.2f} cm against the "
              f"ground truth, {100 * c['vs_consistent_ate_rmse_m']:.2f} cm against the depth-consistent trajectory")


if __name__ == "__main__":
    main()

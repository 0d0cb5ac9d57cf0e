#!/usr/bin/env python3
"""Open3D TSDF fusion of a sequence's depth at given poses: a classical mesh to score beside s3slam's.

Integrates every ``--every``-th frame of one RGB-D sequence into Open3D's
``ScalableTSDFVolume`` (legacy API, RGB8 colour) at its ground-truth poses
(``--poses gt``, the default) or at the poses of a trajectory file (a run's
``trajectory.txt``, TUM format), and writes the marching-cubes mesh as PLY.
Score it with the same command as s3slam's mesh, e.g. on the floor scene::

    s3slam eval mesh --gt DATA/gt_mesh.ply --rec tsdf.ply --cull-traj CULL --culling occlusion \\
        --intrinsics 320,240,262.5,262.5,159.5,119.5 --depth-views 0 --samples 2000000

At ground-truth poses the mesh holds only what the depth measured, fused
without drift: what a method that reconstructs measured surfaces, and adds
none, can reach from this depth. Surfaces no frame measured (depth dropouts,
beyond the sensor's range) are holes in it, so its Completion against a
ground truth culled by what the cameras *see* (Co-SLAM's rule) bounds that of
any method that does not hallucinate. At a run's poses it separates the field's
surface error from the trajectory's.

Usage::

    OMP_NUM_THREADS=2 python scripts/open3d_tsdf.py DATASET --out tsdf.ply \\
        [--poses gt|TRAJECTORY] [--voxel 0.02] [--trunc 0.08] [--depth-trunc 10] [--every 1] [--max-frames N]

DATASET is any layout ``open3d_odometry.py`` reads (TUM, Replica / s3slam
synth, 7-Scenes / 3DMatch). Poses from a file are matched to frames by
timestamp (within 0.02 s) on TUM, by line number on the other layouts (a run's
``trajectory.txt`` has one line per processed frame); frames without a pose are
skipped. Progress goes to stderr, one summary line to stdout (``--json``: one
JSON object). Needs ``open3d==0.19.0`` (0.20.0's ``ScalableTSDFVolume`` integrated
nothing on this project's machine) and ``numpy``.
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
from open3d_odometry import ImageLoader, legacy_rgbd, open_sequence  # noqa: E402  (the layout reader)
from gt_depth_consistency import match_poses, read_tum_poses  # noqa: E402


def frame_poses(seq, poses_arg: str) -> list[np.ndarray | None]:
    """world_from_cam (4x4) for each frame of seq, or None where there is none."""
    if poses_arg == "gt":
        return [f.world_from_cam_gt for f in seq.frames]
    if not os.path.isfile(poses_arg):
        sys.exit(f"{poses_arg}: no such trajectory file (or pass --poses gt)")
    traj = read_tum_poses(poses_arg)
    if not traj:
        sys.exit(f"{poses_arg}: no poses in it")
    stamps = np.array([f.timestamp for f in seq.frames]) if seq.layout == "tum" else None
    out: list[np.ndarray | None] = [None] * len(seq.frames)
    for k, T in match_poses(traj, stamps):
        if k < len(out):
            out[k] = T
    for k, T in enumerate(out):
        if T is not None and not np.all(np.isfinite(T)):
            sys.exit(f"{poses_arg}: the pose of frame {k} is not finite")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", help="TUM RGB-D, Replica (s3slam synth) or 7-Scenes / 3DMatch folder")
    ap.add_argument("--out", required=True, help="mesh to write (PLY)")
    ap.add_argument("--poses", default="gt", help="'gt' (the dataset's ground truth) or a TUM trajectory file")
    ap.add_argument("--camera", default=None, help="TUM camera fr1|fr2|fr3 (as open3d_odometry.py)")
    ap.add_argument("--voxel", type=float, default=0.02, help="TSDF voxel (m; s3slam meshes at 2 cm)")
    ap.add_argument("--trunc", type=float, default=0.08, help="TSDF truncation (m)")
    ap.add_argument("--depth-trunc", type=float, default=10.0, help="ignore depth beyond this (m)")
    ap.add_argument("--every", type=int, default=1, help="integrate every K-th frame")
    ap.add_argument("--max-frames", type=int, default=None, help="use only the first N frames")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    if not (args.voxel > 0 and args.trunc > args.voxel and args.depth_trunc > 0 and args.every >= 1):
        sys.exit("need --voxel > 0, --trunc > --voxel, --depth-trunc > 0 and --every >= 1")

    t0 = time.time()
    seq = open_sequence(args.dataset, args.camera)
    if args.max_frames is not None:
        seq.frames = seq.frames[: args.max_frames]
    if not seq.frames:
        sys.exit(f"{args.dataset}: no frames")
    poses = frame_poses(seq, args.poses)
    loader = ImageLoader(seq.camera, seq.invalid_raw_depth)
    intrinsic = seq.camera.o3d_intrinsic()
    volume = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=args.voxel, sdf_trunc=args.trunc,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    used = skipped = 0
    for k in range(0, len(seq.frames), args.every):
        if poses[k] is None:
            skipped += 1
            continue
        colour, depth = loader.load(seq.frames[k])
        rgbd = legacy_rgbd(colour, depth, seq, args.depth_trunc, intensity=False)
        volume.integrate(rgbd, intrinsic, np.linalg.inv(poses[k]))
        used += 1
        if used % 100 == 0:
            print(f"integrated {used} frames ({time.time() - t0:.0f} s)", file=sys.stderr)
    if used == 0:
        sys.exit(f"{args.dataset}: no frame has a pose from {args.poses}")
    mesh = volume.extract_triangle_mesh()
    if not o3d.io.write_triangle_mesh(args.out, mesh, write_ascii=False):
        sys.exit(f"{args.out}: cannot be written")
    summary = {
        "frames_integrated": used, "frames_without_pose": skipped, "vertices": len(mesh.vertices),
        "faces": len(mesh.triangles), "voxel_m": args.voxel, "trunc_m": args.trunc,
        "depth_trunc_m": args.depth_trunc, "poses": args.poses, "out": args.out,
        "wall_s": round(time.time() - t0, 1),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{args.out}: {summary['faces']} faces from {used} frames at {args.poses} poses "
              f"({skipped} without a pose), voxel {args.voxel} m, truncation {args.trunc} m, "
              f"{summary['wall_s']} s")


if __name__ == "__main__":
    main()

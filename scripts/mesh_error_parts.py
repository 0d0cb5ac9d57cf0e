#!/usr/bin/env python3
"""Splits a mesh's Completion and Accuracy by height band and by whether the depth measured the place.

For each reconstruction, and for the ground truth (``DATASET/gt_mesh.ply``):

* area-uniform samples of each mesh, kept where some culling camera sees them:
  in its frustum and no deeper than the depth it renders of the same mesh plus 3 cm
  (Co-SLAM's rule, as ``s3slam eval mesh --culling occlusion``, applied per sample
  instead of per vertex);
* Completion: each kept ground-truth sample's distance to the reconstruction;
  Accuracy: each kept reconstruction sample's distance to the ground truth. Both are
  exact point-to-mesh distances, so the means come out below ``s3slam eval mesh``'s
  sample-to-sample ones (whose floor is about 1 cm);
* each sample is "measured" when a depth point of some frame, back-projected at its
  ground-truth pose (every second pixel), lies in the sample's voxel (``--voxel``, 5 cm)
  or one of the 26 around it.

It prints, per part (height band × measured or not): the share of samples, their mean
distance, and what they contribute to the overall mean. The default bands fit the
floor scene of ``s3slam synth --scene floor`` (z up, floor at 0, ceiling at 3 m).

Usage::

    OMP_NUM_THREADS=1 python scripts/mesh_error_parts.py DATASET CULL_TRAJ MESH [MESH ...] \\
        [--intrinsics w,h,fx,fy,cx,cy] [--samples 400000] [--voxel 0.05] [--bands ...] [--json]

CULL_TRAJ holds world_from_cam poses, TUM lines or 16-float row-major matrices, such as
every 5th line of a Replica layout's ``traj.txt``. DATASET is any layout
``open3d_odometry.py`` reads that has ground-truth poses and a ``gt_mesh.ply``.
Needs ``open3d==0.19.0`` and ``numpy``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import open3d as o3d

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from open3d_odometry import ImageLoader, open_sequence, pose_from_tum_fields, read_stamped_list  # noqa: E402

OCCLUSION_EPS_M = 0.03
NEAR_M, FAR_M = 0.01, 10.0
DEFAULT_BANDS = "below floor:-0.05,floor:0.05,walls and furniture:2.9,ceiling:3.1,above ceiling"


def read_poses(path: str) -> list[np.ndarray]:
    """world_from_cam of each line: TUM (timestamp and 7 fields) or a 16-float row-major matrix."""
    if not os.path.isfile(path):
        sys.exit(f"{path}: no such trajectory file")
    poses = []
    for first, rest in read_stamped_list(path):
        if len(rest) == 15:
            T = np.array([first] + [float(x) for x in rest]).reshape(4, 4)
        elif len(rest) == 7:
            T = pose_from_tum_fields(rest)
        else:
            sys.exit(f"{path}: a line has {len(rest) + 1} fields, expected 8 (TUM) or 16 (a 4x4 matrix)")
        if np.all(np.isfinite(T)):
            poses.append(T)
    if not poses:
        sys.exit(f"{path}: no finite pose")
    return poses


def parse_bands(text: str) -> tuple[list[str], list[float]]:
    """'name:upper,...,name' -> names and the upper z bounds between them (one fewer)."""
    names, uppers = [], []
    parts = text.split(",")
    for k, part in enumerate(parts):
        if k < len(parts) - 1:
            name, sep, upper = part.rpartition(":")
            if not sep:
                sys.exit(f"--bands: '{part}' needs NAME:UPPER_Z (only the last band has no bound)")
            names.append(name)
            uppers.append(float(upper))
        else:
            names.append(part)
    if any(b <= a for a, b in zip(uppers, uppers[1:])):
        sys.exit("--bands: the upper bounds must increase")
    return names, uppers


class Culler:
    """Co-SLAM's frustum + occlusion test per point, against the mesh's own renders."""

    def __init__(self, poses: list[np.ndarray], intr: tuple[int, int, float, float, float, float]):
        self.poses, (self.w, self.h, self.fx, self.fy, self.cx, self.cy) = poses, intr
        u, v = np.meshgrid(np.arange(self.w, dtype=np.float64), np.arange(self.h, dtype=np.float64))
        self.rays_cam = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], -1).reshape(-1, 3)

    def render(self, scene: o3d.t.geometry.RaycastingScene, world_from_cam: np.ndarray) -> np.ndarray:
        dirs = self.rays_cam @ world_from_cam[:3, :3].T
        origins = np.broadcast_to(world_from_cam[:3, 3], dirs.shape)
        rays = np.concatenate([origins, dirs], 1).astype(np.float32)
        # Directions have z = 1 in the camera, so the hit distance along them is the z-depth.
        depth = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        depth[~np.isfinite(depth) | (depth < NEAR_M) | (depth > FAR_M)] = 0.0
        return depth.reshape(self.h, self.w)

    def seen(self, points: np.ndarray, scene: o3d.t.geometry.RaycastingScene) -> np.ndarray:
        seen = np.zeros(len(points), bool)
        for T in self.poses:
            depth = self.render(scene, T)
            p = (points - T[:3, 3]) @ T[:3, :3]
            z = p[:, 2]
            front = z > 1e-9
            zs = np.where(front, z, 1.0)
            u, v = p[:, 0] / zs * self.fx + self.cx, p[:, 1] / zs * self.fy + self.cy
            inside = front & (u >= 0) & (u <= self.w - 1) & (v >= 0) & (v <= self.h - 1)
            ui, vi = np.clip(u, 0, self.w - 1).astype(int), np.clip(v, 0, self.h - 1).astype(int)
            seen |= inside & (z < depth[vi, ui] + OCCLUSION_EPS_M)
        return seen


def voxel_keys(points: np.ndarray, voxel: float, offset=(0, 0, 0)) -> np.ndarray:
    k = np.floor(points / voxel).astype(np.int64) + np.asarray(offset, dtype=np.int64) + (1 << 20)
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]


def measured_voxels(seq, voxel: float) -> np.ndarray:
    """Sorted keys of the voxels holding a depth point of some frame, at ground-truth poses."""
    loader = ImageLoader(seq.camera, seq.invalid_raw_depth)
    c = seq.camera
    u, v = np.meshgrid(np.arange(0, c.width, 2), np.arange(0, c.height, 2))
    keys = []
    for n, frame in enumerate(seq.frames):
        T = frame.world_from_cam_gt
        if T is None:
            continue
        depth = loader.load_depth(frame)[::2, ::2].astype(np.float64) / seq.depth_scale
        ok = depth > 0
        z = depth[ok]
        p = np.stack([(u[ok] - c.cx) / c.fx * z, (v[ok] - c.cy) / c.fy * z, z], 1) @ T[:3, :3].T + T[:3, 3]
        keys.append(np.unique(voxel_keys(p, voxel)))
        if len(keys) >= 64:
            keys = [np.unique(np.concatenate(keys))]
        if (n + 1) % 500 == 0:
            print(f"measured voxels: {n + 1} frames", file=sys.stderr)
    if not keys:
        sys.exit("no frame has a ground-truth pose: 'measured' cannot be told")
    return np.unique(np.concatenate(keys))


def is_measured(points: np.ndarray, measured: np.ndarray, voxel: float) -> np.ndarray:
    out = np.zeros(len(points), bool)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                k = voxel_keys(points, voxel, (dx, dy, dz))
                i = np.clip(np.searchsorted(measured, k), 0, len(measured) - 1)
                out |= measured[i] == k
    return out


def split(dist: np.ndarray, z: np.ndarray, measured: np.ndarray, names: list[str], uppers: list[float]) -> dict:
    n = len(dist)
    band = np.searchsorted(np.asarray(uppers), z, side="right")
    parts = []
    for b, name in enumerate(names):
        for label, mask in (("measured", measured), ("unmeasured", ~measured)):
            sel = (band == b) & mask
            if sel.any():
                parts.append({"band": name, "depth": label, "share_pct": 100 * sel.mean(),
                              "mean_cm": 100 * dist[sel].mean(), "contributes_cm": 100 * dist[sel].sum() / n,
                              "over_20cm_pct_of_all": 100 * (dist[sel] > 0.2).sum() / n})
    return {"mean_cm": 100 * dist.mean(), "median_cm": 100 * np.median(dist),
            "under_5cm_pct": 100 * (dist < 0.05).mean(), "samples": n, "parts": parts}


def print_split(title: str, s: dict) -> None:
    print(f"  {title}: mean {s['mean_cm']:.2f} cm, median {s['median_cm']:.2f} cm, "
          f"< 5 cm {s['under_5cm_pct']:.1f} % ({s['samples']} samples)")
    for p in s["parts"]:
        print(f"    {p['band']:<22} {p['depth']:<10} share {p['share_pct']:5.1f} %  mean {p['mean_cm']:6.2f} cm  "
              f"contributes {p['contributes_cm']:5.2f} cm  over 20 cm {p['over_20cm_pct_of_all']:4.1f} % of all")


def load_mesh(path: str) -> tuple[o3d.geometry.TriangleMesh, o3d.t.geometry.RaycastingScene]:
    if not os.path.isfile(path):
        sys.exit(f"{path}: no such mesh")
    mesh = o3d.io.read_triangle_mesh(path)
    if len(mesh.triangles) == 0:
        sys.exit(f"{path}: no faces (not a triangle mesh PLY?)")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return mesh, scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", help="dataset folder with ground-truth poses and gt_mesh.ply")
    ap.add_argument("cull_traj", help="culling cameras (TUM or 16-float lines)")
    ap.add_argument("meshes", nargs="+", help="reconstructions (PLY)")
    ap.add_argument("--intrinsics", default=None, help="culling camera w,h,fx,fy,cx,cy (default: the dataset's)")
    ap.add_argument("--samples", type=int, default=400000, help="samples per mesh before culling")
    ap.add_argument("--voxel", type=float, default=0.05, help="voxel of the 'measured' test (m)")
    ap.add_argument("--bands", default=DEFAULT_BANDS, help="height bands, 'name:upper_z,...,name'")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    if args.samples < 1000 or args.voxel <= 0:
        sys.exit("need --samples >= 1000 and --voxel > 0")
    names, uppers = parse_bands(args.bands)
    seq = open_sequence(args.dataset, None)
    c = seq.camera
    if args.intrinsics:
        try:
            w, h, fx, fy, cx, cy = (float(x) for x in args.intrinsics.split(","))
        except ValueError:
            sys.exit(f"--intrinsics '{args.intrinsics}': expected w,h,fx,fy,cx,cy")
        intr = (int(w), int(h), fx, fy, cx, cy)
    else:
        intr = (c.width, c.height, c.fx, c.fy, c.cx, c.cy)
    culler = Culler(read_poses(args.cull_traj), intr)
    o3d.utility.random.seed(0)
    measured = measured_voxels(seq, args.voxel)
    gt_mesh, gt_scene = load_mesh(os.path.join(args.dataset, "gt_mesh.ply"))
    gt_pts = np.asarray(gt_mesh.sample_points_uniformly(args.samples).points)
    gt_pts = gt_pts[culler.seen(gt_pts, gt_scene)]
    gt_measured = is_measured(gt_pts, measured, args.voxel)
    out = {"gt_samples_seen": len(gt_pts), "gt_measured_pct": 100 * gt_measured.mean(), "meshes": {}}
    for path in args.meshes:
        print(f"{path} ...", file=sys.stderr)
        mesh, scene = load_mesh(path)
        comp = scene.compute_distance(o3d.core.Tensor(gt_pts.astype(np.float32))).numpy()
        rec_pts = np.asarray(mesh.sample_points_uniformly(args.samples).points)
        rec_pts = rec_pts[culler.seen(rec_pts, scene)]
        acc = gt_scene.compute_distance(o3d.core.Tensor(rec_pts.astype(np.float32))).numpy()
        out["meshes"][path] = {
            "completion": split(comp, gt_pts[:, 2], gt_measured, names, uppers),
            "accuracy": split(acc, rec_pts[:, 2], is_measured(rec_pts, measured, args.voxel), names, uppers),
        }
    if args.json:
        print(json.dumps(out))
        return
    print(f"ground truth seen: {out['gt_samples_seen']} samples, {out['gt_measured_pct']:.1f} % measured")
    for path, m in out["meshes"].items():
        print(f"{path}:")
        print_split("Completion (ground truth -> mesh)", m["completion"])
        print_split("Accuracy (mesh -> ground truth)", m["accuracy"])


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Frame-to-frame depth consistency of a TUM RGB-D sequence against its ground truth.

For each pair of consecutive frames, point-to-plane ICP (Gauss-Newton, Huber weights at 1.345 x the
MAD scale, a 5 cm pairing gate) registers frame i+1's depth onto frame i's, started *at* the
ground-truth relative pose. If depth and ground truth agreed, ICP would stay there; how far it walks
away says how much the depth alone disagrees with the ground truth, independently of s3slam's map.
The last table repeats the comparison with the ground truth shifted in time by an offset, to see
whether a clock offset between the mocap and the camera explains the disagreement.

Depth is read at the colour image's nearest depth timestamp and back-projected through the
published fr1 pinhole (no undistortion: the driver registered depth to the raw colour grid).

    python3 scripts/tum_depth_icp.py ../shared/data/rgbd_dataset_freiburg1_rpy_head [FRAMES]

Needs numpy, scipy and pillow.
"""
import sys

import numpy as np
from PIL import Image
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation, Slerp

FX, FY, CX, CY = 517.3, 516.5, 318.6, 255.3  # TUM fr1, published
DEPTH_SCALE = 5000.0


def read_list(path):
    return [line.split() for line in open(path) if line.strip() and not line.startswith("#")]


def main():
    root = sys.argv[1].rstrip("/") + "/"
    rgb = read_list(root + "rgb.txt")
    dep = read_list(root + "depth.txt")
    frames = min(int(sys.argv[2]) if len(sys.argv) > 2 else len(rgb), len(rgb))
    depth_t = np.array([float(t) for t, _ in dep])
    gt = np.array([[float(x) for x in row] for row in read_list(root + "groundtruth.txt")])
    slerp = Slerp(gt[:, 0], Rotation.from_quat(gt[:, 4:8]))

    def world_from_cam(t):
        pose = np.eye(4)
        pose[:3, :3] = slerp([t]).as_matrix()[0]
        pose[:3, 3] = [np.interp(t, gt[:, 0], gt[:, 1 + k]) for k in range(3)]
        return pose

    def cloud(i):
        t = float(rgb[i][0])
        z = np.asarray(Image.open(root + dep[np.argmin(abs(depth_t - t))][1]), dtype=np.float64) / DEPTH_SCALE
        v, u = np.mgrid[0:z.shape[0], 0:z.shape[1]]
        p = np.stack([(u - CX) / FX * z, (v - CY) / FY * z, z], -1)
        dx, dy = np.zeros_like(p), np.zeros_like(p)
        dx[:, 1:-1] = p[:, 2:] - p[:, :-2]
        dy[1:-1] = p[2:] - p[:-2]
        n = np.cross(dx, dy)
        norm = np.linalg.norm(n, axis=-1, keepdims=True)
        n = n / np.maximum(norm, 1e-12)
        ok = (z > 0.3) & (z < 4.0) & (norm[..., 0] > 0)
        ok &= (np.abs(np.roll(z, 1, 1) - z) < 0.05) & (np.abs(np.roll(z, 1, 0) - z) < 0.05)
        ok[:, [0, -1]] = False
        ok[[0, -1]] = False
        return p[ok], n[ok], t

    def icp(src, tgt, tgt_n, pose, iters=40, gate=0.05):
        tree = cKDTree(tgt)
        for _ in range(iters):
            ps = src @ pose[:3, :3].T + pose[:3, 3]
            d, idx = tree.query(ps, distance_upper_bound=gate)
            ok = np.isfinite(d)
            p, q, n = ps[ok], tgt[idx[ok]], tgt_n[idx[ok]]
            r = np.sum((p - q) * n, 1)
            s = 1.4826 * np.median(abs(r)) + 1e-6
            w = np.minimum(1.0, 1.345 * s / np.maximum(abs(r), 1e-12))
            jac = np.hstack([np.cross(p, n), n])
            x = -np.linalg.solve((jac * w[:, None]).T @ jac, (jac * w[:, None]).T @ r)
            step = np.eye(4)
            step[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
            step[:3, 3] = x[3:]
            pose = step @ pose
            if np.linalg.norm(x) < 1e-7:
                break
        return pose

    def error(a, b):
        e = np.linalg.inv(a) @ b
        return 1000 * np.linalg.norm(e[:3, 3]), np.degrees(Rotation.from_matrix(e[:3, :3]).magnitude())

    offsets_s = np.arange(-40, 41, 10) / 1000.0
    zero = int(np.argmin(abs(offsets_s)))
    clouds = {}
    per_offset = []
    print("pair   gt step (mm, deg)   ICP from gt, off by (mm, deg)")
    for i in range(frames - 1):
        for k in (i, i + 1):
            clouds.setdefault(k, cloud(k))
        (p0, n0, t0), (p1, _, t1) = clouds.pop(i), clouds[i + 1]
        rel = np.linalg.inv(world_from_cam(t0)) @ world_from_cam(t1)
        icp_rel = icp(p1, p0, n0, rel)
        errs = [error(np.linalg.inv(world_from_cam(t0 + o)) @ world_from_cam(t1 + o), icp_rel) for o in offsets_s]
        step_mm, step_deg = error(np.eye(4), rel)
        off_mm, off_deg = errs[zero]
        print(f"{i:3d}-{i + 1:<3d} {step_mm:6.1f} {step_deg:5.2f}        {off_mm:6.1f} {off_deg:5.2f}", flush=True)
        per_offset.append(errs)
    per_offset = np.array(per_offset)
    at_zero = per_offset[:, zero, 0]
    print(f"median ICP offset from gt: {np.median(at_zero):.1f} mm, mean {at_zero.mean():.1f} mm")
    print("gt time offset (ms)  mean translation / rotation disagreement (mm, deg)")
    for k, o in enumerate(offsets_s):
        print(f"{1000 * o:6.0f}  {per_offset[:, k, 0].mean():7.2f}  {per_offset[:, k, 1].mean():6.3f}")


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Open3D classical RGB-D odometry baselines for cross-checking the s3slam tracker.

Runs Open3D's off-the-shelf tracking on one RGB-D sequence and prints the
absolute trajectory error (ATE RMSE) of each method against ground truth:

* ``f2f``  frame-to-frame: ``o3d.pipelines.odometry.compute_rgbd_odometry``
  between consecutive frames (hybrid photometric + geometric Jacobian,
  identity initialisation, default ``OdometryOption``), chained. A pair that
  fails keeps the previous relative motion (constant velocity).
  ``--f2f-term color`` switches to the photometric-only Jacobian.
* ``f2m``  frame-to-model with the legacy API: a ``ScalableTSDFVolume``
  (1 cm voxels, 4 cm truncation, RGB8) integrates every tracked frame; each
  new frame's point cloud (voxel-downsampled) is registered to the model's
  extracted point cloud (with the TSDF normals) by point-to-plane ICP,
  initialised from the previous pose with constant velocity. The model cloud
  is re-extracted after every integration. The legacy API has no raycast,
  so this is model-*cloud* tracking, not rendered-view tracking.
* ``f2m-raycast``  frame-to-model with the tensor API
  (``o3d.t.pipelines.slam.Model``): the model is raycast at the previous pose
  and the frame is tracked against that rendered view
  (``track_frame_to_model``), as in Open3D's ``dense_slam.py`` example. Runs on
  CPU in 0.19.

ATE follows the TUM benchmark's ``evaluate_ate.py``: the estimated camera
positions are rigidly aligned (rotation + translation, no scale; Horn/Umeyama
closed form) to the ground-truth positions by least squares, and the RMSE of
the remaining position differences over all frames with ground truth is
reported.

Three sequence layouts are read in place:

* TUM RGB-D (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``, ``rgb/``,
  ``depth/``): colour and depth are associated like the TUM ``associate.py``
  (candidate pairs closer than 0.02 s, taken greedily by increasing time
  difference, each timestamp used once); each frame takes the ground-truth
  pose nearest its colour timestamp within 0.02 s. Depth is raw / 5000 m.
  The camera is ``--camera fr1|fr2|fr3`` (published intrinsics and
  distortion), else a ``cam_params.json`` in the folder (pinhole, no
  distortion), else guessed from a ``freiburgN`` in the folder name. With
  OpenCV installed, colour (bilinear) and depth (nearest neighbour) are
  undistorted to the same pinhole intrinsics; without it nothing is
  undistorted and the output says so.
* Replica / NICE-SLAM as written by ``s3slam synth`` (detected by
  ``traj.txt``): ``results/frameNNNNNN.jpg``, ``results/depthNNNNNN.png``
  (raw / 6553.5 m unless ``cam_params.json`` says otherwise), ``traj.txt``
  with one row-major 4x4 world_from_cam per line, ``cam_params.json`` in the
  folder or its parent (else the Replica camera 1200x680, f=600,
  c=(599.5, 339.5)). Timestamps are frame indices.
* 7-Scenes / 3DMatch (detected by ``frame-000000.depth.png``):
  ``frame-NNNNNN.color.jpg`` (or ``.png``), ``.depth.png`` (mm; 0 and 65535
  mean no depth), ``.pose.txt`` (4x4 world_from_cam), ``camera-intrinsics.txt``
  in the folder or its parent. The one K serves colour and depth; 7-Scenes
  colour is not registered to its depth, so the photometric terms see a
  shifted image there.

Usage::

    OMP_NUM_THREADS=1 python scripts/open3d_odometry.py DATASET \
        [--method f2f|f2m|f2m-raycast|both|all] [--camera fr1|fr2|fr3] \
        [--max-frames N] [--depth-trunc 4.0] [--json] [--out-traj FILE]

Needs ``open3d==0.19.0`` and ``numpy`` (``opencv-python-headless`` for
undistortion). Open3D 0.20's legacy TSDF integrates nothing; use 0.19.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

try:  # OpenCV is optional: it decodes images and undistorts them.
    import cv2
except ImportError:  # pragma: no cover - depends on the environment
    cv2 = None

# ---------------------------------------------------------------------------
# Cameras and sequences
# ---------------------------------------------------------------------------

# Published TUM RGB-D colour intrinsics (fx, fy, cx, cy) and distortion
# (k1, k2, p1, p2, k3), 640x480.
TUM_CAMERAS = {
    "fr1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
}
TUM_DEPTH_SCALE = 5000.0
# Replica camera as used by NICE-SLAM (and `s3slam synth` by default).
REPLICA_CAMERA = dict(w=1200, h=680, fx=600.0, fy=600.0, cx=599.5, cy=339.5, scale=6553.5)
# TUM tools' association tolerances, in seconds.
MAX_DEPTH_DT = 0.02
MAX_GT_DT = 0.02


@dataclass
class Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)
    label: str = ""

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def o3d_intrinsic(self) -> o3d.camera.PinholeCameraIntrinsic:
        return o3d.camera.PinholeCameraIntrinsic(self.width, self.height, self.fx, self.fy, self.cx, self.cy)


@dataclass
class Frame:
    timestamp: float
    colour_path: str
    depth_path: str
    world_from_cam_gt: np.ndarray | None  # 4x4, or None when no pose is close enough


@dataclass
class Sequence:
    layout: str
    camera: Camera
    depth_scale: float
    frames: list = field(default_factory=list)
    # A raw depth value that means "no measurement" besides 0 (7-Scenes writes 65535).
    invalid_raw_depth: int | None = None


def read_cam_params(path: str) -> tuple[Camera, float]:
    """A NICE-SLAM ``cam_params.json``: {"camera": {w, h, fx, fy, cx, cy, scale}}."""
    with open(path) as f:
        c = json.load(f)["camera"]
    cam = Camera(int(c["w"]), int(c["h"]), float(c["fx"]), float(c["fy"]), float(c["cx"]), float(c["cy"]),
                 label="cam_params.json")
    return cam, float(c.get("scale", TUM_DEPTH_SCALE))


def read_stamped_list(path: str) -> list[tuple[float, list[str]]]:
    """Lines ``timestamp field...``; '#' comments and blank lines skipped."""
    rows = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.replace(",", " ").split()
            rows.append((float(parts[0]), parts[1:]))
    return rows


def associate(a: list[float], b: list[float], max_dt: float) -> list[tuple[int, int]]:
    """TUM ``associate.py`` rule: all pairs with |ta - tb| < max_dt, taken greedily
    by increasing difference, each index used at most once; sorted by ``a``."""
    b_arr = np.asarray(b)
    candidates = []
    for i, ta in enumerate(a):
        # Only the few b within the window are candidates.
        lo, hi = np.searchsorted(b_arr, [ta - max_dt, ta + max_dt])
        for j in range(lo, hi):
            dt = abs(ta - b_arr[j])
            if dt < max_dt:
                candidates.append((dt, i, j))
    candidates.sort()
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in candidates:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def quat_to_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """Unit quaternion (Hamilton, x y z w) to a 3x3 rotation matrix."""
    q = np.array([qw, qx, qy, qz], dtype=float)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(R: np.ndarray) -> tuple[float, float, float, float]:
    """3x3 rotation matrix to a unit quaternion (x, y, z, w), w >= 0."""
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return tuple(float(v) for v in q)


def pose_from_tum_fields(fields: list[str]) -> np.ndarray:
    """world_from_cam from a TUM line's ``tx ty tz qx qy qz qw``."""
    tx, ty, tz, qx, qy, qz, qw = (float(v) for v in fields[:7])
    pose = np.eye(4)
    pose[:3, :3] = quat_to_matrix(qx, qy, qz, qw)
    pose[:3, 3] = (tx, ty, tz)
    return pose


def tum_camera_from_name(path: str) -> str | None:
    """'fr1' etc. from a path component containing freiburgN or equal to frN."""
    for part in reversed(os.path.abspath(path).split(os.sep)):
        m = re.search(r"freiburg([123])", part.lower())
        if m:
            return "fr" + m.group(1)
        if part.lower() in TUM_CAMERAS:
            return part.lower()
    return None


def open_tum(root: str, camera_name: str | None) -> Sequence:
    """A TUM RGB-D folder, associated as described in the module docstring."""
    params = os.path.join(root, "cam_params.json")
    if camera_name is None and os.path.isfile(params):
        camera, depth_scale = read_cam_params(params)
    else:
        name = camera_name or tum_camera_from_name(root)
        if name is None:
            sys.exit(f"{root}: cannot tell the TUM camera; pass --camera fr1|fr2|fr3")
        (fx, fy, cx, cy), dist = TUM_CAMERAS[name]
        camera = Camera(640, 480, fx, fy, cx, cy, dist, label=name)
        depth_scale = TUM_DEPTH_SCALE

    rgb = read_stamped_list(os.path.join(root, "rgb.txt"))
    depth = read_stamped_list(os.path.join(root, "depth.txt"))
    depth.sort(key=lambda r: r[0])
    pairs = associate([r[0] for r in rgb], [d[0] for d in depth], MAX_DEPTH_DT)

    gt_path = os.path.join(root, "groundtruth.txt")
    gt = sorted(read_stamped_list(gt_path), key=lambda r: r[0]) if os.path.isfile(gt_path) else []
    gt_t = np.array([g[0] for g in gt])

    frames = []
    for i, j in pairs:
        t = rgb[i][0]
        pose = None
        if len(gt_t):
            k = int(np.searchsorted(gt_t, t))
            near = min((c for c in (k - 1, k) if 0 <= c < len(gt_t)), key=lambda c: abs(gt_t[c] - t))
            if abs(gt_t[near] - t) < MAX_GT_DT:
                pose = pose_from_tum_fields(gt[near][1])
        frames.append(Frame(t, os.path.join(root, rgb[i][1][0]), os.path.join(root, depth[j][1][0]), pose))
    return Sequence("tum", camera, depth_scale, frames)


def open_replica(root: str) -> Sequence:
    """A NICE-SLAM Replica folder (results/, traj.txt, cam_params.json)."""
    for params in (os.path.join(root, "cam_params.json"), os.path.join(root, "..", "cam_params.json")):
        if os.path.isfile(params):
            camera, depth_scale = read_cam_params(params)
            break
    else:
        c = REPLICA_CAMERA
        camera = Camera(c["w"], c["h"], c["fx"], c["fy"], c["cx"], c["cy"], label="replica default")
        depth_scale = c["scale"]
    poses = np.loadtxt(os.path.join(root, "traj.txt"), ndmin=2).reshape(-1, 4, 4)
    results = os.path.join(root, "results")
    frames = []
    for k, pose in enumerate(poses):
        colour = os.path.join(results, f"frame{k:06d}.jpg")
        depth = os.path.join(results, f"depth{k:06d}.png")
        if not (os.path.isfile(colour) and os.path.isfile(depth)):
            break
        frames.append(Frame(float(k), colour, depth, pose if np.all(np.isfinite(pose)) else None))
    return Sequence("replica", camera, depth_scale, frames)


def read_seven_scenes_intrinsics(root: str, width: int, height: int) -> Camera:
    """``camera-intrinsics.txt`` (a 3x3 row-major K) in the folder or its parent."""
    for path in (os.path.join(root, "camera-intrinsics.txt"), os.path.join(root, "..", "camera-intrinsics.txt")):
        if os.path.isfile(path):
            K = np.loadtxt(path)
            if K.shape != (3, 3) or not np.all(np.isfinite(K)):
                sys.exit(f"{path}: expected a finite 3x3 matrix, got shape {K.shape}")
            return Camera(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2], label="camera-intrinsics.txt")
    sys.exit(f"{root}: no camera-intrinsics.txt in the folder or its parent")


def open_seven_scenes(root: str) -> Sequence:
    """A 7-Scenes / 3DMatch folder: frame-NNNNNN.{color.jpg|color.png,depth.png,pose.txt}, depth in mm
    (0 and 65535 mean no depth), poses world_from_cam. Frames pair by index; timestamps are indices / 30 Hz."""
    frames = []
    k = 0
    while True:
        stem = os.path.join(root, f"frame-{k:06d}")
        colour = next((stem + ext for ext in (".color.jpg", ".color.png") if os.path.isfile(stem + ext)), None)
        depth = stem + ".depth.png"
        if colour is None or not os.path.isfile(depth):
            break
        pose = None
        if os.path.isfile(stem + ".pose.txt"):
            pose = np.loadtxt(stem + ".pose.txt")
            if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
                pose = None
        frames.append(Frame(k / 30.0, colour, depth, pose))
        k += 1
    if not frames:
        sys.exit(f"{root}: no frame-000000.color.jpg/.png with its depth.png")
    first = o3d.io.read_image(frames[0].depth_path)
    height, width = np.asarray(first).shape[:2]
    return Sequence("7scenes", read_seven_scenes_intrinsics(root, width, height), 1000.0, frames,
                    invalid_raw_depth=65535)


def open_sequence(root: str, camera_name: str | None) -> Sequence:
    if os.path.isfile(os.path.join(root, "traj.txt")):
        return open_replica(root)
    if os.path.isfile(os.path.join(root, "rgb.txt")):
        return open_tum(root, camera_name)
    if os.path.isfile(os.path.join(root, "frame-000000.depth.png")):
        return open_seven_scenes(root)
    sys.exit(f"{root}: not a TUM folder (rgb.txt), a Replica folder (traj.txt) "
             "or a 7-Scenes folder (frame-000000.depth.png)")


class ImageLoader:
    """Decodes a frame's colour (RGB uint8) and depth (raw uint16), undistorting
    both to the camera's own pinhole intrinsics when it has distortion and
    OpenCV is available."""

    def __init__(self, camera: Camera, invalid_raw_depth: int | None = None):
        self.camera = camera
        self.invalid_raw_depth = invalid_raw_depth
        has_distortion = any(abs(d) > 0 for d in camera.distortion)
        self.maps = None
        if has_distortion and cv2 is not None:
            self.maps = cv2.initUndistortRectifyMap(
                camera.K, np.asarray(camera.distortion), None, camera.K,
                (camera.width, camera.height), cv2.CV_32FC1)
        # `applied` goes into the JSON; `note` is the human-readable form.
        self.applied = self.maps is not None
        if not has_distortion:
            self.note = "not needed (no distortion)"
        elif self.applied:
            self.note = "yes"
        else:
            self.note = "NO (OpenCV missing: distortion ignored)"

    def load(self, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        if cv2 is not None:
            colour = cv2.imread(frame.colour_path, cv2.IMREAD_COLOR)
            if colour is None:
                sys.exit(f"{frame.colour_path}: cannot be read as an image")
            colour = cv2.cvtColor(colour, cv2.COLOR_BGR2RGB)
        else:
            colour = np.asarray(o3d.io.read_image(frame.colour_path))
        if colour.ndim == 2:
            colour = np.repeat(colour[:, :, None], 3, axis=2)
        if self.maps is not None:
            mx, my = self.maps
            colour = cv2.remap(colour, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return np.ascontiguousarray(colour), self.load_depth(frame)

    def load_depth(self, frame: Frame) -> np.ndarray:
        """The frame's raw depth alone (no colour decoded), undistorted like ``load``'s."""
        if cv2 is not None:
            depth = cv2.imread(frame.depth_path, cv2.IMREAD_UNCHANGED)
            if depth is None:
                sys.exit(f"{frame.depth_path}: cannot be read as an image")
        else:
            depth = np.asarray(o3d.io.read_image(frame.depth_path))
        if depth.dtype != np.uint16:
            sys.exit(f"{frame.depth_path}: expected 16-bit depth, got {depth.dtype}")
        if self.invalid_raw_depth is not None:
            depth = np.where(depth == self.invalid_raw_depth, 0, depth).astype(np.uint16)
        if self.maps is not None:
            mx, my = self.maps
            # Nearest neighbour: never blend depths across edges; holes stay 0.
            depth = cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        return np.ascontiguousarray(depth)


def legacy_rgbd(colour: np.ndarray, depth: np.ndarray, seq: Sequence, depth_trunc: float,
                intensity: bool) -> o3d.geometry.RGBDImage:
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(colour), o3d.geometry.Image(depth), depth_scale=seq.depth_scale,
        depth_trunc=depth_trunc, convert_rgb_to_intensity=intensity)


# ---------------------------------------------------------------------------
# Trackers. Each returns (world_from_cam poses, one per frame; failure count).
# The first frame is the world origin; ATE alignment removes that choice.
# ---------------------------------------------------------------------------

def track_f2f(seq: Sequence, loader: ImageLoader, args) -> tuple[list[np.ndarray], int]:
    intrinsic = seq.camera.o3d_intrinsic()
    option = o3d.pipelines.odometry.OdometryOption()  # defaults, as the brief asks
    jacobian = (o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm() if args.f2f_term == "hybrid"
                else o3d.pipelines.odometry.RGBDOdometryJacobianFromColorTerm())
    poses, failures = [np.eye(4)], 0
    prev_from_cur = np.eye(4)  # last good relative motion, reused on failure
    previous = legacy_rgbd(*loader.load(seq.frames[0]), seq, args.depth_trunc, True)
    for frame in seq.frames[1:]:
        current = legacy_rgbd(*loader.load(frame), seq, args.depth_trunc, True)
        # The result maps source (current) camera coordinates into target (previous) ones.
        ok, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
            current, previous, intrinsic, np.eye(4), jacobian, option)
        if ok:
            prev_from_cur = T
        else:
            failures += 1
        poses.append(poses[-1] @ prev_from_cur)
        previous = current
    return poses, failures


def track_f2m(seq: Sequence, loader: ImageLoader, args) -> tuple[list[np.ndarray], int]:
    intrinsic = seq.camera.o3d_intrinsic()
    volume = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=args.voxel, sdf_trunc=args.sdf_trunc,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    # Coarse to fine: (correspondence distance in m, iterations).
    stages = [(4.0 * args.icp_voxel, 20), (2.0 * args.icp_voxel, 15), (1.0 * args.icp_voxel, 10)]
    poses, failures, model = [], 0, None
    for k, frame in enumerate(seq.frames):
        colour, depth = loader.load(frame)
        rgbd = legacy_rgbd(colour, depth, seq, args.depth_trunc, False)
        if k == 0:
            pose = np.eye(4)
        else:
            # Constant-velocity guess from the last two poses.
            guess = poses[-1] @ (np.linalg.inv(poses[-2]) @ poses[-1]) if k >= 2 else poses[-1]
            cloud = o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intrinsic)
            cloud = cloud.voxel_down_sample(args.icp_voxel)
            cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * args.icp_voxel, max_nn=30))
            pose, result = guess, None
            for dist, iters in stages:
                result = o3d.pipelines.registration.registration_icp(
                    cloud, model, dist, pose,
                    o3d.pipelines.registration.TransformationEstimationPointToPlane(),
                    o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iters))
                pose = result.transformation
            if result.fitness < args.min_fitness or not np.all(np.isfinite(pose)):
                failures += 1
                pose = guess
        poses.append(np.array(pose))
        volume.integrate(rgbd, intrinsic, np.linalg.inv(pose))  # extrinsic = cam_from_world
        if k + 1 < len(seq.frames) and (k % args.extract_every == 0 or model is None):
            model = volume.extract_point_cloud()
            if not model.has_normals():
                model.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * args.voxel, max_nn=30))
    return poses, failures


def track_f2m_raycast(seq: Sequence, loader: ImageLoader, args) -> tuple[list[np.ndarray], int]:
    core, slam = o3d.core, o3d.t.pipelines.slam
    device = core.Device("CPU:0")
    cam = seq.camera
    intrinsic = core.Tensor(cam.K, core.Dtype.Float64)
    trunc_mult = args.sdf_trunc / args.voxel
    pose = np.eye(4)
    model = slam.Model(args.voxel, 16, args.block_count, core.Tensor(pose), device)
    input_frame = slam.Frame(cam.height, cam.width, intrinsic, device)
    raycast_frame = slam.Frame(cam.height, cam.width, intrinsic, device)
    poses, failures = [], 0
    for k, frame in enumerate(seq.frames):
        colour, depth = loader.load(frame)
        input_frame.set_data_from_image("depth", o3d.t.geometry.Image(core.Tensor(depth)))
        input_frame.set_data_from_image("color", o3d.t.geometry.Image(core.Tensor(colour)))
        if k > 0:
            try:
                # Relative motion of the frame w.r.t. the view raycast at the previous pose.
                result = model.track_frame_to_model(input_frame, raycast_frame, seq.depth_scale,
                                                    args.depth_trunc, args.depth_diff)
                delta = result.transformation.cpu().numpy()
                if result.fitness < args.min_fitness or not np.all(np.isfinite(delta)):
                    raise RuntimeError(f"fitness {result.fitness:.3f}")
            except RuntimeError:
                failures += 1
                delta = np.linalg.inv(poses[-2]) @ poses[-1] if k >= 2 else np.eye(4)
            pose = pose @ delta
        poses.append(pose.copy())
        model.update_frame_pose(k, core.Tensor(pose))
        model.integrate(input_frame, seq.depth_scale, args.depth_trunc, trunc_mult)
        model.synthesize_model_frame(raycast_frame, seq.depth_scale, 0.1, args.depth_trunc, trunc_mult, False)
    return poses, failures


TRACKERS = {"f2f": track_f2f, "f2m": track_f2m, "f2m-raycast": track_f2m_raycast}


# ---------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------

def align(est: np.ndarray, gt: np.ndarray, with_scale: bool = False) -> tuple[float, np.ndarray, np.ndarray]:
    """s, R, t minimising sum |gt_i - (s R est_i + t)|^2 (Umeyama 1991; s = 1 without scale)."""
    mu_e, mu_g = est.mean(axis=0), gt.mean(axis=0)
    cov = (gt - mu_g).T @ (est - mu_e) / len(est)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:  # reflection: flip the weakest axis
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / np.mean(np.sum((est - mu_e) ** 2, axis=1))) if with_scale else 1.0
    return s, R, mu_g - s * R @ mu_e


def position_ate(est: np.ndarray, gt: np.ndarray, with_scale: bool = False) -> tuple[float, float]:
    """RMSE (m) of positions est (N x 3) against gt after alignment, and the scale used."""
    s, R, t = align(est, gt, with_scale)
    err = gt - (s * est @ R.T + t)
    return float(np.sqrt(np.mean(np.sum(err * err, axis=1)))), s


def ate_rmse(poses: list[np.ndarray], frames: list[Frame]) -> tuple[float, int]:
    """ATE RMSE in metres over frames with ground truth, and how many there were."""
    idx = [k for k, f in enumerate(frames) if f.world_from_cam_gt is not None]
    if len(idx) < 3:
        return float("nan"), len(idx)
    est = np.array([poses[k][:3, 3] for k in idx])
    gt = np.array([frames[k].world_from_cam_gt[:3, 3] for k in idx])
    return position_ate(est, gt)[0], len(idx)


def write_tum_trajectory(path: str, poses: list[np.ndarray], frames: list[Frame],
                         note: str = "Open3D baseline") -> None:
    with open(path, "w") as f:
        f.write(f"# timestamp tx ty tz qx qy qz qw (world_from_cam, {note})\n")
        for pose, frame in zip(poses, frames):
            tx, ty, tz = pose[:3, 3]
            qx, qy, qz, qw = matrix_to_quat(pose[:3, :3])
            f.write(f"{frame.timestamp:.6f} {tx:.6f} {ty:.6f} {tz:.6f} {qx:.6f} {qy:.6f} {qz:.6f} {qw:.6f}\n")


def traj_path(base: str, method: str) -> str:
    """FILE.txt -> FILE_f2f.txt (the method name as suffix)."""
    stem, ext = os.path.splitext(base)
    return f"{stem}_{method}{ext or '.txt'}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", help="TUM RGB-D, Replica (s3slam synth) or 7-Scenes / 3DMatch folder")
    ap.add_argument("--method", default="both", choices=["f2f", "f2m", "f2m-raycast", "both", "all"],
                    help="both = f2f and f2m; all adds f2m-raycast (tensor API)")
    ap.add_argument("--camera", choices=sorted(TUM_CAMERAS), default=None,
                    help="TUM camera (default: cam_params.json, else freiburgN in the folder name)")
    ap.add_argument("--max-frames", type=int, default=None, help="use only the first N associated frames")
    ap.add_argument("--depth-trunc", type=float, default=4.0, help="ignore depth beyond this (m)")
    ap.add_argument("--f2f-term", choices=["hybrid", "color"], default="hybrid",
                    help="f2f Jacobian: hybrid (photometric + depth, the baseline) or colour only")
    ap.add_argument("--voxel", type=float, default=0.01, help="TSDF voxel size for f2m (m)")
    ap.add_argument("--sdf-trunc", type=float, default=0.04, help="TSDF truncation for f2m (m)")
    ap.add_argument("--icp-voxel", type=float, default=0.02,
                    help="f2m: frame cloud downsampling and finest ICP correspondence distance (m)")
    ap.add_argument("--extract-every", type=int, default=1, help="f2m: re-extract the model cloud every N frames")
    ap.add_argument("--min-fitness", type=float, default=0.3,
                    help="f2m/f2m-raycast: inlier fraction below which tracking counts as failed")
    ap.add_argument("--depth-diff", type=float, default=0.07, help="f2m-raycast: correspondence depth gate (m)")
    ap.add_argument("--block-count", type=int, default=40000, help="f2m-raycast: voxel-block hash capacity")
    ap.add_argument("--json", action="store_true", help="print one JSON object per method")
    ap.add_argument("--out-traj", default=None, help="write TUM trajectories to FILE_<method>.txt")
    args = ap.parse_args()

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    seq = open_sequence(args.dataset, args.camera)
    if args.max_frames is not None:
        seq.frames = seq.frames[: args.max_frames]
    if len(seq.frames) < 2:
        sys.exit(f"{args.dataset}: fewer than two frames")
    loader = ImageLoader(seq.camera, seq.invalid_raw_depth)
    methods = {"both": ["f2f", "f2m"], "all": ["f2f", "f2m", "f2m-raycast"]}.get(args.method, [args.method])

    for method in methods:
        start = time.perf_counter()  # includes image decoding and undistortion
        poses, failures = TRACKERS[method](seq, loader, args)
        wall = time.perf_counter() - start
        ate, matched = ate_rmse(poses, seq.frames)
        if args.out_traj:
            write_tum_trajectory(traj_path(args.out_traj, method), poses, seq.frames)
        if args.json:
            print(json.dumps({
                "method": method, "frames": len(seq.frames), "ate_rmse_m": ate, "failures": failures,
                "wall_s": round(wall, 3), "open3d_version": o3d.__version__, "undistorted": loader.applied,
                "undistortion": loader.note,
                "gt_frames": matched, "layout": seq.layout, "camera": seq.camera.label,
            }), flush=True)
        else:
            print(f"{method:<11} frames={len(seq.frames)} gt={matched} ATE_RMSE={ate * 100:.2f} cm "
                  f"failures={failures} wall={wall:.1f}s open3d={o3d.__version__} "
                  f"camera={seq.camera.label} undistorted={loader.note}", flush=True)


if __name__ == "__main__":
    main()

"""s3slam: dense RGB-D SLAM with a sparse tri-plane neural field (S3-SLAM, ECCV 2024), from Python.

A thin wrapper over the Rust library (``s3slam._native``): :class:`Slam` takes frames as numpy
arrays one at a time and returns their poses; :func:`read_dataset` reads the datasets the
``s3slam`` command line reads; :func:`eval_ate` and :func:`eval_mesh` give the same dicts as
``s3slam eval ate --json`` and ``s3slam eval mesh --json``. See docs/python.md.

Errors from the library raise :class:`S3slamError` (a ``RuntimeError``) with the Rust message;
malformed arrays and arguments raise ``ValueError``.
"""

from __future__ import annotations

import math
import os
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from . import _native
from ._native import S3slamError

__all__ = ["Slam", "S3slamError", "Dataset", "read_dataset", "eval_ate", "eval_mesh", "config_overrides"]

PathLike = Union[str, "os.PathLike[str]"]
#: A trajectory for :func:`eval_ate`: a file path, float64[K,4,4] poses (timestamps: k / 30 s,
#: the readers' clock), or a (timestamps float64[K], poses float64[K,4,4]) pair.
TrajectoryLike = Union[PathLike, np.ndarray, Tuple[np.ndarray, np.ndarray]]

_CAMERA_KEYS = ("w", "h", "fx", "fy", "cx", "cy")
# `s3slam eval mesh`'s camera when --intrinsics is not given (Replica's).
_REPLICA_CAMERA = {"w": 1200, "h": 680, "fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5}
_FPS = 30.0


def _camera_tuple(camera: Mapping[str, float], what: str = "camera") -> Tuple[int, int, float, float, float, float]:
    if not isinstance(camera, Mapping):
        raise ValueError(f"{what}: expected a dict with keys {', '.join(_CAMERA_KEYS)}, got {type(camera).__name__}")
    missing = [k for k in _CAMERA_KEYS if k not in camera]
    extra = sorted(set(camera) - set(_CAMERA_KEYS))
    if missing or extra:
        raise ValueError(f"{what}: expected keys {', '.join(_CAMERA_KEYS)}; missing {missing}, unknown {extra}")
    w, h = camera["w"], camera["h"]
    if int(w) != w or int(h) != h:
        raise ValueError(f"{what}: w and h must be whole numbers of pixels, got {w} x {h}")
    return (int(w), int(h), float(camera["fx"]), float(camera["fy"]), float(camera["cx"]), float(camera["cy"]))


def _toml_value(v: Any, key: str) -> str:
    """A Python value in TOML syntax (the value side of a ``--set key=value``)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        escaped = v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t")
        return f'"{escaped}"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x, key) for x in v) + "]"
    raise ValueError(f"config key {key}: cannot write a {type(v).__name__} as TOML")


def config_overrides(config: Mapping[str, Any], prefix: str = "") -> List[str]:
    """Nested config sections as ``key=value`` overrides: ``{"tracking": {"iters": 5}}`` gives
    ``["tracking.iters=5"]`` (what ``s3slam run --set`` takes)."""
    out: List[str] = []
    for k, v in config.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out += config_overrides(v, key + ".")
        else:
            out.append(f"{key}={_toml_value(v, key)}")
    return out


class Slam:
    """The SLAM system, fed one RGB-D frame at a time.

    Args:
        config: a built-in preset name (``replica``, ``scannet``, ``tum``, ``7scenes``, ``fast``),
            a TOML file path, a dict of nested sections applied on the defaults
            (``{"tracking": {"iters": 5}}``), or None for the defaults.
        camera: the intrinsics, ``dict(w=, h=, fx=, fy=, cx=, cy=)`` (pixels).
        overrides: more ``"key=value"`` settings (TOML values), applied last.

    Raises:
        S3slamError: a bad config (unknown key, bad value, unknown preset), with the Rust message.
        ValueError: a malformed camera.
    """

    def __init__(
        self,
        config: Union[str, "os.PathLike[str]", Mapping[str, Any], None] = None,
        camera: Optional[Mapping[str, float]] = None,
        overrides: Sequence[str] = (),
        *,
        _native_slam: Optional[_native.Slam] = None,
    ) -> None:
        if _native_slam is not None:
            self._slam = _native_slam
            return
        if camera is None:
            raise ValueError("camera: required, dict(w=, h=, fx=, fy=, cx=, cy=)")
        if isinstance(overrides, str):
            raise ValueError("overrides: expected a list of 'key=value' strings, got one string")
        preset: Optional[str]
        sets: List[str]
        if isinstance(config, Mapping):
            preset, sets = None, config_overrides(config)
        elif config is None:
            preset, sets = None, []
        else:
            preset, sets = os.fspath(config), []
        self._slam = _native.Slam(preset, sets + [str(o) for o in overrides], _camera_tuple(camera))

    def step(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        depth_scale: float = 1000.0,
        timestamp: Optional[float] = None,
        gt_pose: Optional[np.ndarray] = None,
    ) -> np.ndarray:
        """Processes the next frame (frames are numbered 0, 1, 2, ... in the order given) and
        returns its pose, world_from_cam float64[4,4].

        Args:
            rgb: uint8[H,W,3] colour of the camera's size.
            depth: float32[H,W] depth along z in metres (0 or NaN: no measurement), or uint16[H,W]
                raw depth with ``depth_scale`` units per metre (0: no measurement).
            depth_scale: raw units per metre for uint16 depth (1000: millimetres; TUM: 5000).
            timestamp: seconds; default frame index / 30.
            gt_pose: ground-truth world_from_cam float64[4,4] (starts the map in its frame; the
                ``run.gt_poses`` mode uses it for every frame), or None.

        Returns:
            The pose; all NaN for a frame skipped before the map started (no valid depth).

        Raises:
            ValueError: an array of the wrong dtype or shape (the message says which and why).
            S3slamError: the library failed on the frame.
        """
        pose, self._last_keyframe = self._slam.step(rgb, depth, depth_scale, timestamp, gt_pose)
        return pose

    @property
    def last_was_keyframe(self) -> bool:
        """Whether the frame of the last :meth:`step` became a keyframe."""
        return bool(getattr(self, "_last_keyframe", False))

    @property
    def next_index(self) -> int:
        """The index the next frame gets."""
        return self._slam.next_index()

    @property
    def camera(self) -> Dict[str, float]:
        """The camera, ``dict(w=, h=, fx=, fy=, cx=, cy=)``."""
        return self._slam.camera()

    @property
    def config_toml(self) -> str:
        """The resolved configuration as TOML (what ``s3slam run`` writes to config.toml)."""
        return self._slam.config_toml()

    def pose(self) -> Optional[np.ndarray]:
        """The newest frame's world_from_cam float64[4,4]; None before the map started."""
        return self._slam.pose()

    def trajectory(self) -> np.ndarray:
        """Every processed frame's world_from_cam, float64[K,4,4], with the keyframes' refined
        poses carried over to the frames they anchor (as trajectory.txt of a run)."""
        return self._slam.trajectory()

    def timestamps(self) -> np.ndarray:
        """The timestamps of :meth:`trajectory`'s poses, float64[K] seconds."""
        return self._slam.timestamps()

    def keyframes(self) -> List[Tuple[int, np.ndarray]]:
        """The keyframes as (frame_index, world_from_cam float64[4,4]), oldest first."""
        return self._slam.keyframes()

    def mesh(self, voxel_m: Optional[float] = None) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The map's mesh (marching cubes at ``voxel_m`` metres; None: the config's mesh.voxel_m):
        vertices float32[N,3] (metres, world frame), faces int32[M,3], colours uint8[N,3].
        Empty arrays before the map started."""
        return self._slam.mesh(voxel_m)

    def render(self, pose: np.ndarray, camera: Optional[Mapping[str, float]] = None) -> Tuple[np.ndarray, np.ndarray]:
        """Colour uint8[H,W,3] and depth float32[H,W] (metres; 0 where no surface) rendered from
        the field at world_from_cam ``pose`` through ``camera`` (None: the tracking camera).

        Raises:
            S3slamError: before the map started.
        """
        cam = None if camera is None else _camera_tuple(camera)
        return self._slam.render(pose, cam)

    def refine_map(self) -> List[Dict[str, Any]]:
        """The final refinement ``s3slam run`` does after the last frame (docs/model.md, "Final
        refinement"): each submap's field takes ``mapping.final_iters`` more iterations on rays of
        every frame mapped into it; the poses do not move. Call it once after the last :meth:`step`,
        before :meth:`mesh` or :meth:`save`; a second call refines nothing. Returns one dict per
        refined submap: ``submap``, ``frames``, ``rays``, ``iters``, ``first_loss``, ``last_loss``,
        ``skipped_iterations``, ``time_s``."""
        return self._slam.refine_map()

    def save(self, dir: PathLike) -> None:
        """Writes everything needed to continue into the folder ``dir`` (see :meth:`resume`)."""
        self._slam.save(os.fspath(dir))

    @classmethod
    def resume(cls, dir: PathLike) -> "Slam":
        """A system that continues from a folder written by :meth:`save`: the next :meth:`step`
        gives the same pose as it would have without the interruption."""
        return cls(_native_slam=_native.Slam.resume(os.fspath(dir)))


class Dataset:
    """A dataset folder read by the built-in readers (TUM, Replica, ScanNet, 7-Scenes; the format
    comes from the folder's layout). ``len()`` frames; iterating (or indexing) gives dicts
    ``{index, timestamp, rgb uint8[H,W,3], depth float32[H,W] metres, gt_pose float64[4,4] or None}``."""

    def __init__(self, path: PathLike) -> None:
        self._reader = _native.open_dataset(os.fspath(path))

    @property
    def camera(self) -> Dict[str, float]:
        """The camera of every frame, ``dict(w=, h=, fx=, fy=, cx=, cy=)`` (pass it to :class:`Slam`)."""
        return self._reader.camera()

    @property
    def name(self) -> str:
        """The reader's name for the sequence."""
        return self._reader.name()

    def __len__(self) -> int:
        return len(self._reader)

    def __getitem__(self, index: int) -> Dict[str, Any]:
        n = len(self._reader)
        if index < 0:
            index += n
        if not 0 <= index < n:
            raise IndexError(f"frame {index} out of range ({n} frames)")
        return self._reader.frame(index)

    def __iter__(self) -> Iterator[Dict[str, Any]]:
        for i in range(len(self._reader)):
            yield self._reader.frame(i)


def read_dataset(path: PathLike) -> Dataset:
    """Opens a dataset folder; see :class:`Dataset`.

    Raises:
        S3slamError: not a folder, an unknown or ambiguous layout, unreadable metadata.
    """
    return Dataset(path)


def _trajectory_arrays(t: TrajectoryLike, what: str, skip_missing: bool) -> Tuple[np.ndarray, np.ndarray]:
    if isinstance(t, (str, os.PathLike)):
        return _native.read_trajectory(os.fspath(t), skip_missing)
    if isinstance(t, tuple):
        if len(t) != 2:
            raise ValueError(f"{what}: expected (timestamps, poses), got a tuple of {len(t)}")
        return t[0], t[1]
    if isinstance(t, np.ndarray):
        if t.ndim != 3:
            raise ValueError(f"{what}: expected float64[K,4,4] poses, got shape {t.shape}")
        return np.arange(t.shape[0], dtype=np.float64) / _FPS, t
    raise ValueError(f"{what}: expected a path, float64[K,4,4] poses or (timestamps, poses), got {type(t).__name__}")


def eval_ate(gt: TrajectoryLike, est: TrajectoryLike, max_diff: float = 0.02, rpe_delta: int = 1) -> Dict[str, Any]:
    """ATE (rigid Horn alignment) and RPE of ``est`` against ``gt``; the dict of
    ``s3slam eval ate --json`` (ate_rmse_m, ate_mean_m, ..., rpe_trans_m, rpe_rot_deg, n_matched, ...).

    Args:
        gt, est: each a trajectory file (TUM lines, or 16/12-float matrix lines at 30 fps; ``-inf``
            rows of the ground truth are skipped), a (timestamps float64[K], poses float64[K,4,4])
            pair (e.g. ``(slam.timestamps(), slam.trajectory())``), or bare poses float64[K,4,4]
            whose k-th pose is at k / 30 s.
        max_diff: association window, seconds (``--max-diff``).
        rpe_delta: RPE step in frames (``--rpe-delta``).

    Raises:
        S3slamError: unreadable files, fewer than 3 matched poses.
        ValueError: malformed arrays.
    """
    if isinstance(gt, (str, os.PathLike)) and isinstance(est, (str, os.PathLike)):
        return _native.eval_ate_files(os.fspath(gt), os.fspath(est), float(max_diff), int(rpe_delta))
    gt_ts, gt_poses = _trajectory_arrays(gt, "gt", True)
    est_ts, est_poses = _trajectory_arrays(est, "est", False)
    return _native.eval_ate_arrays(gt_ts, gt_poses, est_ts, est_poses, float(max_diff), int(rpe_delta))


def eval_mesh(
    gt_mesh_path: PathLike,
    rec_mesh_path: PathLike,
    samples: int = 200_000,
    seed: int = 0,
    culling: Optional[str] = None,
    cull_traj: Optional[PathLike] = None,
    camera: Optional[Mapping[str, float]] = None,
    depth_views: int = 1000,
) -> Dict[str, Any]:
    """Accuracy, completion, completion ratio, F-scores and depth L1 of a reconstructed PLY mesh
    against a ground-truth one; the dict of ``s3slam eval mesh --json`` with the same options
    and defaults (``--samples``, ``--seed``, ``--culling`` none|frustum|occlusion (default frustum
    when ``cull_traj`` is given), ``--cull-traj``, ``--intrinsics`` as a camera dict (default
    Replica's), ``--depth-views``).

    Raises:
        S3slamError: unreadable or degenerate meshes, a bad culling trajectory.
        ValueError: bad options.
    """
    cam = _camera_tuple(camera if camera is not None else _REPLICA_CAMERA)
    traj = None if cull_traj is None else os.fspath(cull_traj)
    return _native.eval_mesh_files(
        os.fspath(gt_mesh_path), os.fspath(rec_mesh_path), int(samples), int(seed), culling, traj, cam, int(depth_views)
    )

"""Malformed arrays raise ValueError naming the problem; library errors raise S3slamError with
the Rust message (the CLI's, for the same config)."""

import subprocess

import numpy as np
import pytest

import s3slam
from conftest import s3slam_bin

CAMERA = dict(w=8, h=6, fx=6.0, fy=6.0, cx=3.5, cy=2.5)


@pytest.fixture(scope="module")
def slam():
    return s3slam.Slam(config="fast", camera=CAMERA)


def frame(h=6, w=8):
    return np.full((h, w, 3), 100, np.uint8), np.full((h, w), 1.5, np.float32)


@pytest.mark.parametrize(
    "rgb, depth, words",
    [
        (frame()[0].astype(np.float32), frame()[1], ["rgb", "uint8", "float32"]),
        (frame()[0], frame()[1].astype(np.float64), ["depth", "float32", "float64"]),
        (frame()[0], frame()[1].astype(np.int32), ["depth", "int32"]),
        (frame()[0][:, :, :2], frame()[1], ["rgb", "(6, 8, 3)", "(6, 8, 2)"]),
        (frame()[0], frame()[1][None], ["depth", "(6, 8)", "(1, 6, 8)"]),
        (*frame(12, 16), ["rgb", "(6, 8, 3)", "(12, 16, 3)"]),
        (frame()[0], frame(6, 9)[1], ["depth", "(6, 8)", "(6, 9)"]),
        (frame()[0].tolist(), frame()[1], ["rgb", "list"]),
    ],
)
def test_bad_frames_raise_value_error_naming_the_problem(slam, rgb, depth, words):
    with pytest.raises(ValueError) as err:
        slam.step(rgb, depth)
    for w in words:
        assert w in str(err.value)
    # Nothing was consumed: the next good frame is still frame 0.
    assert slam.next_index == 0


def test_bad_poses_and_options_raise_value_error(slam):
    rgb, depth = frame()
    with pytest.raises(ValueError, match="gt_pose"):
        slam.step(rgb, depth, gt_pose=np.eye(3))
    with pytest.raises(ValueError, match="gt_pose"):
        slam.step(rgb, depth, gt_pose=np.full((4, 4), 2.0))
    with pytest.raises(ValueError, match="depth_scale"):
        slam.step(rgb, depth.astype(np.uint16), depth_scale=0.0)
    with pytest.raises(ValueError, match="camera"):
        s3slam.Slam(config="fast", camera=dict(w=8, h=6, fx=6.0))
    with pytest.raises(ValueError, match="camera"):
        s3slam.Slam(config="fast", camera=dict(CAMERA, fx=-1.0))
    assert slam.next_index == 0


def cli_error(*args):
    p = subprocess.run([str(s3slam_bin()), *args], capture_output=True, text=True)
    assert p.returncode != 0
    return p.stderr


def test_bad_config_raises_the_rust_message():
    with pytest.raises(s3slam.S3slamError) as err:
        s3slam.Slam(config={"tracking": {"no_such_key": 1}}, camera=CAMERA)
    msg = str(err.value)
    assert "unknown config key `tracking.no_such_key`" in msg
    assert msg in cli_error("config", "--set", "tracking.no_such_key=1")
    with pytest.raises(s3slam.S3slamError) as err:
        s3slam.Slam(config="no-such-preset", camera=CAMERA)
    assert str(err.value) in cli_error("config", "--preset", "no-such-preset")
    with pytest.raises(s3slam.S3slamError, match="mapping.iters"):
        s3slam.Slam(config="fast", camera=CAMERA, overrides=["mapping.iters=-3"])
    assert isinstance(err.value, RuntimeError)


def test_dict_config_is_the_same_as_overrides():
    nested = {"tracking": {"iters": 5, "constant_velocity": False}, "render": {"trunc_m": 0.07}}
    assert s3slam.config_overrides(nested) == ["tracking.iters=5", "tracking.constant_velocity=false", "render.trunc_m=0.07"]
    a = s3slam.Slam(config=nested, camera=CAMERA).config_toml
    b = s3slam.Slam(config=None, camera=CAMERA, overrides=s3slam.config_overrides(nested)).config_toml
    assert a == b and "iters = 5" in a


def test_nan_depth_is_no_depth():
    # A frame whose depth is all NaN has no valid depth: skipped before the map starts.
    s = s3slam.Slam(config="fast", camera=CAMERA)
    rgb, depth = frame()
    pose = s.step(rgb, np.full_like(depth, np.nan))
    assert np.isnan(pose).all() and s.pose() is None and s.next_index == 1
    with pytest.raises(s3slam.S3slamError, match="no frame has started the map"):
        s.render(np.eye(4))


def test_dataset_errors():
    with pytest.raises(s3slam.S3slamError):
        s3slam.read_dataset("/no/such/folder")

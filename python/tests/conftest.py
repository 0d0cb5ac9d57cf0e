"""Shared fixtures: the repository's `s3slam` binary (S3SLAM_BIN), the real-data folder
(S3SLAM_DATA or ../shared/data beside the repository), a CLI run on 20 frames of 7-Scenes and a
small synthetic dataset made by `s3slam synth`."""

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

#: The settings both the CLI run and the Python run use: the `fast` preset, shortened.
FAST_SETTINGS = [
    "mapping.first_frame_iters=30",
    "mapping.iters=3",
    "tracking.iters=3",
    "mesh.voxel_m=0.1",
]
PARITY_FRAMES = 20


def s3slam_bin() -> Path:
    path = Path(os.environ.get("S3SLAM_BIN", REPO / "target" / "release" / "s3slam"))
    if not path.is_file():
        pytest.fail(f"the s3slam binary {path} is missing: build it with `cargo build --release -p s3slam` or set S3SLAM_BIN")
    return path


def cli(*args: str) -> subprocess.CompletedProcess:
    """Runs the s3slam binary; fails the test with its stderr when it fails."""
    p = subprocess.run([str(s3slam_bin()), *args], capture_output=True, text=True)
    if p.returncode != 0:
        pytest.fail(f"s3slam {' '.join(args)} failed ({p.returncode}):\n{p.stderr}")
    return p


def data_dir() -> Path:
    path = Path(os.environ.get("S3SLAM_DATA", REPO.parent / "shared" / "data"))
    if not path.is_dir():
        pytest.fail(f"the test data folder {path} is missing (set S3SLAM_DATA)")
    return path


@pytest.fixture(scope="session")
def redkitchen() -> Path:
    path = data_dir() / "7scenes-redkitchen"
    if not path.is_dir():
        pytest.fail(f"{path} is missing")
    return path


@pytest.fixture(scope="session")
def cli_run(redkitchen: Path, tmp_path_factory) -> Path:
    """The run folder of `s3slam run` on the first 20 frames of 7-Scenes."""
    out = tmp_path_factory.mktemp("cli") / "run"
    sets = [a for s in FAST_SETTINGS for a in ("--set", s)]
    cli("--threads", "2", "run", str(redkitchen), "--config", "fast", "--max-frames", str(PARITY_FRAMES),
        *sets, "--out", str(out), "--no-progress")
    return out


@pytest.fixture(scope="session")
def synth(tmp_path_factory) -> Path:
    """8 synthetic 80x60 frames in the 7-Scenes layout."""
    out = tmp_path_factory.mktemp("synth") / "seq"
    cli("synth", "--frames", "8", "--layout", "7scenes", "--intrinsics", "80,60,65.625,65.625,39.5,29.5",
        "--out", str(out))
    return out

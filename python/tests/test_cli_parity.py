"""`Slam.step` on the frames `s3slam run` reads gives the CLI's trajectory bit for bit, and
`eval_ate` / `eval_mesh` give the CLI's `--json` dicts."""

import json
import math

import numpy as np

import s3slam
from conftest import FAST_SETTINGS, PARITY_FRAMES, cli


def parse_tum(path):
    """(timestamps, [tx ty tz qx qy qz qw] rows) of a TUM file, as exact floats."""
    rows = [[float(x) for x in line.split()] for line in path.read_text().splitlines() if line and not line.startswith("#")]
    return np.array([r[0] for r in rows]), np.array([r[1:] for r in rows])


def python_run(redkitchen, out_dir):
    ds = s3slam.read_dataset(redkitchen)
    slam = s3slam.Slam(config="fast", camera=ds.camera, overrides=FAST_SETTINGS)
    poses = []
    for frame in ds:
        if frame["index"] >= PARITY_FRAMES:
            break
        poses.append(slam.step(frame["rgb"], frame["depth"], timestamp=frame["timestamp"], gt_pose=frame["gt_pose"]))
    slam.save(out_dir)
    return slam, np.array(poses)


def test_step_trajectory_is_the_cli_run_bit_for_bit(redkitchen, cli_run, tmp_path):
    slam, stepped = python_run(redkitchen, tmp_path / "py")
    cli_ts, cli_rows = parse_tum(cli_run / "trajectory.txt")
    assert len(cli_ts) == PARITY_FRAMES
    # Same timestamps, same translations, to the last bit.
    assert np.array_equal(slam.timestamps(), cli_ts)
    traj = slam.trajectory()
    assert traj.shape == (PARITY_FRAMES, 4, 4) and traj.dtype == np.float64
    assert np.array_equal(traj[:, :3, 3], cli_rows[:, :3])
    # The saved trajectory file is the CLI's, byte for byte (same quaternion conversion).
    assert (tmp_path / "py" / "trajectory.txt").read_bytes() == (cli_run / "trajectory.txt").read_bytes()
    # step's answers are the poses at the time; the newest one is not refined yet (the
    # trajectory holds it relative to its keyframe, so equal up to rounding).
    assert np.array_equal(slam.pose(), stepped[-1])
    assert np.allclose(stepped[-1], traj[-1], rtol=0, atol=1e-12)
    # Keyframes: frame 0 first, poses are trajectory rows' frames.
    kfs = slam.keyframes()
    assert kfs[0][0] == 0 and all(k[1].shape == (4, 4) for k in kfs)
    cli_kf_frames = [int(line.split()[0]) for line in (cli_run / "keyframes.txt").read_text().splitlines()
                     if line and not line.startswith("#")]
    assert [k[0] for k in kfs] == cli_kf_frames


def test_eval_ate_is_the_cli_json(cli_run):
    gt, est = cli_run / "gt_trajectory.txt", cli_run / "trajectory.txt"
    want = json.loads(cli("eval", "ate", "--gt", str(gt), "--est", str(est), "--json").stdout)
    got = s3slam.eval_ate(gt, est)
    assert set(got) == set(want)
    assert got == want
    assert got["n_matched"] == PARITY_FRAMES
    # Arrays (timestamps, poses) give the same numbers as the files they were read from, up
    # to the last bits of the alignment.
    est_ts, est_poses = s3slam._native.read_trajectory(str(est), False)
    assert est_poses.shape == (PARITY_FRAMES, 4, 4)
    arrays = s3slam.eval_ate(gt, (est_ts, est_poses))
    assert set(arrays) == set(want)
    for k, v in want.items():
        if isinstance(v, float):
            assert math.isclose(arrays[k], v, rel_tol=1e-9, abs_tol=1e-12), k
        else:
            assert arrays[k] == v, k
    wider = json.loads(cli("eval", "ate", "--gt", str(gt), "--est", str(est), "--json", "--rpe-delta", "2").stdout)
    assert s3slam.eval_ate(str(gt), str(est), rpe_delta=2) == wider


def test_eval_mesh_is_the_cli_json(cli_run):
    mesh = cli_run / "mesh.ply"
    args = ["--samples", "2000", "--depth-views", "0", "--seed", "3"]
    want = json.loads(cli("eval", "mesh", "--gt", str(mesh), "--rec", str(mesh), "--json", *args).stdout)
    got = s3slam.eval_mesh(mesh, mesh, samples=2000, depth_views=0, seed=3)
    assert set(got) == set(want)
    assert got == want

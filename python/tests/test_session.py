"""save + resume equals one uninterrupted run; the dataset reader, mesh and render give arrays of
the documented types; `step` releases the GIL."""

import threading
import time

import numpy as np

import s3slam

TINY = ["mapping.first_frame_iters=20", "mapping.iters=2", "tracking.iters=2", "mesh.voxel_m=0.1"]


def feed(slam, frames):
    return [slam.step(f["rgb"], f["depth"], timestamp=f["timestamp"], gt_pose=f["gt_pose"]) for f in frames]


def test_dataset_reader_gives_numbered_frames(synth):
    ds = s3slam.read_dataset(synth)
    assert len(ds) == 8
    assert ds.camera == dict(w=80, h=60, fx=65.625, fy=65.625, cx=39.5, cy=29.5)
    frames = list(ds)
    assert [f["index"] for f in frames] == list(range(8))
    f = frames[3]
    assert f["rgb"].dtype == np.uint8 and f["rgb"].shape == (60, 80, 3)
    assert f["depth"].dtype == np.float32 and f["depth"].shape == (60, 80)
    assert f["gt_pose"].dtype == np.float64 and f["gt_pose"].shape == (4, 4)
    assert f["timestamp"] > frames[2]["timestamp"]
    assert np.array_equal(ds[-1]["depth"], frames[7]["depth"])


def test_save_resume_gives_the_uninterrupted_poses(synth, tmp_path):
    ds = s3slam.read_dataset(synth)
    frames = list(ds)
    whole = s3slam.Slam(config="fast", camera=ds.camera, overrides=TINY)
    stepped = feed(whole, frames)

    first = s3slam.Slam(config="fast", camera=ds.camera, overrides=TINY)
    stepped_a = feed(first, frames[:4])
    first.save(tmp_path / "half")
    assert (tmp_path / "half" / "trajectory.txt").is_file()
    resumed = s3slam.Slam.resume(tmp_path / "half")
    assert resumed.next_index == 4
    assert resumed.camera == ds.camera and resumed.config_toml == whole.config_toml
    stepped_b = feed(resumed, frames[4:])

    assert np.array_equal(np.array(stepped_a + stepped_b), np.array(stepped))
    assert np.array_equal(resumed.trajectory(), whole.trajectory())
    assert np.array_equal(resumed.timestamps(), whole.timestamps())
    assert [k[0] for k in resumed.keyframes()] == [k[0] for k in whole.keyframes()]
    # And the run did not diverge. This is no accuracy test: with 2 tracking and 2 mapping iterations on
    # 80x60 frames the poses stay within about 5 cm of the ground truth, as far as the camera moves in
    # these 8 frames (seeds 0 and 1: 4.8 and 4.1 cm with every sample's colour, 5.3 and 4.3 cm with the
    # default colour threshold). Tracking accuracy is measured by the Rust suite and the benchmarks.
    gt = np.array([f["gt_pose"] for f in frames])
    assert np.abs(whole.trajectory()[:, :3, 3] - gt[:, :3, 3]).max() < 0.10

    # The final refinement, after the last frame: one submap, its loss lower, a second call empty, and the
    # resumed system (whose kept rays came through the save) refines the same way.
    refined = whole.refine_map()
    assert [r["submap"] for r in refined] == [0]
    r = refined[0]
    assert set(r) == {"submap", "frames", "rays", "iters", "first_loss", "last_loss", "skipped_iterations", "time_s"}
    assert r["iters"] == 300 and r["frames"] >= 2 and r["rays"] > 0 and r["last_loss"] < r["first_loss"]
    assert whole.refine_map() == []
    again = resumed.refine_map()
    assert [(x["rays"], x["last_loss"]) for x in again] == [(r["rays"], r["last_loss"])]

    v, f, c = whole.mesh()
    assert v.dtype == np.float32 and v.ndim == 2 and v.shape[1] == 3 and len(v) > 0
    assert f.dtype == np.int32 and f.shape[1] == 3 and 0 <= f.min() and f.max() < len(v)
    assert c.dtype == np.uint8 and c.shape == v.shape
    v2, _, _ = whole.mesh(voxel_m=0.2)
    assert 0 < len(v2) < len(v)
    rgb, depth = whole.render(whole.pose())
    assert rgb.dtype == np.uint8 and rgb.shape == (60, 80, 3)
    assert depth.dtype == np.float32 and depth.shape == (60, 80)
    # The map is where the camera saw it: rendered depth near the measured one.
    measured = frames[-1]["depth"]
    both = (depth > 0) & (measured > 0)
    assert both.mean() > 0.5 and np.median(np.abs(depth[both] - measured[both])) < 0.05
    small, _ = whole.render(whole.pose(), camera=dict(w=40, h=30, fx=32.8, fy=32.8, cx=19.5, cy=14.5))
    assert small.shape == (30, 40, 3)
    # uint16 depth with a scale is the same frame as float metres.
    millimetres = np.round(frames[0]["depth"] * 1000).astype(np.uint16)
    a = s3slam.Slam(config="fast", camera=ds.camera, overrides=TINY)
    b = s3slam.Slam(config="fast", camera=ds.camera, overrides=TINY)
    pa = a.step(frames[0]["rgb"], millimetres, depth_scale=1000.0, timestamp=0.0)
    pb = b.step(frames[0]["rgb"], (millimetres / np.float32(1000)).astype(np.float32), timestamp=0.0)
    assert np.array_equal(pa, pb) and np.array_equal(a.mesh()[0], b.mesh()[0])


def test_step_releases_the_gil(synth):
    ds = s3slam.read_dataset(synth)
    frame = ds[0]
    slam = s3slam.Slam(config="fast", camera=ds.camera, overrides=["mapping.first_frame_iters=60"])
    span = {}

    def work():
        span["start"] = time.perf_counter()
        slam.step(frame["rgb"], frame["depth"])
        span["end"] = time.perf_counter()

    t = threading.Thread(target=work)
    ticks = []
    t.start()
    while t.is_alive():
        ticks.append(time.perf_counter())
    t.join()
    start, end = span["start"], span["end"]
    # Python kept running in this thread through the middle of the step.
    inner = [x for x in ticks if start + 0.25 * (end - start) < x < end - 0.25 * (end - start)]
    assert end - start > 0.01 and len(inner) > 100, (end - start, len(inner))

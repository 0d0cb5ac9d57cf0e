"""Live SLAM from an Intel RealSense camera (pyrealsense2): depth aligned to colour, fed to
s3slam.Slam in a worker thread while the capture loop keeps reading (step releases the GIL).

UNTESTED HARDWARE GLUE: written against the pyrealsense2 API, not run on a camera. Ctrl-C stops;
the map is saved to ./realsense-run (continue it with s3slam.Slam.resume, or look at it with the
s3slam command line: `s3slam report realsense-run`).

    pip install pyrealsense2 s3slam
    python realsense.py
"""

import queue
import threading

import numpy as np
import pyrealsense2 as rs

import s3slam

W, H, FPS = 640, 480, 30


def main():
    pipeline = rs.pipeline()
    config = rs.config()
    config.enable_stream(rs.stream.depth, W, H, rs.format.z16, FPS)
    config.enable_stream(rs.stream.color, W, H, rs.format.rgb8, FPS)
    profile = pipeline.start(config)
    depth_scale_m = profile.get_device().first_depth_sensor().get_depth_scale()  # metres per unit
    align = rs.align(rs.stream.color)  # depth in the colour camera's pixels
    intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
    camera = dict(w=intr.width, h=intr.height, fx=intr.fx, fy=intr.fy, cx=intr.ppx, cy=intr.ppy)
    slam = s3slam.Slam(config="fast", camera=camera)

    frames = queue.Queue(maxsize=2)  # the newest frames; SLAM skips what it cannot keep up with
    stop = threading.Event()

    def track():
        while not stop.is_set():
            try:
                rgb, depth, stamp = frames.get(timeout=0.5)
            except queue.Empty:
                continue
            pose = slam.step(rgb, depth, depth_scale=1.0 / depth_scale_m, timestamp=stamp)
            print(f"{stamp:8.3f} s  position {np.round(pose[:3, 3], 3)}")

    worker = threading.Thread(target=track)
    worker.start()
    try:
        while True:
            fs = align.process(pipeline.wait_for_frames())
            depth, color = fs.get_depth_frame(), fs.get_color_frame()
            if not depth or not color:
                continue
            item = (np.asanyarray(color.get_data()).copy(), np.asanyarray(depth.get_data()).copy(),
                    fs.get_timestamp() / 1000.0)
            try:
                frames.put_nowait(item)
            except queue.Full:  # drop the oldest (this loop is the only producer)
                try:
                    frames.get_nowait()
                except queue.Empty:
                    pass
                frames.put_nowait(item)
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        worker.join()
        pipeline.stop()
    slam.save("realsense-run")
    print("saved realsense-run")


if __name__ == "__main__":
    main()

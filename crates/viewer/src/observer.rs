//! The Rerun logger: implements [`RunObserver`] and turns a run's frames and poses into Rerun
//! entities on the `frame` timeline, meshing and rendering the map itself through the SLAM handle.
//!
//! Entities: `world/camera` (estimated pose) with `world/camera/image` (pinhole, `rgb`, `depth`),
//! `world/gt_camera` (ground-truth frustum), `world/trajectory/{estimated,ground_truth}` (line
//! strips), `world/keyframes` (points), `world/mesh`, `world/render_camera/image/{rgb,depth}` (the
//! map rendered at the current pose), `metrics/*` (scalars) and `log` (the run's log lines).

use crate::convert::{
    DEPTH_UNITS_PER_M, depth_to_mm, position, rerun_image_from_camera, rgb_bytes, subsample, subsampled_camera,
    translation_quaternion,
};
use rerun::{RecordingStream, RecordingStreamError};
use s3slam_math::{PinholeCamera, Se3};
use s3slam_slam::{FrameData, FrameProgress, LiveView, RunObserver};
use std::path::PathBuf;

/// Where the recording goes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ViewerSink {
    /// A Rerun viewer started from `rerun` on `PATH` (or one already listening), streamed live.
    Spawn,
    /// An `.rrd` file, written as the run goes (headless); open it later with `rerun FILE.rrd`.
    Save(PathBuf),
}

/// What is logged, and how often the costly parts are computed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewerOptions {
    /// Trajectories, keyframes, live mesh and rendered views every this many frames (≥ 1).
    pub every_frames: usize,
    /// Voxel of the live mesh, metres (coarser than the final mesh keeps it cheap); `None`: no live mesh.
    pub mesh_voxel_m: Option<f64>,
    /// Render colour and depth at 1/this of the input resolution; `None`: no rendered views.
    pub render_downscale: Option<u32>,
    /// Log the input images at every this-th pixel (2 quarters the size of an `.rrd`).
    pub image_stride: u32,
}

impl Default for ViewerOptions {
    fn default() -> Self {
        Self { every_frames: 10, mesh_voxel_m: Some(0.05), render_downscale: Some(4), image_stride: 2 }
    }
}

/// Why the viewer could not start or finish.
#[derive(Debug, thiserror::Error)]
pub enum ViewerError {
    /// No viewer could be spawned.
    #[error(
        "could not start the Rerun viewer ({source}); it needs the `rerun` binary of Rerun {version} on PATH \
         (`cargo install rerun-cli@{version} --locked` or `pip install rerun-sdk=={version}`), or use \
         `--viewer save FILE.rrd`",
        version = crate::RERUN_VERSION
    )]
    Spawn {
        /// The SDK's error.
        source: RecordingStreamError,
    },
    /// The `.rrd` file could not be created.
    #[error("{}: could not create the recording: {source}", path.display())]
    Save {
        /// The file.
        path: PathBuf,
        /// The SDK's error.
        source: RecordingStreamError,
    },
    /// Bad options.
    #[error("viewer options: {0}")]
    BadOptions(String),
    /// Logging failed during the run (the first failure; later ones are dropped).
    #[error("logging to the viewer failed: {0}")]
    Log(RecordingStreamError),
    /// The last data could not be flushed.
    #[error("flushing the viewer recording failed: {0}")]
    Flush(String),
}

/// Logs a run to Rerun. Logging errors do not stop the run: the first is kept for [`RerunObserver::finish`].
pub struct RerunObserver {
    rec: RecordingStream,
    spawned: bool,
    opts: ViewerOptions,
    gt_positions: Vec<[f32; 3]>,
    pinhole_logged: bool,
    render_pinhole: Option<PinholeCamera>,
    first_error: Option<RecordingStreamError>,
}

impl RerunObserver {
    /// Opens the recording (`application id` "s3slam").
    pub fn new(sink: &ViewerSink, opts: ViewerOptions) -> Result<Self, ViewerError> {
        if opts.every_frames == 0 || opts.image_stride == 0 || opts.render_downscale == Some(0) {
            return Err(ViewerError::BadOptions(format!(
                "every_frames, image_stride and render_downscale must be at least 1 (got {opts:?})"
            )));
        }
        if let Some(v) = opts.mesh_voxel_m.filter(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(ViewerError::BadOptions(format!("mesh voxel must be a positive length in metres (got {v})")));
        }
        let builder = rerun::RecordingStreamBuilder::new("s3slam");
        let rec = match sink {
            ViewerSink::Spawn => builder.spawn().map_err(|source| ViewerError::Spawn { source })?,
            ViewerSink::Save(path) => {
                builder.save(path).map_err(|source| ViewerError::Save { path: path.clone(), source })?
            }
        };
        Ok(Self {
            rec,
            spawned: *sink == ViewerSink::Spawn,
            opts,
            gt_positions: Vec::new(),
            pinhole_logged: false,
            render_pinhole: None,
            first_error: None,
        })
    }

    /// Flushes the recording and reports the first logging error of the run, if any. A spawned
    /// viewer that was closed during the run is not an error (the run's files are complete):
    /// its flush is bounded and only warned about.
    pub fn finish(self) -> Result<(), ViewerError> {
        if self.spawned {
            if let Err(e) = self.rec.flush_with_timeout(SPAWN_FLUSH_TIMEOUT) {
                tracing::warn!("the Rerun viewer did not take the last data ({e}); was it closed?");
            }
        } else {
            self.rec.flush_blocking().map_err(|e| ViewerError::Flush(e.to_string()))?;
        }
        match self.first_error {
            Some(e) => Err(ViewerError::Log(e)),
            None => Ok(()),
        }
    }

    fn keep(&mut self, r: Result<(), RecordingStreamError>) {
        if let Err(e) = r {
            self.first_error.get_or_insert(e);
        }
    }

    fn log(&mut self, path: &str, what: &impl rerun::AsComponents) {
        let r = self.rec.log(path, what);
        self.keep(r);
    }

    fn log_static(&mut self, path: &str, what: &impl rerun::AsComponents) {
        let r = self.rec.log_static(path, what);
        self.keep(r);
    }

    fn set_frame(&self, frame_index: usize) {
        self.rec.set_time_sequence("frame", frame_index as i64);
    }

    fn log_pose(&mut self, path: &str, world_from_cam: &Se3) {
        let (t, q) = translation_quaternion(world_from_cam);
        self.log(path, &rerun::Transform3D::from_translation_rotation(t, rerun::Quaternion::from_xyzw(q)));
    }

    /// A frustum at `path` (a child of a posed entity) for `cam`.
    fn log_pinhole(&mut self, path: &str, cam: &PinholeCamera, color: [u8; 3]) {
        let pinhole = rerun::Pinhole::new(rerun_image_from_camera(cam))
            .with_resolution([cam.width as f32, cam.height as f32])
            .with_color(color)
            .with_image_plane_distance(0.3);
        self.log_static(path, &pinhole);
    }

    fn log_images(&mut self, base: &str, width: u32, height: u32, rgb: &[u8], depth_mm: &[u16]) {
        self.log(&format!("{base}/rgb"), &rerun::Image::from_rgb24(rgb.to_vec(), [width, height]));
        let depth_bytes: Vec<u8> = depth_mm.iter().flat_map(|d| d.to_le_bytes()).collect();
        let depth = rerun::DepthImage::from_gray16(depth_bytes, [width, height]).with_meter(DEPTH_UNITS_PER_M);
        self.log(&format!("{base}/depth"), &depth);
    }
}

/// How long the end of a run waits for a spawned viewer to take the last data.
const SPAWN_FLUSH_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);

const ESTIMATE_COLOR: [u8; 3] = [255, 140, 0];
const GT_COLOR: [u8; 3] = [40, 200, 80];
const KEYFRAME_COLOR: [u8; 3] = [60, 120, 255];

impl RunObserver for RerunObserver {
    fn on_frame(&mut self, p: &FrameProgress) {
        self.set_frame(p.frame_index);
        if let Some(loss) = p.tracking_loss {
            self.log("metrics/tracking_loss", &rerun::Scalars::new([loss]));
        }
        self.log("metrics/frame_time_s", &rerun::Scalars::new([p.frame_time_s]));
        self.log("metrics/keyframes", &rerun::Scalars::new([p.keyframes as f64]));
    }

    fn on_log(&mut self, line: &str) {
        self.log("log", &rerun::TextLog::new(line));
    }

    fn on_frame_data(&mut self, d: &FrameData<'_>) {
        let f = d.frame;
        self.set_frame(f.index);
        let stride = self.opts.image_stride;
        let small = subsampled_camera(d.camera, stride);
        if !self.pinhole_logged {
            self.log_pinhole("world/camera/image", &small, ESTIMATE_COLOR);
            self.log_pinhole("world/gt_camera/image", &small, GT_COLOR);
            self.pinhole_logged = true;
        }
        self.log_pose("world/camera", &d.world_from_cam);
        let rgb = rgb_bytes(&subsample(&f.rgb, f.width, f.height, stride));
        let depth = depth_to_mm(&subsample(&f.depth_m, f.width, f.height, stride));
        self.log_images("world/camera/image", small.width, small.height, &rgb, &depth);
        if let Some(gt) = &f.world_from_cam_gt {
            self.log_pose("world/gt_camera", gt);
            self.gt_positions.push(position(gt));
        }
        if d.is_keyframe {
            self.log("metrics/keyframe_frames", &rerun::Scalars::new([f.index as f64]));
        }
    }

    fn live_every_frames(&self) -> Option<usize> {
        Some(self.opts.every_frames)
    }

    /// Trajectories and keyframes from the SLAM handle; the live mesh and the rendered view are
    /// computed here, at this viewer's voxel and resolution (the final view carries the run's mesh).
    fn on_live(&mut self, v: &LiveView<'_>) {
        self.set_frame(v.frame_index);
        let trajectory = v.slam.trajectory();
        let est: Vec<[f32; 3]> = trajectory.poses.iter().map(|p| position(&p.world_from_cam)).collect();
        let strip = rerun::LineStrips3D::new([est]).with_colors([ESTIMATE_COLOR]).with_labels(["estimate"]);
        self.log("world/trajectory/estimated", &strip);
        if !self.gt_positions.is_empty() {
            let gt = rerun::LineStrips3D::new([self.gt_positions.clone()])
                .with_colors([GT_COLOR])
                .with_labels(["ground truth"]);
            self.log("world/trajectory/ground_truth", &gt);
        }
        let kf: Vec<[f32; 3]> = v.slam.keyframes().iter().map(|k| position(&k.world_from_cam)).collect();
        let kf = rerun::Points3D::new(kf).with_colors([KEYFRAME_COLOR]).with_radii([0.03f32]);
        self.log("world/keyframes", &kf);
        // A failed live mesh or render is logged, not fatal: the viewer must not end the run.
        let live_mesh = match (v.final_mesh, self.opts.mesh_voxel_m) {
            (Some(_), _) | (None, None) => None,
            (None, Some(voxel_m)) => match v.slam.mesh(voxel_m) {
                Ok(m) => Some(m),
                Err(e) => {
                    tracing::warn!("frame {}: live mesh failed: {e}", v.frame_index);
                    None
                }
            },
        };
        if let Some(mesh) = v.final_mesh.or(live_mesh.as_ref()) {
            let m = rerun::Mesh3D::new(mesh.positions.iter().copied())
                .with_triangle_indices(mesh.faces.iter().copied())
                .with_vertex_colors(mesh.colors.iter().copied());
            self.log("world/mesh", &m);
        }
        let (Some(s), Some(world_from_cam), false) = (self.opts.render_downscale, v.slam.pose(), v.is_final) else {
            return;
        };
        let cam = v.slam.camera();
        let s = s.max(1);
        let camera = cam.scaled((cam.width / s).max(1), (cam.height / s).max(1));
        let view = match v.slam.render(&world_from_cam, &camera) {
            Ok(Some(view)) => view,
            Ok(None) => return,
            Err(e) => {
                tracing::warn!("frame {}: live render failed: {e}", v.frame_index);
                return;
            }
        };
        if self.render_pinhole.as_ref() != Some(&camera) {
            self.log_pinhole("world/render_camera/image", &camera, KEYFRAME_COLOR);
            self.render_pinhole = Some(camera);
        }
        self.log_pose("world/render_camera", &world_from_cam);
        let rgb = rgb_bytes(&view.rgb8());
        self.log_images("world/render_camera/image", view.width, view.height, &rgb, &depth_to_mm(&view.depth_m));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use s3slam_math::{TriMesh, Vec3};

    #[test]
    fn a_saved_recording_is_a_non_empty_rrd_file() {
        let dir = std::env::temp_dir().join(format!("s3slam-viewer-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.rrd");
        let mut obs = RerunObserver::new(&ViewerSink::Save(path.clone()), ViewerOptions::default()).unwrap();
        let cam = PinholeCamera { width: 8, height: 6, fx: 10.0, fy: 10.0, cx: 3.5, cy: 2.5 };
        let frame = s3slam_io::Frame {
            index: 0,
            timestamp: 0.0,
            width: 8,
            height: 6,
            rgb: vec![[10, 20, 30]; 48],
            depth_m: vec![1.5; 48],
            world_from_cam_gt: Some(Se3::identity()),
        };
        let pose = Se3::new(Se3::identity().rotation, Vec3::new(0.1, 0.0, 0.0));
        obs.on_frame_data(&FrameData { frame: &frame, camera: &cam, world_from_cam: pose, is_keyframe: true });
        let mesh = TriMesh {
            positions: vec![[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]],
            colors: vec![[255, 0, 0]; 3],
            faces: vec![[0, 1, 2]],
        };
        let slam = s3slam_slam::Slam::new(s3slam_slam::SlamConfig::default(), cam).unwrap();
        obs.on_live(&LiveView { frame_index: 0, slam: &slam, final_mesh: Some(&mesh), is_final: true });
        obs.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert!(bytes.len() > 1000, "{} bytes", bytes.len());
        assert_eq!(&bytes[..4], b"RRF2", "not an .rrd stream header");
    }

    #[test]
    fn bad_options_are_refused_before_opening_anything() {
        let sink = ViewerSink::Save(PathBuf::from("/nonexistent-dir/never.rrd"));
        let zero = ViewerOptions { every_frames: 0, ..ViewerOptions::default() };
        assert!(matches!(RerunObserver::new(&sink, zero), Err(ViewerError::BadOptions(_))));
        let voxel = ViewerOptions { mesh_voxel_m: Some(-0.1), ..ViewerOptions::default() };
        assert!(matches!(RerunObserver::new(&sink, voxel), Err(ViewerError::BadOptions(_))));
    }
}

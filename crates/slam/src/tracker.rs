//! Camera tracking (paper §5.1, docs/model.md §Tracking): a constant-velocity initial guess
//! T_t = T_{t−1}·(T_{t−2}⁻¹·T_{t−1}), then one of two pose optimisers with the field frozen:
//! - `gauss_newton` (the default): Levenberg-Marquardt on point-to-SDF residuals of a fixed set of
//!   the frame's depth points, whitened by the sensor's noise and robustified (crate::pose_gn),
//!   optionally also against the previous frame's smoothed image, which the tracker keeps;
//! - `adam` (the paper's): per iteration a fresh set of random pixels (border excluded), one
//!   pose-only rendering pass, and an Adam step on the right se(3) increment; the lowest-loss pose
//!   seen is kept.
//!
//! Also the failure detector: a best loss far above the running mean, or a frame-to-frame jump of
//! the estimate, is flagged (paper §5.1; docs/model.md §Tracking).

use crate::SlamError;
use crate::config::DepthNoiseConfig;
use crate::model::{PassMode, SceneModel, SlotLoss};
use crate::pose_adam::{PoseAdam, PoseAdamParams, reorthonormalize};
use crate::pose_gn::{DepthPoint, GnParams, PoseGaussNewton, ReferenceImage};
use crate::sampler::sample_frame_pixels;
use s3slam_io::Frame;
use s3slam_math::{PinholeCamera, Rng, Se3, Tangent6};
use s3slam_render::RayBatch;
use serde::{Deserialize, Serialize};

/// The constant-velocity prediction `prev · (prev2⁻¹ · prev)`, re-orthonormalised (the product
/// amplifies any departure of the rotations from SO(3); see [`reorthonormalize`]).
pub fn constant_velocity(prev2: &Se3, prev: &Se3) -> Se3 {
    reorthonormalize(&(*prev * (prev2.inverse() * *prev)))
}

/// Which pose optimiser tracks a frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TrackMethod {
    /// The paper's: Adam steps on rendering losses of fresh random rays.
    Adam(PoseAdamParams),
    /// Levenberg-Marquardt on point-to-SDF residuals of fixed depth points.
    GaussNewton {
        /// Depth points per frame.
        points: usize,
        /// The sensor's depth noise, which whitens the residuals.
        noise: DepthNoiseConfig,
        /// Solver settings (`max_steps` is the frame's iteration count).
        solver: GnParams,
    },
}

/// Tracking settings for one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackParams {
    /// Iterations (Adam steps, or at most this many Gauss-Newton steps).
    pub iters: u32,
    /// Rays per rendering pass (Adam: per iteration; Gauss-Newton: per loss-only pass).
    pub rays: usize,
    /// Border excluded from pixel sampling.
    pub border_px: u32,
    /// Depths at or beyond this are invalid (metres).
    pub depth_max_m: f64,
    /// The optimiser.
    pub method: TrackMethod,
}

/// The outcome of tracking one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackResult {
    /// The tracked pose: Adam's lowest-loss pose, or the Gauss-Newton solution.
    pub world_from_cam: Se3,
    /// Its rendering loss (infinite when no pass gave a finite loss). With Gauss-Newton it is
    /// measured on the same rays as `initial_loss`, so the two compare.
    pub best_loss: f64,
    /// Rendering loss at the initial guess.
    pub initial_loss: f64,
    /// Pose-optimiser iterations used (Adam steps, or Gauss-Newton SDF evaluations).
    pub iterations: u32,
    /// Gauss-Newton stopped on a step below its threshold (always false for Adam).
    pub converged: bool,
    /// Iterations whose pass gave a non-finite loss: no pose step was tried, the pose stayed.
    pub skipped_iterations: u32,
    /// Iterations with a finite loss whose pose step the optimiser refused because the pose
    /// gradient was not finite (the pose stayed).
    pub refused_pose_steps: u32,
}

/// Reusable buffers of the tracking loop (nothing is allocated per iteration).
#[derive(Debug)]
pub struct Tracker {
    camera: PinholeCamera,
    batch: RayBatch,
    grads: Vec<Tangent6>,
    slot_loss: Vec<SlotLoss>,
    points: Vec<DepthPoint>,
    solver: PoseGaussNewton,
    /// Smoothing passes of the frame-to-frame photometric term; `None`: the term is off.
    frame_to_frame_passes: Option<u32>,
    /// The newest frame's smoothed intensity, and that frame's index.
    current: (Option<usize>, Vec<f32>),
    /// The previous frame's smoothed intensity at half resolution (the reference image; empty before
    /// any frame). Half, so that it stays in cache while the field is queried between reads.
    reference: Vec<f32>,
    /// The camera of the reference image.
    reference_camera: PinholeCamera,
    scratch: Vec<f32>,
}

impl Tracker {
    /// Empty buffers for frames seen through `camera`.
    pub fn new(camera: PinholeCamera) -> Self {
        Self {
            camera,
            batch: RayBatch::default(),
            grads: Vec::new(),
            slot_loss: Vec::new(),
            points: Vec::new(),
            solver: PoseGaussNewton::default(),
            frame_to_frame_passes: None,
            current: (None, Vec::new()),
            reference: Vec::new(),
            reference_camera: camera.scaled(camera.width / 2, camera.height / 2),
            scratch: Vec::new(),
        }
    }

    /// Keeps each frame's smoothed intensity (`passes` binomial passes) as the next frame's
    /// reference image, for the frame-to-frame photometric term; `None` turns that off.
    pub fn with_frame_to_frame(mut self, passes: Option<u32>) -> Self {
        self.frame_to_frame_passes = passes;
        self
    }

    /// Makes `frame` the reference image of the next frame's frame-to-frame term (once its pose is
    /// known; the caller passes that pose to [`Tracker::track`]). A no-op when the term is off.
    pub fn remember_frame(&mut self, frame: &Frame) {
        let Some(passes) = self.frame_to_frame_passes else { return };
        if self.current.0 != Some(frame.index) {
            crate::intensity::smoothed_intensity(frame, passes, &mut self.current.1, &mut self.scratch);
            self.current.0 = Some(frame.index);
        }
        let (w, h) = (frame.width as usize, frame.height as usize);
        crate::intensity::half_resolution(&self.current.1, w, h, &mut self.reference);
    }

    /// The reference image (the previous frame's smoothed intensity), if the term is on and a frame
    /// was remembered: part of the resume state.
    pub fn reference_intensity(&self) -> Option<&[f32]> {
        (self.frame_to_frame_passes.is_some() && !self.reference.is_empty()).then_some(self.reference.as_slice())
    }

    /// Restores the reference image from a resume state; one of another size is an error.
    pub fn restore_reference(&mut self, intensity: Vec<f32>) -> Result<(), SlamError> {
        let expected = self.reference_camera.num_pixels();
        if intensity.len() != expected {
            return Err(SlamError::model(
                "resume",
                format!(
                    "tracking reference image of {} pixels, expected {expected} (half the camera's)",
                    intensity.len()
                ),
            ));
        }
        self.reference = intensity;
        Ok(())
    }

    /// Bytes held by the reusable buffers.
    pub fn memory_bytes(&self) -> usize {
        self.batch.allocated_bytes()
            + self.grads.capacity() * size_of::<Tangent6>()
            + self.slot_loss.capacity() * size_of::<SlotLoss>()
            + self.points.capacity() * size_of::<DepthPoint>()
            + self.solver.memory_bytes()
            + (self.current.1.capacity() + self.reference.capacity() + self.scratch.capacity()) * size_of::<f32>()
    }

    /// Tracks `frame` from `init` with the field frozen. `reference_pose` is the pose of the last
    /// remembered frame, in the frame of `init` (the frame-to-frame term needs it).
    pub fn track(
        &mut self,
        model: &mut dyn SceneModel,
        frame: &Frame,
        init: Se3,
        reference_pose: Option<Se3>,
        p: &TrackParams,
        rng: &mut Rng,
    ) -> Result<TrackResult, SlamError> {
        let mut result = TrackResult {
            world_from_cam: init,
            best_loss: f64::INFINITY,
            initial_loss: f64::NAN,
            iterations: 0,
            converged: false,
            skipped_iterations: 0,
            refused_pose_steps: 0,
        };
        self.grads.resize(1, Tangent6::zeros());
        self.slot_loss.resize(1, SlotLoss::default());
        match p.method {
            TrackMethod::Adam(adam) => self.track_adam(model, frame, p, &adam, rng, &mut result)?,
            TrackMethod::GaussNewton { points, noise, solver } => {
                self.track_gauss_newton(model, frame, reference_pose, p, points, &noise, &solver, rng, &mut result)?
            }
        }
        Ok(result)
    }

    /// One rendering pass of the current batch at `pose` (with its pose gradient in `grads[0]` in
    /// `Tracking` mode, or the loss alone in `Evaluate` mode); its loss.
    fn render_loss(&mut self, model: &mut dyn SceneModel, pose: &Se3, mode: PassMode) -> Result<f64, SlamError> {
        self.grads[0] = Tangent6::zeros();
        let loss = model.forward_backward(
            &self.batch,
            std::slice::from_ref(pose),
            mode,
            &mut self.grads,
            &mut self.slot_loss,
        )?;
        Ok(loss.total)
    }

    /// Gauss-Newton on the depth points, bracketed by two rendering passes on the same rays (the
    /// loss the failure detector and the keyframes' running losses are measured in).
    #[allow(clippy::too_many_arguments)]
    fn track_gauss_newton(
        &mut self,
        model: &mut dyn SceneModel,
        frame: &Frame,
        reference_pose: Option<Se3>,
        p: &TrackParams,
        n_points: usize,
        noise: &DepthNoiseConfig,
        solver: &GnParams,
        rng: &mut Rng,
        result: &mut TrackResult,
    ) -> Result<(), SlamError> {
        let init = result.world_from_cam;
        self.batch.clear();
        sample_frame_pixels(frame, &self.camera, p.border_px, p.rays, 0, rng, &mut self.batch);
        result.initial_loss = self.render_loss(model, &init, PassMode::Evaluate)?;
        let smoothed = self.smooth_for_frame_to_frame(frame, solver);
        let smooth = smoothed.then_some(self.current.1.as_slice());
        sample_depth_points(
            frame,
            &self.camera,
            p.border_px,
            n_points,
            p.depth_max_m,
            noise,
            smooth,
            rng,
            &mut self.points,
        );
        let has_reference = self.reference.len() == self.reference_camera.num_pixels();
        let reference = match (smoothed && has_reference, reference_pose) {
            (true, Some(pose)) => ReferenceImage::new(&self.reference_camera, &self.reference, &pose),
            _ => None,
        };
        let gn = self.solver.refine(&*model, &self.points, init, solver, reference.as_ref())?;
        result.iterations = gn.evaluations;
        result.converged = gn.converged;
        if !gn.world_from_cam.is_finite() {
            result.refused_pose_steps += 1;
            return Ok(());
        }
        let loss = self.render_loss(model, &gn.world_from_cam, PassMode::Evaluate)?;
        if loss.is_finite() {
            result.world_from_cam = gn.world_from_cam;
            result.best_loss = loss;
        } else if result.initial_loss.is_finite() {
            result.skipped_iterations += 1;
            result.best_loss = result.initial_loss; // the guess is kept: only it was judged
        } else {
            result.skipped_iterations += 2;
        }
        Ok(())
    }

    /// With the frame-to-frame term on: smooths `frame` into `current` (its depth points take their
    /// smoothed intensities from it, and [`Tracker::remember_frame`] keeps it). False when the term is off.
    fn smooth_for_frame_to_frame(&mut self, frame: &Frame, solver: &GnParams) -> bool {
        let Some(passes) = self.frame_to_frame_passes.filter(|_| solver.frame_to_frame_weight > 0.0) else {
            return false;
        };
        crate::intensity::smoothed_intensity(frame, passes, &mut self.current.1, &mut self.scratch);
        self.current.0 = Some(frame.index);
        true
    }

    /// The paper's tracker: Adam steps on fresh random rays; the lowest-loss pose is kept.
    fn track_adam(
        &mut self,
        model: &mut dyn SceneModel,
        frame: &Frame,
        p: &TrackParams,
        adam: &PoseAdamParams,
        rng: &mut Rng,
        best: &mut TrackResult,
    ) -> Result<(), SlamError> {
        let mut opt = PoseAdam::new(best.world_from_cam);
        for it in 0..p.iters {
            let pose = opt.pose();
            self.batch.clear();
            sample_frame_pixels(frame, &self.camera, p.border_px, p.rays, 0, rng, &mut self.batch);
            let loss = self.render_loss(model, &pose, PassMode::Tracking)?;
            best.iterations += 1;
            if it == 0 {
                best.initial_loss = loss;
            }
            if !loss.is_finite() {
                best.skipped_iterations += 1;
                continue; // a bad pass: keep the best so far, do not step
            }
            if loss < best.best_loss {
                best.best_loss = loss;
                best.world_from_cam = pose;
            }
            if !opt.step(&self.grads[0], adam) {
                best.refused_pose_steps += 1;
            }
        }
        Ok(())
    }
}

/// Up to `n` pixels with valid depth (0 < z < `depth_max_m`) drawn uniformly from the image minus
/// `border_px`, back-projected into the camera frame with their noise σ(z). Draws stop after 4·n
/// tries, so a frame with little depth gives fewer points. `smooth` is the frame's smoothed
/// intensity for the frame-to-frame term (else a point's smoothed intensity is its own).
#[allow(clippy::too_many_arguments)]
pub fn sample_depth_points(
    frame: &Frame,
    camera: &PinholeCamera,
    border_px: u32,
    n: usize,
    depth_max_m: f64,
    noise: &DepthNoiseConfig,
    smooth: Option<&[f32]>,
    rng: &mut Rng,
    out: &mut Vec<DepthPoint>,
) {
    out.clear();
    let (w, h) = (frame.width, frame.height);
    let (b_x, b_y) = if 2 * border_px < w && 2 * border_px < h { (border_px, border_px) } else { (0, 0) };
    let (span_x, span_y) = ((w - 2 * b_x) as usize, (h - 2 * b_y) as usize);
    for _ in 0..4 * n {
        if out.len() == n {
            break;
        }
        let col = b_x + rng.below(span_x) as u32;
        let row = b_y + rng.below(span_y) as u32;
        let z = f64::from(frame.depth_m[(row * w + col) as usize]);
        if z > 0.0 && z < depth_max_m {
            let p_cam = camera.backproject(f64::from(col), f64::from(row), z);
            let rgb = frame.rgb[(row * w + col) as usize];
            let intensity = (f64::from(rgb[0]) + f64::from(rgb[1]) + f64::from(rgb[2])) / (3.0 * 255.0);
            let smooth_intensity = smooth.map_or(intensity, |img| f64::from(img[(row * w + col) as usize]));
            out.push(DepthPoint { p_cam, sigma_m: noise.sigma_m(z), intensity, smooth_intensity });
        }
    }
}

/// Why a frame was flagged.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum FrameFlag {
    /// The frame had (almost) no valid depth: the constant-velocity pose was kept, nothing mapped.
    NoDepth {
        /// Fraction of pixels with valid depth.
        valid_fraction: f64,
    },
    /// The best tracking loss jumped above `factor ×` the running mean of earlier frames.
    LossJump {
        /// This frame's best loss.
        loss: f64,
        /// The running mean it was compared with.
        running_mean: f64,
    },
    /// The estimated pose moved more than the allowed step since the previous frame.
    TrajectoryJump {
        /// Translation since the previous frame, metres.
        step_m: f64,
        /// Rotation since the previous frame, degrees.
        step_deg: f64,
    },
    /// No tracking pass produced a finite loss.
    NonFiniteLoss,
    /// A leading frame without valid depth, skipped before the map could start.
    SkippedBeforeStart,
    /// The frame has no ground-truth pose in `gt_poses` mode: not mapped.
    NoGroundTruth,
    /// Less than half of the frame's valid depth points lie inside the scene box (docs/model.md §Scene
    /// box): the field has nothing there, so the camera is leaving what the map can hold. Informational:
    /// the frame was tracked and mapped as usual.
    OutsideSceneBox {
        /// Share of the frame's valid depth points inside the box, under the final pose.
        inside_fraction: f64,
    },
}

/// Loss-jump and trajectory-jump detection over the stream of tracked frames.
#[derive(Clone, Debug)]
pub struct FailureDetector {
    running_mean: Option<f64>,
    frames_seen: u32,
    factor: f64,
    alpha: f64,
    max_step_m: f64,
    max_step_rad: f64,
}

/// The failure detector's memory of the stream: the running mean of best losses and how many
/// finite losses entered it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DetectorState {
    /// Running mean (EMA) of best tracking losses; absent before the first finite loss.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub running_mean: Option<f64>,
    /// Finite losses seen.
    pub frames_seen: u32,
}

/// Tracked frames before loss jumps are judged (the running mean needs a few samples).
const LOSS_WARMUP_FRAMES: u32 = 3;

impl FailureDetector {
    /// A detector with the given thresholds.
    pub fn new(factor: f64, alpha: f64, max_step_m: f64, max_step_deg: f64) -> Self {
        Self { running_mean: None, frames_seen: 0, factor, alpha, max_step_m, max_step_rad: max_step_deg.to_radians() }
    }

    /// The running mean of accepted best losses.
    pub fn running_mean(&self) -> Option<f64> {
        self.running_mean
    }

    /// What the detector has learnt from the stream so far (for a resumed run).
    pub fn state(&self) -> DetectorState {
        DetectorState { running_mean: self.running_mean, frames_seen: self.frames_seen }
    }

    /// Continues from a saved [`DetectorState`].
    pub fn restore(&mut self, state: &DetectorState) {
        self.running_mean = state.running_mean;
        self.frames_seen = state.frames_seen;
    }

    /// Judges one tracked frame. Every finite loss enters the running mean, flagged or not, so a
    /// lasting change of loss level (a harder part of the scene) is flagged once, not forever.
    pub fn check(&mut self, best_loss: f64, prev: &Se3, pose: &Se3, flags: &mut Vec<FrameFlag>) {
        let step = prev.inverse() * *pose;
        let (step_m, step_rad) = (step.translation.norm(), step.rotation.angle());
        if step_m > self.max_step_m || step_rad > self.max_step_rad {
            flags.push(FrameFlag::TrajectoryJump { step_m, step_deg: step_rad.to_degrees() });
        }
        if !best_loss.is_finite() {
            flags.push(FrameFlag::NonFiniteLoss);
        } else if let Some(mean) = self.running_mean
            && self.frames_seen >= LOSS_WARMUP_FRAMES
            && best_loss > self.factor * mean
        {
            flags.push(FrameFlag::LossJump { loss: best_loss, running_mean: mean });
        }
        if best_loss.is_finite() {
            self.frames_seen += 1;
            self.running_mean = Some(match self.running_mean {
                None => best_loss,
                Some(m) => (1.0 - self.alpha) * m + self.alpha * best_loss,
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::PassLoss;
    use s3slam_math::{So3, Vec3};
    use std::path::Path;

    /// A model whose loss is ½‖log(T_target⁻¹·T)‖² plus a per-pixel constant, with the exact
    /// right-perturbation gradient by central differences: it checks the tracking loop, not a field.
    struct PoseWell {
        target: Se3,
        passes: usize,
        /// Passes (0-based) whose loss is NaN.
        nan_loss: Vec<usize>,
        /// Passes whose gradient is NaN (loss finite).
        nan_grad: Vec<usize>,
    }

    impl PoseWell {
        fn new(target: Se3) -> Self {
            Self { target, passes: 0, nan_loss: vec![], nan_grad: vec![] }
        }
    }

    use crate::test_support::{grad_right_fd, not_modelled, pose_well as well, scene_query_without_geometry};

    scene_query_without_geometry!(PoseWell);

    impl SceneModel for PoseWell {
        fn forward_backward(
            &mut self,
            rays: &RayBatch,
            poses: &[Se3],
            mode: PassMode,
            grads: &mut [Tangent6],
            slot_loss: &mut [SlotLoss],
        ) -> Result<PassLoss, SlamError> {
            assert!(matches!(mode, PassMode::Tracking | PassMode::Evaluate), "{mode:?}");
            assert_eq!(slot_loss.len(), 1);
            assert!(!rays.is_empty());
            let pass = self.passes;
            self.passes += 1;
            let t = poses[0];
            if mode == PassMode::Evaluate {
                // No gradient, as in the real model: a step taken after this pass would not move.
                let total = if self.nan_loss.contains(&pass) { f64::NAN } else { well(&t, &self.target) };
                return Ok(PassLoss { total, ..PassLoss::default() });
            }
            grads[0] = grad_right_fd(&t, &self.target);
            if self.nan_grad.contains(&pass) {
                grads[0][2] = f64::NAN;
            }
            let total = if self.nan_loss.contains(&pass) { f64::NAN } else { well(&t, &self.target) };
            Ok(PassLoss { total, ..PassLoss::default() })
        }
        fn step_field(&mut self) -> Result<bool, SlamError> {
            Ok(true) // no field: nothing to step
        }
        fn save_checkpoint(&self, _: &Path) -> Result<(), SlamError> {
            Err(not_modelled("PoseWell", "checkpoint"))
        }
        fn resume_counter(&self) -> u64 {
            self.passes as u64
        }
        fn restore(&mut self, _: &Path, _: u64) -> Result<(), SlamError> {
            Err(not_modelled("PoseWell", "checkpoint"))
        }
        fn freeze(&mut self) {}

        fn thaw(&mut self) {}
    }

    fn adam_params(iters: u32, lr: f64) -> TrackParams {
        TrackParams {
            iters,
            rays: 16,
            border_px: 20,
            depth_max_m: 10.0,
            method: TrackMethod::Adam(PoseAdamParams::new(lr, lr)),
        }
    }

    fn camera() -> PinholeCamera {
        PinholeCamera { width: 64, height: 48, fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5 }
    }

    fn frame() -> Frame {
        Frame {
            index: 0,
            timestamp: 0.0,
            width: 64,
            height: 48,
            rgb: vec![[0, 0, 0]; 64 * 48],
            depth_m: vec![1.0; 64 * 48],
            world_from_cam_gt: None,
        }
    }

    #[test]
    fn constant_velocity_repeats_the_last_motion() {
        let step = Se3::new(So3::exp(&Vec3::new(0.0, 0.1, 0.0)), Vec3::new(0.1, 0.0, 0.02));
        let t0 = Se3::new(So3::exp(&Vec3::new(0.2, 0.0, 0.1)), Vec3::new(1.0, 2.0, 3.0));
        let t1 = t0 * step;
        let pred = constant_velocity(&t0, &t1);
        let expected = t1 * step;
        assert!((pred.translation - expected.translation).norm() < 1e-12);
        assert!((pred.rotation.matrix() - expected.rotation.matrix()).norm() < 1e-12);
    }

    #[test]
    fn constant_velocity_stays_a_rotation_over_a_long_sequence() {
        // A start pose whose matrix is off SO(3) by 1e-4, as 7-Scenes pose files are: without the
        // projection the error grew ~2.4x per frame (a 2 % scale error after 7 frames).
        let rot = So3::exp(&Vec3::new(0.2, -0.3, 0.1));
        let off = So3::from_matrix_unchecked(&(*rot.matrix() * (1.0 + 1e-4)));
        let step = Se3::new(So3::exp(&Vec3::new(0.001, 0.002, -0.001)), Vec3::new(0.002, 0.0, 0.001));
        let t0 = Se3::new(off, Vec3::new(0.5, 0.1, 0.3));
        let (mut a, mut b) = (t0, t0 * step);
        for _ in 0..300 {
            let c = constant_velocity(&a, &b);
            (a, b) = (b, c);
            let r = *b.rotation.matrix();
            assert!((r.transpose() * r - s3slam_math::Mat3::identity()).abs().max() < 1e-12);
        }
    }

    #[test]
    fn tracking_descends_and_keeps_the_best_pose() {
        let target = Se3::new(So3::exp(&Vec3::new(0.01, 0.02, -0.01)), Vec3::new(0.02, -0.01, 0.015));
        let mut model = PoseWell::new(target);
        let p = adam_params(30, 0.002);
        let r =
            Tracker::new(camera()).track(&mut model, &frame(), Se3::identity(), None, &p, &mut Rng::new(0)).unwrap();
        assert_eq!(model.passes, 30);
        assert_eq!((r.skipped_iterations, r.refused_pose_steps), (0, 0));
        assert!(r.best_loss < 0.2 * r.initial_loss, "{} -> {}", r.initial_loss, r.best_loss);
        assert!((well(&r.world_from_cam, &target) - r.best_loss).abs() < 1e-15, "best pose matches best loss");
    }

    #[test]
    fn non_finite_passes_are_rejected_and_the_best_good_pose_kept() {
        let target = Se3::new(So3::exp(&Vec3::new(0.01, 0.02, -0.01)), Vec3::new(0.02, -0.01, 0.015));
        let p = adam_params(12, 0.002);
        // Every pass NaN: nothing moves, the guess is kept with an infinite loss (flagged upstream).
        let mut model = PoseWell::new(target);
        model.nan_loss = (0..12).collect();
        let r =
            Tracker::new(camera()).track(&mut model, &frame(), Se3::identity(), None, &p, &mut Rng::new(0)).unwrap();
        assert_eq!(r.world_from_cam, Se3::identity());
        assert!(r.best_loss.is_infinite() && r.initial_loss.is_nan());
        assert_eq!((r.skipped_iterations, r.refused_pose_steps), (12, 0));
        // Some NaN losses and NaN gradients: those steps are skipped, the others descend, and the
        // kept pose is the best of the finite passes (never one whose loss was NaN).
        let mut model = PoseWell::new(target);
        model.nan_loss = vec![3, 4, 9];
        model.nan_grad = vec![0, 5];
        let r =
            Tracker::new(camera()).track(&mut model, &frame(), Se3::identity(), None, &p, &mut Rng::new(0)).unwrap();
        assert_eq!((r.skipped_iterations, r.refused_pose_steps), (3, 2), "NaN losses skip, NaN gradients refuse");
        assert!(r.best_loss.is_finite() && r.best_loss < r.initial_loss, "{} -> {}", r.initial_loss, r.best_loss);
        assert!(r.world_from_cam.is_finite());
        assert!((well(&r.world_from_cam, &target) - r.best_loss).abs() < 1e-15);
    }

    #[test]
    fn zero_iterations_keep_the_initial_guess() {
        let mut model = PoseWell::new(Se3::identity());
        let init = Se3::new(So3::identity(), Vec3::new(0.3, 0.0, 0.0));
        let p = adam_params(0, 0.01);
        let r = Tracker::new(camera()).track(&mut model, &frame(), init, None, &p, &mut Rng::new(0)).unwrap();
        assert_eq!(r.world_from_cam, init);
        assert!(r.best_loss.is_infinite());
    }

    #[test]
    fn detector_flags_loss_and_pose_jumps_only() {
        let mut d = FailureDetector::new(5.0, 0.1, 0.5, 30.0);
        let mut flags = Vec::new();
        let id = Se3::identity();
        for _ in 0..5 {
            d.check(1.0, &id, &id, &mut flags);
        }
        assert!(flags.is_empty());
        d.check(4.9, &id, &id, &mut flags);
        assert!(flags.is_empty(), "below 5× the running mean");
        let mean = d.running_mean().unwrap();
        d.check(5.1 * mean, &id, &id, &mut flags);
        assert!(matches!(flags[..], [FrameFlag::LossJump { .. }]), "{flags:?}");
        assert!((d.running_mean().unwrap() - (0.9 * mean + 0.1 * 5.1 * mean)).abs() < 1e-12);
        flags.clear();
        let moved = Se3::new(So3::identity(), Vec3::new(0.6, 0.0, 0.0));
        d.check(1.0, &id, &moved, &mut flags);
        assert!(matches!(flags[..], [FrameFlag::TrajectoryJump { step_m, .. }] if (step_m - 0.6).abs() < 1e-12));
        flags.clear();
        let turned = Se3::new(So3::exp(&Vec3::new(0.0, 0.6, 0.0)), Vec3::zeros());
        d.check(1.0, &id, &turned, &mut flags);
        assert!(matches!(flags[..], [FrameFlag::TrajectoryJump { .. }]), "34° > 30°");
        flags.clear();
        d.check(f64::NAN, &id, &id, &mut flags);
        assert_eq!(flags, vec![FrameFlag::NonFiniteLoss]);
    }
}

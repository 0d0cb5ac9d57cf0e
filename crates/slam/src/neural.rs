//! The scene model behind [`SceneModel`]: a field driven by the renderer's fused batch kernel
//! (docs/model.md §Sampling and rendering, §Losses). Tracking runs the kernel in its pose-only mode (no
//! parameter-gradient work, docs/model.md §Tracking); mapping accumulates field and pose gradients, then
//! steps the field. The S3-SLAM model is [`NeuralModel`]: the sparse tri-plane field
//! (docs/model.md §Encoding, §Decoders) with lazy Adam (paper appendix A; docs/model.md §Optimisation). The
//! same glue runs the renderer's analytic sphere field, which tests use to check tracking against a known
//! scene.

use crate::model::{PassLoss, PassMode, SceneModel, SlotLoss};
use crate::sampler::RayBatchBuf;
use crate::{SlamConfig, SlamError};
use s3slam_field::{Field, FieldGrads, FieldOptimizer};
use s3slam_math::{Aabb, PinholeCamera, Rng, Se3, Tangent6};
use s3slam_render::{AnalyticField, BatchKernel, Mode, RayBatch, RenderConfig, RenderError, RenderField};
use std::path::Path;
use std::time::Instant;

/// What the kernel glue needs from a field beyond [`RenderField`]: its optimiser, checkpoint and
/// batch queries.
pub trait FieldBackend: RenderField<f32, Scratch: Sync, Grads: Sync> + Send + Sized {
    /// Optimiser state.
    type Optimizer: Send + Sync;
    /// A fresh optimiser.
    fn new_optimizer(&self) -> Self::Optimizer;
    /// One step from `grads`; false (nothing changed) when a gradient is not finite.
    fn step(&mut self, opt: &mut Self::Optimizer, grads: &Self::Grads) -> Result<bool, SlamError>;
    /// Zeroes `grads`.
    fn clear_grads(grads: &mut Self::Grads);
    /// Trainable parameters.
    fn param_count(&self) -> usize;
    /// Their bytes.
    fn param_bytes(&self) -> usize;
    /// Writes a checkpoint.
    fn save(&self, opt: &Self::Optimizer, path: &Path) -> Result<(), SlamError>;
    /// Replaces the parameters and optimiser state with a checkpoint's (same config and box).
    fn load(&mut self, opt: &mut Self::Optimizer, path: &Path) -> Result<(), SlamError>;
    /// Bytes of the optimiser state and of the gradient buffers.
    fn state_bytes(_opt: &Self::Optimizer, _grads: &Self::Grads) -> (usize, usize) {
        (0, 0)
    }
    /// SDF in units of tr at world points.
    fn sdf_batch(&self, points_world: &[[f32; 3]], out: &mut [f32]) -> Result<(), SlamError>;
    /// Colour at world points.
    fn rgb_batch(&self, points_world: &[[f32; 3]], out: &mut [[f32; 3]]) -> Result<(), SlamError>;
}

impl FieldBackend for Field {
    type Optimizer = FieldOptimizer;
    fn new_optimizer(&self) -> FieldOptimizer {
        FieldOptimizer::new(self)
    }
    fn step(&mut self, opt: &mut FieldOptimizer, grads: &FieldGrads) -> Result<bool, SlamError> {
        match opt.step(self, grads) {
            Ok(()) => Ok(true),
            Err(s3slam_field::FieldError::NonFiniteGradient) => Ok(false),
            Err(e) => Err(SlamError::model("field optimiser", e)),
        }
    }
    fn clear_grads(grads: &mut FieldGrads) {
        grads.clear();
    }
    fn param_count(&self) -> usize {
        Field::param_count(self)
    }
    fn param_bytes(&self) -> usize {
        Field::param_bytes(self)
    }
    fn save(&self, opt: &FieldOptimizer, path: &Path) -> Result<(), SlamError> {
        s3slam_field::save_checkpoint(path, self, Some(opt)).map_err(|e| SlamError::model("checkpoint", e))
    }
    fn load(&mut self, opt: &mut FieldOptimizer, path: &Path) -> Result<(), SlamError> {
        let ck = s3slam_field::load_checkpoint(path, Some(self.config())).map_err(|e| SlamError::model("resume", e))?;
        if ck.field.scene_box() != self.scene_box() {
            return Err(SlamError::Model {
                stage: "resume",
                msg: format!("{}: the checkpoint's scene box differs from this run's", path.display()),
            });
        }
        let Some(saved_opt) = ck.optimizer else {
            return Err(SlamError::Model {
                stage: "resume",
                msg: format!("{}: the checkpoint holds no optimiser state", path.display()),
            });
        };
        *self = ck.field;
        *opt = saved_opt;
        Ok(())
    }
    fn state_bytes(opt: &FieldOptimizer, grads: &FieldGrads) -> (usize, usize) {
        (opt.memory_bytes(), grads.allocated_bytes())
    }
    fn sdf_batch(&self, points_world: &[[f32; 3]], out: &mut [f32]) -> Result<(), SlamError> {
        self.query_sdf_batch(points_world, out).map_err(|e| SlamError::model("SDF query", e))
    }
    fn rgb_batch(&self, points_world: &[[f32; 3]], out: &mut [[f32; 3]]) -> Result<(), SlamError> {
        self.query_rgb_batch(points_world, out).map_err(|e| SlamError::model("colour query", e))
    }
}

/// The analytic sphere field is frozen: it has no optimiser and writes no checkpoint.
impl FieldBackend for AnalyticField {
    type Optimizer = ();
    fn new_optimizer(&self) {}
    fn step(&mut self, _: &mut (), _: &Self::Grads) -> Result<bool, SlamError> {
        Ok(true)
    }
    fn clear_grads(grads: &mut Self::Grads) {
        grads.fill(0.0);
    }
    fn param_count(&self) -> usize {
        self.params.len()
    }
    fn param_bytes(&self) -> usize {
        self.params.len() * size_of::<f64>()
    }
    fn save(&self, _: &(), path: &Path) -> Result<(), SlamError> {
        std::fs::write(path, format!("analytic field {:?}\n", self.params)).map_err(|e| SlamError::os(path, e))
    }
    fn load(&mut self, _: &mut (), _: &Path) -> Result<(), SlamError> {
        Ok(()) // frozen: nothing to restore
    }
    fn sdf_batch(&self, points_world: &[[f32; 3]], out: &mut [f32]) -> Result<(), SlamError> {
        let mut samples = s3slam_render::FieldSamples::default();
        samples.resize(points_world.len());
        let mut scratch = RenderField::<f32>::new_scratch(self);
        RenderField::<f32>::forward(self, points_world, &mut scratch, s3slam_render::GradNeeds::NONE, &mut samples)
            .map_err(|e| SlamError::model("SDF query", e))?;
        out.copy_from_slice(&samples.sdf);
        Ok(())
    }
    fn rgb_batch(&self, points_world: &[[f32; 3]], out: &mut [[f32; 3]]) -> Result<(), SlamError> {
        let mut samples = s3slam_render::FieldSamples::default();
        samples.resize(points_world.len());
        let mut scratch = RenderField::<f32>::new_scratch(self);
        RenderField::<f32>::forward(self, points_world, &mut scratch, s3slam_render::GradNeeds::NONE, &mut samples)
            .map_err(|e| SlamError::model("colour query", e))?;
        out.copy_from_slice(&samples.rgb);
        Ok(())
    }
}

/// Field + kernel + optimiser, with reusable batch and gradient buffers.
pub struct KernelModel<F: FieldBackend> {
    field: F,
    kernel: BatchKernel<f32, F>,
    optimizer: F::Optimizer,
    grads: F::Grads,
    cam: PinholeCamera,
    trunc_m: f64,
    batch: RayBatch,
    pose_grads: Vec<[f64; 6]>,
    rng: Rng,
    passes: u64,
    optimizer_s: f64,
}

/// The S3-SLAM scene model: the sparse tri-plane field.
pub type NeuralModel = KernelModel<Field>;

impl NeuralModel {
    /// A fresh field over `scene_box` for `cam`, configured and seeded by `cfg`.
    pub fn new(cfg: &SlamConfig, scene_box: &Aabb, cam: &PinholeCamera) -> Result<Self, SlamError> {
        let field = Field::new(cfg.field.clone(), *scene_box, cfg.seed).map_err(|e| SlamError::model("field", e))?;
        KernelModel::with_field(field, cfg.render, cam, cfg.seed)
    }

    /// [`NeuralModel::new`], boxed for the pipeline's model factory.
    pub fn boxed(cfg: &SlamConfig, scene_box: &Aabb, cam: &PinholeCamera) -> Result<Box<dyn SceneModel>, SlamError> {
        Ok(Box::new(Self::new(cfg, scene_box, cam)?))
    }
}

impl<F: FieldBackend> KernelModel<F> {
    /// Wraps `field` with a kernel for `render` and camera `cam`; `seed` drives the ray samples.
    pub fn with_field(field: F, render: RenderConfig, cam: &PinholeCamera, seed: u64) -> Result<Self, SlamError> {
        let kernel = BatchKernel::new(render).map_err(|e| SlamError::model("renderer", e))?;
        let optimizer = field.new_optimizer();
        let grads = field.new_grads();
        Ok(Self {
            field,
            kernel,
            optimizer,
            grads,
            cam: *cam,
            trunc_m: render.trunc_m,
            batch: RayBatch::default(),
            pose_grads: Vec::new(),
            rng: Rng::new(seed).fork(0x5A3F),
            passes: 0,
            optimizer_s: 0.0,
        })
    }

    /// Replaces the renderer settings (loss weights, samples, β) for the following passes; the
    /// field and its optimiser are kept. Used to track with other loss weights than mapping.
    pub fn set_render_config(&mut self, render: RenderConfig) -> Result<(), SlamError> {
        self.kernel = BatchKernel::new(render).map_err(|e| SlamError::model("renderer", e))?;
        self.trunc_m = render.trunc_m;
        Ok(())
    }

    /// The renderer settings in use.
    pub fn render_config(&self) -> &RenderConfig {
        self.kernel.config()
    }

    /// The field.
    pub fn field(&self) -> &F {
        &self.field
    }

    fn fill_batch(&mut self, rays: &RayBatchBuf) {
        self.batch.clear();
        let (fx, fy, cx, cy) = (self.cam.fx, self.cam.fy, self.cam.cx, self.cam.cy);
        for i in 0..rays.len() {
            let [u, v] = rays.pixel[i];
            let dir = [((u as f64 - cx) / fx) as f32, ((v as f64 - cy) / fy) as f32, 1.0];
            self.batch.push(dir, rays.depth_m[i], rays.rgb[i], rays.pose_slot[i]);
        }
    }
}

impl<F: FieldBackend> SceneModel for KernelModel<F> {
    fn forward_backward(
        &mut self,
        rays: &RayBatchBuf,
        world_from_cam: &[Se3],
        mode: PassMode,
        pose_grads: &mut [Tangent6],
        slot_losses: &mut [SlotLoss],
    ) -> Result<PassLoss, SlamError> {
        self.fill_batch(rays);
        self.pose_grads.clear();
        self.pose_grads.resize(world_from_cam.len(), [0.0; 6]);
        let rng = self.rng.fork(self.passes);
        self.passes += 1;
        let (stage, report) = match mode {
            PassMode::Tracking => {
                let m = Mode::Tracking { pose_grads: &mut self.pose_grads };
                ("tracking pass", self.kernel.run(&self.field, &self.batch, world_from_cam, &rng, m))
            }
            PassMode::Mapping => {
                let m = Mode::Mapping { field_grads: &mut self.grads, pose_grads: Some(&mut self.pose_grads) };
                ("mapping pass", self.kernel.run(&self.field, &self.batch, world_from_cam, &rng, m))
            }
        };
        let report = match report {
            Ok(r) => r,
            // A non-finite loss is reported to the caller as such (it skips the step), not as an error.
            Err(RenderError::NonFiniteLoss { .. }) => {
                F::clear_grads(&mut self.grads);
                return Ok(PassLoss { total: f64::NAN, ..PassLoss::default() });
            }
            Err(e) => return Err(SlamError::model(stage, e)),
        };
        for (out, g) in pose_grads.iter_mut().zip(&self.pose_grads) {
            *out = Tangent6::from_row_slice(g);
        }
        for (out, pl) in slot_losses.iter_mut().zip(self.kernel.pose_losses()) {
            *out = SlotLoss { loss_sum: pl.loss_sum, rays: pl.rays };
        }
        let w = self.kernel.config().loss_weights;
        Ok(PassLoss {
            total: report.total,
            color: w.color * report.color,
            depth: w.depth * report.depth,
            sdf: w.sdf * report.sdf,
            free_space: w.free_space * report.free_space,
        })
    }

    fn step_field(&mut self) -> Result<bool, SlamError> {
        let t = Instant::now();
        let applied = self.field.step(&mut self.optimizer, &self.grads)?;
        F::clear_grads(&mut self.grads);
        self.optimizer_s += t.elapsed().as_secs_f64();
        Ok(applied)
    }

    fn memory_bytes(&self) -> Vec<(&'static str, usize)> {
        let (optimizer, grads) = F::state_bytes(&self.optimizer, &self.grads);
        let b = &self.batch;
        let batch = (b.dir_cam.capacity() + b.rgb.capacity()) * size_of::<[f32; 3]>()
            + (b.depth_m.capacity() + b.pose_index.capacity()) * size_of::<f32>()
            + self.pose_grads.capacity() * size_of::<[f64; 6]>();
        vec![("optimizer_state", optimizer), ("gradient_buffers", grads), ("kernel_batch", batch)]
    }

    fn resume_counter(&self) -> u64 {
        self.passes
    }

    fn restore(&mut self, checkpoint: &Path, counter: u64) -> Result<(), SlamError> {
        self.field.load(&mut self.optimizer, checkpoint)?;
        F::clear_grads(&mut self.grads);
        self.passes = counter;
        Ok(())
    }

    fn param_count(&self) -> usize {
        self.field.param_count()
    }

    fn param_bytes(&self) -> usize {
        self.field.param_bytes()
    }

    fn save_checkpoint(&self, path: &Path) -> Result<(), SlamError> {
        self.field.save(&self.optimizer, path)
    }

    fn render_view(
        &self,
        camera: &PinholeCamera,
        world_from_cam: &Se3,
    ) -> Result<Option<s3slam_render::RenderedView>, SlamError> {
        let cfg = s3slam_render::ImageRenderConfig::default();
        s3slam_render::render_image(&self.field, camera, world_from_cam, self.kernel.config(), &cfg)
            .map(Some)
            .map_err(|e| SlamError::model("live view render", e))
    }

    fn query_sdf_m(&self, points_world: &[[f32; 3]], out: &mut [f32]) -> Result<(), SlamError> {
        self.field.sdf_batch(points_world, out)?;
        let tr = self.trunc_m as f32;
        out.iter_mut().for_each(|s| *s *= tr);
        Ok(())
    }

    fn query_rgb(&self, points_world: &[[f32; 3]], out: &mut [[f32; 3]]) -> Result<(), SlamError> {
        self.field.rgb_batch(points_world, out)
    }

    fn phase_times_s(&self) -> Vec<(&'static str, f64)> {
        let t = self.kernel.times();
        vec![
            ("kernel_wall_s", t.wall.as_secs_f64()),
            ("kernel_sampling_cpu_s", t.sampling.as_secs_f64()),
            ("kernel_field_forward_cpu_s", t.field_forward.as_secs_f64()),
            ("kernel_render_loss_cpu_s", t.render_loss.as_secs_f64()),
            ("kernel_field_backward_cpu_s", t.field_backward.as_secs_f64()),
            ("optimizer_s", self.optimizer_s),
        ]
    }
}

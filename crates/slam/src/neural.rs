//! The S3-SLAM scene model behind [`SceneModel`]: the sparse tri-plane field (DESIGN §4.2–§4.3) driven
//! by the renderer's fused batch kernel (DESIGN §4.4–§4.5), with lazy Adam on the field (DESIGN §4.6).
//! Tracking runs the kernel in its pose-only mode (no parameter-gradient work, DESIGN §4.7); mapping
//! accumulates field and pose gradients, then steps the field.

use crate::model::{PassLoss, PassMode, SceneModel, SlotLoss};
use crate::sampler::RayBatchBuf;
use crate::{SlamConfig, SlamError};
use s3slam_field::{Field, FieldGrads, FieldOptimizer};
use s3slam_math::{Aabb, PinholeCamera, Rng, Se3, Tangent6};
use s3slam_render::{BatchKernel, Mode, RayBatch, RenderError};
use std::path::Path;
use std::time::Instant;

/// Field + kernel + optimiser, with reusable batch and gradient buffers.
pub struct NeuralModel {
    field: Field,
    kernel: BatchKernel<f32, Field>,
    optimizer: FieldOptimizer,
    grads: FieldGrads,
    cam: PinholeCamera,
    trunc_m: f64,
    batch: RayBatch,
    pose_grads: Vec<[f64; 6]>,
    rng: Rng,
    passes: u64,
    optimizer_s: f64,
}

impl NeuralModel {
    /// A fresh field over `scene_box` for `cam`, configured and seeded by `cfg`.
    pub fn new(cfg: &SlamConfig, scene_box: &Aabb, cam: &PinholeCamera) -> Result<Self, SlamError> {
        let field = Field::new(cfg.field.clone(), *scene_box, cfg.seed).map_err(|e| SlamError::model("field", e))?;
        let kernel = BatchKernel::new(cfg.render).map_err(|e| SlamError::model("renderer", e))?;
        let optimizer = FieldOptimizer::new(&field);
        let grads = FieldGrads::new(&field);
        Ok(Self {
            field,
            kernel,
            optimizer,
            grads,
            cam: *cam,
            trunc_m: cfg.render.trunc_m,
            batch: RayBatch::default(),
            pose_grads: Vec::new(),
            rng: Rng::new(cfg.seed).fork(0x5A3F),
            passes: 0,
            optimizer_s: 0.0,
        })
    }

    /// [`NeuralModel::new`], boxed for the pipeline's model factory.
    pub fn boxed(cfg: &SlamConfig, scene_box: &Aabb, cam: &PinholeCamera) -> Result<Box<dyn SceneModel>, SlamError> {
        Ok(Box::new(Self::new(cfg, scene_box, cam)?))
    }

    /// The field.
    pub fn field(&self) -> &Field {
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

impl SceneModel for NeuralModel {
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
                self.grads.clear();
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

    fn step_field(&mut self) -> Result<(), SlamError> {
        let t = Instant::now();
        self.optimizer.step(&mut self.field, &self.grads).map_err(|e| SlamError::model("field optimiser", e))?;
        self.grads.clear();
        self.optimizer_s += t.elapsed().as_secs_f64();
        Ok(())
    }

    fn param_count(&self) -> usize {
        self.field.param_count()
    }

    fn param_bytes(&self) -> usize {
        self.field.param_bytes()
    }

    fn save_checkpoint(&self, path: &Path) -> Result<(), SlamError> {
        s3slam_field::save_checkpoint(path, &self.field, Some(&self.optimizer)).map_err(|e| SlamError::model("checkpoint", e))
    }

    fn query_sdf_m(&self, points_world: &[[f32; 3]], out: &mut [f32]) -> Result<(), SlamError> {
        self.field.query_sdf_batch(points_world, out).map_err(|e| SlamError::model("SDF query", e))?;
        let tr = self.trunc_m as f32;
        out.iter_mut().for_each(|s| *s *= tr);
        Ok(())
    }

    fn query_rgb(&self, points_world: &[[f32; 3]], out: &mut [[f32; 3]]) -> Result<(), SlamError> {
        self.field.query_rgb_batch(points_world, out).map_err(|e| SlamError::model("colour query", e))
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

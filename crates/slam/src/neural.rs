//! The scene model behind [`SceneModel`]: a field driven by the renderer's fused batch kernel
//! (paper eq. (4)–(5); docs/model.md). Tracking runs the kernel in its pose-only mode (no
//! parameter-gradient work); mapping accumulates field and pose gradients, then steps the field.
//! The S3-SLAM model is [`NeuralModel`]: the sparse tri-plane field (paper §4.1) with lazy Adam.
//! The same glue runs the renderer's analytic sphere field, which tests use to check tracking
//! against a known scene.
//!
//! The model seam is [`SceneQuery`] / [`SceneModel`] (crate::model). [`FieldBackend`] is not a
//! second seam: it is the one internal trait by which [`KernelModel`] is generic over its field,
//! the part of a field the kernel's [`RenderField`] does not cover (optimiser, checkpoint, point
//! queries). It stays because two fields plug in (the tri-plane field and the analytic sphere);
//! everything the pipeline calls goes through [`SceneModel`].

use crate::model::{PassLoss, PassMode, PointSample, SceneModel, SceneQuery, SlotLoss};
use crate::{SlamConfig, SlamError};
use rayon::prelude::*;
use s3slam_field::{Field, FieldGrads, FieldOptimizer};
use s3slam_math::{Aabb, PinholeCamera, Rng, Se3, Tangent6};
use s3slam_render::{
    AnalyticField, BatchKernel, FieldSamples, GradNeeds, Mode, RayBatch, RenderConfig, RenderError, RenderField,
    RenderedView,
};
use std::path::Path;
use std::time::Instant;

/// What [`KernelModel`] needs from a field beyond [`RenderField`]: its optimiser, checkpoint and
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
    /// Those a checkpoint stores (all of them unless the model is sparse).
    fn stored_param_count(&self) -> usize {
        self.param_count()
    }
    /// Writes a checkpoint, with the optimiser state when there is one (not for a frozen model).
    fn save(&self, opt: Option<&Self::Optimizer>, path: &Path) -> Result<(), SlamError>;
    /// Replaces the parameters, and the optimiser state when `opt` is given, with a checkpoint's
    /// (same config and box).
    fn load(&mut self, opt: Option<&mut Self::Optimizer>, path: &Path) -> Result<(), SlamError>;
    /// Bytes of the optimiser state and of the gradient buffers.
    fn state_bytes(opt: &Self::Optimizer, grads: &Self::Grads) -> (usize, usize);
    /// SDF in units of tr at world points.
    fn sdf_batch(&self, points_world: &[[f32; 3]], out: &mut [f32]) -> Result<(), SlamError>;
    /// Colour at world points.
    fn rgb_batch(&self, points_world: &[[f32; 3]], out: &mut [[f32; 3]]) -> Result<(), SlamError>;
    /// Lets a field that will only be queried from now on hold less memory (values unchanged); by
    /// default nothing.
    fn compact(&mut self) {}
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
    fn stored_param_count(&self) -> usize {
        Field::stored_param_count(self)
    }
    fn save(&self, opt: Option<&FieldOptimizer>, path: &Path) -> Result<(), SlamError> {
        s3slam_field::save_checkpoint(path, self, opt).map_err(|e| SlamError::model("checkpoint", e))
    }
    fn load(&mut self, opt: Option<&mut FieldOptimizer>, path: &Path) -> Result<(), SlamError> {
        let ck = s3slam_field::load_checkpoint(path, Some(self.config())).map_err(|e| SlamError::model("resume", e))?;
        if ck.field.scene_box() != self.scene_box() {
            let msg = format!("{}: the checkpoint's scene box differs from this run's", path.display());
            return Err(SlamError::model("resume", msg));
        }
        if let Some(opt) = opt {
            let Some(saved_opt) = ck.optimizer else {
                let msg = format!("{}: the checkpoint holds no optimiser state", path.display());
                return Err(SlamError::model("resume", msg));
            };
            *opt = saved_opt;
        }
        *self = ck.field;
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
    fn compact(&mut self) {
        self.compact_tables();
    }
}

/// The analytic sphere field is frozen: it has no optimiser, and its checkpoint is its parameter
/// list as text (nothing to restore).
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
    fn save(&self, _: Option<&()>, path: &Path) -> Result<(), SlamError> {
        std::fs::write(path, format!("analytic field {:?}\n", self.params)).map_err(|e| SlamError::os(path, e))
    }
    fn load(&mut self, _: Option<&mut ()>, _: &Path) -> Result<(), SlamError> {
        Ok(()) // frozen: nothing to restore
    }
    fn state_bytes(_: &(), grads: &Self::Grads) -> (usize, usize) {
        (0, size_of_val(grads))
    }
    fn sdf_batch(&self, points_world: &[[f32; 3]], out: &mut [f32]) -> Result<(), SlamError> {
        check_query_len("SDF query", points_world.len(), out.len())?;
        out.iter_mut().zip(points_world).for_each(|(o, p)| *o = self.sdf_at(p));
        Ok(())
    }
    fn rgb_batch(&self, points_world: &[[f32; 3]], out: &mut [[f32; 3]]) -> Result<(), SlamError> {
        check_query_len("colour query", points_world.len(), out.len())?;
        out.iter_mut().zip(points_world).for_each(|(o, p)| *o = self.rgb_at(p));
        Ok(())
    }
}

/// A query's output must have one slot per point.
fn check_query_len(stage: &'static str, points: usize, out: usize) -> Result<(), SlamError> {
    if points == out {
        Ok(())
    } else {
        Err(SlamError::model(stage, format!("{points} points but room for {out} outputs")))
    }
}

/// Field + kernel + optimiser, with reusable batch and gradient buffers.
pub struct KernelModel<F: FieldBackend> {
    field: F,
    kernel: BatchKernel<f32, F>,
    /// The optimiser state and gradient accumulators; `None` once frozen.
    training: Option<(F::Optimizer, F::Grads)>,
    trunc_m: f64,
    pose_grads: Vec<[f64; 6]>,
    rng: Rng,
    passes: u64,
    optimizer_s: f64,
}

/// The S3-SLAM scene model: the sparse tri-plane field.
pub type NeuralModel = KernelModel<Field>;

impl NeuralModel {
    /// A fresh field over `scene_box`, configured and seeded by `cfg`. No camera: the ray batches
    /// carry their directions.
    pub fn new(cfg: &SlamConfig, scene_box: &Aabb) -> Result<Self, SlamError> {
        let field = Field::new(cfg.field.clone(), *scene_box, cfg.seed).map_err(|e| SlamError::model("field", e))?;
        KernelModel::with_field(field, cfg.render, cfg.seed)
    }

    /// [`NeuralModel::new`], boxed for the pipeline's model factory.
    pub fn boxed(cfg: &SlamConfig, scene_box: &Aabb) -> Result<Box<dyn SceneModel>, SlamError> {
        Ok(Box::new(Self::new(cfg, scene_box)?))
    }
}

impl<F: FieldBackend> KernelModel<F> {
    /// Wraps `field` with a kernel for `render`; `seed` drives the ray samples.
    pub fn with_field(field: F, render: RenderConfig, seed: u64) -> Result<Self, SlamError> {
        let mut model = Self::untrained(field, render, seed)?;
        model.training = Some((model.field.new_optimizer(), model.field.new_grads()));
        Ok(model)
    }

    /// Wraps `field` for queries only (meshing, rendering): no optimiser state or gradient buffers
    /// are allocated and the field is compacted ([`FieldBackend::compact`]), as after
    /// [`SceneModel::freeze`].
    pub fn frozen(mut field: F, render: RenderConfig, seed: u64) -> Result<Self, SlamError> {
        field.compact();
        Self::untrained(field, render, seed)
    }

    /// `field` with a kernel and no training state.
    fn untrained(field: F, render: RenderConfig, seed: u64) -> Result<Self, SlamError> {
        let kernel = BatchKernel::new(render).map_err(|e| SlamError::model("renderer", e))?;
        Ok(Self {
            field,
            kernel,
            training: None,
            trunc_m: render.trunc_m,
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
}

impl<F: FieldBackend> SceneModel for KernelModel<F> {
    fn forward_backward(
        &mut self,
        rays: &RayBatch,
        world_from_cam: &[Se3],
        mode: PassMode,
        pose_grads: &mut [Tangent6],
        slot_losses: &mut [SlotLoss],
    ) -> Result<PassLoss, SlamError> {
        self.pose_grads.clear();
        self.pose_grads.resize(world_from_cam.len(), [0.0; 6]);
        let rng = self.rng.fork(self.passes);
        self.passes += 1;
        let (stage, report) = match mode {
            PassMode::Evaluate => {
                ("evaluation pass", self.kernel.run(&self.field, rays, world_from_cam, &rng, Mode::LossOnly))
            }
            PassMode::Tracking => {
                let m = Mode::Tracking { pose_grads: &mut self.pose_grads };
                ("tracking pass", self.kernel.run(&self.field, rays, world_from_cam, &rng, m))
            }
            PassMode::Mapping | PassMode::MappingFieldOnly => {
                let Some((_, grads)) = self.training.as_mut() else {
                    return Err(SlamError::model("mapping pass", "the model is frozen (a retired submap's)"));
                };
                let pose_grads = (mode == PassMode::Mapping).then_some(&mut self.pose_grads[..]);
                let m = Mode::Mapping { field_grads: grads, pose_grads };
                ("mapping pass", self.kernel.run(&self.field, rays, world_from_cam, &rng, m))
            }
        };
        let report = match report {
            Ok(r) => r,
            // A non-finite loss is reported to the caller as such (it skips the step), not as an error.
            Err(RenderError::NonFiniteLoss { .. }) => {
                if let Some((_, grads)) = self.training.as_mut() {
                    F::clear_grads(grads);
                }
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
        let Some((optimizer, grads)) = self.training.as_mut() else {
            return Err(SlamError::model("field step", "the model is frozen (a retired submap's)"));
        };
        let applied = self.field.step(optimizer, grads)?;
        F::clear_grads(grads);
        self.optimizer_s += t.elapsed().as_secs_f64();
        Ok(applied)
    }

    fn resume_counter(&self) -> u64 {
        self.passes
    }

    fn restore(&mut self, checkpoint: &Path, counter: u64) -> Result<(), SlamError> {
        self.field.load(self.training.as_mut().map(|t| &mut t.0), checkpoint)?;
        match self.training.as_mut() {
            Some((_, grads)) => F::clear_grads(grads),
            // A frozen model's loaded field is compacted, as freezing compacts it.
            None => self.field.compact(),
        }
        self.passes = counter;
        Ok(())
    }

    fn save_checkpoint(&self, path: &Path) -> Result<(), SlamError> {
        self.field.save(self.training.as_ref().map(|t| &t.0), path)
    }

    fn thaw(&mut self) {
        if self.training.is_none() {
            self.training = Some((self.field.new_optimizer(), self.field.new_grads()));
        }
    }

    fn freeze(&mut self) {
        self.training = None;
        // The kernel's per-group gradient accumulators are as large as the field's tables; its
        // phase times stay, for the run's `model_timings`.
        self.kernel.release_buffers();
        self.pose_grads = Vec::new();
        self.field.compact();
    }
}

impl<F: FieldBackend> SceneQuery for KernelModel<F> {
    fn param_count(&self) -> usize {
        self.field.param_count()
    }

    fn param_bytes(&self) -> usize {
        self.field.param_bytes()
    }

    fn stored_param_count(&self) -> usize {
        self.field.stored_param_count()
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

    fn query_point_grads(&self, points_world: &[[f32; 3]], out: &mut [PointSample]) -> Result<(), SlamError> {
        check_query_len("point gradient query", points_world.len(), out.len())?;
        // Chunks of the kernel's size keep the field's activations in cache; every point's value
        // depends on that point only, so the split does not change the result.
        const CHUNK: usize = 512;
        let tr = self.trunc_m as f32;
        points_world.par_chunks(CHUNK).zip(out.par_chunks_mut(CHUNK)).try_for_each_init(
            || (self.field.new_scratch(), FieldSamples::default(), Vec::new(), Vec::new(), Vec::new()),
            |(scratch, samples, d_sdf, d_rgb, d_points), (points, out)| {
                let n = points.len();
                samples.resize(n);
                d_sdf.resize(n, 0.0f32);
                d_rgb.resize(n, [0.0f32; 3]);
                d_points.resize(n, [0.0f32; 3]);
                let needs = GradNeeds { params: false, points: true };
                self.field.forward(points, scratch, needs, samples).map_err(|e| SlamError::model("point query", e))?;
                // Two point backwards over the same forward: ∂sdf/∂p, then ∂intensity/∂p.
                let mut backward = |dsdf: f32, drgb: f32, d_points: &mut [[f32; 3]]| {
                    d_sdf[..n].fill(dsdf);
                    d_rgb[..n].fill([drgb; 3]);
                    self.field
                        .backward(scratch, &d_sdf[..n], &d_rgb[..n], None, Some(d_points))
                        .map_err(|e| SlamError::model("point gradient", e))
                };
                backward(1.0, 0.0, &mut d_points[..n])?;
                for (o, g) in out.iter_mut().zip(d_points.iter()) {
                    o.grad_world = [g[0] * tr, g[1] * tr, g[2] * tr];
                }
                backward(0.0, 1.0 / 3.0, &mut d_points[..n])?;
                for (i, o) in out.iter_mut().enumerate() {
                    let c = samples.rgb[i];
                    o.sdf_m = samples.sdf[i] * tr;
                    o.intensity = (c[0] + c[1] + c[2]) / 3.0;
                    o.intensity_grad_world = d_points[i];
                    o.inside = samples.inside[i];
                }
                Ok(())
            },
        )
    }

    fn render_view(&self, camera: &PinholeCamera, world_from_cam: &Se3) -> Result<RenderedView, SlamError> {
        let cfg = s3slam_render::ImageRenderConfig::default();
        s3slam_render::render_image(&self.field, camera, world_from_cam, self.kernel.config(), &cfg)
            .map_err(|e| SlamError::model("live view render", e))
    }

    /// The kernel's own per-pass buffer (pose gradients) is reported as `kernel_batch`; the ray
    /// batches belong to the tracker and the mapper.
    fn memory_bytes(&self) -> Vec<(&'static str, usize)> {
        let (optimizer, grads) = self.training.as_ref().map_or((0, 0), |(o, g)| F::state_bytes(o, g));
        let kernel = self.pose_grads.capacity() * size_of::<[f64; 6]>();
        vec![("optimizer_state", optimizer), ("gradient_buffers", grads), ("kernel_batch", kernel)]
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

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::Vec3;

    fn small() -> (SlamConfig, Aabb) {
        let mut cfg = SlamConfig::default();
        cfg.field.levels = 4;
        cfg.field.log2_table_size = 10;
        cfg.field.finest_cell_m = 0.1;
        (cfg, Aabb::cube(Vec3::zeros(), 2.0))
    }

    /// A frozen model (a retired submap's) drops its training state, answers queries as before,
    /// refuses to train, and its checkpoint restores into another frozen model with the same field.
    #[test]
    fn a_frozen_model_keeps_its_field_and_refuses_to_train() {
        let (cfg, scene_box) = small();
        let mut model = NeuralModel::new(&cfg, &scene_box).unwrap();
        let points = [[0.1f32, -0.2, 0.3], [0.5, 0.4, -0.6]];
        let (mut before, mut after) = ([0f32; 2], [0f32; 2]);
        model.query_sdf_m(&points, &mut before).unwrap();
        let account =
            |m: &NeuralModel| m.memory_bytes().iter().filter(|(k, _)| k != &"kernel_batch").map(|x| x.1).sum::<usize>();
        assert!(account(&model) > 0);
        model.freeze();
        assert_eq!(account(&model), 0, "optimiser state and gradients freed");
        model.query_sdf_m(&points, &mut after).unwrap();
        assert_eq!(before, after);
        let e = model.step_field().unwrap_err().to_string();
        assert!(e.contains("frozen"), "{e}");
        let mut rays = RayBatch::default();
        rays.push([0.0, 0.0, 1.0], 1.0, [0.5; 3], 0);
        let e = model
            .forward_backward(
                &rays,
                &[Se3::identity()],
                PassMode::Mapping,
                &mut [Tangent6::zeros()],
                &mut [SlotLoss::default()],
            )
            .unwrap_err()
            .to_string();
        assert!(e.contains("frozen"), "{e}");
        let dir = std::env::temp_dir().join(format!("s3slam-frozen-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("submap.safetensors");
        model.save_checkpoint(&path).unwrap();
        let mut back = NeuralModel::new(&cfg, &scene_box).unwrap();
        // An unfrozen model needs the optimiser state the frozen checkpoint lacks.
        assert!(back.restore(&path, 3).unwrap_err().to_string().contains("no optimiser state"));
        back.freeze();
        back.restore(&path, 3).unwrap();
        let mut again = [0f32; 2];
        back.query_sdf_m(&points, &mut again).unwrap();
        assert_eq!(before, again);
        assert_eq!(back.resume_counter(), 3);
        let _ = std::fs::remove_dir_all(&dir);
    }
}

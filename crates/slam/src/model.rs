//! The scene model as the pipeline sees it (docs/model.md §Data flow): one fused render/loss pass over a ray
//! batch that serves tracking (pose gradients only, field frozen) and mapping (field and pose gradients),
//! an optimiser step on the field, and the outputs of a run (checkpoint, mesh). The tracker and
//! the HBA mapper are written against this trait, so their logic is tested with small analytic
//! models and the neural field plugs in behind it.

use crate::SlamError;
use crate::sampler::RayBatchBuf;
use s3slam_math::{PinholeCamera, Se3, Tangent6};
use std::path::Path;

/// Which gradients a pass computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PassMode {
    /// Pose gradients only; the field is frozen and gets no gradients (the fast path).
    Tracking,
    /// Field gradients (accumulated until [`SceneModel::step_field`]) and pose gradients.
    Mapping,
}

/// The loss of one pass (paper eq. (4)–(5); docs/model.md §Losses), total and per term, already weighted by
/// the λs.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PassLoss {
    /// L = λ_c·L_c + λ_d·L_d + λ_sdf·L_sdf + λ_fs·L_fs.
    pub total: f64,
    /// λ_c·L_c.
    pub color: f64,
    /// λ_d·L_d.
    pub depth: f64,
    /// λ_sdf·L_sdf.
    pub sdf: f64,
    /// λ_fs·L_fs.
    pub free_space: f64,
}

/// The rays of one pose slot in a batch and the sum of their own losses λ·terms.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SlotLoss {
    /// Σ over the slot's rays of the ray's weighted loss.
    pub loss_sum: f64,
    /// Number of the slot's rays in the batch.
    pub rays: u32,
}

impl SlotLoss {
    /// Mean per-ray loss, `None` without rays or when not finite.
    pub fn mean(&self) -> Option<f64> {
        let m = self.loss_sum / self.rays as f64;
        (self.rays > 0 && m.is_finite()).then_some(m)
    }
}

/// What the pipeline needs from the field + renderer.
pub trait SceneModel: Sync {
    /// One forward/backward over `rays`; ray i is seen from `world_from_cam[rays.pose_slot[i]]`.
    /// Writes ∂L/∂δ_s for a right increment `T_s·exp(δ_s)` of every slot into `pose_grads`, and the
    /// sum of the per-ray losses of each slot's rays into `slot_losses` (both of length
    /// `world_from_cam.len()`), used for the keyframes' running losses ℓ_k.
    fn forward_backward(
        &mut self,
        rays: &RayBatchBuf,
        world_from_cam: &[Se3],
        mode: PassMode,
        pose_grads: &mut [Tangent6],
        slot_losses: &mut [SlotLoss],
    ) -> Result<PassLoss, SlamError>;

    /// Applies the field gradients accumulated since the last step (Adam) and clears them. Returns
    /// false when the step was refused because a gradient was not finite (nothing changed).
    fn step_field(&mut self) -> Result<bool, SlamError>;

    /// Number of trainable parameters.
    fn param_count(&self) -> usize;

    /// Bytes of the trainable parameters (f32).
    fn param_bytes(&self) -> usize {
        self.param_count() * size_of::<f32>()
    }

    /// Writes a checkpoint that can resume the run or be meshed and rendered later.
    fn save_checkpoint(&self, path: &Path) -> Result<(), SlamError>;

    /// Colour and depth rendered through `camera` at `world_from_cam` (live views); `None` when
    /// the model cannot render images.
    fn render_view(
        &self,
        _camera: &PinholeCamera,
        _world_from_cam: &Se3,
    ) -> Result<Option<s3slam_render::RenderedView>, SlamError> {
        Ok(None)
    }

    /// Metric signed distance (metres, positive in free space) at world points, for meshing.
    fn query_sdf_m(&self, points_world: &[[f32; 3]], out: &mut [f32]) -> Result<(), SlamError>;

    /// Colour in [0, 1] at world points (the colour decoder), for vertex colours.
    fn query_rgb(&self, points_world: &[[f32; 3]], out: &mut [[f32; 3]]) -> Result<(), SlamError>;

    /// Bytes held beyond the parameters, by name (`optimizer_state`, `gradient_buffers`, ...), for
    /// the memory account of `metrics.json`.
    fn memory_bytes(&self) -> Vec<(&'static str, usize)> {
        Vec::new()
    }

    /// State a resumed run needs besides the checkpoint (the kernel's pass counter, which seeds
    /// its ray samples).
    fn resume_counter(&self) -> u64 {
        0
    }

    /// Restores the parameters and optimiser state from a checkpoint written by
    /// [`SceneModel::save_checkpoint`] and the counter from [`SceneModel::resume_counter`].
    fn restore(&mut self, checkpoint: &Path, _counter: u64) -> Result<(), SlamError> {
        Err(SlamError::Model {
            stage: "resume",
            msg: format!("{}: this scene model cannot resume", checkpoint.display()),
        })
    }

    /// Accumulated time per internal phase (name, seconds), for `metrics.json`.
    fn phase_times_s(&self) -> Vec<(&'static str, f64)> {
        Vec::new()
    }
}

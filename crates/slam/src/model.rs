//! The scene model as the pipeline sees it (paper §4–§5): one seam in two traits.
//!
//! - [`SceneQuery`], read-only: SDF and colour at points (meshing), rendered views (paper eq. (3)),
//!   parameter counts, the memory account and phase times. Observers such as the live viewer get a
//!   `&dyn SceneQuery`.
//! - [`SceneModel`]` : SceneQuery`, training: one fused render/loss pass over a ray batch (paper
//!   eq. (5)) that serves tracking (pose gradients only, field frozen) and mapping (field and pose
//!   gradients), an optimiser step on the field, and checkpoint save/restore with the resume counter.
//!
//! Neither trait has default methods: a model implements everything it claims. The tracker and the
//! HBA mapper are written against [`SceneModel`], so their logic is tested with small models of a
//! known loss; the neural field plugs in behind it ([`crate::neural::KernelModel`]).

use crate::SlamError;
use s3slam_math::{PinholeCamera, Se3, Tangent6};
use s3slam_render::{RayBatch, RenderedView};
use std::path::Path;

/// Which gradients a pass computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PassMode {
    /// The loss only: no gradients, no backward (a tracker judging a pose it already has).
    Evaluate,
    /// Pose gradients only; the field is frozen and gets no gradients (the fast path).
    Tracking,
    /// Field gradients (accumulated until [`SceneModel::step_field`]) and pose gradients.
    Mapping,
    /// Field gradients only, every pose held fixed (the first frame's mapping, ground-truth-pose
    /// runs): the pose gradients stay zero and the pass skips the point derivatives they need.
    MappingFieldOnly,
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

/// The field at one point with the spatial gradients the Gauss-Newton tracker needs, as
/// [`SceneQuery::query_point_grads`] returns it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PointSample {
    /// Signed distance (metres, positive in free space).
    pub sdf_m: f32,
    /// ∂sdf_m/∂p_world (dimensionless; about unit length near a well-fitted surface).
    pub grad_world: [f32; 3],
    /// Intensity: the mean of the decoded colour's channels, in [0, 1].
    pub intensity: f32,
    /// ∂intensity/∂p_world (per metre).
    pub intensity_grad_world: [f32; 3],
    /// The point lies where the model has features (inside its scene box).
    pub inside: bool,
}

/// The read-only side of a scene model: what meshing, live views and the run's metrics ask of it.
/// Observers get this handle, so they can look at the scene but not train it.
pub trait SceneQuery: Send + Sync {
    /// Number of trainable parameters.
    fn param_count(&self) -> usize;

    /// Bytes of the trainable parameters.
    fn param_bytes(&self) -> usize;

    /// Parameters a checkpoint stores (docs/model.md §Encoding, "Stored parameters"): for a sparse
    /// field, those its samples have reached; a dense model stores them all.
    fn stored_param_count(&self) -> usize {
        self.param_count()
    }

    /// Metric signed distance (metres, positive in free space) at world points, for meshing.
    fn query_sdf_m(&self, points_world: &[[f32; 3]], out: &mut [f32]) -> Result<(), SlamError>;

    /// Colour in [0, 1] at world points (the colour decoder), for vertex colours.
    fn query_rgb(&self, points_world: &[[f32; 3]], out: &mut [[f32; 3]]) -> Result<(), SlamError>;

    /// Metric SDF and intensity with their world-space gradients at world points, for the
    /// Gauss-Newton tracker (docs/model.md §Tracking). Each point's value depends on that point alone, so the result
    /// does not depend on how the work is split between threads.
    fn query_point_grads(&self, points_world: &[[f32; 3]], out: &mut [PointSample]) -> Result<(), SlamError>;

    /// Colour and depth rendered through `camera` at `world_from_cam` (live views; paper eq. (4)).
    fn render_view(&self, camera: &PinholeCamera, world_from_cam: &Se3) -> Result<RenderedView, SlamError>;

    /// Bytes held beyond the parameters, by name (`optimizer_state`, `gradient_buffers`, ...), for
    /// the memory account of `metrics.json`.
    fn memory_bytes(&self) -> Vec<(&'static str, usize)>;

    /// Accumulated time per internal phase (name, seconds), for `metrics.json`.
    fn phase_times_s(&self) -> Vec<(&'static str, f64)>;
}

/// The training side of a scene model: what tracking, mapping and resuming need from the field +
/// renderer. The tracker and the HBA mapper are written against it.
pub trait SceneModel: SceneQuery {
    /// One forward/backward over `rays` (paper eq. (5)); ray i is seen from
    /// `world_from_cam[rays.pose_index[i]]`. Writes ∂L/∂δ_s for a right increment `T_s·exp(δ_s)` of
    /// every pose into `pose_grads`, and the sum of the per-ray losses of each pose's rays into
    /// `slot_losses` (both of length `world_from_cam.len()`), used for the keyframes' running
    /// losses ℓ_k. A non-finite loss is returned as such (not as an error); the caller skips the step.
    fn forward_backward(
        &mut self,
        rays: &RayBatch,
        world_from_cam: &[Se3],
        mode: PassMode,
        pose_grads: &mut [Tangent6],
        slot_losses: &mut [SlotLoss],
    ) -> Result<PassLoss, SlamError>;

    /// Applies the field gradients accumulated since the last step (Adam) and clears them. Returns
    /// false when the step was refused because a gradient was not finite (nothing changed).
    fn step_field(&mut self) -> Result<bool, SlamError>;

    /// Writes a checkpoint that can resume the run or be meshed and rendered later.
    fn save_checkpoint(&self, path: &Path) -> Result<(), SlamError>;

    /// State a resumed run needs besides the checkpoint (for the kernel model: its pass counter,
    /// which seeds its ray samples).
    fn resume_counter(&self) -> u64;

    /// Restores the parameters and optimiser state from a checkpoint written by
    /// [`SceneModel::save_checkpoint`] and the counter from [`SceneModel::resume_counter`]. A frozen
    /// model restores its parameters only.
    fn restore(&mut self, checkpoint: &Path, counter: u64) -> Result<(), SlamError>;

    /// Frees what only training needs (optimiser state, gradient buffers) from a model that will not
    /// be trained again, a retired submap's (docs/model.md §Submaps). Queries, tracking passes and
    /// checkpoints (without optimiser state) keep working; a mapping pass or a field step is then an
    /// error.
    fn freeze(&mut self);

    /// Makes a frozen model trainable again with a fresh optimiser state and zeroed gradients (the final
    /// refinement of a retired submap; docs/model.md §Final refinement). A model that is not frozen keeps
    /// its state.
    fn thaw(&mut self);
}

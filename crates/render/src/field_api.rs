//! What the ray kernel needs from a neural field (docs/model.md §Encoding, §Decoders): a chunk-level forward
//! that keeps its activations in a reusable scratch, and the matching backward that gives gradients
//! for the parameters (mapping) and/or for the 3D points (tracking). The real tri-plane field and
//! the analytic test field both implement it.

use crate::{Real, RenderError};

/// The field's outputs at a chunk of points; the kernel keeps one per work group and reuses it.
#[derive(Clone, Debug, Default)]
pub struct FieldSamples<T> {
    /// Signed distance in units of tr (metric SDF = s·tr).
    pub sdf: Vec<T>,
    /// Colour in [0, 1].
    pub rgb: Vec<[T; 3]>,
    /// Whether the point lies inside the scene box (points outside are excluded from the losses).
    pub inside: Vec<bool>,
}

impl<T: Real> FieldSamples<T> {
    /// Resizes every output to `n` (no allocation once the capacity is reached).
    pub fn resize(&mut self, n: usize) {
        self.sdf.resize(n, T::ZERO);
        self.rgb.resize(n, [T::ZERO; 3]);
        self.inside.resize(n, false);
    }
}

/// Which gradients the backward after a forward will be asked for (the forward keeps only what
/// those need).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct GradNeeds {
    /// Parameter gradients (mapping).
    pub params: bool,
    /// Point gradients (tracking, pose refinement).
    pub points: bool,
}

impl GradNeeds {
    /// Forward only.
    pub const NONE: Self = Self { params: false, points: false };
}

/// A differentiable field over world points, evaluated a chunk at a time.
pub trait RenderField<T: Real>: Sync {
    /// Per-worker activations kept between forward and backward.
    type Scratch: Send;
    /// Parameter-gradient accumulator (sparse for the tables).
    type Grads: Send;

    /// A fresh scratch.
    fn new_scratch(&self) -> Self::Scratch;
    /// An empty gradient accumulator.
    fn new_grads(&self) -> Self::Grads;
    /// Evaluates the field at `points_world`, writing `out` (the caller has resized it) and keeping
    /// in `scratch` what a [`RenderField::backward`] for `needs` will use.
    fn forward(
        &self,
        points_world: &[[T; 3]],
        scratch: &mut Self::Scratch,
        needs: GradNeeds,
        out: &mut FieldSamples<T>,
    ) -> Result<(), RenderError>;
    /// First pass of a two-pass forward: like [`RenderField::forward`], but only `out.sdf` and
    /// `out.inside` need to be valid afterwards; [`RenderField::forward_colour`] follows. The default runs
    /// the one-pass forward.
    fn forward_geometry(
        &self,
        points_world: &[[T; 3]],
        scratch: &mut Self::Scratch,
        needs: GradNeeds,
        out: &mut FieldSamples<T>,
    ) -> Result<(), RenderError> {
        self.forward(points_world, scratch, needs, out)
    }
    /// Second pass: fills `out.rgb` where `keep[i]` and sets it to 0 elsewhere; the renderer leaves those
    /// colours out and passes zero `d_rgb` for them, which the backward may skip. The default zeroes the
    /// colours the one-pass forward computed; a field that can skip the work overrides it.
    fn forward_colour(
        &self,
        _scratch: &mut Self::Scratch,
        keep: &[bool],
        out: &mut FieldSamples<T>,
    ) -> Result<(), RenderError> {
        for (c, &k) in out.rgb.iter_mut().zip(keep) {
            if !k {
                *c = [T::ZERO; 3];
            }
        }
        Ok(())
    }
    /// Back-propagates `d_sdf`, `d_rgb` (per point of the last forward on `scratch`): adds parameter
    /// gradients into `grads` when given, and overwrites `d_points` with ∂L/∂p_world when given.
    fn backward(
        &self,
        scratch: &mut Self::Scratch,
        d_sdf: &[T],
        d_rgb: &[[T; 3]],
        grads: Option<&mut Self::Grads>,
        d_points: Option<&mut [[T; 3]]>,
    ) -> Result<(), RenderError>;
    /// Adds `from` into `into` and leaves `from` empty for reuse. Called in a fixed order.
    fn merge_grads(&self, into: &mut Self::Grads, from: &mut Self::Grads) -> Result<(), RenderError>;
}

//! [`RenderField`] for the sparse tri-plane field of `s3slam-field` (docs/model.md §Encoding, §Decoders): the
//! kernel's chunk forward/backward map one-to-one onto `Field::forward` / `Field::backward` (f32), and the
//! field's f64 reference path serves as the f64 instance for finite-difference tests.

use crate::{FieldSamples, GradNeeds, RenderError, RenderField};
use s3slam_field::{BackwardNeeds, Field, FieldGrads, FieldScratch, RefGrads};

impl RenderField<f32> for Field {
    type Scratch = FieldScratch;
    type Grads = FieldGrads;

    fn new_scratch(&self) -> FieldScratch {
        FieldScratch::new()
    }

    fn new_grads(&self) -> FieldGrads {
        Field::new_grads(self)
    }

    fn forward(
        &self,
        points_world: &[[f32; 3]],
        scratch: &mut FieldScratch,
        needs: GradNeeds,
        out: &mut FieldSamples<f32>,
    ) -> Result<(), RenderError> {
        Field::forward(self, points_world, scratch, BackwardNeeds { params: needs.params, points: needs.points });
        out.sdf.copy_from_slice(scratch.sdf());
        out.rgb.copy_from_slice(scratch.rgb());
        out.inside.copy_from_slice(scratch.inside());
        Ok(())
    }

    fn forward_geometry(
        &self,
        points_world: &[[f32; 3]],
        scratch: &mut FieldScratch,
        needs: GradNeeds,
        out: &mut FieldSamples<f32>,
    ) -> Result<(), RenderError> {
        Field::forward_geometry(
            self,
            points_world,
            scratch,
            BackwardNeeds { params: needs.params, points: needs.points },
        );
        out.sdf.copy_from_slice(scratch.sdf());
        out.inside.copy_from_slice(scratch.inside());
        Ok(())
    }

    fn forward_colour(
        &self,
        scratch: &mut FieldScratch,
        keep: &[bool],
        out: &mut FieldSamples<f32>,
    ) -> Result<(), RenderError> {
        Field::forward_colour(self, scratch, keep)?;
        out.rgb.copy_from_slice(scratch.rgb());
        Ok(())
    }

    fn backward(
        &self,
        scratch: &mut FieldScratch,
        d_sdf: &[f32],
        d_rgb: &[[f32; 3]],
        grads: Option<&mut FieldGrads>,
        d_points: Option<&mut [[f32; 3]]>,
    ) -> Result<(), RenderError> {
        Ok(Field::backward(self, scratch, d_sdf, d_rgb, grads, d_points)?)
    }

    fn merge_grads(&self, into: &mut FieldGrads, from: &mut FieldGrads) -> Result<(), RenderError> {
        into.merge(from)?;
        from.clear();
        Ok(())
    }
}

/// Scratch of the f64 reference path: the points of the last forward and a spare accumulator.
#[derive(Clone, Debug, Default)]
pub struct RefScratch {
    points: Vec<[f64; 3]>,
    spare: Option<RefGrads>,
}

/// The field's f64 reference path (`Field::forward_ref` / `backward_ref`, one point at a time):
/// slow, for finite-difference tests of the whole batch and as the reference of the f32 kernel.
impl RenderField<f64> for Field {
    type Scratch = RefScratch;
    type Grads = RefGrads;

    fn new_scratch(&self) -> RefScratch {
        RefScratch::default()
    }

    fn new_grads(&self) -> RefGrads {
        self.ref_grads()
    }

    fn forward(
        &self,
        points_world: &[[f64; 3]],
        scratch: &mut RefScratch,
        _needs: GradNeeds,
        out: &mut FieldSamples<f64>,
    ) -> Result<(), RenderError> {
        scratch.points.clear();
        scratch.points.extend_from_slice(points_world);
        for (i, p) in points_world.iter().enumerate() {
            let s = self.forward_ref(*p);
            out.sdf[i] = s.sdf;
            out.rgb[i] = s.rgb;
            out.inside[i] = s.inside;
        }
        Ok(())
    }

    fn backward(
        &self,
        scratch: &mut RefScratch,
        d_sdf: &[f64],
        d_rgb: &[[f64; 3]],
        grads: Option<&mut RefGrads>,
        mut d_points: Option<&mut [[f64; 3]]>,
    ) -> Result<(), RenderError> {
        let RefScratch { points, spare } = scratch;
        let g = match grads {
            Some(g) => g,
            None => spare.get_or_insert_with(|| self.ref_grads()),
        };
        for (i, p) in points.iter().enumerate() {
            let dp = self.backward_ref(*p, d_sdf[i], d_rgb[i], g);
            if let Some(out) = d_points.as_deref_mut() {
                out[i] = dp;
            }
        }
        Ok(())
    }

    fn merge_grads(&self, into: &mut RefGrads, from: &mut RefGrads) -> Result<(), RenderError> {
        for (a, b) in [
            (&mut into.geometry_table, &mut from.geometry_table),
            (&mut into.colour_table, &mut from.colour_table),
            (&mut into.sdf_decoder, &mut from.sdf_decoder),
            (&mut into.colour_decoder, &mut from.colour_decoder),
        ] {
            for (x, y) in a.iter_mut().zip(b.iter_mut()) {
                *x += *y;
                *y = 0.0;
            }
        }
        Ok(())
    }
}

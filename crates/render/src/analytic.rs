//! A tiny analytic field for tests and finite-difference checks: a sphere SDF (a ball, or a
//! spherical room seen from inside) and a colour `σ(A·p + b)`, with 16 parameters
//! θ = [centre (3), radius, A (3×3, row-major), b (3)]. Implements [`RenderField`] in f32 and f64.

use crate::{FieldSamples, GradNeeds, Real, RenderError, RenderField};
use s3slam_math::Aabb;

/// Number of parameters of [`AnalyticField`].
pub const ANALYTIC_PARAMS: usize = 16;

/// Sphere SDF with a linear-logit colour field, inside an axis-aligned box.
#[derive(Clone, Debug)]
pub struct AnalyticField {
    /// θ = [cx, cy, cz, radius, A00..A22, b0, b1, b2].
    pub params: [f64; ANALYTIC_PARAMS],
    /// tr (m): the SDF is returned in units of it.
    pub trunc_m: f64,
    /// `true`: the surface is the inside of a spherical room (positive SDF inside the sphere).
    pub room: bool,
    /// Scene box; points outside are flagged `inside = false`.
    pub bounds: Aabb,
}

/// Scratch of [`AnalyticField`]: the points of the last forward.
#[derive(Clone, Debug, Default)]
pub struct AnalyticScratch<T> {
    points: Vec<[T; 3]>,
}

fn sigmoid<T: Real>(z: T) -> T {
    if z >= T::ZERO {
        T::ONE / (T::ONE + (-z).exp())
    } else {
        let e = z.exp();
        e / (T::ONE + e)
    }
}

impl AnalyticField {
    fn eval<T: Real>(&self, p: &[T; 3]) -> (T, [T; 3], [T; 3], T, [T; 3]) {
        let th = |i: usize| T::from_f64(self.params[i]);
        let u = [p[0] - th(0), p[1] - th(1), p[2] - th(2)];
        let n = (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt();
        let sign = if self.room { -T::ONE } else { T::ONE };
        let tr = T::from_f64(self.trunc_m);
        let s = sign * (n - th(3)) / tr;
        let mut z = [T::ZERO; 3];
        let mut c = [T::ZERO; 3];
        for k in 0..3 {
            z[k] = th(4 + 3 * k) * p[0] + th(5 + 3 * k) * p[1] + th(6 + 3 * k) * p[2] + th(13 + k);
            c[k] = sigmoid(z[k]);
        }
        (s, c, u, n, z)
    }

    /// SDF in units of tr at `p_world`, as the f32 kernel evaluates it.
    pub fn sdf_at(&self, p_world: &[f32; 3]) -> f32 {
        self.eval(p_world).0
    }

    /// Colour in [0, 1] at `p_world`, as the f32 kernel evaluates it.
    pub fn rgb_at(&self, p_world: &[f32; 3]) -> [f32; 3] {
        self.eval(p_world).1
    }

    fn contains<T: Real>(&self, p: &[T; 3]) -> bool {
        (0..3).all(|i| {
            let x = p[i].to_f64();
            x >= self.bounds.min[i] && x <= self.bounds.max[i]
        })
    }
}

impl<T: Real> RenderField<T> for AnalyticField {
    type Scratch = AnalyticScratch<T>;
    type Grads = [f64; ANALYTIC_PARAMS];

    fn new_scratch(&self) -> Self::Scratch {
        AnalyticScratch { points: Vec::new() }
    }

    fn new_grads(&self) -> Self::Grads {
        [0.0; ANALYTIC_PARAMS]
    }

    fn forward(
        &self,
        points_world: &[[T; 3]],
        scratch: &mut Self::Scratch,
        _needs: GradNeeds,
        out: &mut FieldSamples<T>,
    ) -> Result<(), RenderError> {
        scratch.points.clear();
        scratch.points.extend_from_slice(points_world);
        for (i, p) in points_world.iter().enumerate() {
            let (s, c, ..) = self.eval(p);
            out.sdf[i] = s;
            out.rgb[i] = c;
            out.inside[i] = self.contains(p);
        }
        Ok(())
    }

    fn backward(
        &self,
        scratch: &mut Self::Scratch,
        d_sdf: &[T],
        d_rgb: &[[T; 3]],
        mut grads: Option<&mut Self::Grads>,
        mut d_points: Option<&mut [[T; 3]]>,
    ) -> Result<(), RenderError> {
        let sign = if self.room { -1.0 } else { 1.0 };
        let tr = self.trunc_m;
        for (i, p) in scratch.points.iter().enumerate() {
            let (_, c, u, n, _) = self.eval(p);
            let n = n.to_f64().max(1e-12);
            let dir = [u[0].to_f64() / n, u[1].to_f64() / n, u[2].to_f64() / n];
            let gs = d_sdf[i].to_f64() * sign / tr;
            // ∂L/∂z_k = ∂L/∂c_k · c_k (1 − c_k).
            let gz: [f64; 3] = std::array::from_fn(|k| {
                let ck = c[k].to_f64();
                d_rgb[i][k].to_f64() * ck * (1.0 - ck)
            });
            if let Some(g) = grads.as_deref_mut() {
                for a in 0..3 {
                    g[a] -= gs * dir[a];
                }
                g[3] -= gs;
                for k in 0..3 {
                    for j in 0..3 {
                        g[4 + 3 * k + j] += gz[k] * p[j].to_f64();
                    }
                    g[13 + k] += gz[k];
                }
            }
            if let Some(dp) = d_points.as_deref_mut() {
                dp[i] = std::array::from_fn(|j| {
                    let from_colour: f64 = (0..3).map(|k| gz[k] * self.params[4 + 3 * k + j]).sum();
                    T::from_f64(gs * dir[j] + from_colour)
                });
            }
        }
        Ok(())
    }

    fn merge_grads(&self, into: &mut Self::Grads, from: &mut Self::Grads) -> Result<(), RenderError> {
        for (a, b) in into.iter_mut().zip(from.iter_mut()) {
            *a += *b;
            *b = 0.0;
        }
        Ok(())
    }
}

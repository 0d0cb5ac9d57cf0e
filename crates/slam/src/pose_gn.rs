//! Levenberg-Marquardt pose refinement on point-to-SDF residuals, the default tracker step
//! (docs/model.md §Tracking). A frame's depth points p_c back-projected through the current pose T
//! should lie on the map's zero level set, so each gives the residual r = sdf(T·p_c) (metres) with
//! the Jacobian, for a right increment T·exp(δ), δ = [ρ; φ],
//! `∂r/∂δ = [g_cᵀ, (p_c × g_c)ᵀ]`, where `g_c = Rᵀ·∇sdf(T·p_c)`.
//!
//! SDF residuals are whitened by the depth sensor's noise σ(z) (it grows with z², so near points
//! count more). Optionally each point also gives a photometric residual, the field's intensity at
//! T·p_c minus the observed one, with the Jacobian of the same form from ∇intensity. Each residual
//! kind is robustified by Huber's loss at its own MAD scale, in iteratively reweighted least
//! squares, so each kind is normalised by its measured spread; the photometric kind then counts
//! with a relative weight (`GnParams::photometric_weight`; 1 would weigh a point's two residuals
//! alike).
//! Points whose residual reaches the truncation (the SDF saturates there and says "far") or that
//! the model cannot evaluate count with a constant cost, so every candidate pose is judged on the
//! same point set: a step is kept only if it lowers that cost.
//!
//! An optional motion prior adds ½·Σ_i ξ_i²/σ_i² for ξ = log(T_guess⁻¹·T), the pose's departure from
//! the motion model's guess (σ per translation and rotation axis; its Jacobian is taken as the
//! identity, exact at the guess). Where the points constrain the pose, their information is orders of
//! magnitude larger and the prior does not move it; it holds the directions a view leaves nearly free.

use crate::SlamError;
use crate::model::{PointSample, SceneQuery};
use s3slam_math::{Mat6, PinholeCamera, Se3, Tangent6, Vec3};

/// Huber's loss ρ(u) = u²/2 for |u| ≤ c, c·(|u| − c/2) beyond.
pub fn huber_cost(u: f64, c: f64) -> f64 {
    let a = u.abs();
    if a <= c { 0.5 * u * u } else { c * (a - 0.5 * c) }
}

/// The IRLS weight ψ(u)/u of Huber's loss: 1 inside ±c, c/|u| beyond.
pub fn huber_weight(u: f64, c: f64) -> f64 {
    let a = u.abs();
    if a <= c { 1.0 } else { c / a }
}

/// The least-squares weight of one residual r (metres) of a point at depth z: ω(r/σ)/σ², with
/// ω the Huber weight at threshold `c` (in units of σ).
pub fn point_weight(residual_m: f64, sigma_m: f64, c: f64) -> f64 {
    huber_weight(residual_m / sigma_m, c) / (sigma_m * sigma_m)
}

/// Robust scale of whitened residuals: 1.4826 × their median absolute value (the normal
/// distribution's σ for Gaussian data). `values` is reordered.
pub fn mad_scale(values: &mut [f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mid = values.len() / 2;
    let (_, median, _) = values.select_nth_unstable_by(mid, |a, b| a.abs().total_cmp(&b.abs()));
    Some(1.4826 * median.abs())
}

/// One depth point of the frame, in the camera frame, with its noise σ and observed intensity.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthPoint {
    /// Back-projected point, camera frame (metres).
    pub p_cam: Vec3,
    /// Depth noise σ(z) of its measurement (metres).
    pub sigma_m: f64,
    /// Observed intensity (mean of the pixel's channels) in [0, 1].
    pub intensity: f64,
    /// The same after the smoothing the frame-to-frame term applies to both images.
    pub smooth_intensity: f64,
}

/// Settings of one refinement.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GnParams {
    /// Candidate steps at most (each costs one evaluation of all points).
    pub max_steps: u32,
    /// Huber threshold in robust-scale units (1.345: 95 % efficiency on Gaussian residuals).
    pub huber_k: f64,
    /// |SDF residual| at or above this counts as saturated (metres; below the SDF truncation).
    pub max_residual_m: f64,
    /// Converged once an accepted step moves less than this in translation (m) and rotation (rad).
    pub stop_step: f64,
    /// Add the intensity residual (field intensity at the point − observed intensity) per point.
    pub photometric: bool,
    /// Weight of the photometric kind relative to the SDF kind, both whitened by their robust scale.
    pub photometric_weight: f64,
    /// σ of the motion prior on each translation axis (metres); 0 or infinite: no prior there.
    pub prior_sigma_m: f64,
    /// σ of the motion prior on each rotation axis (radians); 0 or infinite: no prior there.
    pub prior_sigma_rad: f64,
    /// Weight of the frame-to-frame photometric kind (the previous frame's image at the point's
    /// projection minus the observed intensity); 0: off.
    pub frame_to_frame_weight: f64,
}

impl GnParams {
    /// The motion prior's information 1/σ² per axis of ξ = [ρ; φ] (0 where it is off).
    pub fn prior_information(&self) -> Tangent6 {
        let info = |sigma: f64| if sigma > 0.0 && sigma.is_finite() { 1.0 / (sigma * sigma) } else { 0.0 };
        let (t, r) = (info(self.prior_sigma_m), info(self.prior_sigma_rad));
        Tangent6::new(t, t, t, r, r, r)
    }
}

/// Adds the motion prior's terms of the normal equations at a pose ξ = log(T_guess⁻¹·T) away from the
/// guess, for a right increment: H += diag(info) and b += info ∘ ξ (the gradient of its cost to first
/// order in ξ).
fn add_prior(info: &Tangent6, xi: &Tangent6, h: &mut Mat6, b: &mut Tangent6) {
    for i in 0..6 {
        h[(i, i)] += info[i];
        b[i] += info[i] * xi[i];
    }
}

/// The motion prior's cost ½·Σ info_i·ξ_i².
fn prior_cost(info: &Tangent6, xi: &Tangent6) -> f64 {
    0.5 * info.iter().zip(xi.iter()).map(|(w, x)| w * x * x).sum::<f64>()
}

/// What a refinement did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GnResult {
    /// The refined pose (the start when no step lowered the cost).
    pub world_from_cam: Se3,
    /// Evaluations of all points, the start's included.
    pub evaluations: u32,
    /// Accepted steps.
    pub accepted_steps: u32,
    /// An accepted step fell below `stop_step`.
    pub converged: bool,
    /// Points with a usable residual at the start and at the end.
    pub usable_points: (usize, usize),
    /// Robust cost at the end, at the final scales (dimensionless; for logs).
    pub cost: f64,
}

/// A previous frame's (smoothed) intensity image at its tracked pose: the reference of the
/// frame-to-frame photometric residual `I_ref(π(T_ref⁻¹·T·p_c)) − I_obs`. The image gradient is
/// central differences at the four pixels around the projection, interpolated bilinearly like the
/// intensity (crate::intensity).
#[derive(Clone, Copy, Debug)]
pub struct ReferenceImage<'a> {
    camera: PinholeCamera,
    intensity: &'a [f32],
    ref_from_world: Se3,
}

impl<'a> ReferenceImage<'a> {
    /// The reference of an intensity image (row-major, `camera`'s size) seen from `world_from_cam`;
    /// `None` when the sizes disagree.
    pub fn new(camera: &PinholeCamera, intensity: &'a [f32], world_from_cam: &Se3) -> Option<Self> {
        (intensity.len() == camera.num_pixels() && camera.width >= 4 && camera.height >= 4).then(|| Self {
            camera: *camera,
            intensity,
            ref_from_world: world_from_cam.inverse(),
        })
    }

    /// Where `p_world` projects: the top-left pixel of its 2 × 2 neighbourhood, the bilinear
    /// fractions and the point in the reference camera; `None` behind the camera or where the
    /// neighbourhood leaves the gradient's support (one pixel in from the border).
    fn locate(&self, p_world: &Vec3) -> Option<Tap> {
        let p_ref = self.ref_from_world.transform_point(p_world);
        let (u, v) = self.camera.project(&p_ref)?;
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        if !(u >= 1.0 && v >= 1.0 && u < (w - 2) as f64 && v < (h - 2) as f64) {
            return None;
        }
        let (c0, r0) = (u.floor() as usize, v.floor() as usize);
        Some(Tap { pixel: r0 * w + c0, frac: (u - c0 as f64, v - r0 as f64), p_ref })
    }

    /// Intensity and its gradient with respect to the world point at a located projection.
    fn read(&self, tap: &Tap) -> (f64, Vec3) {
        let (w, i, (a, b), p) = (self.camera.width as usize, tap.pixel, tap.frac, tap.p_ref);
        let taps = [(i, (1.0 - a) * (1.0 - b)), (i + 1, a * (1.0 - b)), (i + w, (1.0 - a) * b), (i + w + 1, a * b)];
        let (mut value, mut gu, mut gv) = (0.0, 0.0, 0.0);
        for (k, wt) in taps {
            let g = crate::intensity::central_difference(self.intensity, w, k);
            value += wt * f64::from(self.intensity[k]);
            gu += wt * f64::from(g[0]);
            gv += wt * f64::from(g[1]);
        }
        // ∂I/∂p_ref through the projection, then to the world frame.
        let (fx, fy, z) = (self.camera.fx, self.camera.fy, p.z);
        let d_ref = Vec3::new(gu * fx / z, gv * fy / z, -(gu * fx * p.x + gv * fy * p.y) / (z * z));
        (value, self.ref_from_world.rotation.matrix().transpose() * d_ref)
    }

    /// [`Self::locate`] then [`Self::read`].
    #[cfg(test)]
    fn sample(&self, p_world: &Vec3) -> Option<(f64, Vec3)> {
        self.locate(p_world).map(|tap| self.read(&tap))
    }
}

/// A point's projection into the reference image.
#[derive(Clone, Copy, Debug)]
struct Tap {
    pixel: usize,
    frac: (f64, f64),
    p_ref: Vec3,
}

/// The three residual kinds of a point.
const TERMS: usize = 3;
/// Geometric: the SDF at the point, whitened by the depth noise σ(z).
const SDF: usize = 0;
/// Photometric against the map: intensity difference, unit σ (its robust scale sets its weight).
const PHOTO: usize = 1;
/// Photometric against the previous frame's image, unit σ.
const F2F: usize = 2;

/// The residuals of all points at one pose: per term, the residual divided by its σ (`None` when
/// unusable) and the gradient of the raw residual in the camera frame.
#[derive(Debug, Default)]
struct Evaluation {
    whitened: [Vec<Option<f64>>; TERMS],
    grad_cam: [Vec<Vec3>; TERMS],
}

impl Evaluation {
    fn usable(&self) -> usize {
        self.whitened[SDF].iter().filter(|r| r.is_some()).count()
    }
}

/// Smallest robust scale per term: the sensor's σ(z) for the SDF (residuals cannot be trusted
/// below the depth noise), and 2/255 for the intensities (8-bit quantisation).
const SCALE_FLOOR: [f64; TERMS] = [1.0, 2.0 / 255.0, 2.0 / 255.0];

/// The whitened value an unusable residual counts with: a saturated SDF, an intensity off by 1.
fn saturated(term: usize, d: &DepthPoint, p: &GnParams) -> f64 {
    if term == SDF { p.max_residual_m / d.sigma_m } else { 1.0 }
}

/// The relative weight of a term in the cost and the normal equations.
fn term_weight(term: usize, p: &GnParams) -> f64 {
    match term {
        SDF => 1.0,
        PHOTO => p.photometric_weight,
        _ => p.frame_to_frame_weight,
    }
}

/// Whether a term enters the cost (the SDF always; the others when switched on and possible).
fn term_active(term: usize, p: &GnParams, reference: Option<&ReferenceImage>) -> bool {
    match term {
        SDF => true,
        PHOTO => p.photometric,
        _ => p.frame_to_frame_weight > 0.0 && reference.is_some(),
    }
}

/// σ of a term's raw residual for point `d`.
fn sigma(term: usize, d: &DepthPoint) -> f64 {
    if term == SDF { d.sigma_m } else { 1.0 }
}

/// Reusable buffers of the refinement.
#[derive(Debug, Default)]
pub struct PoseGaussNewton {
    points_world: Vec<[f32; 3]>,
    samples: Vec<PointSample>,
    abs_whitened: Vec<f64>,
    taps: Vec<Option<Tap>>,
    read_order: Vec<u64>,
    reference_reads: Vec<Option<(f64, Vec3)>>,
}

impl PoseGaussNewton {
    /// Bytes held by the buffers.
    pub fn memory_bytes(&self) -> usize {
        self.points_world.capacity() * size_of::<[f32; 3]>()
            + self.samples.capacity() * size_of::<PointSample>()
            + self.abs_whitened.capacity() * size_of::<f64>()
            + self.taps.capacity() * size_of::<Option<Tap>>()
            + self.read_order.capacity() * size_of::<u64>()
            + self.reference_reads.capacity() * size_of::<Option<(f64, Vec3)>>()
    }

    fn evaluate(
        &mut self,
        model: &dyn SceneQuery,
        points: &[DepthPoint],
        pose: &Se3,
        p: &GnParams,
        reference: Option<&ReferenceImage>,
        out: &mut Evaluation,
    ) -> Result<(), SlamError> {
        // The frame-to-frame kind locates each point in the reference image from the same world point.
        let reference = reference.filter(|_| p.frame_to_frame_weight > 0.0);
        self.points_world.clear();
        self.taps.clear();
        for d in points {
            let w = pose.transform_point(&d.p_cam);
            self.points_world.push([w.x as f32, w.y as f32, w.z as f32]);
            if let Some(r) = reference {
                self.taps.push(r.locate(&w));
            }
        }
        self.samples.resize(points.len(), PointSample::default());
        model.query_point_grads(&self.points_world, &mut self.samples)?;
        let r_t = pose.rotation.matrix().transpose();
        let vec3 = |g: [f32; 3]| Vec3::new(f64::from(g[0]), f64::from(g[1]), f64::from(g[2]));
        // The reference image is read in image order (the values do not depend on it): points at
        // random pixels would miss the cache on nearly every read, as the field query between two
        // evaluations evicts the image.
        // Empty when the kind is off, so that every point reads as unusable there at no cost.
        self.reference_reads.clear();
        if let Some(r) = reference {
            self.reference_reads.resize(points.len(), None);
            // Keys pixel · 2³² + point: sorting them orders the reads by pixel.
            self.read_order.clear();
            self.read_order.extend(
                self.taps.iter().enumerate().filter_map(|(k, t)| t.map(|t| ((t.pixel as u64) << 32) | k as u64)),
            );
            self.read_order.sort_unstable();
            for key in &self.read_order {
                let k = (key & 0xffff_ffff) as usize;
                self.reference_reads[k] = self.taps[k].map(|t| r.read(&t));
            }
        }
        for t in 0..TERMS {
            out.whitened[t].clear();
            out.grad_cam[t].clear();
        }
        for (k, (s, d)) in self.samples.iter().zip(points).enumerate() {
            let r = f64::from(s.sdf_m);
            let (g, gi) = (vec3(s.grad_world), vec3(s.intensity_grad_world));
            let on_surface = s.inside && r.is_finite() && r.abs() < p.max_residual_m && g.iter().all(|x| x.is_finite());
            let ri = f64::from(s.intensity) - d.intensity;
            let photo = p.photometric && on_surface && ri.is_finite() && gi.iter().all(|x| x.is_finite());
            out.whitened[SDF].push(on_surface.then(|| r / d.sigma_m));
            out.grad_cam[SDF].push(if on_surface { r_t * g } else { Vec3::zeros() });
            out.whitened[PHOTO].push(photo.then_some(ri));
            out.grad_cam[PHOTO].push(if photo { r_t * gi } else { Vec3::zeros() });
            let f2f = self
                .reference_reads
                .get(k)
                .copied()
                .flatten()
                .map(|(value, g)| (value - d.smooth_intensity, g))
                .filter(|(r, g)| r.is_finite() && g.iter().all(|x| x.is_finite()));
            out.whitened[F2F].push(f2f.map(|(r, _)| r));
            out.grad_cam[F2F].push(f2f.map_or(Vec3::zeros(), |(_, g)| r_t * g));
        }
        Ok(())
    }

    /// Per term, the robust scale of its usable whitened residuals, floored at the measurement's
    /// own resolution (so that a near-perfect fit of one term does not silence the other).
    fn scales(&mut self, e: &Evaluation) -> [f64; TERMS] {
        std::array::from_fn(|t| {
            self.abs_whitened.clear();
            self.abs_whitened.extend(e.whitened[t].iter().flatten());
            mad_scale(&mut self.abs_whitened).map_or(SCALE_FLOOR[t], |s| s.max(SCALE_FLOOR[t]))
        })
    }

    /// Refines `init` so that `points` (camera frame) land on the zero level set of `model` (and,
    /// with `photometric`, match its intensity; with a `reference` and a frame-to-frame weight,
    /// match the reference image where they project into it).
    pub fn refine(
        &mut self,
        model: &dyn SceneQuery,
        points: &[DepthPoint],
        init: Se3,
        p: &GnParams,
        reference: Option<&ReferenceImage>,
    ) -> Result<GnResult, SlamError> {
        let mut current = Evaluation::default();
        self.evaluate(model, points, &init, p, reference, &mut current)?;
        let mut result = GnResult {
            world_from_cam: init,
            evaluations: 1,
            accepted_steps: 0,
            converged: false,
            usable_points: (current.usable(), current.usable()),
            cost: f64::NAN,
        };
        if current.usable() < 6 {
            return Ok(result); // too few constraints for six unknowns: keep the guess
        }
        let info = p.prior_information();
        let has_prior = info.iter().any(|&w| w > 0.0);
        let guess_inv = init.inverse();
        // A pose's departure from the guess (zero without a prior), kept for the current pose.
        let departure = |pose: &Se3| if has_prior { (guess_inv * *pose).log() } else { Tangent6::zeros() };
        let mut current_departure = departure(&init);
        let mut scales = self.scales(&current);
        let mut cost = robust_cost(points, &current, &scales, p, reference);
        let mut lambda = 0.0f64;
        let mut candidate = Evaluation::default();
        for _ in 0..p.max_steps {
            let (mut h, mut b) = normal_equations(points, &current, &scales, p);
            if has_prior {
                add_prior(&info, &current_departure, &mut h, &mut b);
            }
            let Some(delta) = solve_damped(&h, &b, lambda) else {
                lambda = (lambda * 10.0).max(1e-4);
                continue;
            };
            let pose = result.world_from_cam * Se3::exp(&delta);
            self.evaluate(model, points, &pose, p, reference, &mut candidate)?;
            result.evaluations += 1;
            let candidate_departure = departure(&pose);
            let candidate_prior_cost = prior_cost(&info, &candidate_departure);
            let new_cost = robust_cost(points, &candidate, &scales, p, reference) + candidate_prior_cost;
            if new_cost < cost {
                result.world_from_cam = pose;
                result.accepted_steps += 1;
                std::mem::swap(&mut current, &mut candidate);
                // The new pose's scales; both poses were compared at the old ones.
                scales = self.scales(&current);
                current_departure = candidate_departure;
                cost = robust_cost(points, &current, &scales, p, reference) + candidate_prior_cost;
                lambda = if lambda <= 1e-4 { 0.0 } else { lambda * 0.1 };
                let (rho, phi) = (delta.fixed_rows::<3>(0).norm(), delta.fixed_rows::<3>(3).norm());
                if rho < p.stop_step && phi < p.stop_step {
                    result.converged = true;
                    break;
                }
            } else {
                lambda = (lambda * 10.0).max(1e-4);
            }
        }
        result.usable_points.1 = current.usable();
        result.cost = cost;
        Ok(result)
    }
}

/// Σ over terms of the term's weight times Σ over points of ρ_k(u/ŝ), for the whitened residual u
/// and the term's scale ŝ; unusable residuals count as saturated.
fn robust_cost(
    points: &[DepthPoint],
    e: &Evaluation,
    scales: &[f64; TERMS],
    p: &GnParams,
    reference: Option<&ReferenceImage>,
) -> f64 {
    (0..TERMS)
        .filter(|&t| term_active(t, p, reference))
        .map(|t| {
            let u = |(d, w): (&DepthPoint, &Option<f64>)| w.unwrap_or_else(|| saturated(t, d, p)) / scales[t];
            term_weight(t, p) * points.iter().zip(&e.whitened[t]).map(|x| huber_cost(u(x), p.huber_k)).sum::<f64>()
        })
        .sum()
}

/// H = Σ w JᵀJ and b = Σ w Jᵀr over the usable residuals, summed in point order, with the IRLS
/// weight w = λ_t·ω_k(u/ŝ)/(σ·ŝ)² of the raw residual r = u·σ (λ_t the term's weight).
fn normal_equations(points: &[DepthPoint], e: &Evaluation, scales: &[f64; TERMS], p: &GnParams) -> (Mat6, Tangent6) {
    let (mut h, mut b) = (Mat6::zeros(), Tangent6::zeros());
    for (t, &scale) in scales.iter().enumerate() {
        let term = term_weight(t, p);
        for ((d, u), g) in points.iter().zip(&e.whitened[t]).zip(&e.grad_cam[t]) {
            let Some(u) = *u else { continue };
            let s = sigma(t, d) * scale;
            let r = u * sigma(t, d);
            let w = term * point_weight(r, s, p.huber_k);
            let pxg = d.p_cam.cross(g);
            let j = Tangent6::new(g.x, g.y, g.z, pxg.x, pxg.y, pxg.z);
            h += w * j * j.transpose();
            b += (w * r) * j;
        }
    }
    (h, b)
}

/// δ = −(H + λ·diag(H))⁻¹·b, `None` when the damped system is not positive definite.
fn solve_damped(h: &Mat6, b: &Tangent6, lambda: f64) -> Option<Tangent6> {
    let mut a = *h;
    for i in 0..6 {
        a[(i, i)] *= 1.0 + lambda;
    }
    let delta = a.cholesky()?.solve(&-b);
    delta.iter().all(|x| x.is_finite()).then_some(delta)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DepthNoiseConfig;
    use s3slam_math::{PinholeCamera, So3};
    use s3slam_render::RenderedView;

    /// Three balls at non-collinear centres (together they fix all six degrees of freedom), with
    /// the exact SDF of the nearest ball and its gradient, evaluated in f64.
    struct Balls {
        centres: [Vec3; 3],
        radius: f64,
    }

    impl Balls {
        fn sdf(&self, p: &Vec3) -> (f64, Vec3) {
            let c = self.centres.iter().min_by(|a, b| (p - *a).norm().total_cmp(&(p - *b).norm())).unwrap();
            let u = p - c;
            (u.norm() - self.radius, u / u.norm())
        }
    }

    impl SceneQuery for Balls {
        fn param_count(&self) -> usize {
            0
        }
        fn param_bytes(&self) -> usize {
            0
        }
        fn query_sdf_m(&self, p: &[[f32; 3]], out: &mut [f32]) -> Result<(), SlamError> {
            for (o, q) in out.iter_mut().zip(p) {
                *o = self.sdf(&Vec3::new(q[0].into(), q[1].into(), q[2].into())).0 as f32;
            }
            Ok(())
        }
        fn query_rgb(&self, _: &[[f32; 3]], _: &mut [[f32; 3]]) -> Result<(), SlamError> {
            Err(crate::test_support::not_modelled("Balls", "colour"))
        }
        fn query_point_grads(&self, p: &[[f32; 3]], out: &mut [PointSample]) -> Result<(), SlamError> {
            for (o, q) in out.iter_mut().zip(p) {
                let (s, g) = self.sdf(&Vec3::new(q[0].into(), q[1].into(), q[2].into()));
                let q = Vec3::new(q[0].into(), q[1].into(), q[2].into());
                *o = PointSample {
                    sdf_m: s as f32,
                    grad_world: [g.x as f32, g.y as f32, g.z as f32],
                    intensity: intensity(&q) as f32,
                    intensity_grad_world: INTENSITY_SLOPE.map(|x| x as f32),
                    inside: true,
                };
            }
            Ok(())
        }
        fn render_view(&self, _: &PinholeCamera, _: &Se3) -> Result<RenderedView, SlamError> {
            Err(crate::test_support::not_modelled("Balls", "images"))
        }
        fn memory_bytes(&self) -> Vec<(&'static str, usize)> {
            Vec::new()
        }
        fn phase_times_s(&self) -> Vec<(&'static str, f64)> {
            Vec::new()
        }
    }

    /// The test scene's intensity: a linear ramp (exact gradient).
    const INTENSITY_SLOPE: [f64; 3] = [0.3, -0.2, 0.1];

    fn intensity(p: &Vec3) -> f64 {
        0.5 + INTENSITY_SLOPE[0] * p.x + INTENSITY_SLOPE[1] * p.y + INTENSITY_SLOPE[2] * p.z
    }

    fn balls() -> Balls {
        Balls {
            centres: [Vec3::new(0.0, 0.0, 2.0), Vec3::new(0.7, -0.2, 2.6), Vec3::new(-0.5, 0.5, 2.4)],
            radius: 0.35,
        }
    }

    /// Points on the balls' surfaces seen from `world_from_cam`, as camera-frame points.
    fn surface_points(b: &Balls, world_from_cam: &Se3) -> Vec<DepthPoint> {
        let cam_from_world = world_from_cam.inverse();
        let mut pts = Vec::new();
        for (k, c) in b.centres.iter().enumerate() {
            for i in 0..60 {
                // A spiral on the cap that faces the camera (−z of the world, where it sits).
                let a = i as f64 * 2.399963 + k as f64;
                let polar = 1.2 * ((i as f64 + 0.5) / 60.0).sqrt();
                let n = Vec3::new(polar.sin() * a.cos(), polar.sin() * a.sin(), -polar.cos());
                let p_world = c + b.radius * n;
                let p_cam = cam_from_world.transform_point(&p_world);
                pts.push(DepthPoint {
                    p_cam,
                    sigma_m: DEFAULT_NOISE.sigma_m(p_cam.z),
                    intensity: intensity(&p_world),
                    smooth_intensity: intensity(&p_world),
                });
            }
        }
        pts
    }

    /// The config's default: Nguyen et al.'s Kinect v1 model.
    const DEFAULT_NOISE: DepthNoiseConfig = DepthNoiseConfig { base_m: 0.0012, quad_per_m: 0.0019, z0_m: 0.4 };

    fn params() -> GnParams {
        GnParams {
            max_steps: 20,
            huber_k: 1.345,
            max_residual_m: 0.09,
            stop_step: 1e-9,
            photometric: false,
            photometric_weight: 1.0,
            prior_sigma_m: 0.0,
            prior_sigma_rad: 0.0,
            frame_to_frame_weight: 0.0,
        }
    }

    #[test]
    fn sigma_and_weights_match_hand_computed_values() {
        // σ(1.4) = 0.0012 + 0.0019·1² = 0.0031 m; σ(0.4) = 0.0012; σ(2.4) = 0.0012 + 0.0019·4 = 0.0088.
        assert!((DEFAULT_NOISE.sigma_m(1.4) - 0.0031).abs() < 1e-15);
        assert!((DEFAULT_NOISE.sigma_m(0.4) - 0.0012).abs() < 1e-15);
        assert!((DEFAULT_NOISE.sigma_m(2.4) - 0.0088).abs() < 1e-15);
        // Inside the Huber threshold the weight is 1/σ²: r = 2 mm at σ = 3.1 mm (u = 0.645 < 1.345).
        assert!((point_weight(0.002, 0.0031, 1.345) - 1.0 / (0.0031 * 0.0031)).abs() < 1e-6);
        // Beyond it, c/|u|/σ²: r = −1 cm at σ = 3.1 mm, u = −3.2258, weight = 1.345/3.2258/σ².
        let expected = 1.345 / (0.01 / 0.0031) / (0.0031 * 0.0031);
        assert!((point_weight(-0.01, 0.0031, 1.345) - expected).abs() < 1e-6 * expected);
        // A far point weighs less than a near one with the same residual: (3.1/8.8)² = 0.124.
        let ratio = point_weight(0.001, DEFAULT_NOISE.sigma_m(2.4), 1.345) / point_weight(0.001, 0.0031, 1.345);
        assert!((ratio - (0.0031f64 / 0.0088).powi(2)).abs() < 1e-12);
        assert_eq!(huber_cost(3.0, 1.0), 2.5);
        assert_eq!(huber_cost(-0.5, 1.0), 0.125);
        assert!((mad_scale(&mut [1.0, -2.0, 3.0]).unwrap() - 2.0 * 1.4826).abs() < 1e-12);
    }

    #[test]
    fn the_jacobian_matches_finite_differences_of_the_residual() {
        let b = balls();
        let pose = Se3::new(So3::exp(&Vec3::new(0.05, -0.1, 0.02)), Vec3::new(0.03, 0.01, -0.02));
        let p_cam = Vec3::new(0.1, -0.05, 1.7);
        let (_, g_world) = b.sdf(&pose.transform_point(&p_cam));
        let g = pose.rotation.matrix().transpose() * g_world;
        let pxg = p_cam.cross(&g);
        let j = Tangent6::new(g.x, g.y, g.z, pxg.x, pxg.y, pxg.z);
        for i in 0..6 {
            let mut d = Tangent6::zeros();
            d[i] = 1e-6;
            let r = |d: &Tangent6| b.sdf(&(pose * Se3::exp(d)).transform_point(&p_cam)).0;
            let fd = (r(&d) - r(&-d)) / 2e-6;
            assert!((fd - j[i]).abs() < 1e-7, "component {i}: fd {fd} vs {}", j[i]);
        }
    }

    /// The balls seen from a known pose, and a guess 3 cm and 2° off it, as a constant-velocity guess of
    /// a fast frame may be: (scene, truth, points, offset of the guess).
    fn known_offset_case() -> (Balls, Se3, Vec<DepthPoint>, Se3) {
        let b = balls();
        let truth = Se3::new(So3::exp(&Vec3::new(0.02, -0.03, 0.01)), Vec3::new(0.05, -0.02, 0.1));
        let points = surface_points(&b, &truth);
        (b, truth, points, Se3::exp(&Tangent6::new(0.02, -0.015, 0.01, 0.02, 0.025, -0.015)))
    }

    #[test]
    fn gauss_newton_recovers_a_known_pose_offset() {
        let (b, truth, points, offset) = known_offset_case();
        let r = PoseGaussNewton::default().refine(&b, &points, truth * offset, &params(), None).unwrap();
        let err = (truth.inverse() * r.world_from_cam).log();
        assert!(err.norm() < 1e-6, "pose error {err:?} after {} evaluations", r.evaluations);
        assert!(r.converged && r.accepted_steps >= 2, "{r:?}");
        assert_eq!(r.usable_points.1, points.len());
    }

    #[test]
    fn with_the_photometric_term_it_still_recovers_the_pose_exactly() {
        let b = balls();
        let truth = Se3::new(So3::exp(&Vec3::new(-0.01, 0.02, 0.03)), Vec3::new(-0.03, 0.04, 0.02));
        let points = surface_points(&b, &truth);
        let offset = Se3::exp(&Tangent6::new(-0.015, 0.02, 0.01, -0.02, 0.01, 0.02));
        let p = GnParams { photometric: true, ..params() };
        let r = PoseGaussNewton::default().refine(&b, &points, truth * offset, &p, None).unwrap();
        let err = (truth.inverse() * r.world_from_cam).log();
        assert!(err.norm() < 1e-6, "pose error {err:?}: {r:?}");
        // A wrong observed intensity moves the photometric optimum, so the term is really used:
        // with every observation 0.05 too bright the solution is pulled off the truth.
        let brighter: Vec<DepthPoint> =
            points.iter().map(|d| DepthPoint { intensity: d.intensity + 0.05, ..*d }).collect();
        let r = PoseGaussNewton::default().refine(&b, &brighter, truth, &p, None).unwrap();
        assert!((truth.inverse() * r.world_from_cam).log().norm() > 1e-4, "{r:?}");
    }

    #[test]
    fn the_photometric_weight_scales_its_terms_in_the_normal_equations_and_cost() {
        // One point at p = (0, 0, 2) with σ = 4 mm, SDF residual 2 mm with gradient (0, 0, 1), and
        // intensity residual 0.01 with gradient (1, 0, 0); both inside Huber's threshold (scales 1 and
        // 0.02), so the IRLS weights are 1/σ² = 62 500 (SDF) and λ/0.02² = 2 500·λ (photometric).
        let point =
            DepthPoint { p_cam: Vec3::new(0.0, 0.0, 2.0), sigma_m: 0.004, intensity: 0.5, smooth_intensity: 0.5 };
        let e = Evaluation {
            whitened: [vec![Some(0.002 / 0.004)], vec![Some(0.01)], vec![None]],
            grad_cam: [vec![Vec3::new(0.0, 0.0, 1.0)], vec![Vec3::new(1.0, 0.0, 0.0)], vec![Vec3::zeros()]],
        };
        let scales = [1.0, 0.02, SCALE_FLOOR[F2F]];
        let p = |lambda: f64| GnParams { photometric: true, photometric_weight: lambda, ..params() };
        for lambda in [0.0, 1.0, 20.0] {
            let (h, b) = normal_equations(&[point], &e, &scales, &p(lambda));
            // J_sdf = [g; p × g] = [0, 0, 1, 0, 0, 0]; J_photo = [1, 0, 0, 0, 2, 0] (p × x̂ = (0, 2, 0)).
            let (w_sdf, w_photo) = (62_500.0, 2_500.0 * lambda);
            assert!((h[(2, 2)] - w_sdf).abs() < 1e-6, "{lambda}: {h}");
            assert!((h[(0, 0)] - w_photo).abs() < 1e-6 && (h[(0, 4)] - 2.0 * w_photo).abs() < 1e-6);
            assert!((h[(4, 4)] - 4.0 * w_photo).abs() < 1e-6, "{lambda}: {h}");
            assert!((b[2] - w_sdf * 0.002).abs() < 1e-9 && (b[0] - w_photo * 0.01).abs() < 1e-9, "{b}");
            assert!((b[4] - 2.0 * w_photo * 0.01).abs() < 1e-9);
            // Cost: ρ(0.5) + λ·ρ(0.01/0.02) = 0.125 + 0.125·λ.
            let cost = robust_cost(&[point], &e, &scales, &p(lambda), None);
            assert!((cost - 0.125 * (1.0 + lambda)).abs() < 1e-12, "{lambda}: {cost}");
        }
    }

    /// How far observations 0.05 too bright pull the pose off the truth, started at the truth, under `p`
    /// (with the photometric term on).
    fn pull_of_brighter_intensities(p: GnParams) -> f64 {
        let b = balls();
        let truth = Se3::new(So3::exp(&Vec3::new(-0.01, 0.02, 0.03)), Vec3::new(-0.03, 0.04, 0.02));
        let brighter: Vec<DepthPoint> =
            surface_points(&b, &truth).iter().map(|d| DepthPoint { intensity: d.intensity + 0.05, ..*d }).collect();
        let p = GnParams { photometric: true, ..p };
        let r = PoseGaussNewton::default().refine(&b, &brighter, truth, &p, None).unwrap();
        (truth.inverse() * r.world_from_cam).log().norm()
    }

    #[test]
    fn a_heavier_photometric_weight_follows_the_intensities_further() {
        // Observations 0.05 too bright pull the photometric optimum off the truth: not at all with
        // weight 0 (the SDF alone fixes the pose), more with each heavier weight.
        let pull = |lambda: f64| pull_of_brighter_intensities(GnParams { photometric_weight: lambda, ..params() });
        let pulls = [0.0, 1.0, 20.0].map(pull);
        assert!(pulls[0] < 1e-9, "{pulls:?}");
        assert!(pulls[1] > 1e-4 && pulls[2] > 1.5 * pulls[1], "{pulls:?}");
    }

    #[test]
    fn the_motion_prior_adds_its_information_to_the_normal_equations_and_cost() {
        // σ = 1 cm and 0.02 rad: information 1e4 per translation axis, 2 500 per rotation axis.
        let p = GnParams { prior_sigma_m: 0.01, prior_sigma_rad: 0.02, ..params() };
        let info = p.prior_information();
        assert_eq!(info, Tangent6::new(1e4, 1e4, 1e4, 2500.0, 2500.0, 2500.0));
        let xi = Tangent6::new(0.01, -0.02, 0.0, 0.01, 0.0, -0.04);
        let (mut h, mut b) = (Mat6::identity(), Tangent6::zeros());
        add_prior(&info, &xi, &mut h, &mut b);
        let expected_h = Mat6::from_diagonal(&Tangent6::new(1e4 + 1.0, 1e4 + 1.0, 1e4 + 1.0, 2501.0, 2501.0, 2501.0));
        assert!((h - expected_h).abs().max() < 1e-9, "{h}");
        assert!((b - Tangent6::new(100.0, -200.0, 0.0, 25.0, 0.0, -100.0)).abs().max() < 1e-9, "{b}");
        // ½·(1e4·(1e-4 + 4e-4) + 2 500·(1e-4 + 1.6e-3)) = ½·(5 + 4.25).
        assert!((prior_cost(&info, &xi) - 4.625).abs() < 1e-12);
        // Off (σ 0) or infinite σ: no information at all.
        assert_eq!(params().prior_information(), Tangent6::zeros());
        let inf = GnParams { prior_sigma_m: f64::INFINITY, ..params() };
        assert_eq!(inf.prior_information(), Tangent6::zeros());
    }

    #[test]
    fn the_prior_gradient_matches_finite_differences_of_its_cost() {
        // b = info ∘ ξ is the gradient of ½·Σ info_i·ξ_i² with respect to a right increment δ, to first
        // order in ξ (the log's Jacobian is I + O(ξ)): at |ξ| ≈ 3e-3 it matches central differences to
        // 0.5 % of its largest entry.
        let info = GnParams { prior_sigma_m: 0.01, prior_sigma_rad: 0.02, ..params() }.prior_information();
        let xi = Tangent6::new(2e-3, -1e-3, 1.5e-3, -1e-3, 2e-3, 0.5e-3);
        let (mut h, mut b) = (Mat6::zeros(), Tangent6::zeros());
        add_prior(&info, &xi, &mut h, &mut b);
        let cost_at = |d: &Tangent6| prior_cost(&info, &(Se3::exp(&xi) * Se3::exp(d)).log());
        for i in 0..6 {
            let mut d = Tangent6::zeros();
            d[i] = 1e-7;
            let fd = (cost_at(&d) - cost_at(&-d)) / 2e-7;
            assert!((fd - b[i]).abs() < 5e-3 * b.amax(), "component {i}: fd {fd} vs {}", b[i]);
        }
    }

    #[test]
    fn a_weak_prior_leaves_a_well_constrained_pose_where_the_points_put_it() {
        // The main recovery case with a 1 cm / 1° prior about the 3 cm / 2° wrong guess. The 180 points
        // carry about 1e6 information per translation axis against the prior's 1e4, less on rotation (each
        // ball's SDF is blind to turns about its centre), so the prior keeps the solution within 5 % of the
        // guess's error from the truth (1.7 mm of 44 mm here), and does pull it.
        let (b, truth, points, offset) = known_offset_case();
        let p = GnParams { prior_sigma_m: 0.01, prior_sigma_rad: 1f64.to_radians(), ..params() };
        let r = PoseGaussNewton::default().refine(&b, &points, truth * offset, &p, None).unwrap();
        let err = (truth.inverse() * r.world_from_cam).log().norm();
        assert!(err < 0.05 * offset.log().norm() && err > 1e-9, "pose error {err} of {}", offset.log().norm());
        assert!(r.converged, "{r:?}");
    }

    #[test]
    fn the_prior_trades_the_guess_against_the_points() {
        // Observations 0.05 too bright pull the pose off the truth, which is also the guess. No prior:
        // the full pull; a very tight prior (10 µm, 10 µrad): the guess; 1 cm / 1°: in between.
        let pull = |sigma_m: f64, sigma_rad: f64| {
            pull_of_brighter_intensities(GnParams { prior_sigma_m: sigma_m, prior_sigma_rad: sigma_rad, ..params() })
        };
        let (free, tight, weak) = (pull(0.0, 0.0), pull(1e-5, 1e-5), pull(0.01, 1f64.to_radians()));
        assert!(free > 1e-4, "{free}");
        assert!(tight < 1e-3 * free, "{tight} vs {free}");
        assert!(weak < free && weak > tight, "{weak} between {tight} and {free}");
    }

    #[test]
    fn outliers_do_not_pull_the_pose_and_unusable_points_are_ignored() {
        let b = balls();
        let truth = Se3::new(So3::exp(&Vec3::new(0.0, 0.05, 0.0)), Vec3::new(0.0, 0.0, 0.05));
        let mut points = surface_points(&b, &truth);
        // 10 % of the points 3 cm in front of the surface (a moving object), 5 far off in free space.
        for d in points.iter_mut().step_by(10) {
            d.p_cam *= 1.0 - 0.03 / d.p_cam.norm();
        }
        for k in 0..5 {
            points.push(DepthPoint {
                p_cam: Vec3::new(0.1 * k as f64, 0.0, 0.5),
                sigma_m: 0.002,
                intensity: 0.0,
                smooth_intensity: 0.0,
            });
        }
        let offset = Se3::exp(&Tangent6::new(0.01, 0.01, -0.01, 0.01, -0.01, 0.01));
        let r = PoseGaussNewton::default().refine(&b, &points, truth * offset, &params(), None).unwrap();
        let err = (truth.inverse() * r.world_from_cam).log();
        // Least squares would be pulled by about the outliers' share of 3 cm; Huber stays within 2 mm.
        assert!(err.fixed_rows::<3>(0).norm() < 2e-3, "{err:?}");
        assert!(r.usable_points.1 <= points.len() - 5, "the free-space points saturate: {r:?}");
    }

    #[test]
    fn too_few_points_keep_the_guess() {
        let b = balls();
        let points = surface_points(&b, &Se3::identity())[..5].to_vec();
        let init = Se3::exp(&Tangent6::new(0.01, 0.0, 0.0, 0.0, 0.0, 0.0));
        let r = PoseGaussNewton::default().refine(&b, &points, init, &params(), None).unwrap();
        assert_eq!((r.world_from_cam, r.evaluations, r.accepted_steps), (init, 1, 0));
    }

    /// A smooth intensity pattern (periods of 60–90 px) on a 160 × 120 image.
    struct SmoothImage {
        camera: PinholeCamera,
        intensity: Vec<f32>,
    }

    fn smooth_image() -> SmoothImage {
        let camera = PinholeCamera::new(160, 120, 150.0, 150.0, 79.5, 59.5).unwrap();
        let intensity: Vec<f32> = (0..120)
            .flat_map(|row| (0..160).map(move |col| (col, row)))
            .map(|(col, row): (i32, i32)| 0.5 + 0.3 * ((col as f32) * 0.07).sin() * ((row as f32) * 0.1 + 0.3).cos())
            .collect();
        SmoothImage { camera, intensity }
    }

    #[test]
    fn the_reference_image_gradient_matches_finite_differences() {
        // The gradient is central differences interpolated bilinearly, the value bilinear: on a
        // pattern this smooth they agree with the value's finite differences to 2 %.
        let img = smooth_image();
        let ref_pose = Se3::new(So3::exp(&Vec3::new(0.02, -0.01, 0.03)), Vec3::new(0.05, 0.0, -0.1));
        let reference = ReferenceImage::new(&img.camera, &img.intensity, &ref_pose).unwrap();
        let pose = Se3::new(So3::exp(&Vec3::new(0.01, 0.02, -0.02)), Vec3::new(0.02, -0.03, 0.0));
        for p_cam in [Vec3::new(0.1, -0.05, 1.7), Vec3::new(-0.3, 0.2, 1.2), Vec3::new(0.25, 0.1, 2.3)] {
            let r = |d: &Tangent6| reference.sample(&(pose * Se3::exp(d)).transform_point(&p_cam)).unwrap().0;
            let (_, g_world) = reference.sample(&pose.transform_point(&p_cam)).unwrap();
            let g = pose.rotation.matrix().transpose() * g_world;
            let pxg = p_cam.cross(&g);
            let j = Tangent6::new(g.x, g.y, g.z, pxg.x, pxg.y, pxg.z);
            let h = 2e-4; // a fraction of a pixel: the bilinear value is piecewise linear
            let fd = Tangent6::from_fn(|i, _| {
                let mut d = Tangent6::zeros();
                d[i] = h;
                (r(&d) - r(&-d)) / (2.0 * h)
            });
            assert!((fd - j).norm() < 0.02 * j.norm(), "point {p_cam:?}: fd {fd:?} vs {j:?}");
        }
        // Sizes that disagree are refused, and points that project off the image are unusable.
        assert!(ReferenceImage::new(&img.camera, &img.intensity[1..], &ref_pose).is_none());
        assert!(reference.sample(&ref_pose.transform_point(&Vec3::new(5.0, 0.0, 1.0))).is_none());
        assert!(reference.sample(&ref_pose.transform_point(&Vec3::new(0.0, 0.0, -1.0))).is_none());
    }

    /// Where the balls' pose ends when the points' observed intensities are the reference image's
    /// at `seen_from` (the SDF says `truth`), for a frame-to-frame weight: the distance to `truth`.
    fn pull_of_the_reference(weight: f64) -> (Se3, f64) {
        let b = balls();
        let img = smooth_image();
        let truth = Se3::new(So3::exp(&Vec3::new(0.02, -0.03, 0.01)), Vec3::new(0.05, -0.02, 0.1));
        let seen_from = truth * Se3::exp(&Tangent6::new(0.004, -0.003, 0.002, 0.003, -0.002, 0.002));
        let ref_pose = truth * Se3::exp(&Tangent6::new(0.01, 0.0, -0.01, 0.0, 0.01, 0.0));
        let reference = ReferenceImage::new(&img.camera, &img.intensity, &ref_pose).unwrap();
        let points: Vec<DepthPoint> = surface_points(&b, &truth)
            .into_iter()
            .filter_map(|d| {
                let (value, _) = reference.sample(&seen_from.transform_point(&d.p_cam))?;
                Some(DepthPoint { smooth_intensity: value, ..d })
            })
            .collect();
        assert!(points.len() > 50, "{} points see the reference", points.len());
        let p = GnParams { frame_to_frame_weight: weight, ..params() };
        let r = PoseGaussNewton::default().refine(&b, &points, truth, &p, Some(&reference)).unwrap();
        let d = |a: &Se3, b: &Se3| (a.inverse() * *b).log().norm();
        (r.world_from_cam, d(&r.world_from_cam, &truth) / d(&seen_from, &truth))
    }

    #[test]
    fn the_frame_to_frame_term_pulls_toward_the_pose_its_intensities_were_seen_from() {
        // Weight 0 is the SDF alone, bit for bit, and stays at the truth; heavier weights follow the
        // intensities further toward the pose they were seen from.
        let b = balls();
        let truth = Se3::new(So3::exp(&Vec3::new(0.02, -0.03, 0.01)), Vec3::new(0.05, -0.02, 0.1));
        let sdf_only = PoseGaussNewton::default().refine(&b, &surface_points(&b, &truth), truth, &params(), None);
        let (at_zero, pull_zero) = pull_of_the_reference(0.0);
        assert!(pull_zero < 1e-6, "{pull_zero}");
        assert_eq!(at_zero, sdf_only.unwrap().world_from_cam);
        let pulls: Vec<f64> = [0.1, 1.0, 100.0].into_iter().map(|w| pull_of_the_reference(w).1).collect();
        assert!(pulls[0] > 1e-3 && pulls[0] < pulls[1] && pulls[1] < pulls[2], "{pulls:?}");
        assert!(pulls[2] < 1.05, "{pulls:?}");
    }

    #[test]
    fn evaluation_reads_the_reference_in_image_order_with_the_same_values() {
        // `evaluate` reads the reference image sorted by pixel; each point's residual and gradient
        // must be what `sample` gives it in point order, bit for bit.
        let b = balls();
        let img = smooth_image();
        let truth = Se3::new(So3::exp(&Vec3::new(0.02, -0.03, 0.01)), Vec3::new(0.05, -0.02, 0.1));
        let ref_pose = truth * Se3::exp(&Tangent6::new(0.01, 0.0, -0.01, 0.0, 0.01, 0.0));
        let reference = ReferenceImage::new(&img.camera, &img.intensity, &ref_pose).unwrap();
        let points: Vec<DepthPoint> =
            surface_points(&b, &truth).into_iter().map(|d| DepthPoint { smooth_intensity: 0.4, ..d }).collect();
        let p = GnParams { frame_to_frame_weight: 1.0, ..params() };
        let mut e = Evaluation::default();
        PoseGaussNewton::default().evaluate(&b, &points, &truth, &p, Some(&reference), &mut e).unwrap();
        let r_t = truth.rotation.matrix().transpose();
        let mut usable = 0;
        for (k, d) in points.iter().enumerate() {
            let expected = reference.sample(&truth.transform_point(&d.p_cam));
            assert_eq!(e.whitened[F2F][k], expected.map(|(v, _)| v - 0.4), "point {k}");
            assert_eq!(e.grad_cam[F2F][k], expected.map_or(Vec3::zeros(), |(_, g)| r_t * g), "point {k}");
            usable += usize::from(expected.is_some());
        }
        assert!(usable > 50 && usable < points.len(), "{usable} of {} project inside", points.len());
    }
}

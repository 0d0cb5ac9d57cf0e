//! Area-uniform random points on a triangle mesh (the surface samples of the mesh
//! metrics): a face is drawn with probability proportional to its area, then a point uniformly
//! inside it. Seeded and chunked (one forked RNG stream per chunk), so the samples are identical
//! whatever the thread count.

use crate::EvalError;
use rayon::prelude::*;
use s3slam_math::{Rng, TriMesh, Vec3};

/// Samples per RNG stream.
const CHUNK: usize = 8192;

/// Checks that a mesh can be sampled and rendered: valid indices, finite vertices, at least one
/// face, positive finite area. `what` names the mesh in errors.
pub fn check_mesh(mesh: &TriMesh, what: &str) -> Result<f64, EvalError> {
    mesh.validate().map_err(|d| EvalError::bad_mesh(what, d.to_string()))?;
    if mesh.faces.is_empty() {
        return Err(EvalError::bad_mesh(what, "mesh has no faces"));
    }
    let area = mesh.area();
    if !(area.is_finite() && area > 0.0) {
        return Err(EvalError::bad_mesh(what, format!("mesh is degenerate (total area {area} m²)")));
    }
    Ok(area)
}

/// `n` area-uniform surface points of `mesh`, deterministic for a given `seed`.
pub fn sample_surface(mesh: &TriMesh, n: usize, seed: u64, what: &str) -> Result<Vec<Vec3>, EvalError> {
    check_mesh(mesh, what)?;
    if n == 0 {
        return Err(EvalError::BadOption("the number of surface samples must be at least 1".into()));
    }
    let mut cdf = Vec::with_capacity(mesh.faces.len());
    let mut total = 0.0;
    for f in 0..mesh.faces.len() {
        total += mesh.face_area(f);
        cdf.push(total);
    }
    let base = Rng::new(seed);
    let n_chunks = n.div_ceil(CHUNK);
    let chunks: Vec<Vec<Vec3>> = (0..n_chunks)
        .into_par_iter()
        .map(|c| {
            let mut rng = base.fork(c as u64);
            let count = CHUNK.min(n - c * CHUNK);
            (0..count)
                .map(|_| {
                    let u = rng.next_f64() * total;
                    // First face whose cumulative area exceeds u: zero-area faces are never drawn.
                    let f = cdf.partition_point(|&c| c <= u).min(cdf.len() - 1);
                    let [a, b, c] = mesh.triangle(f);
                    let (mut r1, mut r2) = (rng.next_f64(), rng.next_f64());
                    // Fold the unit square onto the triangle: uniform in the triangle.
                    if r1 + r2 > 1.0 {
                        (r1, r2) = (1.0 - r1, 1.0 - r2);
                    }
                    a + (b - a) * r1 + (c - a) * r2
                })
                .collect()
        })
        .collect();
    Ok(chunks.concat())
}

/// Expected mean nearest-neighbour distance (metres) from an independent query point to `n`
/// uniform samples on a surface of `area_m2`: 1 / (2·sqrt(ρ)) with ρ = n / area (2-D Poisson
/// process). This is the noise floor of point-to-point Acc/Comp (docs/model.md §Evaluation).
pub fn sampling_floor_m(area_m2: f64, n: usize) -> f64 {
    0.5 / (n as f64 / area_m2).sqrt()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
pub(crate) mod tests {
    use super::*;

    /// The rectangle [x0, x1] × [y0, y1] at height z, as two triangles.
    pub(crate) fn rect(x0: f32, x1: f32, y0: f32, y1: f32, z: f32) -> TriMesh {
        TriMesh {
            positions: vec![[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]],
            colors: vec![],
            faces: vec![[0, 1, 2], [0, 2, 3]],
        }
    }

    #[test]
    fn samples_are_on_the_surface_uniform_and_deterministic() {
        // An L of two rectangles, areas 1 and 3: a quarter of the samples on the first.
        let mut m = rect(0.0, 1.0, 0.0, 1.0, 0.0);
        m.append(&rect(0.0, 3.0, 0.0, 1.0, 2.0));
        let s = sample_surface(&m, 40_000, 7, "test").unwrap();
        assert_eq!(s.len(), 40_000);
        let low = s.iter().filter(|p| p.z == 0.0).count();
        assert_eq!(low + s.iter().filter(|p| p.z == 2.0).count(), 40_000);
        // Binomial std: sqrt(0.25·0.75/40000) = 0.2 %.
        assert!((low as f64 / 40_000.0 - 0.25).abs() < 0.01, "{low}");
        // Uniform inside the rectangle: mean x 0.5 on the first, 1.5 on the second.
        let mean_x_low = s.iter().filter(|p| p.z == 0.0).map(|p| p.x).sum::<f64>() / low as f64;
        assert!((mean_x_low - 0.5).abs() < 0.01);
        // The unit square's faces are the halves y < x and y > x, of equal area: half the low
        // samples fall in each.
        let below = s.iter().filter(|p| p.z == 0.0 && p.y < p.x).count();
        assert!((below as f64 / low as f64 - 0.5).abs() < 0.02);
        assert!(s.iter().all(|p| (0.0..=3.0).contains(&p.x) && (0.0..=1.0).contains(&p.y)));
        // Same seed, same samples, even on one thread; another seed differs.
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        assert_eq!(one.install(|| sample_surface(&m, 40_000, 7, "test").unwrap()), s);
        assert_ne!(sample_surface(&m, 100, 8, "test").unwrap(), s[..100].to_vec());
    }

    #[test]
    fn zero_area_faces_are_never_drawn_and_bad_meshes_are_errors() {
        let mut m = rect(0.0, 1.0, 0.0, 1.0, 0.0);
        m.positions.push([5.0, 5.0, 5.0]);
        m.faces.push([4, 4, 4]);
        let s = sample_surface(&m, 5000, 1, "test").unwrap();
        assert!(s.iter().all(|p| p.z == 0.0));
        let mut degenerate = m.clone();
        degenerate.faces = vec![[4, 4, 4], [0, 1, 1]];
        assert!(matches!(sample_surface(&degenerate, 10, 1, "t"), Err(EvalError::BadMesh { .. })));
        let empty = TriMesh::default();
        let err = sample_surface(&empty, 10, 1, "rec.ply").unwrap_err();
        assert!(err.to_string().contains("rec.ply") && err.to_string().contains("no faces"), "{err}");
        let mut nan = m.clone();
        nan.positions[1][0] = f32::NAN;
        assert!(sample_surface(&nan, 10, 1, "t").unwrap_err().to_string().contains("non-finite"));
        assert!(sample_surface(&m, 0, 1, "t").is_err());
    }
}

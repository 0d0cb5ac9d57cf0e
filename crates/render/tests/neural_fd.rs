//! The fused kernel on the real tri-plane field (small config). Whole-batch finite differences run
//! the kernel in f64 on the field's reference path: the field-parameter gradient (a few table
//! entries and decoder weights, perturbed through the checkpoint format since the field exposes no
//! mutable parameters) and the pose gradient. The f32 fast path is then held to that reference.
//! Each test runs with every sample's colour and with the two-pass forward that decodes colour only
//! where the rendering weight reaches `render.colour_min_weight`.

#![allow(clippy::unwrap_used)]

use s3slam_field::{Field, FieldConfig, RefGrads, load_checkpoint, save_checkpoint};
use s3slam_math::{Aabb, PinholeCamera, Rng, Se3, So3, Tangent6, Vec3};
use s3slam_render::synthetic::{push_sphere_rays, sphere_room};
use s3slam_render::{BatchKernel, Mode, RayBatch, RenderConfig};

fn small_field() -> Field {
    let cfg = FieldConfig {
        levels: 6,
        log2_table_size: 10,
        base_resolution: 4,
        finest_cell_m: 0.05,
        init_scale: 0.1,
        ..FieldConfig::default()
    };
    Field::new(cfg, Aabb::cube(Vec3::new(0.0, 0.0, 0.5), 2.6), 3).unwrap()
}

/// [`small_field`] after `steps` mapping steps on the sphere rays, so its weights concentrate near the
/// surface as in a run.
fn fitted_field(steps: u64) -> Field {
    let mut field = small_field();
    let (batch, poses, cfg) = setup();
    let mut adam = s3slam_field::FieldOptimizer::new(&field);
    // Fitted with every sample's colour, so the fixture does not follow the default threshold.
    let mut k = BatchKernel::<f32, Field>::new(RenderConfig { colour_min_weight: 0.0, ..cfg }).unwrap();
    for step in 0..steps {
        let mut g = field.new_grads();
        k.run(&field, &batch, &poses, &Rng::new(100 + step), Mode::Mapping { field_grads: &mut g, pose_grads: None })
            .unwrap();
        adam.step(&mut field, &g).unwrap();
    }
    field
}

fn setup() -> (RayBatch, Vec<Se3>, RenderConfig) {
    let truth = sphere_room(Vec3::new(0.0, 0.0, 0.5), 1.0, 2.6);
    let cam = PinholeCamera::new(32, 24, 20.0, 20.0, 15.5, 11.5).unwrap();
    let pose = Se3::new(So3::exp(&Vec3::new(0.2, -0.3, 0.1)), Vec3::new(0.1, 0.05, 0.4));
    let mut batch = RayBatch::default();
    push_sphere_rays(&mut batch, &truth, &cam, &pose, 0, 24, &mut Rng::new(8));
    let cfg = RenderConfig {
        samples_per_ray: 24,
        near_m: 0.05,
        far_m: 2.0,
        chunk_rays: 5,
        parallel_groups: 2,
        ..RenderConfig::default()
    };
    (batch, vec![pose], cfg)
}

/// Loss of the f64 reference kernel.
fn loss(field: &Field, batch: &RayBatch, poses: &[Se3], cfg: RenderConfig) -> f64 {
    let mut k = BatchKernel::<f64, Field>::new(cfg).unwrap();
    k.run(field, batch, poses, &Rng::new(1), Mode::LossOnly).unwrap().total
}

/// Tensors of a checkpoint file: name → byte offset of its data.
fn tensor_offset(bytes: &[u8], name: &str) -> usize {
    let hl = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + hl]).unwrap();
    8 + hl + header[name]["data_offsets"][0].as_u64().unwrap() as usize
}

/// The field with element `index` of tensor `name` moved by `delta`; returns it and the step taken.
fn perturbed(bytes: &[u8], name: &str, index: usize, delta: f32, dir: &std::path::Path) -> (Field, f64) {
    let mut b = bytes.to_vec();
    let off = tensor_offset(&b, name) + 4 * index;
    let old = f32::from_le_bytes(b[off..off + 4].try_into().unwrap());
    let new = old + delta;
    b[off..off + 4].copy_from_slice(&new.to_le_bytes());
    let path = dir.join(format!("p{}.safetensors", std::process::id()));
    std::fs::write(&path, &b).unwrap();
    let field = load_checkpoint(&path, None).unwrap().field;
    (field, (new - old) as f64)
}

fn argmax_abs(g: &[f64], range: std::ops::Range<usize>) -> usize {
    range.max_by(|&a, &b| g[a].abs().total_cmp(&g[b].abs())).unwrap()
}

/// Indices of the `k` largest |g|.
fn top_k(g: &[f64], k: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..g.len()).collect();
    order.sort_by(|&a, &b| g[b].abs().total_cmp(&g[a].abs()));
    order.truncate(k);
    order
}

/// Colour for every sample (the paper) and the two-pass forward at a threshold that skips some samples
/// of the briefly fitted field.
const COLOUR_MIN_WEIGHTS: [f64; 2] = [0.0, 0.02];
/// Mapping steps before the finite-difference tests.
const FD_FIT_STEPS: u64 = 30;

#[test]
fn field_parameter_gradient_matches_finite_differences() {
    for w in COLOUR_MIN_WEIGHTS {
        field_parameter_gradient_case(RenderConfig { colour_min_weight: w, ..setup().2 });
    }
}

fn field_parameter_gradient_case(cfg: RenderConfig) {
    let field = fitted_field(FD_FIT_STEPS);
    let (batch, poses, _) = setup();
    let mut grads = field.ref_grads();
    let mut pose_g = vec![[0.0; 6]];
    let mut k = BatchKernel::<f64, Field>::new(cfg).unwrap();
    k.run(
        &field,
        &batch,
        &poses,
        &Rng::new(1),
        Mode::Mapping { field_grads: &mut grads, pose_grads: Some(&mut pose_g) },
    )
    .unwrap();

    let dir = std::env::temp_dir().join(format!("s3slam-render-fd-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ck = dir.join("base.safetensors");
    save_checkpoint(&ck, &field, None).unwrap();
    let bytes = std::fs::read(&ck).unwrap();

    // The decoders' flat layout is w1, b1, w2, b2, w3, b3 (the checkpoint pieces, in this order).
    let RefGrads { geometry_table: geo, colour_table: col, sdf_decoder: sdf, colour_decoder: cold } = &grads;
    let (hidden, input) = (s3slam_field::HIDDEN, field.config().encoding_dim());
    let w1 = hidden * input;
    let w3 = w1 + hidden + hidden * hidden + hidden;
    let mut cases: Vec<(&str, usize, f64)> = Vec::new();
    cases.extend(top_k(geo, 3).into_iter().map(|i| ("geometry.table", i, geo[i])));
    cases.extend(top_k(col, 2).into_iter().map(|i| ("colour.table", i, col[i])));
    let i = argmax_abs(sdf, 0..w1);
    cases.push(("sdf_decoder.w1", i, sdf[i]));
    let i = argmax_abs(sdf, w3..w3 + hidden);
    cases.push(("sdf_decoder.w3", i - w3, sdf[i]));
    cases.push(("sdf_decoder.b3", 0, sdf[sdf.len() - 1]));
    let i = argmax_abs(cold, 0..w1);
    cases.push(("colour_decoder.w1", i, cold[i]));

    let mut report = Vec::new();
    let mut worst: f64 = 0.0;
    for (name, index, analytic) in cases {
        let h = 1e-4;
        let (fp, sp) = perturbed(&bytes, name, index, h, &dir);
        let (fm, sm) = perturbed(&bytes, name, index, -h, &dir);
        let fd = (loss(&fp, &batch, &poses, cfg) - loss(&fm, &batch, &poses, cfg)) / (sp - sm);
        let rel = (fd - analytic).abs() / analytic.abs().max(fd.abs());
        worst = worst.max(rel);
        report.push(format!("{name}[{index}]: analytic {analytic:.6e} fd {fd:.6e} rel {rel:.2e}"));
        assert!(analytic.abs() > 1e-4, "{name}[{index}] has a negligible gradient: {report:#?}");
    }
    let _ = std::fs::remove_dir_all(&dir);
    assert!(worst < 1e-3, "colour_min_weight {}: {report:#?}", cfg.colour_min_weight);
}

#[test]
fn pose_gradient_on_the_real_field_matches_finite_differences() {
    for w in COLOUR_MIN_WEIGHTS {
        pose_gradient_case(RenderConfig { colour_min_weight: w, ..setup().2 });
    }
}

fn pose_gradient_case(cfg: RenderConfig) {
    let field = fitted_field(FD_FIT_STEPS);
    let (batch, poses, _) = setup();
    let mut g = vec![[0.0; 6]];
    let mut k = BatchKernel::<f64, Field>::new(cfg).unwrap();
    k.run(&field, &batch, &poses, &Rng::new(1), Mode::Tracking { pose_grads: &mut g }).unwrap();
    let h = 1e-6;
    let mut report = Vec::new();
    let gnorm = g[0].iter().map(|x| x * x).sum::<f64>().sqrt();
    let mut worst: f64 = 0.0;
    for a in 0..6 {
        let mut d = Tangent6::zeros();
        d[a] = h;
        let fd = (loss(&field, &batch, &[poses[0] * Se3::exp(&d)], cfg)
            - loss(&field, &batch, &[poses[0] * Se3::exp(&-d)], cfg))
            / (2.0 * h);
        worst = worst.max((fd - g[0][a]).abs() / gnorm);
        report.push(format!("axis {a}: analytic {:.6e} fd {fd:.6e}", g[0][a]));
    }
    assert!(gnorm > 1e-2, "{report:?}");
    assert!(worst < 1e-4, "colour_min_weight {}: {report:#?}", cfg.colour_min_weight);
}

#[test]
fn f32_kernel_on_the_real_field_matches_the_f64_reference() {
    for w in COLOUR_MIN_WEIGHTS {
        f32_reference_case(RenderConfig { colour_min_weight: w, ..setup().2 });
    }
}

fn f32_reference_case(cfg: RenderConfig) {
    let field = fitted_field(FD_FIT_STEPS);
    let (batch, poses, _) = setup();
    let rng = Rng::new(1);
    let mut g32 = field.new_grads();
    let mut g64 = field.ref_grads();
    let (mut p32, mut p64) = (vec![[0.0; 6]], vec![[0.0; 6]]);
    let r32 = BatchKernel::<f32, Field>::new(cfg)
        .unwrap()
        .run(&field, &batch, &poses, &rng, Mode::Mapping { field_grads: &mut g32, pose_grads: Some(&mut p32) })
        .unwrap();
    let r64 = BatchKernel::<f64, Field>::new(cfg)
        .unwrap()
        .run(&field, &batch, &poses, &rng, Mode::Mapping { field_grads: &mut g64, pose_grads: Some(&mut p64) })
        .unwrap();
    assert!((r32.total - r64.total).abs() < 1e-4 * r64.total, "{r32:?} vs {r64:?}");
    let rel_norm = |a: &[f64], b: &[f64]| {
        let d: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
        d / b.iter().map(|y| y * y).sum::<f64>().sqrt()
    };
    let widen = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
    for (name, a, b) in [
        ("geometry table", widen(g32.geometry_table()), &g64.geometry_table),
        ("colour table", widen(g32.colour_table()), &g64.colour_table),
        ("sdf decoder", widen(g32.sdf_decoder()), &g64.sdf_decoder),
        ("colour decoder", widen(g32.colour_decoder()), &g64.colour_decoder),
    ] {
        let e = rel_norm(&a, b);
        assert!(e < 1e-3, "{name}: relative error {e}");
    }
    assert!(rel_norm(&p32[0], &p64[0]) < 1e-3, "{p32:?} vs {p64:?}");
}

/// The two-pass forward against the one-pass one on a fitted field: its colours change by at most
/// about twice the skipped share of the weight, and its gradients little. The sphere field is fitted
/// first, so the weights concentrate at the surface as they do in a run.
#[test]
fn colour_threshold_changes_loss_and_gradients_by_little() {
    let field = fitted_field(200);
    let (batch, poses, cfg) = setup();
    let run = |w: f64| {
        let c = RenderConfig { colour_min_weight: w, ..cfg };
        let mut g = field.new_grads();
        let mut p = vec![[0.0; 6]];
        let r = BatchKernel::<f32, Field>::new(c)
            .unwrap()
            .run(&field, &batch, &poses, &Rng::new(1), Mode::Mapping { field_grads: &mut g, pose_grads: Some(&mut p) })
            .unwrap();
        (r, g, p)
    };
    let (r0, g0, p0) = run(0.0);
    let (r1, g1, p1) = run(1e-3);
    // Per ray, C moves by at most 2δ, δ ≤ M·1e-3 the skipped share, so the mean squared colour error
    // moves by at most 4√L_c·δ + 4δ². It must move at all: some colour was skipped.
    let delta = cfg.samples_per_ray as f64 * 1e-3;
    let bound = 4.0 * r0.color.sqrt() * delta + 4.0 * delta * delta;
    assert!(r1.color != r0.color && (r1.color - r0.color).abs() <= bound, "{r0:?} vs {r1:?}, bound {bound}");
    assert_eq!((r1.depth, r1.sdf, r1.free_space), (r0.depth, r0.sdf, r0.free_space), "geometry terms");
    let rel = |a: &[f32], b: &[f32]| {
        let d: f64 = a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum::<f64>().sqrt();
        d / b.iter().map(|y| (*y as f64).powi(2)).sum::<f64>().sqrt()
    };
    let mut report = Vec::new();
    for (name, a, b) in [
        ("geometry table", g1.geometry_table(), g0.geometry_table()),
        ("colour table", g1.colour_table(), g0.colour_table()),
        ("sdf decoder", g1.sdf_decoder(), g0.sdf_decoder()),
        ("colour decoder", g1.colour_decoder(), g0.colour_decoder()),
        ("pose", &p1[0].map(|x| x as f32)[..], &p0[0].map(|x| x as f32)[..]),
    ] {
        report.push((name, rel(a, b)));
    }
    eprintln!("relative gradient changes: {report:?}; colour loss {} -> {}", r0.color, r1.color);
    // The colour gradients scale with a colour residual that is itself about 1e-3 at this fit, so a
    // skipped share of that order moves them by up to tens of per cent (measured 6–15 %; leaving the
    // skipped colours at 0 instead of normalising over the kept ones gave 237 % after 300 fitting
    // steps). The geometry and pose gradients barely move.
    for (name, e) in &report {
        let tol = if name.starts_with("colour") { 0.25 } else { 1e-3 };
        assert!(*e < tol, "{name}: {report:?}");
    }
}

/// The finite-difference tests above run at colour_min_weight 0.02 on the briefly fitted field: it
/// must skip some colour there, or they would not test the two-pass backward.
#[test]
fn the_finite_difference_threshold_skips_colour() {
    let field = fitted_field(FD_FIT_STEPS);
    let (batch, poses, cfg) = setup();
    let colour = |w: f64| {
        let c = RenderConfig { colour_min_weight: w, ..cfg };
        BatchKernel::<f64, Field>::new(c)
            .unwrap()
            .run(&field, &batch, &poses, &Rng::new(1), Mode::LossOnly)
            .unwrap()
            .color
    };
    let (all, some) = (colour(0.0), colour(COLOUR_MIN_WEIGHTS[1]));
    assert!((all - some).abs() > 1e-6 * all, "{all} vs {some}");
}

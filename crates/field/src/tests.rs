//! Field-level tests: fast path vs f64 reference, finite differences, bad input, accounting,
//! Adam, checkpoints and the fitting test.

use s3slam_math::{Aabb, Rng, Vec3};

use crate::*;

/// A small config with several hashed levels (T = 10 → levels with N² > 1024 are hashed).
pub(crate) fn small_cfg() -> FieldConfig {
    FieldConfig {
        levels: 6,
        log2_table_size: 10,
        base_resolution: 4,
        finest_cell_m: 0.05,
        init_scale: 0.1,
        ..FieldConfig::default()
    }
}

pub(crate) fn small_box() -> Aabb {
    Aabb::new(Vec3::new(-1.0, -0.5, 0.0), Vec3::new(1.0, 0.5, 1.5))
}

fn rand_inside(rng: &mut Rng, b: &Aabb) -> [f64; 3] {
    [0, 1, 2].map(|i| rng.uniform_f64(b.min[i] + 1e-3, b.max[i] - 1e-3))
}

/// dL/d(outputs) used by the tests: a fixed random linear functional per sample.
fn test_loss_weights(rng: &mut Rng) -> (f64, [f64; 3]) {
    (rng.uniform_f64(-1.0, 1.0), [0, 1, 2].map(|_| rng.uniform_f64(-1.0, 1.0)))
}

#[test]
fn layout_has_hashed_levels_in_small_config() {
    let f = Field::new(small_cfg(), small_box(), 1).unwrap();
    let lv = &f.geometry().layout().levels;
    assert!(lv.iter().any(|l| l.hashed) && lv.iter().any(|l| !l.hashed), "{lv:?}");
    assert_eq!(lv.last().unwrap().resolution, 40);
}

/// A chunk of test points with their upstream gradients.
struct Chunk {
    pts: Vec<[f64; 3]>,
    pts32: Vec<[f32; 3]>,
    w: Vec<(f64, [f64; 3])>,
    d_sdf: Vec<f32>,
    d_rgb: Vec<[f32; 3]>,
}

/// 150 points (not a multiple of the tile) inside the field's box, with bad ones at 3 (NaN), 40
/// (outside) and 41 (infinite), and a ray-like run of nearby samples at 60..100 (repeated cells in the
/// sparse scatter); a random linear loss on the outputs.
fn test_chunk(field: &Field, seed: u64) -> Chunk {
    let b = *field.scene_box();
    let mut rng = Rng::new(seed);
    let n = 150;
    let mut pts: Vec<[f64; 3]> = (0..n).map(|_| rand_inside(&mut rng, &b)).collect();
    pts[3] = [f64::NAN, 0.0, 0.5];
    pts[40] = [0.0, 0.0, 2.0]; // outside (z > 1.5)
    pts[41] = [f64::INFINITY, 0.0, 0.5];
    for i in 60..100 {
        pts[i] = [0.1 + 0.001 * i as f64, -0.2, 0.7];
    }
    let pts32: Vec<[f32; 3]> = pts.iter().map(|p| p.map(|v| v as f32)).collect();
    let w: Vec<(f64, [f64; 3])> = (0..n).map(|_| test_loss_weights(&mut rng)).collect();
    let d_sdf: Vec<f32> = w.iter().map(|x| x.0 as f32).collect();
    let d_rgb: Vec<[f32; 3]> = w.iter().map(|x| x.1.map(|v| v as f32)).collect();
    Chunk { pts, pts32, w, d_sdf, d_rgb }
}

/// Every parameter gradient of the fast path within 1e-4 of the largest reference entry of its tensor
/// (each tensor must have one).
fn assert_grads_match_reference(isa: Isa, grads: &FieldGrads, rg: &RefGrads) {
    for (name, fast, refr) in [
        ("geometry table", grads.geometry_table(), &rg.geometry_table),
        ("colour table", grads.colour_table(), &rg.colour_table),
        ("sdf decoder", grads.sdf_decoder(), &rg.sdf_decoder),
        ("colour decoder", grads.colour_decoder(), &rg.colour_decoder),
    ] {
        let scale = refr.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(scale > 0.0, "{name}: no gradient");
        for (j, (a, r)) in fast.iter().zip(refr.iter()).enumerate() {
            assert!((*a as f64 - r).abs() <= 1e-4 * scale, "{isa:?} {name}[{j}]: {a} vs {r}");
        }
    }
}

/// The fast chunk path (every ISA) equals the f64 reference: outputs, point gradients and every
/// parameter gradient, on a chunk that is not a multiple of the tile and contains bad points.
#[test]
fn fast_path_matches_reference() {
    let mut field = Field::new(small_cfg(), small_box(), 7).unwrap();
    let Chunk { pts, pts32, w, d_sdf, d_rgb } = test_chunk(&field, 11);
    let n = pts.len();

    let mut rg = field.ref_grads();
    let mut ref_dp = Vec::new();
    let mut ref_out = Vec::new();
    for (p, (ds, dc)) in pts.iter().zip(&w) {
        ref_out.push(field.forward_ref(*p));
        ref_dp.push(field.backward_ref(*p, *ds, *dc, &mut rg));
    }
    for isa in Isa::available() {
        field.set_isa(isa).unwrap();
        let mut sc = FieldScratch::new();
        let mut grads = field.new_grads();
        let mut dp = vec![[9.0f32; 3]; n];
        field.forward(&pts32, &mut sc, BackwardNeeds::ALL);
        field.backward(&mut sc, &d_sdf, &d_rgb, Some(&mut grads), Some(&mut dp)).unwrap();
        let close = |a: f32, r: f64, tol: f64| (a as f64 - r).abs() <= tol * (1.0 + r.abs());
        for i in 0..n {
            let r = &ref_out[i];
            assert_eq!(sc.inside()[i], r.inside, "{isa:?} inside {i}");
            assert!(close(sc.sdf()[i], r.sdf, 1e-4), "{isa:?} sdf {i}: {} vs {}", sc.sdf()[i], r.sdf);
            for c in 0..3 {
                assert!(close(sc.rgb()[i][c], r.rgb[c], 1e-4), "{isa:?} rgb {i}");
                assert!(close(dp[i][c], ref_dp[i][c], 1e-3), "{isa:?} d_point {i}: {:?} vs {:?}", dp[i], ref_dp[i]);
            }
        }
        assert_grads_match_reference(isa, &grads, &rg);
        // Tracking mode: same point gradients, parameter work skipped.
        let mut dp2 = vec![[0.0f32; 3]; n];
        field.forward(&pts32, &mut sc, BackwardNeeds::POINTS);
        field.backward(&mut sc, &d_sdf, &d_rgb, None, Some(&mut dp2)).unwrap();
        assert_eq!(dp, dp2, "{isa:?}: tracking pass differs from the full pass");
    }
}

/// Finite differences (f64) of the reference field: point gradient inside cells, one-sided at cell
/// boundaries, and table entries (including hashed levels) and decoder weights.
#[test]
fn reference_backward_matches_finite_differences() {
    let field = Field::new(small_cfg(), small_box(), 3).unwrap();
    let b = *field.scene_box();
    let side = b.largest_side();
    let mut rng = Rng::new(5);
    let loss = |f: &Field, p: [f64; 3], w: &(f64, [f64; 3])| -> f64 {
        let s = f.forward_ref(p);
        s.sdf * w.0 + (0..3).map(|c| s.rgb[c] * w.1[c]).sum::<f64>()
    };
    let finest = field.geometry().layout().levels.last().unwrap().resolution as f64 - 1.0;
    for trial in 0..6 {
        let mut p = rand_inside(&mut rng, &b);
        let on_boundary = trial >= 3;
        if on_boundary {
            // Snap x onto a vertex of the finest level.
            let x = ((p[0] - b.min[0]) / side * finest).round() / finest;
            p[0] = b.min[0] + x * side;
        }
        let w = test_loss_weights(&mut rng);
        let mut g = field.ref_grads();
        let dp = field.backward_ref(p, w.0, w.1, &mut g);
        let h = 1e-7;
        for a in 0..3 {
            let (mut pp, mut pm) = (p, p);
            pp[a] += h;
            pm[a] -= h;
            let right = (loss(&field, pp, &w) - loss(&field, p, &w)) / h;
            let left = (loss(&field, p, &w) - loss(&field, pm, &w)) / h;
            let tol = 1e-5 * (1.0 + dp[a].abs());
            if on_boundary && a == 0 {
                // At a vertex the derivative is one-sided (the cell to the right); the field is continuous.
                assert!(
                    (right - dp[a]).abs() < tol || (left - dp[a]).abs() < tol,
                    "boundary: {left} {right} vs {}",
                    dp[a]
                );
                assert!((loss(&field, pp, &w) - loss(&field, pm, &w)).abs() < 1e-4);
            } else {
                let central = (loss(&field, pp, &w) - loss(&field, pm, &w)) / (2.0 * h);
                assert!((central - dp[a]).abs() < tol, "trial {trial} axis {a}: fd {central} vs {}", dp[a]);
            }
        }
        // Table entries: every touched one of both tables (hashed levels included) and a few untouched.
        let hashed_start = field.geometry().layout().levels.iter().find(|l| l.hashed).map(|l| l.offset).unwrap();
        let mut checked_hashed = 0;
        for which in 0..2 {
            let grad = if which == 0 { &g.geometry_table } else { &g.colour_table };
            let touched: Vec<usize> = (0..grad.len()).filter(|&i| grad[i] != 0.0).collect();
            assert!(touched.len() >= 4 * 3 * 6 * 2 / 2, "too few touched entries");
            for &i in touched.iter().step_by(7).chain([0usize, grad.len() - 1].iter()) {
                let (mut fp, mut fm) = (field.clone(), field.clone());
                fn t(f: &mut Field, which: usize) -> &mut Vec<f32> {
                    if which == 0 { &mut f.geometry.table } else { &mut f.colour.table }
                }
                t(&mut fp, which)[i] += 1e-3;
                t(&mut fm, which)[i] -= 1e-3;
                let step = (t(&mut fp, which)[i] - t(&mut fm, which)[i]) as f64;
                let fd = (loss(&fp, p, &w) - loss(&fm, p, &w)) / step;
                assert!((fd - grad[i]).abs() < 1e-5 * (1.0 + fd.abs()), "table {which}[{i}]: fd {fd} vs {}", grad[i]);
                if i / 2 >= hashed_start && grad[i] != 0.0 {
                    checked_hashed += 1;
                }
            }
        }
        assert!(checked_hashed > 0, "no hashed entry was checked");
        // A few decoder weights.
        for i in (0..field.sdf_mlp.param_count()).step_by(97) {
            let (mut fp, mut fm) = (field.clone(), field.clone());
            fp.sdf_mlp.params[i] += 1e-3;
            fm.sdf_mlp.params[i] -= 1e-3;
            let step = (fp.sdf_mlp.params[i] - fm.sdf_mlp.params[i]) as f64;
            let fd = (loss(&fp, p, &w) - loss(&fm, p, &w)) / step;
            assert!((fd - g.sdf_decoder[i]).abs() < 1e-4 * (1.0 + fd.abs()), "sdf decoder[{i}]");
        }
    }
}

/// Non-finite and outside points: inside = false, zero features (outputs = decoders at 0), finite
/// outputs, zero point gradients and no parameter gradient at all.
#[test]
fn bad_points_get_zero_features_and_no_gradient() {
    let field = Field::new(small_cfg(), small_box(), 2).unwrap();
    let pts = [[f32::NAN, 0.0, 0.5], [0.0, f32::INFINITY, 0.5], [5.0, 0.0, 0.5], [0.0, 0.0, -0.01]];
    let mut sc = FieldScratch::new();
    field.forward(&pts, &mut sc, BackwardNeeds::ALL);
    let zero = vec![0.0; field.config().encoding_dim()];
    let sdf0 = field.sdf_decoder().forward_ref(&zero).2[0];
    let rgb0 = field.colour_decoder().forward_ref(&zero).2;
    for i in 0..pts.len() {
        assert!(!sc.inside()[i]);
        assert!((sc.sdf()[i] as f64 - sdf0).abs() < 1e-5);
        assert!((0..3).all(|c| (sc.rgb()[i][c] as f64 - rgb0[c]).abs() < 1e-5));
    }
    let mut grads = field.new_grads();
    let mut dp = vec![[1.0; 3]; pts.len()];
    field.backward(&mut sc, &[1.0; 4], &[[1.0; 3]; 4], Some(&mut grads), Some(&mut dp)).unwrap();
    assert!(dp.iter().all(|d| *d == [0.0; 3]));
    assert_eq!(grads.touched_entries(), 0);
    assert!(grads.sdf_decoder().iter().chain(grads.colour_decoder()).all(|&g| g == 0.0));
    // Misuse gives errors, not panics.
    assert!(matches!(
        field.backward(&mut sc, &[1.0; 3], &[[1.0; 3]; 4], None, None),
        Err(FieldError::LengthMismatch { .. })
    ));
    field.forward(&pts, &mut sc, BackwardNeeds::NONE);
    assert!(matches!(
        field.backward(&mut sc, &[1.0; 4], &[[1.0; 3]; 4], Some(&mut grads), None),
        Err(FieldError::NotPrepared(_))
    ));
    let other = Field::new(FieldConfig { levels: 5, ..small_cfg() }, small_box(), 2).unwrap();
    assert!(matches!(
        other.backward(&mut sc, &[1.0; 4], &[[1.0; 3]; 4], None, None),
        Err(FieldError::Incompatible { .. })
    ));
    let bad_box = Aabb::new(Vec3::new(0.0, 0.0, 0.0), Vec3::new(f64::NAN, 1.0, 1.0));
    assert!(matches!(Field::new(small_cfg(), bad_box, 0), Err(FieldError::BadSceneBox(_))));
}

/// Gradient accumulators take the field's shape; a backward pass or merge with another shape is an
/// error, not a panic or a silent mix.
#[test]
fn grads_of_another_shape_are_refused() {
    let field = Field::new(small_cfg(), small_box(), 1).unwrap();
    let other = Field::new(FieldConfig { levels: 5, ..small_cfg() }, small_box(), 1).unwrap();
    let shape = field.grad_shape();
    assert_eq!(FieldGrads::zeros(&shape).shape(), shape);
    assert_eq!(shape.geometry_entries * shape.features, field.geometry().table().len());
    assert_ne!(other.grad_shape(), shape);
    let mut grads = field.new_grads();
    assert!(matches!(grads.merge(&other.new_grads()), Err(FieldError::Incompatible { .. })));
    let pts = [[0.1f32, 0.2, 0.3]; 4];
    let mut sc = FieldScratch::new();
    other.forward(&pts, &mut sc, BackwardNeeds::ALL);
    let mut wrong = field.new_grads();
    assert!(matches!(
        other.backward(&mut sc, &[1.0; 4], &[[1.0; 3]; 4], Some(&mut wrong), None),
        Err(FieldError::Incompatible { .. })
    ));
    let mut right = other.new_grads();
    other.backward(&mut sc, &[1.0; 4], &[[1.0; 3]; 4], Some(&mut right), None).unwrap();
    assert!(right.touched_entries() > 0);
}

/// Parameter accounting against hand computation (paper config, 2 cm finest cell, T = 18).
/// 8 m box: N_max = 400, b = 25^(1/15); resolutions (computed by hand, ceil(16·b^l − 1) + 1):
/// 16 20 25 31 38 47 58 72 90 111 137 170 211 261 323 400, all with N² ≤ 2^18 = 262144, so all dense.
/// 20 m box: N_max = 1000; 16 22 28 37 49 64 84 111 146 192 252 332 438 577 760 1000; the last three
/// have N² > 2^18 and are hashed to 2^18 entries.
#[test]
fn param_count_matches_hand_computation() {
    let decoders = (96 * 32 + 32 + 32 * 32 + 32 + 32 + 1) + (96 * 32 + 32 + 32 * 32 + 32 + 3 * 32 + 3);
    assert_eq!(decoders, 4193 + 4259);
    let cases: [(f64, [u64; 16], usize); 2] = [
        (8.0, [16, 20, 25, 31, 38, 47, 58, 72, 90, 111, 137, 170, 211, 261, 323, 400], 0),
        (20.0, [16, 22, 28, 37, 49, 64, 84, 111, 146, 192, 252, 332, 438, 577, 760, 1000], 3),
    ];
    for (side, res, n_hashed) in cases {
        let b = Aabb::cube(Vec3::new(0.5, -1.0, 2.0), side);
        let f = Field::new(FieldConfig::default(), b, 0).unwrap();
        let lv = &f.geometry().layout().levels;
        assert_eq!(lv.iter().map(|l| l.resolution as u64).collect::<Vec<_>>(), res.to_vec(), "side {side}");
        assert_eq!(lv.iter().filter(|l| l.hashed).count(), n_hashed);
        let per_plane: u64 = res.iter().map(|&n| (n * n).min(1 << 18)).sum();
        let per_encoding = 3 * 2 * per_plane as usize;
        assert_eq!(f.encoding_param_count(), 2 * per_encoding);
        assert_eq!(f.decoder_param_count(), decoders);
        assert_eq!(f.param_count(), 2 * per_encoding + decoders);
        assert_eq!(f.param_bytes(), 4 * f.param_count());
    }
    // The totals, written out: 8 m → 2 × 2 757 024 + 8 452; 20 m → 2 × 7 433 706 + 8 452.
    let f8 = Field::new(FieldConfig::default(), Aabb::cube(Vec3::zeros(), 8.0), 0).unwrap();
    assert_eq!(f8.param_count(), 5_522_500);
    let f20 = Field::new(FieldConfig::default(), Aabb::cube(Vec3::zeros(), 20.0), 0).unwrap();
    assert_eq!(f20.param_count(), 14_875_864);
}

/// Samples and targets of a tiny regression problem on the small field.
fn fit_batch(field: &Field, rng: &mut Rng, n: usize) -> (Vec<[f32; 3]>, Vec<f32>, Vec<[f32; 3]>) {
    let b = *field.scene_box();
    let pts: Vec<[f32; 3]> = (0..n).map(|_| rand_inside(rng, &b).map(|v| v as f32)).collect();
    let sdf_t = pts.iter().map(|p| (p[0] * 3.0).sin() * 0.5 + p[2] - 0.7).collect();
    let rgb_t = pts.iter().map(|p| [0.5 + 0.3 * p[0], 0.5 - 0.3 * p[1], 0.2 + 0.3 * p[2]]).collect();
    (pts, sdf_t, rgb_t)
}

/// Runs `steps` Adam steps of a squared-error fit; returns the final mean loss on a held-out batch.
fn fit(field: &mut Field, mode: TableAdamMode, steps: usize) -> f64 {
    let mut opt = FieldOptimizer::new(field);
    opt.mode = mode;
    let mut grads = field.new_grads();
    let mut sc = FieldScratch::new();
    let mut rng = Rng::new(21);
    for _ in 0..steps {
        let (pts, st, ct) = fit_batch(field, &mut rng, 256);
        field.forward(&pts, &mut sc, BackwardNeeds::PARAMS);
        let n = pts.len() as f32;
        let d_sdf: Vec<f32> = (0..pts.len()).map(|i| 2.0 * (sc.sdf()[i] - st[i]) / n).collect();
        let d_rgb: Vec<[f32; 3]> =
            (0..pts.len()).map(|i| [0, 1, 2].map(|c| 2.0 * (sc.rgb()[i][c] - ct[i][c]) / n)).collect();
        field.backward(&mut sc, &d_sdf, &d_rgb, Some(&mut grads), None).unwrap();
        opt.step(field, &grads).unwrap();
        grads.clear();
    }
    let (pts, st, ct) = fit_batch(field, &mut Rng::new(99), 2048);
    field.forward(&pts, &mut sc, BackwardNeeds::NONE);
    let mut loss = 0.0;
    for i in 0..pts.len() {
        loss += ((sc.sdf()[i] - st[i]) as f64).powi(2);
        loss += (0..3).map(|c| ((sc.rgb()[i][c] - ct[i][c]) as f64).powi(2)).sum::<f64>();
    }
    loss / pts.len() as f64
}

/// Lazy vs dense table Adam on the same problem. They differ only for entries skipped in some step:
/// dense Adam keeps moving them on momentum and decays their moments; lazy Adam leaves them and
/// corrects bias by the entry's own step count. On this problem both must fit well, and the final
/// losses agree within a factor 2 (measured here: initial 0.373, lazy 4.2e-5, dense 3.6e-5).
#[test]
fn lazy_and_dense_adam_fit_alike() {
    let init = Field::new(FieldConfig { init_scale: 1e-4, ..small_cfg() }, small_box(), 4).unwrap();
    let mut sc = FieldScratch::new();
    let (pts, st, ct) = fit_batch(&init, &mut Rng::new(99), 2048);
    init.forward(&pts, &mut sc, BackwardNeeds::NONE);
    let loss0: f64 = (0..pts.len())
        .map(|i| {
            ((sc.sdf()[i] - st[i]) as f64).powi(2)
                + (0..3).map(|c| ((sc.rgb()[i][c] - ct[i][c]) as f64).powi(2)).sum::<f64>()
        })
        .sum::<f64>()
        / pts.len() as f64;
    let (mut lazy, mut dense) = (init.clone(), init.clone());
    let l_lazy = fit(&mut lazy, TableAdamMode::Lazy, 150);
    let l_dense = fit(&mut dense, TableAdamMode::Dense, 150);
    println!("initial loss {loss0:.5}, lazy {l_lazy:.6}, dense {l_dense:.6}");
    assert!(l_lazy < 0.1 * loss0 && l_dense < 0.1 * loss0, "no fit: {loss0} → lazy {l_lazy}, dense {l_dense}");
    assert!(l_lazy < 2.0 * l_dense && l_dense < 2.0 * l_lazy);
    // Decoders follow the same dense rule in both modes, tables differ.
    assert_ne!(lazy.geometry().table(), dense.geometry().table());
}

/// A NaN gradient (in a table entry or in a decoder) is refused before anything changes: the
/// parameters and the optimiser state stay those of the last good step.
#[test]
fn non_finite_gradients_are_refused_and_change_nothing() {
    let mut f = Field::new(small_cfg(), small_box(), 5).unwrap();
    let mut opt = FieldOptimizer::new(&f);
    let mut g = f.new_grads();
    let mut sc = FieldScratch::new();
    let pts = [[0.1f32, 0.2, 0.3], [-0.2, 0.1, 0.4]];
    f.forward(&pts, &mut sc, BackwardNeeds::PARAMS);
    f.backward(&mut sc, &[1.0, -1.0], &[[0.1, 0.2, 0.3]; 2], Some(&mut g), None).unwrap();
    assert!(g.is_finite());
    opt.step(&mut f, &g).unwrap();
    g.clear();
    let (good_field, good_opt) = (f.clone(), opt.clone());
    for nan_in in ["table", "decoder"] {
        f.forward(&pts, &mut sc, BackwardNeeds::PARAMS);
        let d_sdf = if nan_in == "table" { [f32::NAN, 1.0] } else { [1.0, 1.0] };
        f.backward(&mut sc, &d_sdf, &[[0.1, 0.2, 0.3]; 2], Some(&mut g), None).unwrap();
        if nan_in == "decoder" {
            g.sdf_mlp[3] = f32::INFINITY;
        }
        assert!(!g.is_finite(), "{nan_in}");
        assert!(matches!(opt.step(&mut f, &g), Err(FieldError::NonFiniteGradient)), "{nan_in}");
        assert_eq!(f.geometry().table(), good_field.geometry().table(), "{nan_in}");
        assert_eq!(f.sdf_decoder().params, good_field.sdf_decoder().params, "{nan_in}");
        assert_eq!(opt.steps(), good_opt.steps());
        assert_eq!(opt.geo.m, good_opt.geo.m);
        assert_eq!(opt.sdf.v, good_opt.sdf.v);
        g.clear();
    }
}

/// When every entry is touched in every step, lazy and dense Adam are the same update.
#[test]
fn lazy_adam_equals_dense_when_all_touched() {
    let cfg = FieldConfig { levels: 1, base_resolution: 2, finest_cell_m: 0.5, ..small_cfg() };
    let b = Aabb::cube(Vec3::zeros(), 1.0);
    let init = Field::new(cfg, b, 3).unwrap();
    // Points near the centre of the single cell touch all 4 corners of each plane.
    let pts = [[0.01f32, -0.02, 0.03], [-0.04, 0.05, 0.0]];
    let mut results = Vec::new();
    for mode in [TableAdamMode::Lazy, TableAdamMode::Dense] {
        let mut f = init.clone();
        let mut opt = FieldOptimizer::new(&f);
        opt.mode = mode;
        let mut g = f.new_grads();
        let mut sc = FieldScratch::new();
        for _ in 0..5 {
            f.forward(&pts, &mut sc, BackwardNeeds::PARAMS);
            let d: Vec<f32> = sc.sdf().to_vec();
            f.backward(&mut sc, &d, &[[0.1, 0.2, 0.3]; 2], Some(&mut g), None).unwrap();
            opt.step(&mut f, &g).unwrap();
            g.clear();
        }
        results.push(f);
    }
    assert_eq!(results[0].geometry().table(), results[1].geometry().table());
    assert_eq!(results[0].colour().table(), results[1].colour().table());
}

/// Merging per-part gradients in a fixed order is deterministic and equals one accumulator.
#[test]
fn grads_merge_is_deterministic() {
    let field = Field::new(small_cfg(), small_box(), 8).unwrap();
    let (pts, st, _) = fit_batch(&field, &mut Rng::new(1), 500);
    let run = |parts: usize| {
        let per = pts.len().div_ceil(parts);
        let mut all = field.new_grads();
        for (chunk, d_sdf) in pts.chunks(per).zip(st.chunks(per)) {
            let mut g = field.new_grads();
            let mut sc = FieldScratch::new();
            field.forward(chunk, &mut sc, BackwardNeeds::PARAMS);
            let n = chunk.len();
            field.backward(&mut sc, d_sdf, &vec![[0.3; 3]; n], Some(&mut g), None).unwrap();
            all.merge(&g).unwrap();
        }
        all
    };
    let (a, b, c) = (run(4), run(4), run(1));
    assert_eq!(a.geometry_table(), b.geometry_table());
    assert_eq!(a.sdf_decoder(), b.sdf_decoder());
    for (x, y) in a.geometry_table().iter().zip(c.geometry_table()) {
        assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()));
    }
    let mut cleared = a.clone();
    cleared.clear();
    assert_eq!(cleared.touched_entries(), 0);
    assert!(cleared.geometry_table().iter().all(|&v| v == 0.0));
}

/// A box with no short decimal form (a submap's, fitted to a view) comes back bit for bit: the
/// resume state compares it exactly with the box the state file holds.
#[test]
fn checkpoint_keeps_an_arbitrary_scene_box_exactly() {
    let dir = std::env::temp_dir().join(format!("s3slam-field-box-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("field.safetensors");
    let lo = Vec3::new(-1.038523608983598, -1.160865095240363, -1.8709918673949169);
    let scene_box = Aabb::new(lo, lo + Vec3::new(5.468976020813, 5.468976020813, 5.468976020813));
    let field = Field::new(small_cfg(), scene_box, 5).unwrap();
    save_checkpoint(&path, &field, None).unwrap();
    let back = *load_checkpoint(&path, None).unwrap().field.scene_box();
    let bits = |b: &Aabb| [b.min, b.max].map(|v| [v.x, v.y, v.z].map(f64::to_bits));
    assert_eq!(bits(&back), bits(field.scene_box()));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn checkpoint_round_trip_and_errors() {
    let dir = std::env::temp_dir().join(format!("s3slam-field-ck-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("field.safetensors");
    let mut field = Field::new(small_cfg(), small_box(), 5).unwrap();
    fit(&mut field, TableAdamMode::Lazy, 3);
    // An optimiser with non-trivial state.
    let mut opt = FieldOptimizer::new(&field);
    let mut g = field.new_grads();
    let mut sc = FieldScratch::new();
    let pts = [[0.1f32, 0.2, 0.3], [0.5, -0.3, 1.0]];
    field.forward(&pts, &mut sc, BackwardNeeds::PARAMS);
    field.backward(&mut sc, &[1.0, -1.0], &[[0.5; 3]; 2], Some(&mut g), None).unwrap();
    opt.step(&mut field, &g).unwrap();
    save_checkpoint(&path, &field, Some(&opt)).unwrap();
    // The header's keys are sorted at every level (the metadata comes from a HashMap whose order
    // changes between processes), and saving again gives the same bytes.
    let bytes = std::fs::read(&path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + n]).unwrap();
    let keys = ["adam.colour.step", "adam.colour_decoder.step", "adam.geometry.step", "config", "format", "scene_box"];
    let at: Vec<usize> = keys.iter().map(|k| header.find(&format!("\"{k}\":")).unwrap()).collect();
    assert!(at.windows(2).all(|w| w[0] < w[1]), "{header}");
    assert!(header.trim_end().ends_with('}') && header.len().is_multiple_of(8));
    for _ in 0..3 {
        save_checkpoint(&path, &field, Some(&opt)).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), bytes);
    }
    let ck = load_checkpoint(&path, Some(field.config())).unwrap();
    assert_eq!(ck.field.geometry().table(), field.geometry().table());
    assert_eq!(ck.field.colour().table(), field.colour().table());
    assert_eq!(ck.field.sdf_decoder().params(), field.sdf_decoder().params());
    assert_eq!(ck.field.colour_decoder().params(), field.colour_decoder().params());
    assert_eq!(ck.field.scene_box(), field.scene_box());
    let o = ck.optimizer.unwrap();
    assert_eq!(o.geo.m, opt.geo.m);
    assert_eq!(o.col.v, opt.col.v);
    assert_eq!(o.geo.steps, opt.geo.steps);
    assert_eq!(o.sdf.m, opt.sdf.m);
    assert_eq!(o.steps(), opt.steps());
    // Identical results after the round trip.
    let mut sc2 = FieldScratch::new();
    ck.field.forward(&pts, &mut sc2, BackwardNeeds::NONE);
    field.forward(&pts, &mut sc, BackwardNeeds::NONE);
    assert_eq!(sc.sdf(), sc2.sdf());
    // Without optimiser.
    save_checkpoint(&path, &field, None).unwrap();
    assert!(load_checkpoint(&path, None).unwrap().optimizer.is_none());
    // Config mismatch: named in the error.
    let other = FieldConfig { log2_table_size: 12, ..small_cfg() };
    let err = load_checkpoint(&path, Some(&other)).unwrap_err().to_string();
    assert!(err.contains("log2_table_size") && err.contains("field.safetensors"), "{err}");
    // Truncated file.
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() - 100]).unwrap();
    let err = load_checkpoint(&path, None).unwrap_err().to_string();
    assert!(err.contains("truncated"), "{err}");
    std::fs::write(&path, &bytes[..5]).unwrap();
    assert!(matches!(load_checkpoint(&path, None), Err(FieldError::Checkpoint { .. })));
    // Missing file.
    assert!(matches!(load_checkpoint(&dir.join("nope.safetensors"), None), Err(FieldError::Io { .. })));
    std::fs::remove_dir_all(&dir).ok();
}

/// Block-sparse checkpoints (format v2): a zero-initialised field stores only the blocks of 8 entries
/// where the table or its Adam state holds a value (−0.0 included), loads back bit for bit, counts those
/// blocks in `stored_param_count`, still reads dense v1 files, and refuses a block list out of order.
#[test]
fn sparse_checkpoint_stores_touched_blocks_only() {
    use crate::grads::BLOCK_ENTRIES;
    use safetensors::tensor::{Dtype, SafeTensors, TensorView};
    let dir = std::env::temp_dir().join(format!("s3slam-field-sparse-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("field.safetensors");
    let cfg = FieldConfig { init_scale: 0.0, ..small_cfg() };
    let f_n = cfg.features_per_level;
    let mut field = Field::new(cfg, small_box(), 5).unwrap();
    let entries = field.geometry.layout.total_entries;
    assert_ne!(entries % BLOCK_ENTRIES, 0, "the test wants a partial last block");
    let decoders = field.decoder_param_count();
    assert_eq!(field.stored_param_count(), decoders);
    // Geometry: entries 3 (block 0), 17 (block 2) and the last one (the partial last block).
    for e in [3, 17, entries - 1] {
        field.geometry.table[e * f_n + 1] = 0.5;
    }
    // Colour: a negative zero in entry 40 (block 5) is a value, not an absent block.
    field.colour.table[40 * f_n] = -0.0;
    let last = entries / BLOCK_ENTRIES;
    let last_len = entries - last * BLOCK_ENTRIES;
    assert_eq!(field.stored_param_count(), decoders + f_n * (2 * BLOCK_ENTRIES + last_len + BLOCK_ENTRIES));
    // Adam state alone keeps a block too: a step count in entry 100 (block 12), a moment in entry 130 (block 16).
    let mut opt = FieldOptimizer::new(&field);
    opt.geo.steps[100] = 2;
    opt.geo.v[130 * f_n] = 1e-3;
    opt.geo.global_step = 7;
    save_checkpoint(&path, &field, Some(&opt)).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let blocks = |name: &str| -> Vec<u32> {
        st.tensor(name).unwrap().data().chunks_exact(4).map(|c| u32::from_le_bytes(c.try_into().unwrap())).collect()
    };
    assert_eq!(blocks("geometry.blocks"), vec![0, 2, 12, 16, last as u32]);
    assert_eq!(blocks("colour.blocks"), vec![5]);
    assert_eq!(st.tensor("geometry.table").unwrap().shape(), &[5, BLOCK_ENTRIES, f_n]);
    let ck = load_checkpoint(&path, Some(field.config())).unwrap();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(ck.field.geometry().table()), bits(field.geometry().table()));
    assert_eq!(bits(ck.field.colour().table()), bits(field.colour().table()));
    let o = ck.optimizer.unwrap();
    assert_eq!((bits(&o.geo.m), bits(&o.geo.v), &o.geo.steps), (bits(&opt.geo.m), bits(&opt.geo.v), &opt.geo.steps));
    assert_eq!(o.geo.global_step, 7);
    assert_eq!(ck.field.stored_param_count(), field.stored_param_count());

    // A dense v1 file (as earlier builds wrote) loads to the same field.
    let f32b = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let mut tensors: Vec<(String, Vec<usize>, Vec<u8>)> = vec![
        ("geometry.table".into(), vec![entries, f_n], f32b(field.geometry().table())),
        ("colour.table".into(), vec![entries, f_n], f32b(field.colour().table())),
    ];
    for (name, mlp) in [("sdf_decoder", field.sdf_decoder()), ("colour_decoder", field.colour_decoder())] {
        for (piece, range, shape) in crate::checkpoint::mlp_pieces(mlp) {
            tensors.push((format!("{name}.{piece}"), shape, f32b(&mlp.params()[range])));
        }
    }
    let b = field.scene_box();
    let meta = std::collections::HashMap::from([
        ("format".to_string(), "s3slam-field-v1".to_string()),
        ("config".to_string(), serde_json::to_string(field.config()).unwrap()),
        ("scene_box".to_string(), format!("{:?}", [b.min[0], b.min[1], b.min[2], b.max[0], b.max[1], b.max[2]])),
    ]);
    let views = tensors.iter().map(|(n, sh, by)| (n.clone(), TensorView::new(Dtype::F32, sh.clone(), by).unwrap()));
    std::fs::write(&path, crate::checkpoint::serialize_sorted(views, Some(meta)).unwrap()).unwrap();
    let v1 = load_checkpoint(&path, Some(field.config())).unwrap();
    assert_eq!(bits(v1.field.geometry().table()), bits(field.geometry().table()));
    assert_eq!(bits(v1.field.colour().table()), bits(field.colour().table()));
    assert!(v1.optimizer.is_none());

    // A block list out of order is refused, naming the tensor.
    field.geometry.table[17 * f_n + 1] = 0.0;
    save_checkpoint(&path, &field, None).unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (start, _) = {
        let h: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
        let o = &h["geometry.blocks"]["data_offsets"];
        (o[0].as_u64().unwrap() as usize, o[1].as_u64().unwrap() as usize)
    };
    assert_eq!(st.tensor("geometry.blocks").unwrap().shape(), &[2]);
    // Swap the two block indices (0 and `last`).
    let at = 8 + n + start;
    let (a, b2) = (bytes[at..at + 4].to_vec(), bytes[at + 4..at + 8].to_vec());
    bytes[at..at + 4].copy_from_slice(&b2);
    bytes[at + 4..at + 8].copy_from_slice(&a);
    std::fs::write(&path, &bytes).unwrap();
    let err = load_checkpoint(&path, None).unwrap_err().to_string();
    assert!(err.contains("geometry.blocks") && err.contains("out of order"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Compacting the tables keeps every value bit for bit (a −0.0 and values on either side of a 4 KiB
/// stretch boundary included), so queries answer exactly as before.
#[test]
fn compacted_tables_keep_every_value_and_query_alike() {
    let cfg = FieldConfig { init_scale: 0.0, ..small_cfg() };
    let mut field = Field::new(cfg, small_box(), 5).unwrap();
    let n = field.geometry.table.len();
    assert!(n > 3 * 1024, "the test wants several 4 KiB stretches");
    let mut rng = Rng::new(11);
    for i in [0, 1023, 1024, 2047, n - 1] {
        field.geometry.table[i] = rng.uniform_f32(-0.5, 0.5);
    }
    field.colour.table[1500] = -0.0;
    field.colour.table[7] = 0.25;
    let mut decoded = field.clone();
    decoded.geometry.table.iter_mut().step_by(97).for_each(|v| *v += 0.01);
    let points: Vec<[f32; 3]> = (0..257).map(|_| rand_inside(&mut rng, &small_box()).map(|x| x as f32)).collect();
    for f in [field, decoded] {
        let (mut sdf, mut rgb) = (vec![0.0f32; points.len()], vec![[0.0f32; 3]; points.len()]);
        f.query_sdf_batch(&points, &mut sdf).unwrap();
        f.query_rgb_batch(&points, &mut rgb).unwrap();
        let mut compact = f.clone();
        compact.compact_tables();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(compact.geometry().table()), bits(f.geometry().table()));
        assert_eq!(bits(compact.colour().table()), bits(f.colour().table()));
        let (mut sdf2, mut rgb2) = (vec![0.0f32; points.len()], vec![[0.0f32; 3]; points.len()]);
        compact.query_sdf_batch(&points, &mut sdf2).unwrap();
        compact.query_rgb_batch(&points, &mut rgb2).unwrap();
        assert_eq!(bits(&sdf2), bits(&sdf));
        assert_eq!(rgb2, rgb);
    }
}

/// Analytic SDF: a 2.4 m box with a sphere of radius 0.8 m cut out of it (max(box, −sphere)), in a
/// 4 m cube. Fits the geometry encoding + SDF decoder on random samples for a fixed number of steps.
///
/// Bound: with truncation tr = 0.1 m the targets are clamped to ±1 (truncation units). A field that
/// has learnt nothing has a near-surface mean error ≈ 0.5 (targets spread uniformly in ±1). We require
/// below 0.1 truncation units = 1 cm, a quarter of this test's 4 cm finest cell: only a field whose
/// fine levels have located the surface gets there (the coarse levels alone have ~20 cm cells).
#[test]
fn fits_analytic_sdf() {
    let cfg = FieldConfig { levels: 8, finest_cell_m: 0.04, ..FieldConfig::default() };
    let bx = Aabb::cube(Vec3::zeros(), 4.0);
    let mut field = Field::new(cfg, bx, 17).unwrap();
    let tr = 0.1f32;
    let sdf_m = |p: [f32; 3]| -> f32 {
        let q = p.map(|v| v.abs() - 1.2);
        let outside = q.iter().map(|v| v.max(0.0).powi(2)).sum::<f32>().sqrt();
        let inside = q[0].max(q[1]).max(q[2]).min(0.0);
        let boxd = outside + inside;
        let c = [0.6f32, 0.6, 0.6];
        let sphere = ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt() - 0.8;
        boxd.max(-sphere)
    };
    let target = |p: [f32; 3]| (sdf_m(p) / tr).clamp(-1.0, 1.0);
    let mut rng = Rng::new(3);
    // Samples: half near the surface (projected from random points), half uniform in the box.
    let sample = |rng: &mut Rng| -> [f32; 3] {
        loop {
            let p = [0, 1, 2].map(|_| rng.uniform_f32(-2.0, 2.0));
            if rng.next_f32() < 0.5 || sdf_m(p).abs() < 0.15 {
                return p;
            }
        }
    };
    let mut opt = FieldOptimizer::new(&field);
    let mut grads = field.new_grads();
    let mut sc = FieldScratch::new();
    let n = 2048;
    for _ in 0..300 {
        let pts: Vec<[f32; 3]> = (0..n).map(|_| sample(&mut rng)).collect();
        field.forward(&pts, &mut sc, BackwardNeeds::PARAMS);
        let d_sdf: Vec<f32> = (0..n).map(|i| 2.0 * (sc.sdf()[i] - target(pts[i])) / n as f32).collect();
        field.backward(&mut sc, &d_sdf, &vec![[0.0; 3]; n], Some(&mut grads), None).unwrap();
        opt.step(&mut field, &grads).unwrap();
        grads.clear();
    }
    let mut eval_rng = Rng::new(1234);
    let near: Vec<[f32; 3]> = std::iter::repeat_with(|| [0, 1, 2].map(|_| eval_rng.uniform_f32(-2.0, 2.0)))
        .filter(|&p| sdf_m(p).abs() < tr)
        .take(4000)
        .collect();
    let mut out = vec![0.0; near.len()];
    field.query_sdf_batch(&near, &mut out).unwrap();
    let mae: f64 = near.iter().zip(&out).map(|(p, s)| (s - target(*p)).abs() as f64).sum::<f64>() / near.len() as f64;
    println!("near-surface mean |sdf error| = {mae:.4} truncation units = {:.2} cm", mae * 10.0);
    assert!(mae < 0.1, "mean near-surface error {mae} truncation units");
}

/// The two-pass forward (geometry, then colour for a subset) on every ISA: with a mask, it equals the
/// f64 reference whose colour is zero and whose colour gradient is dropped outside the mask; with every
/// sample kept, it equals the one-pass forward exactly in the outputs and to float rounding in the
/// gradients (the colour scatter runs over compacted tiles, in another order).
#[test]
fn two_pass_forward_matches_reference_and_one_pass() {
    let mut field = Field::new(small_cfg(), small_box(), 5).unwrap();
    let Chunk { pts, pts32, w, d_sdf, d_rgb } = test_chunk(&field, 23);
    let n = pts.len();
    // Irregular mask: runs and gaps, so compacted tiles mix samples of different tiles.
    let keep: Vec<bool> = (0..n).map(|i| (i * 7 + i / 13) % 5 < 2 || (60..75).contains(&i)).collect();
    let kept_inside = (0..n).filter(|&i| keep[i] && ![3, 40, 41].contains(&i)).count();
    assert!(kept_inside > 16 && kept_inside < n / 2, "{kept_inside}");

    let mut rg = field.ref_grads();
    let mut ref_dp = Vec::new();
    let mut ref_out = Vec::new();
    for (i, (p, (ds, dc))) in pts.iter().zip(&w).enumerate() {
        ref_out.push(field.forward_ref(*p));
        let dc = if keep[i] { *dc } else { [0.0; 3] };
        ref_dp.push(field.backward_ref(*p, *ds, dc, &mut rg));
    }
    let close = |a: f32, r: f64, tol: f64| (a as f64 - r).abs() <= tol * (1.0 + r.abs());
    for isa in Isa::available() {
        field.set_isa(isa).unwrap();
        let mut sc = FieldScratch::new();
        let mut grads = field.new_grads();
        let mut dp = vec![[9.0f32; 3]; n];
        field.forward_geometry(&pts32, &mut sc, BackwardNeeds::ALL);
        assert!(sc.rgb().is_empty(), "no colour before the colour pass");
        assert!(matches!(
            field.backward(&mut sc, &d_sdf, &d_rgb, Some(&mut grads), None),
            Err(FieldError::OutOfOrder(_))
        ));
        assert!(matches!(field.forward_colour(&mut sc, &keep[1..]), Err(FieldError::LengthMismatch { .. })));
        field.forward_colour(&mut sc, &keep).unwrap();
        field.backward(&mut sc, &d_sdf, &d_rgb, Some(&mut grads), Some(&mut dp)).unwrap();
        for i in 0..n {
            let r = &ref_out[i];
            assert_eq!(sc.inside()[i], r.inside, "{isa:?} inside {i}");
            assert!(close(sc.sdf()[i], r.sdf, 1e-4), "{isa:?} sdf {i}");
            for c in 0..3 {
                let want = if keep[i] && r.inside { r.rgb[c] } else { 0.0 };
                assert!(close(sc.rgb()[i][c], want, 1e-4), "{isa:?} rgb {i}: {} vs {want}", sc.rgb()[i][c]);
                assert!(close(dp[i][c], ref_dp[i][c], 1e-3), "{isa:?} d_point {i}: {:?} vs {:?}", dp[i], ref_dp[i]);
            }
        }
        assert_grads_match_reference(isa, &grads, &rg);

        // Every sample kept: the one-pass outputs bit for bit, its gradients to rounding.
        let all = vec![true; n];
        let (mut g1, mut g2) = (field.new_grads(), field.new_grads());
        let (mut dp1, mut dp2) = (vec![[0.0f32; 3]; n], vec![[0.0f32; 3]; n]);
        let mut sc1 = FieldScratch::new();
        field.forward(&pts32, &mut sc1, BackwardNeeds::ALL);
        field.forward_geometry(&pts32, &mut sc, BackwardNeeds::ALL);
        field.forward_colour(&mut sc, &all).unwrap();
        for i in (0..n).filter(|&i| sc1.inside()[i]) {
            assert_eq!(sc.sdf()[i].to_bits(), sc1.sdf()[i].to_bits(), "{isa:?} sdf {i}");
            assert_eq!(sc.rgb()[i].map(f32::to_bits), sc1.rgb()[i].map(f32::to_bits), "{isa:?} rgb {i}");
        }
        field.backward(&mut sc1, &d_sdf, &d_rgb, Some(&mut g1), Some(&mut dp1)).unwrap();
        field.backward(&mut sc, &d_sdf, &d_rgb, Some(&mut g2), Some(&mut dp2)).unwrap();
        for i in 0..n {
            for c in 0..3 {
                assert!((dp1[i][c] - dp2[i][c]).abs() <= 1e-5 * (1.0 + dp1[i][c].abs()), "{isa:?} d_point {i}");
            }
        }
        for (name, a, b) in [
            ("geometry table", g1.geometry_table(), g2.geometry_table()),
            ("colour table", g1.colour_table(), g2.colour_table()),
            ("sdf decoder", g1.sdf_decoder(), g2.sdf_decoder()),
            ("colour decoder", g1.colour_decoder(), g2.colour_decoder()),
        ] {
            let scale = a.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            for (j, (x, y)) in a.iter().zip(b.iter()).enumerate() {
                assert!((x - y).abs() <= 1e-5 * scale, "{isa:?} {name}[{j}]: {x} vs {y}");
            }
        }
    }
}

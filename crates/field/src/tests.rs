//! Field-level tests: fast path vs f64 reference, finite differences, bad input, accounting,
//! Adam, checkpoints and the fitting test (issue 3).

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

/// The fast chunk path (every ISA) equals the f64 reference: outputs, point gradients and every
/// parameter gradient, on a chunk that is not a multiple of the tile and contains bad points.
#[test]
fn fast_path_matches_reference() {
    let mut field = Field::new(small_cfg(), small_box(), 7).unwrap();
    let b = *field.scene_box();
    let mut rng = Rng::new(11);
    let n = 150;
    let mut pts: Vec<[f64; 3]> = (0..n).map(|_| rand_inside(&mut rng, &b)).collect();
    pts[3] = [f64::NAN, 0.0, 0.5];
    pts[40] = [0.0, 0.0, 2.0]; // outside (z > 1.5)
    pts[41] = [f64::INFINITY, 0.0, 0.5];
    // A ray-like run of nearby samples (repeated cells in the sparse scatter).
    for i in 60..100 {
        pts[i] = [0.1 + 0.001 * i as f64, -0.2, 0.7];
    }
    let pts32: Vec<[f32; 3]> = pts.iter().map(|p| p.map(|v| v as f32)).collect();
    let w: Vec<(f64, [f64; 3])> = (0..n).map(|_| test_loss_weights(&mut rng)).collect();
    let d_sdf: Vec<f32> = w.iter().map(|x| x.0 as f32).collect();
    let d_rgb: Vec<[f32; 3]> = w.iter().map(|x| x.1.map(|v| v as f32)).collect();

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
        let mut grads = FieldGrads::new(&field);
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
        for (name, fast, refr) in [
            ("geometry table", grads.geometry_table(), &rg.geometry_table),
            ("colour table", grads.colour_table(), &rg.colour_table),
            ("sdf decoder", grads.sdf_decoder(), &rg.sdf_decoder),
            ("colour decoder", grads.colour_decoder(), &rg.colour_decoder),
        ] {
            let scale = refr.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for (j, (a, r)) in fast.iter().zip(refr.iter()).enumerate() {
                assert!((*a as f64 - r).abs() <= 1e-4 * scale, "{isa:?} {name}[{j}]: {a} vs {r}");
            }
        }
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
                assert!((right - dp[a]).abs() < tol || (left - dp[a]).abs() < tol, "boundary: {left} {right} vs {}", dp[a]);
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
    let mut grads = FieldGrads::new(&field);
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

//! Tracking diagnostics on a real sequence, without feedback: the map is built at ground-truth poses
//! (first-frame mapping, then per frame the pipeline's mapping with frozen poses), and before each
//! frame is mapped, several tracking variants start from a known guess and their error against
//! ground truth is printed, with the loss at the estimate and at the truth on the same pixels (so a
//! biased loss and a weak optimiser can be told apart).
//!
//! `cargo run --release -p s3slam-slam --example track_probe -- FOLDER FRAMES [--config P.toml]
//! [--set k=v ...] [--init prev|pert|cv|chain] [--variants a,b,...]`
//!
//! Variant names: `lrT-R` (translation / rotation learning rates ×1e-3, e.g. `lr5-5`), with suffixes
//! `c0` (colour weight 0 in tracking), `i30` (30 iterations), `last` (last iterate instead of the
//! best-loss one).

use s3slam_io::Frame;
use s3slam_math::{PinholeCamera, Rng, Se3, Tangent6};
use s3slam_render::RayBatch;
use s3slam_slam::keyframe::{KeyframeStore, reprojection_overlap};
use s3slam_slam::mapper::{CurrentFrame, MapParams, Mapper};
use s3slam_slam::model::{PassMode, SceneModel, SceneQuery, SlotLoss};
use s3slam_slam::pose_adam::{PoseAdam, PoseAdamParams};
use s3slam_slam::sampler::sample_frame_pixels;
use s3slam_slam::{NeuralModel, SlamConfig};
use std::time::Instant;

#[derive(Clone, Debug)]
struct Variant {
    name: String,
    lr_t: f64,
    lr_r: f64,
    iters: u32,
    colour_w: Option<f64>,
    last: bool,
}

fn parse_variant(s: &str) -> Result<Variant, String> {
    let mut parts = s.split('_');
    let lr = parts.next().ok_or("empty variant")?;
    let lr = lr.strip_prefix("lr").ok_or(format!("variant {s}: starts with lrT-R"))?;
    let (t, r) = lr.split_once('-').ok_or(format!("variant {s}: lrT-R"))?;
    let mut v = Variant {
        name: s.into(),
        lr_t: t.parse::<f64>().map_err(|e| e.to_string())? * 1e-3,
        lr_r: r.parse::<f64>().map_err(|e| e.to_string())? * 1e-3,
        iters: 10,
        colour_w: None,
        last: false,
    };
    for p in parts {
        if let Some(c) = p.strip_prefix('c') {
            v.colour_w = Some(c.parse().map_err(|e: std::num::ParseFloatError| e.to_string())?);
        } else if let Some(i) = p.strip_prefix('i') {
            v.iters = i.parse().map_err(|e: std::num::ParseIntError| e.to_string())?;
        } else if p == "last" {
            v.last = true;
        } else {
            return Err(format!("variant {s}: unknown suffix {p}"));
        }
    }
    Ok(v)
}

fn err(a: &Se3, b: &Se3) -> (f64, f64) {
    let d = a.inverse() * *b;
    (d.translation.norm() * 1000.0, d.rotation.angle().to_degrees())
}

/// Mean per-ray loss of each pose on the same pixels (one slot per pose, same pixel set).
fn losses_on_same_pixels(
    model: &mut NeuralModel,
    frame: &Frame,
    cam: &PinholeCamera,
    poses: &[Se3],
    n: usize,
    rng: &mut Rng,
) -> Vec<f64> {
    let mut one = RayBatch::default();
    sample_frame_pixels(frame, cam, 20, n, 0, rng, &mut one);
    let mut batch = RayBatch::default();
    for s in 0..poses.len() {
        for i in 0..one.len() {
            batch.push(one.dir_cam[i], one.depth_m[i], one.rgb[i], s as u32);
        }
    }
    let mut grads = vec![Tangent6::zeros(); poses.len()];
    let mut sl = vec![SlotLoss::default(); poses.len()];
    match model.forward_backward(&batch, poses, PassMode::Evaluate, &mut grads, &mut sl) {
        Ok(_) => sl.iter().map(|s| s.mean().unwrap_or(f64::NAN)).collect(),
        Err(_) => vec![f64::NAN; poses.len()],
    }
}

/// The tracking loop (as the pipeline's tracker), with the option to return the last iterate.
#[allow(clippy::too_many_arguments)]
fn track(
    model: &mut NeuralModel,
    frame: &Frame,
    cam: &PinholeCamera,
    init: Se3,
    v: &Variant,
    rays: usize,
    rng: &mut Rng,
    trace: Option<&Se3>,
) -> (Se3, Vec<Se3>) {
    let p = PoseAdamParams::new(v.lr_t, v.lr_r);
    let mut opt = PoseAdam::new(init);
    let mut best = (f64::INFINITY, init);
    let mut batch = RayBatch::default();
    let mut grads = vec![Tangent6::zeros()];
    let mut sl = vec![SlotLoss::default()];
    let mut path = Vec::new();
    for _ in 0..v.iters {
        let pose = opt.pose();
        path.push(pose);
        batch.clear();
        sample_frame_pixels(frame, cam, 20, rays, 0, rng, &mut batch);
        grads[0] = Tangent6::zeros();
        let Ok(loss) =
            model.forward_backward(&batch, std::slice::from_ref(&pose), PassMode::Tracking, &mut grads, &mut sl)
        else {
            continue;
        };
        if let Some(gt) = trace {
            let to_gt = (pose.inverse() * *gt).log();
            let g = grads[0];
            let (te, re) = err(gt, &pose);
            let cos_t = -(g.fixed_rows::<3>(0).dot(&to_gt.fixed_rows::<3>(0)))
                / (g.fixed_rows::<3>(0).norm() * to_gt.fixed_rows::<3>(0).norm());
            let cos_r = -(g.fixed_rows::<3>(3).dot(&to_gt.fixed_rows::<3>(3)))
                / (g.fixed_rows::<3>(3).norm() * to_gt.fixed_rows::<3>(3).norm());
            eprintln!(
                "    it err {te:5.1}mm {re:4.2}° loss {:.4e} (c {:.3e} d {:.3e} sdf {:.3e} fs {:.3e}) cos(-g, to_gt) trans {cos_t:+.2} rot {cos_r:+.2} to_gt {:?} g {:?}",
                loss.total,
                loss.color,
                loss.depth,
                loss.sdf,
                loss.free_space,
                to_gt.iter().map(|x| (x * 1e4).round() / 10.0).collect::<Vec<_>>(),
                g.iter().map(|x| (x * 10.0).round() / 10.0).collect::<Vec<_>>()
            );
        }
        if loss.total.is_finite() && loss.total < best.0 {
            best = (loss.total, pose);
        }
        let _ = opt.step(&grads[0], &p);
    }
    path.push(opt.pose());
    (if v.last { opt.pose() } else { best.1 }, path)
}

/// Distribution of the per-ray squared depth error at `pose` (one ray per kernel call).
fn depth_errors(
    model: &NeuralModel,
    frame: &Frame,
    cam: &s3slam_math::PinholeCamera,
    pose: Se3,
    rc: &s3slam_render::RenderConfig,
) -> Result<(), Box<dyn std::error::Error>> {
    use s3slam_render::{BatchKernel, Mode};
    let mut rays = RayBatch::default();
    sample_frame_pixels(frame, cam, 20, 1500, 0, &mut Rng::new(79), &mut rays);
    let mut k = BatchKernel::<f32, s3slam_field::Field>::new(*rc)?;
    let rng = Rng::new(7);
    let mut errs = Vec::new();
    for i in 0..rays.len() {
        if !(rays.depth_m[i] > 0.0 && rays.depth_m[i] < rc.depth_max_m as f32) {
            continue;
        }
        let mut batch = RayBatch::default();
        batch.push(rays.dir_cam[i], rays.depth_m[i], rays.rgb[i], 0);
        let r = k.run(model.field(), &batch, &[pose], &rng, Mode::LossOnly)?;
        // The pixel back from the direction, for the printout.
        let [x, y, _] = rays.dir_cam[i].map(|c| c as f64);
        let (u, v) = ((x * cam.fx + cam.cx).round(), (y * cam.fy + cam.cy).round());
        errs.push((r.depth.sqrt(), rays.depth_m[i], u, v));
    }
    errs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let n = errs.len();
    let q = |f: f64| errs[((n - 1) as f64 * f) as usize].0;
    let mean_sq: f64 = errs.iter().map(|e| e.0 * e.0).sum::<f64>() / n as f64;
    let big = errs.iter().filter(|e| e.0 > 0.1).count();
    println!(
        "{n} valid rays: |D_r - D| median {:.4} m, p90 {:.4}, p99 {:.4}, max {:.3}; mean square {:.4} m²; {big} rays > 10 cm",
        q(0.5),
        q(0.9),
        q(0.99),
        q(1.0),
        mean_sq
    );
    for e in errs.iter().rev().take(8) {
        println!("  err {:.3} m at depth {:.3} m, pixel ({}, {})", e.0, e.1, e.2, e.3);
    }
    // The metric SDF along the worst ray, every 5 cm up to the measured depth + 20 cm.
    let (_, d, u, v) = errs[n - 1];
    let dir = cam.ray_dir(u, v);
    let ts: Vec<f64> = (0..).map(|i| i as f64 * 0.05).take_while(|&t| t < d as f64 + 0.2).collect();
    let pts: Vec<[f32; 3]> = ts
        .iter()
        .map(|&t| {
            let p = pose.transform_point(&(dir * t));
            [p.x as f32, p.y as f32, p.z as f32]
        })
        .collect();
    let mut sdf = vec![0.0f32; pts.len()];
    model.query_sdf_m(&pts, &mut sdf)?;
    println!(
        "  SDF (m) along the worst ray (t: sdf): {}",
        ts.iter().zip(&sdf).map(|(t, s)| format!("{t:.2}:{s:+.3}")).collect::<Vec<_>>().join(" ")
    );
    Ok(())
}

/// Loss (and its terms) along each camera translation axis around `pose`, on fixed rays and samples.
fn scan(
    model: &NeuralModel,
    frame: &Frame,
    cam: &s3slam_math::PinholeCamera,
    pose: Se3,
    rc: &s3slam_render::RenderConfig,
) -> Result<(), Box<dyn std::error::Error>> {
    use s3slam_render::{BatchKernel, Mode};
    let mut batch = RayBatch::default();
    sample_frame_pixels(frame, cam, 20, 4096, 0, &mut Rng::new(78), &mut batch);
    let rng = Rng::new(6);
    let mut k = BatchKernel::<f32, s3slam_field::Field>::new(*rc)?;
    let w = rc.loss_weights;
    for axis in 0..6 {
        let mut line = format!("axis {axis}:");
        for step in -6i32..=6 {
            let mut d = Tangent6::zeros();
            d[axis] = step as f64 * if axis < 3 { 0.005 } else { 0.0025 };
            let r = k.run(model.field(), &batch, &[pose * Se3::exp(&d)], &rng, Mode::LossOnly)?;
            line.push_str(&format!(
                " {:.2}[c{:.2} d{:.2} s{:.2} f{:.3}]",
                r.total,
                w.color * r.color,
                w.depth * r.depth,
                w.sdf * r.sdf,
                w.free_space * r.free_space
            ));
        }
        println!("{line}");
    }
    Ok(())
}

/// The pose gradient of the f32 kernel and of the f64 reference kernel on the trained field,
/// against central differences of the f64 loss (same rays, same samples).
fn fd_check(
    model: &NeuralModel,
    frame: &Frame,
    cam: &s3slam_math::PinholeCamera,
    pose: Se3,
    rc: &s3slam_render::RenderConfig,
) -> Result<(), Box<dyn std::error::Error>> {
    use s3slam_render::{BatchKernel, Mode};
    let field = model.field();
    let mut batch = RayBatch::default();
    sample_frame_pixels(frame, cam, 20, 2048, 0, &mut Rng::new(77), &mut batch);
    let rng = Rng::new(5);
    let mut k32 = BatchKernel::<f32, s3slam_field::Field>::new(*rc)?;
    let mut k64 = BatchKernel::<f64, s3slam_field::Field>::new(*rc)?;
    let mut g32 = [[0.0f64; 6]];
    let l32 = k32.run(field, &batch, &[pose], &rng, Mode::Tracking { pose_grads: &mut g32 })?;
    let mut g64 = [[0.0f64; 6]];
    let l64 = k64.run(field, &batch, &[pose], &rng, Mode::Tracking { pose_grads: &mut g64 })?;
    println!("loss f32 {:.6e} f64 {:.6e}", l32.total, l64.total);
    for (i, h) in [1e-5, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5].iter().enumerate() {
        let mut d = Tangent6::zeros();
        d[i] = *h;
        let mut loss = |p: Se3| -> Result<f64, Box<dyn std::error::Error>> {
            Ok(k64.run(field, &batch, &[p], &rng, Mode::LossOnly)?.total)
        };
        let fd = (loss(pose * Se3::exp(&d))? - loss(pose * Se3::exp(&-d))?) / (2.0 * h);
        println!("  axis {i}: f32 {:+.5e}  f64 {:+.5e}  fd64 {:+.5e}", g32[0][i], g64[0][i], fd);
    }
    Ok(())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (mut positional, mut overrides, mut preset, mut init_kind) = (Vec::new(), Vec::new(), None, "prev".to_string());
    let mut variants = "lr5-5,lr1-1,lr5-5_c0,lr1-1_c0".to_string();
    let mut trace_frames: Vec<usize> = Vec::new();
    let mut i = 0;
    while i < args.len() {
        match args[i].as_str() {
            "--set" => {
                overrides.push(args[i + 1].clone());
                i += 1;
            }
            "--config" => {
                preset = Some(std::path::PathBuf::from(&args[i + 1]));
                i += 1;
            }
            "--init" => {
                init_kind = args[i + 1].clone();
                i += 1;
            }
            "--trace" => {
                trace_frames = args[i + 1].split(',').map(|x| x.parse()).collect::<Result<_, _>>()?;
                i += 1;
            }
            "--variants" => {
                variants = args[i + 1].clone();
                i += 1;
            }
            a => positional.push(a.to_string()),
        }
        i += 1;
    }
    let folder = positional.first().ok_or("usage: track_probe FOLDER FRAMES")?;
    let frames: usize = positional.get(1).map(|s| s.parse()).transpose()?.unwrap_or(10);
    let variants: Vec<Variant> = variants.split(',').map(parse_variant).collect::<Result<_, _>>()?;
    let cfg = SlamConfig::load(preset.as_deref(), &overrides)?;
    let ds = s3slam_io::open_dataset(std::path::Path::new(folder), None, &s3slam_io::ReaderOptions::default())?;
    let cam = ds.camera();
    let depth_max = cfg.render.depth_max_m as f32;
    let f0 = ds.frame(0)?;
    let gt0 = f0.world_from_cam_gt.ok_or("needs ground truth")?;
    let scene_box = s3slam_slam::scene::auto_scene_box(&f0, &cam, &gt0, cfg.scene.auto_center, &cfg.scene, depth_max)
        .ok_or("no depth")?;
    let mut model = NeuralModel::new(&cfg, &scene_box)?;
    let map_render = *model.render_config();
    let mut store = KeyframeStore::new();
    let mut mapper = Mapper::new(cam);
    let root = Rng::new(cfg.seed);
    let m = &cfg.mapping;
    // The run's mapping settings, at ground-truth poses (no pose optimisation).
    let map_params = |iters: u32, first: bool| MapParams {
        optimize_keyframe_poses: false,
        optimize_current_pose: false,
        ..s3slam_slam::slam::map_params(&cfg, iters, first)
    };
    let t = Instant::now();
    let k = store.add(&f0, gt0, f64::NAN, cfg.keyframes.ray_budget(), &mut root.fork(1))?;
    let mut pose = gt0;
    let stats = mapper.map_frame(
        &mut model,
        &mut store,
        CurrentFrame { frame: &f0, world_from_cam: &mut pose, loss: f64::NAN, keyframe: Some(k) },
        &map_params(m.first_frame_iters, true),
        &mut root.fork(2),
    )?;
    eprintln!(
        "first frame: {} iters in {:.1} s, loss {:.4e} -> {:.4e}",
        m.first_frame_iters,
        t.elapsed().as_secs_f64(),
        stats.first_loss.total,
        stats.last_loss.total
    );
    let delta = Tangent6::new(0.006, -0.004, 0.003, 0.004, -0.003, 0.002);
    if init_kind == "depth" {
        depth_errors(&model, &f0, &cam, gt0, &map_render)?;
        return Ok(());
    }
    if init_kind == "fd" {
        fd_check(&model, &f0, &cam, gt0 * Se3::exp(&delta), &map_render)?;
        fd_check(&model, &f0, &cam, gt0, &map_render)?;
        return Ok(());
    }
    let mut sums = vec![(0.0f64, 0.0f64, 0usize); variants.len()];
    let (mut prev2, mut prev) = (gt0, gt0);
    let mut chains = vec![(gt0, gt0); variants.len()];
    for fi in 1..frames.min(ds.len()) {
        let frame = ds.frame(fi)?;
        let gt = frame.world_from_cam_gt.ok_or("needs ground truth")?;
        if init_kind == "scan" && fi + 1 == frames.min(ds.len()) {
            println!("frame {fi}: loss scan, steps of 5 mm / 0.14 deg from -6 to +6");
            scan(&model, &frame, &cam, gt, &map_render)?;
            println!("frame 0 (the mapped frame itself):");
            scan(&model, &f0, &cam, gt0, &map_render)?;
            return Ok(());
        }
        let gt_init = match init_kind.as_str() {
            "pert" => gt * Se3::exp(&delta),
            "cv" => s3slam_slam::tracker::constant_velocity(&prev2, &prev),
            _ => prev,
        };
        let (ti, ri) = err(&gt, &gt_init);
        let mut line = format!("frame {fi:3} init {ti:5.1}mm {ri:4.2}°");
        for (vi, v) in variants.iter().enumerate() {
            // In `chain` mode each variant starts from the constant velocity of its own estimates.
            let init = if init_kind == "chain" {
                let (a, b) = chains[vi];
                let cv = s3slam_slam::tracker::constant_velocity(&a, &b);
                let (tc, rc) = err(&gt, &cv);
                line.push_str(&format!(" | {tc:5.1}mm {rc:4.2}° ->"));
                cv
            } else {
                gt_init
            };
            let mut rc = map_render;
            if let Some(c) = v.colour_w {
                rc.loss_weights.color = c;
            }
            model.set_render_config(rc)?;
            let traced = trace_frames.contains(&fi) && vi == 0;
            if traced && std::env::var("PROBE_FD").is_ok() {
                eprintln!("fd and scan at the initial guess of frame {fi} (to_gt {:?})", (init.inverse() * gt).log());
                fd_check(&model, &frame, &cam, init, &model.render_config().clone())?;
                scan(&model, &frame, &cam, init, &model.render_config().clone())?;
                let to_gt = (init.inverse() * gt).log();
                let mut z = Tangent6::zeros();
                z[2] = to_gt[2];
                let cands = [gt, init, init * Se3::exp(&to_gt), init * Se3::exp(&z), gt * Se3::exp(&-z)];
                let l = losses_on_same_pixels(&mut model, &frame, &cam, &cands, 4096, &mut Rng::new(3));
                eprintln!(
                    "L(gt) {:.3} L(init) {:.3} L(init·exp(to_gt)) {:.3} L(init·exp(z part)) {:.3} L(gt·exp(-z part)) {:.3}",
                    l[0], l[1], l[2], l[3], l[4]
                );
                eprintln!("gt {:?}\ninit {:?}", gt, init);
            }
            let (est, _) = track(
                &mut model,
                &frame,
                &cam,
                init,
                v,
                cfg.tracking.rays as usize,
                &mut root.fork(1000 + fi as u64),
                traced.then_some(&gt),
            );
            let (te, re) = err(&gt, &est);
            chains[vi] = (chains[vi].1, est);
            let l = losses_on_same_pixels(&mut model, &frame, &cam, &[gt, est], 4096, &mut root.fork(5000 + fi as u64));
            line.push_str(&format!(" | {}: {te:5.1}mm {re:4.2}° dL {:+.1}%", v.name, 100.0 * (l[1] - l[0]) / l[0]));
            sums[vi].0 += te * te;
            sums[vi].1 += re * re;
            sums[vi].2 += 1;
        }
        model.set_render_config(map_render)?;
        println!("{line}");
        // Map the frame at its ground-truth pose, keyframes by the pipeline's overlap rule.
        let last = store.last().map(|k| k.world_from_cam).unwrap_or(gt);
        let overlap =
            reprojection_overlap(&cam, &frame.depth_m, &gt, &last, cfg.keyframes.overlap_stride_px, depth_max);
        let keyframe = if overlap.is_some_and(|o| o < cfg.keyframes.overlap_threshold) {
            Some(store.add(&frame, gt, f64::NAN, cfg.keyframes.ray_budget(), &mut root.fork(3 * fi as u64 + 7))?)
        } else {
            None
        };
        let mut pose = gt;
        mapper.map_frame(
            &mut model,
            &mut store,
            CurrentFrame { frame: &frame, world_from_cam: &mut pose, loss: 1.0, keyframe },
            &map_params(m.iters, false),
            &mut root.fork(9000 + fi as u64),
        )?;
        prev2 = prev;
        prev = gt;
    }
    for (v, s) in variants.iter().zip(&sums) {
        let n = s.2.max(1) as f64;
        println!("{:>14}: RMS {:.2} mm / {:.3}° over {} frames", v.name, (s.0 / n).sqrt(), (s.1 / n).sqrt(), s.2);
    }
    Ok(())
}

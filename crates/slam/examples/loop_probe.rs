//! Loop-closure diagnostics (docs/model.md §Loop closure): registers chosen frame pairs of a sequence
//! from their relative pose in a trajectory file (a run's `trajectory.txt`, or perturbed ground
//! truth) and prints what the verification sees, with the registration's error against ground
//! truth, so that a gate can be judged on true and false revisits alike.
//!
//! `cargo run --release -p s3slam-slam --example loop_probe -- DATA TRAJECTORY SOURCE:TARGET[,...]
//! [--path-m METRES]`
//!
//! `--path-m` is the tracked path length the drift gate allows for (default: measured along
//! TRAJECTORY between the two frames). TRAJECTORY `gt` starts from the ground-truth relative pose
//! moved by a fixed drift of 6 cm and 2.3° (and then needs `--path-m`).

use s3slam_math::Se3;
use s3slam_slam::keyframe::LoopDepth;
use s3slam_slam::loop_closure::{DepthView, LoopGate, RegistrationOptions, register, verify};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (mut positional, mut path_override) = (Vec::new(), None);
    let mut i = 0;
    while i < args.len() {
        if args[i] == "--path-m" {
            path_override = Some(args.get(i + 1).ok_or("--path-m needs a value")?.parse::<f64>()?);
            i += 1;
        } else {
            positional.push(args[i].clone());
        }
        i += 1;
    }
    let [data, traj, pairs] = positional.as_slice() else {
        return Err("usage: loop_probe DATA TRAJECTORY SOURCE:TARGET[,...] [--path-m M]".into());
    };
    let ds = s3slam_io::open_dataset(std::path::Path::new(data), None, &s3slam_io::ReaderOptions::default())?;
    let cam = ds.camera();
    let tracked = if traj == "gt" {
        None
    } else {
        Some(s3slam_io::trajectory::read_trajectory_auto(std::path::Path::new(traj))?)
    };
    let pose = |f: usize| -> Result<Se3, String> {
        let tracked = tracked.as_ref().ok_or("--path-m is needed with gt")?;
        tracked.poses.get(f).map(|p| p.world_from_cam).ok_or(format!("{traj} has no pose for frame {f}"))
    };
    let drift = Se3::exp(&s3slam_math::Tangent6::from_row_slice(&[0.04, -0.03, 0.03, 0.02, 0.02, -0.02]));
    println!(
        "pair        dist_m  path_m  inl_all  overlap  inl_ovl  rmse_mm  cond    corr_cm corr_deg  err_cm err_deg  decision"
    );
    for pair in pairs.split(',') {
        let (s, t) = pair.split_once(':').ok_or(format!("pair {pair}: SOURCE:TARGET"))?;
        let (s, t): (usize, usize) = (s.parse()?, t.parse()?);
        let (fs, ft) = (ds.frame(s)?, ds.frame(t)?);
        let (ls, lt) = (LoopDepth::from_frame(&fs), LoopDepth::from_frame(&ft));
        let (cs, ct) = (ls.camera(&cam).ok_or("empty loop depth")?, lt.camera(&cam).ok_or("empty loop depth")?);
        let source = DepthView { camera: &cs, depth_m: &ls.depth_m };
        let target = DepthView { camera: &ct, depth_m: &lt.depth_m };
        let tracked_rel = match (&tracked, ft.world_from_cam_gt, fs.world_from_cam_gt) {
            (None, Some(gt), Some(gs)) => gt.inverse() * gs * drift,
            (None, _, _) => return Err("gt needs ground-truth poses".into()),
            (Some(_), _, _) => pose(t)?.inverse() * pose(s)?,
        };
        let path_m = match path_override {
            Some(m) => m,
            None => {
                let (a, b) = (s.min(t), s.max(t));
                (a..b)
                    .map(|f| Ok((pose(f + 1)?.translation - pose(f)?.translation).norm()))
                    .sum::<Result<f64, String>>()?
            }
        };
        let options = RegistrationOptions { stride_px: 1, ..RegistrationOptions::default() };
        let reg = register(&source, &target, &tracked_rel, &options)?;
        let verdict = verify(&reg, &tracked_rel, path_m, &LoopGate::default());
        let (err_cm, err_deg) = match (fs.world_from_cam_gt, ft.world_from_cam_gt) {
            (Some(gs), Some(gt)) => {
                let e = (gt.inverse() * gs).inverse() * reg.target_from_source;
                (e.translation.norm() * 100.0, e.rotation.angle().to_degrees())
            }
            _ => (f64::NAN, f64::NAN),
        };
        let inl_ovl = reg.inlier_fraction / reg.overlap_fraction;
        println!(
            "{pair:<11} {:>6.2} {:>7.1} {:>8.3} {:>8.3} {:>8.3} {:>8.2} {:>6.3} {:>8.2} {:>8.2} {:>7.2} {:>7.2}  {:?}",
            (tracked_rel.translation).norm(),
            path_m,
            reg.inlier_fraction,
            reg.overlap_fraction,
            inl_ovl,
            reg.rmse_m * 1000.0,
            reg.conditioning,
            verdict.correction_m * 100.0,
            verdict.correction_rad.to_degrees(),
            err_cm,
            err_deg,
            verdict.decision
        );
    }
    Ok(())
}

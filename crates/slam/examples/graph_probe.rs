//! Pose-graph diagnostics (docs/model.md §Loop closure, steps 3–4): replays one loop closure offline
//! on a run made without it, with the chain edges' information either fixed (the pipeline's) or
//! from the drift model of the loop gate (σ growing with the path between anchors), and prints the
//! ATE each gives after moving every submap rigidly. With a run's `keyframes.txt` it also solves a
//! graph over the keyframes (chain edges of equal information, the loop between the keyframes of
//! SOURCE and TARGET), every frame following the keyframe before it: how much a correction spread
//! smoothly along the path would give over one step per submap.
//!
//! `cargo run --release -p s3slam-slam --example graph_probe -- DATA TRAJECTORY FIRST_FRAMES SOURCE TARGET [KEYFRAMES]`
//!
//! FIRST_FRAMES lists each submap's first frame (`0,275,…`, from `metrics.json` `submap_starts`);
//! SOURCE and TARGET are the loop's frames (keyframes, for the keyframe graph).

use s3slam_math::{PoseEdge, PoseGraph, PoseGraphOptions, Se3};
use s3slam_slam::keyframe::LoopDepth;
use s3slam_slam::loop_closure::{DepthView, RegistrationOptions, register};
use s3slam_slam::submaps::{LOOP_INFORMATION, ODOMETRY_INFORMATION, loop_edge};

/// A chain edge's information (translation, rotation) from the tracked path between its anchors, metres.
type InformationOfPath = fn(f64) -> (f64, f64);

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (data, traj, firsts, source, target, keyframes) = match args.as_slice() {
        [d, t, f, s, g] => (d, t, f, s, g, None),
        [d, t, f, s, g, k] => (d, t, f, s, g, Some(k)),
        _ => return Err("usage: graph_probe DATA TRAJECTORY FIRST_FRAMES SOURCE TARGET [KEYFRAMES]".into()),
    };
    let firsts: Vec<usize> = firsts.split(',').map(str::parse).collect::<Result<_, _>>()?;
    let (s, t): (usize, usize) = (source.parse()?, target.parse()?);
    let ds = s3slam_io::open_dataset(std::path::Path::new(data), None, &s3slam_io::ReaderOptions::default())?;
    let cam = ds.camera();
    let poses: Vec<Se3> = s3slam_io::trajectory::read_trajectory_auto(std::path::Path::new(traj))?
        .poses
        .iter()
        .map(|p| p.world_from_cam)
        .collect();
    let gt: Vec<Se3> = (0..poses.len())
        .map(|f| ds.frame(f)?.world_from_cam_gt.ok_or("needs ground truth".into()))
        .collect::<Result<_, Box<dyn std::error::Error>>>()?;
    let (fs, ft) = (ds.frame(s)?, ds.frame(t)?);
    let (ls, lt) = (LoopDepth::from_frame(&fs), LoopDepth::from_frame(&ft));
    let (cs, ct) = (ls.camera(&cam).ok_or("no depth")?, lt.camera(&cam).ok_or("no depth")?);
    let reg = register(
        &DepthView { camera: &cs, depth_m: &ls.depth_m },
        &DepthView { camera: &ct, depth_m: &lt.depth_m },
        &(poses[t].inverse() * poses[s]),
        &RegistrationOptions { stride_px: 1, ..RegistrationOptions::default() },
    )?;
    let submap_of = |f: usize| firsts.iter().filter(|&&first| first <= f).count() - 1;
    let (st, ss) = (submap_of(t), submap_of(s));
    let anchors: Vec<Se3> = firsts.iter().map(|&f| poses[f]).collect();
    let edge = loop_edge(st, ss, &anchors[st], &poses[t], &anchors[ss], &poses[s], &reg.target_from_source);
    let path =
        |a: usize, b: usize| (a..b).map(|f| (poses[f + 1].translation - poses[f].translation).norm()).sum::<f64>();
    // ATE after moving every frame by the correction of the node (submap or keyframe) it follows.
    let ate_of = |corrections: &[Se3], node_of: &dyn Fn(usize) -> usize| -> Result<f64, Box<dyn std::error::Error>> {
        let est: Vec<Se3> = poses.iter().enumerate().map(|(f, p)| corrections[node_of(f)] * *p).collect();
        Ok(s3slam_eval::ate::compute_ate(&gt, &est, false)?.0.rmse_m)
    };
    let ate = |corrections: &[Se3]| ate_of(corrections, &submap_of);
    println!("without the loop: ATE {:.2} cm", 100.0 * ate(&vec![Se3::identity(); anchors.len()])?);
    // Information per chain edge: the pipeline's, or 1 / σ² from the gate's drift model over the path
    // between anchors.
    let variants: [(&str, InformationOfPath); 2] = [
        ("the pipeline's (5 cm / 0.02 rad)", |_| ODOMETRY_INFORMATION),
        ("drift model 0.1 m + 3 % / 0.05 rad + 0.005 rad/m", |l| {
            let (st, sr) = (0.1 + 0.03 * l, 0.05 + 0.005 * l);
            (1.0 / (st * st), 1.0 / (sr * sr))
        }),
    ];
    for (name, information) in &variants {
        let mut graph = PoseGraph::default();
        for a in &anchors {
            graph.add_node(*a);
        }
        graph.fixed[0] = true;
        for i in 1..anchors.len() {
            let (wt, wr) = information(path(firsts[i - 1], firsts[i]));
            graph.edges.push(PoseEdge::new(i - 1, i, anchors[i - 1].inverse() * anchors[i], wt, wr));
        }
        let (wt, wr) = LOOP_INFORMATION;
        graph.edges.push(PoseEdge::new(edge.from_submap, edge.to_submap, edge.from_to, wt, wr));
        graph.optimise(&PoseGraphOptions::default())?;
        let corrections: Vec<Se3> = graph.poses.iter().zip(&anchors).map(|(p, a)| *p * a.inverse()).collect();
        println!("{name}: ATE {:.2} cm", 100.0 * ate(&corrections)?);
    }
    if let Some(path) = keyframes {
        let text = std::fs::read_to_string(path)?;
        let frames: Vec<usize> = text
            .lines()
            .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
            .map(|l| l.split_whitespace().next().unwrap_or("").parse())
            .collect::<Result<_, _>>()?;
        let (Some(ks), Some(kt)) = (frames.iter().position(|&f| f == s), frames.iter().position(|&f| f == t)) else {
            return Err("SOURCE and TARGET must be keyframes for the keyframe graph".into());
        };
        let mut graph = PoseGraph::default();
        for &f in &frames {
            graph.add_node(poses[f]);
        }
        graph.fixed[0] = true;
        let (wt, wr) = ODOMETRY_INFORMATION;
        for i in 1..frames.len() {
            graph.edges.push(PoseEdge::new(i - 1, i, poses[frames[i - 1]].inverse() * poses[frames[i]], wt, wr));
        }
        let (wt, wr) = LOOP_INFORMATION;
        graph.edges.push(PoseEdge::new(kt, ks, reg.target_from_source, wt, wr));
        graph.optimise(&PoseGraphOptions::default())?;
        let corrections: Vec<Se3> = graph.poses.iter().zip(&frames).map(|(p, &f)| *p * poses[f].inverse()).collect();
        let keyframe_of = |f: usize| frames.iter().filter(|&&k| k <= f).count().max(1) - 1;
        println!("keyframe graph, {} nodes: ATE {:.2} cm", frames.len(), 100.0 * ate_of(&corrections, &keyframe_of)?);
    }
    Ok(())
}

//! Pose-graph diagnostics (docs/model.md §Loop closure, steps 3–4): replays one loop closure offline
//! on a run made without it, with the chain edges' information either fixed (the pipeline's) or
//! from the drift model of the loop gate (σ growing with the path between anchors), and prints the
//! ATE each gives after moving every submap rigidly, beside two bounds from the ground truth (chain
//! weights from each edge's own error, and every submap fitted on its own). Given the run's folder it also solves a graph
//! over the keyframes of its `keyframes.txt` (chain edges of equal information, the loop between the keyframes of
//! SOURCE and TARGET), every frame following the keyframe before it: how much a correction spread
//! smoothly along the path would give over one step per submap.
//!
//! `cargo run --release -p s3slam-slam --example graph_probe -- DATA TRAJECTORY FIRST_FRAMES SOURCE TARGET [RUN]`
//!
//! FIRST_FRAMES lists each submap's first frame (`0,275,…`, from `metrics.json` `submap_starts`);
//! SOURCE and TARGET are the loop's frames (keyframes, for the keyframe graph).

use s3slam_math::{PoseEdge, PoseGraph, PoseGraphOptions, Se3};
use s3slam_slam::RunFolder;
use s3slam_slam::keyframe::LoopDepth;
use s3slam_slam::loop_closure::{DepthView, RegistrationOptions, register};
use s3slam_slam::submaps::{LOOP_INFORMATION, ODOMETRY_INFORMATION, loop_edge};

/// A chain edge's information (translation, rotation) from the tracked path between its anchors, metres.
type InformationOfPath = fn(f64) -> (f64, f64);

/// Solves a chain of `nodes` (the first fixed; edge i−1 → i with `chain_information(i)`) closed by one
/// loop edge `from → to` measuring `from_to`, and returns each node's correction `solved · tracked⁻¹`.
fn solve_chain(
    nodes: &[Se3],
    chain_information: impl Fn(usize) -> (f64, f64),
    (from, to, from_to): (usize, usize, Se3),
) -> Result<Vec<Se3>, Box<dyn std::error::Error>> {
    let mut graph = PoseGraph::default();
    for n in nodes {
        graph.add_node(*n);
    }
    graph.fixed[0] = true;
    for i in 1..nodes.len() {
        let (wt, wr) = chain_information(i);
        graph.edges.push(PoseEdge::new(i - 1, i, nodes[i - 1].inverse() * nodes[i], wt, wr));
    }
    let (wt, wr) = LOOP_INFORMATION;
    graph.edges.push(PoseEdge::new(from, to, from_to, wt, wr));
    graph.optimise(&PoseGraphOptions::default())?;
    Ok(graph.poses.iter().zip(nodes).map(|(p, n)| *p * n.inverse()).collect())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (data, traj, firsts, source, target, run) = match args.as_slice() {
        [d, t, f, s, g] => (d, t, f, s, g, None),
        [d, t, f, s, g, r] => (d, t, f, s, g, Some(r)),
        _ => return Err("usage: graph_probe DATA TRAJECTORY FIRST_FRAMES SOURCE TARGET [RUN]".into()),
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
        let chain = |i: usize| information(path(firsts[i - 1], firsts[i]));
        let corrections = solve_chain(&anchors, chain, (edge.from_submap, edge.to_submap, edge.from_to))?;
        println!("{name}: ATE {:.2} cm", 100.0 * ate(&corrections)?);
    }
    // Two bounds from the ground truth, neither available to a run. Oracle weights: each chain edge's
    // information is 1 / (its own error against the ground truth)², so the loop's error goes where the
    // drift was; no choice of per-edge weights spreads one loop better. Rigid bound: every submap
    // moved onto the ground truth by its own best rigid fit, which no single loop can tell apart.
    let gt_anchors: Vec<Se3> = firsts.iter().map(|&f| gt[f]).collect();
    let oracle = |i: usize| {
        let err = (gt_anchors[i - 1].inverse() * gt_anchors[i]).inverse() * (anchors[i - 1].inverse() * anchors[i]);
        let (et, er) = (err.translation.norm().max(1e-4), err.rotation.log().norm().max(1e-5));
        (1.0 / (et * et), 1.0 / (er * er))
    };
    let corrections = solve_chain(&anchors, oracle, (edge.from_submap, edge.to_submap, edge.from_to))?;
    println!(
        "oracle weights (each chain edge's own error against the ground truth): ATE {:.2} cm",
        100.0 * ate(&corrections)?
    );
    let rigid: Vec<Se3> = (0..anchors.len())
        .map(|i| {
            let frames = firsts[i]..firsts.get(i + 1).copied().unwrap_or(poses.len());
            let src: Vec<_> = frames.clone().map(|f| poses[f].translation).collect();
            let dst: Vec<_> = frames.map(|f| gt[f].translation).collect();
            s3slam_math::align::align_rigid(&src, &dst, false).map(|a| a.target_from_source)
        })
        .collect::<Result<_, _>>()?;
    println!("rigid bound (every submap fitted to the ground truth on its own): ATE {:.2} cm", 100.0 * ate(&rigid)?);
    if let Some(run) = run {
        let frames: Vec<usize> =
            RunFolder::open(std::path::Path::new(run)).read_keyframes()?.iter().map(|k| k.frame_index).collect();
        let (Some(ks), Some(kt)) = (frames.iter().position(|&f| f == s), frames.iter().position(|&f| f == t)) else {
            return Err("SOURCE and TARGET must be keyframes for the keyframe graph".into());
        };
        let nodes: Vec<Se3> = frames.iter().map(|&f| poses[f]).collect();
        let corrections = solve_chain(&nodes, |_| ODOMETRY_INFORMATION, (kt, ks, reg.target_from_source))?;
        let keyframe_of = |f: usize| frames.iter().filter(|&&k| k <= f).count().max(1) - 1;
        println!("keyframe graph, {} nodes: ATE {:.2} cm", frames.len(), 100.0 * ate_of(&corrections, &keyframe_of)?);
    }
    Ok(())
}

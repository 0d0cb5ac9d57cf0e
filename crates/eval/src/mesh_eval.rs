//! Reconstruction evaluation end to end (docs/model.md §Evaluation): optional culling of both
//! meshes against a trajectory, 200 000 area-uniform samples per mesh, Acc / Comp / Comp ratio /
//! F-score with a kd-tree, and Depth L1 over virtual views. Seeded: a rerun gives the same numbers.

use crate::EvalError;
use crate::cull::{CullOptions, CullRule, cull_mesh};
use crate::depth_views::{DepthViewOptions, depth_l1_views};
use crate::point_metrics::point_metrics;
use crate::sampling::{check_mesh, sample_surface, sampling_floor_m};
use s3slam_io::read_ply;
use s3slam_io::trajectory::{MissingPoses, TrajectoryReadOptions, read_trajectory};
use s3slam_math::{PinholeCamera, Rng, TriMesh};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The published number of surface samples per mesh.
pub const DEFAULT_SAMPLES: usize = 200_000;

/// Options for [`evaluate_meshes`].
#[derive(Clone, Debug, PartialEq)]
pub struct MeshEvalOptions {
    /// Surface samples per mesh. Default 200 000.
    pub n_samples: usize,
    /// Seed of all sampling (surface points, virtual views).
    pub seed: u64,
    /// Culling of both meshes, or `None` to evaluate them whole.
    pub culling: Option<CullOptions>,
    /// Virtual views for Depth L1 (`n_views = 0` skips it).
    pub depth: DepthViewOptions,
}

impl Default for MeshEvalOptions {
    fn default() -> Self {
        Self { n_samples: DEFAULT_SAMPLES, seed: 0, culling: None, depth: DepthViewOptions::default() }
    }
}

/// The reconstruction metrics. The first keys are a contract with scripts: add, never rename.
/// F-scores, precisions and recalls are percentages.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeshEvalReport {
    /// Accuracy: mean distance from reconstruction samples to ground-truth samples, cm.
    pub acc_cm: f64,
    /// Completion: mean distance from ground-truth samples to reconstruction samples, cm.
    pub comp_cm: f64,
    /// Completion ratio: % of ground-truth samples within 5 cm of the reconstruction.
    pub comp_ratio_pct: f64,
    /// F-score at 1 cm, %.
    pub fscore_1cm: f64,
    /// F-score at 5 cm, %.
    pub fscore_5cm: f64,
    /// Depth L1 over virtual views, cm (`None` when no views were rendered).
    pub depth_l1_cm: Option<f64>,
    /// Culling rule applied to both meshes: "none", "frustum" or "frustum+occlusion".
    pub culling: String,
    /// Surface samples per mesh.
    pub n_samples: usize,
    /// Precision at 1 cm, %.
    pub precision_1cm_pct: f64,
    /// Recall at 1 cm, %.
    pub recall_1cm_pct: f64,
    /// Precision at 5 cm, %.
    pub precision_5cm_pct: f64,
    /// Recall at 5 cm, %.
    pub recall_5cm_pct: f64,
    /// Views that entered Depth L1.
    pub depth_views: usize,
    /// Views requested.
    pub depth_views_requested: usize,
    /// Views skipped for too few ground-truth pixels.
    pub depth_views_skipped: usize,
    /// Virtual-view draws rejected because unseen ground truth was in view.
    pub depth_draws_rejected: usize,
    /// Pixels averaged per view: "gt_valid" (Co-SLAM) or "all" (NICE-SLAM's original).
    pub depth_l1_pixels: String,
    /// Spread of the per-view Depth L1 values, cm (`depth_l1_cm` is their mean).
    #[serde(default)]
    pub depth_l1_per_view_cm: Option<crate::stats::ErrorStats>,
    /// Expected Acc of a perfect reconstruction at this sampling density (noise floor), cm.
    pub acc_floor_cm: f64,
    /// Expected Comp of a perfect reconstruction at this sampling density (noise floor), cm.
    pub comp_floor_cm: f64,
    /// Ground-truth faces before culling.
    pub gt_faces: usize,
    /// Ground-truth faces kept by culling.
    pub gt_faces_kept: usize,
    /// Reconstruction faces before culling.
    pub rec_faces: usize,
    /// Reconstruction faces kept by culling.
    pub rec_faces_kept: usize,
    /// Cameras used for culling (after the stride).
    pub cull_cameras: usize,
    /// Seed.
    pub seed: u64,
}

/// Evaluates a reconstruction against the ground truth (both in memory).
pub fn evaluate_meshes(gt: &TriMesh, rec: &TriMesh, opts: &MeshEvalOptions) -> Result<MeshEvalReport, EvalError> {
    check_mesh(gt, "ground-truth mesh")?;
    check_mesh(rec, "reconstructed mesh")?;
    let (gt_c, rec_c, unseen, rule, cams) = match &opts.culling {
        Some(c) if c.rule != CullRule::None => {
            let g = cull_mesh(gt, c, "ground-truth mesh")?;
            let r = cull_mesh(rec, c, "reconstructed mesh")?;
            let cams = c.world_from_cams.len().div_ceil(c.frame_stride.max(1));
            (g.mesh, r.mesh, g.unseen_vertices, c.rule, cams)
        }
        _ => (gt.clone(), rec.clone(), Vec::new(), CullRule::None, 0),
    };
    let after = |m: &TriMesh, what: &str| {
        if m.faces.is_empty() {
            Err(EvalError::bad_mesh(
                what,
                format!("no face is left after '{}' culling: the trajectory never sees it", rule.as_str()),
            ))
        } else {
            check_mesh(m, what)
        }
    };
    let area_gt = after(&gt_c, "ground-truth mesh")?;
    let area_rec = after(&rec_c, "reconstructed mesh")?;
    let root = Rng::new(opts.seed);
    let seed_of = |stream: u64| root.fork(stream).next_u64();
    let s_gt = sample_surface(&gt_c, opts.n_samples, seed_of(1), "ground-truth mesh")?;
    let s_rec = sample_surface(&rec_c, opts.n_samples, seed_of(2), "reconstructed mesh")?;
    let pm = point_metrics(&s_rec, &s_gt)?;
    let depth = if opts.depth.n_views > 0 {
        Some(depth_l1_views(&gt_c, &rec_c, &unseen, &opts.depth, seed_of(3))?)
    } else {
        None
    };
    Ok(MeshEvalReport {
        acc_cm: pm.acc_cm,
        comp_cm: pm.comp_cm,
        comp_ratio_pct: pm.comp_ratio_pct,
        fscore_1cm: pm.f_1cm.fscore_pct,
        fscore_5cm: pm.f_5cm.fscore_pct,
        depth_l1_cm: depth.and_then(|d| d.depth_l1_cm),
        culling: rule.as_str().to_string(),
        n_samples: opts.n_samples,
        precision_1cm_pct: pm.f_1cm.precision_pct,
        recall_1cm_pct: pm.f_1cm.recall_pct,
        precision_5cm_pct: pm.f_5cm.precision_pct,
        recall_5cm_pct: pm.f_5cm.recall_pct,
        depth_views: depth.map_or(0, |d| d.n_views_used),
        depth_views_requested: opts.depth.n_views,
        depth_views_skipped: depth.map_or(0, |d| d.n_views_skipped),
        depth_draws_rejected: depth.map_or(0, |d| d.n_draws_rejected),
        depth_l1_pixels: opts.depth.pixels.as_str().to_string(),
        depth_l1_per_view_cm: depth.as_ref().and_then(|d| d.per_view_cm),
        acc_floor_cm: 100.0 * sampling_floor_m(area_gt, opts.n_samples),
        comp_floor_cm: 100.0 * sampling_floor_m(area_rec, opts.n_samples),
        gt_faces: gt.num_faces(),
        gt_faces_kept: gt_c.num_faces(),
        rec_faces: rec.num_faces(),
        rec_faces_kept: rec_c.num_faces(),
        cull_cameras: cams,
        seed: opts.seed,
    })
}

/// Options for [`eval_mesh_files`].
#[derive(Clone, Debug, PartialEq)]
pub struct MeshEvalFileOptions {
    /// Surface samples per mesh. Default 200 000.
    pub n_samples: usize,
    /// Seed. Default 0.
    pub seed: u64,
    /// Culling rule. Default none.
    pub culling: CullRule,
    /// Trajectory to cull against (TUM or matrix lines; `-inf` poses are skipped).
    pub cull_trajectory: Option<PathBuf>,
    /// Intrinsics and image size of the trajectory's camera.
    pub camera: Option<PinholeCamera>,
    /// Use every n-th pose for culling. Default 1.
    pub frame_stride: usize,
    /// Occlusion tolerance, metres. Default 0.03.
    pub occlusion_eps_m: f64,
    /// Depth L1 views (`n_views = 0` to skip). Default 1000.
    pub depth: DepthViewOptions,
}

impl Default for MeshEvalFileOptions {
    fn default() -> Self {
        Self {
            n_samples: DEFAULT_SAMPLES,
            seed: 0,
            culling: CullRule::None,
            cull_trajectory: None,
            camera: None,
            frame_stride: 1,
            occlusion_eps_m: crate::cull::OCCLUSION_EPS_M,
            depth: DepthViewOptions::default(),
        }
    }
}

/// Reads two PLY meshes (and the culling trajectory) and evaluates them.
pub fn eval_mesh_files(gt_ply: &Path, rec_ply: &Path, opts: &MeshEvalFileOptions) -> Result<MeshEvalReport, EvalError> {
    let culling = match (opts.culling, &opts.cull_trajectory, &opts.camera) {
        (CullRule::None, None, _) => None,
        (CullRule::None, Some(t), _) => {
            return Err(EvalError::BadOption(format!(
                "a culling trajectory ({}) was given but the culling rule is 'none'",
                t.display()
            )));
        }
        (rule, Some(traj), Some(camera)) => {
            let t =
                read_trajectory(traj, &TrajectoryReadOptions { missing: MissingPoses::Skip, ..Default::default() })?;
            let poses = t.trajectory.poses.iter().map(|p| p.world_from_cam).collect();
            Some(CullOptions {
                rule,
                camera: *camera,
                world_from_cams: poses,
                frame_stride: opts.frame_stride,
                occlusion_eps_m: opts.occlusion_eps_m,
            })
        }
        (rule, _, _) => {
            return Err(EvalError::BadOption(format!(
                "culling rule '{}' needs both a trajectory and the camera intrinsics",
                rule.as_str()
            )));
        }
    };
    let name = |p: &Path, what: &str| format!("{what} {}", p.display());
    let gt = read_ply(gt_ply)?;
    let rec = read_ply(rec_ply)?;
    check_mesh(&gt, &name(gt_ply, "ground-truth mesh"))?;
    check_mesh(&rec, &name(rec_ply, "reconstructed mesh"))?;
    let o = MeshEvalOptions { n_samples: opts.n_samples, seed: opts.seed, culling, depth: opts.depth };
    evaluate_meshes(&gt, &rec, &o).map_err(|e| match e {
        EvalError::BadMesh { what, msg } if what.starts_with("ground-truth") => {
            EvalError::BadMesh { what: name(gt_ply, &what), msg }
        }
        EvalError::BadMesh { what, msg } if what.starts_with("reconstructed") => {
            EvalError::BadMesh { what: name(rec_ply, &what), msg }
        }
        other => other,
    })
}

impl MeshEvalReport {
    /// One JSON object with the contract keys (`acc_cm`, `comp_cm`, `comp_ratio_pct`,
    /// `fscore_1cm`, `fscore_5cm`, `depth_l1_cm`, `culling`, `n_samples`) and the details.
    pub fn to_json(&self) -> serde_json::Value {
        // Numbers, strings and options always serialise.
        serde_json::to_value(self).unwrap_or(serde_json::Value::Null)
    }

    /// A human-readable table.
    pub fn to_table(&self) -> String {
        let mut out = String::new();
        let mut line = |k: &str, v: String| out.push_str(&format!("{k:<22}{v}\n"));
        line(
            "culling",
            format!(
                "{} (gt faces {} of {}, rec faces {} of {}, {} cameras)",
                self.culling, self.gt_faces_kept, self.gt_faces, self.rec_faces_kept, self.rec_faces, self.cull_cameras
            ),
        );
        line(
            "samples per mesh",
            format!(
                "{} (seed {}; noise floor: acc {:.3} cm, comp {:.3} cm)",
                self.n_samples, self.seed, self.acc_floor_cm, self.comp_floor_cm
            ),
        );
        line("Accuracy", format!("{:.3} cm", self.acc_cm));
        line("Completion", format!("{:.3} cm", self.comp_cm));
        line("Completion ratio", format!("{:.2} % (< 5 cm)", self.comp_ratio_pct));
        line(
            "F-score @1cm",
            format!("{:.2} % (P {:.2} %, R {:.2} %)", self.fscore_1cm, self.precision_1cm_pct, self.recall_1cm_pct),
        );
        line(
            "F-score @5cm",
            format!("{:.2} % (P {:.2} %, R {:.2} %)", self.fscore_5cm, self.precision_5cm_pct, self.recall_5cm_pct),
        );
        let d = match self.depth_l1_cm {
            Some(v) => format!(
                "{v:.3} cm ({} of {} views, pixels {}, {} skipped, {} draws rejected)",
                self.depth_views,
                self.depth_views_requested,
                self.depth_l1_pixels,
                self.depth_views_skipped,
                self.depth_draws_rejected
            ),
            None if self.depth_views_requested == 0 => "not computed".to_string(),
            None => format!(
                "no usable view ({} requested, {} draws rejected: unseen ground truth everywhere?)",
                self.depth_views_requested, self.depth_draws_rejected
            ),
        };
        line("Depth L1", d);
        out
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::sampling::tests::rect;
    use s3slam_math::Se3;

    fn opts(n: usize) -> MeshEvalOptions {
        MeshEvalOptions {
            n_samples: n,
            seed: 11,
            culling: None,
            depth: DepthViewOptions { n_views: 0, ..Default::default() },
        }
    }

    #[test]
    fn a_plane_against_itself_scores_the_sampling_floor() {
        // Unit square, 20 000 samples each: ρ = 2·10⁴ /m², expected NN distance 1/(2√ρ) =
        // 0.354 cm (plus a boundary effect of about perimeter·r/area, ~1 %).
        let m = rect(0.0, 1.0, 0.0, 1.0, 0.0);
        let r = evaluate_meshes(&m, &m, &opts(20_000)).unwrap();
        let floor = 50.0 / 20_000f64.sqrt();
        assert!((r.acc_floor_cm - floor).abs() < 1e-12);
        for v in [r.acc_cm, r.comp_cm] {
            assert!(v / floor > 0.99 && v / floor < 1.04, "{v} vs floor {floor}");
        }
        assert_eq!(r.comp_ratio_pct, 100.0);
        assert!(r.fscore_5cm == 100.0 && r.fscore_1cm > 99.0);
        assert_eq!(r.culling, "none");
    }

    #[test]
    fn a_plane_shifted_by_3cm_gives_3cm() {
        // Distance to the shifted plane's samples is sqrt(0.03² + r²) with r the in-plane NN
        // distance: ≥ 3 cm, and ≤ sqrt(0.03² + E[r²]) = sqrt(9e-4 + 1/(π·2e4)) = 3.0264 cm (Jensen)
        // for an unbounded plane; the square's border raises E[r²] by a few %, so allow 5 %:
        // sqrt(9e-4 + 1.05/(π·2e4)) = 3.0277 cm.
        let r =
            evaluate_meshes(&rect(0.0, 1.0, 0.0, 1.0, 0.0), &rect(0.0, 1.0, 0.0, 1.0, 0.03), &opts(20_000)).unwrap();
        for v in [r.acc_cm, r.comp_cm] {
            assert!((3.0..3.0277).contains(&v), "{v}");
        }
        assert_eq!(r.comp_ratio_pct, 100.0);
        assert_eq!((r.fscore_1cm, r.fscore_5cm), (0.0, 100.0));
    }

    #[test]
    fn half_plane_completion_by_hand() {
        // gt [0,1]², rec [0,0.5]×[0,1]. gt samples with x < 0.55 are within 5 cm: ratio 55 %.
        // Completion: half the gt has distance ≈ 0, the other half x − 0.5, uniform on [0, 0.5]:
        // mean 0.25 → 0.5·25 = 12.5 cm. Accuracy: rec lies on gt, so only the floor (0.354 cm).
        // Recall @1cm ≈ 51 %, precision ≈ 100 % → F ≈ 2·51/151 = 67.5 %.
        let r = evaluate_meshes(&rect(0.0, 1.0, 0.0, 1.0, 0.0), &rect(0.0, 0.5, 0.0, 1.0, 0.0), &opts(20_000)).unwrap();
        assert!((r.comp_ratio_pct - 55.0).abs() < 1.5, "{}", r.comp_ratio_pct);
        assert!((r.comp_cm - 12.5).abs() < 0.4, "{}", r.comp_cm);
        assert!(r.acc_cm < 0.4, "{}", r.acc_cm);
        assert!((r.recall_1cm_pct - 51.0).abs() < 1.5 && r.precision_1cm_pct > 99.0);
        assert!((r.fscore_1cm - 67.5).abs() < 1.5, "{}", r.fscore_1cm);
    }

    #[test]
    fn reruns_are_identical_and_seeds_matter() {
        let gt = rect(0.0, 1.0, 0.0, 1.0, 0.0);
        let rec = rect(0.0, 1.0, 0.0, 0.9, 0.01);
        let a = evaluate_meshes(&gt, &rec, &opts(5000)).unwrap();
        assert_eq!(a, evaluate_meshes(&gt, &rec, &opts(5000)).unwrap());
        let other = MeshEvalOptions { seed: 12, ..opts(5000) };
        assert_ne!(a.acc_cm, evaluate_meshes(&gt, &rec, &other).unwrap().acc_cm);
    }

    #[test]
    fn culling_is_applied_to_both_meshes_and_named() {
        // gt: a square in front of the camera and one behind it; rec: only the front one.
        // Without culling the missing back square costs completion; frustum culling removes it.
        let cam = PinholeCamera::new(64, 48, 50.0, 50.0, 31.5, 23.5).unwrap();
        let mut gt = rect(-0.2, 0.2, -0.2, 0.2, 2.0);
        gt.append(&rect(-0.2, 0.2, -0.2, 0.2, -2.0));
        let rec = rect(-0.2, 0.2, -0.2, 0.2, 2.0);
        let whole = evaluate_meshes(&gt, &rec, &opts(4000)).unwrap();
        assert!(whole.comp_ratio_pct < 55.0);
        let culled = MeshEvalOptions {
            culling: Some(CullOptions::new(CullRule::Frustum, cam, vec![Se3::identity()])),
            ..opts(4000)
        };
        let r = evaluate_meshes(&gt, &rec, &culled).unwrap();
        assert_eq!((r.culling.as_str(), r.gt_faces, r.gt_faces_kept, r.cull_cameras), ("frustum", 4, 2, 1));
        assert_eq!(r.comp_ratio_pct, 100.0);
        // A reconstruction entirely out of view is an error, not a zero.
        let behind = rect(-0.2, 0.2, -0.2, 0.2, -2.0);
        let err = evaluate_meshes(&gt, &behind, &culled).unwrap_err();
        assert!(err.to_string().contains("no face is left"), "{err}");
    }

    #[test]
    fn report_json_has_the_contract_keys_and_files_work() {
        let dir = std::env::temp_dir().join(format!("s3slam-eval-mesh-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let room = crate::depth_views::tests::room(4.0, 3.0, 2.5);
        let (g, r) = (dir.join("gt.ply"), dir.join("rec.ply"));
        s3slam_io::write_ply(&g, &room).unwrap();
        s3slam_io::write_ply(&r, &room).unwrap();
        let o = MeshEvalFileOptions {
            n_samples: 3000,
            depth: DepthViewOptions { n_views: 5, size_px: 32, focal_px: 20.0, ..Default::default() },
            ..Default::default()
        };
        let rep = eval_mesh_files(&g, &r, &o).unwrap();
        assert_eq!(rep.depth_l1_cm, Some(0.0));
        let json = rep.to_json();
        for key in
            ["acc_cm", "comp_cm", "comp_ratio_pct", "fscore_1cm", "fscore_5cm", "depth_l1_cm", "culling", "n_samples"]
        {
            assert!(json.get(key).is_some_and(|v| !v.is_null()), "missing {key}");
        }
        assert_eq!(json["culling"], "none");
        assert!(rep.to_table().contains("Depth L1"));
        // Bad input: a mesh with a NaN vertex, an empty mesh, culling without a trajectory.
        let mut nan = room.clone();
        nan.positions[3][1] = f32::NAN;
        let bad = dir.join("nan.ply");
        // The writer refuses invalid meshes, so write the NaN by hand as ASCII PLY.
        let mut text = format!(
            "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
            nan.positions.len(),
            nan.faces.len()
        );
        nan.positions.iter().for_each(|p| text += &format!("{} {} {}\n", p[0], p[1], p[2]));
        nan.faces.iter().for_each(|f| text += &format!("3 {} {} {}\n", f[0], f[1], f[2]));
        std::fs::write(&bad, text).unwrap();
        let err = eval_mesh_files(&g, &bad, &o).unwrap_err();
        assert!(err.to_string().contains("nan.ply"), "{err}");
        assert!(matches!(evaluate_meshes(&room, &TriMesh::default(), &opts(10)), Err(EvalError::BadMesh { .. })));
        let no_traj = MeshEvalFileOptions { culling: CullRule::Frustum, ..o.clone() };
        assert!(matches!(eval_mesh_files(&g, &r, &no_traj), Err(EvalError::BadOption(_))));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

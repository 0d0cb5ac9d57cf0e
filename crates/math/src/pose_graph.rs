//! Pose-graph optimisation on SE(3), the back end of loop closure (docs/model.md §Loop closure): node
//! poses `world_from_node` and relative-pose edges, solved by Levenberg-Marquardt on the residuals
//! `r = log(Z⁻¹ · T_i⁻¹ · T_j)` with right perturbations `T ← T · exp(δ)`, tangent `[ρ; φ]`.
//!
//! The normal equations are dense, which suits graphs of submaps or keyframes (tens to a few hundred
//! nodes): 100 nodes are a 600 × 600 Cholesky factorisation per iteration.

use crate::{Mat6, Se3, Tangent6};
use nalgebra::{DMatrix, DVector};

/// A relative-pose measurement between two nodes: `from_to ≈ T_from⁻¹ · T_to`, with a diagonal
/// information (inverse variance) per tangent component `[ρ; φ]` (1/m², 1/rad²).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseEdge {
    /// Index of the first node.
    pub from: usize,
    /// Index of the second node.
    pub to: usize,
    /// The measured `T_from⁻¹ · T_to`.
    pub from_to: Se3,
    /// Diagonal information, all entries finite and > 0.
    pub information: [f64; 6],
}

impl PoseEdge {
    /// An edge with the same information `w_trans` on the translation components and `w_rot` on
    /// the rotation components.
    pub fn new(from: usize, to: usize, from_to: Se3, w_trans: f64, w_rot: f64) -> Self {
        Self { from, to, from_to, information: [w_trans, w_trans, w_trans, w_rot, w_rot, w_rot] }
    }

    /// The residual `log(Z⁻¹ · T_from⁻¹ · T_to)` at the given node poses.
    pub fn residual(&self, world_from_from: &Se3, world_from_to: &Se3) -> Tangent6 {
        (self.from_to.inverse() * world_from_from.inverse() * *world_from_to).log()
    }

    /// The residual and its Jacobians with respect to right perturbations of the two poses:
    /// `∂r/∂δ_to = Jr⁻¹(r)` and `∂r/∂δ_from = −Jr⁻¹(r) · Ad(T_to⁻¹ · T_from)`.
    pub fn linearise(&self, world_from_from: &Se3, world_from_to: &Se3) -> (Tangent6, Mat6, Mat6) {
        let r = self.residual(world_from_from, world_from_to);
        let jr_inv = Se3::right_jacobian(&r).try_inverse().unwrap_or_else(Mat6::identity);
        let d_to = jr_inv;
        let d_from = -jr_inv * (world_from_to.inverse() * *world_from_from).adjoint();
        (r, d_from, d_to)
    }

    /// The edge's cost ½ rᵀ Ω r at the given node poses.
    fn cost(&self, world_from_from: &Se3, world_from_to: &Se3) -> f64 {
        let r = self.residual(world_from_from, world_from_to);
        0.5 * (0..6).map(|k| self.information[k] * r[k] * r[k]).sum::<f64>()
    }
}

/// What is wrong with a pose graph.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PoseGraphError {
    /// An edge names a node that does not exist.
    #[error("edge {edge} joins nodes {from} and {to}, but the graph has {nodes} nodes")]
    NoSuchNode { edge: usize, from: usize, to: usize, nodes: usize },
    /// An edge joins a node to itself.
    #[error("edge {edge} joins node {node} to itself")]
    SelfLoop { edge: usize, node: usize },
    /// A pose or measurement has a NaN or infinite entry, or an information entry is not > 0.
    #[error("{what} is not finite (or its information is not positive)")]
    NonFinite { what: String },
    /// No node is fixed, so the graph could drift freely as a whole.
    #[error("no node is fixed: fix at least one to anchor the graph")]
    NoAnchor,
}

/// Solver settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseGraphOptions {
    /// Most Levenberg-Marquardt iterations.
    pub max_iterations: usize,
    /// Stop once the largest update component is below this (m or rad).
    pub step_tolerance: f64,
    /// Initial damping, relative to the normal matrix's diagonal.
    pub initial_damping: f64,
}

impl Default for PoseGraphOptions {
    fn default() -> Self {
        Self { max_iterations: 50, step_tolerance: 1e-10, initial_damping: 1e-6 }
    }
}

/// How a solve went.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseGraphReport {
    /// Iterations run (accepted or rejected steps).
    pub iterations: usize,
    /// Total cost ½ Σ rᵀ Ω r before and after.
    pub initial_cost: f64,
    /// See `initial_cost`.
    pub final_cost: f64,
    /// Whether the step fell below the tolerance (rather than the iteration limit ending it).
    pub converged: bool,
}

/// Node poses, which of them are held fixed, and the edges between them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PoseGraph {
    /// `world_from_node` of every node.
    pub poses: Vec<Se3>,
    /// Nodes the solver does not move (at least one: the gauge).
    pub fixed: Vec<bool>,
    /// The measurements.
    pub edges: Vec<PoseEdge>,
}

impl PoseGraph {
    /// Adds a free node and returns its index.
    pub fn add_node(&mut self, world_from_node: Se3) -> usize {
        self.poses.push(world_from_node);
        self.fixed.push(false);
        self.poses.len() - 1
    }

    /// The total cost ½ Σ rᵀ Ω r.
    pub fn cost(&self) -> f64 {
        self.edges.iter().map(|e| e.cost(&self.poses[e.from], &self.poses[e.to])).sum()
    }

    fn validate(&self) -> Result<(), PoseGraphError> {
        let n = self.poses.len();
        if self.fixed.len() != n || !self.fixed.iter().any(|f| *f) {
            return Err(PoseGraphError::NoAnchor);
        }
        if let Some(i) = self.poses.iter().position(|p| !p.is_finite()) {
            return Err(PoseGraphError::NonFinite { what: format!("node {i}'s pose") });
        }
        for (k, e) in self.edges.iter().enumerate() {
            if e.from >= n || e.to >= n {
                return Err(PoseGraphError::NoSuchNode { edge: k, from: e.from, to: e.to, nodes: n });
            }
            if e.from == e.to {
                return Err(PoseGraphError::SelfLoop { edge: k, node: e.from });
            }
            if !e.from_to.is_finite() || !e.information.iter().all(|w| w.is_finite() && *w > 0.0) {
                return Err(PoseGraphError::NonFinite { what: format!("edge {k}'s measurement") });
            }
        }
        Ok(())
    }

    /// Moves the free nodes to minimise the total cost, by Levenberg-Marquardt from the current
    /// poses. Deterministic: the same graph gives the same poses bit for bit.
    pub fn optimise(&mut self, options: &PoseGraphOptions) -> Result<PoseGraphReport, PoseGraphError> {
        self.validate()?;
        // Column block of each free node.
        let mut column = vec![usize::MAX; self.poses.len()];
        let mut n_free = 0;
        for (i, fixed) in self.fixed.iter().enumerate() {
            if !fixed {
                column[i] = n_free;
                n_free += 1;
            }
        }
        let initial_cost = self.cost();
        let mut report = PoseGraphReport { iterations: 0, initial_cost, final_cost: initial_cost, converged: false };
        if n_free == 0 || self.edges.is_empty() {
            report.converged = true;
            return Ok(report);
        }
        let dim = 6 * n_free;
        let mut lambda = options.initial_damping;
        let mut cost = initial_cost;
        while report.iterations < options.max_iterations {
            report.iterations += 1;
            let mut h = DMatrix::<f64>::zeros(dim, dim);
            let mut g = DVector::<f64>::zeros(dim);
            for e in &self.edges {
                let (r, d_from, d_to) = e.linearise(&self.poses[e.from], &self.poses[e.to]);
                let omega = Mat6::from_diagonal(&Tangent6::from_row_slice(&e.information));
                let blocks = [(column[e.from], d_from), (column[e.to], d_to)];
                for (ca, ja) in &blocks {
                    if *ca == usize::MAX {
                        continue;
                    }
                    let jt_omega = ja.transpose() * omega;
                    let ga = jt_omega * r;
                    g.rows_mut(6 * ca, 6).axpy(1.0, &ga, 1.0);
                    for (cb, jb) in &blocks {
                        if *cb != usize::MAX {
                            let hab = jt_omega * jb;
                            let mut view = h.view_mut((6 * ca, 6 * cb), (6, 6));
                            view += hab;
                        }
                    }
                }
            }
            // Damped step: (H + λ diag(H)) δ = −g; a rejected step raises λ and tries again.
            let mut damped = h.clone();
            for k in 0..dim {
                damped[(k, k)] += lambda * h[(k, k)].max(1e-12);
            }
            let Some(chol) = damped.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let delta = chol.solve(&(-&g));
            let candidate: Vec<Se3> = self
                .poses
                .iter()
                .enumerate()
                .map(|(i, p)| match column[i] {
                    usize::MAX => *p,
                    c => *p * Se3::exp(&Tangent6::from_iterator(delta.rows(6 * c, 6).iter().copied())),
                })
                .collect();
            let old = std::mem::replace(&mut self.poses, candidate);
            let new_cost = self.cost();
            let step = delta.amax();
            if new_cost <= cost {
                cost = new_cost;
                lambda = (lambda / 10.0).max(1e-12);
                if step < options.step_tolerance {
                    report.converged = true;
                    break;
                }
            } else {
                self.poses = old;
                lambda *= 10.0;
                if step < options.step_tolerance {
                    report.converged = true;
                    break;
                }
            }
        }
        report.final_cost = cost;
        Ok(report)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::{So3, Vec3};

    fn translation(x: f64, y: f64, z: f64) -> Se3 {
        Se3::new(So3::identity(), Vec3::new(x, y, z))
    }

    fn yaw(rad: f64) -> Se3 {
        Se3::new(So3::exp(&Vec3::new(0.0, 0.0, rad)), Vec3::zeros())
    }

    /// A chain 0 → 1 → 2 of odometry edges and a loop edge 0 → 2, node 0 fixed.
    fn chain(odometry: [Se3; 2], closure: Se3, closure_weight: f64) -> PoseGraph {
        let mut g = PoseGraph::default();
        g.add_node(Se3::identity());
        g.fixed[0] = true;
        g.add_node(odometry[0]);
        g.add_node(odometry[0] * odometry[1]);
        g.edges.push(PoseEdge::new(0, 1, odometry[0], 1.0, 1.0));
        g.edges.push(PoseEdge::new(1, 2, odometry[1], 1.0, 1.0));
        g.edges.push(PoseEdge::new(0, 2, closure, closure_weight, closure_weight));
        g
    }

    /// Pure translations along x: the residuals are linear, so the optimum is the least-squares
    /// solution by hand. Minimise (x1 − 1)² + (x2 − x1 − 1)² + w (x2 − 2.3)²:
    /// w = 1: 2 x1 − x2 = 0, −x1 + 2 x2 = 3.3, so x1 = 1.1, x2 = 2.2;
    /// w = 4: 2 x1 − x2 = 0, −x1 + 5 x2 = 10.2, so x1 = 10.2 / 9, x2 = 20.4 / 9.
    #[test]
    fn a_translation_loop_spreads_its_error_as_solved_by_hand() {
        for (w, x1, x2) in [(1.0, 1.1, 2.2), (4.0, 10.2 / 9.0, 20.4 / 9.0)] {
            let mut g = chain([translation(1.0, 0.0, 0.0); 2], translation(2.3, 0.0, 0.0), w);
            let report = g.optimise(&PoseGraphOptions::default()).unwrap();
            assert!(report.converged && report.final_cost < report.initial_cost, "{report:?}");
            assert!((g.poses[1].translation - Vec3::new(x1, 0.0, 0.0)).norm() < 1e-9, "w {w}: {:?}", g.poses[1]);
            assert!((g.poses[2].translation - Vec3::new(x2, 0.0, 0.0)).norm() < 1e-9, "w {w}: {:?}", g.poses[2]);
            assert!(g.poses[1].rotation.angle() < 1e-12 && g.poses[2].rotation.angle() < 1e-12);
            assert_eq!(g.poses[0], Se3::identity(), "the anchor stays");
        }
    }

    /// Rotations about one axis commute, so their logs add: two 30° yaw steps and a 66° loop give
    /// a1 = 32°, a2 = 64° (the same normal equations as above, with 96° on the right).
    #[test]
    fn a_rotation_loop_spreads_its_error_as_solved_by_hand() {
        let d = f64::to_radians;
        let mut g = chain([yaw(d(30.0)); 2], yaw(d(66.0)), 1.0);
        g.optimise(&PoseGraphOptions::default()).unwrap();
        let angle = |p: &Se3| p.rotation.log().z.to_degrees();
        assert!((angle(&g.poses[1]) - 32.0).abs() < 1e-8, "{}", angle(&g.poses[1]));
        assert!((angle(&g.poses[2]) - 64.0).abs() < 1e-8, "{}", angle(&g.poses[2]));
        assert!(g.poses[1].translation.norm() < 1e-12);
    }

    /// A square walk (1 m forward, then a 90° turn, four times) with a consistent loop edge: from
    /// perturbed starting poses the solver finds the exact square (cost 0), whatever the start.
    #[test]
    fn a_consistent_square_is_recovered_from_a_perturbed_start() {
        let step = Se3::new(So3::exp(&Vec3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2)), Vec3::new(1.0, 0.0, 0.0));
        let mut g = PoseGraph::default();
        g.add_node(Se3::identity());
        g.fixed[0] = true;
        let mut truth = vec![Se3::identity()];
        for k in 1..4 {
            truth.push(truth[k - 1] * step);
            let noise = Tangent6::new(0.1 * k as f64, -0.2, 0.05, 0.1, -0.05, 0.3);
            g.add_node(truth[k] * Se3::exp(&noise));
        }
        for k in 0..4 {
            g.edges.push(PoseEdge::new(k, (k + 1) % 4, step, 100.0, 400.0));
        }
        let report = g.optimise(&PoseGraphOptions::default()).unwrap();
        assert!(report.converged && report.final_cost < 1e-20, "{report:?}");
        for (p, t) in g.poses.iter().zip(&truth) {
            let e = (t.inverse() * *p).log();
            assert!(e.norm() < 1e-9, "{e:?}");
        }
    }

    /// The analytic Jacobians against central differences of the residual, at a general pair.
    #[test]
    fn edge_jacobians_match_finite_differences() {
        let a = Se3::exp(&Tangent6::new(0.3, -1.2, 0.5, 0.4, -0.2, 0.9));
        let b = Se3::exp(&Tangent6::new(-0.7, 0.4, 1.1, -0.6, 0.3, 0.2));
        let z = Se3::exp(&Tangent6::new(-0.8, 1.5, 0.4, -0.9, 0.6, -0.8));
        let e = PoseEdge::new(0, 1, z, 1.0, 1.0);
        let (_, d_from, d_to) = e.linearise(&a, &b);
        let h = 1e-6;
        for k in 0..6 {
            let mut dk = Tangent6::zeros();
            dk[k] = h;
            let num_from = (e.residual(&(a * Se3::exp(&dk)), &b) - e.residual(&(a * Se3::exp(&-dk)), &b)) / (2.0 * h);
            let num_to = (e.residual(&a, &(b * Se3::exp(&dk))) - e.residual(&a, &(b * Se3::exp(&-dk)))) / (2.0 * h);
            assert!(
                (num_from - d_from.column(k)).norm() < 1e-6,
                "from, column {k}: {num_from:?} vs {:?}",
                d_from.column(k)
            );
            assert!((num_to - d_to.column(k)).norm() < 1e-6, "to, column {k}");
        }
    }

    /// A graph whose edges already agree with its poses is left as it is.
    #[test]
    fn a_consistent_graph_does_not_move_and_a_rerun_is_bit_identical() {
        let mut g = chain([translation(1.0, 0.2, 0.0), yaw(0.4)], translation(1.0, 0.2, 0.0) * yaw(0.4), 1.0);
        let before = g.poses.clone();
        let report = g.optimise(&PoseGraphOptions::default()).unwrap();
        assert!(report.final_cost < 1e-24, "{report:?}");
        for (p, q) in g.poses.iter().zip(&before) {
            assert!((q.inverse() * *p).log().norm() < 1e-12);
        }
        let mut a = chain([translation(1.0, 0.0, 0.0); 2], translation(2.3, 0.1, 0.0) * yaw(0.2), 2.0);
        let mut b = a.clone();
        a.optimise(&PoseGraphOptions::default()).unwrap();
        b.optimise(&PoseGraphOptions::default()).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn bad_graphs_are_errors() {
        let good = chain([translation(1.0, 0.0, 0.0); 2], translation(2.0, 0.0, 0.0), 1.0);
        let opts = PoseGraphOptions::default();
        let mut g = good.clone();
        g.fixed[0] = false;
        assert_eq!(g.optimise(&opts), Err(PoseGraphError::NoAnchor));
        let mut g = good.clone();
        g.edges[1].to = 7;
        assert!(matches!(g.optimise(&opts), Err(PoseGraphError::NoSuchNode { edge: 1, to: 7, .. })));
        let mut g = good.clone();
        g.edges[2].to = 0;
        assert_eq!(g.optimise(&opts), Err(PoseGraphError::SelfLoop { edge: 2, node: 0 }));
        let mut g = good.clone();
        g.edges[0].information[4] = 0.0;
        assert!(g.optimise(&opts).unwrap_err().to_string().contains("edge 0"));
        let mut g = good.clone();
        g.poses[2].translation.y = f64::NAN;
        assert!(g.optimise(&opts).unwrap_err().to_string().contains("node 2"));
        assert_eq!(g.poses[1], good.poses[1], "a refused graph is not touched");
    }
}

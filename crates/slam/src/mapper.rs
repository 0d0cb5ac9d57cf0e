//! Mapping by hierarchical bundle adjustment (paper §5.3, docs/model.md §Mapping): per iteration one batch
//! from the hierarchical sampler, one mapping pass (field and pose gradients), an Adam step on the
//! field and on the optimised poses — the window keyframes (never the first keyframe: the gauge)
//! and the current frame. Each keyframe's running loss ℓ_k is an EMA of its rays' mean loss.
//! With every pose frozen this is mapping with known poses (`--gt-poses`).

use crate::SlamError;
use crate::keyframe::KeyframeStore;
use crate::model::{PassLoss, PassMode, SceneModel, SlotLoss};
use crate::pose_adam::{PoseAdam, PoseAdamParams};
use crate::sampler::{MappingPlan, MappingSampler};
use s3slam_io::Frame;
use s3slam_math::{PinholeCamera, Rng, Se3, Tangent6};
use s3slam_render::RayBatch;

/// Settings of one frame's mapping.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MapParams {
    /// Iterations.
    pub iters: u32,
    /// Batch composition.
    pub plan: MappingPlan,
    /// Number of newest keyframes in the window.
    pub window: usize,
    /// Optimise the window keyframes' poses: those newer than the gauge keyframe.
    pub optimize_keyframe_poses: bool,
    /// The keyframe that fixes the gauge of the current submap (keyframe 0 in the first): it and
    /// every older keyframe keep their poses (docs/model.md §Submaps).
    pub gauge_keyframe: usize,
    /// Optimise the current frame's pose.
    pub optimize_current_pose: bool,
    /// Pose Adam settings.
    pub adam: PoseAdamParams,
    /// EMA weight of the newest mean per-ray loss in ℓ_k.
    pub loss_ema_alpha: f64,
}

/// The current frame as the mapper sees it.
pub struct CurrentFrame<'a> {
    /// The frame (its rays come from the whole image).
    pub frame: &'a Frame,
    /// Its pose; updated in place when optimised.
    pub world_from_cam: &'a mut Se3,
    /// Its loss for the window shares (the best tracking loss), updated as an EMA like ℓ_k.
    pub loss: f64,
    /// Its keyframe index if it has just become a keyframe.
    pub keyframe: Option<usize>,
}

/// Statistics of one frame's mapping.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MapStats {
    /// Loss of the first iteration.
    pub first_loss: PassLoss,
    /// Loss of the last iteration.
    pub last_loss: PassLoss,
    /// Iterations rejected whole (no field step, no pose step, no running-loss update): those
    /// whose loss was not finite, plus those counted in `refused_field_steps`.
    pub skipped_iterations: u32,
    /// Iterations with a finite loss whose field step the optimiser refused because a field
    /// gradient was not finite (a subset of `skipped_iterations`).
    pub refused_field_steps: u32,
    /// Pose steps refused because that pose's gradient was not finite, summed over the optimised
    /// poses of the iterations that were not skipped (that pose stayed; the others moved).
    pub refused_pose_steps: u32,
}

/// Reusable buffers of the mapping loop.
#[derive(Debug)]
pub struct Mapper {
    camera: PinholeCamera,
    sampler: MappingSampler,
    batch: RayBatch,
    poses: Vec<Se3>,
    grads: Vec<Tangent6>,
    opts: Vec<Option<PoseAdam>>,
    slot_loss: Vec<SlotLoss>,
    window: Vec<usize>,
}

impl Mapper {
    /// Empty buffers for frames seen through `camera`.
    pub fn new(camera: PinholeCamera) -> Self {
        Self {
            camera,
            sampler: MappingSampler::new(),
            batch: RayBatch::default(),
            poses: Vec::new(),
            grads: Vec::new(),
            opts: Vec::new(),
            slot_loss: Vec::new(),
            window: Vec::new(),
        }
    }

    /// Bytes held by the reusable buffers (they grow with the keyframe count: one slot each).
    pub fn memory_bytes(&self) -> usize {
        self.batch.allocated_bytes()
            + self.poses.capacity() * size_of::<Se3>()
            + self.grads.capacity() * size_of::<Tangent6>()
            + self.opts.capacity() * size_of::<Option<PoseAdam>>()
            + self.slot_loss.capacity() * size_of::<SlotLoss>()
            + self.window.capacity() * size_of::<usize>()
    }

    /// Rays per window member in the last batch (for diagnostics).
    pub fn last_counts(&self) -> &[usize] {
        self.sampler.last_counts()
    }

    /// Runs `p.iters` mapping iterations for `current` against the keyframes in `store`.
    pub fn map_frame(
        &mut self,
        model: &mut dyn SceneModel,
        store: &mut KeyframeStore,
        current: CurrentFrame<'_>,
        p: &MapParams,
        rng: &mut Rng,
    ) -> Result<MapStats, SlamError> {
        let n_kf = store.len();
        // Slots: one per keyframe, plus one for the current frame unless it is itself a keyframe.
        let current_slot = current.keyframe.unwrap_or(n_kf);
        let n_slots = n_kf + usize::from(current.keyframe.is_none());
        self.poses.clear();
        self.poses.extend(store.keyframes().iter().map(|k| k.world_from_cam));
        if current.keyframe.is_none() {
            self.poses.push(*current.world_from_cam);
        } else {
            self.poses[current_slot] = *current.world_from_cam;
        }
        // The window: newest keyframes other than the current frame; in the ablation, all of them.
        self.window.clear();
        let candidates = (0..n_kf).rev().filter(|&k| Some(k) != current.keyframe);
        if p.plan.hba {
            self.window.extend(candidates.take(p.window));
        } else {
            self.window.extend(candidates);
        }
        self.window.reverse();
        // Which poses move: the window keyframes (by recency even in the ablation) and the current.
        self.opts.clear();
        self.opts.resize(n_slots, None);
        if p.optimize_keyframe_poses {
            let newest = (0..n_kf).rev().filter(|&k| Some(k) != current.keyframe).take(p.window);
            for k in newest.filter(|&k| k > p.gauge_keyframe) {
                self.opts[k] = Some(PoseAdam::new(self.poses[k]));
            }
        }
        if p.optimize_current_pose && current_slot > p.gauge_keyframe {
            self.opts[current_slot] = Some(PoseAdam::new(self.poses[current_slot]));
        }

        // With every pose fixed (the first frame, ground-truth poses) no pass needs pose gradients.
        let mode = if self.opts.iter().any(Option::is_some) { PassMode::Mapping } else { PassMode::MappingFieldOnly };
        let mut stats = MapStats::default();
        let mut current_loss = current.loss;
        self.grads.resize(n_slots, Tangent6::zeros());
        self.slot_loss.resize(n_slots, SlotLoss::default());
        for it in 0..p.iters {
            self.sampler.sample(
                &p.plan,
                &self.camera,
                store,
                p.gauge_keyframe,
                &self.window,
                Some((current.frame, current_loss)),
                current_slot as u32,
                rng,
                &mut self.batch,
            );
            self.grads.fill(Tangent6::zeros());
            self.slot_loss.fill(SlotLoss::default());
            let loss = model.forward_backward(&self.batch, &self.poses, mode, &mut self.grads, &mut self.slot_loss)?;
            if it == 0 {
                stats.first_loss = loss;
            }
            stats.last_loss = loss;
            // A non-finite loss or field gradient rejects the whole iteration: no field step, no
            // pose step, no running-loss update, so the last good state is kept.
            if !loss.total.is_finite() {
                stats.skipped_iterations += 1;
                continue;
            }
            if !model.step_field()? {
                stats.refused_field_steps += 1;
                stats.skipped_iterations += 1;
                continue;
            }
            for (slot, opt) in self.opts.iter_mut().enumerate() {
                if let Some(opt) = opt {
                    if !opt.step(&self.grads[slot], &p.adam) {
                        stats.refused_pose_steps += 1;
                    }
                    self.poses[slot] = opt.pose();
                }
            }
            // Running losses: EMA of the mean loss of each slot's rays in this batch.
            let a = p.loss_ema_alpha;
            let ema = |old: f64, mean: f64| if old.is_finite() { (1.0 - a) * old + a * mean } else { mean };
            for (k, kf) in store.keyframes_mut().iter_mut().enumerate() {
                if let (Some(mean), true) = (self.slot_loss[k].mean(), k != current_slot) {
                    kf.loss_ema = ema(kf.loss_ema, mean);
                }
            }
            if let Some(mean) = self.slot_loss[current_slot].mean() {
                current_loss = ema(current_loss, mean);
            }
        }
        // Write the optimised poses back.
        for (k, kf) in store.keyframes_mut().iter_mut().enumerate() {
            if self.opts[k].is_some() {
                kf.world_from_cam = self.poses[k];
            }
        }
        *current.world_from_cam = self.poses[current_slot];
        if let Some(k) = current.keyframe {
            store.keyframes_mut()[k].loss_ema = current_loss;
        }
        Ok(stats)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use s3slam_math::{So3, Vec3};
    use std::path::Path;

    /// Every slot's loss is ½‖log(T_target⁻¹·T_s)‖² (the same target for all): checks which poses
    /// the mapper moves, that field steps happen, and that ray losses reach ℓ_k.
    struct SharedWell {
        target: Se3,
        field_steps: u32,
        slots_seen: Vec<usize>,
        /// Total loss every pass reports (NaN to test the rejection).
        loss: f64,
        /// Refuse every field step, as the field optimiser does for a non-finite gradient.
        refuse_steps: bool,
        /// The pose whose gradient every pass makes NaN.
        nan_grad_pose: Option<usize>,
        passes: u64,
        /// The mode of every pass so far.
        modes: Vec<PassMode>,
    }

    impl SharedWell {
        fn new(target: Se3) -> Self {
            Self {
                target,
                field_steps: 0,
                slots_seen: vec![],
                loss: 1.0,
                refuse_steps: false,
                nan_grad_pose: None,
                passes: 0,
                modes: vec![],
            }
        }
    }

    use crate::test_support::{grad_right_fd, not_modelled, scene_query_without_geometry};

    scene_query_without_geometry!(SharedWell);

    impl SceneModel for SharedWell {
        fn forward_backward(
            &mut self,
            rays: &RayBatch,
            poses: &[Se3],
            mode: PassMode,
            grads: &mut [Tangent6],
            slot_loss: &mut [SlotLoss],
        ) -> Result<PassLoss, SlamError> {
            assert!(matches!(mode, PassMode::Mapping | PassMode::MappingFieldOnly), "{mode:?}");
            self.modes.push(mode);
            self.slots_seen.resize(poses.len(), 0);
            for &s in &rays.pose_index {
                self.slots_seen[s as usize] += 1;
                slot_loss[s as usize].rays += 1;
                slot_loss[s as usize].loss_sum += 1.0 + s as f64; // slot-dependent: checks the EMAs
            }
            // As in the real model, a field-only pass leaves the pose gradients at zero.
            if mode == PassMode::Mapping {
                for (s, pose) in poses.iter().enumerate() {
                    grads[s] = grad_right_fd(pose, &self.target);
                }
            }
            if let Some(s) = self.nan_grad_pose {
                grads[s][4] = f64::NAN;
            }
            self.passes += 1;
            Ok(PassLoss { total: self.loss, ..PassLoss::default() })
        }
        fn step_field(&mut self) -> Result<bool, SlamError> {
            if self.refuse_steps {
                return Ok(false);
            }
            self.field_steps += 1;
            Ok(true)
        }
        fn save_checkpoint(&self, _: &Path) -> Result<(), SlamError> {
            Err(not_modelled("SharedWell", "checkpoint"))
        }
        fn resume_counter(&self) -> u64 {
            self.passes
        }
        fn restore(&mut self, _: &Path, _: u64) -> Result<(), SlamError> {
            Err(not_modelled("SharedWell", "checkpoint"))
        }
        fn freeze(&mut self) {}

        fn thaw(&mut self) {}
    }

    fn camera() -> PinholeCamera {
        PinholeCamera { width: 32, height: 24, fx: 25.0, fy: 25.0, cx: 15.5, cy: 11.5 }
    }

    fn frame(index: usize) -> Frame {
        Frame {
            index,
            timestamp: index as f64,
            width: 32,
            height: 24,
            rgb: vec![[10, 20, 30]; 32 * 24],
            depth_m: vec![1.0; 32 * 24],
            world_from_cam_gt: None,
        }
    }

    fn params(window: usize, hba: bool) -> MapParams {
        MapParams {
            iters: 5,
            plan: MappingPlan { n_rays: 256, global_fraction: 0.1, rho: 0.1, hba },
            window,
            optimize_keyframe_poses: true,
            optimize_current_pose: true,
            gauge_keyframe: 0,
            adam: PoseAdamParams::new(0.01, 0.01),
            loss_ema_alpha: 0.5,
        }
    }

    /// `n` keyframes of frames 0..n, all at `pose` with running loss `loss`.
    fn keyframes_at(n: usize, pose: Se3, loss: f64, rng: &mut Rng) -> KeyframeStore {
        let mut store = KeyframeStore::new();
        for i in 0..n {
            store.add(&frame(i), pose, loss, crate::RayBudget::fraction(0.05), rng).unwrap();
        }
        store
    }

    /// Five keyframes at [`off_pose`], mapped with a window of two for a current frame there too:
    /// the stats, the keyframes and the current pose afterwards.
    fn map_window_of_two(model: &mut SharedWell, seed: u64) -> (MapStats, KeyframeStore, Se3) {
        let mut rng = Rng::new(seed);
        let mut store = keyframes_at(5, off_pose(), 2.0, &mut rng);
        let mut pose = off_pose();
        let cur = frame(9);
        let current = CurrentFrame { frame: &cur, world_from_cam: &mut pose, loss: 2.0, keyframe: None };
        let stats = Mapper::new(camera()).map_frame(model, &mut store, current, &params(2, true), &mut rng).unwrap();
        (stats, store, pose)
    }

    /// 10 cm off the target of [`SharedWell::new`]`(identity)`.
    fn off_pose() -> Se3 {
        Se3::new(So3::identity(), Vec3::new(0.1, 0.0, 0.0))
    }

    #[test]
    fn window_poses_move_gauge_and_old_keyframes_stay() {
        let off = off_pose();
        let mut model = SharedWell::new(Se3::identity());
        let (_, store, pose) = map_window_of_two(&mut model, 1);
        assert_eq!(model.field_steps, 5);
        assert_eq!(model.modes, vec![PassMode::Mapping; 5], "poses move, so every pass has pose gradients");
        let moved: Vec<bool> = store.keyframes().iter().map(|k| k.world_from_cam != off).collect();
        // Window = keyframes 3 and 4; keyframe 0 is the gauge; 1 and 2 are outside the window.
        assert_eq!(moved, vec![false, false, false, true, true]);
        assert!(pose.translation.x < 0.1, "current pose optimised towards the target");
        // ℓ_k of the window keyframes moved towards their ray loss 1 + k with α = 0.5.
        assert!(store.keyframes()[4].loss_ema > 2.0 && store.keyframes()[4].loss_ema < 5.0);
        assert!(model.slots_seen[5] > 0, "current frame slot sampled");
    }

    #[test]
    fn non_finite_loss_or_field_gradient_rejects_the_iteration() {
        let off = Se3::new(So3::identity(), Vec3::new(0.1, 0.0, 0.0));
        for case in ["nan loss", "refused field step"] {
            let mut rng = Rng::new(3);
            let mut store = keyframes_at(3, off, 2.0, &mut rng);
            let mut model = SharedWell::new(Se3::identity());
            if case == "nan loss" {
                model.loss = f64::NAN;
            } else {
                model.refuse_steps = true;
            }
            let mut pose = off;
            let cur = frame(7);
            let current = CurrentFrame { frame: &cur, world_from_cam: &mut pose, loss: 2.0, keyframe: None };
            let stats =
                Mapper::new(camera()).map_frame(&mut model, &mut store, current, &params(2, true), &mut rng).unwrap();
            assert_eq!(stats.skipped_iterations, 5, "{case}");
            let refused_field = if case == "nan loss" { 0 } else { 5 };
            assert_eq!((stats.refused_field_steps, stats.refused_pose_steps), (refused_field, 0), "{case}");
            assert_eq!(model.field_steps, 0, "{case}");
            assert_eq!(pose, off, "{case}: current pose kept");
            assert!(store.keyframes().iter().all(|k| k.world_from_cam == off && k.loss_ema == 2.0), "{case}");
        }
    }

    #[test]
    fn frozen_poses_for_known_pose_mapping() {
        let mut rng = Rng::new(2);
        let off = Se3::new(So3::identity(), Vec3::new(0.1, 0.0, 0.0));
        let mut store = keyframes_at(3, off, 1.0, &mut rng);
        let mut model = SharedWell::new(Se3::identity());
        let mut pose = off;
        let cur = frame(2);
        let mut p = params(20, true);
        p.optimize_current_pose = false;
        p.optimize_keyframe_poses = false;
        let current = CurrentFrame { frame: &cur, world_from_cam: &mut pose, loss: 1.0, keyframe: Some(2) };
        Mapper::new(camera()).map_frame(&mut model, &mut store, current, &p, &mut rng).unwrap();
        assert!(store.keyframes().iter().all(|k| k.world_from_cam == off));
        assert_eq!(pose, off);
        assert_eq!(model.modes, vec![PassMode::MappingFieldOnly; 5], "no pose moves: no pose gradients asked");
        assert_eq!(model.slots_seen.len(), 3, "a keyframe current frame reuses its keyframe slot");
    }

    #[test]
    fn a_non_finite_pose_gradient_refuses_that_pose_step_only() {
        let mut model = SharedWell::new(Se3::identity());
        model.nan_grad_pose = Some(3);
        let (stats, store, pose) = map_window_of_two(&mut model, 4);
        // Window = keyframes 3 and 4 and the current frame: keyframe 3's 5 steps are refused.
        assert_eq!((stats.skipped_iterations, stats.refused_field_steps, stats.refused_pose_steps), (0, 0, 5));
        assert_eq!(model.field_steps, 5);
        let moved: Vec<bool> = store.keyframes().iter().map(|k| k.world_from_cam != off_pose()).collect();
        assert_eq!(moved, vec![false, false, false, false, true]);
        assert!(pose.translation.x < 0.1, "the current pose still moves");
    }
}

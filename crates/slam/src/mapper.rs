//! Mapping by hierarchical bundle adjustment (paper §5.3, docs/model.md §Mapping): per iteration one batch
//! from the hierarchical sampler, one mapping pass (field and pose gradients), an Adam step on the
//! field and on the optimised poses — the window keyframes (never the first keyframe: the gauge)
//! and the current frame. Each keyframe's running loss ℓ_k is an EMA of its rays' mean loss.
//! With every pose frozen this is mapping with known poses (`--gt-poses`).

use crate::SlamError;
use crate::keyframe::KeyframeStore;
use crate::model::{PassLoss, PassMode, SceneModel, SlotLoss};
use crate::pose_adam::{PoseAdam, PoseAdamParams};
use crate::sampler::{MappingPlan, MappingSampler, RayBatchBuf};
use s3slam_io::Frame;
use s3slam_math::{Rng, Se3, Tangent6};

/// Settings of one frame's mapping.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MapParams {
    /// Iterations.
    pub iters: u32,
    /// Batch composition.
    pub plan: MappingPlan,
    /// Number of newest keyframes in the window.
    pub window: usize,
    /// Optimise the window keyframes' poses (except keyframe 0).
    pub optimize_keyframe_poses: bool,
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
    /// Iterations whose loss or field gradient was not finite (their steps were skipped).
    pub skipped_iters: u32,
}

/// Reusable buffers of the mapping loop.
#[derive(Debug, Default)]
pub struct Mapper {
    sampler: MappingSampler,
    batch: RayBatchBuf,
    poses: Vec<Se3>,
    grads: Vec<Tangent6>,
    opts: Vec<Option<PoseAdam>>,
    slot_loss: Vec<SlotLoss>,
    window: Vec<usize>,
}

impl Mapper {
    /// Empty buffers.
    pub fn new() -> Self {
        Self::default()
    }

    /// Bytes held by the reusable buffers (they grow with the keyframe count: one slot each).
    pub fn memory_bytes(&self) -> usize {
        crate::tracker::batch_bytes(&self.batch)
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
            for k in newest.filter(|&k| k != 0) {
                self.opts[k] = Some(PoseAdam::new(self.poses[k]));
            }
        }
        if p.optimize_current_pose && current_slot != 0 {
            self.opts[current_slot] = Some(PoseAdam::new(self.poses[current_slot]));
        }

        let mut stats = MapStats::default();
        let mut current_loss = current.loss;
        self.grads.resize(n_slots, Tangent6::zeros());
        self.slot_loss.resize(n_slots, SlotLoss::default());
        for it in 0..p.iters {
            self.sampler.sample(
                &p.plan,
                store,
                &self.window,
                Some((current.frame, current_loss)),
                current_slot as u32,
                rng,
                &mut self.batch,
            );
            self.grads.fill(Tangent6::zeros());
            self.slot_loss.fill(SlotLoss::default());
            let loss = model.forward_backward(
                &self.batch,
                &self.poses,
                PassMode::Mapping,
                &mut self.grads,
                &mut self.slot_loss,
            )?;
            if it == 0 {
                stats.first_loss = loss;
            }
            stats.last_loss = loss;
            // A non-finite loss or field gradient rejects the whole iteration: no field step, no
            // pose step, no running-loss update, so the last good state is kept.
            if !loss.total.is_finite() || !model.step_field()? {
                stats.skipped_iters += 1;
                continue;
            }
            for (slot, opt) in self.opts.iter_mut().enumerate() {
                if let Some(opt) = opt {
                    let _ = opt.step(&self.grads[slot], &p.adam);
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
    }

    impl SharedWell {
        fn new(target: Se3) -> Self {
            Self { target, field_steps: 0, slots_seen: vec![], loss: 1.0, refuse_steps: false }
        }
    }

    use crate::test_support::grad_right_fd;

    impl SceneModel for SharedWell {
        fn forward_backward(
            &mut self,
            rays: &RayBatchBuf,
            poses: &[Se3],
            mode: PassMode,
            grads: &mut [Tangent6],
            slot_loss: &mut [SlotLoss],
        ) -> Result<PassLoss, SlamError> {
            assert_eq!(mode, PassMode::Mapping);
            self.slots_seen.resize(poses.len(), 0);
            for &s in &rays.pose_slot {
                self.slots_seen[s as usize] += 1;
                slot_loss[s as usize].rays += 1;
                slot_loss[s as usize].loss_sum += 1.0 + s as f64; // slot-dependent: checks the EMAs
            }
            for (s, pose) in poses.iter().enumerate() {
                grads[s] = grad_right_fd(pose, &self.target);
            }
            Ok(PassLoss { total: self.loss, ..PassLoss::default() })
        }
        fn step_field(&mut self) -> Result<bool, SlamError> {
            if self.refuse_steps {
                return Ok(false);
            }
            self.field_steps += 1;
            Ok(true)
        }
        fn param_count(&self) -> usize {
            0
        }
        fn save_checkpoint(&self, _: &Path) -> Result<(), SlamError> {
            Ok(())
        }
        fn query_sdf_m(&self, _: &[[f32; 3]], _: &mut [f32]) -> Result<(), SlamError> {
            Ok(())
        }
        fn query_rgb(&self, _: &[[f32; 3]], _: &mut [[f32; 3]]) -> Result<(), SlamError> {
            Ok(())
        }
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
            adam: PoseAdamParams::new(0.01, 0.01),
            loss_ema_alpha: 0.5,
        }
    }

    #[test]
    fn window_poses_move_gauge_and_old_keyframes_stay() {
        let mut store = KeyframeStore::new();
        let mut rng = Rng::new(1);
        let off = Se3::new(So3::identity(), Vec3::new(0.1, 0.0, 0.0));
        for i in 0..5 {
            store.add(&frame(i), off, 2.0, 0.05, &mut rng).unwrap();
        }
        let mut model = SharedWell::new(Se3::identity());
        let mut pose = off;
        let cur = frame(9);
        let current = CurrentFrame { frame: &cur, world_from_cam: &mut pose, loss: 2.0, keyframe: None };
        Mapper::new().map_frame(&mut model, &mut store, current, &params(2, true), &mut rng).unwrap();
        assert_eq!(model.field_steps, 5);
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
            let mut store = KeyframeStore::new();
            let mut rng = Rng::new(3);
            for i in 0..3 {
                store.add(&frame(i), off, 2.0, 0.05, &mut rng).unwrap();
            }
            let mut model = SharedWell::new(Se3::identity());
            if case == "nan loss" {
                model.loss = f64::NAN;
            } else {
                model.refuse_steps = true;
            }
            let mut pose = off;
            let cur = frame(7);
            let current = CurrentFrame { frame: &cur, world_from_cam: &mut pose, loss: 2.0, keyframe: None };
            let stats = Mapper::new().map_frame(&mut model, &mut store, current, &params(2, true), &mut rng).unwrap();
            assert_eq!(stats.skipped_iters, 5, "{case}");
            assert_eq!(model.field_steps, 0, "{case}");
            assert_eq!(pose, off, "{case}: current pose kept");
            assert!(store.keyframes().iter().all(|k| k.world_from_cam == off && k.loss_ema == 2.0), "{case}");
        }
    }

    #[test]
    fn frozen_poses_for_known_pose_mapping() {
        let mut store = KeyframeStore::new();
        let mut rng = Rng::new(2);
        let off = Se3::new(So3::identity(), Vec3::new(0.1, 0.0, 0.0));
        for i in 0..3 {
            store.add(&frame(i), off, 1.0, 0.05, &mut rng).unwrap();
        }
        let mut model = SharedWell::new(Se3::identity());
        let mut pose = off;
        let cur = frame(2);
        let mut p = params(20, true);
        p.optimize_current_pose = false;
        p.optimize_keyframe_poses = false;
        let current = CurrentFrame { frame: &cur, world_from_cam: &mut pose, loss: 1.0, keyframe: Some(2) };
        Mapper::new().map_frame(&mut model, &mut store, current, &p, &mut rng).unwrap();
        assert!(store.keyframes().iter().all(|k| k.world_from_cam == off));
        assert_eq!(pose, off);
        assert_eq!(model.slots_seen.len(), 3, "a keyframe current frame reuses its keyframe slot");
    }
}

//! Final refinement (not in the paper; docs/model.md §Final refinement): once the last frame is in,
//! each submap's field takes `mapping.final_iters` more field-only iterations of the loss of paper
//! eq. (5) on rays drawn uniformly from every frame mapped into it, at the poses they were mapped with.
//!
//! Why: HBA replays each keyframe's few stored rays all run long, so the field fits their noise
//! (bumpy walls where the depth is noisy). The frames between keyframes saw the same surfaces
//! through other pixels; fitting their rays once at the end averages that noise, as depth fusion
//! does, without touching tracking (the poses are held fixed; HBA moves none by default).

use crate::SlamError;
use crate::keyframe::{StoredRay, pick_rays};
use crate::model::{PassMode, SceneModel, SlotLoss};
use crate::records::RefinementRecord;
use s3slam_io::Frame;
use s3slam_math::{PinholeCamera, Rng, Se3, Tangent6};
use s3slam_render::RayBatch;

/// One mapped frame's rays kept for the final refinement.
#[derive(Clone, Debug, PartialEq)]
pub struct MappedRays {
    /// Index of the frame in the input stream.
    pub frame_index: usize,
    /// The submap it was mapped into (0 = the first).
    pub submap: usize,
    /// Its pose in the frame that submap's field was mapped in (what the field was trained with).
    pub mapped_from_cam: Se3,
    /// The stored pixels (a seeded random subset of the image).
    pub rays: Vec<StoredRay>,
}

/// The rays of every mapped frame, oldest first, until the final refinement uses them.
#[derive(Clone, Debug, Default)]
pub struct RefinementStore {
    frames: Vec<MappedRays>,
    pick_scratch: Vec<u32>,
}

impl RefinementStore {
    /// A store holding `frames` (a resumed run's).
    pub fn from_frames(frames: Vec<MappedRays>) -> Self {
        Self { frames, pick_scratch: Vec::new() }
    }

    /// Keeps `n_rays` distinct pixels of `frame` (drawn with `rng`), mapped into `submap` at
    /// `mapped_from_cam`.
    pub fn add(
        &mut self,
        frame: &Frame,
        submap: usize,
        mapped_from_cam: Se3,
        n_rays: usize,
        rng: &mut Rng,
    ) -> Result<(), SlamError> {
        let rays = pick_rays(frame, n_rays, rng, &mut self.pick_scratch)?;
        self.frames.push(MappedRays { frame_index: frame.index, submap, mapped_from_cam, rays });
        Ok(())
    }

    /// The kept frames, oldest first.
    pub fn frames(&self) -> &[MappedRays] {
        &self.frames
    }

    /// The kept frames of `submap`, oldest first.
    pub fn of_submap(&self, submap: usize) -> Vec<&MappedRays> {
        self.frames.iter().filter(|f| f.submap == submap).collect()
    }

    /// Drops everything kept (after the refinement), freeing the memory.
    pub fn clear(&mut self) {
        self.frames = Vec::new();
        self.pick_scratch = Vec::new();
    }

    /// Bytes held.
    pub fn memory_bytes(&self) -> usize {
        self.frames.capacity() * size_of::<MappedRays>()
            + self.frames.iter().map(|f| f.rays.capacity() * size_of::<StoredRay>()).sum::<usize>()
            + self.pick_scratch.capacity() * size_of::<u32>()
    }
}

/// Fits `model` for `iters` field-only iterations, each on `rays_per_iter` rays drawn uniformly
/// (with replacement) from all of `frames`' rays, seen through `camera` at each frame's
/// `mapped_from_cam`. The poses are held fixed. Nothing happens without frames or rays. The record's
/// `submap` and `time_s` are left for the caller.
pub fn refine(
    model: &mut dyn SceneModel,
    camera: &PinholeCamera,
    frames: &[&MappedRays],
    iters: u32,
    rays_per_iter: usize,
    rng: &mut Rng,
) -> Result<RefinementRecord, SlamError> {
    let mut prefix = Vec::with_capacity(frames.len() + 1);
    prefix.push(0usize);
    for f in frames {
        prefix.push(prefix[prefix.len() - 1] + f.rays.len());
    }
    let total = prefix[prefix.len() - 1];
    let mut stats = RefinementRecord { frames: frames.len(), rays: total, ..RefinementRecord::default() };
    if total == 0 || rays_per_iter == 0 {
        return Ok(stats);
    }
    let poses: Vec<Se3> = frames.iter().map(|f| f.mapped_from_cam).collect();
    let mut batch = RayBatch::with_capacity(rays_per_iter);
    let mut pose_grads = vec![Tangent6::zeros(); poses.len()];
    let mut slot_losses = vec![SlotLoss::default(); poses.len()];
    for it in 0..iters {
        batch.clear();
        for _ in 0..rays_per_iter {
            let g = rng.below(total);
            let slot = prefix.partition_point(|&p| p <= g) - 1;
            let r = &frames[slot].rays[g - prefix[slot]];
            batch.push_pixel(camera, r.col as u32, r.row as u32, r.rgb, r.depth_m, slot as u32);
        }
        pose_grads.fill(Tangent6::zeros());
        slot_losses.fill(SlotLoss::default());
        let loss =
            model.forward_backward(&batch, &poses, PassMode::MappingFieldOnly, &mut pose_grads, &mut slot_losses)?;
        let stepped = loss.total.is_finite() && model.step_field()?;
        if !stepped {
            stats.skipped_iterations += 1;
        }
        if it == 0 {
            stats.first_loss = loss.total;
        }
        stats.last_loss = loss.total;
        stats.iters += 1;
    }
    Ok(stats)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::model::{PassLoss, SceneQuery};
    use crate::test_support::{not_modelled, scene_query_without_geometry};
    use s3slam_math::Vec3;
    use std::path::Path;

    /// Records what each pass was given; its loss is `loss` (NaN to test the skip).
    struct Recorder {
        loss: f64,
        modes: Vec<PassMode>,
        poses: Vec<Vec<Se3>>,
        /// (pose slot, depth) of every ray of every pass.
        rays: Vec<(u32, f32)>,
        steps: u32,
    }

    scene_query_without_geometry!(Recorder);

    impl SceneModel for Recorder {
        fn forward_backward(
            &mut self,
            rays: &RayBatch,
            poses: &[Se3],
            mode: PassMode,
            _: &mut [Tangent6],
            _: &mut [SlotLoss],
        ) -> Result<PassLoss, SlamError> {
            self.modes.push(mode);
            self.poses.push(poses.to_vec());
            self.rays.extend(rays.pose_index.iter().copied().zip(rays.depth_m.iter().copied()));
            Ok(PassLoss { total: self.loss, ..PassLoss::default() })
        }
        fn step_field(&mut self) -> Result<bool, SlamError> {
            self.steps += 1;
            Ok(true)
        }
        fn save_checkpoint(&self, _: &Path) -> Result<(), SlamError> {
            Err(not_modelled("Recorder", "checkpoint"))
        }
        fn resume_counter(&self) -> u64 {
            0
        }
        fn restore(&mut self, _: &Path, _: u64) -> Result<(), SlamError> {
            Err(not_modelled("Recorder", "checkpoint"))
        }
        fn freeze(&mut self) {}
        fn thaw(&mut self) {}
    }

    fn recorder(loss: f64) -> Recorder {
        Recorder { loss, modes: Vec::new(), poses: Vec::new(), rays: Vec::new(), steps: 0 }
    }

    fn camera() -> PinholeCamera {
        PinholeCamera { width: 32, height: 24, fx: 25.0, fy: 25.0, cx: 15.5, cy: 11.5 }
    }

    /// A 32 × 24 frame whose depth at pixel p is `base + p / 10 000`, so a ray's depth names its pixel.
    fn frame(index: usize, base: f32) -> Frame {
        Frame {
            index,
            timestamp: index as f64,
            width: 32,
            height: 24,
            rgb: (0..32 * 24).map(|p| [(p % 251) as u8, 0, 0]).collect(),
            depth_m: (0..32 * 24).map(|p| base + p as f32 / 10_000.0).collect(),
            world_from_cam_gt: None,
        }
    }

    #[test]
    fn a_kept_frame_holds_distinct_pixels_with_their_values() {
        let mut store = RefinementStore::default();
        let f = frame(7, 1.0);
        let pose = Se3::new(s3slam_math::So3::identity(), Vec3::new(0.1, 0.2, 0.3));
        store.add(&f, 2, pose, 100, &mut Rng::new(1)).unwrap();
        let kept = &store.frames()[0];
        assert_eq!((kept.frame_index, kept.submap, kept.mapped_from_cam, kept.rays.len()), (7, 2, pose, 100));
        let mut pixels: Vec<usize> = kept.rays.iter().map(|r| r.row as usize * 32 + r.col as usize).collect();
        for (r, &p) in kept.rays.iter().zip(&pixels) {
            assert_eq!((r.depth_m, r.rgb), (f.depth_m[p], f.rgb[p]));
        }
        pixels.dedup();
        assert_eq!(pixels.len(), 100, "distinct pixels, in row-major order");
        // More than the image asks for keeps the whole image once.
        store.add(&f, 0, pose, 10_000, &mut Rng::new(1)).unwrap();
        assert_eq!(store.frames()[1].rays.len(), 32 * 24);
        assert_eq!(store.of_submap(0).len(), 1);
        assert!(store.memory_bytes() >= (100 + 32 * 24) * size_of::<StoredRay>());
        store.clear();
        assert_eq!((store.frames().len(), store.memory_bytes()), (0, 0));
    }

    /// Every pass is field-only, gets each frame's pose in its slot, and draws rays uniformly over all
    /// kept rays: a frame that kept three times the rays gets about three times the draws, and every
    /// ray drawn is one its slot's frame kept.
    #[test]
    fn draws_are_uniform_over_the_kept_rays_at_each_frames_pose() {
        let mut store = RefinementStore::default();
        let poses = [
            Se3::new(s3slam_math::So3::identity(), Vec3::new(1.0, 0.0, 0.0)),
            Se3::new(s3slam_math::So3::identity(), Vec3::new(0.0, 2.0, 0.0)),
        ];
        store.add(&frame(0, 1.0), 0, poses[0], 50, &mut Rng::new(3)).unwrap();
        store.add(&frame(4, 2.0), 0, poses[1], 150, &mut Rng::new(4)).unwrap();
        let frames = store.of_submap(0);
        let mut model = recorder(0.5);
        let r = refine(&mut model, &camera(), &frames, 40, 100, &mut Rng::new(9)).unwrap();
        assert_eq!((r.frames, r.rays, r.iters, r.skipped_iterations), (2, 200, 40, 0));
        assert_eq!((r.first_loss, r.last_loss, model.steps), (0.5, 0.5, 40));
        assert!(model.modes.iter().all(|&m| m == PassMode::MappingFieldOnly));
        assert!(model.poses.iter().all(|p| p == &poses));
        let kept = |slot: usize| frames[slot].rays.iter().map(|r| r.depth_m).collect::<Vec<_>>();
        let (kept0, kept1) = (kept(0), kept(1));
        for &(slot, depth) in &model.rays {
            assert!([&kept0, &kept1][slot as usize].contains(&depth), "slot {slot} drew depth {depth}");
        }
        let second = model.rays.iter().filter(|(s, _)| *s == 1).count() as f64 / model.rays.len() as f64;
        // 4 000 draws with p = 0.75: the standard deviation is 0.7 %.
        assert!((second - 0.75).abs() < 0.03, "share of the second frame {second}");
    }

    #[test]
    fn a_non_finite_loss_takes_no_step_and_nothing_to_fit_does_nothing() {
        let mut store = RefinementStore::default();
        store.add(&frame(0, 1.0), 0, Se3::identity(), 20, &mut Rng::new(3)).unwrap();
        let mut model = recorder(f64::NAN);
        let r = refine(&mut model, &camera(), &store.of_submap(0), 5, 10, &mut Rng::new(9)).unwrap();
        assert_eq!((r.iters, r.skipped_iterations, model.steps), (5, 5, 0));
        let mut model = recorder(1.0);
        let r = refine(&mut model, &camera(), &store.of_submap(1), 5, 10, &mut Rng::new(9)).unwrap();
        assert_eq!((r.frames, r.iters, model.modes.len()), (0, 0, 0));
    }

    /// On the real field: refining on a plane's rays lowers the loss, and the same seed gives the
    /// same field bit for bit.
    #[test]
    fn refining_the_neural_field_fits_its_rays_deterministically() {
        let mut cfg = crate::SlamConfig::default();
        cfg.field.levels = 4;
        cfg.field.log2_table_size = 10;
        cfg.field.finest_cell_m = 0.1;
        cfg.render.samples_per_ray = 16;
        let scene_box = s3slam_math::Aabb::cube(Vec3::zeros(), 4.0);
        let mut plane = frame(0, 0.0);
        plane.depth_m.iter_mut().for_each(|d| *d = 1.2);
        let mut store = RefinementStore::default();
        store.add(&plane, 0, Se3::identity(), 400, &mut Rng::new(5)).unwrap();
        let fit = || {
            let mut model = crate::NeuralModel::new(&cfg, &scene_box).unwrap();
            let r = refine(&mut model, &camera(), &store.of_submap(0), 30, 128, &mut Rng::new(2)).unwrap();
            let points: Vec<[f32; 3]> = (0..20).map(|i| [0.0, 0.0, 0.6 + 0.06 * i as f32]).collect();
            let mut sdf = vec![0f32; points.len()];
            model.query_sdf_m(&points, &mut sdf).unwrap();
            (r, sdf)
        };
        let (r, sdf) = fit();
        assert_eq!((r.iters, r.skipped_iterations), (30, 0));
        assert!(r.last_loss < 0.5 * r.first_loss, "loss {} -> {}", r.first_loss, r.last_loss);
        let (r2, sdf2) = fit();
        assert_eq!(r.last_loss.to_bits(), r2.last_loss.to_bits());
        assert!(sdf.iter().zip(&sdf2).all(|(a, b)| a.to_bits() == b.to_bits()));
    }
}

//! The step core driven frame by frame, as a library user does: `Slam::step` and `Slam::refine_map`
//! give the same run as `run` over the dataset, and `save` + `Slam::resume` continue it bit for bit.

use crate::pipeline::{out_dir, sequence, tiny_config};
use s3slam_io::Dataset;
use s3slam_slam::run_folder::files;
use s3slam_slam::{NullObserver, Slam, SlamConfig, run};
use s3slam_synth::default_trajectory;

fn bytes(dir: &std::path::Path, name: &str) -> Vec<u8> {
    std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"))
}

#[test]
fn stepping_by_hand_equals_the_dataset_run_and_save_resume_continues_it() {
    let seq = sequence(default_trajectory(8));
    let cfg = tiny_config();
    let full = out_dir("lib-full");
    run(&seq, &cfg, &full, &mut NullObserver).unwrap();

    // Frame by frame through the core, in one go.
    let mut slam = Slam::new(cfg.clone(), seq.camera()).unwrap();
    for i in 0..seq.len() {
        slam.step(&seq.frame(i).unwrap()).unwrap();
    }
    // The final refinement, as `run` does it: every submap once, with all its mapped frames.
    let refined = slam.refine_map().unwrap();
    assert_eq!(refined.len(), 1, "one submap");
    assert_eq!((refined[0].submap, refined[0].iters, refined[0].skipped_iterations), (0, cfg.mapping.final_iters, 0));
    let pixels = (seq.camera().width * seq.camera().height) as usize;
    let per_frame = pixels.min(cfg.mapping.final_rays_per_frame as usize);
    assert!(refined[0].frames >= 2 && refined[0].rays == refined[0].frames * per_frame, "{:?}", refined[0]);
    assert!(refined[0].last_loss < refined[0].first_loss, "{:?}", refined[0]);
    assert!(slam.refine_map().unwrap().is_empty(), "a second call refines nothing");
    let by_hand = out_dir("lib-by-hand");
    slam.save(&by_hand).unwrap();
    for f in files::REPRODUCIBLE {
        assert!(bytes(&full, f) == bytes(&by_hand, f), "{f}: Slam::step differs from run()");
    }
    // The saved folder is a complete run folder: metrics read back, and it can be resumed.
    let m = s3slam_slam::RunFolder::open(&by_hand).read_metrics().unwrap();
    assert_eq!((m.frames, m.dataset.as_str()), (8, s3slam_slam::slam::LIBRARY_DATASET));

    // Four frames, save, resume in a new system, the other four.
    let mut first = Slam::new(cfg.clone(), seq.camera()).unwrap();
    for i in 0..4 {
        first.step(&seq.frame(i).unwrap()).unwrap();
    }
    let half = out_dir("lib-half");
    first.save(&half).unwrap();
    drop(first);
    let mut second = Slam::resume(&half).unwrap();
    assert_eq!(second.trajectory().len(), 4);
    for i in 4..8 {
        second.step(&seq.frame(i).unwrap()).unwrap();
    }
    assert_eq!(second.trajectory(), slam.trajectory(), "poses after save + resume");
    // The rays kept before the save came back with the resume: the refined map is the same.
    let untimed = |r: Vec<s3slam_slam::records::RefinementRecord>| -> Vec<_> {
        r.into_iter().map(|r| s3slam_slam::records::RefinementRecord { time_s: 0.0, ..r }).collect()
    };
    assert_eq!(untimed(second.refine_map().unwrap()), untimed(refined));
    let resumed = out_dir("lib-resumed");
    second.save(&resumed).unwrap();
    for f in [files::TRAJECTORY, files::KEYFRAMES, files::MESH, files::FIELD] {
        assert!(bytes(&full, f) == bytes(&resumed, f), "{f}: save + resume differs from one run");
    }
    for d in [full, by_hand, half, resumed] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn a_frame_of_the_wrong_size_is_an_error_not_a_panic() {
    let seq = sequence(default_trajectory(2));
    let mut slam = Slam::new(SlamConfig::default(), seq.camera()).unwrap();
    let mut frame = seq.frame(0).unwrap();
    frame.depth_m.pop();
    let e = slam.step(&frame).unwrap_err().to_string();
    assert!(e.contains("frame 0"), "{e}");
    assert!(Slam::resume(std::path::Path::new("/nonexistent/run")).is_err());
}

#[test]
fn mapping_every_third_frame_maps_keyframes_and_every_third_frame_only() {
    let seq = sequence(default_trajectory(9));
    let mut cfg = tiny_config();
    cfg.mapping.every_frames = 3;
    let mut slam = Slam::new(cfg, seq.camera()).unwrap();
    let mut mapped = Vec::new();
    for i in 0..seq.len() {
        let o = slam.step(&seq.frame(i).unwrap()).unwrap();
        let is_mapped = o.timing.mapping_s > 0.0;
        // The schedule: the first frame, every keyframe, and frames 3, 6, ... counted from the first.
        assert_eq!(is_mapped, i % 3 == 0 || o.keyframe.is_some(), "frame {i}: mapped {is_mapped}, {o:?}");
        mapped.push(is_mapped);
    }
    assert!(mapped.iter().filter(|m| !**m).count() >= 3, "some frames are not mapped: {mapped:?}");
}

/// With the depth filter on, keyframes store the smoothed depth (docs/model.md §Depth filter); off, the
/// default, they store the measured depth.
#[test]
fn keyframes_store_the_filtered_depth_when_the_filter_is_on() {
    let seq = sequence(default_trajectory(2));
    let mut frame = seq.frame(0).unwrap();
    let mut rng = s3slam_math::Rng::new(1);
    for d in frame.depth_m.iter_mut().filter(|d| **d > 0.0) {
        *d += (0.01 * rng.normal()) as f32;
    }
    let mut cfg = tiny_config();
    cfg.mapping.depth_filter_radius_px = 2;
    let smoothed = cfg.mapping.depth_filter(cfg.tracking.depth_noise).smooth(&frame.depth_m, frame.width as usize);
    assert!(smoothed != frame.depth_m);
    for (radius, want) in [(0, &frame.depth_m), (2, &smoothed)] {
        cfg.mapping.depth_filter_radius_px = radius;
        let mut slam = Slam::new(cfg.clone(), seq.camera()).unwrap();
        slam.step(&frame).unwrap();
        let rays = &slam.keyframe_list()[0].rays;
        assert!(rays.len() > 10, "{} rays", rays.len());
        for r in rays {
            let i = r.row as usize * frame.width as usize + r.col as usize;
            assert_eq!(r.depth_m, want[i], "radius {radius}, pixel ({}, {})", r.col, r.row);
        }
    }
}

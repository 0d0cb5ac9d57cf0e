//! Determinism and interrupt/resume: the same seed gives bit-identical run folders on 1
//! and 2 threads; a run stopped between frames (the test hook for Ctrl-C) writes a complete,
//! resumable folder, and resuming it ends with the same trajectory, keyframes, field and mesh as
//! the uninterrupted run, bit for bit.

use crate::pipeline::{
    assert_complete, keyframe_frames, metrics, out_dir, sequence, swing_config, swing_trajectory, tiny_config,
};
use s3slam_io::Dataset;
use s3slam_slam::run_folder::files;
use s3slam_slam::{FrameProgress, NullObserver, RunObserver, resume, run};
use s3slam_synth::default_trajectory;
use safetensors::SafeTensors;
use std::path::Path;

/// Asks the run to stop once `after` frames have been processed.
struct StopAfter {
    after: usize,
    seen: usize,
}

impl RunObserver for StopAfter {
    fn on_frame(&mut self, _: &FrameProgress) {
        self.seen += 1;
    }
    fn should_stop(&mut self) -> bool {
        self.seen >= self.after
    }
}

fn bytes(dir: &Path, file: &str) -> Vec<u8> {
    std::fs::read(dir.join(file)).unwrap_or_else(|e| panic!("{}: {e}", dir.join(file).display()))
}

/// Asserts that two safetensors files hold the same tensors (names, dtypes, shapes, bytes) and the
/// same metadata: says which tensor differs when the bytes do.
fn assert_same_tensors(a: &Path, b: &Path) {
    let (ba, bb) = (std::fs::read(a).unwrap(), std::fs::read(b).unwrap());
    let (ta, tb) = (SafeTensors::deserialize(&ba).unwrap(), SafeTensors::deserialize(&bb).unwrap());
    let mut names = ta.names();
    names.sort();
    let mut names_b = tb.names();
    names_b.sort();
    assert_eq!(names, names_b);
    assert!(names.len() > 10, "{names:?}");
    for n in names {
        let (x, y) = (ta.tensor(n).unwrap(), tb.tensor(n).unwrap());
        assert!(x.dtype() == y.dtype() && x.shape() == y.shape() && x.data() == y.data(), "tensor {n} differs");
    }
    let meta = |bytes: &[u8]| SafeTensors::read_metadata(bytes).unwrap().1.metadata().clone();
    assert_eq!(meta(&ba), meta(&bb));
}

#[test]
fn one_and_two_threads_give_bit_identical_runs() {
    let seq = sequence(default_trajectory(4));
    let cfg = tiny_config();
    let dirs: Vec<_> = [1, 2]
        .iter()
        .map(|&threads| {
            let dir = out_dir(&format!("threads{threads}"));
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| run(&seq, &cfg, &dir, &mut NullObserver)).unwrap();
            dir
        })
        .collect();
    assert_same_tensors(&dirs[0].join("field.safetensors"), &dirs[1].join("field.safetensors"));
    for f in files::REPRODUCIBLE {
        assert!(bytes(&dirs[0], f) == bytes(&dirs[1], f), "{f} differs between 1 and 2 threads");
    }
    let mesh = s3slam_io::read_ply(&dirs[0].join("mesh.ply")).unwrap();
    assert!(mesh.num_faces() > 100, "a mesh worth comparing: {} faces", mesh.num_faces());
    for d in dirs {
        let _ = std::fs::remove_dir_all(d);
    }
}

/// Files in `dir` whose names start with `prefix`.
fn resume_files(dir: &Path, prefix: &str) -> usize {
    std::fs::read_dir(dir)
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with(prefix))
        .count()
}

#[test]
fn an_interrupted_run_resumes_to_the_uninterrupted_result() {
    let seq = sequence(default_trajectory(8));
    let cfg = tiny_config();
    let full = out_dir("uninterrupted");
    let summary = run(&seq, &cfg, &full, &mut NullObserver).unwrap();
    assert!(!summary.interrupted);

    let dir = out_dir("interrupted");
    let stopped = run(&seq, &cfg, &dir, &mut StopAfter { after: 4, seen: 0 }).unwrap();
    assert!(stopped.interrupted);
    assert_eq!(stopped.frames, 4);
    assert_complete(&dir);
    assert!(dir.join(files::RESUME_STATE).is_file(), "resume.toml missing");
    for prefix in ["resume-arrays.", "resume-field."] {
        assert_eq!(resume_files(&dir, prefix), 1, "one {prefix}N.safetensors");
    }
    let m = metrics(&dir);
    assert_eq!(m["interrupted"], true);
    assert_eq!(m["frames"], 4);
    assert!(std::fs::read_to_string(dir.join("log.txt")).unwrap().contains("stopping before frame 4"));
    // The trajectory so far is the uninterrupted run's first rows up to HBA refinements of later
    // frames: same row count as frames processed.
    assert_eq!(s3slam_io::trajectory::read_tum(&dir.join("trajectory.txt")).unwrap().len(), 4);

    // A second interruption, then the rest.
    let again = resume(&seq, &dir, &[], &mut StopAfter { after: 2, seen: 0 }).unwrap();
    assert!(again.interrupted);
    assert_eq!(again.frames, 6);
    let done = resume(&seq, &dir, &[], &mut NullObserver).unwrap();
    assert!(!done.interrupted);
    assert_eq!(done.frames, 8);
    // Field parameters and Adam state too (tensor by tensor first, for a precise message).
    assert_same_tensors(&full.join("field.safetensors"), &dir.join("field.safetensors"));
    for f in files::REPRODUCIBLE {
        assert!(bytes(&full, f) == bytes(&dir, f), "{f} differs after interrupt + resume");
    }
    let m = metrics(&dir);
    assert_eq!(m["interrupted"], false);
    assert_eq!(m["resumed"], 2);
    assert_eq!(m["tracking"].as_array().unwrap().len(), 7, "tracking records carried over");
    let frames_of = |m: &serde_json::Value| -> Vec<u64> {
        m["frame_times"].as_array().unwrap().iter().map(|t| t["frame"].as_u64().unwrap()).collect()
    };
    assert_eq!(frames_of(&m), frames_of(&metrics(&full)), "per-frame times carried over");
    assert!(!dir.join(files::RESUME_STATE).exists(), "a finished run holds no resume state");
    assert_eq!(resume_files(&dir, "resume-"), 0, "nor resume arrays");
    let log = std::fs::read_to_string(dir.join("log.txt")).unwrap();
    assert!(log.contains("resumed at frame 4") && log.contains("resumed at frame 6"), "the log is continued");
    // Nothing left to resume now; a folder of another dataset is refused.
    let e = resume(&seq, &dir, &[], &mut NullObserver).unwrap_err();
    assert!(e.to_string().contains("no resume state"), "{e}");
    let _ = std::fs::remove_dir_all(&full);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_run_with_the_frame_to_frame_term_resumes_bit_for_bit() {
    // The term's reference image (the last frame's smoothed intensity) is part of the resume state.
    let seq = sequence(default_trajectory(6));
    let mut cfg = tiny_config();
    cfg.tracking.frame_to_frame_weight = 0.3;
    let full = out_dir("f2f_uninterrupted");
    run(&seq, &cfg, &full, &mut NullObserver).unwrap();
    let dir = out_dir("f2f_interrupted");
    assert!(run(&seq, &cfg, &dir, &mut StopAfter { after: 3, seen: 0 }).unwrap().interrupted);
    let arrays = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_string_lossy().starts_with("resume-arrays."))
        .unwrap();
    let data = std::fs::read(&arrays).unwrap();
    let st = SafeTensors::deserialize(&data).unwrap();
    let reference = st.tensor("tracking.reference_intensity").unwrap();
    let camera = seq.camera();
    assert_eq!(reference.shape(), [(camera.width / 2 * (camera.height / 2)) as usize], "half resolution");
    assert!(!resume(&seq, &dir, &[], &mut NullObserver).unwrap().interrupted);
    for f in files::REPRODUCIBLE {
        assert!(bytes(&full, f) == bytes(&dir, f), "{f} differs after interrupt + resume");
    }
    // The term is in effect: without it the trajectory differs.
    cfg.tracking.frame_to_frame_weight = 0.0;
    let off = out_dir("f2f_off");
    run(&seq, &cfg, &off, &mut NullObserver).unwrap();
    assert!(bytes(&full, "trajectory.txt") != bytes(&off, "trajectory.txt"));
    for d in [full, dir, off] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn resume_refuses_another_dataset() {
    let cfg = tiny_config();
    let dir = out_dir("other-dataset");
    let stopped = run(&sequence(default_trajectory(5)), &cfg, &dir, &mut StopAfter { after: 2, seen: 0 }).unwrap();
    assert!(stopped.interrupted);
    let e = resume(&sequence(default_trajectory(6)), &dir, &[], &mut NullObserver).unwrap_err();
    assert!(e.to_string().contains("5 frames") && e.to_string().contains("6 frames"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn memory_is_accounted_by_owner() {
    let dir = out_dir("memory");
    let cfg = tiny_config();
    run(&sequence(default_trajectory(3)), &cfg, &dir, &mut NullObserver).unwrap();
    let m = metrics(&dir);
    let mem = &m["memory"];
    let get = |k: &str| mem[k].as_u64().unwrap_or_else(|| panic!("memory.{k} missing: {mem}"));
    assert_eq!(get("parameters"), m["param_bytes"].as_u64().unwrap());
    // Adam: two f32 moments per parameter, plus one u32 step count per table entry (F = 2 features).
    let p = get("parameters");
    assert!(get("optimizer_state") >= 2 * p && get("optimizer_state") <= 2 * p + p / 2 + 4096, "{mem}");
    assert!(get("gradient_buffers") >= p, "{mem}");
    assert_eq!(get("keyframe_store"), m["keyframe_store_bytes"].as_u64().unwrap());
    assert!(get("keyframe_depth_for_meshing") > 0 && get("keyframe_depth_for_meshing") < get("keyframe_store"));
    assert!(get("buffers") > 0 && get("per_frame_records") > 0 && get("surface_voxels") > 0);
    let owners = [
        "parameters",
        "optimizer_state",
        "gradient_buffers",
        "keyframe_store",
        "refinement_rays",
        "per_frame_records",
        "surface_voxels",
        "buffers",
    ];
    // The rays kept for the final refinement (12 bytes each), freed once it ran, are still counted.
    let kept_rays = m["refinement"][0]["rays"].as_u64().unwrap();
    assert!(kept_rays > 0 && get("refinement_rays") >= 12 * kept_rays, "{mem}");
    let sum = owners.iter().map(|k| get(k)).sum::<u64>();
    assert_eq!(get("accounted"), sum);
    // A finished run frees its training state before the final meshing: the record above is what it
    // held, and the kernel's phase times survive the freeing.
    assert!(m["model_timings"]["kernel_wall_s"].as_f64().unwrap() > 0.0, "{}", m["model_timings"]);
    if cfg!(target_os = "linux") {
        assert!(get("peak_rss") >= get("rss_at_end"));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_run_interrupted_mid_swing_keeps_its_turn_back_keyframe() {
    // Stopped after the swing's extreme (frames 0–5): the rule's peak must survive the resume, or
    // the keyframe comes a frame late (the unseen share would start over from the return leg).
    let (seq, cfg) = (sequence(swing_trajectory()), swing_config());
    let full = out_dir("swing-full");
    run(&seq, &cfg, &full, &mut NullObserver).unwrap();
    let dir = out_dir("swing-interrupted");
    assert!(run(&seq, &cfg, &dir, &mut StopAfter { after: 6, seen: 0 }).unwrap().interrupted);
    assert_eq!(keyframe_frames(&dir), vec![0], "no turn-back keyframe before the stop");
    resume(&seq, &dir, &[], &mut NullObserver).unwrap();
    assert_eq!(keyframe_frames(&dir), keyframe_frames(&full));
    assert_eq!(metrics(&dir)["turn_back_keyframes"], 1);
    for f in files::REPRODUCIBLE {
        assert!(bytes(&full, f) == bytes(&dir, f), "{f} differs after interrupt + resume");
    }
    let _ = std::fs::remove_dir_all(&full);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_run_resumed_across_submap_hand_offs_and_a_loop_ends_as_the_uninterrupted_one() {
    let (seq, cfg) = (crate::submaps::there_and_back(), crate::submaps::submap_config());
    let full = out_dir("submaps-uninterrupted");
    run(&seq, &cfg, &full, &mut NullObserver).unwrap();
    let m = metrics(&full);
    let switch = m["submap_starts"][0]["frame"].as_u64().expect("the walk starts a second submap") as usize;
    let closed = m["loops"].as_array().unwrap().iter().find(|l| l["accepted"] == true).expect("a loop is closed");
    let closed = closed["frame"].as_u64().unwrap() as usize;
    assert!(5 < switch && switch < closed && closed + 3 < seq.trajectory.len(), "{switch} {closed}");
    // Stopped before the first hand-off, then just after the first loop closed (the retired
    // submaps' fields, corrections and loop edges are saved), then run to the end.
    let dir = out_dir("submaps-interrupted");
    run(&seq, &cfg, &dir, &mut StopAfter { after: switch - 3, seen: 0 }).unwrap();
    assert_eq!(resume_files(&dir, "resume-submap."), 0);
    resume(&seq, &dir, &[], &mut StopAfter { after: closed + 2 - (switch - 3), seen: 0 }).unwrap();
    let n_retired = m["submap_starts"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|s| s["frame"].as_u64().unwrap() as usize <= closed)
        .count();
    assert_eq!(resume_files(&dir, "resume-submap."), n_retired, "one file per retired submap");
    let state = std::fs::read_to_string(dir.join(files::RESUME_STATE)).unwrap();
    assert!(state.contains("[[slam.loops]]") && state.contains("correction"), "loops and corrections saved");
    // Two frames after the loop the camera is still in the submap the loop moved.
    assert!(state.contains("active_correction"), "the active submap's correction saved");
    let done = resume(&seq, &dir, &[], &mut NullObserver).unwrap();
    assert!(!done.interrupted);
    assert_same_tensors(&full.join("field.safetensors"), &dir.join("field.safetensors"));
    for f in files::REPRODUCIBLE {
        assert!(bytes(&full, f) == bytes(&dir, f), "{f} differs after resuming across hand-offs and a loop");
    }
    let d = metrics(&dir);
    for key in ["submap_starts", "loops", "loops_accepted", "submaps"] {
        assert_eq!(d[key], m[key], "{key}");
    }
    assert_eq!(resume_files(&dir, "resume-"), 0, "a finished run holds no resume files");
    let _ = std::fs::remove_dir_all(&full);
    let _ = std::fs::remove_dir_all(&dir);
}

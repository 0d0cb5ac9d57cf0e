//! Interrupt and resume (docs/formats.md §Resume files): the pipeline's state between two
//! frames, written into the run folder when a run is stopped and read back by
//! [`crate::pipeline::resume`], so that a resumed deterministic run ends with the same trajectory
//! as an uninterrupted one, bit for bit.
//!
//! - `resume.toml`: the small state — next frame, frame poses (relative to their anchor keyframes),
//!   keyframe poses and running losses ℓ_k, the velocity history, the failure detector, the
//!   kernel's pass counter (its ray-sample RNG stream), and the metrics records. TOML, because it
//!   writes and reads every f64 exactly (shortest round-trip digits), NaN and ∞ included; JSON has
//!   neither, and serde_json's default float parsing may miss the last bit.
//! - `resume.safetensors`: the keyframes' stored rays and depth limits (bulk arrays).
//! - `field.safetensors` (the run's checkpoint): field parameters and their Adam state.
//!
//! The root RNG needs no state: every frame's streams are forks of the seed by frame index.

use crate::SlamError;
use crate::keyframe::{Keyframe, KeyframeStore, StoredRay};
use crate::report::{FlagRecord, FrameTiming, MemorySample, PhaseTimings, SkipRecord, TrackingRecord};
use crate::tracker::DetectorState;
use s3slam_math::{Mat3, Se3, So3, Vec3};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The small state, in the run folder.
pub const STATE_FILE: &str = "resume.toml";
/// The keyframes' arrays, in the run folder.
pub const ARRAYS_FILE: &str = "resume.safetensors";
const FORMAT: &str = "s3slam-resume-v1";

/// A pose stored exactly: the rotation matrix row by row and the translation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseRecord {
    /// Rotation matrix, row-major.
    pub rotation: [f64; 9],
    /// Translation, metres.
    pub translation: [f64; 3],
}

impl PoseRecord {
    /// The pose's exact numbers.
    pub fn from_pose(pose: &Se3) -> Self {
        let m = pose.rotation.matrix();
        let rotation = std::array::from_fn(|i| m[(i / 3, i % 3)]);
        let t = pose.translation;
        Self { rotation, translation: [t.x, t.y, t.z] }
    }

    /// Back to the same pose, bit for bit; a matrix that is not a rotation is an error.
    pub fn to_pose(&self) -> Result<Se3, s3slam_math::MathError> {
        let m = Mat3::from_row_slice(&self.rotation);
        Ok(Se3::new(So3::from_matrix_exact(&m)?, Vec3::from(self.translation)))
    }
}

/// A processed frame's pose, relative to the keyframe that was newest when it was estimated.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    /// Timestamp, seconds.
    pub timestamp: f64,
    /// Index of the anchor keyframe in the store.
    pub anchor_keyframe: usize,
    /// Pose relative to the anchor.
    pub kf_from_cam: PoseRecord,
    /// Ground-truth pose, when the dataset has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gt: Option<PoseRecord>,
}

/// A keyframe without its arrays (those are in [`ARRAYS_FILE`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct KeyframeRecord {
    /// Index of the frame in the stream.
    pub frame_index: usize,
    /// Timestamp, seconds.
    pub timestamp: f64,
    /// Current (HBA-refined) pose.
    pub world_from_cam: PoseRecord,
    /// Best tracking loss.
    pub best_loss: f64,
    /// Running HBA loss ℓ_k.
    pub loss_ema: f64,
    /// Stored rays.
    pub rays: usize,
    /// Depth-limit block size, pixels.
    pub depth_block_px: u32,
    /// Depth-limit blocks per row.
    pub depth_cols: u32,
    /// Depth-limit block rows.
    pub depth_rows: u32,
}

/// Everything the pipeline holds between two frames, except the field and the keyframe arrays.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResumeState {
    /// File format tag.
    pub format: String,
    /// The dataset's name, checked on resume.
    pub dataset: String,
    /// The dataset's frame count, checked on resume.
    pub dataset_frames: usize,
    /// The first frame not yet processed.
    pub next_frame: usize,
    /// Frames processed so far.
    pub processed: usize,
    /// Times the run was resumed before this state was written.
    pub resumed: u32,
    /// Scene box, metres.
    pub scene_box_min: [f64; 3],
    /// Scene box, metres.
    pub scene_box_max: [f64; 3],
    /// The scene model's resume counter ([`crate::SceneModel::resume_counter`]).
    pub model_counter: u64,
    /// Newest pose of the velocity history.
    pub prev: PoseRecord,
    /// The one before, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prev2: Option<PoseRecord>,
    /// The failure detector.
    pub detector: DetectorState,
    /// Wall time per phase so far.
    pub timings: PhaseTimings,
    /// Frame-loop wall time so far, seconds.
    pub loop_s: f64,
    /// Processed frames' poses.
    pub frames: Vec<FrameRecord>,
    /// Keyframes, oldest first.
    pub keyframes: Vec<KeyframeRecord>,
    /// Tracking losses so far.
    pub tracking: Vec<TrackingRecord>,
    /// Flags so far.
    pub flagged: Vec<FlagRecord>,
    /// Skipped frames so far.
    pub skipped: Vec<SkipRecord>,
    /// Resident-memory samples so far.
    pub memory_samples: Vec<MemorySample>,
    /// Per-frame wall times so far (absent in states written before they were kept).
    #[serde(default)]
    pub frame_times: Vec<FrameTiming>,
    /// The turn-back rule's peak unseen share since the last keyframe (0 in older states).
    #[serde(default)]
    pub turn_back_peak: f64,
    /// Keyframes the turn-back rule made so far.
    #[serde(default)]
    pub turn_back_keyframes: usize,
}

impl ResumeState {
    /// A state with the current format tag; the caller fills in the rest.
    pub fn format_tag() -> String {
        FORMAT.to_string()
    }
}

fn err(path: &Path, msg: impl Into<String>) -> SlamError {
    SlamError::Resume { path: path.to_path_buf(), msg: msg.into() }
}

/// Writes [`ARRAYS_FILE`] and then [`STATE_FILE`] into `dir` (the state file last: its presence
/// means the pair is complete). `state.keyframes` must describe `store`.
pub fn save(dir: &Path, state: &ResumeState, store: &KeyframeStore) -> Result<(), SlamError> {
    let arrays_path = dir.join(ARRAYS_FILE);
    let kfs = store.keyframes();
    let n: usize = kfs.iter().map(|k| k.rays.len()).sum();
    let (mut pixel, mut rgb, mut depth) =
        (Vec::with_capacity(4 * n), Vec::with_capacity(3 * n), Vec::with_capacity(4 * n));
    let (mut limits, mut min_limits) = (Vec::new(), Vec::new());
    for k in kfs {
        for r in &k.rays {
            pixel.extend_from_slice(&r.col.to_le_bytes());
            pixel.extend_from_slice(&r.row.to_le_bytes());
            rgb.extend_from_slice(&r.rgb);
            depth.extend_from_slice(&r.depth_m.to_le_bytes());
        }
        for d in &k.depth_limit.max_depth_m {
            limits.extend_from_slice(&d.to_le_bytes());
        }
        for d in &k.depth_limit.min_depth_m {
            min_limits.extend_from_slice(&d.to_le_bytes());
        }
    }
    let m = limits.len() / 4;
    let mut tensors = vec![
        ("rays.pixel", Dtype::U16, vec![n, 2], &pixel),
        ("rays.rgb", Dtype::U8, vec![n, 3], &rgb),
        ("rays.depth_m", Dtype::F32, vec![n], &depth),
        ("depth_limit.max_depth_m", Dtype::F32, vec![m], &limits),
    ];
    // The minima go only when every keyframe has them (a store resumed from an older state may not).
    if min_limits.len() == limits.len() {
        tensors.push(("depth_limit.min_depth_m", Dtype::F32, vec![m], &min_limits));
    }
    let views = tensors
        .iter()
        .map(|(name, dt, shape, bytes)| TensorView::new(*dt, shape.clone(), bytes).map(|v| (name.to_string(), v)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| err(&arrays_path, format!("building tensors: {e}")))?;
    let bytes = s3slam_field::checkpoint::serialize_sorted(views, None)
        .map_err(|e| err(&arrays_path, format!("serialising: {e}")))?;
    std::fs::write(&arrays_path, bytes).map_err(|e| SlamError::os(&arrays_path, e))?;

    let state_path = dir.join(STATE_FILE);
    let text = toml::to_string(state).map_err(|e| err(&state_path, format!("serialising: {e}")))?;
    // Written beside and renamed, so a crash mid-write never leaves a half state file.
    let tmp = dir.join(format!("{STATE_FILE}.tmp"));
    std::fs::write(&tmp, text).map_err(|e| SlamError::os(&tmp, e))?;
    std::fs::rename(&tmp, &state_path).map_err(|e| SlamError::os(&state_path, e))
}

/// Removes the resume files of `dir` (after a run completed), if present.
pub fn remove(dir: &Path) -> Result<(), SlamError> {
    for name in [STATE_FILE, ARRAYS_FILE] {
        let path = dir.join(name);
        match std::fs::remove_file(&path) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(SlamError::os(&path, e)),
        }
    }
    Ok(())
}

/// Reads the state and rebuilds the keyframe store of `dir`.
pub fn load(dir: &Path) -> Result<(ResumeState, KeyframeStore), SlamError> {
    let state_path = dir.join(STATE_FILE);
    let text = match std::fs::read_to_string(&state_path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(err(
                &state_path,
                "missing: the folder is not an interrupted run (only a run stopped by Ctrl-C can be resumed)",
            ));
        }
        Err(e) => return Err(SlamError::os(&state_path, e)),
    };
    let state: ResumeState = toml::from_str(&text).map_err(|e| err(&state_path, e.to_string()))?;
    if state.format != FORMAT {
        return Err(err(&state_path, format!("format `{}`, expected `{FORMAT}`", state.format)));
    }
    let arrays_path = dir.join(ARRAYS_FILE);
    let bytes = std::fs::read(&arrays_path).map_err(|e| SlamError::os(&arrays_path, e))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| err(&arrays_path, format!("unreadable: {e}")))?;
    let n: usize = state.keyframes.iter().map(|k| k.rays).sum();
    let m: usize = state.keyframes.iter().map(|k| k.depth_cols as usize * k.depth_rows as usize).sum();
    let tensor = |name: &str, dtype: Dtype, shape: &[usize]| -> Result<&[u8], SlamError> {
        let t = st.tensor(name).map_err(|e| err(&arrays_path, format!("tensor `{name}`: {e}")))?;
        if t.dtype() != dtype || t.shape() != shape {
            return Err(err(
                &arrays_path,
                format!("tensor `{name}` is {:?} {:?}, expected {dtype:?} {shape:?}", t.dtype(), t.shape()),
            ));
        }
        Ok(t.data())
    };
    let pixel = tensor("rays.pixel", Dtype::U16, &[n, 2])?;
    let rgb = tensor("rays.rgb", Dtype::U8, &[n, 3])?;
    let depth = tensor("rays.depth_m", Dtype::F32, &[n])?;
    let limits = tensor("depth_limit.max_depth_m", Dtype::F32, &[m])?;
    let min_limits = match st.tensor("depth_limit.min_depth_m") {
        Ok(_) => Some(tensor("depth_limit.min_depth_m", Dtype::F32, &[m])?),
        Err(_) => None,
    };
    let f32_at = |b: &[u8], i: usize| f32::from_le_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]]);
    let u16_at = |b: &[u8], i: usize| u16::from_le_bytes([b[2 * i], b[2 * i + 1]]);

    let (mut ray, mut limit) = (0usize, 0usize);
    let mut keyframes = Vec::with_capacity(state.keyframes.len());
    for (k, rec) in state.keyframes.iter().enumerate() {
        let world_from_cam =
            rec.world_from_cam.to_pose().map_err(|e| err(&state_path, format!("keyframe {k} pose: {e}")))?;
        let rays = (ray..ray + rec.rays)
            .map(|i| StoredRay {
                col: u16_at(pixel, 2 * i),
                row: u16_at(pixel, 2 * i + 1),
                rgb: [rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]],
                depth_m: f32_at(depth, i),
            })
            .collect();
        ray += rec.rays;
        let blocks = rec.depth_cols as usize * rec.depth_rows as usize;
        let depth_limit = s3slam_mesh::DepthLimit {
            block_px: rec.depth_block_px,
            cols: rec.depth_cols,
            rows: rec.depth_rows,
            max_depth_m: (limit..limit + blocks).map(|i| f32_at(limits, i)).collect(),
            min_depth_m: min_limits.map_or_else(Vec::new, |b| (limit..limit + blocks).map(|i| f32_at(b, i)).collect()),
        };
        limit += blocks;
        keyframes.push(Keyframe {
            frame_index: rec.frame_index,
            timestamp: rec.timestamp,
            world_from_cam,
            best_loss: rec.best_loss,
            loss_ema: rec.loss_ema,
            rays,
            depth_limit,
        });
    }
    if let Some(bad) = state.frames.iter().position(|f| f.anchor_keyframe >= keyframes.len()) {
        return Err(err(&state_path, format!("frame record {bad} refers to a keyframe that is not stored")));
    }
    Ok((state, KeyframeStore::from_keyframes(keyframes)))
}

/// The record of keyframe `k` for [`ResumeState::keyframes`].
pub fn keyframe_record(k: &Keyframe) -> KeyframeRecord {
    KeyframeRecord {
        frame_index: k.frame_index,
        timestamp: k.timestamp,
        world_from_cam: PoseRecord::from_pose(&k.world_from_cam),
        best_loss: k.best_loss,
        loss_ema: k.loss_ema,
        rays: k.rays.len(),
        depth_block_px: k.depth_limit.block_px,
        depth_cols: k.depth_limit.cols,
        depth_rows: k.depth_limit.rows,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use s3slam_io::Frame;
    use s3slam_math::Rng;

    fn frame(index: usize) -> Frame {
        let (w, h) = (40u32, 30u32);
        let n = (w * h) as usize;
        Frame {
            index,
            timestamp: index as f64 / 30.0,
            width: w,
            height: h,
            rgb: (0..n).map(|i| [(i % 251) as u8, (i % 13) as u8, index as u8]).collect(),
            depth_m: (0..n).map(|i| 0.5 + (i % 97) as f32 * 0.031).collect(),
            world_from_cam_gt: None,
        }
    }

    fn pose(a: f64) -> Se3 {
        Se3::new(So3::exp(&Vec3::new(0.1 * a, -0.37, 1.3 * a)), Vec3::new(a / 3.0, 1e-17, -2.0 / 7.0))
    }

    #[test]
    fn state_and_keyframes_round_trip_bit_for_bit() {
        let mut store = KeyframeStore::new();
        let mut rng = Rng::new(4);
        for i in 0..3 {
            store.add(&frame(i), pose(i as f64), 0.1 + i as f64, 0.05, &mut rng).unwrap();
        }
        store.keyframes_mut()[1].loss_ema = 1.0 / 3.0;
        let tricky = [f64::NAN, f64::INFINITY, 1e-310, 0.1 + 0.2, -0.0, 1.0 / 3.0];
        let state = ResumeState {
            format: ResumeState::format_tag(),
            dataset: "test".into(),
            dataset_frames: 9,
            next_frame: 5,
            processed: 4,
            resumed: 1,
            scene_box_min: [-6.0, -6.0, -6.0],
            scene_box_max: [6.0, 6.0, 6.0],
            model_counter: 1234,
            prev: PoseRecord::from_pose(&pose(0.7)),
            prev2: None,
            detector: DetectorState { running_mean: Some(0.1 + 0.2), frames_seen: 3 },
            timings: PhaseTimings { tracking_s: 1.0 / 7.0, ..PhaseTimings::default() },
            loop_s: 2.5,
            frames: tricky
                .iter()
                .enumerate()
                .map(|(i, &t)| FrameRecord {
                    timestamp: t,
                    anchor_keyframe: i % 3,
                    kf_from_cam: PoseRecord::from_pose(&pose(i as f64 + 0.123)),
                    gt: (i % 2 == 0).then(|| PoseRecord::from_pose(&pose(-(i as f64)))),
                })
                .collect(),
            keyframes: store.keyframes().iter().map(keyframe_record).collect(),
            tracking: vec![TrackingRecord { frame: 3, initial_loss: f64::NAN, best_loss: f64::INFINITY }],
            flagged: vec![FlagRecord { frame: 2, flags: vec![crate::FrameFlag::NoDepth { valid_fraction: 0.0 }] }],
            skipped: vec![SkipRecord { frame: 1, reason: "corrupt \"image\"".into() }],
            memory_samples: vec![MemorySample { frame: 2, keyframes: 1, keyframe_store: 10, rss: None }],
            frame_times: vec![FrameTiming {
                frame: 3,
                time_s: 0.1 + 0.2,
                tracking_s: 1e-310,
                mapping_s: 0.0,
                keyframe: true,
            }],
            turn_back_peak: 0.1 + 0.2,
            turn_back_keyframes: 2,
        };
        let dir = std::env::temp_dir().join(format!("s3slam-resume-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        save(&dir, &state, &store).unwrap();
        let (back, back_store) = load(&dir).unwrap();
        // Bit-for-bit comparison of every f64 (NaN included) through the Debug text of the bits.
        let bits = |s: &ResumeState| {
            let f: Vec<u64> = s.frames.iter().map(|f| f.timestamp.to_bits()).collect();
            (f, s.tracking[0].initial_loss.is_nan(), s.tracking[0].best_loss)
        };
        assert_eq!(bits(&back), bits(&state));
        let mut a = back.clone();
        let mut b = state.clone();
        a.frames[0].timestamp = 0.0;
        b.frames[0].timestamp = 0.0;
        a.tracking.clear();
        b.tracking.clear();
        assert_eq!(a, b);
        for (x, y) in back.frames.iter().zip(&state.frames) {
            assert_eq!(x.kf_from_cam.to_pose().unwrap(), y.kf_from_cam.to_pose().unwrap());
        }
        assert_eq!(back_store.len(), 3);
        for (x, y) in back_store.keyframes().iter().zip(store.keyframes()) {
            assert_eq!(x.rays, y.rays);
            assert_eq!(x.depth_limit, y.depth_limit);
            assert_eq!(x.world_from_cam, y.world_from_cam);
            assert_eq!(x.loss_ema.to_bits(), y.loss_ema.to_bits());
        }
        assert_eq!(back_store.total_rays(), store.total_rays());
        for g in [0, 59, 60, 61, store.total_rays() - 1] {
            assert_eq!(back_store.locate(g), store.locate(g));
        }
        remove(&dir).unwrap();
        assert!(load(&dir).unwrap_err().to_string().contains("not an interrupted run"));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_corrupt_state_is_a_clear_error() {
        let dir = std::env::temp_dir().join(format!("s3slam-resume-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(STATE_FILE), "format = \"s3slam-resume-v1\"\nnext_frame = \"x\"\n").unwrap();
        let e = load(&dir).unwrap_err().to_string();
        assert!(e.contains(STATE_FILE), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

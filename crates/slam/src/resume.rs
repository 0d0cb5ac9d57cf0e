//! Interrupt, crash and resume (docs/formats.md §Resume state): the state between two frames,
//! written into the run folder when a run is stopped and every `run.checkpoint_every_keyframes`
//! keyframes, and read back by [`crate::session::resume`], so that a resumed deterministic run
//! ends with the same files as an uninterrupted one, bit for bit.
//!
//! - `resume.toml`: the small state — the session's position and records, and the step core's
//!   parts ([`SlamState`]: motion model, failure detector, keyframe rules, frame and keyframe poses,
//!   the kernel's pass counter, the metrics records). TOML, because it writes and reads every f64
//!   exactly (shortest round-trip digits), NaN and ∞ included; JSON has neither.
//! - `resume-arrays.G.safetensors`: the keyframes' stored rays and depth limits, and the rays kept
//!   for the final refinement (bulk arrays).
//! - `resume-field.G.safetensors`: field parameters and their Adam state.
//!
//! G is a generation number. A checkpoint writes the two array files of a new generation first
//! and then replaces `resume.toml` by a rename, which names them; only then are older generations
//! deleted. A crash at any point (`kill -9` included) leaves a `resume.toml` naming a complete set.
//!
//! The root RNG needs no state: every frame's streams are forks of the seed by frame index.

use crate::SlamError;
use crate::keyframe::{Keyframe, KeyframeStore, StoredRay};
use crate::records::MemorySample;
use crate::refinement::{MappedRays, RefinementStore};
use crate::run_folder::{RunFolder, files};
use crate::slam::{Slam, SlamState};
use s3slam_math::{Mat3, Se3, So3, Vec3};
use safetensors::tensor::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};
use std::path::Path;

const FORMAT: &str = "s3slam-resume-v2";
const ARRAYS_PREFIX: &str = "resume-arrays.";
const FIELD_PREFIX: &str = "resume-field.";
/// Retired submaps' fields: `resume-submap.G.I.safetensors` for submap I (0 = the oldest).
const SUBMAP_PREFIX: &str = "resume-submap.";
/// The tracker's reference image (the last frame's smoothed intensity) in the arrays file.
const TRACKING_REFERENCE: &str = "tracking.reference_intensity";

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
    /// Loop-closure depth stride, pixels (0: none stored; states from before it).
    #[serde(default)]
    pub loop_stride: u32,
    /// Loop-closure depth samples per row.
    #[serde(default)]
    pub loop_cols: u32,
    /// Loop-closure depth sample rows.
    #[serde(default)]
    pub loop_rows: u32,
}

/// A mapped frame kept for the final refinement, without its rays (those are in the arrays file).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefinementFrameRecord {
    /// Index of the frame in the stream.
    pub frame_index: usize,
    /// The submap it was mapped into.
    pub submap: usize,
    /// Its pose in that submap's mapped frame.
    pub mapped_from_cam: PoseRecord,
    /// Kept rays.
    pub rays: usize,
}

/// The record of a kept frame for [`SlamState::refinement_frames`].
pub fn refinement_frame_record(f: &MappedRays) -> RefinementFrameRecord {
    RefinementFrameRecord {
        frame_index: f.frame_index,
        submap: f.submap,
        mapped_from_cam: PoseRecord::from_pose(&f.mapped_from_cam),
        rays: f.rays.len(),
    }
}

/// The session loop's position and records (see [`crate::session`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SessionState {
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
    /// Frame-loop wall time so far, seconds.
    pub loop_s: f64,
    /// Resident-memory samples so far.
    pub memory_samples: Vec<MemorySample>,
}

/// `resume.toml`: everything a run holds between two frames, except the bulk arrays.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResumeState {
    /// File format tag.
    pub format: String,
    /// Generation of the array files this state belongs to.
    pub generation: u64,
    /// The session loop.
    pub session: SessionState,
    /// The step core.
    pub slam: SlamState,
}

/// Serde for an [`Se3`] stored exactly (as a [`PoseRecord`]).
pub(crate) mod exact_pose {
    use super::PoseRecord;
    use s3slam_math::Se3;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(pose: &Se3, s: S) -> Result<S::Ok, S::Error> {
        PoseRecord::from_pose(pose).serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Se3, D::Error> {
        PoseRecord::deserialize(d)?.to_pose().map_err(serde::de::Error::custom)
    }
}

/// Serde for an optional [`Se3`] stored exactly.
pub(crate) mod exact_pose_opt {
    use super::PoseRecord;
    use s3slam_math::Se3;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(pose: &Option<Se3>, s: S) -> Result<S::Ok, S::Error> {
        pose.as_ref().map(PoseRecord::from_pose).serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Se3>, D::Error> {
        Option::<PoseRecord>::deserialize(d)?.map(|r| r.to_pose()).transpose().map_err(serde::de::Error::custom)
    }
}

fn err(path: &Path, msg: impl Into<String>) -> SlamError {
    SlamError::Resume { path: path.to_path_buf(), msg: msg.into() }
}

fn arrays_name(generation: u64) -> String {
    format!("{ARRAYS_PREFIX}{generation:06}.safetensors")
}

fn field_name(generation: u64) -> String {
    format!("{FIELD_PREFIX}{generation:06}.safetensors")
}

fn submap_name(generation: u64, submap: usize) -> String {
    format!("{SUBMAP_PREFIX}{generation:06}.{submap}.safetensors")
}

/// The generations of resume array files present in `folder` (complete or not).
fn generations(folder: &RunFolder) -> Result<Vec<(u64, std::path::PathBuf)>, SlamError> {
    let dir = folder.dir();
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| SlamError::os(dir, e))? {
        let entry = entry.map_err(|e| SlamError::os(dir, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let generation = [ARRAYS_PREFIX, FIELD_PREFIX, SUBMAP_PREFIX].iter().find_map(|prefix| {
            let rest = name.strip_prefix(prefix)?.strip_suffix(".safetensors")?;
            rest.split('.').next()?.parse::<u64>().ok()
        });
        if let Some(g) = generation {
            found.push((g, entry.path()));
        }
    }
    Ok(found)
}

/// Writes a resume checkpoint of `slam` and the session `session` into `folder`: the arrays and
/// the field of a new generation, then `resume.toml` by a rename, then the older generations go.
/// Returns the bytes written.
pub fn save(folder: &RunFolder, session: SessionState, slam: &Slam) -> Result<u64, SlamError> {
    let state_path = folder.path(files::RESUME_STATE);
    let Some((slam_state, store, refinement, model)) = slam.state() else {
        return Err(err(&state_path, "nothing to save: no frame has started the map yet"));
    };
    let old = generations(folder)?;
    let generation = old.iter().map(|(g, _)| g + 1).max().unwrap_or(0);
    let arrays_path = folder.path(&arrays_name(generation));
    let field_path = folder.path(&field_name(generation));
    let mut bytes = write_arrays(&arrays_path, store, refinement, &slam.surfaces(), slam.tracking_reference())?;
    model.save_checkpoint(&field_path)?;
    bytes += std::fs::metadata(&field_path).map_err(|e| SlamError::os(&field_path, e))?.len();
    for (i, submap) in slam.retired_models().into_iter().enumerate() {
        let path = folder.path(&submap_name(generation, i));
        submap.save_checkpoint(&path)?;
        bytes += std::fs::metadata(&path).map_err(|e| SlamError::os(&path, e))?.len();
    }
    let state = ResumeState { format: FORMAT.to_string(), generation, session, slam: slam_state };
    let text = toml::to_string(&state).map_err(|e| err(&state_path, format!("serialising: {e}")))?;
    bytes += text.len() as u64;
    // Written beside and renamed, so a crash mid-write never leaves a half state file.
    let tmp = folder.path(&format!("{}.tmp", files::RESUME_STATE));
    std::fs::write(&tmp, text).map_err(|e| SlamError::os(&tmp, e))?;
    std::fs::rename(&tmp, &state_path).map_err(|e| SlamError::os(&state_path, e))?;
    for (_, path) in old {
        remove_file(&path)?;
    }
    Ok(bytes)
}

fn remove_file(path: &Path) -> Result<(), SlamError> {
    match std::fs::remove_file(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(SlamError::os(path, e)),
    }
}

/// Writes the keyframes' stored rays and depth limits and the submaps' surface voxels; returns the
/// bytes written.
fn write_arrays(
    arrays_path: &Path,
    store: &KeyframeStore,
    refinement: &RefinementStore,
    surfaces: &[Option<&crate::surface_voxels::SurfaceVoxels>],
    tracking_reference: Option<&[f32]>,
) -> Result<u64, SlamError> {
    let kfs = store.keyframes();
    let n: usize = kfs.iter().map(|k| k.rays.len()).sum();
    let (mut pixel, mut rgb, mut depth) =
        (Vec::with_capacity(4 * n), Vec::with_capacity(3 * n), Vec::with_capacity(4 * n));
    let (mut limits, mut min_limits, mut loop_depth) = (Vec::new(), Vec::new(), Vec::new());
    for k in kfs {
        for d in &k.loop_depth.depth_m {
            loop_depth.extend_from_slice(&d.to_le_bytes());
        }
        encode_rays(&k.rays, &mut pixel, &mut rgb, &mut depth);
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
    if !loop_depth.is_empty() {
        tensors.push(("loop_depth.depth_m", Dtype::F32, vec![loop_depth.len() / 4], &loop_depth));
    }
    let (mut refine_pixel, mut refine_rgb, mut refine_depth) = (Vec::new(), Vec::new(), Vec::new());
    for f in refinement.frames() {
        encode_rays(&f.rays, &mut refine_pixel, &mut refine_rgb, &mut refine_depth);
    }
    let n_refine = refine_rgb.len() / 3;
    if n_refine > 0 {
        tensors.push(("refine.pixel", Dtype::U16, vec![n_refine, 2], &refine_pixel));
        tensors.push(("refine.rgb", Dtype::U8, vec![n_refine, 3], &refine_rgb));
        tensors.push(("refine.depth_m", Dtype::F32, vec![n_refine], &refine_depth));
    }
    let reference: Vec<u8> = tracking_reference.unwrap_or_default().iter().flat_map(|v| v.to_le_bytes()).collect();
    if !reference.is_empty() {
        tensors.push((TRACKING_REFERENCE, Dtype::F32, vec![reference.len() / 4], &reference));
    }
    let surface_tensors = crate::surface_voxels::to_tensors(surfaces);
    let named =
        tensors.iter().map(|(name, dt, shape, bytes)| (name.to_string(), *dt, shape.clone(), bytes.as_slice())).chain(
            surface_tensors.iter().map(|(name, dt, shape, bytes)| (name.clone(), *dt, shape.clone(), bytes.as_slice())),
        );
    crate::run_folder::write_safetensors(arrays_path, named, None, "resume arrays")
}

/// Appends `rays` to the little-endian arrays of their pixels, colours and depths.
fn encode_rays(rays: &[StoredRay], pixel: &mut Vec<u8>, rgb: &mut Vec<u8>, depth: &mut Vec<u8>) {
    for r in rays {
        pixel.extend_from_slice(&r.col.to_le_bytes());
        pixel.extend_from_slice(&r.row.to_le_bytes());
        rgb.extend_from_slice(&r.rgb);
        depth.extend_from_slice(&r.depth_m.to_le_bytes());
    }
}

/// The `i`-th little-endian f32 of `b`.
fn f32_at(b: &[u8], i: usize) -> f32 {
    f32::from_le_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]])
}

/// Ray `i` of the arrays [`encode_rays`] wrote.
fn decode_ray(pixel: &[u8], rgb: &[u8], depth: &[u8], i: usize) -> StoredRay {
    let u16_at = |j: usize| u16::from_le_bytes([pixel[2 * j], pixel[2 * j + 1]]);
    StoredRay {
        col: u16_at(2 * i),
        row: u16_at(2 * i + 1),
        rgb: [rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]],
        depth_m: f32_at(depth, i),
    }
}

/// Removes the resume files of `folder` (after a run completed), if present.
pub fn remove(folder: &RunFolder) -> Result<(), SlamError> {
    remove_file(&folder.path(files::RESUME_STATE))?;
    for (_, path) in generations(folder)? {
        remove_file(&path)?;
    }
    Ok(())
}

/// A resume state read back: the state, the rebuilt keyframe store and the field checkpoint's path.
pub struct Loaded {
    /// The state.
    pub state: ResumeState,
    /// The keyframes with their arrays.
    pub store: KeyframeStore,
    /// The field checkpoint of the same generation.
    pub field_checkpoint: std::path::PathBuf,
    /// The retired submaps' field checkpoints, oldest first.
    pub submap_checkpoints: Vec<std::path::PathBuf>,
    /// Every submap's surface voxels, oldest first and the active one last (`None` where not recorded).
    pub surfaces: Vec<Option<crate::surface_voxels::SurfaceVoxels>>,
    /// The tracker's reference image for the frame-to-frame term, when the run keeps one.
    pub tracking_reference: Option<Vec<f32>>,
    /// The mapped frames kept for the final refinement.
    pub refinement: RefinementStore,
}

/// Reads the state of `folder` and rebuilds its keyframe store.
pub fn load(folder: &RunFolder) -> Result<Loaded, SlamError> {
    let state_path = folder.path(files::RESUME_STATE);
    let text = match std::fs::read_to_string(&state_path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(err(
                &state_path,
                "missing: the folder holds no resume state (a finished run, or one stopped before its first \
                 checkpoint)",
            ));
        }
        Err(e) => return Err(SlamError::os(&state_path, e)),
    };
    // The format tag first, so an older state says so instead of failing on a missing key.
    #[derive(Deserialize)]
    struct Tag {
        format: String,
    }
    let tag: Tag = toml::from_str(&text).map_err(|e| err(&state_path, e.to_string()))?;
    if tag.format != FORMAT {
        return Err(err(
            &state_path,
            format!("format `{}`, expected `{FORMAT}` (written by another version of s3slam)", tag.format),
        ));
    }
    let state: ResumeState = toml::from_str(&text).map_err(|e| err(&state_path, e.to_string()))?;
    let arrays_path = folder.path(&arrays_name(state.generation));
    let submaps = state.slam.retired_submaps.len() + 1;
    let (keyframes, surfaces, tracking_reference, refinement) =
        read_arrays(&arrays_path, &state_path, &state.slam.keyframes, &state.slam.refinement_frames, submaps)?;
    if let Some(bad) = state.slam.frames.iter().position(|f| f.anchor_keyframe >= keyframes.len()) {
        return Err(err(&state_path, format!("frame record {bad} refers to a keyframe that is not stored")));
    }
    let field_checkpoint = folder.path(&field_name(state.generation));
    let submap_checkpoints =
        (0..state.slam.retired_submaps.len()).map(|i| folder.path(&submap_name(state.generation, i))).collect();
    Ok(Loaded {
        state,
        store: KeyframeStore::from_keyframes(keyframes),
        field_checkpoint,
        submap_checkpoints,
        surfaces,
        tracking_reference,
        refinement: RefinementStore::from_frames(refinement),
    })
}

/// What the arrays file holds: keyframes, every submap's surface voxels, the tracker's reference image,
/// the frames kept for the final refinement.
type Arrays = (Vec<Keyframe>, Vec<Option<crate::surface_voxels::SurfaceVoxels>>, Option<Vec<f32>>, Vec<MappedRays>);

/// Reads the keyframes described by `records` and the refinement frames described by `kept` (from
/// the state file `state_path`) with their arrays, the `submaps` submaps' surface voxels and the
/// tracker's reference image, if saved.
fn read_arrays(
    arrays_path: &Path,
    state_path: &Path,
    records: &[KeyframeRecord],
    kept: &[RefinementFrameRecord],
    submaps: usize,
) -> Result<Arrays, SlamError> {
    let bytes = std::fs::read(arrays_path).map_err(|e| SlamError::os(arrays_path, e))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| err(arrays_path, format!("unreadable: {e}")))?;
    let surfaces = crate::surface_voxels::from_tensors(&st, submaps, arrays_path)?;
    let n: usize = records.iter().map(|k| k.rays).sum();
    let m: usize = records.iter().map(|k| k.depth_cols as usize * k.depth_rows as usize).sum();
    let tensor = |name: &str, dtype: Dtype, shape: &[usize]| -> Result<&[u8], SlamError> {
        let t = st.tensor(name).map_err(|e| err(arrays_path, format!("tensor `{name}`: {e}")))?;
        if t.dtype() != dtype || t.shape() != shape {
            return Err(err(
                arrays_path,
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
    let n_loop: usize = records.iter().map(|k| k.loop_cols as usize * k.loop_rows as usize).sum();
    let loop_depth = match st.tensor("loop_depth.depth_m") {
        Ok(_) => tensor("loop_depth.depth_m", Dtype::F32, &[n_loop])?,
        Err(_) if n_loop == 0 => &[],
        Err(e) => return Err(err(arrays_path, format!("tensor `loop_depth.depth_m`: {e}"))),
    };
    let tracking_reference = match st.tensor(TRACKING_REFERENCE) {
        Ok(t) if t.dtype() == Dtype::F32 && t.shape().len() == 1 => {
            Some((0..t.shape()[0]).map(|i| f32_at(t.data(), i)).collect())
        }
        Ok(t) => {
            return Err(err(
                arrays_path,
                format!("tensor `{TRACKING_REFERENCE}` is {:?} {:?}, expected F32 [pixels]", t.dtype(), t.shape()),
            ));
        }
        Err(_) => None,
    };

    let (mut ray, mut limit, mut sample) = (0usize, 0usize, 0usize);
    let mut keyframes = Vec::with_capacity(records.len());
    for (k, rec) in records.iter().enumerate() {
        let world_from_cam =
            rec.world_from_cam.to_pose().map_err(|e| err(state_path, format!("keyframe {k} pose: {e}")))?;
        let rays = (ray..ray + rec.rays).map(|i| decode_ray(pixel, rgb, depth, i)).collect();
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
        let samples = rec.loop_cols as usize * rec.loop_rows as usize;
        let loop_depth = crate::keyframe::LoopDepth {
            stride: rec.loop_stride,
            cols: rec.loop_cols,
            rows: rec.loop_rows,
            depth_m: (sample..sample + samples).map(|i| f32_at(loop_depth, i)).collect(),
        };
        sample += samples;
        keyframes.push(Keyframe {
            loop_depth,
            frame_index: rec.frame_index,
            timestamp: rec.timestamp,
            world_from_cam,
            best_loss: rec.best_loss,
            loss_ema: rec.loss_ema,
            rays,
            depth_limit,
        });
    }
    let n_refine: usize = kept.iter().map(|f| f.rays).sum();
    let mut refinement = Vec::with_capacity(kept.len());
    if n_refine > 0 {
        let pixel = tensor("refine.pixel", Dtype::U16, &[n_refine, 2])?;
        let rgb = tensor("refine.rgb", Dtype::U8, &[n_refine, 3])?;
        let depth = tensor("refine.depth_m", Dtype::F32, &[n_refine])?;
        let mut ray = 0usize;
        for (k, rec) in kept.iter().enumerate() {
            let mapped_from_cam = rec
                .mapped_from_cam
                .to_pose()
                .map_err(|e| err(state_path, format!("refinement frame {k} pose: {e}")))?;
            if rec.submap >= submaps {
                return Err(err(state_path, format!("refinement frame {k} names submap {}, of {submaps}", rec.submap)));
            }
            let rays = (ray..ray + rec.rays).map(|i| decode_ray(pixel, rgb, depth, i)).collect();
            ray += rec.rays;
            refinement.push(MappedRays { frame_index: rec.frame_index, submap: rec.submap, mapped_from_cam, rays });
        }
    }
    Ok((keyframes, surfaces, tracking_reference, refinement))
}

/// The record of keyframe `k` for [`SlamState::keyframes`].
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
        loop_stride: k.loop_depth.stride,
        loop_cols: k.loop_depth.cols,
        loop_rows: k.loop_depth.rows,
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::records::{FlagRecord, FrameTiming, PhaseTimings, RunRecords, SkipRecord, TrackingRecord};
    use crate::slam::{FramePose, MotionModel};
    use crate::tracker::DetectorState;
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

    /// A run folder in a scratch folder that is removed when the pair drops.
    fn dir(name: &str) -> (RunFolder, s3slam_io::testdata::ScratchDir) {
        let scratch = s3slam_io::testdata::ScratchDir::new(&format!("resume-{name}"));
        (RunFolder::create(&scratch).unwrap(), scratch)
    }

    #[test]
    fn state_round_trips_bit_for_bit() {
        let tricky = [f64::NAN, f64::INFINITY, 1e-310, 0.1 + 0.2, -0.0, 1.0 / 3.0];
        let mut store = KeyframeStore::new();
        let mut rng = Rng::new(4);
        for i in 0..3 {
            store.add(&frame(i), pose(i as f64), 0.1 + i as f64, crate::RayBudget::fraction(0.05), &mut rng).unwrap();
        }
        let mut refinement = RefinementStore::default();
        for (i, submap) in [(4, 0), (8, 1), (8, 0)] {
            refinement.add(&frame(i), submap, pose(0.5 * i as f64), 30 + i, &mut rng).unwrap();
        }
        let records = RunRecords {
            timings: PhaseTimings { tracking_s: 1.0 / 7.0, ..PhaseTimings::default() },
            tracking: vec![TrackingRecord { frame: 3, initial_loss: f64::NAN, best_loss: f64::INFINITY }],
            flagged: vec![FlagRecord { frame: 2, flags: vec![crate::FrameFlag::NoDepth { valid_fraction: 0.0 }] }],
            skipped_frames: vec![SkipRecord { frame: 1, reason: "corrupt \"image\"".into() }],
            frame_times: vec![FrameTiming {
                frame: 3,
                time_s: 0.1 + 0.2,
                tracking_s: 1e-310,
                mapping_s: 0.0,
                keyframe: true,
            }],
            ..RunRecords::default()
        };
        let state = ResumeState {
            format: FORMAT.into(),
            generation: 7,
            session: SessionState {
                dataset: "test".into(),
                dataset_frames: 9,
                next_frame: 5,
                processed: 4,
                resumed: 1,
                loop_s: 2.5,
                memory_samples: vec![MemorySample { frame: 2, keyframes: 1, keyframe_store: 10, rss: None }],
            },
            slam: SlamState {
                scene_box_min: [-6.0, -6.0, -6.0],
                scene_box_max: [6.0, 6.0, 6.0],
                model_counter: 1234,
                motion: MotionModel { prev: pose(0.7), prev2: None },
                detector: DetectorState { running_mean: Some(0.1 + 0.2), frames_seen: 3 },
                selector: crate::keyframe::KeyframeSelector { turn_back_peak: 0.1 + 0.2, turn_back_keyframes: 2 },
                frames: tricky
                    .iter()
                    .enumerate()
                    .map(|(i, &t)| FramePose {
                        timestamp: t,
                        anchor_keyframe: i % 3,
                        kf_from_cam: pose(i as f64 + 0.123),
                        gt: (i % 2 == 0).then(|| pose(-(i as f64))),
                    })
                    .collect(),
                keyframes: store.keyframes().iter().map(keyframe_record).collect(),
                records,
                first_keyframe: 3,
                retired_submaps: vec![crate::slam::SubmapState {
                    scene_box_min: [-6.0, -6.0, -6.0],
                    scene_box_max: [0.1 + 0.2, 6.0, 6.0],
                    model_counter: 77,
                    first_keyframe: 0,
                    correction: Some(pose(0.3)),
                }],
                loops: vec![crate::submaps::LoopEdge { from_submap: 0, to_submap: 1, from_to: pose(1.7) }],
                active_correction: Some(pose(0.1 + 0.2)),
                refinement_frames: refinement.frames().iter().map(refinement_frame_record).collect(),
            },
        };
        let text = toml::to_string(&state).unwrap();
        let back: ResumeState = toml::from_str(&text).unwrap();
        // Bit for bit: NaN != NaN, so compare the bits of the NaN fields and the rest by value.
        let bits = |s: &ResumeState| {
            let f: Vec<u64> = s.slam.frames.iter().map(|f| f.timestamp.to_bits()).collect();
            (f, s.slam.records.tracking[0].initial_loss.to_bits(), s.slam.records.tracking[0].best_loss)
        };
        assert_eq!(bits(&back), bits(&state));
        let scrub = |mut s: ResumeState| {
            s.slam.frames[0].timestamp = 0.0;
            s.slam.records.tracking.clear();
            s
        };
        assert_eq!(scrub(back), scrub(state.clone()));

        // The arrays of the same store.
        let (f, _dir) = dir("arrays");
        let path = f.path(&arrays_name(7));
        let mut surface = crate::surface_voxels::SurfaceVoxels::new(0.05);
        surface.mark(&Vec3::new(1.0, -2.0, 3.0));
        let reference = [0.25f32, f32::MIN_POSITIVE, 1.0, 0.1];
        write_arrays(&path, &store, &refinement, &[None, Some(&surface)], Some(&reference)).unwrap();
        let slam = &state.slam;
        let (kfs, surfaces, tracking_reference, kept) =
            read_arrays(&path, &f.path(files::RESUME_STATE), &slam.keyframes, &slam.refinement_frames, 2).unwrap();
        // The frames kept for the final refinement come back whole: rays, submap, exact pose.
        assert_eq!(kept, refinement.frames());
        // The submaps' surface voxels ride along, a missing one stays missing; so does the tracker's
        // reference image, bit for bit.
        assert_eq!(surfaces, vec![None, Some(surface)]);
        assert_eq!(tracking_reference.as_deref(), Some(&reference[..]));
        let back_store = KeyframeStore::from_keyframes(kfs);
        for (x, y) in back_store.keyframes().iter().zip(store.keyframes()) {
            assert_eq!(x.rays, y.rays);
            assert_eq!(x.depth_limit, y.depth_limit);
            assert_eq!(x.world_from_cam, y.world_from_cam);
            assert_eq!(x.loss_ema.to_bits(), y.loss_ema.to_bits());
        }
        for g in [0, 59, 60, 61, store.total_rays() - 1] {
            assert_eq!(back_store.locate(g), store.locate(g));
        }
        // A folder without a state says what it is.
        remove(&f).unwrap();
        assert!(generations(&f).unwrap().is_empty(), "remove deletes every generation");
        let e = load(&f).err().unwrap().to_string();
        assert!(e.contains("no resume state"), "{e}");
    }

    #[test]
    fn a_corrupt_or_older_state_is_a_clear_error() {
        let (f, _dir) = dir("bad");
        std::fs::write(f.path(files::RESUME_STATE), "format = \"s3slam-resume-v2\"\ngeneration = \"x\"\n").unwrap();
        let e = load(&f).err().unwrap().to_string();
        assert!(e.contains(files::RESUME_STATE), "{e}");
        std::fs::write(f.path(files::RESUME_STATE), "format = \"s3slam-resume-v1\"\nnext_frame = 3\n").unwrap();
        let e = load(&f).err().unwrap().to_string();
        assert!(e.contains("s3slam-resume-v1") && e.contains("another version"), "{e}");
    }
}

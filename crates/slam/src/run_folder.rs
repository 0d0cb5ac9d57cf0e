//! The run folder (docs/formats.md §Run folder): the one owner of every file name a run writes and
//! of the typed schemas of `metrics.json`, `keyframes.txt` and `run_info.json`, for writing and
//! reading alike. The session writes through it; `mesh`, `render`, `report`, `compare` and `demo`
//! read through it. A finished run loaded back for re-meshing or rendering is a [`SavedRun`].

use crate::SlamError;
use crate::records::RunMetrics;
use crate::surface_voxels::SurfaceVoxels;
use crate::{SlamConfig, keyframe::KeyframeStore};
use s3slam_field::Field;
use s3slam_math::{Aabb, PinholeCamera, Se3, Trajectory, TriMesh, Vec3};
use s3slam_mesh::DepthLimit;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The names of the files in a run folder.
pub mod files {
    /// The resolved configuration (TOML, every key).
    pub const CONFIG: &str = "config.toml";
    /// One line per event, with seconds since the start.
    pub const LOG: &str = "log.txt";
    /// The estimated trajectory, TUM format (`world_from_cam`).
    pub const TRAJECTORY: &str = "trajectory.txt";
    /// The ground truth of the processed frames, TUM format, when the dataset has one.
    pub const GT_TRAJECTORY: &str = "gt_trajectory.txt";
    /// The keyframes ([`super::KeyframeRow`]).
    pub const KEYFRAMES: &str = "keyframes.txt";
    /// The run's metrics ([`crate::RunMetrics`]).
    pub const METRICS: &str = "metrics.json";
    /// Camera and boxes ([`super::RunInfo`]).
    pub const RUN_INFO: &str = "run_info.json";
    /// The coloured mesh.
    pub const MESH: &str = "mesh.ply";
    /// The field checkpoint (parameters and optimiser state).
    pub const FIELD: &str = "field.safetensors";
    /// The keyframes' per-block depth limits, for re-meshing.
    pub const KEYFRAME_DEPTH: &str = "keyframe_depth.safetensors";
    /// Every submap's surface voxels (crate::surface_voxels), for re-meshing; absent when
    /// `mesh.surface_voxel_m = 0`.
    pub const SURFACE_VOXELS: &str = "surface_voxels.safetensors";
    /// The resume state; present only while the run can be continued.
    pub const RESUME_STATE: &str = "resume.toml";
    /// Where the frames came from (written by the CLI for the report).
    pub const SOURCE: &str = "source.json";
    /// The demo's evaluation.
    pub const DEMO_EVAL: &str = "demo_eval.json";
    /// A saved `s3slam eval mesh --json`.
    pub const MESH_EVAL: &str = "mesh_eval.json";
    /// The demo's ground-truth mesh.
    pub const GT_MESH: &str = "gt_mesh.ply";
    /// The report's own numbers.
    pub const REPORT_JSON: &str = "report.json";

    /// The files that are byte for byte the same between runs of one configuration and seed, whatever
    /// the thread count, and after an interrupted run is resumed (checkpoint headers are written with
    /// sorted keys).
    pub const REPRODUCIBLE: [&str; 6] = [TRAJECTORY, KEYFRAMES, MESH, FIELD, KEYFRAME_DEPTH, SURFACE_VOXELS];

    /// The field of submap `index` (0 the oldest) of a run with several; the last submap's is
    /// [`FIELD`].
    pub fn submap_field(index: usize) -> String {
        format!("submap-{index}.safetensors")
    }
}

/// A run folder: the path, and typed access to its files.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RunFolder {
    dir: PathBuf,
}

impl RunFolder {
    /// The folder `dir`, created if missing.
    pub fn create(dir: &Path) -> Result<Self, SlamError> {
        std::fs::create_dir_all(dir).map_err(|e| SlamError::os(dir, e))?;
        Ok(Self { dir: dir.to_path_buf() })
    }

    /// An existing folder (nothing is checked until a file is read).
    pub fn open(dir: &Path) -> Self {
        Self { dir: dir.to_path_buf() }
    }

    /// The folder itself.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The path of file `name` (one of [`files`]).
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// Writes `config.toml`.
    pub fn write_config(&self, cfg: &SlamConfig) -> Result<(), SlamError> {
        write(&self.path(files::CONFIG), cfg.to_toml_string()?)
    }

    /// Reads `config.toml` (validated).
    pub fn read_config(&self) -> Result<SlamConfig, SlamError> {
        let path = self.path(files::CONFIG);
        let text = std::fs::read_to_string(&path).map_err(|e| SlamError::os(&path, e))?;
        SlamConfig::from_toml_str(&text, &path.display().to_string())
    }

    /// Writes `trajectory.txt`.
    pub fn write_trajectory(&self, trajectory: &Trajectory) -> Result<(), SlamError> {
        Ok(s3slam_io::trajectory::write_tum(&self.path(files::TRAJECTORY), trajectory)?)
    }

    /// Reads `trajectory.txt`.
    pub fn read_trajectory(&self) -> Result<Trajectory, SlamError> {
        Ok(s3slam_io::trajectory::read_tum(&self.path(files::TRAJECTORY))?)
    }

    /// Writes `gt_trajectory.txt`, or nothing when `gt` is empty.
    pub fn write_gt_trajectory(&self, gt: &Trajectory) -> Result<(), SlamError> {
        if gt.is_empty() {
            return Ok(());
        }
        Ok(s3slam_io::trajectory::write_tum(&self.path(files::GT_TRAJECTORY), gt)?)
    }

    /// Reads `gt_trajectory.txt`; `None` when the run had no ground truth.
    pub fn read_gt_trajectory(&self) -> Result<Option<Trajectory>, SlamError> {
        let path = self.path(files::GT_TRAJECTORY);
        if !path.exists() {
            return Ok(None);
        }
        Ok(Some(s3slam_io::trajectory::read_tum(&path)?))
    }

    /// Writes `keyframes.txt`.
    pub fn write_keyframes(&self, rows: &[KeyframeRow]) -> Result<(), SlamError> {
        let mut text = String::from(KEYFRAMES_HEADER);
        for row in rows {
            text.push_str(&row.to_line());
        }
        write(&self.path(files::KEYFRAMES), text)
    }

    /// Reads `keyframes.txt`; an empty file is an error (every run has keyframe 0).
    pub fn read_keyframes(&self) -> Result<Vec<KeyframeRow>, SlamError> {
        let path = self.path(files::KEYFRAMES);
        let text = std::fs::read_to_string(&path).map_err(|e| SlamError::os(&path, e))?;
        let mut rows = Vec::new();
        for (k, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let bad = |msg: String| SlamError::Config { source_name: format!("{}:{}", path.display(), k + 1), msg };
            rows.push(KeyframeRow::parse(line).map_err(bad)?);
        }
        if rows.is_empty() {
            return Err(SlamError::Config { source_name: path.display().to_string(), msg: "no keyframes".into() });
        }
        Ok(rows)
    }

    /// Writes `run_info.json`.
    pub fn write_run_info(&self, info: &RunInfo) -> Result<(), SlamError> {
        let text = serde_json::to_string_pretty(info).map_err(|e| SlamError::model(files::RUN_INFO, e))?;
        write(&self.path(files::RUN_INFO), text)
    }

    /// Reads `run_info.json` (its camera validated).
    pub fn read_run_info(&self) -> Result<RunInfo, SlamError> {
        let path = self.path(files::RUN_INFO);
        let bad = |msg: String| SlamError::Config { source_name: path.display().to_string(), msg };
        let text = std::fs::read_to_string(&path).map_err(|e| SlamError::os(&path, e))?;
        let info: RunInfo = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        info.camera.validate().map_err(|e| bad(e.to_string()))?;
        Ok(info)
    }

    /// Writes `metrics.json`.
    pub fn write_metrics(&self, metrics: &RunMetrics) -> Result<(), SlamError> {
        let json = serde_json::to_string_pretty(metrics).map_err(|e| SlamError::model(files::METRICS, e))?;
        write(&self.path(files::METRICS), json + "\n")
    }

    /// Reads `metrics.json`. Keys a run did not write (older runs) take their defaults; `null`
    /// numbers (how NaN and ∞ are written) read as NaN.
    pub fn read_metrics(&self) -> Result<RunMetrics, SlamError> {
        let path = self.path(files::METRICS);
        let text = std::fs::read_to_string(&path).map_err(|e| SlamError::os(&path, e))?;
        serde_json::from_str(&text)
            .map_err(|e| SlamError::Config { source_name: path.display().to_string(), msg: e.to_string() })
    }

    /// Writes `keyframe_depth.safetensors` from the keyframes of `store`.
    pub fn write_keyframe_depth(&self, store: &KeyframeStore) -> Result<(), SlamError> {
        let limits: Vec<&DepthLimit> = store.keyframes().iter().map(|k| &k.depth_limit).collect();
        write_depth_limits(&self.path(files::KEYFRAME_DEPTH), &limits)
    }

    /// Reads `keyframe_depth.safetensors`; `None` for runs that did not write it.
    pub fn read_keyframe_depth(&self) -> Result<Option<Vec<DepthLimit>>, SlamError> {
        let path = self.path(files::KEYFRAME_DEPTH);
        if !path.exists() {
            return Ok(None);
        }
        read_depth_limits(&path).map(Some)
    }

    /// Writes `surface_voxels.safetensors` with every submap's set (oldest first), or nothing when no
    /// submap has one.
    pub fn write_surface_voxels(&self, sets: &[Option<&SurfaceVoxels>]) -> Result<(), SlamError> {
        if sets.iter().all(Option::is_none) {
            return Ok(());
        }
        let tensors = crate::surface_voxels::to_tensors(sets);
        let named = tensors.iter().map(|(name, dt, shape, bytes)| (name.clone(), *dt, shape.clone(), bytes.as_slice()));
        write_safetensors(&self.path(files::SURFACE_VOXELS), named, None, "surface voxels").map(|_| ())
    }

    /// Reads `count` submaps' surface voxels; `None` for each when the file is absent (runs without
    /// them re-mesh every observed cell).
    pub fn read_surface_voxels(&self, count: usize) -> Result<Vec<Option<SurfaceVoxels>>, SlamError> {
        let path = self.path(files::SURFACE_VOXELS);
        if !path.exists() {
            return Ok(vec![None; count]);
        }
        let bytes = std::fs::read(&path).map_err(|e| SlamError::os(&path, e))?;
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| SlamError::model("surface voxels", format!("{}: not safetensors: {e}", path.display())))?;
        crate::surface_voxels::from_tensors(&st, count, &path)
    }

    /// Writes `mesh.ply`.
    pub fn write_mesh(&self, mesh: &TriMesh) -> Result<(), SlamError> {
        Ok(s3slam_io::write_ply(&self.path(files::MESH), mesh)?)
    }

    /// Reads `mesh.ply`.
    pub fn read_mesh(&self) -> Result<TriMesh, SlamError> {
        Ok(s3slam_io::ply::read_ply(&self.path(files::MESH))?)
    }
}

fn write(path: &Path, text: String) -> Result<(), SlamError> {
    std::fs::write(path, text).map_err(|e| SlamError::os(path, e))
}

const KEYFRAMES_HEADER: &str = "# frame_index timestamp tx ty tz qx qy qz qw best_loss running_loss stored_rays\n";

/// One line of `keyframes.txt`: `frame_index timestamp tx ty tz qx qy qz qw best_loss running_loss
/// stored_rays`, the pose `world_from_cam` as in TUM files.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeyframeRow {
    /// Index of the keyframe's frame in the stream.
    pub frame_index: usize,
    /// Its timestamp, seconds.
    pub timestamp: f64,
    /// Its (HBA-refined) pose.
    pub world_from_cam: Se3,
    /// Best tracking loss (NaN for keyframe 0 and older files).
    pub best_loss: f64,
    /// Running HBA loss ℓ_k (NaN in older files).
    pub running_loss: f64,
    /// Stored rays (0 in older files).
    pub stored_rays: usize,
}

impl KeyframeRow {
    /// The rows of every keyframe in `store`.
    pub fn of_store(store: &KeyframeStore) -> Vec<Self> {
        store
            .keyframes()
            .iter()
            .map(|kf| Self {
                frame_index: kf.frame_index,
                timestamp: kf.timestamp,
                world_from_cam: kf.world_from_cam,
                best_loss: kf.best_loss,
                running_loss: kf.loss_ema,
                stored_rays: kf.rays.len(),
            })
            .collect()
    }

    fn to_line(self) -> String {
        let (t, q) = self.world_from_cam.to_tum();
        format!(
            "{} {:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.6e} {:.6e} {}\n",
            self.frame_index,
            self.timestamp,
            t[0],
            t[1],
            t[2],
            q[0],
            q[1],
            q[2],
            q[3],
            self.best_loss,
            self.running_loss,
            self.stored_rays
        )
    }

    /// Parses one data line: at least the nine columns up to `qw`; the rest are optional.
    fn parse(line: &str) -> Result<Self, String> {
        let cols: Vec<&str> = line.split_whitespace().collect();
        if cols.len() < 9 {
            return Err(format!(
                "{} values, expected at least 9 (frame_index timestamp tx ty tz qx qy qz qw)",
                cols.len()
            ));
        }
        let frame_index =
            cols[0].parse::<usize>().map_err(|_| format!("frame index '{}' is not a whole number", cols[0]))?;
        let num = |t: &str| t.parse::<f64>().map_err(|_| format!("'{t}' is not a number"));
        let v: Vec<f64> = cols[1..9].iter().map(|t| num(t)).collect::<Result<_, _>>()?;
        let world_from_cam = Se3::from_tum([v[1], v[2], v[3]], [v[4], v[5], v[6], v[7]]).map_err(|e| e.to_string())?;
        let opt = |i: usize| cols.get(i).map_or(Ok(f64::NAN), |t| num(t));
        let stored_rays = match cols.get(11) {
            Some(t) => t.parse::<usize>().map_err(|_| format!("stored rays '{t}' is not a whole number"))?,
            None => 0,
        };
        Ok(Self {
            frame_index,
            timestamp: v[0],
            world_from_cam,
            best_loss: opt(9)?,
            running_loss: opt(10)?,
            stored_rays,
        })
    }
}

/// `run_info.json`: what a run folder needs besides the config to be meshed or rendered again.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunInfo {
    /// Camera of the sequence (after any reader resize or crop).
    pub camera: PinholeCamera,
    /// Box around what the keyframes observed, where the mesh is extracted; `None` if nothing was.
    pub mesh_bounds: Option<[[f64; 3]; 2]>,
    /// The scene box of the field.
    pub scene_box: [[f64; 3]; 2],
    /// Submaps of the run (docs/model.md §Submaps); written only when more than one, since
    /// `field.safetensors` then holds the last one's field only.
    #[serde(default = "crate::records::one_submap", skip_serializing_if = "crate::records::is_one_submap")]
    pub submaps: usize,
    /// With several submaps, each one's field file, box, mesh bounds, first keyframe and correction,
    /// oldest first; empty with one submap (and in folders written before this list existed).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub submap_fields: Vec<SubmapField>,
}

/// One submap of a run folder (docs/formats.md §run_info.json): what re-meshing and rendering need
/// to use its field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubmapField {
    /// Its checkpoint, a file name in the run folder.
    pub field: String,
    /// Its scene box, in the frame it was mapped in.
    pub scene_box: [[f64; 3]; 2],
    /// The box its mesh was extracted in, in that frame; `None` when its keyframes observed nothing.
    pub mesh_bounds: Option<[[f64; 3]; 2]>,
    /// Its first keyframe (a row of `keyframes.txt`); its keyframes run up to the next submap's first.
    pub first_keyframe: usize,
    /// `world_from_mapped`, how loop closure moved it (exact); `None` when no loop did.
    #[serde(with = "crate::resume::exact_pose_opt")]
    pub world_from_mapped: Option<Se3>,
}

impl SubmapField {
    /// The record of a submap whose field is in `field`, with box `scene_box`, mesh bounds
    /// `mesh_bounds` (both in its mapped frame), first keyframe `first_keyframe` and correction.
    pub fn new(
        field: String,
        scene_box: &Aabb,
        mesh_bounds: Option<&Aabb>,
        first_keyframe: usize,
        world_from_mapped: Option<Se3>,
    ) -> Self {
        Self {
            field,
            scene_box: box_to_array(scene_box),
            mesh_bounds: mesh_bounds.map(box_to_array),
            first_keyframe,
            world_from_mapped,
        }
    }
}

impl RunInfo {
    /// The info of a run with camera `camera`, mesh bounds `mesh_bounds`, scene box `scene_box` and
    /// `submaps` submaps;
    /// `submap_fields` lists them when there are several (empty otherwise).
    pub fn new(
        camera: &PinholeCamera,
        mesh_bounds: Option<&Aabb>,
        scene_box: &Aabb,
        submaps: usize,
        submap_fields: Vec<SubmapField>,
    ) -> Self {
        Self {
            camera: *camera,
            mesh_bounds: mesh_bounds.map(box_to_array),
            scene_box: box_to_array(scene_box),
            submaps,
            submap_fields,
        }
    }

    /// The box the run meshed (falls back to the field's scene box).
    pub fn mesh_bounds(&self) -> Aabb {
        self.mesh_bounds.as_ref().map_or(array_to_box(&self.scene_box), array_to_box)
    }
}

fn box_to_array(b: &Aabb) -> [[f64; 3]; 2] {
    [[b.min.x, b.min.y, b.min.z], [b.max.x, b.max.y, b.max.z]]
}

fn array_to_box(a: &[[f64; 3]; 2]) -> Aabb {
    Aabb::new(Vec3::new(a[0][0], a[0][1], a[0][2]), Vec3::new(a[1][0], a[1][1], a[1][2]))
}

/// A finished run folder loaded back, to be re-meshed (`s3slam mesh`) or rendered (`s3slam render`)
/// at any resolution.
pub struct SavedRun {
    /// The folder.
    pub folder: RunFolder,
    /// The resolved config of the run.
    pub config: SlamConfig,
    /// The camera and boxes.
    pub info: RunInfo,
    /// Keyframe poses (`world_from_cam`), in keyframe order.
    pub keyframe_poses: Vec<Se3>,
    /// Keyframe depth limits, when the run wrote them.
    pub depth_limits: Option<Vec<DepthLimit>>,
    /// Every submap with its trained field, oldest first: one for a run without a hand-off
    /// (docs/model.md §Submaps).
    pub submaps: Vec<SavedSubmap>,
}

/// One submap of a [`SavedRun`].
pub struct SavedSubmap {
    /// Its trained field, in the frame it was mapped in.
    pub field: Field,
    /// Where it is meshed, in that frame; `None` when its keyframes observed nothing.
    pub mesh_bounds: Option<Aabb>,
    /// Its keyframes, a range of [`SavedRun::keyframe_poses`].
    pub keyframes: std::ops::Range<usize>,
    /// `world_from_mapped`, once loop closure moved it.
    pub world_from_mapped: Option<Se3>,
    /// Where its frames measured surfaces, in the frame it was mapped in (`None` when not saved).
    pub surface: Option<SurfaceVoxels>,
}

impl SavedRun {
    /// Reads the config, run info, keyframes, depth limits and fields of the run folder `dir`;
    /// `checkpoint` replaces the last submap's field (default `field.safetensors`).
    pub fn load(dir: &Path, checkpoint: Option<&Path>) -> Result<Self, SlamError> {
        let folder = RunFolder::open(dir);
        let config = folder.read_config()?;
        let info = folder.read_run_info()?;
        let keyframe_poses: Vec<Se3> = folder.read_keyframes()?.iter().map(|k| k.world_from_cam).collect();
        let depth_limits = folder.read_keyframe_depth()?;
        if let Some(d) = depth_limits.as_ref().filter(|d| d.len() != keyframe_poses.len()) {
            return Err(SlamError::Config {
                source_name: folder.path(files::KEYFRAME_DEPTH).display().to_string(),
                msg: format!("{} depth limits for {} keyframes", d.len(), keyframe_poses.len()),
            });
        }
        let last_field = checkpoint.map_or_else(|| folder.path(files::FIELD), Path::to_path_buf);
        let load_field = |path: &Path| -> Result<Field, SlamError> {
            let ckpt = s3slam_field::load_checkpoint(path, Some(&config.field))
                .map_err(|e| SlamError::model("checkpoint", format!("{}: {e}", path.display())))?;
            Ok(ckpt.field)
        };
        let n = keyframe_poses.len();
        let submaps = if info.submaps <= 1 {
            let field = load_field(&last_field)?;
            vec![SavedSubmap {
                field,
                mesh_bounds: Some(info.mesh_bounds()),
                keyframes: 0..n,
                world_from_mapped: None,
                surface: None,
            }]
        } else {
            let parts = submap_layout(&folder, &info, n)?;
            let last = parts.len() - 1;
            parts
                .into_iter()
                .enumerate()
                .map(|(i, (record, keyframes))| {
                    let path = if i == last { last_field.clone() } else { folder.path(&record.field) };
                    let field = load_field(&path)?;
                    let expected = array_to_box(&record.scene_box);
                    if field.scene_box() != &expected {
                        return Err(SlamError::Config {
                            source_name: path.display().to_string(),
                            msg: format!(
                                "its scene box {:?} is not submap {i}'s box in run_info.json, {expected:?}",
                                field.scene_box()
                            ),
                        });
                    }
                    let mesh_bounds = record.mesh_bounds.as_ref().map(array_to_box);
                    let world_from_mapped = record.world_from_mapped;
                    Ok(SavedSubmap { field, mesh_bounds, keyframes, world_from_mapped, surface: None })
                })
                .collect::<Result<_, SlamError>>()?
        };
        let mut submaps: Vec<SavedSubmap> = submaps;
        let surfaces = folder.read_surface_voxels(submaps.len())?;
        for (s, surface) in submaps.iter_mut().zip(surfaces) {
            s.surface = surface;
        }
        Ok(Self { folder, config, info, keyframe_poses, depth_limits, submaps })
    }

    /// The folder.
    pub fn dir(&self) -> &Path {
        self.folder.dir()
    }

    /// The camera of the run.
    pub fn camera(&self) -> PinholeCamera {
        self.info.camera
    }

    /// The box the run meshed (falls back to the field's scene box).
    pub fn mesh_bounds(&self) -> Aabb {
        self.info.mesh_bounds()
    }

    /// The last submap's field: the only one of a run without a hand-off.
    pub fn field(&self) -> &Field {
        &self.submaps[self.submaps.len() - 1].field // never empty: `load` makes at least one
    }

    /// The submap that renders a view from `world_from_cam`: the one owning the keyframe whose camera
    /// centre is nearest, so a keyframe's own view is rendered by its own submap.
    pub fn submap_for_view(&self, world_from_cam: &Se3) -> &SavedSubmap {
        let centre = world_from_cam.translation;
        let nearest = (0..self.keyframe_poses.len())
            .min_by(|&a, &b| {
                let d = |k: usize| (self.keyframe_poses[k].translation - centre).norm_squared();
                d(a).total_cmp(&d(b))
            })
            .unwrap_or(0);
        self.keyframe_submap(nearest)
    }

    /// The submap keyframe `k` belongs to (the last one for an index past the keyframes).
    pub fn keyframe_submap(&self, k: usize) -> &SavedSubmap {
        let last = &self.submaps[self.submaps.len() - 1]; // never empty: `load` makes at least one
        self.submaps.iter().find(|s| s.keyframes.contains(&k)).unwrap_or(last)
    }
}

impl SavedSubmap {
    /// `world_from_cam` in the frame this submap's field was mapped in.
    pub fn to_mapped(&self, world_from_cam: &Se3) -> Se3 {
        self.world_from_mapped.map_or(*world_from_cam, |c| c.inverse() * *world_from_cam)
    }
}

/// The submaps listed in `run_info.json`, each with its keyframe range, checked against the run's
/// `keyframes` keyframes and submap count.
fn submap_layout(
    folder: &RunFolder,
    info: &RunInfo,
    keyframes: usize,
) -> Result<Vec<(SubmapField, std::ops::Range<usize>)>, SlamError> {
    let bad = |msg: String| SlamError::Config { source_name: folder.path(files::RUN_INFO).display().to_string(), msg };
    let list = &info.submap_fields;
    if list.len() != info.submaps {
        return Err(bad(if list.is_empty() {
            format!(
                "this run has {} submaps but lists none of their fields (written by a version that saved only the \
                 last submap's field), so it cannot be re-meshed or rendered from the folder; its mesh.ply covers \
                 every submap",
                info.submaps
            )
        } else {
            format!("{} submaps, but {} listed in submap_fields", info.submaps, list.len())
        }));
    }
    let firsts: Vec<usize> = list.iter().map(|s| s.first_keyframe).collect();
    if firsts[0] != 0 || firsts.windows(2).any(|w| w[0] >= w[1]) || firsts[firsts.len() - 1] >= keyframes {
        return Err(bad(format!(
            "submap first keyframes {firsts:?} must start at 0 and rise within the {keyframes} keyframes of keyframes.txt"
        )));
    }
    if let Some(s) = list.iter().find(|s| Path::new(&s.field).file_name() != Some(std::ffi::OsStr::new(&s.field))) {
        return Err(bad(format!("submap field '{}' is not a file name in the run folder", s.field)));
    }
    let ends = firsts.iter().skip(1).copied().chain([keyframes]);
    Ok(list.iter().cloned().zip(firsts.iter().zip(ends).map(|(&a, b)| a..b)).collect())
}

/// Writes the keyframes' depth limits: per keyframe an f32 tensor `[rows, cols]` of block maxima
/// (`kf.N`) and, when recorded, one of block minima (`kf_min.N`).
/// Writes `tensors` (name, dtype, shape, little-endian bytes) and `meta` to the safetensors file `path`,
/// header keys sorted so that the same contents always give the same bytes; returns the bytes written.
/// `what` names the kind of file in errors.
pub(crate) fn write_safetensors<'a>(
    path: &Path,
    tensors: impl IntoIterator<Item = (String, Dtype, Vec<usize>, &'a [u8])>,
    meta: Option<std::collections::HashMap<String, String>>,
    what: &'static str,
) -> Result<u64, SlamError> {
    let bad = |e: String| SlamError::model(what, format!("{}: {e}", path.display()));
    let views = tensors
        .into_iter()
        .map(|(name, dt, shape, bytes)| TensorView::new(dt, shape, bytes).map(|v| (name, v)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| bad(format!("building tensors: {e}")))?;
    let data = s3slam_field::checkpoint::serialize_sorted(views, meta).map_err(|e| bad(format!("serialising: {e}")))?;
    std::fs::write(path, &data).map_err(|e| SlamError::os(path, e))?;
    Ok(data.len() as u64)
}

fn write_depth_limits(path: &Path, limits: &[&DepthLimit]) -> Result<(), SlamError> {
    let to_bytes = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    let mut named: Vec<(String, [usize; 2], Vec<u8>)> = Vec::new();
    for (k, l) in limits.iter().enumerate() {
        let shape = [l.rows as usize, l.cols as usize];
        named.push((format!("kf.{k:06}"), shape, to_bytes(&l.max_depth_m)));
        if l.has_min() {
            named.push((format!("kf_min.{k:06}"), shape, to_bytes(&l.min_depth_m)));
        }
    }
    let block = limits.first().map_or(0, |l| l.block_px);
    let meta = std::collections::HashMap::from([
        ("block_px".to_string(), block.to_string()),
        ("count".to_string(), limits.len().to_string()),
    ]);
    let tensors = named.iter().map(|(name, shape, b)| (name.clone(), Dtype::F32, shape.to_vec(), b.as_slice()));
    write_safetensors(path, tensors, Some(meta), "keyframe depth file").map(|_| ())
}

/// Reads [`write_depth_limits`]' file.
fn read_depth_limits(path: &Path) -> Result<Vec<DepthLimit>, SlamError> {
    let bad = |msg: String| SlamError::Config { source_name: path.display().to_string(), msg };
    let bytes = std::fs::read(path).map_err(|e| SlamError::os(path, e))?;
    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| bad(format!("not a safetensors file: {e}")))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let block_px: u32 =
        meta.get("block_px").and_then(|v| v.parse().ok()).ok_or_else(|| bad("metadata block_px missing".into()))?;
    let count: usize =
        meta.get("count").and_then(|v| v.parse().ok()).ok_or_else(|| bad("metadata count missing".into()))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| bad(format!("not a safetensors file: {e}")))?;
    let read = |name: &str| -> Result<([usize; 2], Vec<f32>), SlamError> {
        let t = st.tensor(name).map_err(|e| bad(format!("{name}: {e}")))?;
        let shape = t.shape();
        if t.dtype() != Dtype::F32 || shape.len() != 2 || t.data().len() != shape[0] * shape[1] * 4 || block_px == 0 {
            return Err(bad(format!("{name}: expected an f32 [rows, cols] tensor")));
        }
        let values = t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        Ok(([shape[0], shape[1]], values))
    };
    let names: std::collections::HashSet<String> = st.names().into_iter().map(String::from).collect();
    (0..count)
        .map(|k| {
            let ([rows, cols], max_depth_m) = read(&format!("kf.{k:06}"))?;
            let min_name = format!("kf_min.{k:06}");
            // Files written before the minima existed have none: carving skips those keyframes.
            let min_depth_m = if names.contains(&min_name) {
                let (shape, values) = read(&min_name)?;
                if shape != [rows, cols] {
                    return Err(bad(format!("{min_name}: shape {shape:?}, expected [{rows}, {cols}]")));
                }
                values
            } else {
                Vec::new()
            };
            Ok(DepthLimit { block_px, cols: cols as u32, rows: rows as u32, max_depth_m, min_depth_m })
        })
        .collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s3slam_math::So3;

    use crate::test_support::depth_limit as limit;
    use s3slam_io::testdata::ScratchDir;

    /// A run folder in a scratch folder that is removed when the pair drops.
    fn folder(name: &str) -> (RunFolder, ScratchDir) {
        let dir = ScratchDir::new(&format!("run-folder-{name}"));
        (RunFolder::create(&dir).unwrap(), dir)
    }

    #[test]
    fn depth_limits_round_trip_with_minima() {
        let (a, b) = (limit(0.0), limit(0.5));
        assert!(a.has_min() && a.min_depth_m[0] == 0.0, "the holed first block has no minimum");
        let (f, _dir) = folder("minima");
        let path = f.path(files::KEYFRAME_DEPTH);
        write_depth_limits(&path, &[&a, &b]).unwrap();
        assert_eq!(read_depth_limits(&path).unwrap(), vec![a, b]);
    }

    #[test]
    fn depth_limits_without_minima_read_back_without_them() {
        // Files from before the minima existed hold only `kf.N`.
        let old = DepthLimit { min_depth_m: Vec::new(), ..limit(0.0) };
        let (f, _dir) = folder("old");
        let path = f.path(files::KEYFRAME_DEPTH);
        write_depth_limits(&path, &[&old]).unwrap();
        assert_eq!(read_depth_limits(&path).unwrap(), vec![old]);
    }

    #[test]
    fn keyframe_rows_round_trip_and_older_files_read() {
        let (f, _dir) = folder("keyframes");
        let pose = Se3::new(So3::exp(&Vec3::new(0.1, -0.2, 0.3)), Vec3::new(1.0, 2.0, -3.0));
        let rows = [
            KeyframeRow {
                frame_index: 0,
                timestamp: 0.5,
                world_from_cam: Se3::identity(),
                best_loss: f64::NAN,
                running_loss: 0.25,
                stored_rays: 100,
            },
            KeyframeRow {
                frame_index: 7,
                timestamp: 1.25,
                world_from_cam: pose,
                best_loss: 0.5,
                running_loss: 0.125,
                stored_rays: 3,
            },
        ];
        f.write_keyframes(&rows).unwrap();
        let back = f.read_keyframes().unwrap();
        assert_eq!(back.len(), 2);
        assert_eq!((back[1].frame_index, back[1].timestamp, back[1].stored_rays), (7, 1.25, 3));
        assert!(back[0].best_loss.is_nan() && back[1].running_loss == 0.125);
        let d = (back[1].world_from_cam.inverse() * pose).log();
        assert!(d.iter().all(|x| x.abs() < 1e-8), "{d:?}");
        // Nine columns (a hand-made or older file): the rest take their defaults.
        std::fs::write(f.path(files::KEYFRAMES), "# header\n3 0.1 0 0 0 0 0 0 1\n").unwrap();
        let old = f.read_keyframes().unwrap();
        assert_eq!((old[0].frame_index, old[0].stored_rays), (3, 0));
        assert!(old[0].best_loss.is_nan());
        // Bad lines name the file and line.
        std::fs::write(f.path(files::KEYFRAMES), "# header\n3 0.1 0 0 0 0 0\n").unwrap();
        let e = f.read_keyframes().unwrap_err().to_string();
        assert!(e.contains("keyframes.txt:2") && e.contains("at least 9"), "{e}");
        std::fs::write(f.path(files::KEYFRAMES), "# only a header\n").unwrap();
        assert!(f.read_keyframes().unwrap_err().to_string().contains("no keyframes"));
    }

    #[test]
    fn submap_layouts_are_checked_against_the_keyframes() {
        let (f, _dir) = folder("layout");
        let cam = PinholeCamera::new(4, 3, 2.0, 2.0, 1.5, 1.0).unwrap();
        let b = Aabb::new(Vec3::new(0.0, 0.0, 0.0), Vec3::new(1.0, 1.0, 1.0));
        let moved = Se3::new(So3::exp(&Vec3::new(0.0, 0.1, 0.0)), Vec3::new(0.5, 0.0, 0.0));
        let sub = |name: &str, first: usize| SubmapField::new(name.into(), &b, Some(&b), first, Some(moved));
        let info = |list: Vec<SubmapField>, n: usize| RunInfo::new(&cam, Some(&b), &b, n, list);
        let good = info(vec![sub("submap-0.safetensors", 0), sub(files::FIELD, 3)], 2);
        // The list round-trips through run_info.json exactly, the correction included.
        f.write_run_info(&good).unwrap();
        assert_eq!(f.read_run_info().unwrap(), good);
        let layout = submap_layout(&f, &good, 5).unwrap();
        assert_eq!(layout.iter().map(|(_, r)| r.clone()).collect::<Vec<_>>(), vec![0..3, 3..5]);
        let err = |i: &RunInfo, n: usize| submap_layout(&f, i, n).unwrap_err().to_string();
        // Keyframe ranges past keyframes.txt, not starting at 0, or not rising.
        assert!(err(&good, 3).contains("rise within the 3 keyframes"));
        assert!(err(&info(vec![sub("a", 1), sub("b", 3)], 2), 5).contains("must start at 0"));
        assert!(err(&info(vec![sub("a", 0), sub("b", 0)], 2), 5).contains("[0, 0]"));
        // A count that disagrees with the list, no list at all, and a name that is a path.
        assert!(err(&info(vec![sub("a", 0), sub("b", 3)], 3), 5).contains("3 submaps, but 2 listed"));
        assert!(err(&info(Vec::new(), 2), 5).contains("lists none of their fields"));
        assert!(err(&info(vec![sub("a", 0), sub("../b", 3)], 2), 5).contains("'../b' is not a file name"));
    }

    #[test]
    fn metrics_of_an_older_run_read_with_defaults() {
        let (f, _dir) = folder("metrics");
        std::fs::write(f.path(files::METRICS), r#"{"dataset": "old", "frames": 3, "ate_rmse_m": null}"#).unwrap();
        let m = f.read_metrics().unwrap();
        assert_eq!((m.dataset.as_str(), m.frames, m.ate_rmse_m, m.keyframes), ("old", 3, None, 0));
        let mut full = m.clone();
        full.turn_back_keyframes = 2;
        f.write_metrics(&full).unwrap();
        assert_eq!(f.read_metrics().unwrap(), full);
        std::fs::write(f.path(files::METRICS), "[1]").unwrap();
        assert!(f.read_metrics().unwrap_err().to_string().contains("metrics.json"));
    }
}

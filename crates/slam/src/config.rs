//! The run configuration (docs/model.md §Engineering rules): typed serde structs with `deny_unknown_fields`,
//! whose defaults in code are the paper's settings (paper §5 and appendix A; docs/model.md). Presets
//! (`configs/*.toml`) and `--set key=value` overrides only override those defaults; the resolved
//! config is serialisable back to TOML and is written into every run folder (docs/formats.md §Run folder).

use crate::SlamError;
use s3slam_field::FieldConfig;
use s3slam_render::RenderConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub use crate::keyframe::KeyframeConfig;

/// Everything a run needs to know, grouped by pipeline stage.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlamConfig {
    /// Seed of the one random generator passed down the pipeline: ray and pixel sampling, table
    /// initialisation, stored keyframe rays. The same seed gives the same run on any thread count.
    pub seed: u64,
    /// Scene box the tri-plane covers.
    pub scene: SceneConfig,
    /// Neural field: sparse tri-plane encodings, decoders and their Adam (paper §3).
    pub field: FieldConfig,
    /// Ray sampling, volume rendering and depth validity (paper §4).
    pub render: RenderConfig,
    /// Camera tracking and failure flags (paper §5.1).
    pub tracking: TrackingConfig,
    /// Hierarchical bundle adjustment and first-frame mapping (paper §5.3).
    pub mapping: MappingConfig,
    /// Keyframe selection and storage (paper §5.2).
    pub keyframes: KeyframeConfig,
    /// Mesh extraction at the end of a run.
    pub mesh: MeshConfig,
    /// Which frames to process, and in which mode.
    pub run: RunConfig,
}

/// The axis-aligned box the tri-plane covers (docs/model.md §Scene box).
#[derive(Clone, Debug, PartialEq)]
pub enum SceneBounds {
    /// A cube fitted to frame 0's view by `scene.auto_center`, `scene.auto_depth_quantile` and
    /// `scene.min_side_m`.
    Auto,
    /// A box given in metres (world frame).
    Fixed {
        /// Lower corner.
        min: [f64; 3],
        /// Upper corner.
        max: [f64; 3],
    },
}

/// On-disk form of [`SceneBounds`]: the string `"auto"` or a table `{ min = [..], max = [..] }`.
#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum BoundsRepr {
    Keyword(String),
    Box { min: [f64; 3], max: [f64; 3] },
}

impl Serialize for SceneBounds {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            SceneBounds::Auto => BoundsRepr::Keyword("auto".into()).serialize(s),
            SceneBounds::Fixed { min, max } => BoundsRepr::Box { min: *min, max: *max }.serialize(s),
        }
    }
}

impl<'de> Deserialize<'de> for SceneBounds {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        match BoundsRepr::deserialize(d) {
            Ok(BoundsRepr::Keyword(k)) if k == "auto" => Ok(SceneBounds::Auto),
            Ok(BoundsRepr::Keyword(k)) => Err(serde::de::Error::custom(format!(
                "scene.bounds must be \"auto\" or {{ min = [x, y, z], max = [x, y, z] }}, got \"{k}\""
            ))),
            Ok(BoundsRepr::Box { min, max }) => Ok(SceneBounds::Fixed { min, max }),
            Err(_) => Err(serde::de::Error::custom(
                "scene.bounds must be \"auto\" or { min = [x, y, z], max = [x, y, z] } (metres)",
            )),
        }
    }
}

/// Where an `auto` scene box is centred (docs/model.md §Scene box).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AutoCenter {
    /// On the camera centre of the frame the box is fitted to.
    Camera,
    /// On the centre of the bounding box of that frame's back-projected valid depth points.
    View,
}

/// The scene box (depth validity is `render.depth_max_m`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SceneConfig {
    /// Box the tri-plane covers, in world coordinates. `"auto"`: a cube around the first frame's camera
    /// (`scene.auto_center`), side max(2 × the `scene.auto_depth_quantile` of that frame's valid depths,
    /// `scene.min_side_m`), and a new one for each submap. Or a fixed box `{ min = [x, y, z], max = [x, y, z] }`. Points outside the box
    /// get no features and no loss.
    pub bounds: SceneBounds,
    /// Where the first `auto` cube is centred: `"camera"`, on frame 0's camera centre, so that a camera
    /// turning where it starts finds as much box behind it as ahead; or `"view"`, on the centre of the
    /// bounding box of frame 0's back-projected valid depth points (the rule until the twentieth session,
    /// which puts most of the box ahead of the first view). A submap's box is always centred on its view:
    /// the camera that left the last box walks on into what it sees.
    pub auto_center: AutoCenter,
    /// The quantile of a frame's valid depths that sizes its `auto` cube (side 2 × it; the first box and
    /// every submap's). Below 1, a few far pixels (a window, a doorway, depth noise) do not widen the box;
    /// 1 takes the farthest valid depth (the rule until the twentieth session).
    pub auto_depth_quantile: f64,
    /// Smallest side of the `auto` cube. 7 m is the largest cube whose tables, at the paper's settings, stay
    /// within the paper's 4.51 M parameters (4.37 M); a first view reaching further widens it, and a camera
    /// that walks out of it starts a new submap.
    pub min_side_m: f64,
    /// With `bounds = "auto"`: when less than 80 % of a tracked view lies inside the current box, start a
    /// new submap there (docs/model.md §Submaps): a new field in a new `auto` box centred on that view, which
    /// tracking and mapping use from then on. `false`: keep the one box and flag frames with less than half
    /// of their view inside it `OutsideSceneBox`.
    pub submaps: bool,
    /// With submaps: register each new keyframe onto the nearest keyframe of an older submap (not the
    /// previous one) when one lies within 2 m and 35°, and when the revisit passes the gate, move
    /// the submaps rigidly by a pose graph over their anchors, the first one held (docs/model.md
    /// §Loop closure). Every candidate is logged and listed in `metrics.json` `loops`. Off in
    /// `run.gt_poses` mode, whose poses stay the ground truth's.
    pub loop_closure: bool,
}

impl Default for SceneConfig {
    fn default() -> Self {
        Self {
            bounds: SceneBounds::Auto,
            auto_center: AutoCenter::Camera,
            auto_depth_quantile: 0.99,
            min_side_m: 7.0,
            submaps: true,
            loop_closure: true,
        }
    }
}

/// The pose optimiser of tracking (docs/model.md §Tracking).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrackingMethod {
    /// Levenberg-Marquardt on point-to-SDF residuals of `tracking.points` depth points, whitened by
    /// `tracking.depth_noise` and robustified by Huber's loss; stops once converged.
    GaussNewton,
    /// The paper's tracker: `tracking.iters` Adam steps on rendering losses of fresh random rays, keeping
    /// the lowest-loss pose.
    Adam,
}

/// Depth noise σ(z) = base_m + quad_per_m·(z − z0_m)² of the sensor (docs/model.md §Tracking). The
/// defaults are Nguyen et al.'s Kinect v1 model (3DIMPVT 2012); only the ratio of σ between depths
/// matters to the tracker, since the Huber threshold follows a robust scale of the residuals.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthNoiseConfig {
    /// σ at depth `z0_m`, metres.
    pub base_m: f64,
    /// Growth of σ with (z − z0)², metres per square metre.
    pub quad_per_m: f64,
    /// Depth of the smallest σ, metres.
    pub z0_m: f64,
}

impl Default for DepthNoiseConfig {
    fn default() -> Self {
        Self { base_m: 0.0012, quad_per_m: 0.0019, z0_m: 0.4 }
    }
}

impl DepthNoiseConfig {
    /// σ(z) = base + quad·(z − z0)² in metres.
    pub fn sigma_m(&self, depth_m: f64) -> f64 {
        let dz = depth_m - self.z0_m;
        self.base_m + self.quad_per_m * dz * dz
    }
}

/// Pose tracking (paper §5.1; docs/model.md §Tracking).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackingConfig {
    /// Pose optimiser: `"gauss_newton"` (point-to-SDF Levenberg-Marquardt, the default) or `"adam"` (the
    /// paper's tracker, for ablation).
    pub method: TrackingMethod,
    /// Pose-optimisation iterations per frame: Adam steps (the lowest-loss pose is kept), or at most this
    /// many Gauss-Newton steps (it stops earlier once converged). The paper uses 10 Adam steps (Replica,
    /// TUM, 7-Scenes) and 15 (ScanNet).
    pub iters: u32,
    /// Random pixels per Adam iteration (the paper's tracker, `method = "adam"`).
    pub rays: u32,
    /// Random pixels of Gauss-Newton's two loss-only rendering passes, at the guess and at its solution.
    /// They measure the tracking loss (the loss-jump check, a new keyframe's starting loss, the
    /// `tracking` list of `metrics.json`); the pose does not depend on them. 256 instead of 1024 made tracking 1.5× cheaper at
    /// ATEs within seed noise (crates/slam/NOTES.md, "Fewer loss-pass rays").
    pub loss_rays: u32,
    /// Depth points per frame for Gauss-Newton, drawn once and kept for all its steps.
    pub points: u32,
    /// Depth noise model that whitens Gauss-Newton's residuals.
    pub depth_noise: DepthNoiseConfig,
    /// Huber threshold of Gauss-Newton, in units of the robust (MAD) scale of the whitened residuals; 1.345
    /// is the textbook value (95 % efficiency on Gaussian residuals).
    pub huber_k: f64,
    /// Gauss-Newton residuals at or above this fraction of `render.trunc_m` count as saturated (the SDF is
    /// truncated there, so it no longer measures distance).
    pub max_residual_tr: f64,
    /// Gauss-Newton has converged once an accepted step moves less than this, in metres and in radians.
    pub stop_step: f64,
    /// Gauss-Newton also fits each depth point's observed intensity to the map's (a photometric residual;
    /// each kind is normalised by its own robust scale, then weighted by `photometric_weight`).
    pub photometric: bool,
    /// Weight of the photometric residuals relative to the SDF residuals in Gauss-Newton, after each kind
    /// is divided by its robust (MAD) scale. 1 weighs a point's two residuals alike.
    pub photometric_weight: f64,
    /// σ of Gauss-Newton's motion prior on the translation, in metres: a Gaussian on the pose's departure
    /// from the motion model's guess, per axis (docs/model.md §Tracking). 0 turns it off. The depth and
    /// colour outweigh it wherever they constrain the pose; it holds the directions a view leaves nearly
    /// free, such as a sideways slide traded against a turn in front of a flat wall. Measured in
    /// crates/slam/NOTES.md ("A motion prior"): it halved the floor scene's jitter in front of a flat wall, but
    /// the floor's loop-closed ATE and most room-size cases got worse, so no preset sets it.
    pub motion_prior_m: f64,
    /// σ of the same prior on the rotation, in radians; 0 turns it off.
    pub motion_prior_rad: f64,
    /// Weight of Gauss-Newton's frame-to-frame photometric residuals: each depth point's observed intensity
    /// against the previous frame's image where the point projects into it (docs/model.md §Tracking),
    /// normalised by its own robust scale like the other kinds. 0 turns it off.
    pub frame_to_frame_weight: f64,
    /// Smoothing of both images in the frame-to-frame term: passes of the 5-tap binomial filter per axis,
    /// σ = √passes pixels. It widens the term's basin beyond a pixel or two of motion blur and guess error.
    pub frame_to_frame_smoothing_passes: u32,
    /// Rolling-shutter readout of the sensor, as a fraction of the frame interval: rows are read top to bottom
    /// over this share of the time between frames, and the frame's pose is that of its middle row. Above 0,
    /// every frame after the second is re-imaged at its middle row's time with the constant-velocity motion
    /// before tracking, keyframes and mapping see it (docs/model.md §Tracking). 0 (the default, and every
    /// preset's) is a global shutter: on a rendered rolling shutter (`s3slam synth --rolling-shutter-ms 33`)
    /// 1 took ATE from 2.75 / 3.07 / 2.79 to 1.62 / 1.52 / 1.51 cm (three seeds), but it harms a global-shutter
    /// sequence (1.22 → 2.49 cm), and on the real TUM fr1/rpy head it made ATE worse, 5.37 / 5.67 → 6.29 / 5.80
    /// cm (crates/slam/NOTES.md, "Rolling shutter").
    pub rolling_shutter_readout: f64,
    /// Pixels excluded at every image side when sampling (dark, distorted borders).
    pub border_px: u32,
    /// Adam learning rate of the rotation part of the se(3) pose increment.
    pub lr_rot: f64,
    /// Adam learning rate of the translation part of the se(3) pose increment.
    pub lr_trans: f64,
    /// Start each frame from the constant-velocity prediction T_{t−1}·(T_{t−2}⁻¹·T_{t−1}) (true) or from the
    /// previous pose (false).
    pub constant_velocity: bool,
    /// A frame whose best loss exceeds this multiple of the running mean of earlier best losses is flagged
    /// `LossJump` (a tracking failure) in metrics.json.
    pub loss_jump_factor: f64,
    /// Weight of the newest frame in that running mean (an exponential moving average).
    pub loss_ema_alpha: f64,
    /// A frame-to-frame translation above this is flagged `TrajectoryJump`.
    pub max_step_m: f64,
    /// A frame-to-frame rotation above this is flagged `TrajectoryJump`.
    pub max_step_deg: f64,
    /// A frame with a smaller fraction of valid depth pixels keeps its predicted (constant-velocity) pose and
    /// is not mapped (flag `NoDepth`); leading frames like that are skipped before the map starts.
    pub min_valid_depth_fraction: f64,
    /// Do not map (no keyframe, no HBA) a frame flagged as a tracking failure. Off: on the sequences tried,
    /// skipping let one failure cascade (the map stopped growing).
    pub skip_mapping_on_failure: bool,
}

impl Default for TrackingConfig {
    fn default() -> Self {
        Self {
            method: TrackingMethod::GaussNewton,
            iters: 10,
            rays: 1024,
            loss_rays: 256,
            points: 4096,
            depth_noise: DepthNoiseConfig::default(),
            huber_k: 1.345,
            max_residual_tr: 0.8,
            stop_step: 1e-5,
            photometric: true,
            photometric_weight: 1.0,
            motion_prior_m: 0.0,
            motion_prior_rad: 0.0,
            frame_to_frame_weight: 0.0,
            frame_to_frame_smoothing_passes: 3,
            rolling_shutter_readout: 0.0,
            border_px: 20,
            lr_rot: 0.005,
            lr_trans: 0.005,
            constant_velocity: true,
            loss_jump_factor: 5.0,
            loss_ema_alpha: 0.1,
            max_step_m: 0.5,
            max_step_deg: 30.0,
            min_valid_depth_fraction: 0.01,
            skip_mapping_on_failure: false,
        }
    }
}

/// Hierarchical bundle adjustment (paper §5.3; docs/model.md §Mapping).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MappingConfig {
    /// Hierarchical BA iterations per mapped frame (the paper uses the tracking count).
    pub iters: u32,
    /// Map (run HBA on) every this many frames, counted from the first, and on every new keyframe. 1 maps
    /// every frame, as the paper does; 4 (as peers map every few frames) cuts mapping, the largest cost, by
    /// about 3× (crates/slam/NOTES.md, "Speed and tracking").
    pub every_frames: u32,
    /// Rays per BA iteration.
    pub rays: u32,
    /// Mapping iterations on the first frame before tracking starts, and on the first frame of every new
    /// submap (the paper: 500; 70 take 9–11 s on 2 AVX2 cores with redkitchen and office0 accuracy as at
    /// 100 over three seeds, 50 cost redkitchen accuracy: crates/slam/NOTES.md). Its pose is the ground
    /// truth when the dataset has one, else identity.
    pub first_frame_iters: u32,
    /// Newest keyframes in the local BA window (the current frame is added).
    pub window: u32,
    /// Fraction of each batch drawn uniformly from the stored rays of all keyframes; the rest come from the
    /// window.
    pub global_fraction: f64,
    /// Floor ρ of the loss-weighted window shares: share_k = (1 − ρ)·ℓ_k / Σℓ + ρ / |W|.
    pub rho: f64,
    /// Hierarchical, loss-weighted sampling (true) or uniform keyframe sampling (false: the paper's
    /// ablation).
    pub hba: bool,
    /// Optimise the window keyframes' poses in BA (the first keyframe stays fixed as the gauge). Off by
    /// default: BA's Adam pose steps (about `lr_*` per component and step, whatever the gradient) are coarser
    /// than the Gauss-Newton tracker's poses and made every tracking case worse; the paper (and the `paper`
    /// preset) optimises them (crates/slam/NOTES.md, "Poses out of BA").
    pub optimize_keyframe_poses: bool,
    /// Optimise the current frame's pose in BA. Off by default, for the same reason.
    pub optimize_current_pose: bool,
    /// Adam learning rate of pose rotations in BA.
    pub lr_rot: f64,
    /// Adam learning rate of pose translations in BA.
    pub lr_trans: f64,
    /// Weight of the newest per-ray loss in a keyframe's running loss ℓ_k (an exponential moving average
    /// started from its best tracking loss).
    pub loss_ema_alpha: f64,
    /// Radius in pixels of the bilateral filter that smooths the depth mapping fits: what new keyframes store
    /// and the current frame's rays in BA (docs/model.md §Depth filter). Its range kernel follows
    /// `tracking.depth_noise`, so a wall's noise averages out and a depth edge stays sharp; tracking keeps the
    /// measured depth. 0 (the default, and every preset's) turns it off: on the floor scene it traded
    /// Completion for Accuracy, and on 100-frame tracking cases it helped some and hurt others
    /// (crates/slam/NOTES.md, "Depth filter").
    pub depth_filter_radius_px: u32,
    /// Half-width of the depth filter's range kernel, in units of σ(z) of `tracking.depth_noise` at the centre
    /// pixel's depth: neighbours further off in depth get no weight.
    pub depth_filter_range_sigmas: f64,
    /// Final refinement (docs/model.md §Final refinement; not in the paper): once the last frame is in,
    /// each submap's field takes this many more field-only iterations of `rays` rays, drawn from every
    /// frame mapped into it at the pose it was mapped with. HBA replays the keyframes' few stored rays all run long and
    /// fits their depth noise; the frames in between saw the same surfaces through other pixels. Tracking
    /// is not touched. On the floor scene Accuracy 3.98 → 2.50 cm and 4.48 → 2.83 cm (seeds 0 / 1),
    /// office0 0–599's mesh held or gained with and without depth noise, and the noise-free demo room traded
    /// Accuracy (0.83 → 1.00 cm) for Completion; it costs 300 iterations per submap at the end
    /// (crates/slam/NOTES.md, "Final refinement"). 0 turns it off (the `paper` preset); a run stopped to be
    /// resumed refines when it finishes.
    pub final_iters: u32,
    /// Pixels of each mapped frame kept for the final refinement (12 bytes each, freed once it ran).
    pub final_rays_per_frame: u32,
}

/// The largest `mapping.depth_filter_radius_px`: a 17 × 17 window, beyond which the filter would cost
/// more than tracking.
pub const MAX_DEPTH_FILTER_RADIUS_PX: u32 = 8;

impl MappingConfig {
    /// The depth filter these settings describe, with the sensor's `noise` model (docs/model.md §Depth
    /// filter).
    pub fn depth_filter(&self, noise: DepthNoiseConfig) -> crate::depth_filter::DepthFilter {
        crate::depth_filter::DepthFilter {
            radius_px: self.depth_filter_radius_px,
            range_sigmas: self.depth_filter_range_sigmas,
            noise,
        }
    }
}

impl Default for MappingConfig {
    fn default() -> Self {
        Self {
            iters: 10,
            every_frames: 4,
            rays: 2048,
            first_frame_iters: 70,
            window: 20,
            global_fraction: 0.1,
            rho: 0.1,
            hba: true,
            optimize_keyframe_poses: false,
            optimize_current_pose: false,
            lr_rot: 0.005,
            lr_trans: 0.005,
            loss_ema_alpha: 0.1,
            depth_filter_radius_px: 0,
            depth_filter_range_sigmas: 5.0,
            final_iters: 300,
            final_rays_per_frame: 19_200,
        }
    }
}

/// Mesh extraction (docs/model.md §Meshing).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MeshConfig {
    /// Marching-cubes cell size. `s3slam mesh --voxel` re-meshes a finished run at another size.
    pub voxel_m: f64,
    /// A cell counts as observed only if no deeper than what a keyframe measured there plus this margin
    /// (NICE-SLAM's mesher rule). Negative: frustum test only. Off: it lowered Completion on the demo
    /// (crates/mesh/NOTES.md); 0.1 is the value to try against floaters behind surfaces.
    pub depth_margin_m: f64,
    /// Drop mesh faces with a vertex that a keyframe's depth saw through: closer to that keyframe than the
    /// nearest depth measured in its 8×8-pixel block minus `render.trunc_m` (where the free-space loss
    /// starts), in blocks without holes. Removes floaters in observed empty space (crates/mesh/NOTES.md,
    /// "Free-space carving"). Runs saved before keyframe depth minima were recorded are meshed without it.
    pub free_space_carving: bool,
    /// Drop mesh faces that every keyframe having them in view sees from behind: the zero crossings at
    /// the back of the truncation band, under floors and behind walls, where no loss constrains the
    /// field (crates/mesh/NOTES.md, "Back-face carving").
    pub back_face_carving: bool,
    /// Drop the final mesh's connected pieces (faces sharing vertices) smaller than this area, square
    /// metres, when no vertex of theirs lies near a surface mark (`surface_voxel_m`): the specks where
    /// the field crosses zero in isolated pockets away from everything measured. 0 keeps every piece.
    /// 0.1 was chosen on the floor scene (Accuracy 5.34 → 4.54 cm, Completion 2.77 → 2.74 cm); on
    /// office0 0–599 Accuracy 1.062 → 1.032 cm at the same Completion; on the demo, whose frustum rule
    /// scores completions, Accuracy 0.998 → 0.829 cm and Completion 1.365 → 1.539 cm
    /// (crates/mesh/NOTES.md, "Small pieces").
    pub min_component_area_m2: f64,
    /// Side of the surface voxels that every mapped frame's depth points mark (docs/model.md §Meshing),
    /// saved with the run. Meshing visits the cells near them as well as the keyframes' cells: frames
    /// between keyframes measure surfaces no keyframe sees (floor scene Completion 4.89 → 2.77 cm,
    /// office0 0–599 1.225 → 1.158 cm). 0 records none, and only the keyframes' cells are meshed.
    pub surface_voxel_m: f64,
    /// Mesh only cells within one surface voxel of a surface some frame measured, not the rest of the
    /// keyframes' views (`s3slam mesh --measured-surfaces-only` for a saved run). Removes what the field
    /// grew where no frame measured anything: on the floor scene Accuracy 5.34 → 3.03 cm for Completion
    /// 2.77 → 3.45 cm. It also removes the completions of unseen surfaces that the paper shows and the
    /// frustum rule scores (the demo's Completion 1.37 → 3.63 cm). Off: the field's
    /// completions are the paper's (crates/mesh/NOTES.md, "Surfaces no frame measured", "Frames between
    /// keyframes").
    pub measured_surfaces_only: bool,
    /// Side of the free-space voxels, metres, that every mapped frame's rays mark where they pass at
    /// least `render.trunc_m` in front of their measured depth (docs/model.md §Meshing), saved with the
    /// surface voxels. The final mesh loses the faces with a vertex in such a voxel and away from every
    /// surface mark: sheets the field grew in space the frames saw through but no keyframe depth
    /// carved. On the floor scene Accuracy 4.54 → 3.98 cm and Completion 2.74 → 2.48 cm; office0 0–599
    /// Accuracy 1.032 → 1.018 cm at the same Completion; the demo's frustum rule Completion 1.539 →
    /// 1.565 cm (crates/mesh/NOTES.md, "Seen-through space"). 0 records none and carves nothing; needs
    /// `surface_voxel_m` > 0.
    pub free_voxel_m: f64,
}

impl MeshConfig {
    /// An empty surface-voxel set of the configured sides, `None` when off.
    pub fn new_surface_voxels(&self) -> Option<crate::surface_voxels::SurfaceVoxels> {
        (self.surface_voxel_m > 0.0)
            .then(|| crate::surface_voxels::SurfaceVoxels::new(self.surface_voxel_m).with_free_space(self.free_voxel_m))
    }
}

impl Default for MeshConfig {
    fn default() -> Self {
        // Off by default: on the 20-frame demo it cut Completion from 1.39 to 3.87 cm (ratio 95 → 84 %)
        // and left Accuracy as it was (8.07 → 8.02 cm): surfaces seen only by non-keyframes are lost,
        // while the floaters are in front of surfaces, not behind. 0.1 (= tr) is the value to try.
        Self {
            voxel_m: 0.02,
            depth_margin_m: -1.0,
            free_space_carving: true,
            back_face_carving: true,
            min_component_area_m2: 0.1,
            surface_voxel_m: 0.05,
            measured_surfaces_only: false,
            free_voxel_m: 0.1,
        }
    }
}

/// Frame range and mode of the run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Keep every pose at ground truth and only map (`s3slam run --gt-poses`): separates mapping problems
    /// from tracking problems. Loop closure does not run in this mode.
    pub gt_poses: bool,
    /// Index of the first frame of the sequence to process.
    pub start_frame: usize,
    /// Number of frames to process, 0 for all (`s3slam run --max-frames`).
    pub max_frames: usize,
    /// Write the resume state every this many new keyframes, so that a crash loses at most that
    /// much work (`s3slam run --resume` continues from the last one); 0 turns periodic
    /// checkpoints off. A requested stop (Ctrl-C) always writes one.
    pub checkpoint_every_keyframes: u32,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self { gt_poses: false, start_frame: 0, max_frames: 0, checkpoint_every_keyframes: 10 }
    }
}

impl SlamConfig {
    /// Defaults, then the preset file (if any), then each `KEY=VALUE` override in order; unknown
    /// keys are errors naming the file (or override) and the valid keys; the result is validated.
    pub fn load(preset: Option<&Path>, overrides: &[String]) -> Result<SlamConfig, SlamError> {
        let preset = match preset {
            Some(path) => {
                Some((path.display().to_string(), std::fs::read_to_string(path).map_err(|e| SlamError::os(path, e))?))
            }
            None => None,
        };
        Self::load_text(preset.as_ref().map(|(name, text)| (name.as_str(), text.as_str())), overrides)
    }

    /// [`SlamConfig::load`] with the preset given as `(name, TOML text)` (built-in presets).
    pub fn load_text(preset: Option<(&str, &str)>, overrides: &[String]) -> Result<SlamConfig, SlamError> {
        let mut table = toml::Table::new();
        let defaults = default_table()?;
        if let Some((source_name, text)) = preset {
            let preset_table: toml::Table = toml::from_str(text)
                .map_err(|e| SlamError::Config { source_name: source_name.into(), msg: e.to_string() })?;
            check_known_keys(&preset_table, &defaults, "", source_name)?;
            merge_into(&mut table, preset_table);
        }
        for ov in overrides {
            let source_name = format!("--set {ov}");
            let (key, value) = parse_override(ov, &source_name)?;
            let single = nest(&key, value);
            check_known_keys(&single, &defaults, "", &source_name)?;
            merge_into(&mut table, single);
        }
        let cfg: SlamConfig = toml::Value::Table(table).try_into().map_err(|e: toml::de::Error| SlamError::Config {
            source_name: describe_sources(preset.map(|p| p.0), overrides),
            msg: e.to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parses a whole config from TOML text (`source_name` names it in errors) and validates it.
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<SlamConfig, SlamError> {
        let table: toml::Table = toml::from_str(text)
            .map_err(|e| SlamError::Config { source_name: source_name.into(), msg: e.to_string() })?;
        check_known_keys(&table, &default_table()?, "", source_name)?;
        let cfg: SlamConfig = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| SlamError::Config { source_name: source_name.into(), msg: e.to_string() })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The resolved config as TOML (every key, so a run folder describes itself).
    pub fn to_toml_string(&self) -> Result<String, SlamError> {
        toml::to_string_pretty(self)
            .map_err(|e| SlamError::Config { source_name: "resolved config".into(), msg: e.to_string() })
    }

    /// Range checks that serde cannot express.
    pub fn validate(&self) -> Result<(), SlamError> {
        fn bad(key: &str, value: impl std::fmt::Display, msg: &str) -> SlamError {
            SlamError::InvalidValue { key: key.into(), value: value.to_string(), msg: msg.into() }
        }
        let unit = |key: &str, v: f64| -> Result<(), SlamError> {
            if (0.0..=1.0).contains(&v) { Ok(()) } else { Err(bad(key, v, "must lie in [0, 1]")) }
        };
        let positive = |key: &str, v: f64| -> Result<(), SlamError> {
            if v > 0.0 && v.is_finite() { Ok(()) } else { Err(bad(key, v, "must be positive and finite")) }
        };
        positive("scene.min_side_m", self.scene.min_side_m)?;
        if !(self.scene.auto_depth_quantile > 0.0 && self.scene.auto_depth_quantile <= 1.0) {
            return Err(bad("scene.auto_depth_quantile", self.scene.auto_depth_quantile, "must lie in (0, 1]"));
        }
        if let SceneBounds::Fixed { min, max } = &self.scene.bounds
            && !(0..3).all(|i| min[i].is_finite() && max[i].is_finite() && min[i] < max[i])
        {
            return Err(bad("scene.bounds", format!("{min:?}..{max:?}"), "needs finite min < max on every axis"));
        }
        self.field.validate().map_err(|e| SlamError::Config { source_name: "[field]".into(), msg: e.to_string() })?;
        self.render.validate().map_err(|e| SlamError::Config { source_name: "[render]".into(), msg: e.to_string() })?;
        if self.tracking.rays == 0 {
            return Err(bad("tracking.rays", 0, "must be at least 1"));
        }
        if self.tracking.loss_rays == 0 {
            return Err(bad("tracking.loss_rays", 0, "must be at least 1"));
        }
        if self.tracking.points < 6 {
            return Err(bad("tracking.points", self.tracking.points, "must be at least 6 (six pose unknowns)"));
        }
        positive("tracking.depth_noise.base_m", self.tracking.depth_noise.base_m)?;
        positive("tracking.huber_k", self.tracking.huber_k)?;
        positive("tracking.max_residual_tr", self.tracking.max_residual_tr)?;
        positive("tracking.stop_step", self.tracking.stop_step)?;
        unit("tracking.rolling_shutter_readout", self.tracking.rolling_shutter_readout)?;
        let noise = &self.tracking.depth_noise;
        if !(noise.quad_per_m >= 0.0 && noise.quad_per_m.is_finite()) {
            return Err(bad("tracking.depth_noise.quad_per_m", noise.quad_per_m, "must be >= 0 and finite"));
        }
        if !noise.z0_m.is_finite() {
            return Err(bad("tracking.depth_noise.z0_m", noise.z0_m, "must be finite"));
        }
        positive("tracking.loss_jump_factor", self.tracking.loss_jump_factor)?;
        unit("tracking.loss_ema_alpha", self.tracking.loss_ema_alpha)?;
        positive("tracking.max_step_m", self.tracking.max_step_m)?;
        positive("tracking.max_step_deg", self.tracking.max_step_deg)?;
        unit("tracking.min_valid_depth_fraction", self.tracking.min_valid_depth_fraction)?;
        for (key, v) in [
            ("tracking.photometric_weight", self.tracking.photometric_weight),
            ("tracking.motion_prior_m", self.tracking.motion_prior_m),
            ("tracking.motion_prior_rad", self.tracking.motion_prior_rad),
            ("tracking.frame_to_frame_weight", self.tracking.frame_to_frame_weight),
            ("tracking.lr_rot", self.tracking.lr_rot),
            ("tracking.lr_trans", self.tracking.lr_trans),
            ("mapping.lr_rot", self.mapping.lr_rot),
            ("mapping.lr_trans", self.mapping.lr_trans),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(bad(key, v, "must be >= 0 and finite"));
            }
        }
        if self.mapping.rays == 0 {
            return Err(bad("mapping.rays", 0, "must be at least 1"));
        }
        if self.mapping.every_frames == 0 {
            return Err(bad("mapping.every_frames", 0, "must be at least 1"));
        }
        if self.mapping.depth_filter_radius_px > MAX_DEPTH_FILTER_RADIUS_PX {
            return Err(bad(
                "mapping.depth_filter_radius_px",
                self.mapping.depth_filter_radius_px,
                &format!("must be at most {MAX_DEPTH_FILTER_RADIUS_PX}"),
            ));
        }
        positive("mapping.depth_filter_range_sigmas", self.mapping.depth_filter_range_sigmas)?;
        if self.mapping.window == 0 {
            return Err(bad("mapping.window", 0, "must be at least 1"));
        }
        unit("mapping.global_fraction", self.mapping.global_fraction)?;
        unit("mapping.rho", self.mapping.rho)?;
        unit("mapping.loss_ema_alpha", self.mapping.loss_ema_alpha)?;
        self.keyframes.validate()?;
        positive("mesh.voxel_m", self.mesh.voxel_m)?;
        if !self.mesh.depth_margin_m.is_finite() {
            return Err(bad("mesh.depth_margin_m", self.mesh.depth_margin_m, "must be finite"));
        }
        let off_or_positive = |key: &str, v: f64| -> Result<(), SlamError> {
            if v >= 0.0 && v.is_finite() { Ok(()) } else { Err(bad(key, v, "must be 0 (off) or positive and finite")) }
        };
        off_or_positive("mesh.surface_voxel_m", self.mesh.surface_voxel_m)?;
        off_or_positive("mesh.free_voxel_m", self.mesh.free_voxel_m)?;
        off_or_positive("mesh.min_component_area_m2", self.mesh.min_component_area_m2)
    }
}

fn describe_sources(preset: Option<&str>, overrides: &[String]) -> String {
    let mut parts: Vec<String> = preset.map(str::to_string).into_iter().collect();
    parts.extend(overrides.iter().map(|o| format!("--set {o}")));
    if parts.is_empty() { "default config".into() } else { parts.join(" + ") }
}

/// The defaults as a TOML table: every valid key, for the unknown-key check.
fn default_table() -> Result<toml::Table, SlamError> {
    toml::Table::try_from(SlamConfig::default())
        .map_err(|e| SlamError::Config { source_name: "default config".into(), msg: e.to_string() })
}

/// Fails on the first key of `user` that `known` lacks, descending where both hold tables.
fn check_known_keys(user: &toml::Table, known: &toml::Table, prefix: &str, source_name: &str) -> Result<(), SlamError> {
    for (key, value) in user {
        let dotted = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
        match known.get(key) {
            None => {
                return Err(SlamError::UnknownKey {
                    source_name: source_name.into(),
                    key: dotted,
                    known: known.keys().cloned().collect::<Vec<_>>().join(", "),
                });
            }
            Some(toml::Value::Table(known_sub)) => {
                if let toml::Value::Table(user_sub) = value {
                    check_known_keys(user_sub, known_sub, &dotted, source_name)?;
                }
            }
            Some(_) => {}
        }
    }
    Ok(())
}

/// Recursive merge: tables merge key by key, anything else replaces.
fn merge_into(dst: &mut toml::Table, src: toml::Table) {
    for (key, value) in src {
        match (dst.get_mut(&key), value) {
            (Some(toml::Value::Table(d)), toml::Value::Table(s)) => merge_into(d, s),
            (_, v) => {
                let _ = dst.insert(key, v);
            }
        }
    }
}

/// `a.b.c=VALUE` into its key path and a TOML value (a bare word that is not TOML is a string).
fn parse_override(ov: &str, source_name: &str) -> Result<(Vec<String>, toml::Value), SlamError> {
    let Some((key, raw)) = ov.split_once('=') else {
        return Err(SlamError::Config { source_name: source_name.into(), msg: "expected KEY=VALUE".into() });
    };
    let path: Vec<String> = key.trim().split('.').map(|s| s.trim().to_string()).collect();
    if path.iter().any(|p| p.is_empty()) {
        return Err(SlamError::Config { source_name: source_name.into(), msg: format!("bad key `{key}`") });
    }
    let raw = raw.trim();
    let value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").unwrap_or(toml::Value::String(raw.into())),
        Err(_) => toml::Value::String(raw.into()),
    };
    Ok((path, value))
}

/// A one-entry nested table for key path `path`.
fn nest(path: &[String], value: toml::Value) -> toml::Table {
    let mut value = value;
    for key in path.iter().skip(1).rev() {
        let mut t = toml::Table::new();
        let _ = t.insert(key.clone(), value);
        value = toml::Value::Table(t);
    }
    let mut root = toml::Table::new();
    if let Some(first) = path.first() {
        let _ = root.insert(first.clone(), value);
    }
    root
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers_settings_except_the_speed_schedule() {
        let c = SlamConfig::default();
        assert_eq!(c.render.trunc_m, 0.1);
        assert_eq!(c.render.samples_per_ray, 64);
        assert_eq!(c.render.depth_max_m, 10.0);
        assert_eq!((c.field.levels, c.field.log2_table_size, c.field.finest_cell_m), (16, 18, 0.02));
        assert_eq!((c.tracking.rays, c.tracking.iters, c.tracking.border_px), (1024, 10, 20));
        assert_eq!((c.mapping.rays, c.mapping.window), (2048, 20));
        // The speed defaults differ from the paper's; the `paper` preset restores them.
        assert_eq!(
            (c.tracking.method, c.mapping.every_frames, c.mapping.first_frame_iters, c.render.colour_min_weight),
            (TrackingMethod::GaussNewton, 4, 70, 1e-3)
        );
        let paper = load_preset(Some("paper"), &[]).unwrap();
        assert_eq!(
            (
                paper.tracking.method,
                paper.mapping.every_frames,
                paper.mapping.first_frame_iters,
                paper.render.colour_min_weight
            ),
            (TrackingMethod::Adam, 1, 500, 0.0)
        );
        assert_eq!((c.mapping.global_fraction, c.mapping.rho), (0.1, 0.1));
        assert_eq!(
            (c.keyframes.overlap_threshold, c.keyframes.ray_fraction, c.keyframes.max_rays),
            (0.8, 0.05, 76_800)
        );
        assert_eq!((c.tracking.lr_rot, c.tracking.lr_trans), (0.005, 0.005));
        assert_eq!(c.scene.bounds, SceneBounds::Auto);
        assert_eq!(c.scene.min_side_m, 7.0);
        assert_eq!((c.scene.auto_center, c.scene.auto_depth_quantile), (AutoCenter::Camera, 0.99));
        c.validate().unwrap();
    }

    #[test]
    fn resolved_config_round_trips_through_toml() {
        let mut c = SlamConfig::default();
        c.scene.bounds = SceneBounds::Fixed { min: [-1.0, -2.0, -3.0], max: [1.0, 2.0, 3.5] };
        c.seed = 7;
        let text = c.to_toml_string().unwrap();
        let back = SlamConfig::from_toml_str(&text, "round trip").unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn overrides_apply_in_order_and_parse_types() {
        let ov = [
            "tracking.iters=15".to_string(),
            "mapping.hba=false".into(),
            "render.trunc_m=0.05".into(),
            "tracking.iters=12".into(),
            "scene.bounds={ min = [0, 0, 0], max = [1, 2, 3] }".into(),
            "scene.min_side_m=8".into(),
        ];
        let c = SlamConfig::load(None, &ov).unwrap();
        assert_eq!(c.tracking.iters, 12);
        assert!(!c.mapping.hba);
        assert_eq!(c.render.trunc_m, 0.05);
        assert_eq!(c.scene.min_side_m, 8.0);
        assert_eq!(c.scene.bounds, SceneBounds::Fixed { min: [0.0; 3], max: [1.0, 2.0, 3.0] });
        let auto = SlamConfig::load(None, &["scene.bounds=auto".to_string()]).unwrap();
        assert_eq!(auto.scene.bounds, SceneBounds::Auto);
    }

    #[test]
    fn unknown_override_key_is_named() {
        let err = SlamConfig::load(None, &["tracking.iterz=3".to_string()]).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("tracking.iterz") && msg.contains("iters"), "{msg}");
        let err = SlamConfig::load(None, &["trackin.iters=3".to_string()]).unwrap_err();
        assert!(err.to_string().contains("trackin"), "{err}");
    }

    #[test]
    fn bad_values_are_rejected() {
        for ov in [
            "mapping.rho=1.5",
            "tracking.rays=0",
            "tracking.loss_rays=0",
            "tracking.rolling_shutter_readout=1.5",
            "tracking.rolling_shutter_readout=-0.1",
            "mapping.depth_filter_radius_px=9",
            "mapping.depth_filter_radius_px=-1",
            "mapping.depth_filter_range_sigmas=0",
            "mapping.depth_filter_range_sigmas=nan",
            "tracking.photometric_weight=-1",
            "tracking.photometric_weight=nan",
            "mesh.min_component_area_m2=-0.1",
            "mesh.min_component_area_m2=nan",
            "mesh.free_voxel_m=-0.1",
            "mesh.free_voxel_m=inf",
            "tracking.motion_prior_m=-0.01",
            "tracking.motion_prior_rad=inf",
            "scene.bounds=cube",
            "scene.auto_depth_quantile=0",
            "scene.auto_depth_quantile=1.01",
            "scene.auto_depth_quantile=nan",
            "scene.auto_center=middle",
            "render.trunc_m=-1",
            "field.levels=0",
            "noequals",
        ] {
            assert!(SlamConfig::load(None, &[ov.to_string()]).is_err(), "{ov} accepted");
        }
        let err = SlamConfig::load(None, &["tracking.iters=\"ten\"".to_string()]).unwrap_err();
        assert!(err.to_string().contains("--set tracking.iters"), "{err}");
    }
}

/// The presets of `configs/`, built into the binary so it works outside the source tree.
pub const BUILTIN_PRESETS: [(&str, &str); 6] = [
    ("replica", include_str!("../../../configs/replica.toml")),
    ("scannet", include_str!("../../../configs/scannet.toml")),
    ("tum", include_str!("../../../configs/tum.toml")),
    ("7scenes", include_str!("../../../configs/7scenes.toml")),
    ("fast", include_str!("../../../configs/fast.toml")),
    ("paper", include_str!("../../../configs/paper.toml")),
];

/// The built-in preset called `name`, if any.
pub fn builtin_preset(name: &str) -> Option<&'static str> {
    BUILTIN_PRESETS.iter().find(|(n, _)| *n == name).map(|(_, text)| *text)
}

/// Defaults, then `preset` (a TOML file, else the name of a built-in preset), then `overrides`
/// (`KEY=VALUE`); the result is validated.
pub fn load_preset(preset: Option<&str>, overrides: &[String]) -> Result<SlamConfig, SlamError> {
    let Some(preset) = preset else {
        return SlamConfig::load(None, overrides);
    };
    let path = Path::new(preset);
    if path.is_file() {
        return SlamConfig::load(Some(path), overrides);
    }
    match builtin_preset(preset) {
        Some(text) => SlamConfig::load_text(Some((&format!("preset {preset}"), text)), overrides),
        None => Err(SlamError::Config {
            source_name: preset.to_string(),
            msg: format!(
                "neither a file nor a built-in preset ({})",
                BUILTIN_PRESETS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")
            ),
        }),
    }
}

#[cfg(test)]
mod builtin_preset_tests {
    use super::*;

    #[test]
    fn presets_load_by_name_or_file_and_unknown_names_say_what_exists() {
        let tum = load_preset(Some("tum"), &["tracking.iters=3".into()]).unwrap();
        assert_eq!(tum.tracking.iters, 3);
        let e = load_preset(Some("nope"), &[]).unwrap_err().to_string();
        assert!(e.contains("nope") && e.contains("replica") && e.contains("fast"), "{e}");
        let dir = s3slam_io::testdata::ScratchDir::new("preset");
        let path = dir.join("preset.toml");
        std::fs::write(&path, "[mapping]\niters = 4\n").unwrap();
        assert_eq!(load_preset(path.to_str(), &[]).unwrap().mapping.iters, 4);
        assert_eq!(load_preset(None, &[]).unwrap(), SlamConfig::default());
    }

    #[test]
    fn every_builtin_preset_loads_and_scannet_overrides_samples() {
        for (name, text) in BUILTIN_PRESETS {
            let cfg = SlamConfig::load_text(Some((name, text)), &[]);
            assert!(cfg.is_ok(), "{name}: {:?}", cfg.err());
        }
        let scannet = SlamConfig::load_text(builtin_preset("scannet").map(|t| ("scannet", t)), &[]).unwrap_or_default();
        assert_eq!(scannet.render.samples_per_ray, 128);
        assert!(builtin_preset("nope").is_none());
        let err = SlamConfig::load_text(Some(("inline", "[tracking]\nitres = 3\n")), &[]);
        assert!(matches!(err, Err(SlamError::UnknownKey { .. })));
    }
}

//! The configuration reference (DESIGN §3: typed config, paper defaults, presets that only override):
//! one description and unit per dotted key of [`SlamConfig`], and the Markdown page `docs/CONFIG.md`
//! rendered from them together with the serialised defaults and the built-in presets. Tests hold the
//! table and the structs to the same key set, and the committed page to the generated text, so the
//! reference cannot drift from the code.

use crate::SlamError;
use crate::config::{BUILTIN_PRESETS, SlamConfig};
use std::fmt::Write as _;

/// The documentation of one config key.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KeyDoc {
    /// Dotted key, as `--set` takes it (`tracking.iters`).
    pub key: &'static str,
    /// Unit of the value (`m`, `deg`, `px`, `tr` for multiples of the truncation); empty when none.
    pub unit: &'static str,
    /// What the value controls, in one or two sentences.
    pub description: &'static str,
}

const fn doc(key: &'static str, unit: &'static str, description: &'static str) -> KeyDoc {
    KeyDoc { key, unit, description }
}

/// One table of the config file: its dotted prefix (empty for the top level) and a heading.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SectionDoc {
    /// Dotted table name (`render.loss_weights`), empty for top-level keys.
    pub prefix: &'static str,
    /// What the table configures, and where DESIGN / the paper define it.
    pub title: &'static str,
}

/// Every table of [`SlamConfig`], in the order of the reference.
pub const SECTION_DOCS: &[SectionDoc] = &[
    SectionDoc { prefix: "", title: "Top level" },
    SectionDoc { prefix: "scene", title: "Scene box (DESIGN §4.1)" },
    SectionDoc {
        prefix: "field",
        title: "Neural field: sparse tri-plane encodings, decoders and their Adam (DESIGN §4.2, §4.3, §4.6; paper §3)",
    },
    SectionDoc {
        prefix: "render", title: "Ray sampling, volume rendering and depth validity (DESIGN §4.4; paper §4)"
    },
    SectionDoc { prefix: "render.loss_weights", title: "Loss weights λ of paper eq. (5) (DESIGN §4.5)" },
    SectionDoc { prefix: "tracking", title: "Camera tracking and failure flags (DESIGN §4.7; paper §5.1)" },
    SectionDoc {
        prefix: "mapping",
        title: "Hierarchical bundle adjustment and first-frame mapping (DESIGN §4.9; paper §5.3)",
    },
    SectionDoc { prefix: "keyframes", title: "Keyframe selection and storage (DESIGN §4.8; paper §5.2)" },
    SectionDoc { prefix: "mesh", title: "Mesh extraction at the end of a run (DESIGN §4.10)" },
    SectionDoc { prefix: "run", title: "Which frames to process, and in which mode" },
];

/// Every key of [`SlamConfig`], in the order of the reference (struct order within each table).
pub const KEY_DOCS: &[KeyDoc] = &[
    doc(
        "seed",
        "",
        "Seed of the one random generator passed down the pipeline: ray and pixel sampling, table initialisation, stored keyframe rays. The same seed gives the same run on any thread count.",
    ),
    // [scene]
    doc(
        "scene.bounds",
        "m",
        "Box the tri-plane covers, in world coordinates. `\"auto\"`: a cube centred on the first frame's back-projected depth points, side max(2 × farthest valid depth of that frame, `scene.min_side_m`). Or a fixed box `{ min = [x, y, z], max = [x, y, z] }`. Points outside the box get no features and no loss.",
    ),
    doc(
        "scene.min_side_m",
        "m",
        "Smallest side of the `auto` cube. Hashing makes a large box cheap, so the default is generous: a 12 m cube centred on the first view holds a typical room or apartment floor.",
    ),
    // [field]
    doc(
        "field.levels",
        "",
        "Number of resolution levels L of each tri-plane encoding (output width L × 3 planes × F features).",
    ),
    doc("field.features_per_level", "", "Features F stored per grid vertex of each plane."),
    doc(
        "field.log2_table_size",
        "",
        "log2 of the per-plane table length T. A level with N² ≤ 2^T vertices is stored densely, a finer one is hashed. Raise it (e.g. 20) for a dense tri-plane; each +1 doubles the table of every level that stays hashed.",
    ),
    doc("field.base_resolution", "", "Vertices per side of the coarsest level, N_min."),
    doc(
        "field.finest_cell_m",
        "m",
        "Cell size of the finest level: N_max = box side / finest cell. Level resolutions grow geometrically from N_min to N_max.",
    ),
    doc("field.init_scale", "", "Table features start uniform in ± this value (from the seeded generator)."),
    doc("field.lr_decoder", "", "Adam learning rate of the SDF and colour MLPs."),
    doc(
        "field.lr_encoding",
        "",
        "Adam learning rate of the two encodings' tables (lazy Adam: only touched entries step).",
    ),
    doc("field.beta1", "", "Adam β₁ of all field parameters."),
    doc("field.beta2", "", "Adam β₂ of all field parameters."),
    doc("field.eps_encoding", "", "Adam ε of the tables."),
    doc("field.eps_decoder", "", "Adam ε of the decoders (PyTorch's usual 1e-8 is an alternative)."),
    // [render]
    doc(
        "render.samples_per_ray",
        "",
        "Samples M per ray: ⌈2M/3⌉ in the depth band, the rest uniform in [near, far]. The paper uses 64, and 128 on ScanNet.",
    ),
    doc(
        "render.trunc_m",
        "m",
        "SDF truncation tr. The SDF decoder outputs distance in units of tr; the SDF and free-space losses use it.",
    ),
    doc(
        "render.beta_m",
        "m",
        "Rendering bandwidth β in w = σ(s·tr/β)·σ(−s·tr/β). Default tr² (Co-SLAM's effective value); the paper's literal formula is β = tr = 0.1.",
    ),
    doc(
        "render.band_half_width_tr",
        "tr",
        "Half-width of the depth-guided sample band around the measured depth D: [D − k·tr, D + k·tr].",
    ),
    doc("render.near_m", "m", "Start of the uniform samples along camera z."),
    doc("render.far_m", "m", "End of the uniform samples along camera z (also the range of rays without valid depth)."),
    doc(
        "render.clip_uniform_to_depth",
        "",
        "For rays with valid depth, end the uniform samples at the far edge of the depth band instead of `far_m`, so they supervise free space. On by default (with λ_fs = 1000; the paper samples to `far_m`): see ARCHITECTURE.md, \"Free-space supervision\".",
    ),
    doc(
        "render.depth_max_m",
        "m",
        "Depths at or beyond this (and 0, NaN, negative) are invalid: such rays get only the colour loss. Lower it to ignore far, noisy sensor depth.",
    ),
    doc(
        "render.first_surface_cut",
        "",
        "Zero the weights of samples beyond the first SDF sign change plus tr, so surfaces behind the first one do not render.",
    ),
    doc(
        "render.chunk_rays",
        "",
        "Rays per work chunk of the fused kernel (sampling → field → render → loss → backward in cache). A speed setting: each chunk draws its samples from its own random stream, so changing it changes the samples drawn, not the method.",
    ),
    doc(
        "render.parallel_groups",
        "",
        "Fixed number of parallel work groups, each with its own field-gradient accumulator (4 bytes per field parameter each). Results do not depend on the thread count; changing this changes only the summation order. Raise it on machines with many cores.",
    ),
    // [render.loss_weights]
    doc(
        "render.loss_weights.color",
        "",
        "λ_c, weight of the colour loss (mean squared error over all rays, colours in [0, 1]).",
    ),
    doc(
        "render.loss_weights.depth",
        "",
        "λ_d, weight of the rendered-depth loss (squared metres, rays with valid depth).",
    ),
    doc("render.loss_weights.sdf", "", "λ_sdf, weight of the SDF loss inside the truncation band (squared metres)."),
    doc(
        "render.loss_weights.free_space",
        "",
        "λ_fs, weight of the free-space loss in front of the band (squared metres). Default 1000, not the paper's 10, which leaves floaters in front of surfaces (ARCHITECTURE.md, \"Free-space supervision\").",
    ),
    // [tracking]
    doc(
        "tracking.iters",
        "",
        "Pose-optimisation iterations per frame; the pose with the lowest loss is kept. The paper uses 10 (Replica, TUM, 7-Scenes) and 15 (ScanNet).",
    ),
    doc("tracking.rays", "", "Random pixels sampled per tracking iteration."),
    doc("tracking.border_px", "px", "Pixels excluded at every image side when sampling (dark, distorted borders)."),
    doc("tracking.lr_rot", "", "Adam learning rate of the rotation part of the se(3) pose increment."),
    doc("tracking.lr_trans", "", "Adam learning rate of the translation part of the se(3) pose increment."),
    doc(
        "tracking.constant_velocity",
        "",
        "Start each frame from the constant-velocity prediction T_{t−1}·(T_{t−2}⁻¹·T_{t−1}) (true) or from the previous pose (false).",
    ),
    doc(
        "tracking.loss_jump_factor",
        "",
        "A frame whose best loss exceeds this multiple of the running mean of earlier best losses is flagged `LossJump` in metrics.json.",
    ),
    doc(
        "tracking.loss_ema_alpha",
        "",
        "Weight of the newest frame in that running mean (an exponential moving average).",
    ),
    doc("tracking.max_step_m", "m", "A frame-to-frame translation above this is flagged `TrajectoryJump`."),
    doc("tracking.max_step_deg", "deg", "A frame-to-frame rotation above this is flagged `TrajectoryJump`."),
    doc(
        "tracking.min_valid_depth_fraction",
        "",
        "A frame with a smaller fraction of valid depth pixels keeps its predicted pose and is not mapped (flag `NoDepth`); leading frames like that are skipped before the map starts.",
    ),
    doc(
        "tracking.skip_mapping_on_failure",
        "",
        "Do not map (no keyframe, no HBA) a frame flagged as a tracking failure. Off: on the sequences tried, skipping let one failure cascade.",
    ),
    // [mapping]
    doc(
        "mapping.iters",
        "",
        "Hierarchical BA iterations after every tracked frame (the paper uses the tracking count).",
    ),
    doc("mapping.rays", "", "Rays per BA iteration."),
    doc(
        "mapping.first_frame_iters",
        "",
        "Mapping iterations on the first frame before tracking starts. Its pose is the ground truth when the dataset has one, else identity.",
    ),
    doc("mapping.window", "", "Newest keyframes in the local BA window (the current frame is added)."),
    doc(
        "mapping.global_fraction",
        "",
        "Fraction of each batch drawn uniformly from the stored rays of all keyframes; the rest come from the window.",
    ),
    doc("mapping.rho", "", "Floor ρ of the loss-weighted window shares: share_k = (1 − ρ)·ℓ_k / Σℓ + ρ / |W|."),
    doc(
        "mapping.hba",
        "",
        "Hierarchical, loss-weighted sampling (true) or uniform keyframe sampling (false: the paper's ablation).",
    ),
    doc(
        "mapping.optimize_keyframe_poses",
        "",
        "Optimise the window keyframes' poses in BA (the first keyframe stays fixed as the gauge).",
    ),
    doc("mapping.optimize_current_pose", "", "Optimise the current frame's pose in BA."),
    doc("mapping.lr_rot", "", "Adam learning rate of pose rotations in BA."),
    doc("mapping.lr_trans", "", "Adam learning rate of pose translations in BA."),
    doc(
        "mapping.loss_ema_alpha",
        "",
        "Weight of the newest per-ray loss in a keyframe's running loss ℓ_k (started from its best tracking loss).",
    ),
    // [keyframes]
    doc(
        "keyframes.overlap_threshold",
        "",
        "A frame whose reprojected pixels land inside the last keyframe (in front of it) less often than this fraction becomes a keyframe.",
    ),
    doc("keyframes.overlap_stride_px", "px", "Grid step of the pixel subsample used for that overlap test."),
    doc(
        "keyframes.ray_fraction",
        "",
        "Fraction of each keyframe's pixels kept as rays (pixel, colour, depth) for BA; bounds memory.",
    ),
    doc(
        "keyframes.turn_back",
        "",
        "Turn-back keyframes (not in the paper): also make a keyframe when the camera turns away from surface no keyframe covers, which the overlap rule misses when the view swings out and back. `false` keeps the paper's rule alone.",
    ),
    doc(
        "keyframes.turn_back_min_unseen",
        "",
        "The turn-back rule fires once the share of a view that lies outside every keyframe has peaked at this or more since the last keyframe and fallen to `overlap_threshold` times that peak.",
    ),
    // [mesh]
    doc(
        "mesh.voxel_m",
        "m",
        "Marching-cubes cell size. `s3slam mesh --voxel` re-meshes a finished run at another size.",
    ),
    doc(
        "mesh.depth_margin_m",
        "m",
        "A cell counts as observed only if no deeper than what a keyframe measured there plus this margin (NICE-SLAM's mesher rule). Negative: frustum test only. Off: it lowered Completion on the demo (ARCHITECTURE.md); 0.1 is the value to try against floaters behind surfaces.",
    ),
    doc(
        "mesh.free_space_carving",
        "",
        "Drop mesh faces with a vertex that a keyframe's depth saw through: closer to that keyframe than the nearest depth measured in its 8×8-pixel block minus `render.trunc_m` (where the free-space loss starts), in blocks without holes. Removes floaters in observed empty space (ARCHITECTURE.md). Runs saved before keyframe depth minima were recorded are meshed without it.",
    ),
    // [run]
    doc(
        "run.gt_poses",
        "",
        "Keep every pose at ground truth and only map (`s3slam run --gt-poses`): separates mapping problems from tracking problems.",
    ),
    doc("run.start_frame", "", "Index of the first frame of the sequence to process."),
    doc("run.max_frames", "", "Number of frames to process, 0 for all (`s3slam run --max-frames`)."),
    doc(
        "run.checkpoint_every_keyframes",
        "",
        "Write the resume state every this many new keyframes, so that a crash loses at most that much work (`s3slam run --resume` continues from the last one); 0 turns periodic checkpoints off. A requested stop (Ctrl-C) always writes one.",
    ),
];

/// Keys whose TOML type is not what their default shows.
const TYPE_OVERRIDES: &[(&str, &str)] = &[("scene.bounds", "`\"auto\"` or table")];

/// The description of `key`, if the table has one.
pub fn key_doc(key: &str) -> Option<&'static KeyDoc> {
    KEY_DOCS.iter().find(|d| d.key == key)
}

/// The leaf keys of `table` with their values, dotted, descending only where `shape` (the default
/// config) has a table: a preset's `scene.bounds = { min, max }` stays one value.
pub fn flatten(table: &toml::Table, shape: &toml::Table) -> Vec<(String, toml::Value)> {
    fn walk(prefix: &str, t: &toml::Table, shape: &toml::Table, out: &mut Vec<(String, toml::Value)>) {
        for (key, value) in t {
            let dotted = if prefix.is_empty() { key.clone() } else { format!("{prefix}.{key}") };
            match (value, shape.get(key)) {
                (toml::Value::Table(sub), Some(toml::Value::Table(sub_shape))) => walk(&dotted, sub, sub_shape, out),
                _ => out.push((dotted, value.clone())),
            }
        }
    }
    let mut out = Vec::new();
    walk("", table, shape, &mut out);
    out
}

/// The default config as a TOML table, parsed back from its text form (so floats read as written:
/// an f32 `1e-15` stays `1e-15`, not its f64 widening).
pub fn default_table() -> Result<toml::Table, SlamError> {
    let text = SlamConfig::default().to_toml_string()?;
    toml::from_str(&text).map_err(|e| SlamError::Config { source_name: "default config".into(), msg: e.to_string() })
}

/// A value as it would be written in a config file, with small floats in exponent form.
fn format_value(value: &toml::Value) -> String {
    match value {
        toml::Value::Float(f) if *f != 0.0 && f.abs() < 1e-3 => format!("{f:e}"),
        toml::Value::Float(f) if f.fract() == 0.0 && f.abs() < 1e15 => format!("{f:.1}"),
        toml::Value::Float(f) => format!("{f}"),
        toml::Value::Table(t) => {
            let items: Vec<String> = t.iter().map(|(k, v)| format!("{k} = {}", format_value(v))).collect();
            format!("{{ {} }}", items.join(", "))
        }
        toml::Value::Array(a) => {
            let items: Vec<String> = a.iter().map(format_value).collect();
            format!("[{}]", items.join(", "))
        }
        other => other.to_string(),
    }
}

fn type_name(key: &str, value: &toml::Value) -> &'static str {
    if let Some((_, ty)) = TYPE_OVERRIDES.iter().find(|(k, _)| *k == key) {
        return ty;
    }
    match value {
        toml::Value::Integer(_) => "integer",
        toml::Value::Float(_) => "float",
        toml::Value::Boolean(_) => "bool",
        toml::Value::String(_) => "string",
        toml::Value::Array(_) => "array",
        toml::Value::Table(_) => "table",
        toml::Value::Datetime(_) => "datetime",
    }
}

/// The dotted table a key belongs to (`render.loss_weights` for `render.loss_weights.sdf`).
fn parent(key: &str) -> &str {
    key.rsplit_once('.').map_or("", |(p, _)| p)
}

/// The leading `#` comment block of a preset file, as one line.
fn preset_summary(text: &str) -> String {
    let lines: Vec<&str> =
        text.lines().map_while(|l| l.trim_start().strip_prefix('#')).map(str::trim).filter(|l| !l.is_empty()).collect();
    lines.join(" ")
}

/// Every built-in preset with its overrides as `(name, summary, [(dotted key, value)])`.
fn preset_overrides(shape: &toml::Table) -> Result<Vec<(&'static str, String, Vec<(String, toml::Value)>)>, SlamError> {
    BUILTIN_PRESETS
        .iter()
        .map(|(name, text)| {
            let table: toml::Table = toml::from_str(text)
                .map_err(|e| SlamError::Config { source_name: format!("preset {name}"), msg: e.to_string() })?;
            Ok((*name, preset_summary(text), flatten(&table, shape)))
        })
        .collect()
}

/// The Markdown reference of every config key: type, default, the built-in presets' values, unit
/// and description (the text of `docs/CONFIG.md`; `s3slam config --reference` prints it).
pub fn config_reference_markdown() -> Result<String, SlamError> {
    let shape = default_table()?;
    let defaults = flatten(&shape, &shape);
    let presets = preset_overrides(&shape)?;
    let mut md = String::new();
    // Writing to a String cannot fail; the results are ignored below for that reason.
    let _ = writeln!(md, "# Configuration reference\n");
    let _ = writeln!(
        md,
        "<!-- Generated from the config structs by `s3slam config --reference > docs/CONFIG.md` \
         (or `S3SLAM_BLESS=1 cargo test --release -p s3slam-slam config_doc`). Do not edit by hand: \
         a test fails when this file and the code disagree. -->\n"
    );
    let _ = writeln!(
        md,
        "A run's configuration is resolved in three steps: the defaults in code (the paper's settings), then \
         one preset (`--config NAME` for a built-in preset below, or `--config FILE.toml`), then every \
         `--set KEY=VALUE` in order. Without `--config`, `s3slam run` applies the preset of the detected \
         dataset format; `s3slam demo` uses `fast` unless `--paper` is given. A preset or `--set` with a key \
         that does not exist is an error that lists the valid keys. The resolved config is written to \
         `config.toml` in every run folder; `s3slam config [--config NAME] [--set KEY=VALUE]...` prints it \
         without running anything.\n"
    );
    let _ = writeln!(md, "Units: `m` metres, `deg` degrees, `px` pixels, `tr` multiples of `render.trunc_m`.\n");
    let _ = writeln!(md, "## Built-in presets\n");
    let _ = writeln!(md, "| preset | overrides | purpose |");
    let _ = writeln!(md, "|---|---|---|");
    for (name, summary, overrides) in &presets {
        let list: Vec<String> = overrides.iter().map(|(k, v)| format!("`{k} = {}`", format_value(v))).collect();
        let _ = writeln!(md, "| `{name}` | {} | {} |", list.join(", "), escape_cell(summary));
    }
    for section in SECTION_DOCS {
        let keys: Vec<&KeyDoc> = KEY_DOCS.iter().filter(|d| parent(d.key) == section.prefix).collect();
        if section.prefix.is_empty() {
            let _ = writeln!(md, "\n## {}\n", section.title);
        } else {
            let _ = writeln!(md, "\n## `[{}]` {}\n", section.prefix, section.title);
        }
        let _ = writeln!(md, "| key | type | default | presets | unit | description |");
        let _ = writeln!(md, "|---|---|---|---|---|---|");
        for d in keys {
            let value = defaults.iter().find(|(k, _)| k == d.key).map(|(_, v)| v).ok_or_else(|| SlamError::Config {
                source_name: "config reference".into(),
                msg: format!("documented key `{}` is not in the config structs", d.key),
            })?;
            let in_presets: Vec<String> = presets
                .iter()
                .filter_map(|(name, _, ov)| {
                    ov.iter().find(|(k, _)| k == d.key).map(|(_, v)| format!("{name}: `{}`", format_value(v)))
                })
                .collect();
            let _ = writeln!(
                md,
                "| `{}` | {} | `{}` | {} | {} | {} |",
                d.key,
                type_name(d.key, value),
                escape_cell(&format_value(value)),
                if in_presets.is_empty() { "".to_string() } else { in_presets.join(", ") },
                d.unit,
                escape_cell(d.description)
            );
        }
    }
    Ok(md)
}

/// Escapes the one character that would end a Markdown table cell.
fn escape_cell(text: &str) -> String {
    text.replace('|', "\\|")
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    fn documented() -> BTreeSet<&'static str> {
        KEY_DOCS.iter().map(|d| d.key).collect()
    }

    #[test]
    fn every_config_key_is_documented_and_every_documented_key_exists() {
        let shape = default_table().unwrap();
        let actual: BTreeSet<String> = flatten(&shape, &shape).into_iter().map(|(k, _)| k).collect();
        let docs: BTreeSet<String> = documented().into_iter().map(str::to_string).collect();
        let missing: Vec<&String> = actual.difference(&docs).collect();
        let stale: Vec<&String> = docs.difference(&actual).collect();
        assert!(missing.is_empty(), "config keys without a description in config_doc::KEY_DOCS: {missing:?}");
        assert!(stale.is_empty(), "KEY_DOCS describes keys the config does not have: {stale:?}");
        assert_eq!(KEY_DOCS.len(), docs.len(), "a key is described twice");
        for d in KEY_DOCS {
            assert!(!d.description.trim().is_empty(), "{} has an empty description", d.key);
            assert!(SECTION_DOCS.iter().any(|s| s.prefix == parent(d.key)), "{}: no section for its table", d.key);
        }
        for s in SECTION_DOCS {
            assert!(KEY_DOCS.iter().any(|d| parent(d.key) == s.prefix), "section `{}` has no keys", s.prefix);
        }
        for (key, _) in TYPE_OVERRIDES {
            assert!(actual.contains(*key), "type override for unknown key {key}");
        }
    }

    #[test]
    fn flatten_descends_only_into_config_tables() {
        let shape = default_table().unwrap();
        let preset: toml::Table = toml::from_str(
            "seed = 3\n[scene]\nbounds = { min = [0, 0, 0], max = [1, 2, 3] }\n[render.loss_weights]\nsdf = 5.0\n",
        )
        .unwrap();
        let flat = flatten(&preset, &shape);
        let keys: Vec<&str> = flat.iter().map(|(k, _)| k.as_str()).collect();
        assert_eq!(keys, ["render.loss_weights.sdf", "scene.bounds", "seed"]);
        assert!(matches!(flat[1].1, toml::Value::Table(_)));
    }

    #[test]
    fn values_are_written_as_a_config_file_would_hold_them() {
        assert_eq!(format_value(&toml::Value::Float(1e-15)), "1e-15");
        assert_eq!(format_value(&toml::Value::Float(0.0001)), "1e-4");
        assert_eq!(format_value(&toml::Value::Float(12.0)), "12.0");
        assert_eq!(format_value(&toml::Value::Float(0.0)), "0.0");
        assert_eq!(format_value(&toml::Value::Float(0.005)), "0.005");
        assert_eq!(format_value(&toml::Value::Integer(1024)), "1024");
        assert_eq!(format_value(&toml::Value::String("auto".into())), "\"auto\"");
        // What the reference prints must parse back to the same value.
        for v in [1e-15, 1e-4, 0.005, 12.0, 10000.0, -1.0] {
            let back: toml::Table = toml::from_str(&format!("v = {}", format_value(&toml::Value::Float(v)))).unwrap();
            assert_eq!(back["v"].as_float(), Some(v));
        }
    }

    #[test]
    fn reference_shows_defaults_and_preset_values() {
        let md = config_reference_markdown().unwrap();
        assert!(md.contains("| `render.samples_per_ray` | integer | `64` | scannet: `128`, fast: `32` |"), "{md}");
        assert!(md.contains("| `scene.bounds` | `\"auto\"` or table | `\"auto\"` |"));
        assert!(md.contains("| `field.eps_encoding` | float | `1e-15` |"));
        for d in KEY_DOCS {
            assert!(md.contains(&format!("| `{}` |", d.key)), "{} missing from the reference", d.key);
        }
        for (name, _) in BUILTIN_PRESETS {
            assert!(md.contains(&format!("| `{name}` |")), "preset {name} missing");
        }
    }

    /// `docs/CONFIG.md` must be the generated text; `S3SLAM_BLESS=1` rewrites it.
    #[test]
    fn docs_config_md_is_up_to_date() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/CONFIG.md");
        let generated = config_reference_markdown().unwrap();
        if std::env::var_os("S3SLAM_BLESS").is_some() {
            std::fs::write(&path, &generated).unwrap();
            return;
        }
        let committed = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            committed == generated,
            "{} is out of date with the config structs. Regenerate it with\n  \
             S3SLAM_BLESS=1 cargo test --release -p s3slam-slam config_doc\nor\n  \
             cargo run --release -- config --reference > docs/CONFIG.md",
            path.display()
        );
    }
}

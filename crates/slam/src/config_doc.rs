//! The configuration reference: one description and unit per dotted key of [`SlamConfig`], and the
//! Markdown page `docs/CONFIG.md` rendered from them together with the serialised defaults and the
//! built-in presets. The descriptions and section titles are the `///` comments of the config
//! structs, extracted by `build.rs` (their one source); this module adds what is not doc text
//! (units, types, defaults, preset values). Tests hold the generated keys to the live structs and
//! the committed page to the generated text, so the reference cannot drift from the code.

use crate::SlamError;
use crate::config::{BUILTIN_PRESETS, SlamConfig};
use std::fmt::Write as _;

/// The documentation of one config key.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KeyDoc {
    /// Dotted key, as `--set` takes it (`tracking.iters`).
    pub key: &'static str,
    /// What the value controls: the doc comment of its struct field.
    pub description: &'static str,
}

impl KeyDoc {
    /// Unit of the value, from the key's name suffix (`_m`, `_deg`, ...; see [`UNIT_SUFFIXES`]) or
    /// [`UNIT_OVERRIDES`]; empty when none.
    pub fn unit(&self) -> &'static str {
        if let Some((_, unit)) = UNIT_OVERRIDES.iter().find(|(k, _)| *k == self.key) {
            return unit;
        }
        UNIT_SUFFIXES.iter().find(|(suffix, _, _)| self.key.ends_with(suffix)).map_or("", |(_, unit, _)| unit)
    }
}

/// One table of the config file: its dotted prefix (empty for the top level) and a heading.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SectionDoc {
    /// Dotted table name (`render.loss_weights`), empty for top-level keys.
    pub prefix: &'static str,
    /// What the table configures: the doc comment of the field that holds it.
    pub title: &'static str,
}

// `NESTED_SECTIONS` and `KEY_DOCS`, generated from the config structs' doc comments.
include!(concat!(env!("OUT_DIR"), "/config_key_docs.rs"));

/// The top-level keys' section, which no struct field names.
const TOP_LEVEL: SectionDoc = SectionDoc { prefix: "", title: "Top level" };

/// Every table of [`SlamConfig`], in the order of the reference: the top level, then each nested
/// table depth first in struct order.
pub fn section_docs() -> impl Iterator<Item = &'static SectionDoc> {
    std::iter::once(&TOP_LEVEL).chain(NESTED_SECTIONS)
}

/// Key-name suffixes that give a key's unit (names carry their units): `(suffix, unit, meaning)`.
pub const UNIT_SUFFIXES: &[(&str, &str, &str)] = &[
    ("_m", "m", "metres"),
    ("_m2", "m²", "square metres"),
    ("_deg", "deg", "degrees"),
    ("_px", "px", "pixels"),
    ("_tr", "tr", "multiples of `render.trunc_m`"),
];

/// Keys with a unit their name does not carry.
const UNIT_OVERRIDES: &[(&str, &str)] = &[("scene.bounds", "m")];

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

/// A built-in preset as `(name, summary, [(dotted key, value)])`.
type PresetOverrides = (&'static str, String, Vec<(String, toml::Value)>);

/// Every built-in preset with its overrides.
fn preset_overrides(shape: &toml::Table) -> Result<Vec<PresetOverrides>, SlamError> {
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
        "<!-- Generated from the config structs and their doc comments by \
         `s3slam config --reference > docs/CONFIG.md` \
         (or `S3SLAM_BLESS=1 cargo test --release -p s3slam-slam config_doc`). Do not edit by hand: \
         edit the `///` comments of the config structs (`crates/{{slam,render,field}}/src/config.rs`) \
         and regenerate; a test fails when this file and the code disagree. -->\n"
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
    let units: Vec<String> = UNIT_SUFFIXES.iter().map(|(_, unit, meaning)| format!("`{unit}` {meaning}")).collect();
    let _ = writeln!(md, "Units: {}.\n", units.join(", "));
    let _ = writeln!(md, "## Built-in presets\n");
    let _ = writeln!(md, "| preset | overrides | purpose |");
    let _ = writeln!(md, "|---|---|---|");
    for (name, summary, overrides) in &presets {
        let list: Vec<String> = overrides.iter().map(|(k, v)| format!("`{k} = {}`", format_value(v))).collect();
        let _ = writeln!(md, "| `{name}` | {} | {} |", list.join(", "), escape_cell(summary));
    }
    for section in section_docs() {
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
                d.unit(),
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

/// The build script, compiled again for its parser's tests.
#[cfg(test)]
#[allow(dead_code)]
#[path = "../build.rs"]
mod build_script;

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
        let hint = "crates/slam/build.rs reads the `pub name: Type,` lines of the config structs";
        assert!(missing.is_empty(), "config keys build.rs found no doc comment for: {missing:?} ({hint})");
        assert!(stale.is_empty(), "build.rs documents keys the config does not have: {stale:?} ({hint})");
        assert_eq!(KEY_DOCS.len(), docs.len(), "a key is described twice");
        for d in KEY_DOCS {
            assert!(!d.description.trim().is_empty(), "{} has an empty description", d.key);
            assert!(section_docs().any(|s| s.prefix == parent(d.key)), "{}: no section for its table", d.key);
        }
        for s in section_docs() {
            assert!(!s.title.trim().is_empty(), "section `{}` has no title", s.prefix);
            assert!(KEY_DOCS.iter().any(|d| parent(d.key) == s.prefix), "section `{}` has no keys", s.prefix);
        }
        for (key, _) in TYPE_OVERRIDES.iter().chain(UNIT_OVERRIDES) {
            assert!(actual.contains(*key), "override for unknown key {key}");
        }
    }

    #[test]
    fn sections_follow_the_struct_nesting_and_units_the_key_names() {
        let prefixes: Vec<&str> = section_docs().map(|s| s.prefix).collect();
        assert_eq!(
            prefixes,
            [
                "",
                "scene",
                "field",
                "render",
                "render.loss_weights",
                "tracking",
                "tracking.depth_noise",
                "mapping",
                "keyframes",
                "mesh",
                "run"
            ]
        );
        let unit = |key: &str| key_doc(key).map(KeyDoc::unit);
        assert_eq!(unit("scene.bounds"), Some("m"));
        assert_eq!(unit("scene.min_side_m"), Some("m"));
        assert_eq!(unit("tracking.max_step_deg"), Some("deg"));
        assert_eq!(unit("tracking.border_px"), Some("px"));
        assert_eq!(unit("render.band_half_width_tr"), Some("tr"));
        assert_eq!(unit("render.loss_weights.free_space"), Some(""));
        assert_eq!(unit("seed"), Some(""));
        // Multi-line doc comments are joined into one table cell.
        let seed = key_doc("seed").unwrap().description;
        assert!(seed.starts_with("Seed of the one random generator") && seed.ends_with("any thread count."), "{seed}");
        assert!(!seed.contains('\n') && !seed.contains("  "), "{seed}");
    }

    /// The build script's parser, run on small struct sources.
    mod build_script_parser {
        use crate::config_doc::build_script::{self, ROOT, walk};
        use std::collections::HashMap;

        type Tables = (Vec<(String, String)>, Vec<(String, String)>);

        fn generate(source: &str) -> Result<Tables, String> {
            let mut structs = HashMap::new();
            build_script::parse_structs(source, "test.rs", &mut structs);
            let (mut sections, mut keys) = (Vec::new(), Vec::new());
            walk(ROOT, "", &structs, &mut sections, &mut keys, 0)?;
            Ok((sections, keys))
        }

        #[test]
        fn nested_structs_become_sections_and_other_fields_keys() {
            let source = "pub struct SlamConfig {\n    /// The seed.\n    pub seed: u64,\n    /// Run settings.\n    \
                          pub run: crate::RunConfig,\n}\n\n#[derive(Default)]\npub struct RunConfig {\n    \
                          /// Every N keyframes;\n    ///\n    /// 0: off.\n    #[allow(dead_code)]\n    \
                          pub every: u32,\n}\n";
            let (sections, keys) = generate(source).unwrap();
            assert_eq!(sections, [("run".to_string(), "Run settings".to_string())]);
            let expected = [("seed", "The seed."), ("run.every", "Every N keyframes; 0: off.")];
            assert_eq!(keys, expected.map(|(k, d)| (k.to_string(), d.to_string())));
        }

        #[test]
        fn a_field_without_a_doc_comment_fails_the_build() {
            let source = "pub struct SlamConfig {\n    /// The seed.\n    pub seed: u64,\n    pub renamed: u32,\n}\n";
            let err = generate(source).unwrap_err();
            assert!(err.contains("`renamed`") && err.contains("no `///` doc comment"), "{err}");
        }

        #[test]
        fn lines_the_parser_cannot_model_fail_the_build() {
            for field in
                ["    #[serde(rename = \"b\")]\n    pub a: u32,", "    pub a: Vec<\n        u32>,", "    a: u32,"]
            {
                let source = format!("pub struct SlamConfig {{\n    /// Doc.\n{field}\n}}\n");
                assert!(generate(&source).is_err(), "accepted {field:?}");
            }
            assert!(generate("pub struct Other {\n}\n").unwrap_err().contains("SlamConfig"));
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

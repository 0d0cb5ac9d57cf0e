//! Presets in `configs/` load on top of the defaults, only override, and reject unknown keys.

use s3slam_slam::{SlamConfig, SlamError};
use std::path::PathBuf;

fn configs_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs")
}

#[test]
fn every_preset_loads_and_differs_from_defaults_only_where_it_says() {
    let defaults = SlamConfig::default();
    for name in ["replica", "scannet", "tum", "7scenes", "fast", "paper"] {
        let path = configs_dir().join(format!("{name}.toml"));
        let cfg = SlamConfig::load(Some(&path), &[]).unwrap_or_else(|e| panic!("{name}: {e}"));
        cfg.validate().unwrap();
        // Every key a preset sets must be a default key (checked by load) and the rest stays default.
        let text = std::fs::read_to_string(&path).unwrap();
        let table: toml::Table = toml::from_str(&text).unwrap();
        let mut merged = toml::Table::try_from(&defaults).unwrap();
        for (section, values) in &table {
            let dst = merged.get_mut(section).and_then(|v| v.as_table_mut()).unwrap();
            for (k, v) in values.as_table().unwrap() {
                dst.insert(k.clone(), v.clone());
            }
        }
        let expected: SlamConfig = toml::Value::Table(merged).try_into().unwrap();
        assert_eq!(cfg, expected, "{name}");
    }
    let scannet = SlamConfig::load(Some(&configs_dir().join("scannet.toml")), &[]).unwrap();
    assert_eq!((scannet.render.samples_per_ray, scannet.tracking.iters, scannet.mapping.iters), (128, 15, 15));
}

#[test]
fn overrides_apply_after_the_preset() {
    let path = configs_dir().join("scannet.toml");
    let cfg = SlamConfig::load(Some(&path), &["tracking.iters=3".into(), "mapping.hba=false".into()]).unwrap();
    assert_eq!(cfg.tracking.iters, 3);
    assert!(!cfg.mapping.hba);
    assert_eq!(cfg.render.samples_per_ray, 128, "preset value kept");
}

#[test]
fn unknown_preset_key_names_the_file_and_key() {
    let dir = std::env::temp_dir().join(format!("s3slam-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("typo.toml");
    std::fs::write(&path, "[mapping]\nwindow_size = 10\n").unwrap();
    let err = SlamConfig::load(Some(&path), &[]).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, SlamError::UnknownKey { .. }), "{msg}");
    assert!(msg.contains("typo.toml") && msg.contains("mapping.window_size") && msg.contains("window"), "{msg}");
    std::fs::write(&path, "[render]\nsamples = 3\n").unwrap();
    let msg = SlamConfig::load(Some(&path), &[]).unwrap_err().to_string();
    assert!(msg.contains("render.samples") && msg.contains("samples_per_ray"), "{msg}");
    std::fs::write(&path, "[tracking\n").unwrap();
    let msg = SlamConfig::load(Some(&path), &[]).unwrap_err().to_string();
    assert!(msg.contains("typo.toml"), "{msg}");
    let missing = SlamConfig::load(Some(&dir.join("nope.toml")), &[]).unwrap_err().to_string();
    assert!(missing.contains("nope.toml"), "{missing}");
    std::fs::remove_dir_all(&dir).unwrap();
}

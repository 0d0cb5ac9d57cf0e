//! `s3slam config`: prints the resolved configuration (defaults, then a preset, then `--set`
//! overrides; docs/guide/config.md) as the TOML a run would write to `config.toml`, or the
//! generated Markdown reference of every key (`docs/CONFIG.md`, whose key descriptions are the
//! config structs' doc comments).

use super::run::load_config;
use crate::cli::ConfigArgs;
use anyhow::{Context, Result};

pub fn run(args: ConfigArgs) -> Result<()> {
    print!("{}", output(&args)?);
    Ok(())
}

/// What `s3slam config` prints for `args`.
fn output(args: &ConfigArgs) -> Result<String> {
    if args.reference {
        return s3slam_slam::config_doc::config_reference_markdown().context("generating the config reference");
    }
    let cfg = load_config(args.preset.as_deref(), &args.overrides)?;
    cfg.to_toml_string().context("writing the resolved config")
}

#[cfg(test)]
mod tests {
    use super::*;
    use s3slam_slam::SlamConfig;

    fn args(preset: Option<&str>, overrides: &[&str], reference: bool) -> ConfigArgs {
        ConfigArgs {
            preset: preset.map(Into::into),
            overrides: overrides.iter().map(|s| s.to_string()).collect(),
            reference,
        }
    }

    #[test]
    fn reference_is_the_committed_docs_config_md() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/CONFIG.md");
        let committed = std::fs::read_to_string(&path).unwrap_or_default();
        let printed = output(&args(None, &[], true)).unwrap();
        assert!(
            printed == committed,
            "`s3slam config --reference` differs from {}: regenerate it with\n  \
             cargo run --release -- config --reference > docs/CONFIG.md",
            path.display()
        );
    }

    #[test]
    fn printed_config_is_the_resolved_one_and_loads_back() {
        let text = output(&args(Some("scannet"), &["mapping.hba=false"], false)).unwrap();
        let cfg = SlamConfig::from_toml_str(&text, "printed config").unwrap();
        assert_eq!(cfg.render.samples_per_ray, 128);
        assert!(!cfg.mapping.hba);
        assert!(output(&args(Some("no-such-preset"), &[], false)).is_err());
        assert!(output(&args(None, &["tracking.no_such_key=1"], false)).is_err());
    }
}

//! `s3slam config`: prints the resolved configuration (defaults, then a preset, then `--set`
//! overrides; docs/model.md §Engineering rules) as the TOML a run would write to `config.toml`, or the
//! generated Markdown reference of every key (`docs/CONFIG.md`).

use super::run::load_config;
use crate::cli::ConfigArgs;
use anyhow::{Context, Result};

pub fn run(args: ConfigArgs) -> Result<()> {
    if args.reference {
        let md = s3slam_slam::config_doc::config_reference_markdown().context("generating the config reference")?;
        print!("{md}");
        return Ok(());
    }
    let cfg = load_config(args.preset.as_deref(), &args.overrides)?;
    print!("{}", cfg.to_toml_string().context("writing the resolved config")?);
    Ok(())
}

//! `s3slam compare RUN_A RUN_B`: every numeric metric of two run folders with B − A and the
//! relative change.

use crate::cli::CompareArgs;
use anyhow::{Context, Result};

pub fn run(args: CompareArgs) -> Result<()> {
    let c = s3slam_report::compare_runs(&args.run_a, &args.run_b)
        .with_context(|| format!("comparing {} and {}", args.run_a.display(), args.run_b.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&c.to_json())?);
    } else {
        print!("{}", c.to_table());
    }
    Ok(())
}

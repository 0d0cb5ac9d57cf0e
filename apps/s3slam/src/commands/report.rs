//! `s3slam report RUN_DIR`: (re)writes a run folder's plots, rendered-vs-input mosaic and
//! `report.md` from its files; also the end-of-run step of `run` and `demo`.

use crate::cli::ReportArgs;
use anyhow::{Context, Result};
use s3slam_io::Dataset;
use s3slam_report::{ReportOptions, ReportSummary, RunSource, write_report, write_source};
use std::path::Path;

/// Prints where the report went, and its notes.
fn print_report(summary: &ReportSummary) {
    println!("report          {}", summary.report_md.display());
    if let Some(p) = summary.mean_psnr_db {
        let d = summary.mean_depth_l1_m.map_or(String::new(), |d| format!(", depth L1 {:.2} cm", 100.0 * d));
        println!("rendered views  PSNR {p:.2} dB{d} (mean over {} keyframes)", summary.views.len());
    }
}

/// The end of `s3slam run` / `s3slam demo`: records where the frames came from (`source.json`)
/// and writes the report. A failure here is a warning: the run itself succeeded.
pub fn after_run(out: &Path, source: &RunSource, dataset: &dyn Dataset) {
    if let Err(e) = write_source(out, source) {
        tracing::warn!("could not record the run's source: {e}");
    }
    let opts = ReportOptions { dataset: Some(dataset), ..ReportOptions::default() };
    match write_report(out, &opts) {
        Ok(summary) => print_report(&summary),
        Err(e) => tracing::warn!(
            "the run finished, but its report failed: {e} (retry with `s3slam report {}`)",
            out.display()
        ),
    }
}

pub fn run(args: ReportArgs) -> Result<()> {
    let opts = ReportOptions { mosaic_keyframes: args.keyframes, ..ReportOptions::default() };
    let summary = write_report(&args.run_dir, &opts)
        .with_context(|| format!("writing the report of {}", args.run_dir.display()))?;
    for note in &summary.notes {
        println!("note: {note}");
    }
    print_report(&summary);
    Ok(())
}

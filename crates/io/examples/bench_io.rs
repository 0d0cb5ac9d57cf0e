//! Manual run of the decode benchmark: `cargo run --release -p s3slam-io --example bench_io -- DIR [N] [FORMAT]`.
//! Prints the `IoBenchReport` as JSON (the lead's `s3slam bench io` prints the same).

use s3slam_io::{DatasetFormat, ReaderOptions, bench_io, open_dataset};
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(args.next().ok_or("usage: bench_io DIR [N] [FORMAT]")?);
    let n: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(30);
    let format: Option<DatasetFormat> = args.next().map(|s| s.parse()).transpose()?;
    let dataset = open_dataset(&dir, format, &ReaderOptions::default())?;
    for note in dataset.notes() {
        eprintln!("note: {note}");
    }
    println!("{}", serde_json::to_string_pretty(&bench_io(dataset.as_ref(), n))?);
    Ok(())
}

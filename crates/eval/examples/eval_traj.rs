//! Manual run: `cargo run --release -p s3slam-eval --example eval_traj -- GT EST [--json] [--delta-m D]`
//! prints the ATE/RPE table (or JSON) of two trajectory files.

use s3slam_eval::{RpeDelta, TrajectoryEvalOptions, eval_ate_files};
use std::path::Path;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        eprintln!("usage: eval_traj GT EST [--json] [--delta-m D] [--delta-f N]");
        std::process::exit(2);
    }
    let mut opts = TrajectoryEvalOptions::default();
    let mut json = false;
    let mut k = 3;
    while k < args.len() {
        match args[k].as_str() {
            "--json" => json = true,
            "--delta-m" | "--delta-f" if k + 1 < args.len() => {
                let v: f64 = args[k + 1].parse().unwrap_or(1.0);
                opts.rpe_delta =
                    if args[k] == "--delta-m" { RpeDelta::Metres(v) } else { RpeDelta::Frames(v as usize) };
                k += 1;
            }
            other => eprintln!("ignoring {other}"),
        }
        k += 1;
    }
    match eval_ate_files(Path::new(&args[1]), Path::new(&args[2]), &opts) {
        Ok(r) if json => println!("{}", r.to_json()),
        Ok(r) => print!("{}", r.to_table()),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
}

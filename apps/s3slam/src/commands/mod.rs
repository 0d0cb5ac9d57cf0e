//! Subcommand implementations: thin adapters from the CLI to the library crates.

mod bench;
mod bench_run;
mod compare;
mod config;
mod demo;
mod eval;
mod mesh;
mod render;
mod report;
mod run;
mod synth;

use crate::cli::{Cli, Command};
use anyhow::{Context, Result, bail};
use s3slam_math::PinholeCamera;

/// Runs the chosen subcommand on a thread pool of the requested size.
pub fn dispatch(cli: Cli) -> Result<()> {
    if let Some(threads) = cli.threads {
        if threads == 0 {
            bail!("--threads must be at least 1");
        }
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build_global()
            .context("could not build the thread pool")?;
    }
    match cli.command {
        Command::Run(args) => run::run(args),
        Command::Demo(args) => demo::run(args),
        Command::Eval(cmd) => eval::run(cmd),
        Command::Mesh(args) => mesh::run(args),
        Command::Synth(args) => synth::run(args),
        Command::Render(args) => render::run(args),
        Command::Bench(cmd) => bench::run(cmd, cli.threads),
        Command::Report(args) => report::run(args),
        Command::Compare(args) => compare::run(args),
        Command::Config(args) => config::run(args),
    }
}

/// Parses a camera given as "w,h,fx,fy,cx,cy".
pub fn parse_intrinsics(text: &str) -> Result<PinholeCamera> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    if parts.len() != 6 {
        bail!("intrinsics '{text}': expected 6 comma-separated values w,h,fx,fy,cx,cy");
    }
    let w: u32 = parts[0].parse().with_context(|| format!("intrinsics '{text}': bad width '{}'", parts[0]))?;
    let h: u32 = parts[1].parse().with_context(|| format!("intrinsics '{text}': bad height '{}'", parts[1]))?;
    let mut f = [0.0f64; 4];
    for (k, v) in f.iter_mut().enumerate() {
        *v = parts[k + 2].parse().with_context(|| format!("intrinsics '{text}': bad number '{}'", parts[k + 2]))?;
    }
    PinholeCamera::new(w, h, f[0], f[1], f[2], f[3]).with_context(|| format!("intrinsics '{text}'"))
}

/// The Replica camera of the NICE-SLAM layout.
pub fn replica_camera() -> PinholeCamera {
    PinholeCamera { width: 1200, height: 680, fx: 600.0, fy: 600.0, cx: 599.5, cy: 339.5 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intrinsics_parse_and_reject() {
        let c = parse_intrinsics("640, 480, 525, 525, 319.5, 239.5").unwrap();
        assert_eq!((c.width, c.height, c.fx, c.cy), (640, 480, 525.0, 239.5));
        assert!(parse_intrinsics("640,480,525").is_err());
        assert!(parse_intrinsics("640,480,x,525,1,1").is_err());
        assert!(parse_intrinsics("640,480,-1,525,1,1").is_err());
    }
}

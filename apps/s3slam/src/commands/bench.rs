//! `s3slam bench field|io|slam` (`bench run`, end to end, is in `bench_run.rs`): benchmarks that print numbers (docs/model.md §Engineering rules: performance
//! claims are benchmarks, never timed unit tests). Each prints the machine's measured FMA peak alongside, so
//! ratios survive noisy shared machines.

use crate::cli::{BenchArgs, BenchCommand, BenchIoArgs};
use anyhow::{Context, Result};
use serde::Serialize;

pub fn run(cmd: BenchCommand, threads: Option<usize>) -> Result<()> {
    match cmd {
        BenchCommand::Field(args) => field(args, threads),
        BenchCommand::Io(args) => io(args),
        BenchCommand::Slam(args) => slam(args, threads),
        BenchCommand::Run(args) => super::bench_run::run(args),
    }
}

/// Thread counts to measure: the one asked for, else 1 and 2 (one JSON object: the largest only).
fn thread_counts(threads: Option<usize>, json: bool) -> Vec<usize> {
    match threads {
        Some(t) => vec![t],
        None if json => vec![2],
        None => vec![1, 2],
    }
}

fn print_json<T: Serialize>(value: &T) -> Result<()> {
    println!("{}", serde_json::to_string(value)?);
    Ok(())
}

fn field(args: BenchArgs, threads: Option<usize>) -> Result<()> {
    for t in thread_counts(threads, args.json) {
        let r = s3slam_field::bench::bench_field(t);
        if args.json {
            print_json(&r)?;
            continue;
        }
        println!(
            "bench field: {} thread(s), isa {}, box {} m, {} samples/chunk",
            r.threads, r.isa, r.box_side_m, r.chunk_samples
        );
        println!("  (a) forward              {:>8.3} M samples/s", r.forward_samples_per_s / 1e6);
        println!("  (b) mapping (params)     {:>8.3} M samples/s", r.mapping_samples_per_s / 1e6);
        println!("      mapping (+points)    {:>8.3} M samples/s", r.mapping_with_points_samples_per_s / 1e6);
        println!(
            "  (c) tracking (points)    {:>8.3} M samples/s  ({:.1} ms per 1024x64 iteration)",
            r.tracking_samples_per_s / 1e6,
            r.tracking_iteration_ms
        );
        println!(
            "  lazy Adam step           {:>8.3} ms  ({} entries touched; merge {:.3} ms)",
            r.adam_step_ms, r.adam_touched_entries, r.grad_merge_ms
        );
        println!("  parameters               {:>8.3} M ({} bytes)", r.param_count as f64 / 1e6, r.param_bytes);
        println!(
            "  FMA peak                 {:>8.1} GFLOP/s; tracking MLP {:.1} GFLOP/s = {:.0}% of peak",
            r.fma_peak_gflops,
            r.tracking_mlp_gflops,
            100.0 * r.tracking_peak_fraction
        );
        // On a shared machine the wall clock undercounts what the code does per core; the thread
        // CPU clocks do not (compare the two FMA peaks to see how much of the cores we got).
        let c = &r.cpu_time;
        println!(
            "  per CPU-second x threads: forward {:.3}, mapping {:.3}, tracking {:.3} M samples/s; Adam {:.2} ms; FMA peak {:.1} GFLOP/s",
            c.forward_samples_per_s / 1e6,
            c.mapping_samples_per_s / 1e6,
            c.tracking_samples_per_s / 1e6,
            c.adam_step_ms,
            c.fma_peak_gflops
        );
    }
    Ok(())
}

fn io(args: BenchIoArgs) -> Result<()> {
    let path = match args.dataset {
        Some(p) => p,
        None => s3slam_io::testdata::shared_data_dir()
            .context("no --dataset given, and the default (the shared data's 7scenes-redkitchen) is missing")?
            .join("7scenes-redkitchen"),
    };
    let dataset = s3slam_io::open_dataset(&path, None, &s3slam_io::ReaderOptions::default())
        .with_context(|| format!("opening {}", path.display()))?;
    let r = s3slam_io::bench::bench_io(dataset.as_ref(), args.frames);
    if args.json {
        return print_json(&r);
    }
    println!("bench io: {} ({}x{}), {} frames, {} errors", r.dataset, r.width, r.height, r.frames, r.errors);
    if let Some(e) = &r.first_error {
        println!("  first error: {e}");
    }
    println!(
        "  decode per frame (colour + depth): median {:.2} ms (min {:.2}, max {:.2})",
        r.decode_ms_median, r.decode_ms_min, r.decode_ms_max
    );
    println!("  prefetched throughput: {:.1} frames/s (depth {})", r.prefetched_fps, r.prefetch_depth);
    println!(
        "  overlapped with {:.2} ms compute/frame: {:.2} ms per frame (serial would be {:.2})",
        r.overlap_compute_ms,
        r.overlap_ms_per_frame,
        r.decode_ms_median + r.overlap_compute_ms
    );
    Ok(())
}

/// The flat `bench slam --json` object. Key names are a contract with scripts: add, never rename.
#[derive(Serialize)]
struct SlamBenchJson {
    threads: usize,
    tracking_iter_ms: f64,
    mapping_iter_ms: f64,
    mapping_optimizer_ms: f64,
    fma_peak_gflops: f64,
    fma_peak_cpu_gflops: f64,
    tracking_phases_cpu_ms: s3slam_render::bench::PhaseMs,
    mapping_phases_cpu_ms: s3slam_render::bench::PhaseMs,
    tracking_samples_per_s: f64,
    mapping_samples_per_s: f64,
    param_count: usize,
}

fn slam(args: BenchArgs, threads: Option<usize>) -> Result<()> {
    for t in thread_counts(threads, args.json) {
        let pool =
            rayon::ThreadPoolBuilder::new().num_threads(t).build().context("building the benchmark thread pool")?;
        let (report, (peak, peak_cpu)) = pool.install(|| -> Result<_> {
            let report = s3slam_render::bench::bench_iteration(&s3slam_render::bench::BenchConfig::default())
                .context("slam benchmark")?;
            Ok((report, s3slam_field::bench::fma_peak_gflops()))
        })?;
        let j = SlamBenchJson {
            threads: t,
            tracking_iter_ms: report.tracking.median_ms,
            mapping_iter_ms: report.mapping.median_ms + report.mapping.optimizer_ms,
            mapping_optimizer_ms: report.mapping.optimizer_ms,
            fma_peak_gflops: peak,
            fma_peak_cpu_gflops: peak_cpu,
            tracking_phases_cpu_ms: report.tracking.phases_cpu_ms,
            mapping_phases_cpu_ms: report.mapping.phases_cpu_ms,
            tracking_samples_per_s: report.tracking.samples_per_s,
            mapping_samples_per_s: report.mapping.samples_per_s,
            param_count: report.param_count,
        };
        if args.json {
            print_json(&j)?;
            continue;
        }
        println!("bench slam: {t} thread(s), {} parameters, FMA peak {:.1} GFLOP/s", j.param_count, j.fma_peak_gflops);
        for (name, it, ms) in
            [("tracking", &report.tracking, j.tracking_iter_ms), ("mapping", &report.mapping, j.mapping_iter_ms)]
        {
            let p = &it.phases_cpu_ms;
            println!(
                "  {name:<8} {}x{}: median {ms:.1} ms/iteration (kernel {:.1}, optimiser {:.1}); CPU ms: sampling {:.1}, forward {:.1}, render+loss {:.1}, backward {:.1}, reduce {:.1}",
                it.rays,
                it.samples_per_ray,
                it.median_ms,
                it.optimizer_ms,
                p.sampling,
                p.field_forward,
                p.render_loss,
                p.field_backward,
                p.reduce
            );
        }
    }
    Ok(())
}

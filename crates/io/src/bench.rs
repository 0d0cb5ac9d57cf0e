//! Decode-cost benchmark behind `s3slam bench io`: median time to decode one frame
//! (colour + depth, with the reader's undistortion/resize/crop), the throughput of the background
//! [`Prefetcher`](crate::prefetch::Prefetcher) path, and how well decoding hides behind a simulated
//! compute load of the same cost.

use crate::prefetch::{DEFAULT_PREFETCH_DEPTH, with_prefetch};
use crate::{Dataset, IoError};
use std::time::{Duration, Instant};

/// What `bench_io` measured. Times in milliseconds.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct IoBenchReport {
    /// The dataset's name.
    pub dataset: String,
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// Frames decoded per phase (indices cycle when `n` exceeds the dataset length).
    pub frames: usize,
    /// Frames that failed to decode (over all phases).
    pub errors: usize,
    /// The first decode error, if any.
    pub first_error: Option<String>,
    /// Median single-threaded decode time per frame.
    pub decode_ms_median: f64,
    /// Fastest single decode.
    pub decode_ms_min: f64,
    /// Slowest single decode.
    pub decode_ms_max: f64,
    /// Frames held ahead by the prefetcher.
    pub prefetch_depth: usize,
    /// Frames per second through the prefetcher with a consumer that does nothing.
    pub prefetched_fps: f64,
    /// Simulated compute per frame in the overlap phase (= `decode_ms_median`).
    pub overlap_compute_ms: f64,
    /// Wall time per frame with prefetching and the simulated compute; ideal is
    /// max(decode, compute), serial is decode + compute.
    pub overlap_ms_per_frame: f64,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let m = v.len() / 2;
    if v.len() % 2 == 1 { v[m] } else { 0.5 * (v[m - 1] + v[m]) }
}

/// Busy-waits for `d` (a stand-in for tracking/mapping work that keeps a core busy).
fn spin_for(d: Duration) {
    let start = Instant::now();
    while start.elapsed() < d {
        std::hint::spin_loop();
    }
}

/// Measures decode cost on `n` frames of `dataset` (cycling through it): sequential per-frame times,
/// prefetched throughput, and prefetching overlapped with a simulated compute load.
pub fn bench_io(dataset: &dyn Dataset, n: usize) -> IoBenchReport {
    let camera = dataset.camera();
    let mut report = IoBenchReport {
        dataset: dataset.name(),
        width: camera.width,
        height: camera.height,
        frames: 0,
        errors: 0,
        first_error: None,
        decode_ms_median: 0.0,
        decode_ms_min: 0.0,
        decode_ms_max: 0.0,
        prefetch_depth: DEFAULT_PREFETCH_DEPTH,
        prefetched_fps: 0.0,
        overlap_compute_ms: 0.0,
        overlap_ms_per_frame: 0.0,
    };
    if dataset.is_empty() || n == 0 {
        return report;
    }
    let indices: Vec<usize> = (0..n).map(|k| k % dataset.len()).collect();
    report.frames = n;
    let tally = |r: Result<(), IoError>, report: &mut IoBenchReport| {
        if let Err(e) = r {
            report.errors += 1;
            report.first_error.get_or_insert_with(|| e.to_string());
        }
    };

    let mut times_ms: Vec<f64> = Vec::with_capacity(n);
    for &i in &indices {
        let start = Instant::now();
        let r = dataset.frame(i).map(drop);
        times_ms.push(start.elapsed().as_secs_f64() * 1e3);
        tally(r, &mut report);
    }
    report.decode_ms_min = times_ms.iter().copied().fold(f64::INFINITY, f64::min);
    report.decode_ms_max = times_ms.iter().copied().fold(0.0, f64::max);
    report.decode_ms_median = median(&mut times_ms);

    // Frames are dropped as they arrive: holding them would cost ~6 MB each at Replica size.
    let depth = DEFAULT_PREFETCH_DEPTH;
    let mut outcomes: Vec<Result<(), IoError>> = Vec::with_capacity(2 * n);
    let start = Instant::now();
    let r = with_prefetch(dataset, &indices, depth, |it| it.for_each(|f| outcomes.push(f.map(drop))));
    report.prefetched_fps = n as f64 / start.elapsed().as_secs_f64();
    outcomes.push(r);

    let compute = Duration::from_secs_f64(report.decode_ms_median / 1e3);
    report.overlap_compute_ms = report.decode_ms_median;
    let start = Instant::now();
    let r = with_prefetch(dataset, &indices, depth, |it| {
        for f in it {
            spin_for(compute);
            outcomes.push(f.map(drop));
        }
    });
    report.overlap_ms_per_frame = start.elapsed().as_secs_f64() * 1e3 / n as f64;
    outcomes.push(r);
    for r in outcomes {
        tally(r, &mut report);
    }
    report
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn median_of_odd_and_even_lists() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(&mut []), 0.0);
    }
}

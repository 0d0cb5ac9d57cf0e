//! Field benchmark (issue 3 item 9, DESIGN §6): samples per second of forward, mapping and tracking
//! passes at the paper configuration on ray-coherent samples, one lazy-Adam step, and the machine's
//! measured FMA peak for comparing noisy runs.

use serde::Serialize;

/// Numbers printed by `s3slam bench field`.
#[derive(Clone, Debug, Serialize)]
pub struct FieldBenchReport {
    /// Threads of the local pool.
    pub threads: usize,
}

/// Runs the benchmark on a local pool of `threads` threads (stub: filled in later).
pub fn bench_field(threads: usize) -> FieldBenchReport {
    FieldBenchReport { threads }
}

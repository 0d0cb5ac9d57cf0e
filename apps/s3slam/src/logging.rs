//! Logging to stderr (and, for runs, to the run folder's `log.txt`) through `tracing`.

use std::fs::File;
use std::path::Path;
use std::sync::{Arc, Mutex, OnceLock};
use tracing_subscriber::EnvFilter;
use tracing_subscriber::fmt::MakeWriter;
use tracing_subscriber::prelude::*;

/// The run log file, set once a run folder exists; until then file logging is a no-op.
static RUN_LOG: OnceLock<Arc<Mutex<File>>> = OnceLock::new();

#[derive(Clone, Copy)]
struct RunLogWriter;

impl std::io::Write for RunLogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match RUN_LOG.get() {
            Some(file) => match file.lock() {
                Ok(mut f) => f.write(buf),
                Err(_) => Ok(buf.len()),
            },
            None => Ok(buf.len()),
        }
    }
    fn flush(&mut self) -> std::io::Result<()> {
        match RUN_LOG.get() {
            Some(file) => match file.lock() {
                Ok(mut f) => f.flush(),
                Err(_) => Ok(()),
            },
            None => Ok(()),
        }
    }
}

impl<'a> MakeWriter<'a> for RunLogWriter {
    type Writer = RunLogWriter;
    fn make_writer(&'a self) -> Self::Writer {
        *self
    }
}

/// Installs the global subscriber. `RUST_LOG` overrides the level chosen by the flags.
pub fn init(verbose: u8, quiet: bool) {
    let level = if quiet {
        "warn"
    } else {
        match verbose {
            0 => "info",
            1 => "debug",
            _ => "trace",
        }
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(level));
    let stderr_layer = tracing_subscriber::fmt::layer().with_writer(std::io::stderr).with_target(false).with_filter(filter);
    let file_layer = tracing_subscriber::fmt::layer()
        .with_writer(RunLogWriter)
        .with_ansi(false)
        .with_target(true)
        .with_filter(EnvFilter::new("debug"));
    // A second init (tests calling main twice) is harmless.
    let _ = tracing_subscriber::registry().with(stderr_layer).with(file_layer).try_init();
}

/// Starts copying the log into `path` (the run folder's `log.txt`).
pub fn log_to_file(path: &Path) -> anyhow::Result<()> {
    let file = File::create(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let _ = RUN_LOG.set(Arc::new(Mutex::new(file)));
    Ok(())
}

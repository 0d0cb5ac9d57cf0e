//! Locates the shared real RGB-D data (`$S3SLAM_DATA`, else `../shared/data` next to the workspace; see README.md)
//! that tests across the workspace and `s3slam bench io`'s default dataset use. Compiled only with the
//! `testing` or `bench` feature. A missing folder is an error naming where it looked and how to point
//! elsewhere; a test that needs the data unwraps it, so it fails loudly instead of passing silently.

use std::path::{Path, PathBuf};

use crate::IoError;

/// Environment variable that overrides the data location.
pub const DATA_ENV: &str = "S3SLAM_DATA";

/// The shared data folder: `$S3SLAM_DATA` when set, else `<workspace root>/../shared/data`.
/// `IoError::Layout` when that folder does not exist.
pub fn shared_data_dir() -> Result<PathBuf, IoError> {
    let dir = match std::env::var_os(DATA_ENV) {
        Some(v) if !v.is_empty() => PathBuf::from(v),
        _ => workspace_root(Path::new(env!("CARGO_MANIFEST_DIR"))).join("..").join("shared").join("data"),
    };
    if !dir.is_dir() {
        return Err(IoError::Layout {
            path: dir,
            msg: format!(
                "shared data folder not found; set {DATA_ENV} to the folder holding 7scenes-redkitchen/, \
                 replica-office0/, sun3d-studyroom/"
            ),
        });
    }
    Ok(dir)
}

/// The nearest ancestor of `start` whose Cargo.toml declares `[workspace]`; `start` itself if none.
fn workspace_root(start: &Path) -> PathBuf {
    start
        .ancestors()
        .find(|d| {
            std::fs::read_to_string(d.join("Cargo.toml"))
                .map(|s| s.lines().any(|l| l.trim() == "[workspace]"))
                .unwrap_or(false)
        })
        .unwrap_or(start)
        .to_path_buf()
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_workspace_root_and_the_data() {
        let root = workspace_root(Path::new(env!("CARGO_MANIFEST_DIR")));
        assert!(root.join("crates").join("io").is_dir(), "{}", root.display());
        assert!(shared_data_dir().unwrap().join("replica-office0").is_dir());
    }
}

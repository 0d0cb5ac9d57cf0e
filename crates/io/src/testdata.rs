//! Locates the shared real RGB-D test data (`../shared/data`, see its README) for tests across the
//! workspace. FOR TESTS ONLY: this is the one function in the crate allowed to panic, so that a test
//! needing real data fails loudly instead of passing silently when the data is absent.

use std::path::{Path, PathBuf};

/// Environment variable that overrides the data location.
pub const DATA_ENV: &str = "S3SLAM_DATA";

/// The shared test-data folder: `$S3SLAM_DATA` when set, else `<workspace root>/../shared/data`.
///
/// For tests only. Panics with an explicit message when the folder does not exist.
pub fn shared_data_dir() -> PathBuf {
    let dir = match std::env::var_os(DATA_ENV) {
        Some(v) if !v.is_empty() => PathBuf::from(v),
        _ => workspace_root(Path::new(env!("CARGO_MANIFEST_DIR"))).join("..").join("shared").join("data"),
    };
    if !dir.is_dir() {
        panic!(
            "\n\n*** shared test data not found at {}; set {DATA_ENV} to the folder holding \
             7scenes-redkitchen/, replica-office0/, sun3d-studyroom/ ***\n\n",
            dir.display()
        );
    }
    dir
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
        assert!(shared_data_dir().join("replica-office0").is_dir());
    }
}

//! Locates the shared real RGB-D data (`$S3SLAM_DATA`, else `../shared/data` next to the workspace; see README.md)
//! that tests across the workspace and `s3slam bench io`'s default dataset use, and gives tests scratch
//! folders that clean up after themselves. Compiled only with the `testing` or `bench` feature. A missing
//! data folder is an error naming where it looked and how to point elsewhere; a test that needs the data
//! unwraps it, so it fails loudly instead of passing silently.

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

/// A test's scratch folder under the system temp folder, `s3slam-{tag}-{process id}`: fresh and empty
/// when made, removed when dropped. A test run writes about 90 MB of runs, meshes and reports; without
/// the removal every `cargo test` left them behind. When the test is panicking the folder is kept and its
/// path printed, so a failure can be inspected.
#[derive(Debug)]
pub struct ScratchDir {
    path: PathBuf,
}

impl ScratchDir {
    /// Makes the folder, removing whatever an earlier run of the same process id left there.
    /// Panics (this is test support) when it cannot be made, naming the path.
    pub fn new(tag: &str) -> Self {
        let path = std::env::temp_dir().join(format!("s3slam-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&path);
        if let Err(e) = std::fs::create_dir_all(&path) {
            panic!("cannot create the scratch folder {}: {e}", path.display());
        }
        Self { path }
    }

    /// The folder.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl std::ops::Deref for ScratchDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<Path> for ScratchDir {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<std::ffi::OsStr> for ScratchDir {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.path.as_os_str()
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept the failed test's scratch folder {}", self.path.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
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

    #[test]
    fn a_scratch_folder_starts_empty_and_is_removed_when_dropped() {
        let path = {
            let dir = ScratchDir::new("testdata-scratch");
            assert!(dir.is_dir());
            assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
            std::fs::write(dir.join("a.txt"), "x").unwrap();
            std::fs::create_dir(dir.join("sub")).unwrap();
            std::fs::write(dir.join("sub").join("b.txt"), "y").unwrap();
            // A second folder of the same tag starts empty again.
            drop(ScratchDir::new("testdata-scratch-other"));
            dir.path().to_path_buf()
        };
        assert!(!path.exists(), "{} still there", path.display());
        assert!(!std::env::temp_dir().join(format!("s3slam-testdata-scratch-other-{}", std::process::id())).exists());
    }

    #[test]
    fn a_panicking_test_keeps_its_scratch_folder() {
        let kept = std::sync::Mutex::new(None);
        let result = std::panic::catch_unwind(|| {
            let dir = ScratchDir::new("testdata-kept");
            *kept.lock().unwrap() = Some(dir.path().to_path_buf());
            panic!("a failing test");
        });
        assert!(result.is_err());
        let path = kept.into_inner().unwrap().unwrap();
        assert!(path.is_dir(), "{} was removed", path.display());
        std::fs::remove_dir_all(&path).unwrap();
    }
}

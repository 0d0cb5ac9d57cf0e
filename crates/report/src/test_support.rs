//! Helpers shared by the crate's unit tests: scratch folders and hand-made trajectory files.

use s3slam_io::testdata::ScratchDir;
use s3slam_math::{Se3, Trajectory};
use std::path::Path;

/// A fresh scratch folder unique to this process and `name`, removed when dropped (kept on failure).
pub fn tmp_dir(name: &str) -> ScratchDir {
    ScratchDir::new(&format!("report-{name}"))
}

/// Writes `poses` as a TUM file with timestamps 0.1·i.
pub fn write_tum(path: &Path, poses: &[Se3]) {
    let mut t = Trajectory::default();
    for (i, p) in poses.iter().enumerate() {
        t.push(0.1 * i as f64, *p);
    }
    s3slam_io::trajectory::write_tum(path, &t).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
}

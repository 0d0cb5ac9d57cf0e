//! `source.json`: where a run's input frames came from, so that a saved run's report can set the
//! rendered views beside the input images later. The CLI writes it; the run
//! folder's other files (docs/formats.md §Run folder) do not record the dataset.

use crate::ReportError;
use s3slam_io::{Dataset, DatasetFormat, ReaderOptions, open_dataset};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The file name in the run folder.
pub const SOURCE_FILE: &str = s3slam_slam::run_folder::files::SOURCE;

/// Where the frames of a run came from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum RunSource {
    /// A dataset folder and the reader options it was opened with.
    Folder {
        /// The folder (absolute when it could be resolved).
        path: PathBuf,
        /// The format name (`tum`, `replica`, `scannet`, `7scenes`); `None`: detected.
        format: Option<String>,
        /// Reader options (absent in older files: the defaults).
        #[serde(default)]
        options: ReaderOptions,
    },
    /// The built-in procedural room along the default trajectory (`s3slam demo`).
    Procedural {
        /// Scene seed.
        scene_seed: u64,
        /// Number of frames of the sequence.
        frames: usize,
    },
}

impl RunSource {
    /// A dataset folder, made absolute so the report works from any working directory.
    pub fn folder(path: &Path, format: Option<DatasetFormat>, options: &ReaderOptions) -> Self {
        let path = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
        Self::Folder { path, format: format.map(|f| f.to_string()), options: options.clone() }
    }

    /// Opens the frames again.
    pub fn open(&self) -> Result<Box<dyn Dataset>, ReportError> {
        match self {
            Self::Folder { path, format, options } => {
                let format = format
                    .as_deref()
                    .map(|f| {
                        f.parse::<DatasetFormat>()
                            .map_err(|e| ReportError::bad(SOURCE_FILE, format!("format {f}: {e}")))
                    })
                    .transpose()?;
                open_dataset(path, format, options)
                    .map_err(|e| ReportError::stage(format!("opening the run's dataset {}", path.display()), e))
            }
            Self::Procedural { scene_seed, frames } => {
                let seq = s3slam_synth::SyntheticSequence::procedural(*scene_seed, *frames)
                    .map_err(|e| ReportError::stage("rebuilding the procedural sequence", e))?;
                Ok(Box::new(seq))
            }
        }
    }
}

/// Writes `source.json` into `run_dir`.
pub fn write_source(run_dir: &Path, source: &RunSource) -> Result<(), ReportError> {
    let path = run_dir.join(SOURCE_FILE);
    let text = serde_json::to_string_pretty(source).map_err(|e| ReportError::bad(&path, e.to_string()))?;
    std::fs::write(&path, text + "\n").map_err(|e| ReportError::os(&path, e))
}

/// Reads `source.json` from `run_dir` (`None` when the run has none).
pub fn read_source(run_dir: &Path) -> Result<Option<RunSource>, ReportError> {
    let path = run_dir.join(SOURCE_FILE);
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).map_err(|e| ReportError::os(&path, e))?;
    serde_json::from_str(&text).map(Some).map_err(|e| ReportError::bad(&path, e.to_string()))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_bad_file() {
        let dir = crate::test_support::tmp_dir("source");
        assert_eq!(read_source(&dir).unwrap(), None);
        let s = RunSource::Procedural { scene_seed: 3, frames: 7 };
        write_source(&dir, &s).unwrap();
        assert_eq!(read_source(&dir).unwrap(), Some(s));
        let ds = read_source(&dir).unwrap().unwrap().open().unwrap();
        assert_eq!(ds.len(), 7);
        std::fs::write(dir.join(SOURCE_FILE), "{\"kind\": \"folder\"}").unwrap();
        let err = read_source(&dir).unwrap_err().to_string();
        assert!(err.contains("source.json") && err.contains("path"), "{err}");
    }
}

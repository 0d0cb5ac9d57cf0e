//! Input and output of everything that crosses a file boundary: RGB-D dataset readers (one file per
//! format, docs/formats.md §Dataset layouts), trajectory files, PLY meshes. Behind features, for tools and
//! tests only: `bench` (the `s3slam bench io` measurement), `testing` (the parser fuzz harness), and with
//! either the shared-test-data locator.

#[cfg(feature = "bench")]
pub mod bench;
pub mod dataset;
pub mod error;
pub mod formats;
pub mod frame;
#[cfg(feature = "testing")]
pub mod fuzzing;
pub mod ply;
pub mod prefetch;
pub mod resample;
#[cfg(any(feature = "testing", feature = "bench"))]
pub mod testdata;
pub mod trajectory;

#[cfg(feature = "bench")]
pub use bench::{IoBenchReport, bench_io};
pub use dataset::Dataset;
pub use error::IoError;
pub use formats::{DatasetFormat, ReaderOptions, TumCamera, detect_format, open_dataset};
pub use frame::Frame;
pub use ply::{encode_ply, parse_ply, read_ply, write_ply};
pub use prefetch::Prefetcher;

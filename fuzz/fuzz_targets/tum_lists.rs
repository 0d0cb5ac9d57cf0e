//! cargo-fuzz target `tum_lists`: arbitrary bytes through `s3slam_io::fuzzing::check` (see crates/io/NOTES.md).
#![no_main]

use libfuzzer_sys::fuzz_target;
use s3slam_io::fuzzing::{Target, check};

fuzz_target!(|data: &[u8]| {
    if let Err(broken) = check(Target::from_name("tum_lists").expect("known target"), data) {
        panic!("invariant broken: {broken}");
    }
});

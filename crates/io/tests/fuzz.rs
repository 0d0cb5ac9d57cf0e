//! The parsers under arbitrary input, through `s3slam_io::fuzzing::check`:
//! every input the fuzzer ever found (`tests/fuzz_regressions/<target>/`) must give an error naming
//! its source or a valid result, and property tests keep checking the same on random bytes and on
//! mutated valid files. `S3SLAM_FUZZ_CASES=N` runs N cases per property instead of the fast default
//! (the long-running mode, for when cargo-fuzz is not at hand).

use proptest::prelude::*;
use s3slam_io::fuzzing::{Outcome, Target, check, seeds};
use std::path::PathBuf;

fn regression_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fuzz_regressions")
}

#[test]
fn every_regression_input_is_an_error_or_a_valid_result() {
    let mut total = 0;
    for target in Target::ALL {
        let dir = regression_dir().join(target.name());
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        let mut files: Vec<PathBuf> = entries.map(|e| e.unwrap().path()).filter(|p| p.is_file()).collect();
        files.sort();
        for file in files {
            let bytes = std::fs::read(&file).unwrap();
            if let Err(broken) = check(target, &bytes) {
                panic!("{}: {broken}", file.display());
            }
            total += 1;
        }
    }
    // The folder holds the inputs found so far; an empty or misplaced folder must not pass.
    assert!(total >= 5, "only {total} regression inputs under {}", regression_dir().display());
    for entry in std::fs::read_dir(regression_dir()).unwrap() {
        let name = entry.unwrap().file_name().into_string().unwrap();
        assert!(Target::from_name(&name).is_some() || name.ends_with(".md"), "unknown target folder {name}");
    }
}

#[test]
fn seeds_are_accepted() {
    // The seeds are valid inputs, so the mutation tests start from files the parsers read (seeds
    // that were rejected would leave the parsing of valid data unexplored). The last frame seed is
    // a colour/depth size mismatch, which must be refused.
    for target in Target::ALL {
        let s = seeds(target);
        assert!(s.len() >= 2, "{target:?}");
        for (i, v) in s.iter().enumerate() {
            let want = if target == Target::Frame && i == s.len() - 1 { Outcome::Rejected } else { Outcome::Accepted };
            assert_eq!(check(target, v), Ok(want), "{target:?} seed {i}");
        }
    }
}

fn cases(default: u32) -> u32 {
    std::env::var("S3SLAM_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// Tokens that reach the parsers' edge cases better than random bytes do.
const TOKENS: &[&str] = &[
    "nan",
    "inf",
    "-inf",
    "NaN",
    "1e308",
    "-1e309",
    "4294967296",
    "-1",
    "0",
    "1099511627776",
    "18446744073709551616",
    "\n",
    " ",
    "#",
    ",",
    "\r\n",
    "1.0",
    "end_header\n",
    "element vertex 1099511627776\n",
    "property list uint int x\n",
];

/// One edit of a mutation: overwrite, insert or delete at `pos`, splice a token, or truncate.
#[derive(Clone, Debug)]
enum Edit {
    Set(usize, u8),
    Insert(usize, u8),
    Delete(usize),
    Token(usize, usize),
    Truncate(usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        (any::<usize>(), any::<u8>()).prop_map(|(p, b)| Edit::Set(p, b)),
        (any::<usize>(), any::<u8>()).prop_map(|(p, b)| Edit::Insert(p, b)),
        any::<usize>().prop_map(Edit::Delete),
        (any::<usize>(), any::<usize>()).prop_map(|(p, t)| Edit::Token(p, t)),
        any::<usize>().prop_map(Edit::Truncate),
    ]
}

fn mutate(mut v: Vec<u8>, edits: &[Edit]) -> Vec<u8> {
    for e in edits {
        let at = |p: usize, len: usize| if len == 0 { 0 } else { p % len };
        match *e {
            Edit::Set(p, b) if !v.is_empty() => {
                let i = at(p, v.len());
                v[i] = b;
            }
            Edit::Insert(p, b) => v.insert(at(p, v.len() + 1), b),
            Edit::Delete(p) if !v.is_empty() => {
                v.remove(at(p, v.len()));
            }
            Edit::Token(p, t) => {
                let i = at(p, v.len() + 1);
                v.splice(i..i, TOKENS[t % TOKENS.len()].bytes());
            }
            Edit::Truncate(p) => v.truncate(at(p, v.len() + 1)),
            _ => {}
        }
    }
    v
}

/// A seed of `target` with up to 8 edits.
fn mutated(target: Target) -> impl Strategy<Value = Vec<u8>> {
    let s = seeds(target);
    (0..s.len(), prop::collection::vec(edit(), 1..8)).prop_map(move |(i, edits)| mutate(s[i].clone(), &edits))
}

fn random_bytes() -> impl Strategy<Value = Vec<u8>> {
    prop::collection::vec(any::<u8>(), 0..600)
}

/// Random bytes with the given first bytes (the targets' selectors).
fn random_after(prefix_len: usize) -> impl Strategy<Value = Vec<u8>> {
    (prop::collection::vec(any::<u8>(), prefix_len), prop::collection::vec(0x09u8..0x7f, 0..400)).prop_map(
        |(mut p, text)| {
            p.extend(text);
            p
        },
    )
}

macro_rules! target_properties {
    ($name:ident, $target:expr, $cases:expr) => {
        mod $name {
            use super::*;
            proptest! {
                #![proptest_config(ProptestConfig { cases: cases($cases), failure_persistence: None, ..ProptestConfig::default() })]
                #[test]
                fn random_bytes_give_an_error_or_a_valid_result(data in random_bytes()) {
                    prop_assert!(check($target, &data).is_ok(), "{:?}", check($target, &data));
                }
                #[test]
                fn random_text_gives_an_error_or_a_valid_result(data in random_after(1)) {
                    prop_assert!(check($target, &data).is_ok(), "{:?}", check($target, &data));
                }
                #[test]
                fn mutated_valid_files_give_an_error_or_a_valid_result(data in mutated($target)) {
                    prop_assert!(check($target, &data).is_ok(), "{:?}", check($target, &data));
                }
            }
        }
    };
}

target_properties!(ply, Target::Ply, 300);
target_properties!(trajectory, Target::Trajectory, 300);
target_properties!(matrix_files, Target::MatrixFiles, 300);
target_properties!(tum_lists, Target::TumLists, 300);
target_properties!(image, Target::Image, 200);
target_properties!(frame, Target::Frame, 60);

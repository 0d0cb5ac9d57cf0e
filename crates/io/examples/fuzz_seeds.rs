//! Writes the fuzzers' seed corpora: `cargo run --release -p s3slam-io --example fuzz_seeds -- DIR`
//! puts each target's seeds (`s3slam_io::fuzzing::seeds`) in `DIR/<target>/seed-N`.

use s3slam_io::fuzzing::{Target, seeds};
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let root = PathBuf::from(std::env::args().nth(1).ok_or("usage: fuzz_seeds DIR")?);
    for target in Target::ALL {
        let dir = root.join(target.name());
        std::fs::create_dir_all(&dir)?;
        let s = seeds(target);
        for (i, bytes) in s.iter().enumerate() {
            std::fs::write(dir.join(format!("seed-{i}")), bytes)?;
        }
        println!("{}: {} seeds", dir.display(), s.len());
    }
    Ok(())
}

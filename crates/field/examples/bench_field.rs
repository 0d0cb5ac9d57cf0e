//! Prints the field benchmark as JSON for 1 and 2 threads, or for `--threads N`;
//! `--side S` sets the scene cube's side in metres (default 12, the `auto` box).

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let threads: Vec<usize> = match args.iter().position(|a| a == "--threads") {
        Some(i) => args.get(i + 1).and_then(|s| s.parse().ok()).into_iter().collect(),
        None => vec![1, 2],
    };
    let side: f64 = args
        .iter()
        .position(|a| a == "--side")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(12.0);
    for t in threads {
        let report = s3slam_field::bench::bench_field_box(t, side);
        match serde_json::to_string_pretty(&report) {
            Ok(s) => println!("{s}"),
            Err(e) => eprintln!("cannot serialise the report: {e}"),
        }
    }
}

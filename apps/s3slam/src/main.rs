//! `s3slam`: the one binary. Dense RGB-D SLAM with a sparse tri-plane neural field (S3-SLAM,
//! ECCV 2024) on the CPU, plus its evaluation, synthesiser, meshing, rendering and benchmarks.

mod cli;
mod commands;
mod logging;

use clap::Parser;

fn main() -> std::process::ExitCode {
    let cli = cli::Cli::parse();
    logging::init(cli.verbose, cli.quiet);
    match commands::dispatch(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            // Print the whole cause chain: the innermost error names the file and the problem.
            // Library errors already embed their source's text; skip causes already shown.
            eprintln!("error: {err}");
            let mut shown = err.to_string();
            for cause in err.chain().skip(1) {
                let text = cause.to_string();
                if !shown.contains(&text) {
                    eprintln!("  caused by: {text}");
                }
                shown.push_str(&text);
            }
            std::process::ExitCode::FAILURE
        }
    }
}

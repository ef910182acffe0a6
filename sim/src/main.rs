//! `lap`: parse the arguments, run, print the error chain and pick the exit code.

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    match lap_sim::cli::run(lap_sim::cli::Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err}");
            for cause in err.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::FAILURE
        }
    }
}

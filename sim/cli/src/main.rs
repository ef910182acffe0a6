//! `lap`: parse the arguments, run, print the error chain and pick the exit code.

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    lap_svc::exit_code(lap_cli::cli::run(lap_cli::cli::Cli::parse()))
}

//! `switcher-svc`: loads and checks its settings (defaults, `--config` file, `LAP_*` environment, `--zenoh-*`
//! flags), then answers the planners' scenes until SIGINT or SIGTERM and prints what it did; an error is
//! printed with its causes and exits non-zero.

use std::process::ExitCode;

use clap::Parser;

/// LAP's mode switcher service.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    service: lap_svc::settings::ServiceArgs,
}

#[tokio::main]
async fn main() -> ExitCode {
    lap_svc::exit_code(switcher_svc::serve(Args::parse().service).await)
}

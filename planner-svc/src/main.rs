//! `planner-svc`: loads and checks its settings (defaults, `--config` file, `LAP_*` environment, `--zenoh-*`
//! flags), then runs the planner service until SIGINT or SIGTERM and prints what it did (or, with
//! `--probe`, waits for the running service's status); an error is printed with its causes and exits
//! non-zero.

use std::process::ExitCode;

use clap::Parser;

/// LAP's planner service.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    service: lap_svc::settings::ServiceArgs,
    /// Wait up to 5 s for this vehicle's status on Zenoh and exit 0 if one came, else 1: a healthcheck
    /// of the service these settings describe.
    #[arg(long)]
    probe: bool,
}

async fn run(args: Args) -> anyhow::Result<()> {
    let mut config = planner_svc::config::ServiceConfig::load(args.service.config.as_deref(), std::env::vars())?;
    args.service.zenoh.apply(&mut config.zenoh);
    config.validate()?;
    if args.service.check {
        println!("{}", serde_json::to_string_pretty(&config)?);
        return Ok(());
    }
    if args.probe {
        return planner_svc::service::probe(&config, std::time::Duration::from_secs(5)).await;
    }
    let report = planner_svc::service::run(config, lap_svc::shutdown_signal()).await?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}

#[tokio::main]
async fn main() -> ExitCode {
    lap_svc::exit_code(run(Args::parse()).await)
}

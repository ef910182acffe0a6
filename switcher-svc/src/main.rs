//! `switcher-svc`: loads and checks its settings (defaults, `--config` file, `LAP_*` environment, `--zenoh-*`
//! flags), then answers the planners' scenes until SIGINT or SIGTERM and prints what it did; an error is
//! printed with its causes and exits non-zero.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;

/// LAP's mode switcher service.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    /// A JSON config file (every field optional; `LAP_*` environment variables override it).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Load and check the configuration, print it, and exit.
    #[arg(long)]
    check: bool,
    #[command(flatten)]
    zenoh: planner_svc::config::ZenohFlags,
}

async fn run(args: Args) -> anyhow::Result<()> {
    let mut config = switcher_svc::config::SwitcherConfig::load(args.config.as_deref(), std::env::vars())?;
    args.zenoh.apply(&mut config.zenoh);
    config.validate()?;
    if args.check {
        println!("{}", serde_json::to_string_pretty(&config)?);
        return Ok(());
    }
    let token = std::env::var(&config.admin.token_env).ok();
    let summary = switcher_svc::service::run(config, token, planner_svc::shutdown_signal()).await?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

#[tokio::main]
async fn main() -> ExitCode {
    planner_svc::exit_code(run(Args::parse()).await)
}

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
    service: planner_svc::config::ServiceArgs,
}

async fn run(args: Args) -> anyhow::Result<()> {
    let mut config = switcher_svc::config::SwitcherConfig::load(args.service.config.as_deref(), std::env::vars())?;
    args.service.zenoh.apply(&mut config.zenoh);
    config.validate()?;
    if args.service.check {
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

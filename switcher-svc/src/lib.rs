//! LAP's switcher service (`switcher-svc`, paper sec. III-C): the switcher core (`lap-switcher`: scene
//! descriptions, the experience database and its retrieval, the policies, one decision) served over Zenoh.
//! `service` answers many vehicles' scenes with the `admin` endpoint beside it, the two sharing `state`;
//! `llm` is the language model over HTTP, `qdrant` the experiences' index in a collection a fleet shares,
//! `config` the settings.

pub mod admin;
pub mod config;
pub mod llm;
pub mod qdrant;
pub mod service;
pub mod state;

/// What the `switcher-svc` binary does with its command line: loads and checks the settings, then answers
/// scenes until SIGINT or SIGTERM and prints the summary (with `--check`, prints the settings instead).
pub async fn serve(args: lap_svc::settings::ServiceArgs) -> anyhow::Result<()> {
    let mut config = config::SwitcherConfig::load(args.config.as_deref(), std::env::vars())?;
    args.zenoh.apply(&mut config.zenoh);
    config.validate()?;
    if args.check {
        println!("{}", serde_json::to_string_pretty(&config)?);
        return Ok(());
    }
    let token = std::env::var(&config.admin.token_env).ok();
    let summary = service::run(config, token, lap_svc::shutdown_signal()).await?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

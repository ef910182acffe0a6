//! LAP's switcher service (`switcher-svc`, paper sec. III-C): a planner's scene snapshot becomes a
//! description, text for the language model and a feature vector (`scene`); the experience database U
//! (`experience`, with its index in `memory`) gives the experiences nearest the scene (`index`, over the
//! features or the text's embedding from `embed`, in process or in a Qdrant collection from `qdrant`); a policy decides (`policy`: the LLM through the
//! gateway in `llm`, the vote of the retrieved experiences, or the rules), `engine` runs one decision
//! with its fallbacks, and `service` serves many vehicles over Zenoh with the `admin` endpoint beside it,
//! the two sharing `state`.

pub mod admin;
pub mod config;
pub mod embed;
pub mod engine;
pub mod experience;
pub mod index;
pub mod llm;
pub mod memory;
pub mod outcome;
pub mod policy;
pub mod qdrant;
pub mod scene;
pub mod seed;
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

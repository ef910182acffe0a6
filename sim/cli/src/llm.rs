//! A language model over HTTP for the simulator's in-process switcher: switcher-svc's gateway (one
//! OpenAI-compatible server) on a runtime of its own, so that the simulator, which has no async runtime,
//! awaits its answers on its own thread.

use std::sync::Arc;

use lap_switcher::model::{BoxFuture, Completion, LlmError, Message, Model};
use lap_switcher::policy::PolicyKind;
use serde_json::Value;
use switcher_svc::llm::{Gateway, GatewayConfig, Provider};

/// The gateway and the runtime its calls run on.
#[derive(Debug)]
pub struct ServedModel {
    runtime: tokio::runtime::Runtime,
    gateway: Gateway,
}

/// The model served at `base_url` (OpenAI-compatible, e.g. `http://127.0.0.1:8080/v1`). `repeatable` asks
/// the server to answer the same prompt alike (no prompt cache), for runs that must repeat.
pub fn served(base_url: &str, repeatable: bool) -> anyhow::Result<Arc<dyn Model>> {
    let config = GatewayConfig {
        providers: vec![Provider { base_url: base_url.to_owned(), model: "local".into(), api_key_env: None }],
        timeout_ms: 120_000,
        cache_prompt: repeatable.then_some(false),
        ..GatewayConfig::default()
    };
    let gateway = Gateway::new(config, |_| None).map_err(anyhow::Error::msg)?;
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    Ok(Arc::new(ServedModel { runtime, gateway }))
}

/// The model a switcher with `policy` asks: the one served at `base_url` for `llm` (see [`served`]), none
/// for the other policies.
pub fn for_policy(
    base_url: Option<&str>,
    policy: PolicyKind,
    repeatable: bool,
) -> anyhow::Result<Option<Arc<dyn Model>>> {
    match (base_url, policy) {
        (Some(url), PolicyKind::Llm) => served(url, repeatable).map(Some),
        _ => Ok(None),
    }
}

impl Model for ServedModel {
    fn complete<'a>(
        &'a self,
        messages: &'a [Message],
        name: &'a str,
        schema: &'a Value,
    ) -> BoxFuture<'a, Result<Completion, LlmError>> {
        Box::pin(async move { self.runtime.block_on(self.gateway.complete(messages, name, schema)) })
    }
}

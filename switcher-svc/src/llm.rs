//! The LLM gateway: OpenAI-compatible `/chat/completions` with SSE streaming, so the time to the first
//! token is measured, and output constrained by a JSON schema. One deadline bounds a whole call, retries
//! included (a decision is worth nothing once the planner finds it stale); transport errors, 429 and 5xx
//! are retried with exponential backoff, other statuses are not. With a second provider, a call still
//! unanswered after `hedge_after_ms` is also sent there and the first answer wins. API keys are read
//! from the environment variables the settings name, once, and never logged or printed.

use std::time::{Duration, Instant};

use lap_switcher::model::{BoxFuture, Model};
use lap_switcher::model::{Completion, LlmError, Message};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

/// Most bytes of answer content accepted from one call.
pub const MAX_CONTENT: usize = 16 * 1024;

/// An OpenAI-compatible endpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Provider {
    /// Up to and including the API version, e.g. `http://127.0.0.1:8080/v1`.
    pub base_url: String,
    pub model: String,
    /// The environment variable holding the API key (sent as a bearer token); none for local servers.
    pub api_key_env: Option<String>,
}

impl Default for Provider {
    fn default() -> Self {
        Self { base_url: "http://127.0.0.1:8080/v1".into(), model: "local".into(), api_key_env: None }
    }
}

/// How calls are made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GatewayConfig {
    /// The first is asked; a second is the hedge.
    pub providers: Vec<Provider>,
    /// A whole call, retries included, ms.
    pub timeout_ms: u64,
    /// Attempts after the first.
    pub retries: u32,
    /// Wait before the first retry, doubled for each next one, ms.
    pub backoff_ms: u64,
    /// Ask the second provider too when the first has not answered after this long, ms.
    pub hedge_after_ms: Option<u64>,
    pub max_tokens: u32,
    pub temperature: f64,
    /// llama.cpp's `cache_prompt`, sent only when set. `false` makes the server read the whole prompt on
    /// every call: reusing a cached prefix changes the rounding of the logits, so a greedy answer then
    /// depends on what was asked before. Other APIs may refuse the field.
    pub cache_prompt: Option<bool>,
}

impl Default for GatewayConfig {
    fn default() -> Self {
        Self {
            providers: Vec::new(),
            timeout_ms: 20_000,
            retries: 2,
            backoff_ms: 200,
            hedge_after_ms: None,
            max_tokens: 200,
            temperature: 0.0,
            cache_prompt: None,
        }
    }
}

impl GatewayConfig {
    pub fn validate(&self) -> Result<(), String> {
        if self.providers.is_empty() || self.providers.len() > 2 {
            return Err(format!("llm.providers: {} given, one or two wanted", self.providers.len()));
        }
        for (k, p) in self.providers.iter().enumerate() {
            if !(p.base_url.starts_with("http://") || p.base_url.starts_with("https://")) {
                return Err(format!("llm.providers[{k}].base_url: {:?} is not an http(s) URL", p.base_url));
            }
            if p.model.is_empty() {
                return Err(format!("llm.providers[{k}].model: empty"));
            }
        }
        if self.timeout_ms == 0 {
            return Err("llm.timeout_ms: must be positive".into());
        }
        if self.hedge_after_ms.is_some() && self.providers.len() < 2 {
            return Err("llm.hedge_after_ms: needs a second provider".into());
        }
        if !(0.0..=2.0).contains(&self.temperature) {
            return Err(format!("llm.temperature: {} is outside [0, 2]", self.temperature));
        }
        if self.max_tokens == 0 {
            return Err("llm.max_tokens: must be positive".into());
        }
        Ok(())
    }
}

/// A provider with its key resolved.
struct Endpoint {
    url: String,
    provider: Provider,
    key: Option<String>,
}

impl std::fmt::Debug for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Endpoint").field("url", &self.url).field("key", &self.key.as_ref().map(|_| "<set>")).finish()
    }
}

/// The configured providers behind one call.
#[derive(Debug)]
pub struct Gateway {
    client: reqwest::Client,
    endpoints: Vec<Endpoint>,
    config: GatewayConfig,
}

impl Gateway {
    /// Checks `config` and reads the keys from `env`; a named key that is missing is an error.
    pub fn new(config: GatewayConfig, env: impl Fn(&str) -> Option<String>) -> Result<Self, String> {
        config.validate()?;
        // reqwest is built without a crypto provider of its own; ring is the one zenoh uses too. It lacks
        // the post-quantum key exchanges (hence the deprecation), which the providers' TLS does not need.
        #[allow(deprecated)]
        let _ = rustls::crypto::ring::default_provider().install_default();
        let client = reqwest::Client::builder().build().map_err(|e| format!("the HTTP client: {e}"))?;
        let endpoints = config
            .providers
            .iter()
            .map(|p| {
                let key = match &p.api_key_env {
                    Some(var) => Some(env(var).ok_or_else(|| LlmError::NoKey(var.clone()).to_string())?),
                    None => None,
                };
                let url = format!("{}/chat/completions", p.base_url.trim_end_matches('/'));
                Ok(Endpoint { url, provider: p.clone(), key })
            })
            .collect::<Result<_, String>>()?;
        Ok(Self { client, endpoints, config })
    }

    pub fn config(&self) -> &GatewayConfig {
        &self.config
    }

    /// Asks for a completion of `messages` whose content follows `schema` (a JSON schema named `name`).
    pub async fn complete(&self, messages: &[Message], name: &str, schema: &Value) -> Result<Completion, LlmError> {
        let started = Instant::now();
        let deadline = started + Duration::from_millis(self.config.timeout_ms);
        let primary = self.with_retries(&self.endpoints[0], messages, name, schema, deadline);
        let answer = match (self.endpoints.get(1), self.config.hedge_after_ms) {
            (Some(second), Some(after)) => {
                let hedge = async {
                    tokio::time::sleep(Duration::from_millis(after)).await;
                    self.with_retries(second, messages, name, schema, deadline).await
                };
                tokio::pin!(primary, hedge);
                // The first success wins; a failure waits for the other.
                tokio::select! {
                    first = &mut primary => match first { Ok(c) => Ok(c), Err(_) => hedge.await },
                    second = &mut hedge => match second { Ok(c) => Ok(c), Err(_) => primary.await },
                }
            }
            _ => primary.await,
        };
        answer.map(|c| Completion { total_ms: ms(started.elapsed()), ..c })
    }

    async fn with_retries(
        &self,
        endpoint: &Endpoint,
        messages: &[Message],
        name: &str,
        schema: &Value,
        deadline: Instant,
    ) -> Result<Completion, LlmError> {
        let mut body = json!({
            "model": endpoint.provider.model,
            "messages": messages,
            "stream": true,
            "max_tokens": self.config.max_tokens,
            "temperature": self.config.temperature,
            "response_format": {"type": "json_schema", "json_schema": {"name": name, "strict": true, "schema": schema}},
        });
        if let Some(cache) = self.config.cache_prompt {
            body["cache_prompt"] = json!(cache);
        }
        let body = body.to_string();
        let mut backoff = Duration::from_millis(self.config.backoff_ms);
        let mut attempts = 0;
        loop {
            attempts += 1;
            let left = deadline.saturating_duration_since(Instant::now());
            let result = match tokio::time::timeout(left, self.stream(endpoint, body.clone())).await {
                Ok(result) => result,
                Err(_) => Err(LlmError::Timeout(self.config.timeout_ms)),
            };
            match result {
                Ok((content, ttft_ms)) => {
                    let provider = endpoint.provider.base_url.clone();
                    return Ok(Completion { content, provider, ttft_ms, total_ms: 0.0, attempts });
                }
                Err(e) if e.retryable() && attempts <= self.config.retries && Instant::now() + backoff < deadline => {
                    tokio::time::sleep(backoff).await;
                    backoff *= 2;
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// One request: the streamed content and the time to its first non-empty piece, ms.
    async fn stream(&self, endpoint: &Endpoint, body: String) -> Result<(String, f64), LlmError> {
        let sent = Instant::now();
        let mut request = self
            .client
            .post(&endpoint.url)
            .header("content-type", "application/json")
            .header("accept", "text/event-stream")
            .body(body);
        if let Some(key) = &endpoint.key {
            request = request.bearer_auth(key);
        }
        let transport = |e: reqwest::Error| LlmError::Transport(e.without_url().to_string());
        let mut response = request.send().await.map_err(transport)?;
        let status = response.status();
        if !status.is_success() {
            let mut body = response.text().await.unwrap_or_default();
            body.truncate(body.floor_char_boundary(300));
            return Err(LlmError::Status { status: status.as_u16(), body });
        }
        let mut events = Sse::default();
        let mut ttft = None;
        while let Some(chunk) = response.chunk().await.map_err(transport)? {
            events.feed(&chunk)?;
            if ttft.is_none() && !events.content.is_empty() {
                ttft = Some(ms(sent.elapsed()));
            }
            if events.done {
                break;
            }
        }
        if !events.done {
            return Err(LlmError::Stream("ended before [DONE] or a finish reason".into()));
        }
        Ok((events.content, ttft.unwrap_or_else(|| ms(sent.elapsed()))))
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// A server-sent event stream of chat completion chunks, fed as bytes arrive.
#[derive(Debug, Default)]
struct Sse {
    pending: Vec<u8>,
    content: String,
    done: bool,
}

impl Sse {
    fn feed(&mut self, bytes: &[u8]) -> Result<(), LlmError> {
        self.pending.extend_from_slice(bytes);
        while let Some(end) = self.pending.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = self.pending.drain(..=end).collect();
            let line = std::str::from_utf8(&line).map_err(|_| LlmError::Stream("not UTF-8".into()))?.trim_end();
            // Comments (`:`), blank separators and other fields carry no content.
            let Some(data) = line.strip_prefix("data:") else { continue };
            self.data(data.trim_start())?;
        }
        if self.pending.len() > MAX_CONTENT {
            return Err(LlmError::Stream(format!("a line longer than {MAX_CONTENT} bytes")));
        }
        Ok(())
    }

    fn data(&mut self, data: &str) -> Result<(), LlmError> {
        if data == "[DONE]" {
            self.done = true;
            return Ok(());
        }
        let chunk: Value = serde_json::from_str(data).map_err(|e| LlmError::Stream(format!("a chunk: {e}")))?;
        if let Some(error) = chunk.get("error") {
            return Err(LlmError::Stream(format!("the server: {error}")));
        }
        let Some(choice) = chunk.get("choices").and_then(|c| c.get(0)) else { return Ok(()) };
        if let Some(piece) = choice.pointer("/delta/content").and_then(Value::as_str) {
            if self.content.len() + piece.len() > MAX_CONTENT {
                return Err(LlmError::Stream(format!("content longer than {MAX_CONTENT} bytes")));
            }
            self.content.push_str(piece);
        }
        if choice.get("finish_reason").is_some_and(|r| !r.is_null()) {
            self.done = true;
        }
        Ok(())
    }
}

impl Model for Gateway {
    fn complete<'a>(
        &'a self,
        messages: &'a [Message],
        name: &'a str,
        schema: &'a Value,
    ) -> BoxFuture<'a, Result<Completion, LlmError>> {
        Box::pin(Gateway::complete(self, messages, name, schema))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const STREAM: &str = concat!(
        ": keep-alive\n\n",
        "data: {\"choices\":[{\"delta\":{\"role\":\"assistant\",\"content\":null}}]}\n\n",
        "data: {\"choices\":[{\"delta\":{\"content\":\"{\\\"mode\\\"\"}}]}\r\n\r\n",
        "data: {\"choices\":[{\"delta\":{\"content\":\": \\\"sa\\\"}\"},\"finish_reason\":\"stop\"}]}\n\n",
        "data: [DONE]\n\n",
    );

    #[test]
    fn events_split_across_chunks_join() {
        for cut in [1, 7, 64, STREAM.len()] {
            let mut sse = Sse::default();
            for piece in STREAM.as_bytes().chunks(cut) {
                sse.feed(piece).unwrap();
            }
            assert_eq!(sse.content, r#"{"mode": "sa"}"#, "cut {cut}");
            assert!(sse.done);
        }
    }

    #[test]
    fn server_errors_and_garbage_in_the_stream_are_errors() {
        let mut sse = Sse::default();
        assert!(matches!(sse.feed(b"data: {\"error\":{\"message\":\"busy\"}}\n"), Err(LlmError::Stream(_))));
        let mut sse = Sse::default();
        assert!(matches!(sse.feed(b"data: {not json\n"), Err(LlmError::Stream(_))));
        let mut sse = Sse::default();
        let long =
            format!("data: {{\"choices\":[{{\"delta\":{{\"content\":\"{}\"}}}}]}}\n", "x".repeat(MAX_CONTENT + 1));
        assert!(matches!(sse.feed(long.as_bytes()), Err(LlmError::Stream(_))));
    }

    proptest::proptest! {
        /// A mutated stream, fed in two pieces: an error or content within its bound, never a panic.
        #[test]
        fn streams_never_panic(bytes in lap_proto::fuzz::mutated(vec![STREAM.as_bytes().to_vec()]), cut: usize) {
            let mut sse = Sse::default();
            let (first, second) = bytes.split_at(cut % (bytes.len() + 1));
            if sse.feed(first).and_then(|()| sse.feed(second)).is_ok() {
                proptest::prop_assert!(sse.content.len() <= MAX_CONTENT);
            }
        }
    }

    #[test]
    fn settings_are_checked_and_keys_come_from_the_environment() {
        let one = |p: Provider| GatewayConfig { providers: vec![p], ..GatewayConfig::default() };
        assert!(GatewayConfig::default().validate().is_err());
        let bad_url = one(Provider { base_url: "localhost:8080".into(), ..Provider::default() });
        assert!(bad_url.validate().unwrap_err().contains("base_url"));
        let hedge = GatewayConfig { hedge_after_ms: Some(100), ..one(Provider::default()) };
        assert!(hedge.validate().unwrap_err().contains("second provider"));
        let keyed = one(Provider { api_key_env: Some("LAP_TEST_KEY".into()), ..Provider::default() });
        assert!(Gateway::new(keyed.clone(), |_| None).unwrap_err().contains("LAP_TEST_KEY"));
        let gateway = Gateway::new(keyed, |_| Some("secret-value".into())).unwrap();
        assert!(!format!("{gateway:?}").contains("secret-value"));
    }
}

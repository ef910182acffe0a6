//! What the `llm` policy asks a language model, and the trait a model sits behind: the engine here needs
//! no network stack, switcher-svc's gateway (`llm` there) is the model over HTTP.

use std::future::Future;
use std::pin::Pin;

use serde::Serialize;
use serde_json::Value;

/// A future a [`Model`] returns.
pub type BoxFuture<'a, T> = Pin<Box<dyn Future<Output = T> + Send + 'a>>;

/// A language model with chat completions under a JSON schema.
pub trait Model: Send + Sync + std::fmt::Debug {
    /// A completion of `messages` whose content follows `schema` (a JSON schema named `name`).
    fn complete<'a>(
        &'a self,
        messages: &'a [Message],
        name: &'a str,
        schema: &'a Value,
    ) -> BoxFuture<'a, Result<Completion, LlmError>>;
}

/// One chat message.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Message {
    pub role: &'static str,
    pub content: String,
}

/// A finished answer.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Completion {
    pub content: String,
    /// The provider's base URL.
    pub provider: String,
    /// Request sent to the first non-empty content, ms (of the attempt that answered).
    pub ttft_ms: f64,
    /// The whole call, ms.
    pub total_ms: f64,
    /// Attempts made on the provider that answered.
    pub attempts: u32,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LlmError {
    #[error("no answer within {0} ms")]
    Timeout(u64),
    #[error("HTTP {status}: {body}")]
    Status { status: u16, body: String },
    #[error("transport: {0}")]
    Transport(String),
    #[error("the stream: {0}")]
    Stream(String),
    #[error("the environment variable {0} holding the API key is not set")]
    NoKey(String),
}

impl LlmError {
    /// A stable short code for counters.
    pub fn code(&self) -> &'static str {
        match self {
            Self::Timeout(_) => "llm_timeout",
            Self::Status { .. } => "llm_status",
            Self::Transport(_) => "llm_transport",
            Self::Stream(_) => "llm_stream",
            Self::NoKey(_) => "llm_no_key",
        }
    }

    /// Whether another attempt may succeed: transport and stream failures, 429 and 5xx.
    pub fn retryable(&self) -> bool {
        match self {
            Self::Status { status, .. } => *status == 429 || *status >= 500,
            Self::Transport(_) | Self::Stream(_) => true,
            Self::Timeout(_) | Self::NoKey(_) => false,
        }
    }
}

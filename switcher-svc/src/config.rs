//! The switcher's settings: built-in defaults, then a JSON file, then `LAP_*` environment overrides, then
//! the `--zenoh-*` flags, checked before anything starts (as the planner service's).

use std::path::{Path, PathBuf};

use lap_planner::plan::Decision;
use lap_svc::settings::{ConfigError, ZenohArgs, read_json};
use serde::{Deserialize, Serialize};

use crate::llm::{GatewayConfig, Provider};
use crate::qdrant::QdrantConfig;
use lap_switcher::embed::ModelFiles;
use lap_switcher::memory::Retrieval;
use lap_switcher::outcome::Valuation;
use lap_switcher::policy::PolicyKind;

/// The admin HTTP endpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdminConfig {
    /// Socket address; loopback by default, so nothing is exposed unless asked.
    pub listen: String,
    /// The environment variable holding the bearer token writes need; without it writes are refused.
    pub token_env: String,
    /// Largest request body accepted, bytes (larger: 413).
    pub max_body_bytes: usize,
    /// Requests answered a second, all routes together; beyond that, after a burst of one second's worth,
    /// 429 (counted as `admin_rate_limited`).
    pub max_requests_per_s: f64,
}

impl Default for AdminConfig {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:8090".into(),
            token_env: "LAP_ADMIN_TOKEN".into(),
            max_body_bytes: 256 * 1024,
            max_requests_per_s: 100.0,
        }
    }
}

/// Which vehicles a replica answers: replicas with the same `count` and indices 0..count split any fleet
/// between them, each vehicle to exactly one (by a hash of its id, stable across restarts and machines).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

impl Default for Shard {
    fn default() -> Self {
        Self { index: 0, count: 1 }
    }
}

impl Shard {
    pub fn serves(&self, vehicle: &str) -> bool {
        // FNV-1a: fixed, unlike std's hasher, which may change between releases.
        let hash =
            vehicle.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3));
        hash % u64::from(self.count.max(1)) == u64::from(self.index)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SwitcherConfig {
    pub zenoh: ZenohArgs,
    /// `llm`, `rag` (the default: no language model needed), `rule`, `random` or `fixed`.
    pub policy: PolicyKind,
    /// The `fixed` policy's one command, e.g. `"fd/acc"`.
    pub fixed: Option<Decision>,
    /// What scenes are compared by: `features` (default) or `text` (needs `embedding`).
    pub retrieval: Retrieval,
    /// Experiences retrieved per scene.
    pub top_k: usize,
    /// What the `rag` policy values a command's outcome by: `speed_weight_s`, `penalty_m` and
    /// `cpu_price_m_per_ms` (0 by default: compute is free).
    pub value: Valuation,
    /// The experience log; an empty or new one is filled from the shipped seed set.
    pub experiences: PathBuf,
    /// The embedding model's files (`text` retrieval).
    pub embedding: Option<ModelFiles>,
    /// The Qdrant collection the index lives in (a fleet's replicas share it); none: exact search in
    /// process.
    pub qdrant: Option<QdrantConfig>,
    /// The language model (`llm` policy).
    pub llm: Option<GatewayConfig>,
    pub admin: AdminConfig,
    /// Vehicles served at once; scenes of more are refused and counted.
    pub max_vehicles: usize,
    /// A vehicle with no scene for this long, s, loses its queue (counted `vehicles_evicted`) when a new
    /// vehicle arrives, so vehicles that come and go never fill `max_vehicles`.
    pub vehicle_idle_s: f64,
    /// Decisions kept for `/api/decisions`.
    pub history: usize,
    /// The vehicles this replica answers (scenes of others are counted as `other_shard`).
    pub shard: Shard,
}

impl Default for SwitcherConfig {
    fn default() -> Self {
        Self {
            zenoh: ZenohArgs::default(),
            policy: PolicyKind::Rag,
            fixed: None,
            retrieval: Retrieval::Features,
            top_k: 5,
            value: Valuation::default(),
            experiences: "lap-experiences.jsonl".into(),
            embedding: None,
            qdrant: None,
            llm: None,
            admin: AdminConfig::default(),
            max_vehicles: 64,
            vehicle_idle_s: 30.0,
            history: 500,
            shard: Shard::default(),
        }
    }
}

impl SwitcherConfig {
    /// Defaults, then `file` (JSON, every field optional), then the `LAP_*` variables in `env`.
    pub fn load(file: Option<&Path>, env: impl IntoIterator<Item = (String, String)>) -> Result<Self, ConfigError> {
        let mut config: Self = read_json(file)?;
        for (name, value) in env {
            config.apply_env(&name, &value)?;
        }
        Ok(config)
    }

    fn apply_env(&mut self, name: &str, value: &str) -> Result<(), ConfigError> {
        match name {
            "LAP_SWITCHER_POLICY" => self.policy = word(name, value)?,
            "LAP_SWITCHER_FIXED" => {
                self.fixed = Some(value.parse().map_err(|why| ConfigError::Env(name.into(), why))?);
            }
            "LAP_SWITCHER_RETRIEVAL" => self.retrieval = word(name, value)?,
            "LAP_SWITCHER_EXPERIENCES" => self.experiences = value.into(),
            "LAP_QDRANT_URL" if value.is_empty() => self.qdrant = None,
            "LAP_QDRANT_URL" => self.qdrant.get_or_insert_with(QdrantConfig::default).url = value.into(),
            "LAP_ADMIN_LISTEN" => self.admin.listen = value.into(),
            "LAP_SWITCHER_SHARD" => self.shard = shard(name, value)?,
            "LAP_LLM_BASE_URL" => provider(self).base_url = value.into(),
            "LAP_LLM_MODEL" => provider(self).model = value.into(),
            "LAP_LLM_API_KEY_ENV" => provider(self).api_key_env = Some(value.into()),
            _ => self.zenoh.apply_env(name, value)?,
        }
        Ok(())
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let invalid = |field, why: String| Err(ConfigError::Invalid(field, why));
        if !(1..=50).contains(&self.top_k) {
            return invalid("top_k", format!("must be within [1, 50], got {}", self.top_k));
        }
        if self.retrieval == Retrieval::Text && self.embedding.is_none() {
            return invalid("embedding", "text retrieval needs the model's files".into());
        }
        if let Some(qdrant) = &self.qdrant {
            qdrant.validate().map_err(|why| ConfigError::Invalid("qdrant", why))?;
        }
        match (&self.llm, self.policy) {
            (None, PolicyKind::Llm) => return invalid("llm", "policy llm needs a provider".into()),
            (Some(llm), _) => llm.validate().map_err(|why| ConfigError::Invalid("llm", why))?,
            _ => {}
        }
        if self.policy == PolicyKind::Fixed && self.fixed.is_none() {
            return invalid("fixed", "policy fixed needs its command, e.g. \"fd/acc\"".into());
        }
        if self.admin.listen.parse::<std::net::SocketAddr>().is_err() {
            return invalid("admin.listen", format!("{:?} is not a socket address", self.admin.listen));
        }
        if self.admin.max_body_bytes < 1024 {
            return invalid("admin.max_body_bytes", "must be at least 1024".into());
        }
        if !(self.admin.max_requests_per_s.is_finite() && self.admin.max_requests_per_s >= 1.0) {
            return invalid("admin.max_requests_per_s", "must be a number of at least 1".into());
        }
        if !(self.vehicle_idle_s.is_finite() && (0.01..=86_400.0).contains(&self.vehicle_idle_s)) {
            return invalid("vehicle_idle_s", format!("must be within [0.01, 86400], got {}", self.vehicle_idle_s));
        }
        if !(1..=10_000).contains(&self.max_vehicles) {
            return invalid("max_vehicles", format!("must be within [1, 10000], got {}", self.max_vehicles));
        }
        if self.shard.count == 0 || self.shard.index >= self.shard.count {
            return invalid("shard", format!("index {} of count {}", self.shard.index, self.shard.count));
        }
        if !(1..=100_000).contains(&self.history) {
            return invalid("history", format!("must be within [1, 100000], got {}", self.history));
        }
        Ok(())
    }
}

/// `INDEX/COUNT`, e.g. `1/3`.
fn shard(name: &str, value: &str) -> Result<Shard, ConfigError> {
    let bad = || ConfigError::Env(name.into(), format!("{value:?} is not INDEX/COUNT"));
    let (index, count) = value.split_once('/').ok_or_else(bad)?;
    Ok(Shard { index: index.trim().parse().map_err(|_| bad())?, count: count.trim().parse().map_err(|_| bad())? })
}

/// The first LLM provider, made if there is none yet.
fn provider(config: &mut SwitcherConfig) -> &mut Provider {
    let llm = config.llm.get_or_insert_with(GatewayConfig::default);
    if llm.providers.is_empty() {
        llm.providers.push(Provider::default());
    }
    &mut llm.providers[0]
}

/// A setting named by one word, e.g. `rag`.
fn word<T: serde::de::DeserializeOwned>(name: &str, value: &str) -> Result<T, ConfigError> {
    serde_json::from_value(value.into()).map_err(|e| ConfigError::Env(name.into(), e.to_string()))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn env(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect()
    }

    #[test]
    fn the_defaults_are_valid_and_the_environment_configures_an_llm() {
        SwitcherConfig::default().validate().unwrap();
        let config = SwitcherConfig::load(
            None,
            env(&[("LAP_SWITCHER_POLICY", "llm"), ("LAP_LLM_BASE_URL", "http://127.0.0.1:9/v1"), ("HOME", "/")]),
        )
        .unwrap();
        config.validate().unwrap();
        assert_eq!(config.policy, PolicyKind::Llm);
        assert_eq!(config.llm.unwrap().providers[0].base_url, "http://127.0.0.1:9/v1");
    }

    #[test]
    fn shards_split_a_fleet_with_each_vehicle_in_exactly_one() {
        let config = SwitcherConfig::load(None, env(&[("LAP_SWITCHER_SHARD", "2/3")])).unwrap();
        assert_eq!(config.shard, Shard { index: 2, count: 3 });
        let vehicles: Vec<String> = (0..300).map(|k| format!("car_{k}")).collect();
        let shards: Vec<Shard> = (0..3).map(|index| Shard { index, count: 3 }).collect();
        for v in &vehicles {
            assert_eq!(shards.iter().filter(|s| s.serves(v)).count(), 1, "{v}");
        }
        let first = vehicles.iter().filter(|v| shards[0].serves(v)).count();
        assert!((70..130).contains(&first), "{first} of 300 in one shard");
        assert!(Shard::default().serves("anything"));
        let err = |c: SwitcherConfig| c.validate().unwrap_err().to_string();
        assert!(
            err(SwitcherConfig { shard: Shard { index: 3, count: 3 }, ..SwitcherConfig::default() })
                .starts_with("shard")
        );
        assert!(SwitcherConfig::load(None, env(&[("LAP_SWITCHER_SHARD", "3")])).is_err());
    }

    #[test]
    fn settings_that_cannot_work_are_named() {
        let err = |c: SwitcherConfig| c.validate().unwrap_err().to_string();
        assert!(err(SwitcherConfig { policy: PolicyKind::Llm, ..SwitcherConfig::default() }).starts_with("llm"));
        assert!(
            err(SwitcherConfig { retrieval: Retrieval::Text, ..SwitcherConfig::default() }).starts_with("embedding")
        );
        let admin = AdminConfig { listen: "localhost".into(), ..AdminConfig::default() };
        assert!(err(SwitcherConfig { admin, ..SwitcherConfig::default() }).starts_with("admin.listen"));
        let e = SwitcherConfig::load(None, env(&[("LAP_SWITCHER_POLICY", "oracle")])).unwrap_err().to_string();
        assert!(e.contains("LAP_SWITCHER_POLICY"), "{e}");
        let fixed = |pairs: &[(&str, &str)]| SwitcherConfig::load(None, env(pairs));
        let config = fixed(&[("LAP_SWITCHER_POLICY", "fixed")]).expect("loads");
        assert!(config.validate().unwrap_err().to_string().starts_with("fixed"));
        let config = fixed(&[("LAP_SWITCHER_POLICY", "fixed"), ("LAP_SWITCHER_FIXED", "sa/acc")]).expect("loads");
        config.validate().expect("a fixed command");
        assert_eq!(config.fixed.map(|d| d.to_string()).as_deref(), Some("sa/acc"));
        let e = fixed(&[("LAP_SWITCHER_FIXED", "sa/fast")]).unwrap_err().to_string();
        assert!(e.contains("LAP_SWITCHER_FIXED"), "{e}");
        let qdrant = |url: &str| QdrantConfig { url: url.into(), ..QdrantConfig::default() };
        assert!(
            err(SwitcherConfig { qdrant: Some(qdrant("qdrant:6334")), ..SwitcherConfig::default() })
                .starts_with("qdrant")
        );
        let set = SwitcherConfig::load(None, env(&[("LAP_QDRANT_URL", "http://q:6334")])).unwrap();
        assert_eq!(set.qdrant, Some(qdrant("http://q:6334")));
        assert_eq!(SwitcherConfig::load(None, env(&[("LAP_QDRANT_URL", "")])).unwrap().qdrant, None);
    }
}

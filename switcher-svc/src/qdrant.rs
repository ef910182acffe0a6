//! The experience index on a Qdrant collection, for fleets: the switcher's replicas share one collection,
//! so an experience put through one replica is retrieved by all. Each point holds its whole experience as
//! payload (a replica's hits need not be in its own log), which also makes every field, `mode` and `speed`
//! among them, usable in Qdrant's filters. The calls block, as the log's writes do (the memory is used
//! from blocking threads), on a small runtime of the index's own.

use std::time::Duration;

use qdrant_client::Qdrant;
use qdrant_client::qdrant::{
    CountPointsBuilder, CreateCollectionBuilder, DeletePointsBuilder, Distance, PointStruct, PointsIdsList, Query,
    QueryPointsBuilder, UpsertPointsBuilder, VectorParamsBuilder, vectors_config,
};
use qdrant_client::{Payload, QdrantError};
use serde::{Deserialize, Serialize};

use lap_switcher::experience::Experience;
use lap_switcher::index::{Found, Index, IndexError, unit};

/// Where the collection is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QdrantConfig {
    /// Qdrant's gRPC endpoint (port 6334 by default).
    pub url: String,
    /// The collection, made on first use with the vector size of the retrieval.
    pub collection: String,
    /// The environment variable holding the API key, if the server wants one (never logged).
    pub api_key_env: Option<String>,
    /// Longest wait for one call, ms; beyond it the call fails and the decision falls back.
    pub timeout_ms: u64,
}

impl Default for QdrantConfig {
    fn default() -> Self {
        Self {
            url: "http://127.0.0.1:6334".into(),
            collection: "lap-experiences".into(),
            api_key_env: None,
            timeout_ms: 2000,
        }
    }
}

impl QdrantConfig {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.url.starts_with("http://") || self.url.starts_with("https://")) {
            return Err(format!("url {:?} is not http:// or https://", self.url));
        }
        let name_ok = |c: char| c.is_ascii_alphanumeric() || c == '-' || c == '_';
        if self.collection.is_empty() || self.collection.len() > 255 || !self.collection.chars().all(name_ok) {
            return Err(format!("collection {:?}: 1-255 letters, digits, '-' or '_'", self.collection));
        }
        if !(10..=60_000).contains(&self.timeout_ms) {
            return Err(format!("timeout_ms must be within [10, 60000], got {}", self.timeout_ms));
        }
        Ok(())
    }
}

pub struct QdrantIndex {
    client: Qdrant,
    collection: String,
    dimension: usize,
    /// `None` only while dropping.
    runtime: Option<tokio::runtime::Runtime>,
}

impl std::fmt::Debug for QdrantIndex {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("QdrantIndex")
            .field("url", &self.client.config.uri)
            .field("collection", &self.collection)
            .field("dimension", &self.dimension)
            .finish()
    }
}

impl QdrantIndex {
    /// Connects, makes the collection for vectors of `dimension` values if there is none, and refuses one
    /// made for another size.
    pub fn connect(config: &QdrantConfig, dimension: usize) -> Result<Self, IndexError> {
        let api_key = match &config.api_key_env {
            Some(var) => Some(
                std::env::var(var).map_err(|_| IndexError::Backend(format!("qdrant.api_key_env: {var} is not set")))?,
            ),
            None => None,
        };
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| IndexError::Backend(format!("a runtime for the Qdrant client: {e}")))?;
        let client = Qdrant::from_url(&config.url)
            .api_key(api_key)
            .timeout(Duration::from_millis(config.timeout_ms))
            .connect_timeout(Duration::from_millis(config.timeout_ms))
            .skip_compatibility_check()
            .build()
            .map_err(backend)?;
        let index = Self { client, collection: config.collection.clone(), dimension, runtime: Some(runtime) };
        index.block_on(index.ensure_collection()).map_err(|e| match e {
            IndexError::Backend(why) => IndexError::Backend(format!("Qdrant at {}: {why}", config.url)),
            other => other,
        })?;
        Ok(index)
    }

    async fn ensure_collection(&self) -> Result<(), IndexError> {
        let client = &self.client;
        if !client.collection_exists(&self.collection).await.map_err(backend)? {
            let vectors = VectorParamsBuilder::new(self.dimension as u64, Distance::Cosine);
            let create = CreateCollectionBuilder::new(&self.collection).vectors_config(vectors);
            client.create_collection(create).await.map_err(backend)?;
            return Ok(());
        }
        let info = client.collection_info(&self.collection).await.map_err(backend)?;
        let params = info.result.and_then(|i| i.config).and_then(|c| c.params).and_then(|p| p.vectors_config);
        match params.and_then(|v| v.config) {
            Some(vectors_config::Config::Params(p))
                if p.size == self.dimension as u64 && p.distance == i32::from(Distance::Cosine) =>
            {
                Ok(())
            }
            Some(vectors_config::Config::Params(p)) => Err(IndexError::Backend(format!(
                "collection {} holds vectors of {} values by {:?}, this retrieval's are {} by cosine",
                self.collection,
                p.size,
                Distance::try_from(p.distance).unwrap_or(Distance::UnknownDistance),
                self.dimension
            ))),
            _ => Err(IndexError::Backend(format!("collection {} has no single unnamed vector", self.collection))),
        }
    }

    fn block_on<T>(&self, call: impl Future<Output = T>) -> T {
        self.runtime.as_ref().expect("the runtime lives until drop").block_on(call)
    }
}

impl Drop for QdrantIndex {
    fn drop(&mut self) {
        // Dropping a runtime waits for its tasks, which an async caller's thread may not do.
        if let Some(runtime) = self.runtime.take() {
            runtime.shutdown_background();
        }
    }
}

impl Index for QdrantIndex {
    fn put(&self, batch: &[(&Experience, &[f32])]) -> Result<(), IndexError> {
        let point = |(experience, vector): &(&Experience, &[f32])| {
            let payload = serde_json::to_value(experience)
                .map_err(|e| IndexError::Backend(e.to_string()))
                .and_then(|v| Payload::try_from(v).map_err(backend))?;
            Ok(PointStruct::new(experience.id, unit(vector, self.dimension)?, payload))
        };
        let points = batch.iter().map(point).collect::<Result<Vec<_>, IndexError>>()?;
        let upsert = UpsertPointsBuilder::new(&self.collection, points).wait(true);
        self.block_on(self.client.upsert_points(upsert)).map_err(backend)?;
        Ok(())
    }

    fn delete(&self, id: u64) -> Result<(), IndexError> {
        let ids = PointsIdsList { ids: vec![id.into()] };
        let delete = DeletePointsBuilder::new(&self.collection).points(ids).wait(true);
        self.block_on(self.client.delete_points(delete)).map_err(backend)?;
        Ok(())
    }

    fn is_empty(&self) -> Result<bool, IndexError> {
        let count = self.block_on(self.client.count(CountPointsBuilder::new(&self.collection).exact(true)));
        Ok(count.map_err(backend)?.result.is_none_or(|c| c.count == 0))
    }

    fn nearest(&self, query: &[f32], k: usize) -> Result<Vec<Found>, IndexError> {
        let query = Query::new_nearest(unit(query, self.dimension)?);
        let request = QueryPointsBuilder::new(&self.collection).query(query).limit(k as u64).with_payload(true);
        let points = self.block_on(self.client.query(request)).map_err(backend)?.result;
        points
            .into_iter()
            .map(|point| {
                let experience: Experience = Payload::from(point.payload)
                    .deserialize()
                    .map_err(|e| IndexError::Backend(format!("a point whose payload is no experience: {e}")))?;
                experience.validate().map_err(|e| IndexError::Backend(format!("point {}: {e}", experience.id)))?;
                Ok(Found { id: experience.id, similarity: point.score, experience: Some(experience) })
            })
            .collect()
    }
}

fn backend(e: QdrantError) -> IndexError {
    IndexError::Backend(e.to_string())
}

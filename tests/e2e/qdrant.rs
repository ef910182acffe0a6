//! The Qdrant backend through the real client, over gRPC on loopback, against Qdrant's own engine: no
//! Qdrant server can be installed here, so the test serves Qdrant's gRPC API (the service definitions
//! qdrant-client ships) with `qdrant-edge`, the in-process engine of the same code base, behind it. The
//! calls the backend makes, the collection's schema (vector size, cosine) and a filter over the payload
//! it writes are therefore Qdrant's.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use lap_proto::{Mode, SceneSnapshot, SpeedCommand};
use lap_switcher::experience::Experience;
use lap_switcher::index::IndexError;
use lap_switcher::memory::{Backend, Memory, Retrieval};
use lap_switcher::{scene, seed};
use qdrant_client::qdrant::collections_server::{Collections, CollectionsServer};
use qdrant_client::qdrant::points_server::{Points, PointsServer};
use qdrant_client::qdrant::qdrant_server::{Qdrant, QdrantServer};
use qdrant_client::qdrant::{self as grpc, condition, r#match, point_id, points_selector, query, vector_input};
use qdrant_edge as edge;
use serde_json::{Value as Json, json};
use switcher_svc::config::SwitcherConfig;
use switcher_svc::qdrant::{QdrantConfig, QdrantIndex};
use tonic::{Request, Response, Status};

use crate::switcher::{SwitcherService, TOKEN, closing_scene, decision_peer, http};

/// Qdrant's gRPC API on a loopback port the OS gave, each collection an `EdgeShard` under `dir`; stops with
/// the runtime.
struct Server {
    runtime: tokio::runtime::Runtime,
    url: String,
}

impl Server {
    fn start(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("lap-qdrant-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("temp dir");
        let engine = std::sync::Arc::new(Engine { dir, shards: Mutex::default() });
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().expect("rt");
        let listener = runtime.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).expect("a loopback port");
        let address: SocketAddr = listener.local_addr().expect("its address");
        runtime.spawn(
            tonic::transport::Server::builder()
                .add_service(QdrantServer::from_arc(engine.clone()))
                .add_service(CollectionsServer::from_arc(engine.clone()))
                .add_service(PointsServer::from_arc(engine))
                .serve_with_incoming(tonic::transport::server::TcpIncoming::from(listener)),
        );
        Self { runtime, url: format!("http://{address}") }
    }

    fn config(&self, collection: &str) -> QdrantConfig {
        QdrantConfig { url: self.url.clone(), collection: collection.into(), ..QdrantConfig::default() }
    }

    fn client(&self) -> qdrant_client::Qdrant {
        qdrant_client::Qdrant::from_url(&self.url).skip_compatibility_check().build().expect("client")
    }

    /// Points in `collection` matching `filter`, asked through the client.
    fn count(&self, collection: &str, filter: Option<grpc::Filter>) -> u64 {
        let mut request = grpc::CountPointsBuilder::new(collection).exact(true);
        if let Some(filter) = filter {
            request = request.filter(filter);
        }
        let counted = self.runtime.block_on(self.client().count(request)).expect("counts");
        counted.result.expect("a result").count
    }
}

struct Engine {
    dir: PathBuf,
    /// Each collection's shard and the vectors it was made for.
    shards: Mutex<HashMap<String, (edge::EdgeShard, grpc::VectorParams)>>,
}

impl Engine {
    fn with<T>(
        &self,
        collection: &str,
        f: impl FnOnce(&edge::EdgeShard) -> edge::OperationResult<T>,
    ) -> Result<T, Status> {
        let shards = self.shards.lock().expect("lock");
        let (shard, _) = shards.get(collection).ok_or_else(|| Status::not_found(format!("no {collection}")))?;
        f(shard).map_err(|e| Status::invalid_argument(e.to_string()))
    }
}

fn unused<T>(rpc: &str) -> Result<Response<T>, Status> {
    Err(Status::unimplemented(format!("{rpc} is not served by this test")))
}

/// A service trait's impl for `Engine`: the methods written out, and those the backend does not call,
/// which answer "unimplemented".
macro_rules! serve {
    ($service:ident { $($used:tt)* } unused { $($name:ident($request:ident) -> $reply:ident;)* }) => {
        #[tonic::async_trait]
        impl $service for Engine {
            $($used)*
            $(async fn $name(&self, _: Request<grpc::$request>) -> Result<Response<grpc::$reply>, Status> {
                unused(stringify!($name))
            })*
        }
    };
}

#[tonic::async_trait]
impl Qdrant for Engine {
    async fn health_check(
        &self,
        _: Request<grpc::HealthCheckRequest>,
    ) -> Result<Response<grpc::HealthCheckReply>, Status> {
        Ok(Response::new(grpc::HealthCheckReply {
            title: "qdrant-edge 0.7.2 behind Qdrant's gRPC API".into(),
            version: "1.20.0".into(),
            commit: None,
        }))
    }
}

serve! { Collections {
    async fn collection_exists(
        &self,
        request: Request<grpc::CollectionExistsRequest>,
    ) -> Result<Response<grpc::CollectionExistsResponse>, Status> {
        let exists = self.shards.lock().expect("lock").contains_key(&request.into_inner().collection_name);
        Ok(Response::new(grpc::CollectionExistsResponse {
            result: Some(grpc::CollectionExists { exists }),
            time: 0.0,
        }))
    }

    async fn create(
        &self,
        request: Request<grpc::CreateCollection>,
    ) -> Result<Response<grpc::CollectionOperationResponse>, Status> {
        let request = request.into_inner();
        let Some(grpc::vectors_config::Config::Params(params)) = request.vectors_config.and_then(|v| v.config) else {
            return Err(Status::invalid_argument("one unnamed vector, please"));
        };
        let distance = match grpc::Distance::try_from(params.distance) {
            Ok(grpc::Distance::Cosine) => edge::Distance::Cosine,
            Ok(grpc::Distance::Euclid) => edge::Distance::Euclid,
            Ok(grpc::Distance::Dot) => edge::Distance::Dot,
            Ok(grpc::Distance::Manhattan) => edge::Distance::Manhattan,
            _ => return Err(Status::invalid_argument("unknown distance")),
        };
        let config = edge::EdgeConfigBuilder::new()
            .vector(edge::DEFAULT_VECTOR_NAME, edge::EdgeVectorParamsBuilder::new(params.size as usize, distance).build())
            .build();
        let mut shards = self.shards.lock().expect("lock");
        if shards.contains_key(&request.collection_name) {
            return Err(Status::already_exists(request.collection_name));
        }
        let dir = self.dir.join(&request.collection_name);
        std::fs::create_dir_all(&dir).map_err(|e| Status::internal(e.to_string()))?;
        let shard = edge::EdgeShard::new(&dir, config).map_err(|e| Status::internal(e.to_string()))?;
        shards.insert(request.collection_name, (shard, params));
        Ok(Response::new(grpc::CollectionOperationResponse { result: true, time: 0.0 }))
    }

    async fn get(
        &self,
        request: Request<grpc::GetCollectionInfoRequest>,
    ) -> Result<Response<grpc::GetCollectionInfoResponse>, Status> {
        let name = request.into_inner().collection_name;
        let params = self.shards.lock().expect("lock").get(&name).map(|(_, params)| *params);
        let params = params.ok_or_else(|| Status::not_found(format!("no {name}")))?;
        let vectors = grpc::VectorsConfig { config: Some(grpc::vectors_config::Config::Params(params)) };
        let config = grpc::CollectionConfig {
            params: Some(grpc::CollectionParams { vectors_config: Some(vectors), ..Default::default() }),
            ..Default::default()
        };
        Ok(Response::new(grpc::GetCollectionInfoResponse {
            result: Some(grpc::CollectionInfo { config: Some(config), ..Default::default() }),
            time: 0.0,
        }))
    }

} unused {
        list(ListCollectionsRequest) -> ListCollectionsResponse;
        update(UpdateCollection) -> CollectionOperationResponse;
        delete(DeleteCollection) -> CollectionOperationResponse;
        update_aliases(ChangeAliases) -> CollectionOperationResponse;
        list_collection_aliases(ListCollectionAliasesRequest) -> ListAliasesResponse;
        list_aliases(ListAliasesRequest) -> ListAliasesResponse;
        collection_cluster_info(CollectionClusterInfoRequest) -> CollectionClusterInfoResponse;
        update_collection_cluster_setup(UpdateCollectionClusterSetupRequest) -> UpdateCollectionClusterSetupResponse;
        create_shard_key(CreateShardKeyRequest) -> CreateShardKeyResponse;
        delete_shard_key(DeleteShardKeyRequest) -> DeleteShardKeyResponse;
        list_shard_keys(ListShardKeysRequest) -> ListShardKeysResponse;
}}

serve! { Points {
    async fn upsert(&self, request: Request<grpc::UpsertPoints>) -> Result<Response<grpc::PointsOperationResponse>, Status> {
        let request = request.into_inner();
        let points = request.points.into_iter().map(edge_point).collect::<Result<Vec<_>, _>>()?;
        let upsert = edge::PointOperations::UpsertPoints(edge::PointInsertOperations::PointsList(points));
        self.with(&request.collection_name, |shard| shard.update(edge::UpdateOperation::PointOperation(upsert)))?;
        Ok(done())
    }

    async fn delete(&self, request: Request<grpc::DeletePoints>) -> Result<Response<grpc::PointsOperationResponse>, Status> {
        let request = request.into_inner();
        let Some(points_selector::PointsSelectorOneOf::Points(list)) =
            request.points.and_then(|p| p.points_selector_one_of)
        else {
            return Err(Status::unimplemented("deleting by filter"));
        };
        let ids = list.ids.into_iter().map(edge_id).collect::<Result<Vec<_>, _>>()?;
        let delete = edge::PointOperations::DeletePoints { ids };
        self.with(&request.collection_name, |shard| shard.update(edge::UpdateOperation::PointOperation(delete)))?;
        Ok(done())
    }

    async fn count(&self, request: Request<grpc::CountPoints>) -> Result<Response<grpc::CountResponse>, Status> {
        let request = request.into_inner();
        let filter = request.filter.map(edge_filter).transpose()?;
        let exact = request.exact.unwrap_or(true);
        let count = self.with(&request.collection_name, |shard| shard.count(edge::CountRequest { filter, exact }))?;
        Ok(Response::new(grpc::CountResponse { result: Some(grpc::CountResult { count: count as u64 }), time: 0.0, usage: None }))
    }

    async fn query(&self, request: Request<grpc::QueryPoints>) -> Result<Response<grpc::QueryResponse>, Status> {
        let request = request.into_inner();
        let vector = match request.query.and_then(|q| q.variant) {
            Some(query::Variant::Nearest(grpc::VectorInput { variant: Some(vector_input::Variant::Dense(v)) })) => v.data,
            _ => return Err(Status::unimplemented("only a nearest query by a dense vector")),
        };
        let query = edge::QueryRequest {
            prefetches: vec![],
            query: Some(edge::ScoringQuery::Vector(edge::QueryEnum::Nearest(edge::NamedQuery {
                query: vector.into(),
                using: None,
            }))),
            filter: request.filter.map(edge_filter).transpose()?,
            score_threshold: request.score_threshold.map(Into::into),
            limit: request.limit.unwrap_or(10) as usize,
            offset: request.offset.unwrap_or(0) as usize,
            params: None,
            with_vector: edge::WithVector::Bool(false),
            with_payload: edge::WithPayloadInterface::Bool(true),
        };
        let points = self.with(&request.collection_name, |shard| shard.query(query))?;
        let result = points
            .into_iter()
            .map(|p| {
                let payload = serde_json::to_value(p.payload).map_err(|e| Status::internal(e.to_string()))?;
                let payload = match payload {
                    Json::Null => HashMap::new(),
                    object => qdrant_client::Payload::try_from(object).map_err(|e| Status::internal(e.to_string()))?.into(),
                };
                let id = match p.id {
                    edge::PointId::NumId(n) => grpc::PointId::from(n),
                    edge::PointId::Uuid(u) => grpc::PointId::from(u.to_string()),
                };
                Ok(grpc::ScoredPoint { id: Some(id), payload, score: p.score, version: p.version, ..Default::default() })
            })
            .collect::<Result<Vec<_>, Status>>()?;
        Ok(Response::new(grpc::QueryResponse { result, time: 0.0, usage: None }))
    }

} unused {
        get(GetPoints) -> GetResponse;
        update_vectors(UpdatePointVectors) -> PointsOperationResponse;
        delete_vectors(DeletePointVectors) -> PointsOperationResponse;
        set_payload(SetPayloadPoints) -> PointsOperationResponse;
        overwrite_payload(SetPayloadPoints) -> PointsOperationResponse;
        delete_payload(DeletePayloadPoints) -> PointsOperationResponse;
        clear_payload(ClearPayloadPoints) -> PointsOperationResponse;
        create_field_index(CreateFieldIndexCollection) -> PointsOperationResponse;
        delete_field_index(DeleteFieldIndexCollection) -> PointsOperationResponse;
        search(SearchPoints) -> SearchResponse;
        search_batch(SearchBatchPoints) -> SearchBatchResponse;
        search_groups(SearchPointGroups) -> SearchGroupsResponse;
        scroll(ScrollPoints) -> ScrollResponse;
        recommend(RecommendPoints) -> RecommendResponse;
        recommend_batch(RecommendBatchPoints) -> RecommendBatchResponse;
        recommend_groups(RecommendPointGroups) -> RecommendGroupsResponse;
        discover(DiscoverPoints) -> DiscoverResponse;
        discover_batch(DiscoverBatchPoints) -> DiscoverBatchResponse;
        update_batch(UpdateBatchPoints) -> UpdateBatchResponse;
        query_batch(QueryBatchPoints) -> QueryBatchResponse;
        query_groups(QueryPointGroups) -> QueryGroupsResponse;
        facet(FacetCounts) -> FacetResponse;
        search_matrix_pairs(SearchMatrixPoints) -> SearchMatrixPairsResponse;
        search_matrix_offsets(SearchMatrixPoints) -> SearchMatrixOffsetsResponse;
        create_vector_name(CreateVectorNameRequest) -> PointsOperationResponse;
        delete_vector_name(DeleteVectorNameRequest) -> PointsOperationResponse;
}}

fn done() -> Response<grpc::PointsOperationResponse> {
    let result = grpc::UpdateResult { operation_id: None, status: grpc::UpdateStatus::Completed.into() };
    Response::new(grpc::PointsOperationResponse { result: Some(result), time: 0.0, usage: None })
}

fn edge_id(id: grpc::PointId) -> Result<edge::PointId, Status> {
    match id.point_id_options {
        Some(point_id::PointIdOptions::Num(n)) => Ok(edge::PointId::NumId(n)),
        _ => Err(Status::unimplemented("only numeric ids")),
    }
}

fn edge_point(point: grpc::PointStruct) -> Result<edge::PointStructPersisted, Status> {
    let id = edge_id(point.id.ok_or_else(|| Status::invalid_argument("a point without an id"))?)?;
    let vector = match point.vectors.and_then(|v| v.vectors_options) {
        Some(grpc::vectors::VectorsOptions::Vector(grpc::Vector {
            vector: Some(grpc::vector::Vector::Dense(dense)),
            ..
        })) => dense.data,
        _ => return Err(Status::unimplemented("only one unnamed dense vector")),
    };
    let payload: Json = qdrant_client::Payload::from(point.payload).into();
    Ok(edge::PointStruct::new(id, vector, payload).into())
}

/// A gRPC filter as Qdrant's REST JSON, which the engine's `Filter` reads.
fn edge_filter(filter: grpc::Filter) -> Result<edge::Filter, Status> {
    serde_json::from_value(filter_json(filter)?).map_err(|e| Status::invalid_argument(e.to_string()))
}

fn filter_json(filter: grpc::Filter) -> Result<Json, Status> {
    let conditions = |list: Vec<grpc::Condition>| list.into_iter().map(condition_json).collect::<Result<Vec<_>, _>>();
    let mut out = serde_json::Map::new();
    for (clause, list) in [("must", filter.must), ("should", filter.should), ("must_not", filter.must_not)] {
        if !list.is_empty() {
            out.insert(clause.into(), Json::Array(conditions(list)?));
        }
    }
    Ok(Json::Object(out))
}

fn condition_json(c: grpc::Condition) -> Result<Json, Status> {
    match c.condition_one_of {
        Some(condition::ConditionOneOf::Field(field)) => {
            let value = match field.r#match.and_then(|m| m.match_value) {
                Some(r#match::MatchValue::Keyword(k)) => json!(k),
                Some(r#match::MatchValue::Integer(i)) => json!(i),
                Some(r#match::MatchValue::Boolean(b)) => json!(b),
                _ => return Err(Status::unimplemented("only keyword, integer or boolean matches")),
            };
            Ok(json!({"key": field.key, "match": {"value": value}}))
        }
        Some(condition::ConditionOneOf::Filter(nested)) => filter_json(nested),
        _ => Err(Status::unimplemented("only field matches and nested filters")),
    }
}

fn temp_log(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lap-qdrant-log-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir.join("u.jsonl")
}

/// An experience for the closing scene whose command the seed's neighbours would not vote for.
fn taught(id: u64, scene: &SceneSnapshot) -> Experience {
    let description = scene::describe(scene);
    Experience {
        id,
        situation: description.text,
        features: description.features.to_vec(),
        // A command the seed set does not answer for the closing scene.
        mode: Mode::Sa,
        speed: SpeedCommand::Acc,
        rationale: "taught through replica A".into(),
        outcome: String::new(),
        provenance: "replica A".into(),
        outcomes: None,
    }
}

#[test]
fn the_qdrant_index_retrieves_as_the_flat_one_and_replicas_share_what_they_put() {
    let server = Server::start("memory");
    let shared = || {
        let index = QdrantIndex::connect(&server.config("fleet"), Retrieval::Features.dimension()).expect("connects");
        Backend::Shared(Box::new(index))
    };
    let (a, opened) = Memory::open(&temp_log("a"), Retrieval::Features, None, shared(), seed::SEED).expect("A opens");
    let seeded = a.read(|s| s.len()) as u64;
    assert!(opened.seeded > 100 && server.count("fleet", None) == seeded, "{opened:?}");
    // The payload is the experience, filterable by Qdrant: as many `sa` points as the log holds.
    let sa = a.read(|s| s.iter().filter(|e| e.mode == Mode::Sa).count()) as u64;
    let only_sa = grpc::Filter::must([grpc::Condition::matches("mode", "sa".to_string())]);
    assert!(sa > 0 && server.count("fleet", Some(only_sa)) == sa, "{sa} sa experiences");

    // The same neighbours, in the same order, as exact search in process.
    let (flat, _) =
        Memory::open(&temp_log("flat"), Retrieval::Features, None, Backend::Flat, seed::SEED).expect("opens");
    let sample: Vec<_> = a.read(|s| s.iter().step_by(17).take(12).cloned().collect());
    for e in sample {
        let (by_qdrant, by_flat) =
            (a.retrieve("", &e.features, 5).expect("qdrant"), flat.retrieve("", &e.features, 5).expect("flat"));
        let ids = |hits: &[lap_switcher::memory::Hit]| hits.iter().map(|h| h.experience.id).collect::<Vec<_>>();
        assert_eq!(ids(&by_qdrant), ids(&by_flat), "neighbours of {}", e.id);
        for (q, f) in by_qdrant.iter().zip(&by_flat) {
            assert!((q.similarity - f.similarity).abs() < 1e-5 && q.experience == f.experience, "{q:?} {f:?}");
        }
    }

    // B shares the collection (not filled again) and retrieves what A puts, which B's log does not hold.
    let (b, _) = Memory::open(&temp_log("b"), Retrieval::Features, None, shared(), seed::SEED).expect("B opens");
    assert_eq!(server.count("fleet", None), seeded);
    let scene = closing_scene();
    let new = taught(1_000_000, &scene);
    a.put(new.clone()).expect("A puts");
    let hits = b.retrieve("", &new.features, 1).expect("B retrieves");
    assert!(
        hits[0].experience == new && hits[0].similarity > 0.9999 && b.read(|s| s.get(new.id).is_none()),
        "{hits:?}"
    );
    assert!(a.delete(new.id).expect("A deletes"));
    assert_ne!(b.retrieve("", &new.features, 1).expect("B retrieves")[0].experience.id, new.id);

    // A collection made for other vectors is refused by name; a dead server is an error.
    let err = QdrantIndex::connect(&server.config("fleet"), 384).expect_err("13 values, not 384");
    assert!(err.to_string().contains("vectors of 13 values"), "{err}");
    let by_dot = grpc::CreateCollectionBuilder::new("by-dot")
        .vectors_config(grpc::VectorParamsBuilder::new(13, grpc::Distance::Dot));
    server.runtime.block_on(server.client().create_collection(by_dot)).expect("creates");
    let err = QdrantIndex::connect(&server.config("by-dot"), 13).expect_err("dot, not cosine");
    assert!(err.to_string().contains("13 values by Dot"), "{err}");
    let dead = QdrantConfig { url: "http://127.0.0.1:9".into(), timeout_ms: 500, ..QdrantConfig::default() };
    let started = Instant::now();
    let err = QdrantIndex::connect(&dead, 13).expect_err("nothing listens");
    assert!(matches!(&err, IndexError::Backend(why) if why.starts_with("Qdrant at http://127.0.0.1:9")), "{err}");
    assert!(started.elapsed() < Duration::from_secs(10), "{:?}", started.elapsed());
    let keyless = QdrantConfig { api_key_env: Some("LAP_TEST_UNSET_QDRANT_KEY".into()), ..server.config("fleet") };
    let err = QdrantIndex::connect(&keyless, 13).expect_err("the key's variable is unset");
    assert!(err.to_string().contains("LAP_TEST_UNSET_QDRANT_KEY is not set"), "{err}");
}

/// The ids `switcher`'s decision on scene `seq` retrieved (its record may follow the answer by a moment).
fn retrieved(switcher: &SwitcherService, seq: u64) -> Vec<u64> {
    let started = Instant::now();
    loop {
        let (_, body) = switcher.get("/api/decisions?limit=10");
        let decisions: Json = serde_json::from_str(&body).expect("JSON");
        let decision = decisions.as_array().and_then(|d| d.iter().find(|d| d["scene_seq"] == seq));
        if let Some(decision) = decision {
            let retrieved = decision["retrieved"].as_array().expect("retrieved");
            return retrieved.iter().filter_map(|r| r["id"].as_u64()).collect();
        }
        assert!(started.elapsed() < Duration::from_secs(10), "no record of scene {seq}: {body}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Two switcher replicas over Zenoh, one collection: an experience taught through A's admin endpoint
/// decides B's answer to the scene it describes, and once deleted through A, no longer does; without
/// Qdrant, B falls back to its rules.
#[test]
fn switcher_replicas_share_one_qdrant_collection_over_zenoh() {
    use zenoh::Wait;

    let server = Server::start("service");
    let replica = |name: &str| SwitcherConfig {
        experiences: temp_log(name),
        qdrant: Some(server.config("lap-experiences")),
        ..SwitcherConfig::default()
    };
    let a = SwitcherService::start(replica("service-a"));
    let b = SwitcherService::start(replica("service-b"));
    let scene = closing_scene();
    let bearer = format!("Bearer {TOKEN}");
    let lines: String =
        (0..5).map(|k| serde_json::to_string(&taught(2_000_000 + k, &scene)).expect("JSON") + "\n").collect();
    let (status, body) =
        http(&a.admin, "POST", "/api/experiences", &[("authorization", &bearer)], &lines).expect("answers");
    assert!(status == 200 && body.contains("\"imported\":5"), "{status} {body}");

    let (session, rx) = decision_peer(&b.endpoint);
    // B's answer to the scene, published until one comes (the first puts may precede the routes).
    let ask = |seq: u64| {
        let started = Instant::now();
        loop {
            assert!(started.elapsed() < Duration::from_secs(20), "no answer to scene {seq}");
            let scene = SceneSnapshot { seq, ..scene.clone() };
            session.put("lap/ego/scene", lap_proto::encode(&scene).expect("encodes")).wait().expect("put");
            if let Ok(d) = rx.recv_timeout(Duration::from_millis(500))
                && d.scene_seq == seq
            {
                return d;
            }
        }
    };
    let taught_answer = ask(1);
    assert_eq!((taught_answer.mode, taught_answer.speed), (Mode::Sa, SpeedCommand::Acc), "{taught_answer:?}");
    let taught_ids: Vec<u64> = (2_000_000..2_000_005).collect();
    let before = retrieved(&b, 1);
    assert!(before.len() == 5 && before.iter().all(|id| taught_ids.contains(id)), "B retrieved {before:?}");

    for k in 0..5 {
        let path = format!("/api/experiences/{}", 2_000_000 + k);
        assert_eq!(http(&a.admin, "DELETE", &path, &[("authorization", &bearer)], "").expect("answers").0, 204);
    }
    let untaught = ask(2);
    assert_ne!((untaught.mode, untaught.speed), (Mode::Sa, SpeedCommand::Acc), "the seed alone: {untaught:?}");
    let after = retrieved(&b, 2);
    assert!(after.len() == 5 && !after.iter().any(|id| taught_ids.contains(id)), "deleted, still retrieved: {after:?}");

    // With Qdrant gone, B still answers, by its rules, and counts why.
    drop(server);
    let answer = ask(3);
    let (_, metrics) = b.get("/metrics");
    assert!(
        answer.source == lap_proto::DecisionSource::Fallback && metrics.contains("event=\"fallback_index\"} 1"),
        "{answer:?} {metrics}"
    );
    session.close().wait().expect("closes");
    let (a, b) = (a.stop(), b.stop());
    assert_eq!(a.experiences, b.experiences, "A's log took the five and let them go: {a:?}");
}

//! The admin endpoint: health, Prometheus metrics, the recent decisions with everything behind them, the
//! experience database (export, import, delete) and a page with the decision timeline. Reads are open;
//! writes need the configured bearer token (none configured: writes are refused); bodies are capped, and
//! requests are rate-limited (one bucket for all: the endpoint is an operator's, not a public API).

use std::fmt::Write as _;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Instant;

use axum::Router;
use axum::extract::{DefaultBodyLimit, Path, Query, Request, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{Html, IntoResponse, Json, Response};
use axum::routing::{delete, get};
use serde::Deserialize;
use serde_json::json;

use crate::config::AdminConfig;
use crate::state::Shared;
use lap_switcher::experience::{ExperienceError, Store};
use lap_switcher::memory::MemoryError;

pub fn router(shared: Arc<Shared>, config: &AdminConfig) -> Router {
    let bucket = Arc::new(Bucket::new(config.max_requests_per_s, shared.clone()));
    Router::new()
        .route("/", get(page))
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/metrics", get(metrics))
        .route("/api/decisions", get(decisions))
        .route("/api/experiences", get(export).post(import))
        .route("/api/experiences/{id}", delete(remove))
        .layer(DefaultBodyLimit::max(config.max_body_bytes))
        .layer(middleware::from_fn_with_state(bucket, limit))
        .with_state(shared)
}

/// A token bucket: `rate` requests a second, holding up to one second's worth.
struct Bucket {
    rate: f64,
    state: Mutex<(f64, Instant)>,
    shared: Arc<Shared>,
}

impl Bucket {
    fn new(rate: f64, shared: Arc<Shared>) -> Self {
        Self { rate, state: Mutex::new((rate, Instant::now())), shared }
    }

    fn take(&self) -> bool {
        let mut state = self.state.lock().unwrap_or_else(PoisonError::into_inner);
        let (tokens, last) = &mut *state;
        let now = Instant::now();
        *tokens = (*tokens + now.duration_since(*last).as_secs_f64() * self.rate).min(self.rate);
        *last = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

async fn limit(State(bucket): State<Arc<Bucket>>, request: Request, next: Next) -> Response {
    if bucket.take() {
        return next.run(request).await;
    }
    bucket.shared.counters.add("admin_rate_limited", 1);
    (StatusCode::TOO_MANY_REQUESTS, [(header::RETRY_AFTER, "1")], "too many requests\n").into_response()
}

#[derive(Debug, Deserialize)]
struct Limit {
    limit: Option<usize>,
}

async fn decisions(State(shared): State<Arc<Shared>>, Query(q): Query<Limit>) -> Json<serde_json::Value> {
    Json(json!(shared.decisions(q.limit.unwrap_or(100))))
}

/// Every experience, as JSONL.
async fn export(State(shared): State<Arc<Shared>>) -> Response {
    let mut out = Vec::new();
    let exported = shared.engine.memory().read(|store| store.export(&mut out));
    match exported {
        Ok(()) => ([(header::CONTENT_TYPE, "application/x-ndjson")], out).into_response(),
        Err(e) => (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response(),
    }
}

/// Experiences as JSONL, each put (replacing one with its id): 200 with what was taken and refused, 400
/// when nothing was taken, 500 when the log could not be written (the import stops at that line; what
/// came before it is kept, and the line itself is not).
async fn import(State(shared): State<Arc<Shared>>, headers: HeaderMap, body: String) -> Response {
    if let Err(refusal) = authorise(&shared, &headers) {
        return refusal;
    }
    let memory = shared.engine.memory().clone();
    let put = tokio::task::spawn_blocking(move || {
        let (mut imported, mut refused, mut unindexed, mut failed) = (0, Vec::new(), Vec::new(), None);
        for (k, line) in body.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            let experience = serde_json::from_str(line)
                .map_err(|e| MemoryError::Store(ExperienceError::Line { line: k + 1, why: e.to_string() }));
            match experience.and_then(|e| memory.put(e)) {
                Ok(()) => imported += 1,
                Err(e @ MemoryError::Unindexed { .. }) => {
                    imported += 1;
                    unindexed.push(format!("line {}: {e}", k + 1));
                }
                Err(e @ MemoryError::Store(ExperienceError::Io(..))) => {
                    failed = Some(format!("line {}: {e}", k + 1));
                    break;
                }
                Err(e) => refused.push(format!("line {}: {e}", k + 1)),
            }
        }
        (imported, refused, unindexed, failed)
    })
    .await;
    let Ok((imported, refused, unindexed, failed)) = put else {
        return (StatusCode::INTERNAL_SERVER_ERROR, "the import stopped").into_response();
    };
    shared.counters.add("experiences_imported", imported as u64);
    shared.counters.add("experiences_refused", refused.len() as u64);
    shared.counters.add("experiences_unindexed", unindexed.len() as u64);
    let status = match (&failed, imported) {
        (Some(_), _) => {
            shared.counters.add("experiences_log_errors", 1);
            StatusCode::INTERNAL_SERVER_ERROR
        }
        (None, 0) => StatusCode::BAD_REQUEST,
        (None, _) => StatusCode::OK,
    };
    let answer = json!({"imported": imported, "refused": refused, "unindexed": unindexed, "error": failed});
    (status, Json(answer)).into_response()
}

async fn remove(State(shared): State<Arc<Shared>>, headers: HeaderMap, Path(id): Path<u64>) -> Response {
    if let Err(refusal) = authorise(&shared, &headers) {
        return refusal;
    }
    let memory = shared.engine.memory().clone();
    let deleted = tokio::task::spawn_blocking(move || memory.delete(id)).await;
    match deleted {
        Ok(Ok(true)) => StatusCode::NO_CONTENT.into_response(),
        Ok(Ok(false)) => (StatusCode::NOT_FOUND, format!("no experience {id}\n")).into_response(),
        Ok(Err(e)) => (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response(),
        Err(_) => (StatusCode::INTERNAL_SERVER_ERROR, "the delete stopped").into_response(),
    }
}

/// Writes need `Authorization: Bearer <token>`.
#[allow(clippy::result_large_err)]
fn authorise(shared: &Shared, headers: &HeaderMap) -> Result<(), Response> {
    let Some(token) = &shared.token else {
        shared.counters.add("admin_refused_writes_disabled", 1);
        return Err((StatusCode::FORBIDDEN, "writes are disabled: no admin token is configured\n").into_response());
    };
    let given =
        headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()).and_then(|v| v.strip_prefix("Bearer "));
    // Compared in time independent of where they differ.
    let matches = given.is_some_and(|g| {
        g.len() == token.len() && g.bytes().zip(token.bytes()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0
    });
    if matches {
        return Ok(());
    }
    shared.counters.add("admin_refused_unauthorised", 1);
    Err((StatusCode::UNAUTHORIZED, [(header::WWW_AUTHENTICATE, "Bearer")], "a valid bearer token is needed\n")
        .into_response())
}

async fn metrics(State(shared): State<Arc<Shared>>) -> Response {
    let mut out = String::with_capacity(2048);
    let _ = writeln!(out, "# TYPE lap_switcher_events_total counter");
    for (name, value) in shared.counters.snapshot() {
        let _ = writeln!(out, "lap_switcher_events_total{{event=\"{name}\"}} {value}");
    }
    let sums = *shared.latency.lock().unwrap_or_else(PoisonError::into_inner);
    let summaries = [
        ("lap_switcher_decision_latency_ms", sums.latency_ms, sums.decisions),
        ("lap_switcher_llm_ttft_ms", sums.ttft_ms, sums.llm_answers),
    ];
    for (name, sum, count) in summaries {
        let _ = writeln!(out, "# TYPE {name} summary\n{name}_sum {sum}\n{name}_count {count}");
    }
    let experiences = shared.engine.memory().read(Store::len);
    let _ = writeln!(out, "# TYPE lap_switcher_experiences gauge\nlap_switcher_experiences {experiences}");
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response()
}

async fn page() -> Html<&'static str> {
    Html(PAGE)
}

const PAGE: &str = r##"<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>LAP switcher</title>
<style>
body { font: 14px system-ui, sans-serif; margin: 1.2em 1.5em; color: #222; }
h1 { font-size: 1.3em; margin: 0 0 .3em; } h2 { font-size: 1.05em; margin: 1em 0 .4em; }
#timeline { display: flex; gap: 2px; align-items: flex-end; min-height: 34px; padding: 4px 0; overflow-x: auto; border-bottom: 1px solid #ccc; }
#timeline .tick { flex: 0 0 10px; height: 28px; cursor: pointer; border-radius: 2px; }
#timeline .tick.fallback { height: 18px; }
#timeline .tick.selected { outline: 2px solid #000; }
.legend span { display: inline-block; padding: 1px 6px; margin-right: 4px; border-radius: 2px; }
.fd-acc { background: #1f77b4; color: #fff; } .fd-keep { background: #6baed6; } .fd-dec { background: #c6dbef; }
.sa-acc { background: #d94801; color: #fff; } .sa-keep { background: #fd8d3c; } .sa-dec { background: #fdd0a2; }
table { border-collapse: collapse; width: 100%; }
td, th { border-bottom: 1px solid #ddd; padding: 3px 6px; text-align: left; vertical-align: top; }
#rows tr { cursor: pointer; } #rows tr.selected { background: #f3f3f3; } #rows td:nth-child(4) { white-space: nowrap; }
.fallback-text { color: #b00; } .muted { color: #777; }
#detail dl { display: grid; grid-template-columns: max-content 1fr; gap: 2px 12px; margin: 0; }
#detail dt { color: #555; } #detail dd { margin: 0; white-space: pre-wrap; }
</style></head>
<body>
<h1>LAP switcher: decisions</h1>
<p><span id="summary">loading&hellip;</span>
<label><input type="checkbox" id="live" checked> refresh every second</label></p>
<div class="legend"><span class="fd-acc">fd / acc</span><span class="fd-keep">fd / keep</span><span class="fd-dec">fd / dec</span><span class="sa-acc">sa / acc</span><span class="sa-keep">sa / keep</span><span class="sa-dec">sa / dec</span><span class="muted">short: a fallback answered</span></div>
<div id="timeline" title="oldest on the left; click a decision"></div>
<section id="detail"><h2>Decision <span id="detail-seq">&ndash;</span></h2>
<dl>
<dt>vehicle, trigger</dt><dd id="detail-where"></dd>
<dt>answer</dt><dd id="detail-answer"></dd>
<dt>source</dt><dd id="detail-source"></dd>
<dt>latency</dt><dd id="detail-latency"></dd>
<dt>planner</dt><dd id="detail-applied"></dd>
<dt>scene</dt><dd id="detail-scene"></dd>
<dt>reasoning</dt><dd id="detail-reasoning"></dd>
</dl>
<h2>Retrieved experiences</h2>
<table><thead><tr><th>id</th><th>similarity</th><th>their command</th><th>situation</th></tr></thead><tbody id="neighbours"></tbody></table>
</section>
<h2>Recent decisions, newest first</h2>
<table><thead><tr><th>seq</th><th>vehicle</th><th>trigger</th><th>answer</th><th>source</th><th>latency ms</th><th>planner</th><th>scene</th></tr></thead><tbody id="rows"></tbody></table>
<script>
"use strict";
let decisions = [], selected = null;
const byId = (id) => document.getElementById(id);
function cell(text, cls) { const td = document.createElement('td'); td.textContent = text; if (cls) td.className = cls; return td; }
function answer(d) { return d.mode + ' / ' + d.speed; }
function source(d) { return d.source + (d.fallback ? ' (fallback: ' + d.fallback + ')' : ''); }
function applied(d) { return !d.applied ? 'not yet reported' : d.applied.accepted ? 'applied; in force ' + d.applied.mode + ' / ' + d.applied.speed : 'dropped'; }
function latency(d) { return d.latency_ms.toFixed(1) + ' ms' + (d.ttft_ms == null ? '' : ', first token ' + d.ttft_ms.toFixed(1) + ' ms'); }
function select(seq) { selected = seq; render(); }
function render() {
  const chosen = decisions.find((d) => d.seq === selected) || decisions[0];
  const timeline = byId('timeline');
  timeline.replaceChildren();
  for (const d of decisions.slice().reverse()) {
    const tick = document.createElement('div');
    tick.className = 'tick ' + d.mode + '-' + d.speed + (d.fallback ? ' fallback' : '') + (d === chosen ? ' selected' : '');
    tick.dataset.seq = d.seq;
    tick.title = '#' + d.seq + ' ' + d.vehicle + ': ' + answer(d) + ' (' + source(d) + ', ' + d.latency_ms.toFixed(1) + ' ms)';
    tick.addEventListener('click', () => select(d.seq));
    timeline.append(tick);
  }
  const rows = byId('rows');
  rows.replaceChildren();
  for (const d of decisions) {
    const tr = document.createElement('tr');
    if (d === chosen) tr.className = 'selected';
    tr.append(cell(d.seq), cell(d.vehicle), cell(d.trigger), cell(answer(d), d.mode + '-' + d.speed),
      cell(source(d), d.fallback ? 'fallback-text' : ''), cell(d.latency_ms.toFixed(1)), cell(applied(d)), cell(d.scene));
    tr.addEventListener('click', () => select(d.seq));
    rows.append(tr);
  }
  const neighbours = byId('neighbours');
  neighbours.replaceChildren();
  if (!chosen) return;
  byId('detail-seq').textContent = '#' + chosen.seq;
  byId('detail-where').textContent = chosen.vehicle + ', scene ' + chosen.scene_seq + ', ' + chosen.trigger;
  byId('detail-answer').textContent = answer(chosen);
  byId('detail-source').textContent = source(chosen);
  byId('detail-latency').textContent = latency(chosen);
  byId('detail-applied').textContent = applied(chosen);
  byId('detail-scene').textContent = chosen.scene;
  byId('detail-reasoning').textContent = chosen.reasoning;
  for (const n of chosen.retrieved) {
    const tr = document.createElement('tr');
    tr.append(cell(n.id), cell(n.similarity.toFixed(3)), cell(n.mode + ' / ' + n.speed, n.mode + '-' + n.speed), cell(n.situation));
    neighbours.append(tr);
  }
  if (chosen.retrieved.length === 0) {
    const tr = document.createElement('tr');
    tr.append(cell('none retrieved for this decision', 'muted'));
    neighbours.append(tr);
  }
}
async function refresh() {
  try {
    const answer = await fetch('api/decisions?limit=200');
    if (!answer.ok) throw new Error('HTTP ' + answer.status);
    decisions = await answer.json();
    const sa = decisions.filter((d) => d.mode === 'sa').length;
    byId('summary').textContent = decisions.length + ' recent decisions, ' + sa + ' of them SA; updated ' + new Date().toLocaleTimeString();
    render();
  } catch (e) {
    byId('summary').textContent = 'could not read the decisions: ' + e.message;
    console.error(e);
  }
}
refresh();
setInterval(() => { if (byId('live').checked) refresh(); }, 1000);
</script></body></html>
"##;

//! Reliability through the real parts. Crash safety of the experience store: switcher-svc, in a process of
//! its own, is killed with SIGKILL in the middle of a stream of writes through its admin API, again and
//! again; after each restart every write it had acknowledged (HTTP 200) must be there, and the store must
//! open. Secrets: nothing the process prints or serves holds its token or its LLM key. Load: one switcher
//! answering many vehicles over Zenoh.
//!
//! The child process is this test binary, re-run with a filter that selects `switcher_child`, which runs
//! what the `switcher-svc` binary runs (`switcher_svc::serve`) on the arguments it is given.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use clap::Parser;
use lap_svc::settings::{ServiceArgs, ZenohArgs};
use switcher_svc::config::{AdminConfig, SwitcherConfig};

use crate::switcher::{TOKEN, http};

/// The child's `switcher-svc` arguments, one a line (set only in the child).
const CHILD_ARGS: &str = "LAP_SWITCHER_CHILD_ARGS";
/// The child's admin endpoint: a port the OS picks, which the child prints.
const ANY_PORT: &str = "127.0.0.1:0";
/// Kills, each at a different moment of the stream.
const RUNS: u64 = 40;

#[derive(Debug, Parser)]
struct ChildArgs {
    #[command(flatten)]
    service: ServiceArgs,
}

/// Runs the `switcher-svc` binary's code until SIGTERM or SIGKILL; a no-op unless started by a test here.
#[test]
#[ignore = "the child process of the tests here"]
fn switcher_child() {
    let Ok(args) = std::env::var(CHILD_ARGS) else { return };
    let args = ChildArgs::parse_from(std::iter::once("switcher-svc").chain(args.lines()));
    let runtime = tokio::runtime::Runtime::new().expect("a runtime");
    if let Err(e) = runtime.block_on(switcher_svc::serve(args.service)) {
        panic!("switcher-svc: {e:#}");
    }
}

/// A child process, and where in the log its output begins.
struct Spawned {
    child: Child,
    /// The log's length when it started: what it printed follows.
    log_from: u64,
}

/// Starts the child with `config` written to `dir`, `env` added, and everything it prints in `dir/log`.
fn spawn(dir: &Path, config: &SwitcherConfig, extra: &[&str], env: &[(&str, &str)]) -> Spawned {
    let file = dir.join("switcher.json");
    std::fs::write(&file, serde_json::to_vec_pretty(config).expect("JSON")).expect("writes the config");
    let log = std::fs::OpenOptions::new().create(true).append(true).open(dir.join("log")).expect("a log");
    let log_from = log.metadata().expect("the log's length").len();
    let args = [&["--config", file.to_str().expect("a UTF-8 path")], extra].concat().join("\n");
    let child = Command::new(std::env::current_exe().expect("this test binary"))
        .args(["--exact", "reliability::switcher_child", "--ignored", "--nocapture"])
        .env(CHILD_ARGS, args)
        .envs(env.iter().copied())
        .stdout(log.try_clone().expect("the log"))
        .stderr(log)
        .stdin(Stdio::null())
        .spawn()
        .expect("starts");
    Spawned { child, log_from }
}

/// The admin address the child printed in `dir/log`, once it answers there.
fn wait_healthy(dir: &Path, spawned: &Spawned) -> String {
    const PRINTED: &str = "switcher-svc: admin endpoint on http://";
    let started = Instant::now();
    loop {
        assert!(started.elapsed() < Duration::from_secs(60), "the switcher did not come up: see {}", dir.display());
        let log = std::fs::read(dir.join("log")).unwrap_or_default();
        let printed = String::from_utf8_lossy(log.get(spawned.log_from as usize..).unwrap_or_default()).into_owned();
        if let Some(admin) = printed.lines().find_map(|l| l.strip_prefix(PRINTED))
            && http(admin, "GET", "/healthz", &[], "").map(|(s, _)| s) == Ok(200)
        {
            return admin.to_string();
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The child on the store in `dir`, and its admin address.
fn start(dir: &Path, zenoh: &str) -> (Child, String) {
    let config = SwitcherConfig {
        experiences: dir.join("u.jsonl"),
        zenoh: ZenohArgs { listen: vec![zenoh.into()], ..ZenohArgs::default() },
        // The writer streams as fast as the store takes it.
        admin: AdminConfig { listen: ANY_PORT.into(), max_requests_per_s: 1e6, ..AdminConfig::default() },
        ..SwitcherConfig::default()
    };
    let spawned = spawn(dir, &config, &[], &[("LAP_ADMIN_TOKEN", TOKEN)]);
    let admin = wait_healthy(dir, &spawned);
    (spawned.child, admin)
}

/// The ids in the store, from its JSONL export.
fn stored_ids(admin: &str) -> std::collections::BTreeSet<u64> {
    let (status, export) = http(admin, "GET", "/api/experiences", &[], "").expect("answers");
    assert_eq!(status, 200);
    export
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("JSON")["id"].as_u64().expect("id"))
        .collect()
}

#[test]
fn kill_9_loses_no_acknowledged_experience() {
    let dir = std::env::temp_dir().join(format!("lap-crash-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temporary folder");
    let template: serde_json::Value =
        serde_json::from_str(lap_switcher::seed::SEED.lines().next().expect("a seed line")).expect("JSON");
    let bearer = format!("Bearer {TOKEN}");
    let (mut acknowledged, mut next) = (Vec::new(), 1_000_000u64);
    let zenoh = lap_svc::settings::private_endpoint("switcher").expect("a private endpoint");
    for run in 0..RUNS {
        let (mut child, admin) = start(&dir, &zenoh);
        let stored = stored_ids(&admin);
        let lost: Vec<_> = acknowledged.iter().filter(|id| !stored.contains(id)).collect();
        assert!(lost.is_empty(), "run {run}: acknowledged writes lost: {lost:?}");
        // Writes from another thread; the kill comes at a different moment each run.
        let writer = {
            let (bearer, template, admin) = (bearer.clone(), template.clone(), admin.clone());
            let first = next;
            std::thread::spawn(move || {
                let mut acked = Vec::new();
                for id in first.. {
                    let mut e = template.clone();
                    e["id"] = id.into();
                    e["situation"] = format!("crash test write {id}").into();
                    match http(&admin, "POST", "/api/experiences", &[("authorization", &bearer)], &e.to_string()) {
                        Ok((200, _)) => acked.push(id),
                        _ => return (acked, id + 1),
                    }
                }
                unreachable!()
            })
        };
        std::thread::sleep(Duration::from_millis(30 + (run * 37) % 200));
        child.kill().expect("SIGKILL");
        child.wait().expect("reaped");
        let (acked, after) = writer.join().expect("the writer");
        assert!(!acked.is_empty() || run > 0, "run {run}: no write was acknowledged before the kill");
        acknowledged.extend(acked);
        next = after;
    }
    let (mut child, admin) = start(&dir, &zenoh);
    let stored = stored_ids(&admin);
    let lost = acknowledged.iter().filter(|id| !stored.contains(id)).count();
    child.kill().ok();
    child.wait().ok();
    std::fs::remove_dir_all(&dir).ok();
    println!("kill -9 runs: {RUNS}, acknowledged writes: {}, lost: {lost}", acknowledged.len());
    assert_eq!(lost, 0);
    assert!(acknowledged.len() as u64 >= RUNS, "too few writes to mean anything: {}", acknowledged.len());
}

/// The load bench in small: one switcher, 20 vehicles for 3 s, half the periodic scenes followed by a
/// reactive one; every vehicle is answered and almost every scene (a newer one may replace one in flight).
#[test]
fn one_switcher_answers_many_vehicles() {
    use lap_cli::switcher_bench::{LoadConfig, load};
    let figures = load(&LoadConfig { vehicles: 20, seconds: 3.0, reactive_share: 0.5 }).expect("runs");
    assert_eq!(figures.scenes_sent, 20 * 3 + 30, "{figures:?}");
    // By the switcher's own counters: every scene arrived, and each was answered or superseded.
    assert_eq!(figures.scenes_received, figures.scenes_sent as u64, "{figures:?}");
    assert_eq!(figures.decisions as u64 + figures.superseded, figures.scenes_received, "{figures:?}");
    assert_eq!(figures.vehicles_without_decision, 0, "{figures:?}");
    assert!(figures.decisions * 10 >= figures.scenes_sent * 9, "{figures:?}");
}

/// No secret leaves switcher-svc. With its admin token and an LLM key in its environment it answers a scene
/// with the `llm` policy (a dead provider first, the local server as the hedge, both given the key), takes
/// writes with the token, without it and with a wrong one, and stops on SIGTERM. Neither secret is in what
/// it printed (`--check` and its summary included) or in any answer of the admin endpoint.
#[test]
fn no_secret_reaches_the_logs_or_the_admin_api() {
    use lap_switcher::policy::PolicyKind;
    use switcher_svc::llm::{GatewayConfig, Provider};
    use zenoh::Wait;

    const ADMIN_TOKEN: &str = "admin-secret-3f9a7c21d0";
    const LLM_KEY: &str = "sk-llm-secret-b81d44e0aa";
    let dir = std::env::temp_dir().join(format!("lap-secrets-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("a temporary folder");
    let zenoh = lap_svc::settings::private_endpoint("switcher").expect("a private endpoint");
    let dead = std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).expect("a free port");
    let provider =
        |base_url: String| Provider { base_url, model: "smollm2".into(), api_key_env: Some("LAP_LLM_KEY".into()) };
    let config = SwitcherConfig {
        policy: PolicyKind::Llm,
        experiences: dir.join("u.jsonl"),
        zenoh: ZenohArgs { listen: vec![zenoh.clone()], ..ZenohArgs::default() },
        admin: AdminConfig { listen: ANY_PORT.into(), ..AdminConfig::default() },
        llm: Some(GatewayConfig {
            providers: vec![provider(format!("http://{dead}/v1")), provider(crate::switcher::llm_server().into())],
            hedge_after_ms: Some(100),
            timeout_ms: 60_000,
            max_tokens: 120,
            ..GatewayConfig::default()
        }),
        ..SwitcherConfig::default()
    };
    let env = [("LAP_ADMIN_TOKEN", ADMIN_TOKEN), ("LAP_LLM_KEY", LLM_KEY)];
    let mut check = spawn(&dir, &config, &["--check"], &env).child;
    assert!(check.wait().expect("runs").success(), "--check failed: see {}", dir.join("log").display());
    let spawned = spawn(&dir, &config, &[], &env);
    let admin = wait_healthy(&dir, &spawned);
    let mut child = spawned.child;

    let session = zenoh::open(ZenohArgs { connect: vec![zenoh], ..ZenohArgs::default() }.to_config().expect("config"))
        .wait()
        .expect("a session");
    let scene = lap_proto::encode(&crate::switcher::closing_scene()).expect("encodes");
    let mut served = Vec::new();
    let started = Instant::now();
    loop {
        session.put("lap/ego/scene", scene.clone()).wait().expect("put");
        let (status, decisions) = http(&admin, "GET", "/api/decisions", &[], "").expect("answers");
        if status == 200 && decisions.contains("\"prompt\"") {
            served.push(decisions);
            break;
        }
        assert!(started.elapsed() < Duration::from_secs(120), "no decision: {decisions}");
        std::thread::sleep(Duration::from_millis(500));
    }
    session.close().wait().expect("closes");
    let line = lap_switcher::seed::SEED.lines().next().expect("a seed line");
    let writes = [
        ("POST", "/api/experiences", format!("Bearer {ADMIN_TOKEN}"), 200),
        ("POST", "/api/experiences", format!("Bearer {ADMIN_TOKEN}x"), 401),
        ("POST", "/api/experiences", String::new(), 401),
        ("DELETE", "/api/experiences/1", format!("Bearer {}", &ADMIN_TOKEN[..ADMIN_TOKEN.len() - 1]), 401),
        ("DELETE", "/api/experiences/1", format!("Bearer {ADMIN_TOKEN}"), 204),
    ];
    for (method, path, bearer, expected) in writes {
        let headers: Vec<(&str, &str)> =
            if bearer.is_empty() { vec![] } else { vec![("authorization", bearer.as_str())] };
        let (status, body) = http(&admin, method, path, &headers, line).expect("answers");
        assert_eq!(status, expected, "{method} {path} with {bearer:?}: {body}");
        served.push(body);
    }
    for path in ["/", "/healthz", "/metrics", "/api/decisions?limit=1000", "/api/experiences"] {
        let (status, body) = http(&admin, "GET", path, &[], "").expect("answers");
        assert_eq!(status, 200, "{path}");
        served.push(body);
    }
    // SIGTERM: the graceful stop, which prints the summary.
    let stopped = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().expect("kill runs");
    assert!(stopped.success() && child.wait().expect("exits").success(), "the switcher did not stop cleanly");
    let printed = std::fs::read_to_string(dir.join("log")).expect("the log");
    assert!(printed.contains("\"policy\": \"llm\"") && printed.contains("decisions_sent"), "{printed}");
    for secret in [ADMIN_TOKEN, LLM_KEY] {
        assert!(!printed.contains(secret), "a secret in the output: {printed}");
        for body in &served {
            assert!(!body.contains(secret), "a secret in an answer: {body}");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

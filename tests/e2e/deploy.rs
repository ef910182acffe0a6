//! `deploy/` without a docker engine: the compose file parses (PyYAML) and every service's build, mounts and
//! command point at what exists; each Dockerfile copies workspace paths and builds a binary the workspace has;
//! every config there loads and validates with the services' own loaders, Zenoh's included.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use lap_svc::settings::ZenohArgs;
use planner_svc::config::ServiceConfig;
use switcher_svc::config::SwitcherConfig;

use crate::python::{python, workspace};

fn deploy() -> PathBuf {
    workspace().join("deploy")
}

/// The compose file as `compose_check.py` reads it.
fn compose() -> serde_json::Value {
    let out = Command::new(python())
        .arg(workspace().join("tests/python/compose_check.py"))
        .arg(deploy().join("docker-compose.yml"))
        .output()
        .expect("python runs");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("JSON")
}

/// Where a container path lands in the repository, through the service's bind mounts.
fn on_host(mounts: &[(String, String)], container: &str) -> Option<PathBuf> {
    mounts.iter().find_map(|(host, inside)| {
        container.strip_prefix(inside.as_str()).map(|rest| deploy().join(host).join(rest.trim_start_matches('/')))
    })
}

fn mounts(service: &serde_json::Value) -> Vec<(String, String)> {
    service["mounts"]
        .as_array()
        .expect("mounts")
        .iter()
        .filter(|m| m[0].as_str().is_some_and(|h| h.starts_with("./")))
        .map(|m| (m[0].as_str().unwrap_or_default().to_string(), m[1].as_str().unwrap_or_default().to_string()))
        .collect()
}

/// The value after `flag` in a command.
fn after<'a>(command: &'a [&'a str], flag: &str) -> Option<&'a str> {
    command.iter().position(|a| *a == flag).and_then(|k| command.get(k + 1).copied())
}

/// The workspace's packages: name to folder.
fn packages() -> BTreeMap<String, PathBuf> {
    ["proto", "planner-svc", "planner-svc/core", "switcher-svc", "sim", "tests"]
        .iter()
        .map(|dir| {
            let manifest = std::fs::read_to_string(workspace().join(dir).join("Cargo.toml")).expect("a member");
            let name = manifest
                .lines()
                .find_map(|l| l.strip_prefix("name = \""))
                .and_then(|l| l.strip_suffix('"'))
                .expect("a package name");
            (name.to_string(), workspace().join(dir))
        })
        .collect()
}

#[test]
fn the_compose_file_points_at_what_exists_and_its_configs_load() {
    let compose = compose();
    let services = compose["services"].as_object().expect("services");
    for name in ["zenoh-router", "planner", "switcher", "llm", "qdrant", "ros2-bridge", "prometheus"] {
        assert!(services.contains_key(name), "no {name} service");
    }
    assert_eq!(services["llm"]["profiles"], serde_json::json!(["llm"]));
    assert_eq!(services["qdrant"]["profiles"], serde_json::json!(["fleet"]));
    assert!(compose["volumes"].as_array().is_some_and(|v| v.contains(&"qdrant".into())), "{compose}");
    assert_eq!(services["ros2-bridge"]["profiles"], serde_json::json!(["ros2"]));
    assert_eq!(services["prometheus"]["profiles"], serde_json::json!(["observe"]));
    for (name, service) in services {
        let mounts = mounts(service);
        for (host, _) in &mounts {
            assert!(deploy().join(host).exists(), "{name}: the mount {host} does not exist");
        }
        if let Some(build) = service["build"].as_array() {
            let context = deploy().join(build[0].as_str().expect("context"));
            assert!(context.join(build[1].as_str().expect("dockerfile")).is_file(), "{name}: no Dockerfile");
        }
        let command: Vec<&str> =
            service["command"].as_array().expect("command").iter().filter_map(|a| a.as_str()).collect();
        let Some(config) = after(&command, "--config") else { continue };
        let file = on_host(&mounts, config).unwrap_or_else(|| panic!("{name}: {config} is not mounted"));
        assert!(file.is_file(), "{name}: {} does not exist", file.display());
        // The service's own loader, then the Zenoh file its settings name (through the same mounts).
        let zenoh: ZenohArgs = match name.as_str() {
            "planner" => {
                let c = ServiceConfig::load(Some(&file), std::iter::empty()).unwrap_or_else(|e| panic!("{name}: {e}"));
                c.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
                c.zenoh
            }
            "switcher" => {
                let c = SwitcherConfig::load(Some(&file), std::iter::empty()).unwrap_or_else(|e| panic!("{name}: {e}"));
                c.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
                // As the `fleet` profile runs it.
                let fleet = [("LAP_QDRANT_URL".to_string(), "http://qdrant:6334".to_string())];
                let f = SwitcherConfig::load(Some(&file), fleet).unwrap_or_else(|e| panic!("{name}: {e}"));
                f.validate().unwrap_or_else(|e| panic!("{name} in the fleet profile: {e}"));
                assert!(f.qdrant.is_some_and(|q| q.url == "http://qdrant:6334"), "{name}: no Qdrant in the fleet");
                c.zenoh
            }
            "zenoh-router" => {
                let c = zenoh::Config::from_file(&file).unwrap_or_else(|e| panic!("{name}: {e}"));
                assert!(c.get_json("mode").is_ok_and(|m| m.contains("router")), "{name}: not a router");
                continue;
            }
            other => panic!("{other}: a --config nothing checks"),
        };
        let inside = zenoh.config_file.clone().expect("a Zenoh file");
        let zenoh_file = on_host(&mounts, &inside.to_string_lossy())
            .unwrap_or_else(|| panic!("{name}: {} not mounted", inside.display()));
        ZenohArgs { config_file: Some(zenoh_file), ..zenoh }.to_config().unwrap_or_else(|e| panic!("{name}: {e}"));
    }
}

/// What a stack should promise before anything runs: every service has a healthcheck and waits for
/// what it needs to be healthy; nothing is published beyond the host's loopback; the language model's
/// deadline fits the planner's decision age; the images carry CA certificates; the build context leaves
/// out the build output.
#[test]
fn the_stack_starts_in_order_keeps_to_loopback_and_agrees_on_its_timings() {
    let compose = compose();
    let services = compose["services"].as_object().expect("services");
    for (name, service) in services {
        let test = service["healthcheck"].as_array().expect("a list");
        assert!(test.len() >= 2 && test[0] != "NONE", "{name}: no healthcheck");
        for (dependency, condition) in service["depends_on"].as_object().expect("a map") {
            assert!(services.contains_key(dependency), "{name}: depends on {dependency}, which is not a service");
            assert_eq!(condition, "service_healthy", "{name}: starts before {dependency} is healthy");
        }
        for port in service["ports"].as_array().expect("a list") {
            let port = port.as_str().expect("text");
            assert!(port.starts_with("127.0.0.1:"), "{name}: {port} is published beyond the host's loopback");
        }
    }
    // The planner's probe as the healthcheck runs it: a flag its binary takes.
    let planner: Vec<&str> =
        services["planner"]["healthcheck"].as_array().expect("test").iter().filter_map(|a| a.as_str()).collect();
    assert!(planner.contains(&"planner-svc") && planner.contains(&"--probe"), "{planner:?}");
    let planner = ServiceConfig::load(Some(&deploy().join("config/planner.json")), std::iter::empty()).expect("loads");
    let switcher =
        SwitcherConfig::load(Some(&deploy().join("config/switcher.json")), std::iter::empty()).expect("loads");
    let llm = switcher.llm.expect("an llm section for the llm profile");
    assert!(
        (llm.timeout_ms as f64) < planner.decision_max_age_s * 1e3,
        "an answer at the LLM's deadline ({} ms) is older than the planner takes ({} s)",
        llm.timeout_ms,
        planner.decision_max_age_s
    );
    for dockerfile in ["planner-svc.Dockerfile", "switcher-svc.Dockerfile"] {
        let text = std::fs::read_to_string(deploy().join(dockerfile)).expect("reads");
        let runtime = text.rsplit("\nFROM ").next().expect("a runtime stage");
        assert!(runtime.contains("ca-certificates"), "{dockerfile}: no CA certificates in the runtime image");
    }
    let ignored = std::fs::read_to_string(workspace().join(".dockerignore")).expect("a .dockerignore");
    for path in ["target", ".git"] {
        assert!(ignored.lines().any(|l| l.trim() == path), ".dockerignore leaves {path} in the build context");
    }
}

#[test]
fn each_dockerfile_copies_the_workspace_and_builds_one_of_its_binaries() {
    let packages = packages();
    for (dockerfile, binary) in [("planner-svc.Dockerfile", "planner-svc"), ("switcher-svc.Dockerfile", "switcher-svc")]
    {
        let text = std::fs::read_to_string(deploy().join(dockerfile)).expect("reads");
        let mut copied = Vec::new();
        for line in text.lines() {
            let Some(args) = line.strip_prefix("COPY ") else { continue };
            if args.starts_with("--from=") {
                assert!(args.contains(&format!("/src/target/release/{binary} ")), "{dockerfile}: {line}");
                continue;
            }
            let parts: Vec<&str> = args.split_whitespace().collect();
            for source in &parts[..parts.len() - 1] {
                assert!(workspace().join(source).exists(), "{dockerfile}: {source} is not in the workspace");
                copied.push(source.to_string());
            }
        }
        for (name, dir) in &packages {
            let top = dir.strip_prefix(workspace()).expect("inside").components().next().expect("a folder");
            let top = top.as_os_str().to_string_lossy();
            assert!(copied.iter().any(|c| *c == top), "{dockerfile}: the member {name} ({top}) is not copied");
        }
        let build = text.lines().find(|l| l.starts_with("RUN cargo build")).expect("a cargo build");
        let words: Vec<&str> = build.split_whitespace().collect();
        let (package, bin) = (after(&words, "-p").expect("-p"), after(&words, "--bin").expect("--bin"));
        assert_eq!(bin, binary, "{dockerfile}");
        assert!(packages[package].join("src/main.rs").is_file(), "{dockerfile}: {package} has no binary");
        assert!(words.contains(&"--locked") && words.contains(&"--release"), "{dockerfile}: {build}");
        assert!(text.contains(&format!("ENTRYPOINT [\"{binary}\"]")), "{dockerfile}");
    }
    assert!(Path::new(&workspace().join("Cargo.lock")).is_file());
}

/// The `observe` profile's Prometheus: its config passes Prometheus' own checker (Debian's promtool) and
/// scrapes each service where its settings serve `/metrics`.
#[test]
fn prometheus_scrapes_each_service_where_its_settings_serve_metrics() {
    let compose = compose();
    let prometheus = &compose["services"]["prometheus"];
    let command: Vec<&str> =
        prometheus["command"].as_array().expect("command").iter().filter_map(|a| a.as_str()).collect();
    let config = command.iter().find_map(|a| a.strip_prefix("--config.file=")).expect("--config.file");
    let file = on_host(&mounts(prometheus), config).unwrap_or_else(|| panic!("{config} is not mounted"));
    let promtool = crate::debian::program("prometheus", "/usr/bin/promtool");
    let checked = Command::new(promtool).args(["check", "config"]).arg(&file).output().expect("promtool runs");
    assert!(
        checked.status.success(),
        "{}{}",
        String::from_utf8_lossy(&checked.stdout),
        String::from_utf8_lossy(&checked.stderr)
    );
    let planner = ServiceConfig::load(Some(&deploy().join("config/planner.json")), std::iter::empty()).expect("loads");
    let switcher =
        SwitcherConfig::load(Some(&deploy().join("config/switcher.json")), std::iter::empty()).expect("loads");
    let planner_port = planner.metrics_listen.expect("the deployed planner serves its metrics").port();
    let switcher_port = switcher.admin.listen.rsplit(':').next().expect("a port");
    let text = std::fs::read_to_string(&file).expect("reads");
    for target in [format!("planner:{planner_port}"), format!("switcher:{switcher_port}")] {
        assert!(text.contains(&format!("\"{target}\"")), "{} does not scrape {target}", file.display());
    }
    for service in ["planner", "switcher"] {
        assert_eq!(prometheus["depends_on"][service], "service_healthy", "{service}");
    }
}

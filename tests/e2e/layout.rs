//! The workspace's layout: within each crate, no module imports one that imports it back, so each can be
//! read (and changed) after the ones it uses (the graph is of top-level modules and their `crate::` paths
//! outside comments and test code); neither service depends on the other, and neither the planning core,
//! the switcher core nor the simulator on a network crate, directly or not.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The crates' source folders, from the workspace root.
const CRATES: [&str; 8] = [
    "proto/src",
    "planner-svc/core/src",
    "planner-svc/src",
    "switcher-svc/core/src",
    "switcher-svc/src",
    "svc-common/src",
    "sim/src",
    "sim/cli/src",
];

/// The modules of the crate at `src` and the modules each one names, test code left out.
fn imports(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let lib = std::fs::read_to_string(src.join("lib.rs")).expect("lib.rs");
    // Modules that exist only under test (`#[cfg(test)] mod testutil;`).
    let test_only: BTreeSet<String> = lib
        .split("#[cfg(test)]")
        .skip(1)
        .filter_map(|rest| rest.trim_start().strip_prefix("mod ")?.split(';').next().map(str::to_owned))
        .collect();
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for path in files(src) {
        let relative = path.strip_prefix(src).expect("under src");
        let first = relative.components().next().expect("a file").as_os_str().to_string_lossy();
        let module = first.trim_end_matches(".rs").to_owned();
        if ["lib", "main"].contains(&module.as_str()) || test_only.contains(&module) {
            continue;
        }
        let text = std::fs::read_to_string(&path).expect("a source file");
        // A file's tests sit at its end.
        let code = text.split("#[cfg(test)]\nmod tests").next().unwrap_or_default();
        let named = graph.entry(module.clone()).or_default();
        for line in code.lines() {
            let line = line.split("//").next().unwrap_or_default();
            for (at, _) in line.match_indices("crate::") {
                let before = line[..at].chars().next_back();
                if before.is_some_and(|c| c.is_alphanumeric() || c == '_') {
                    continue;
                }
                let name: String = line[at + 7..].chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
                if !name.is_empty() && name != module {
                    named.insert(name);
                }
            }
        }
    }
    graph
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).expect("a source folder") {
        let path = entry.expect("an entry").path();
        if path.is_dir() {
            out.extend(files(&path));
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
    out
}

/// A circle of imports in `graph`, if there is one: the modules along it, the first again at the end.
fn circle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    // Depth first; a module met again while still on the path closes a circle.
    fn visit(
        graph: &BTreeMap<String, BTreeSet<String>>,
        module: &str,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(at) = path.iter().position(|m| m == module) {
            let mut found = path[at..].to_vec();
            found.push(module.to_owned());
            return Some(found);
        }
        if !done.insert(module.to_owned()) {
            return None;
        }
        path.push(module.to_owned());
        for next in graph.get(module).into_iter().flatten().filter(|m| graph.contains_key(*m)) {
            if let Some(found) = visit(graph, next, path, done) {
                return Some(found);
            }
        }
        path.pop();
        None
    }
    let mut done = BTreeSet::new();
    graph.keys().find_map(|m| visit(graph, m, &mut Vec::new(), &mut done))
}

#[test]
fn no_module_of_a_crate_imports_one_that_imports_it_back() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the workspace");
    for src in CRATES {
        let graph = imports(&root.join(src));
        assert!(!graph.is_empty(), "{src}: no modules found");
        assert_eq!(circle(&graph), None, "{src}: a circle of imports");
    }
    // The search finds one where there is one.
    let planted: BTreeMap<String, BTreeSet<String>> = [("a", "b"), ("b", "c"), ("c", "a")]
        .into_iter()
        .map(|(m, n)| (m.to_owned(), BTreeSet::from([n.to_owned()])))
        .collect();
    assert_eq!(circle(&planted).map(|c| c.len()), Some(4));
}

/// The names of the `[dependencies]` of the crate at `dir` (its own manifest: dev-dependencies left out).
fn dependencies(dir: &Path) -> BTreeSet<String> {
    let manifest = std::fs::read_to_string(dir.join("Cargo.toml")).expect("a manifest");
    let section = manifest.split("\n[dependencies]\n").nth(1).expect("a [dependencies] section");
    let section = section.split("\n[").next().unwrap_or_default();
    section
        .lines()
        .filter_map(|l| Some(l.split_once('=')?.0.trim().to_owned()))
        .filter(|n| !n.starts_with('#'))
        .collect()
}

/// Every package `package` builds on (`cargo tree`, normal dependencies), by name.
fn all_dependencies(package: &str) -> BTreeSet<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the workspace");
    let out = std::process::Command::new(cargo)
        .args(["tree", "--offline", "--locked", "-e", "normal", "--prefix", "none", "-p", package])
        .current_dir(root)
        .output()
        .expect("cargo runs");
    assert!(out.status.success(), "cargo tree -p {package}: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).expect("UTF-8");
    text.lines().filter_map(|l| l.split_whitespace().next().map(str::to_owned)).collect()
}

#[test]
fn neither_service_depends_on_the_other_and_the_cores_and_the_simulator_on_no_network() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the workspace");
    let (planner, switcher) = (dependencies(&root.join("planner-svc")), dependencies(&root.join("switcher-svc")));
    assert!(planner.contains("lap-svc") && switcher.contains("lap-svc"), "{planner:?} {switcher:?}");
    assert!(!planner.contains("switcher-svc") && !switcher.contains("planner-svc"), "{planner:?} {switcher:?}");
    for (package, uses) in [("lap-planner", "nalgebra"), ("lap-switcher", "lap-planner"), ("lap-sim", "lap-switcher")] {
        let all = all_dependencies(package);
        assert!(all.contains(uses), "{package}: {all:?}");
        for network in ["zenoh", "tokio", "lap-svc", "planner-svc", "switcher-svc", "axum", "reqwest"] {
            assert!(!all.contains(network), "{package} depends on {network}");
        }
    }
    // The network is found where it is.
    assert!(all_dependencies("lap-cli").contains("zenoh"));
}

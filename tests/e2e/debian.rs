//! The Debian packages the tests use as real outside components (Prometheus, Chromium): each program where
//! its package puts it, installed with apt-get on first use when it is missing (as the Python
//! environments are made on first use); a test that cannot have it fails, saying what failed.

use std::path::Path;
use std::process::Command;
use std::sync::Mutex;

/// `path`, installing `package` first if it is not there; panics with apt-get's own words if that fails.
pub fn program(package: &str, path: &'static str) -> &'static Path {
    // One install at a time (dpkg holds a lock), and the package lists read once per test run.
    static APT: Mutex<bool> = Mutex::new(false);
    let program = Path::new(path);
    let mut updated = APT.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    if program.exists() {
        return program;
    }
    if !*updated {
        apt(&["update", "-q"]);
        *updated = true;
    }
    apt(&["install", "-y", "-q", "--no-install-recommends", package]);
    assert!(program.exists(), "apt-get installed {package}, but {path} is not there");
    program
}

fn apt(args: &[&str]) {
    let out = Command::new("apt-get")
        .args(args)
        .env("DEBIAN_FRONTEND", "noninteractive")
        .output()
        .unwrap_or_else(|e| panic!("apt-get {}: {e}", args.join(" ")));
    assert!(
        out.status.success(),
        "apt-get {} failed (the tests install Debian packages as root): {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
}

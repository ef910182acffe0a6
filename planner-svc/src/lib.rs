//! LAP's planner service (`planner-svc`): the 100 Hz planning loop over Zenoh around the planning core
//! (`lap-planner`), with the arbiter between the switcher's answers and the planner. The core stays free
//! of the network stack; this crate is the only place the planner meets Zenoh.

pub mod affinity;
pub mod config;
pub mod metrics;
pub mod service;
pub mod stamps;

/// The exit of a LAP binary: success, or the error and each of its causes on stderr and a failure code.
pub fn exit_code(result: anyhow::Result<()>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err}");
            for cause in err.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            std::process::ExitCode::FAILURE
        }
    }
}

/// Resolves at the first SIGINT or SIGTERM: a LAP service's graceful shutdown.
pub async fn shutdown_signal() {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    let terminated = async {
        match term.as_mut() {
            Some(term) => {
                term.recv().await;
            }
            None => std::future::pending().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = terminated => {}
    }
}

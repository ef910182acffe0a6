//! What every LAP service shares and nothing else: how it joins Zenoh and reads its settings
//! (`settings`), its exit, and its graceful shutdown. Both services and the simulator's live modes use it,
//! so neither service depends on the other.

pub mod settings;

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

//! `pushgen-worker`: leases simulation jobs from the coordinator and runs them until SIGTERM
//! or Ctrl-C (then it stops leasing and finishes, or after `--drain-timeout-s` releases, the
//! current job).

use anyhow::Context;
use clap::Parser;
use pushgen_agent::{AgentConfig, Connection, run_agent};
use pushgen_worker::SimExecutor;
use pushgen_worker::jobs::sim_job_kinds;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// Runs pushgen's simulation jobs for a coordinator.
#[derive(Parser)]
#[command(version, about)]
struct Args {
    /// The coordinator's gRPC endpoint.
    #[arg(
        long,
        env = "PUSHGEN_ENDPOINT",
        default_value = "http://127.0.0.1:7070"
    )]
    endpoint: String,
    /// The bearer token (or use --token-file).
    #[arg(long, env = "PUSHGEN_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// A file holding the bearer token.
    #[arg(long, env = "PUSHGEN_TOKEN_FILE")]
    token_file: Option<PathBuf>,
    /// PEM of a CA to trust for an https:// endpoint.
    #[arg(long, env = "PUSHGEN_TLS_CA")]
    tls_ca: Option<PathBuf>,
    /// Name shown in logs and by the coordinator.
    #[arg(long, env = "PUSHGEN_WORKER_NAME")]
    name: Option<String>,
    /// Simulation threads (default: all cores).
    #[arg(long, env = "PUSHGEN_THREADS")]
    threads: Option<usize>,
    /// Seconds the current job may still run after SIGTERM before it is released.
    #[arg(long, env = "PUSHGEN_DRAIN_TIMEOUT_S", default_value_t = 30.0)]
    drain_timeout_s: f64,
    /// Exit after this many jobs.
    #[arg(long, env = "PUSHGEN_MAX_JOBS")]
    max_jobs: Option<u64>,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr)
        .init();
    let a = Args::parse();
    if let Some(t) = a.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global()
            .context("setting the thread count")?;
    }
    let tls = match &a.tls_ca {
        Some(p) => Some(pushgen_proto::ClientTls {
            ca_pem: Some(std::fs::read(p).with_context(|| format!("reading {}", p.display()))?),
            domain: None,
        }),
        None => None,
    };
    let (kinds, eval_policies) = sim_job_kinds();
    let connection = Connection {
        endpoint: a.endpoint,
        token: pushgen_proto::token_from(a.token, a.token_file.as_deref())?,
        tls,
    };
    let config = AgentConfig {
        name: a
            .name
            .unwrap_or_else(|| format!("worker-{}", std::process::id())),
        kinds,
        eval_policies,
        lease_wait: Duration::from_secs(2),
        drain_timeout: Duration::from_secs_f64(a.drain_timeout_s.max(0.0)),
        max_jobs: a.max_jobs,
    };
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    tokio::spawn(async move {
        shutdown_signal().await;
        tracing::info!("shutdown requested");
        let _ = stop_tx.send(true);
    });
    let stats = run_agent(&connection, config, Arc::new(SimExecutor), stop_rx).await?;
    tracing::info!(?stats, "worker exiting");
    Ok(())
}

/// Resolves on Ctrl-C or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("installing the SIGTERM handler");
        tokio::select! {
            _ = ctrl_c => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = ctrl_c.await;
    }
}

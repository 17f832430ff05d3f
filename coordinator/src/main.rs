//! `pushgen-coordinator`: `serve` runs the coordinator; `bench` measures its throughput on
//! loopback; `load` starts one as a child process and puts a fleet of workers on it.

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use pushgen_coordinator::bench::load::LoadConfig;
use pushgen_coordinator::bench::{BenchBackend, BenchConfig};
use pushgen_coordinator::{Config, RetryPolicy, TlsFiles, store};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "pushgen-coordinator",
    version,
    about = "The pushgen coordinator"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve the Campaigns and Workers gRPC services and the metrics HTTP endpoint.
    Serve(ServeArgs),
    /// Loopback gRPC throughput: concurrent simulated workers leasing and completing empty jobs.
    Bench(BenchArgs),
    /// Load test: a `serve` child process, N heartbeating workers and W watchers on loopback
    /// for a fixed time; latencies, errors and the coordinator's peak RSS.
    Load(LoadArgs),
}

#[derive(clap::Args)]
struct ServeArgs {
    /// Job store: sqlite://FILE (created if missing) or postgres://USER@HOST/DB.
    #[arg(long, env = "PUSHGEN_DB")]
    db: String,
    /// Artifact root URL handed to workers (a directory or s3://bucket/prefix).
    #[arg(long, env = "PUSHGEN_ARTIFACTS")]
    artifacts: String,
    /// gRPC listen address (port 0 picks a free port).
    #[arg(long, env = "PUSHGEN_LISTEN", default_value = "127.0.0.1:7070")]
    listen: String,
    /// Metrics HTTP listen address (/metrics, /status).
    #[arg(long, env = "PUSHGEN_METRICS_LISTEN", default_value = "127.0.0.1:7071")]
    metrics_listen: String,
    /// File holding the bearer token every RPC must carry.
    #[arg(long, env = "PUSHGEN_TOKEN_FILE")]
    token_file: PathBuf,
    /// TLS certificate chain (PEM); with --tls-key, serve TLS.
    #[arg(long, env = "PUSHGEN_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// TLS private key (PEM).
    #[arg(long, env = "PUSHGEN_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Write {"grpc": ADDR, "metrics": ADDR} here once listening.
    #[arg(long, env = "PUSHGEN_READY_FILE")]
    ready_file: Option<PathBuf>,
    /// Lease time to live, seconds.
    #[arg(long, env = "PUSHGEN_LEASE_TTL_S", default_value_t = 30.0)]
    lease_ttl_s: f64,
    /// Heartbeat interval asked of workers, seconds.
    #[arg(long, env = "PUSHGEN_HEARTBEAT_S", default_value_t = 10.0)]
    heartbeat_s: f64,
    /// Leases a job may get before it (and its campaign) fails.
    #[arg(long, env = "PUSHGEN_MAX_ATTEMPTS", default_value_t = 4)]
    max_attempts: u32,
    /// Backoff after the first failed attempt, seconds (doubles each attempt).
    #[arg(long, env = "PUSHGEN_BACKOFF_S", default_value_t = 1.0)]
    backoff_s: f64,
    /// Longest backoff, seconds.
    #[arg(long, env = "PUSHGEN_BACKOFF_MAX_S", default_value_t = 60.0)]
    backoff_max_s: f64,
}

#[derive(Clone, Copy, ValueEnum)]
enum Backend {
    Sqlite,
    Postgres,
}

#[derive(clap::Args)]
struct BenchArgs {
    /// Job store backend.
    #[arg(
        long,
        env = "PUSHGEN_BENCH_BACKEND",
        value_enum,
        default_value = "sqlite"
    )]
    backend: Backend,
    /// PostgreSQL URL (for --backend postgres).
    #[arg(long, env = "PUSHGEN_TEST_POSTGRES_URL")]
    postgres_url: Option<String>,
    /// Concurrent simulated workers.
    #[arg(long, env = "PUSHGEN_BENCH_WORKERS", default_value_t = 64)]
    workers: usize,
    /// Jobs to run.
    #[arg(long, env = "PUSHGEN_BENCH_JOBS", default_value_t = 20_000)]
    jobs: usize,
    /// Jobs per LeaseJobs call.
    #[arg(long, env = "PUSHGEN_BENCH_LEASE_MAX", default_value_t = 1)]
    lease_max: u32,
    /// Print one JSON object.
    #[arg(long, env = "PUSHGEN_JSON")]
    json: bool,
}

#[derive(clap::Args)]
struct LoadArgs {
    /// Job store backend.
    #[arg(
        long,
        env = "PUSHGEN_BENCH_BACKEND",
        value_enum,
        default_value = "sqlite"
    )]
    backend: Backend,
    /// PostgreSQL URL (for --backend postgres).
    #[arg(long, env = "PUSHGEN_TEST_POSTGRES_URL")]
    postgres_url: Option<String>,
    /// Simulated workers, each on its own connection.
    #[arg(long, default_value_t = 1000)]
    workers: usize,
    /// Clients streaming WatchCampaign on the bench campaign.
    #[arg(long, default_value_t = 50)]
    watchers: usize,
    /// How long the workers keep leasing, seconds.
    #[arg(long, default_value_t = 60.0)]
    duration_s: f64,
    /// How long each job "runs", seconds.
    #[arg(long, default_value_t = 2.0)]
    job_s: f64,
    /// Heartbeat interval while a job runs, seconds.
    #[arg(long, default_value_t = 0.5)]
    heartbeat_s: f64,
    /// Print one JSON object.
    #[arg(long, env = "PUSHGEN_JSON")]
    json: bool,
}

fn secs(name: &str, v: f64) -> anyhow::Result<Duration> {
    anyhow::ensure!(
        v.is_finite() && v > 0.0 && v < 86_400.0,
        "--{name} must be a positive number of seconds under a day, got {v}"
    );
    Ok(Duration::from_secs_f64(v))
}

async fn serve(a: ServeArgs) -> anyhow::Result<()> {
    let token = pushgen_proto::token_from(None, Some(&a.token_file))?;
    let tls = match (&a.tls_cert, &a.tls_key) {
        (Some(c), Some(k)) => Some(TlsFiles::read(c, k).map_err(anyhow::Error::msg)?),
        _ => None,
    };
    let store = store::open(&a.db)
        .await
        .with_context(|| format!("opening the job store {}", a.db))?;
    let mut config = Config::new(store, token, a.artifacts.clone());
    config.lease_ttl = secs("lease-ttl-s", a.lease_ttl_s)?;
    config.heartbeat_interval = secs("heartbeat-s", a.heartbeat_s)?;
    anyhow::ensure!(
        (1..=100).contains(&a.max_attempts),
        "--max-attempts must be in [1, 100], got {}",
        a.max_attempts
    );
    config.retry = RetryPolicy {
        max_attempts: a.max_attempts,
        backoff_base_ms: secs("backoff-s", a.backoff_s)?.as_millis() as i64,
        backoff_max_ms: secs("backoff-max-s", a.backoff_max_s)?.as_millis() as i64,
    };
    config.tls = tls;
    let grpc = tokio::net::TcpListener::bind(&a.listen)
        .await
        .with_context(|| format!("binding the gRPC address {}", a.listen))?;
    let metrics = tokio::net::TcpListener::bind(&a.metrics_listen)
        .await
        .with_context(|| format!("binding the metrics address {}", a.metrics_listen))?;
    let (g, m) = (grpc.local_addr()?, metrics.local_addr()?);
    tracing::info!(grpc = %g, metrics = %m, db = %a.db, artifacts = %a.artifacts,
        tls = config.tls.is_some(), "coordinator listening");
    println!("grpc {g}\nmetrics {m}");
    if let Some(path) = &a.ready_file {
        let body = serde_json::json!({ "grpc": g.to_string(), "metrics": m.to_string() });
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, body.to_string())
            .with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    }
    pushgen_coordinator::run(grpc, Some(metrics), config, shutdown_signal()).await?;
    tracing::info!("coordinator stopped");
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
    tracing::info!("shutting down");
}

fn bench_backend(backend: Backend, postgres_url: Option<String>) -> anyhow::Result<BenchBackend> {
    Ok(match backend {
        Backend::Sqlite => BenchBackend::Sqlite,
        Backend::Postgres => BenchBackend::Postgres(postgres_url.context(
            "--backend postgres needs --postgres-url or PUSHGEN_TEST_POSTGRES_URL \
             (scripts/postgres-test.sh starts a throwaway server and sets it)",
        )?),
    })
}

async fn bench(a: BenchArgs) -> anyhow::Result<()> {
    let backend = bench_backend(a.backend, a.postgres_url)?;
    anyhow::ensure!(
        a.workers >= 1 && a.workers <= 4096,
        "--workers must be in [1, 4096]"
    );
    anyhow::ensure!(
        a.jobs >= 1 && a.jobs <= 10_000_000,
        "--jobs must be in [1, 10000000]"
    );
    let r = pushgen_coordinator::bench::run(BenchConfig {
        backend,
        workers: a.workers,
        jobs: a.jobs,
        lease_max: a.lease_max,
        dir: None,
    })
    .await?;
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!(
            "{}: {} workers, {} jobs, {} per lease: {:.0} jobs/s ({:.0} RPC/s) in {:.2} s; \
             lease p50 {:.2} ms p99 {:.2} ms, complete p50 {:.2} ms p99 {:.2} ms",
            r.backend,
            r.workers,
            r.jobs,
            r.lease_max,
            r.jobs_per_s,
            r.rpcs_per_s,
            r.seconds,
            r.lease_p50_ms,
            r.lease_p99_ms,
            r.complete_p50_ms,
            r.complete_p99_ms
        );
        println!("claim plan: {}", r.claim_plan.replace('\n', " | "));
    }
    Ok(())
}

async fn load(a: LoadArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        (1..=10_000).contains(&a.workers),
        "--workers must be in [1, 10000]"
    );
    anyhow::ensure!(a.watchers <= 1000, "--watchers must be at most 1000");
    let duration = secs("duration-s", a.duration_s)?;
    let job_time = secs("job-s", a.job_s)?;
    let heartbeat = secs("heartbeat-s", a.heartbeat_s)?;
    // Every worker can finish a job per job time, plus the one it holds at the end; a quarter
    // more so that no worker ever finds the queue empty.
    let jobs = (a.workers as f64 * (duration.as_secs_f64() / job_time.as_secs_f64() + 1.0) * 1.25)
        .ceil() as usize;
    let r = pushgen_coordinator::bench::load::run(LoadConfig {
        coordinator: std::env::current_exe().context("finding this binary")?,
        backend: bench_backend(a.backend, a.postgres_url)?,
        workers: a.workers,
        watchers: a.watchers,
        duration,
        job_time,
        heartbeat,
        jobs,
    })
    .await?;
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        println!(
            "{}: {} workers ({} s jobs, heartbeat every {} s), {} watchers, {:.0} s: \
             {} jobs, {:.0} jobs/s",
            r.backend,
            r.workers,
            r.job_time_s,
            r.heartbeat_s,
            r.watchers,
            r.seconds,
            r.jobs_done,
            r.jobs_per_s
        );
        for (rpc, l) in [
            ("LeaseJobs", &r.lease),
            ("Heartbeat", &r.heartbeat),
            ("CompleteJob", &r.complete),
        ] {
            println!(
                "{rpc}: {} calls, p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
                l.calls, l.p50_ms, l.p99_ms, l.max_ms
            );
        }
        println!(
            "errors: {} {:?}; leases lost: {}; watch events: {}",
            r.error_total, r.errors, r.leases_lost, r.watch_events
        );
        println!(
            "coordinator peak RSS {:.1} MB (load generator {:.1} MB); SIGTERM to exit {:.2} s; \
             RLIMIT_NOFILE {}",
            r.coordinator_peak_rss_mb, r.client_peak_rss_mb, r.shutdown_s, r.nofile_limit
        );
    }
    anyhow::ensure!(
        r.error_total == 0 && r.leases_lost == 0,
        "{} calls failed and {} leases were lost",
        r.error_total,
        r.leases_lost
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    match cli.command {
        Command::Serve(a) => rt.block_on(serve(a)),
        Command::Bench(a) => rt.block_on(bench(a)),
        Command::Load(a) => rt.block_on(load(a)),
    }
}

//! The gRPC server: the `Campaigns` and `Workers` services over one [`JobStore`], bearer-token
//! auth on every RPC of both, optional TLS (rustls), the standard health service, the lease
//! reaper, and the metrics HTTP server beside it. [`run`] is the entry point; this module holds
//! it and its configuration, and each concern has its own module:
//!
//! - `pushgen_proto::Auth`: the bearer-token interceptor (shared with the policy server);
//! - `shared`: the state the services, batchers, reaper and metrics share; `registry`: the
//!   registered workers; `spec_cache`: decoded campaign specs;
//! - `batching`: group commit of `LeaseJobs` and `CompleteJob` calls (up to [`MAX_BATCH`]
//!   calls in one store transaction);
//! - `reaper`: takes back expired leases;
//! - [`campaigns`] and [`workers`]: the two services; `watch`: `WatchCampaign`'s events;
//!   `messages`: protocol messages from store rows; `report`: `GetReport`'s answer;
//!   [`validation`]: the limit of every request field and the checks every RPC runs first;
//!   `errors`: store errors as gRPC statuses.
//!
//! `LeaseJobs` with `wait_ms` long-polls: it waits on a notification that jobs may have become
//! ready (a submission, a completion that unblocked dependants, a requeue, a release), and
//! looks again at least every second (retry backoffs end on their own).
//!
//! [`JobStore`]: crate::store::JobStore

mod batching;
pub mod campaigns;
mod errors;
mod messages;
mod reaper;
mod registry;
mod report;
mod rpc_timing;
mod shared;
mod spec_cache;
mod training;
pub mod validation;
mod watch;
pub mod workers;

pub use campaigns::{CampaignsService, decode_params, new_campaign, new_campaign_id};
pub(crate) use messages::campaign_messages;
pub use pushgen_proto::{Auth, TlsFiles};
pub(crate) use shared::Core;
pub(crate) use training::LiveTraining;
pub use workers::WorkersService;

use crate::store::{RetryPolicy, SharedStore};
use pushgen_proto::v1::campaigns_server::CampaignsServer;
use pushgen_proto::v1::workers_server::WorkersServer;
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;
use tokio::net::TcpListener;
use tonic::transport::Server;

pub use validation::{MAX_LEASE_JOBS, MAX_REQUEST_BYTES, MAX_SUMMARY_BYTES, MAX_WAIT_MS};

/// Most calls one batch transaction serves.
pub const MAX_BATCH: usize = 128;

/// What the coordinator runs with.
#[derive(Clone)]
pub struct Config {
    /// The job store.
    pub store: SharedStore,
    /// The bearer token every RPC must carry.
    pub token: String,
    /// The artifact root URL handed to workers (a directory or `s3://` URL).
    pub artifact_root: String,
    /// Lease time to live.
    pub lease_ttl: Duration,
    /// How often workers should heartbeat (well under the TTL).
    pub heartbeat_interval: Duration,
    /// Retry policy.
    pub retry: RetryPolicy,
    /// TLS identity; `None` serves plain HTTP/2.
    pub tls: Option<TlsFiles>,
    /// How often the reaper looks for expired leases (default: TTL / 4, at most 1 s).
    pub reaper_interval: Option<Duration>,
}

impl Config {
    /// Defaults (30 s TTL, 10 s heartbeats, 4 attempts) around a store, token and root.
    pub fn new(
        store: SharedStore,
        token: impl Into<String>,
        artifact_root: impl Into<String>,
    ) -> Self {
        Self {
            store,
            token: token.into(),
            artifact_root: artifact_root.into(),
            lease_ttl: Duration::from_secs(30),
            heartbeat_interval: Duration::from_secs(10),
            retry: RetryPolicy::default(),
            tls: None,
            reaper_interval: None,
        }
    }
}

/// Errors starting or running the server.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The configuration is not usable.
    #[error("invalid coordinator configuration: {0}")]
    Config(String),
    /// The gRPC transport failed.
    #[error("gRPC server failed: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// The metrics server failed.
    #[error("metrics server failed: {0}")]
    Io(#[from] std::io::Error),
}

/// Serves the coordinator on `grpc` (and, if given, the metrics HTTP server on `metrics`)
/// until `shutdown` resolves. The caller binds the listeners, so tests can use port 0.
pub async fn run<F>(
    grpc: TcpListener,
    metrics: Option<TcpListener>,
    config: Config,
    shutdown: F,
) -> Result<(), ServerError>
where
    F: Future<Output = ()> + Send + 'static,
{
    if config.token.trim().is_empty() {
        return Err(ServerError::Config(
            "the bearer token is empty: give a token file with a non-empty token".into(),
        ));
    }
    if config.lease_ttl < Duration::from_millis(50) {
        return Err(ServerError::Config(
            "the lease TTL must be at least 50 ms".into(),
        ));
    }
    if config.heartbeat_interval >= config.lease_ttl {
        return Err(ServerError::Config(format!(
            "the heartbeat interval ({:?}) must be shorter than the lease TTL ({:?})",
            config.heartbeat_interval, config.lease_ttl
        )));
    }
    let (queues, receivers) = batching::queues();
    let core = Arc::new(Core::new(config.clone(), queues));
    // `stop` turns true when `shutdown` resolves; its sender is dropped (which the receivers
    // also take as a stop) when the gRPC server ends for another reason. The batchers get
    // their own signal, sent only after the gRPC server has finished its in-flight calls,
    // which still need them.
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let (batchers_stop_tx, batchers_stop_rx) = tokio::sync::watch::channel(false);
    let stop_everything = async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    };
    let stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|s| *s).await;
    };

    // Every task started here is in `tasks` (or is `metrics_task`) and is awaited before
    // `run` returns, so nothing the coordinator started outlives it.
    let mut tasks = tokio::task::JoinSet::new();
    batching::spawn(
        &mut tasks,
        core.clone(),
        receivers,
        config.store.parallel_batches(),
        batchers_stop_rx,
    );
    tasks.spawn(reaper::run(core.clone(), stop_rx.clone()));

    let metrics_task = match metrics {
        Some(l) => {
            let app = crate::metrics::router(core.clone());
            let stop = stopped(stop_rx.clone());
            Some(tokio::spawn(async move {
                axum::serve(l, app).with_graceful_shutdown(stop).await
            }))
        }
        None => None,
    };

    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_service_status("pushgen.v1.Campaigns", tonic_health::ServingStatus::Serving)
        .await;
    health
        .set_service_status("pushgen.v1.Workers", tonic_health::ServingStatus::Serving)
        .await;
    health
        .set_service_status("", tonic_health::ServingStatus::Serving)
        .await;

    let auth = core.auth.clone();
    // Requests are small (`MAX_REQUEST_BYTES` bounds what one can make the server decode);
    // answers (a campaign's jobs) can be large.
    let answer_limit = pushgen_proto::client::MAX_MESSAGE_BYTES;
    let campaigns = CampaignsServer::new(CampaignsService(core.clone()))
        .max_decoding_message_size(MAX_REQUEST_BYTES)
        .max_encoding_message_size(answer_limit);
    let workers = WorkersServer::new(WorkersService(core.clone()))
        .max_decoding_message_size(MAX_REQUEST_BYTES)
        .max_encoding_message_size(answer_limit);
    let mut builder = Server::builder().tcp_nodelay(true);
    if let Some(tls) = &config.tls {
        builder = builder.tls_config(tls.server_config())?;
    }
    let result = builder
        .layer(rpc_timing::RpcTimingLayer::new(core.metrics.clone()))
        .add_service(health_service)
        .add_service(tonic::service::interceptor::InterceptedService::new(
            campaigns,
            auth.clone(),
        ))
        .add_service(tonic::service::interceptor::InterceptedService::new(
            workers, auth,
        ))
        .serve_with_incoming_shutdown(
            // TCP_NODELAY on every accepted connection: without it, Nagle's algorithm and
            // delayed ACKs hold small responses back for ~40 ms.
            tonic::transport::server::TcpIncoming::from(grpc).with_nodelay(Some(true)),
            stop_everything,
        )
        .await;
    // The server has returned, so `stop_everything` was dropped: the reaper and the metrics
    // server have been told to stop either way.
    let _ = batchers_stop_tx.send(true);
    while let Some(ended) = tasks.join_next().await {
        if let Err(e) = ended {
            tracing::warn!(error = %e, "a coordinator task ended abnormally");
        }
    }
    if let Some(m) = metrics_task {
        match m.await {
            Ok(r) => r?,
            Err(e) => tracing::warn!(error = %e, "metrics server task ended abnormally"),
        }
    }
    result?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use pushgen_proto::v1;

    /// `run` must not return while a task it started is alive: the server runs on its own
    /// runtime (the client on another), and once `run` has returned that runtime must have
    /// exactly the tasks it had before `run` started. The batchers, the reaper and the
    /// metrics server all ran, because the client leased, heartbeated and completed a job.
    /// The runtime is single-threaded so that a task that has just finished has also been
    /// released when `run` is polled again.
    #[test]
    fn run_returns_only_after_every_task_it_started_has_ended() {
        let dir = tempfile::tempdir().unwrap();
        let server_rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        server_rt.block_on(async {
            let db = format!("sqlite://{}", dir.path().join("tasks.db").display());
            let store = crate::store::open(&db).await.unwrap();
            store
                .create_campaign(crate::bench::bench_campaign(2), crate::now_ms())
                .await
                .unwrap();
            let grpc = TcpListener::bind("127.0.0.1:0").await.unwrap();
            let metrics = TcpListener::bind("127.0.0.1:0").await.unwrap();
            let endpoint = format!("http://{}", grpc.local_addr().unwrap());
            let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
            let client = std::thread::spawn(move || {
                let rt = tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                    .unwrap();
                let outcome = rt.block_on(async {
                    let mut c = pushgen_proto::connect_workers(&endpoint, "t0ken", None).await?;
                    let worker_id = c
                        .register_worker(v1::RegisterWorkerRequest {
                            name: "tasks".into(),
                            kinds: vec![v1::JobKind::Noop as i32],
                            eval_policies: vec![],
                            spec_features: vec![],
                        })
                        .await?
                        .into_inner()
                        .worker_id;
                    let job = c
                        .lease_jobs(v1::LeaseJobsRequest {
                            worker_id: worker_id.clone(),
                            kinds: vec![],
                            eval_policies: vec![],
                            max_jobs: 1,
                            wait_ms: 0,
                        })
                        .await?
                        .into_inner()
                        .jobs
                        .pop()
                        .ok_or_else(|| anyhow::anyhow!("no job leased"))?;
                    c.heartbeat(v1::HeartbeatRequest {
                        worker_id,
                        leases: vec![v1::LeaseProgress {
                            job_id: job.job_id,
                            lease_token: job.lease_token.clone(),
                            progress: 0.5,
                            samples: 0,
                            training: None,
                        }],
                    })
                    .await?;
                    c.complete_job(v1::CompleteJobRequest {
                        job_id: job.job_id,
                        lease_token: job.lease_token,
                        outputs: vec![],
                        summary_json: String::new(),
                        cpu_ms: 0,
                    })
                    .await?;
                    anyhow::Ok(())
                });
                let _ = stop_tx.send(());
                outcome
            });
            // The store's own short-lived tasks (a connection going back to its pool) settle
            // first, so that the count before `run` is only of tasks that stay.
            tokio::time::sleep(Duration::from_millis(300)).await;
            let before = tokio::runtime::Handle::current()
                .metrics()
                .num_alive_tasks();
            let config = Config::new(store, "t0ken", "bench://none");
            run(grpc, Some(metrics), config, async {
                let _ = stop_rx.await;
            })
            .await
            .unwrap();
            // A task `run` leaked stays alive for good; the store's short-lived ones end
            // within moments, so poll (bounded) instead of reading the count once.
            let alive = || {
                tokio::runtime::Handle::current()
                    .metrics()
                    .num_alive_tasks()
            };
            let deadline = std::time::Instant::now() + Duration::from_secs(10);
            let mut after = alive();
            while after > before && std::time::Instant::now() < deadline {
                tokio::time::sleep(Duration::from_millis(50)).await;
                after = alive();
            }
            client.join().unwrap().unwrap();
            assert!(
                after <= before,
                "tasks alive 10 s after run returned: {after}, before it started: {before}"
            );
        });
    }
}

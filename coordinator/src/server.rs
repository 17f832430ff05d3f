//! The gRPC server: the `Campaigns` and `Workers` services over one [`JobStore`], bearer-token
//! auth on every RPC of both, optional TLS (rustls), the standard health service, the lease
//! reaper, and the metrics HTTP server beside it.
//!
//! Throughput: `LeaseJobs` and `CompleteJob` calls are queued to two batcher tasks that each
//! drain whatever is waiting (up to [`MAX_BATCH`]) into one store transaction, so under load
//! many workers share a commit and at low load a call goes straight through.
//!
//! `LeaseJobs` with `wait_ms` long-polls: it waits on a notification that jobs may have become
//! ready (a submission, a completion that unblocked dependants, a requeue, a release), and
//! looks again at least every second (retry backoffs end on their own).

use crate::dag;
use crate::metrics::Metrics;
use crate::now_ms;
use crate::store::{
    Beat, Completion, JobRow, Lease, LeaseRequest, NewCampaign, NewJob, RetryPolicy, SharedStore,
    StoreError,
};
use prost::Message;
use pushgen_proto::v1::campaigns_server::{Campaigns, CampaignsServer};
use pushgen_proto::v1::workers_server::{Workers, WorkersServer};
use pushgen_proto::{CampaignSpec, JobParams, campaign_prefix, derive_seed, v1};
use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::net::TcpListener;
use tokio::sync::{Notify, mpsc, oneshot, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::service::Interceptor;
use tonic::transport::{Identity, Server, ServerTlsConfig};
use tonic::{Request, Response, Status};

/// Most calls one batch transaction serves.
pub const MAX_BATCH: usize = 128;
/// Largest `summary_json` accepted.
pub const MAX_SUMMARY_BYTES: usize = 256 * 1024;
/// Longest `wait_ms` honoured.
pub const MAX_WAIT_MS: u32 = 60_000;
/// Most jobs one `LeaseJobs` call grants.
pub const MAX_LEASE_JOBS: u32 = 256;

/// PEM files of the server's TLS identity.
#[derive(Debug, Clone)]
pub struct TlsFiles {
    /// Certificate chain, PEM.
    pub cert_pem: Vec<u8>,
    /// Private key, PEM.
    pub key_pem: Vec<u8>,
}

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

/// A registered worker incarnation.
#[derive(Debug, Clone)]
pub(crate) struct WorkerInfo {
    pub(crate) name: String,
    pub(crate) kinds: Vec<v1::JobKind>,
    pub(crate) policies: Vec<v1::EvalPolicy>,
    pub(crate) last_seen: Instant,
}

type LeaseReply = oneshot::Sender<Result<Vec<Lease>, Status>>;
type CompleteReply = oneshot::Sender<Result<crate::store::Completed, Status>>;

/// State shared by the services, the reaper and the metrics server.
pub(crate) struct Core {
    pub(crate) store: SharedStore,
    pub(crate) config: Config,
    pub(crate) metrics: Metrics,
    pub(crate) workers: Mutex<HashMap<String, WorkerInfo>>,
    /// Jobs may have become ready.
    ready: Notify,
    /// Bumped on every change of any campaign (watchers re-read theirs).
    changed: watch::Sender<u64>,
    specs: Mutex<HashMap<String, Arc<v1::CampaignSpec>>>,
    lease_tx: mpsc::Sender<(LeaseRequest, LeaseReply)>,
    complete_tx: mpsc::Sender<(Completion, CompleteReply)>,
    pub(crate) started: Instant,
}

impl Core {
    fn bump(&self) {
        self.changed.send_modify(|g| *g += 1);
    }

    pub(crate) fn live_workers(&self) -> usize {
        let horizon = self.config.heartbeat_interval * 3;
        let w = self.workers.lock().unwrap_or_else(|e| e.into_inner());
        w.values()
            .filter(|w| w.last_seen.elapsed() <= horizon)
            .count()
    }

    async fn spec_of(&self, campaign_id: &str) -> Result<Arc<v1::CampaignSpec>, Status> {
        if let Some(s) = self
            .specs
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(campaign_id)
        {
            return Ok(s.clone());
        }
        let row = self
            .store
            .get_campaign(campaign_id)
            .await
            .map_err(store_status)?
            .ok_or_else(|| Status::not_found(format!("no campaign {campaign_id}")))?;
        let spec = Arc::new(
            v1::CampaignSpec::decode(row.spec.as_slice())
                .map_err(|e| Status::internal(format!("stored spec does not decode: {e}")))?,
        );
        self.specs
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(campaign_id.to_string(), spec.clone());
        Ok(spec)
    }

    fn touch_worker(&self, worker_id: &str) -> Result<WorkerInfo, Status> {
        let mut w = self.workers.lock().unwrap_or_else(|e| e.into_inner());
        let info = w.get_mut(worker_id).ok_or_else(|| {
            Status::not_found(format!(
                "unknown worker id {worker_id:?} (the coordinator restarted or never saw it): \
                 call RegisterWorker again"
            ))
        })?;
        info.last_seen = Instant::now();
        Ok(info.clone())
    }
}

/// The gRPC status of a store error.
pub(crate) fn store_status(e: StoreError) -> Status {
    match e {
        StoreError::NotFound(m) => Status::not_found(m),
        StoreError::Fenced(m) => Status::failed_precondition(m),
        StoreError::Conflict(m) => Status::already_exists(m),
        StoreError::Invalid(m) => Status::invalid_argument(m),
        other => {
            tracing::error!(error = %other, "job store error");
            Status::unavailable(format!("{other}; retry later"))
        }
    }
}

/// Checks `authorization: Bearer <token>` on every request.
#[derive(Clone)]
pub struct Auth {
    expected: Arc<[u8]>,
}

impl Auth {
    /// An interceptor that accepts `token`.
    pub fn new(token: &str) -> Self {
        Self {
            expected: format!("Bearer {}", token.trim()).into_bytes().into(),
        }
    }
}

impl Interceptor for Auth {
    fn call(&mut self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(value) = req.metadata().get("authorization") else {
            return Err(Status::unauthenticated(
                "missing bearer token: send `authorization: Bearer <token>` with the \
                 coordinator's token (--token/--token-file or PUSHGEN_TOKEN; `pushgen up` \
                 writes it under its --data directory)",
            ));
        };
        let got = value.as_bytes();
        // Constant-time comparison of equal-length values.
        let same = got.len() == self.expected.len()
            && got
                .iter()
                .zip(self.expected.iter())
                .fold(0u8, |acc, (a, b)| acc | (a ^ b))
                == 0;
        if !same {
            return Err(Status::unauthenticated(
                "wrong bearer token: use the token the coordinator was started with \
                 (--token-file / PUSHGEN_TOKEN)",
            ));
        }
        Ok(req)
    }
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
    let (lease_tx, lease_rx) = mpsc::channel(4096);
    let (complete_tx, complete_rx) = mpsc::channel(4096);
    let core = Arc::new(Core {
        store: config.store.clone(),
        metrics: Metrics::new(),
        workers: Mutex::new(HashMap::new()),
        ready: Notify::new(),
        changed: watch::channel(0).0,
        specs: Mutex::new(HashMap::new()),
        lease_tx,
        complete_tx,
        started: Instant::now(),
        config: config.clone(),
    });
    let (stop_tx, stop_rx) = watch::channel(false);
    tokio::spawn(async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    });
    let stopped = |mut rx: watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|s| *s).await;
    };

    // SQLite has one writer: one batcher per queue. PostgreSQL commits concurrent
    // transactions in parallel (and flushes their WAL together): a few batchers per queue.
    let lease_rx = Arc::new(tokio::sync::Mutex::new(lease_rx));
    let complete_rx = Arc::new(tokio::sync::Mutex::new(complete_rx));
    for _ in 0..config.store.parallel_batches().max(1) {
        tokio::spawn(lease_batcher(core.clone(), lease_rx.clone()));
        tokio::spawn(complete_batcher(core.clone(), complete_rx.clone()));
    }
    let reaper = tokio::spawn(reaper(core.clone(), stop_rx.clone()));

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

    let auth = Auth::new(&config.token);
    let limit = pushgen_proto::client::MAX_MESSAGE_BYTES;
    let campaigns = CampaignsServer::new(CampaignsService(core.clone()))
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit);
    let workers = WorkersServer::new(WorkersService(core.clone()))
        .max_decoding_message_size(limit)
        .max_encoding_message_size(limit);
    let mut builder = Server::builder().tcp_nodelay(true);
    if let Some(tls) = &config.tls {
        pushgen_proto::client::install_crypto_provider();
        builder = builder.tls_config(
            ServerTlsConfig::new().identity(Identity::from_pem(&tls.cert_pem, &tls.key_pem)),
        )?;
    }
    let result = builder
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
            stopped(stop_rx.clone()),
        )
        .await;
    reaper.abort();
    if let Some(m) = metrics_task {
        match m.await {
            Ok(r) => r?,
            Err(e) => tracing::warn!(error = %e, "metrics server task ended abnormally"),
        }
    }
    result?;
    Ok(())
}

/// Waits for one call, then takes whatever else is already queued, up to [`MAX_BATCH`].
async fn next_batch<T>(rx: &tokio::sync::Mutex<mpsc::Receiver<T>>) -> Option<Vec<T>> {
    let mut rx = rx.lock().await;
    let first = rx.recv().await?;
    let mut calls = vec![first];
    // Let the handlers that are already runnable enqueue their calls too (group commit):
    // yielding costs nothing when nothing else is runnable, and under load it turns many
    // one-call transactions into a few large ones.
    let mut quiet = 0;
    while calls.len() < MAX_BATCH && quiet < LINGER_YIELDS {
        let before = calls.len();
        while calls.len() < MAX_BATCH {
            match rx.try_recv() {
                Ok(c) => calls.push(c),
                Err(_) => break,
            }
        }
        quiet = if calls.len() == before { quiet + 1 } else { 0 };
        tokio::task::yield_now().await;
    }
    Some(calls)
}

/// Consecutive yields without a new call after which a batch is closed.
const LINGER_YIELDS: u32 = 3;

/// Sends one error to every caller of a failed batch.
fn fail_batch<T, R>(calls: Vec<(T, oneshot::Sender<Result<R, Status>>)>, e: StoreError) {
    let status = store_status(e);
    for (_, reply) in calls {
        let _ = reply.send(Err(status.clone()));
    }
}

type Queue<T> = Arc<tokio::sync::Mutex<mpsc::Receiver<T>>>;

async fn lease_batcher(core: Arc<Core>, rx: Queue<(LeaseRequest, LeaseReply)>) {
    while let Some(calls) = next_batch(&rx).await {
        core.metrics.observe_batch("lease", calls.len());
        let reqs: Vec<LeaseRequest> = calls.iter().map(|(r, _)| r.clone()).collect();
        match core.store.lease(&reqs, now_ms()).await {
            Ok(results) => {
                let mut any = false;
                for ((_, reply), leases) in calls.into_iter().zip(results) {
                    for l in &leases {
                        core.metrics.lease_granted(&l.job.kind, &l.job.class);
                    }
                    any |= !leases.is_empty();
                    let _ = reply.send(Ok(leases));
                }
                if any {
                    core.bump();
                }
            }
            Err(e) => fail_batch(calls, e),
        }
    }
}

async fn complete_batcher(core: Arc<Core>, rx: Queue<(Completion, CompleteReply)>) {
    while let Some(calls) = next_batch(&rx).await {
        core.metrics.observe_batch("complete", calls.len());
        let batch: Vec<Completion> = calls.iter().map(|(c, _)| c.clone()).collect();
        match core.store.complete(&batch, now_ms()).await {
            Ok(results) => {
                let mut unblocked = false;
                let mut finished: Vec<String> = Vec::new();
                for ((c, reply), r) in calls.into_iter().zip(results) {
                    let r = match r {
                        Ok(done) => {
                            unblocked |= done.unblocked > 0;
                            core.metrics.job_completed(&done, &c.outputs);
                            if done.campaign_succeeded && !finished.contains(&done.campaign_id) {
                                tracing::info!(campaign = %done.campaign_id, "campaign succeeded");
                                finished.push(done.campaign_id.clone());
                            }
                            Ok(done)
                        }
                        Err(e) => Err(store_status(e)),
                    };
                    let _ = reply.send(r);
                }
                if unblocked {
                    core.ready.notify_waiters();
                }
                core.bump();
            }
            Err(e) => fail_batch(calls, e),
        }
    }
}

async fn reaper(core: Arc<Core>, mut stop: watch::Receiver<bool>) {
    let every = core.config.reaper_interval.unwrap_or_else(|| {
        (core.config.lease_ttl / 4).clamp(Duration::from_millis(10), Duration::from_secs(1))
    });
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = stop.wait_for(|s| *s) => return,
        }
        match core.store.reap_expired(&core.config.retry, now_ms()).await {
            Ok(expired) if !expired.is_empty() => {
                for e in &expired {
                    core.metrics.lease_expired(&e.class, e.requeued);
                    tracing::warn!(
                        job = e.job_id, campaign = %e.campaign_id, worker = %e.worker_id,
                        requeued = e.requeued, "lease expired"
                    );
                }
                core.ready.notify_waiters();
                core.bump();
            }
            Ok(_) => {}
            Err(e) => tracing::error!(error = %e, "reaper pass failed"),
        }
    }
}

// ---------------------------------------------------------------------------------------
// Campaigns
// ---------------------------------------------------------------------------------------

/// The client-facing service.
pub struct CampaignsService(pub(crate) Arc<Core>);

fn counts_add(c: &mut v1::JobCounts, state: v1::JobState, n: u32) {
    match state {
        v1::JobState::Blocked => c.blocked += n,
        v1::JobState::Ready => c.ready += n,
        v1::JobState::Leased => c.leased += n,
        v1::JobState::Succeeded => c.succeeded += n,
        v1::JobState::Failed => c.failed += n,
        v1::JobState::Cancelled => c.cancelled += n,
        v1::JobState::Unspecified => {}
    }
    c.total += n;
}

fn stage_kind(stage: &str) -> (v1::JobKind, v1::EvalPolicy) {
    match stage.strip_prefix("evaluate/") {
        Some(p) => (
            v1::JobKind::Evaluate,
            v1::EvalPolicy::from_name(p).unwrap_or_default(),
        ),
        None => (
            v1::JobKind::from_name(stage).unwrap_or_default(),
            v1::EvalPolicy::Unspecified,
        ),
    }
}

impl Core {
    pub(crate) async fn campaign_message(
        &self,
        row: crate::store::CampaignRow,
        with_spec: bool,
    ) -> Result<v1::Campaign, Status> {
        let stages_rows = self
            .store
            .stage_counts(&row.id)
            .await
            .map_err(store_status)?;
        let mut stages: Vec<v1::StageStatus> = Vec::new();
        let mut totals = v1::JobCounts::default();
        let mut order: Vec<&str> = dag::STAGES.to_vec();
        for s in &stages_rows {
            if !order.contains(&s.class.as_str()) {
                order.push(&s.class);
            }
        }
        for name in order {
            let rows: Vec<_> = stages_rows.iter().filter(|r| r.class == name).collect();
            if rows.is_empty() {
                continue;
            }
            let (kind, policy) = stage_kind(name);
            let mut st = v1::StageStatus {
                stage: name.to_string(),
                kind: kind as i32,
                policy: policy as i32,
                counts: Some(v1::JobCounts::default()),
                progress: 0.0,
                samples: 0,
            };
            let counts = st.counts.get_or_insert_with(Default::default);
            let mut progress = 0.0;
            for r in &rows {
                counts_add(counts, r.state, r.count as u32);
                counts_add(&mut totals, r.state, r.count as u32);
                if matches!(r.state, v1::JobState::Succeeded | v1::JobState::Leased) {
                    progress += r.progress;
                    st.samples += r.samples as u64;
                }
            }
            st.progress = if counts.total > 0 {
                (progress / counts.total as f64).clamp(0.0, 1.0)
            } else {
                0.0
            };
            stages.push(st);
        }
        let spec = if with_spec {
            Some(
                v1::CampaignSpec::decode(row.spec.as_slice())
                    .map_err(|e| Status::internal(format!("stored spec does not decode: {e}")))?,
            )
        } else {
            None
        };
        Ok(v1::Campaign {
            id: row.id,
            name: row.name,
            state: row.state as i32,
            spec,
            created_at_ms: row.created_ms,
            updated_at_ms: row.updated_ms,
            error: row.error,
            stages,
            totals: Some(totals),
        })
    }

    async fn campaign_or_404(&self, id: &str) -> Result<crate::store::CampaignRow, Status> {
        self.store
            .get_campaign(id)
            .await
            .map_err(store_status)?
            .ok_or_else(|| {
                Status::not_found(format!(
                    "no campaign {id:?}: list campaigns with ListCampaigns (`pushgen status`)"
                ))
            })
    }
}

fn job_info(j: JobRow) -> v1::JobInfo {
    v1::JobInfo {
        job_id: j.id as u64,
        campaign_id: j.campaign_id,
        kind: v1::JobKind::from_name(&j.kind).unwrap_or_default() as i32,
        params: v1::JobParams::decode(j.params.as_slice()).ok(),
        key: j.key,
        state: j.state as i32,
        attempt: j.attempt,
        error: j.error,
        progress: j.progress,
        samples: j.samples as u64,
        worker_id: if j.state == v1::JobState::Leased {
            j.worker_id
        } else {
            String::new()
        },
        created_at_ms: j.created_ms,
        started_at_ms: j.started_ms,
        finished_at_ms: j.finished_ms,
        depends_on: j.depends_on.iter().map(|d| *d as u64).collect(),
        summary_json: j.summary_json,
    }
}

fn artifact_record(a: crate::store::ArtifactRow) -> v1::ArtifactRecord {
    v1::ArtifactRecord {
        artifact: Some(a.artifact),
        job_id: a.job_id as u64,
        stage: a.class,
        r#final: a.job_succeeded,
        created_at_ms: a.created_ms,
    }
}

/// Builds the stored form of a validated spec's campaign.
pub fn new_campaign(id: &str, spec: &CampaignSpec) -> NewCampaign {
    let jobs = dag::plan(spec)
        .into_iter()
        .map(|j| NewJob {
            key: j.params.key_stem(),
            kind: j.params.kind().name().to_string(),
            class: dag::class_of(&j.params),
            params: j.params.to_proto().encode_to_vec(),
            deps: j.deps,
        })
        .collect();
    NewCampaign {
        id: id.to_string(),
        name: spec.name.clone(),
        spec: spec.to_proto().encode_to_vec(),
        jobs,
    }
}

/// A fresh campaign id: a UUIDv7 (time-ordered) in simple form.
pub fn new_campaign_id() -> String {
    uuid::Uuid::now_v7().simple().to_string()
}

type EventStream =
    Pin<Box<dyn tokio_stream::Stream<Item = Result<v1::CampaignEvent, Status>> + Send>>;

#[tonic::async_trait]
impl Campaigns for CampaignsService {
    async fn submit_campaign(
        &self,
        req: Request<v1::SubmitCampaignRequest>,
    ) -> Result<Response<v1::SubmitCampaignResponse>, Status> {
        let p = req.into_inner().spec.ok_or_else(|| {
            Status::invalid_argument("spec: missing: send the campaign spec to submit")
        })?;
        let spec = CampaignSpec::from_proto(&p)
            .map_err(|e| Status::invalid_argument(format!("invalid campaign spec: {e}")))?;
        let id = new_campaign_id();
        let campaign = new_campaign(&id, &spec);
        let jobs = campaign.jobs.len() as u32;
        self.0
            .store
            .create_campaign(campaign, now_ms())
            .await
            .map_err(store_status)?;
        self.0.metrics.campaign_submitted();
        tracing::info!(campaign = %id, name = %spec.name, jobs, "campaign submitted");
        self.0.ready.notify_waiters();
        self.0.bump();
        Ok(Response::new(v1::SubmitCampaignResponse {
            campaign_id: id,
            jobs,
        }))
    }

    async fn get_campaign(
        &self,
        req: Request<v1::GetCampaignRequest>,
    ) -> Result<Response<v1::Campaign>, Status> {
        let row = self
            .0
            .campaign_or_404(&req.into_inner().campaign_id)
            .await?;
        Ok(Response::new(self.0.campaign_message(row, true).await?))
    }

    async fn list_campaigns(
        &self,
        req: Request<v1::ListCampaignsRequest>,
    ) -> Result<Response<v1::ListCampaignsResponse>, Status> {
        let limit = match req.into_inner().limit {
            0 => 100,
            n => n.min(10_000),
        };
        let rows = self
            .0
            .store
            .list_campaigns(limit)
            .await
            .map_err(store_status)?;
        let mut campaigns = Vec::with_capacity(rows.len());
        for r in rows {
            campaigns.push(self.0.campaign_message(r, true).await?);
        }
        Ok(Response::new(v1::ListCampaignsResponse { campaigns }))
    }

    type WatchCampaignStream = EventStream;

    async fn watch_campaign(
        &self,
        req: Request<v1::WatchCampaignRequest>,
    ) -> Result<Response<Self::WatchCampaignStream>, Status> {
        let id = req.into_inner().campaign_id;
        self.0.campaign_or_404(&id).await?;
        let (tx, rx) = mpsc::channel(256);
        tokio::spawn(watch_task(self.0.clone(), id, tx));
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn cancel_campaign(
        &self,
        req: Request<v1::CancelCampaignRequest>,
    ) -> Result<Response<v1::CancelCampaignResponse>, Status> {
        let id = req.into_inner().campaign_id;
        let c = self
            .0
            .store
            .cancel_campaign(&id, now_ms())
            .await
            .map_err(store_status)?;
        tracing::info!(campaign = %id, jobs = c.jobs_cancelled, state = c.state.name(), "cancel");
        self.0.bump();
        Ok(Response::new(v1::CancelCampaignResponse {
            state: c.state as i32,
            jobs_cancelled: c.jobs_cancelled,
        }))
    }

    async fn list_jobs(
        &self,
        req: Request<v1::ListJobsRequest>,
    ) -> Result<Response<v1::ListJobsResponse>, Status> {
        let r = req.into_inner();
        self.0.campaign_or_404(&r.campaign_id).await?;
        let state = match v1::JobState::try_from(r.state) {
            Ok(v1::JobState::Unspecified) => None,
            Ok(s) => Some(s),
            Err(_) => {
                return Err(Status::invalid_argument(format!(
                    "state: {} is not a job state",
                    r.state
                )));
            }
        };
        let jobs = self
            .0
            .store
            .list_jobs(&r.campaign_id, state)
            .await
            .map_err(store_status)?;
        Ok(Response::new(v1::ListJobsResponse {
            jobs: jobs.into_iter().map(job_info).collect(),
        }))
    }

    async fn list_artifacts(
        &self,
        req: Request<v1::ListArtifactsRequest>,
    ) -> Result<Response<v1::ListArtifactsResponse>, Status> {
        let id = req.into_inner().campaign_id;
        self.0.campaign_or_404(&id).await?;
        let mut rows = self
            .0
            .store
            .list_artifacts(&id, 0)
            .await
            .map_err(store_status)?;
        rows.sort_by(|a, b| a.artifact.key.cmp(&b.artifact.key));
        Ok(Response::new(v1::ListArtifactsResponse {
            artifacts: rows.into_iter().map(artifact_record).collect(),
        }))
    }

    async fn get_report(
        &self,
        req: Request<v1::GetReportRequest>,
    ) -> Result<Response<v1::GetReportResponse>, Status> {
        let id = req.into_inner().campaign_id;
        let row = self.0.campaign_or_404(&id).await?;
        let jobs = self
            .0
            .store
            .list_jobs(&id, Some(v1::JobState::Succeeded))
            .await
            .map_err(store_status)?;
        let mut out = v1::GetReportResponse {
            state: row.state as i32,
            ..Default::default()
        };
        for j in jobs {
            match j.kind.as_str() {
                "evaluate" => {
                    let params = v1::JobParams::decode(j.params.as_slice())
                        .ok()
                        .and_then(|p| match p.params {
                            Some(v1::job_params::Params::Evaluate(e)) => Some(e),
                            _ => None,
                        });
                    out.evaluations.push(v1::EvaluationSummary {
                        job_id: j.id as u64,
                        params,
                        summary_json: j.summary_json,
                    });
                }
                "report" => {
                    let v: serde_json::Value =
                        serde_json::from_str(&j.summary_json).unwrap_or_default();
                    out.markdown = v
                        .get("markdown")
                        .and_then(|m| m.as_str())
                        .unwrap_or_default()
                        .to_string();
                    out.json = match v.get("json") {
                        Some(serde_json::Value::String(s)) => s.clone(),
                        Some(other) => other.to_string(),
                        None => String::new(),
                    };
                }
                _ => {}
            }
        }
        Ok(Response::new(out))
    }
}

async fn watch_task(
    core: Arc<Core>,
    id: String,
    tx: mpsc::Sender<Result<v1::CampaignEvent, Status>>,
) {
    let mut changed = core.changed.subscribe();
    let mut stages: HashMap<String, v1::StageStatus> = HashMap::new();
    let mut state = v1::CampaignState::Unspecified;
    let mut last_artifact = 0i64;
    loop {
        changed.borrow_and_update();
        let step = async {
            let row = core.campaign_or_404(&id).await?;
            let msg = core.campaign_message(row.clone(), false).await?;
            let now = now_ms();
            let mut events = Vec::new();
            for s in msg.stages {
                if stages.get(&s.stage) != Some(&s) {
                    stages.insert(s.stage.clone(), s.clone());
                    events.push(v1::campaign_event::Event::Stage(s));
                }
            }
            for a in core
                .store
                .list_artifacts(&id, last_artifact)
                .await
                .map_err(store_status)?
            {
                last_artifact = last_artifact.max(a.id);
                events.push(v1::campaign_event::Event::Artifact(v1::ArtifactEvent {
                    record: Some(artifact_record(a)),
                }));
            }
            if row.state != state {
                state = row.state;
                events.push(v1::campaign_event::Event::State(v1::CampaignStateChange {
                    state: row.state as i32,
                    error: row.error.clone(),
                }));
            }
            Ok::<_, Status>((now, events, row.state.is_terminal()))
        };
        match step.await {
            Ok((now, events, terminal)) => {
                for e in events {
                    let ev = v1::CampaignEvent {
                        time_ms: now,
                        event: Some(e),
                    };
                    if tx.send(Ok(ev)).await.is_err() {
                        return;
                    }
                }
                if terminal {
                    return;
                }
            }
            Err(status) => {
                let _ = tx.send(Err(status)).await;
                return;
            }
        }
        tokio::select! {
            r = changed.changed() => if r.is_err() { return },
            _ = tokio::time::sleep(Duration::from_secs(2)) => {}
            _ = tx.closed() => return,
        }
        // Coalesce bursts of changes into one update.
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

// ---------------------------------------------------------------------------------------
// Workers
// ---------------------------------------------------------------------------------------

/// The worker-facing service.
pub struct WorkersService(pub(crate) Arc<Core>);

fn parse_kinds(kinds: &[i32]) -> Result<Vec<v1::JobKind>, Status> {
    kinds
        .iter()
        .map(|k| match v1::JobKind::try_from(*k) {
            Ok(v1::JobKind::Unspecified) | Err(_) => Err(Status::invalid_argument(format!(
                "kinds: {k} is not a job kind (transitions, solve, rollouts, train, evaluate, report)"
            ))),
            Ok(k) => Ok(k),
        })
        .collect()
}

fn parse_policies(policies: &[i32]) -> Result<Vec<v1::EvalPolicy>, Status> {
    policies
        .iter()
        .map(|p| match v1::EvalPolicy::try_from(*p) {
            Ok(v1::EvalPolicy::Unspecified) | Err(_) => Err(Status::invalid_argument(format!(
                "eval_policies: {p} is not a policy (baseline, expert, learned)"
            ))),
            Ok(p) => Ok(p),
        })
        .collect()
}

fn check_capabilities(kinds: &[v1::JobKind], policies: &[v1::EvalPolicy]) -> Result<(), Status> {
    if kinds.is_empty() {
        return Err(Status::invalid_argument(
            "kinds: empty: list the job kinds this worker runs",
        ));
    }
    if kinds.contains(&v1::JobKind::Evaluate) && policies.is_empty() {
        return Err(Status::invalid_argument(
            "eval_policies: empty: a worker that runs evaluate jobs must list the policies \
             it runs (baseline, expert, learned)",
        ));
    }
    Ok(())
}

fn check_artifact(a: &v1::ArtifactRef, field: &str) -> Result<(), Status> {
    let bad = |m: String| Err(Status::invalid_argument(format!("{field}: {m}")));
    if a.key.is_empty() || a.key.contains("..") || a.key.starts_with('/') {
        return bad(format!(
            "key {:?} must be a relative object key under campaigns/{{campaign_id}}/",
            a.key
        ));
    }
    if a.sha256.len() != 64
        || !a
            .sha256
            .bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
    {
        return bad(format!(
            "sha256 {:?} must be 64 lowercase hex digits",
            a.sha256
        ));
    }
    if a.kind.is_empty() {
        return bad("kind is empty: say what the artifact is (shard, expert, ...)".into());
    }
    Ok(())
}

impl WorkersService {
    async fn leased_job(&self, l: Lease) -> Result<v1::LeasedJob, Status> {
        let spec = self.0.spec_of(&l.job.campaign_id).await?;
        let params = v1::JobParams::decode(l.job.params.as_slice())
            .map_err(|e| Status::internal(format!("stored job params do not decode: {e}")))?;
        Ok(v1::LeasedJob {
            job_id: l.job.id as u64,
            kind: v1::JobKind::from_name(&l.job.kind).unwrap_or_default() as i32,
            params: Some(params),
            seed: derive_seed(spec.seed, &l.job.key),
            spec: Some((*spec).clone()),
            lease_token: l.token,
            attempt: l.job.attempt,
            inputs: l.inputs,
            published: l.published,
            key_prefix: campaign_prefix(&l.job.campaign_id),
            key: l.job.key,
            lease_expires_at_ms: l.job.lease_expires_ms,
            campaign_id: l.job.campaign_id,
        })
    }
}

#[tonic::async_trait]
impl Workers for WorkersService {
    async fn register_worker(
        &self,
        req: Request<v1::RegisterWorkerRequest>,
    ) -> Result<Response<v1::RegisterWorkerResponse>, Status> {
        let r = req.into_inner();
        let kinds = parse_kinds(&r.kinds)?;
        let policies = parse_policies(&r.eval_policies)?;
        check_capabilities(&kinds, &policies)?;
        let worker_id = format!("w{}", uuid::Uuid::now_v7().simple());
        tracing::info!(worker = %worker_id, name = %r.name, ?kinds, ?policies, "worker registered");
        self.0
            .workers
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(
                worker_id.clone(),
                WorkerInfo {
                    name: r.name,
                    kinds,
                    policies,
                    last_seen: Instant::now(),
                },
            );
        let c = &self.0.config;
        Ok(Response::new(v1::RegisterWorkerResponse {
            worker_id,
            lease_ttl_ms: c.lease_ttl.as_millis() as u32,
            heartbeat_interval_ms: c.heartbeat_interval.as_millis() as u32,
            artifact_root: c.artifact_root.clone(),
        }))
    }

    async fn lease_jobs(
        &self,
        req: Request<v1::LeaseJobsRequest>,
    ) -> Result<Response<v1::LeaseJobsResponse>, Status> {
        let r = req.into_inner();
        let info = self.0.touch_worker(&r.worker_id)?;
        let mut kinds = parse_kinds(&r.kinds)?;
        if kinds.is_empty() {
            kinds = info.kinds.clone();
        }
        let mut policies = parse_policies(&r.eval_policies)?;
        if policies.is_empty() {
            policies = info.policies.clone();
        }
        check_capabilities(&kinds, &policies)?;
        let ttl = self.0.config.lease_ttl;
        let request = LeaseRequest {
            worker_id: r.worker_id,
            classes: dag::lease_classes(&kinds, &policies),
            max: r.max_jobs.clamp(1, MAX_LEASE_JOBS),
            ttl_ms: ttl.as_millis() as i64,
        };
        let deadline = Instant::now() + Duration::from_millis(r.wait_ms.min(MAX_WAIT_MS) as u64);
        let leases = loop {
            let notified = self.0.ready.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            let (tx, rx) = oneshot::channel();
            self.0
                .lease_tx
                .send((request.clone(), tx))
                .await
                .map_err(|_| Status::unavailable("the coordinator is shutting down"))?;
            let leases = rx
                .await
                .map_err(|_| Status::unavailable("the coordinator is shutting down"))??;
            let now = Instant::now();
            if !leases.is_empty() || now >= deadline {
                break leases;
            }
            let wake = deadline.min(now + Duration::from_secs(1));
            tokio::select! {
                _ = &mut notified => {}
                _ = tokio::time::sleep_until(wake.into()) => {}
            }
        };
        let mut jobs = Vec::with_capacity(leases.len());
        for l in leases {
            jobs.push(self.leased_job(l).await?);
        }
        Ok(Response::new(v1::LeaseJobsResponse {
            jobs,
            lease_ttl_ms: ttl.as_millis() as u32,
        }))
    }

    async fn heartbeat(
        &self,
        req: Request<v1::HeartbeatRequest>,
    ) -> Result<Response<v1::HeartbeatResponse>, Status> {
        let r = req.into_inner();
        self.0.touch_worker(&r.worker_id)?;
        let beats: Vec<Beat> = r
            .leases
            .iter()
            .map(|l| Beat {
                job_id: l.job_id as i64,
                token: l.lease_token.clone(),
                progress: if l.progress.is_finite() {
                    l.progress
                } else {
                    0.0
                },
                samples: l.samples as i64,
            })
            .collect();
        let ttl = self.0.config.lease_ttl;
        let lost = if beats.is_empty() {
            Vec::new()
        } else {
            self.0
                .store
                .heartbeat(&beats, ttl.as_millis() as i64, now_ms())
                .await
                .map_err(store_status)?
        };
        if !beats.is_empty() {
            self.0.bump();
        }
        Ok(Response::new(v1::HeartbeatResponse {
            lost: lost
                .into_iter()
                .map(|l| v1::LostLease {
                    job_id: l.job_id as u64,
                    lease_token: l.token,
                    reason: l.reason as i32,
                })
                .collect(),
            lease_ttl_ms: ttl.as_millis() as u32,
        }))
    }

    async fn complete_job(
        &self,
        req: Request<v1::CompleteJobRequest>,
    ) -> Result<Response<v1::CompleteJobResponse>, Status> {
        let r = req.into_inner();
        for (i, a) in r.outputs.iter().enumerate() {
            check_artifact(a, &format!("outputs[{i}]"))?;
        }
        if r.summary_json.len() > MAX_SUMMARY_BYTES {
            return Err(Status::invalid_argument(format!(
                "summary_json: {} bytes, at most {MAX_SUMMARY_BYTES}: put large results in an \
                 artifact and only a summary here",
                r.summary_json.len()
            )));
        }
        if !r.summary_json.is_empty()
            && let Err(e) = serde_json::from_str::<serde::de::IgnoredAny>(&r.summary_json)
        {
            return Err(Status::invalid_argument(format!(
                "summary_json: not valid JSON: {e}"
            )));
        }
        let (tx, rx) = oneshot::channel();
        self.0
            .complete_tx
            .send((
                Completion {
                    job_id: r.job_id as i64,
                    token: r.lease_token,
                    outputs: r.outputs,
                    summary_json: r.summary_json,
                },
                tx,
            ))
            .await
            .map_err(|_| Status::unavailable("the coordinator is shutting down"))?;
        let done = rx
            .await
            .map_err(|_| Status::unavailable("the coordinator is shutting down"))??;
        Ok(Response::new(v1::CompleteJobResponse {
            unblocked: done.unblocked,
        }))
    }

    async fn fail_job(
        &self,
        req: Request<v1::FailJobRequest>,
    ) -> Result<Response<v1::FailJobResponse>, Status> {
        let r = req.into_inner();
        let error: String = r.error.chars().take(16 * 1024).collect();
        let f = self
            .0
            .store
            .fail(
                r.job_id as i64,
                &r.lease_token,
                &error,
                r.retryable,
                &self.0.config.retry,
                now_ms(),
            )
            .await
            .map_err(store_status)?;
        self.0.metrics.job_failed(&f.class, f.will_retry);
        tracing::warn!(job = r.job_id, campaign = %f.campaign_id, retry = f.will_retry,
            campaign_failed = f.campaign_failed, error = %error, "job attempt failed");
        if f.will_retry {
            let core = self.0.clone();
            let wait = Duration::from_millis((f.retry_at_ms - now_ms()).max(0) as u64);
            tokio::spawn(async move {
                tokio::time::sleep(wait).await;
                core.ready.notify_waiters();
            });
        }
        self.0.bump();
        Ok(Response::new(v1::FailJobResponse {
            will_retry: f.will_retry,
            retry_at_ms: f.retry_at_ms,
        }))
    }

    async fn release_job(
        &self,
        req: Request<v1::ReleaseJobRequest>,
    ) -> Result<Response<v1::ReleaseJobResponse>, Status> {
        let r = req.into_inner();
        self.0
            .store
            .release(r.job_id as i64, &r.lease_token, now_ms())
            .await
            .map_err(store_status)?;
        self.0.ready.notify_waiters();
        self.0.bump();
        Ok(Response::new(v1::ReleaseJobResponse {}))
    }

    async fn publish_artifact(
        &self,
        req: Request<v1::PublishArtifactRequest>,
    ) -> Result<Response<v1::PublishArtifactResponse>, Status> {
        let r = req.into_inner();
        let a = r
            .artifact
            .ok_or_else(|| Status::invalid_argument("artifact: missing"))?;
        check_artifact(&a, "artifact")?;
        self.0
            .store
            .publish(r.job_id as i64, &r.lease_token, &a, now_ms())
            .await
            .map_err(store_status)?;
        self.0.metrics.artifact_published(&a);
        self.0.bump();
        Ok(Response::new(v1::PublishArtifactResponse {}))
    }
}

/// Decodes stored job params (for tools and tests).
pub fn decode_params(bytes: &[u8]) -> Option<JobParams> {
    v1::JobParams::decode(bytes)
        .ok()
        .and_then(|p| JobParams::from_proto(&p).ok())
}

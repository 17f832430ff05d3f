//! Metrics on their own HTTP port: Prometheus text at `/metrics`, JSON at `/status`.
//!
//! `/metrics` needs no token (scrapers rarely carry one): it holds counts by job kind, stage
//! and state, RPC latencies by method, and the training gauges of each running train job
//! labelled with its campaign id (an id opens nothing without the token); no campaign name,
//! spec or error and no worker name. `/status` lists campaigns
//! with their errors and the registered workers by name, so it needs the coordinator's bearer
//! token like every RPC (`authorization: Bearer <token>`); without it the answer is
//! `401 Unauthorized` and nothing else.
//!
//! Counters and histograms are kept in memory as events happen (leases granted and expired,
//! retries, failures, completions, samples and bytes written, job durations, store batch
//! sizes, RPC durations); the gauges of jobs by kind and state and of live workers are read
//! from the store and the worker registry at scrape time, so they are exact after a restart;
//! the training gauges come from the training board at scrape time (live train jobs only).

use crate::server::LiveTraining;
use crate::server::{Core, campaign_messages};
use crate::store::Completed;
use axum::Router;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;
use pushgen_proto::v1;
use std::sync::Arc;
use std::sync::Mutex;
use std::sync::atomic::AtomicU64;
use std::time::Duration;

/// Label set of per-stage metrics.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StageLabels {
    /// Job kind.
    pub kind: String,
    /// Stage.
    pub stage: String,
}

/// Label set of the jobs gauge.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct JobLabels {
    /// Job kind.
    pub kind: String,
    /// Stage.
    pub stage: String,
    /// Job state.
    pub state: String,
}

/// Label set of the RPC latency histogram.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RpcLabels {
    /// The method, e.g. `LeaseJobs` (`other` for a path the protocol does not have).
    pub rpc: String,
}

/// Label set of the training gauges.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct CampaignLabels {
    /// The campaign id.
    pub campaign: String,
}

/// A gauge of a real number.
type FloatGauge = Gauge<f64, AtomicU64>;

/// Label set of the batch-size histogram.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct OpLabels {
    /// `lease` or `complete`.
    pub op: String,
}

fn duration_histogram() -> Histogram {
    Histogram::new(exponential_buckets(0.001, 4.0, 12))
}

fn batch_histogram() -> Histogram {
    Histogram::new(exponential_buckets(1.0, 2.0, 8))
}

/// 0.1 ms to 6.5 s: a loopback heartbeat is a fraction of a millisecond, a long-polling
/// `LeaseJobs` waits up to its poll time.
fn rpc_histogram() -> Histogram {
    Histogram::new(exponential_buckets(0.0001, 2.0, 17))
}

/// The coordinator's metrics.
pub struct Metrics {
    registry: Mutex<Registry>,
    jobs: Family<JobLabels, Gauge>,
    live_workers: Gauge,
    campaigns_submitted: Counter,
    leases_granted: Family<StageLabels, Counter>,
    leases_expired: Family<StageLabels, Counter>,
    retries: Family<StageLabels, Counter>,
    jobs_failed: Family<StageLabels, Counter>,
    jobs_completed: Family<StageLabels, Counter>,
    samples_written: Family<StageLabels, Counter>,
    bytes_written: Family<StageLabels, Counter>,
    artifacts_published: Counter,
    job_duration: Family<StageLabels, Histogram, fn() -> Histogram>,
    batch_size: Family<OpLabels, Histogram, fn() -> Histogram>,
    rpc_duration: Family<RpcLabels, Histogram, fn() -> Histogram>,
    training_step: Family<CampaignLabels, Gauge>,
    training_total_steps: Family<CampaignLabels, Gauge>,
    training_images_per_s: Family<CampaignLabels, FloatGauge>,
    training_loss: Family<CampaignLabels, FloatGauge>,
    training_validation_loss: Family<CampaignLabels, FloatGauge>,
}

fn kind_of(stage: &str) -> String {
    stage.split('/').next().unwrap_or(stage).to_string()
}

fn labels(kind: &str, stage: &str) -> StageLabels {
    StageLabels {
        kind: kind.to_string(),
        stage: stage.to_string(),
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    /// Registers every metric.
    pub fn new() -> Self {
        let m = Self {
            registry: Mutex::new(Registry::with_prefix("pushgen")),
            jobs: Family::default(),
            live_workers: Gauge::default(),
            campaigns_submitted: Counter::default(),
            leases_granted: Family::default(),
            leases_expired: Family::default(),
            retries: Family::default(),
            jobs_failed: Family::default(),
            jobs_completed: Family::default(),
            samples_written: Family::default(),
            bytes_written: Family::default(),
            artifacts_published: Counter::default(),
            job_duration: Family::new_with_constructor(duration_histogram),
            batch_size: Family::new_with_constructor(batch_histogram),
            rpc_duration: Family::new_with_constructor(rpc_histogram),
            training_step: Family::default(),
            training_total_steps: Family::default(),
            training_images_per_s: Family::default(),
            training_loss: Family::default(),
            training_validation_loss: Family::default(),
        };
        {
            let mut r = m.registry.lock().unwrap_or_else(|e| e.into_inner());
            r.register("jobs", "Jobs by kind, stage and state", m.jobs.clone());
            r.register(
                "live_workers",
                "Workers seen within three heartbeat intervals",
                m.live_workers.clone(),
            );
            r.register(
                "campaigns_submitted",
                "Campaigns submitted",
                m.campaigns_submitted.clone(),
            );
            r.register("leases_granted", "Leases granted", m.leases_granted.clone());
            r.register(
                "leases_expired",
                "Leases that expired without a heartbeat",
                m.leases_expired.clone(),
            );
            r.register(
                "retries",
                "Job attempts that failed or expired and were requeued",
                m.retries.clone(),
            );
            r.register(
                "jobs_failed",
                "Jobs that failed for good",
                m.jobs_failed.clone(),
            );
            r.register("jobs_completed", "Jobs completed", m.jobs_completed.clone());
            r.register(
                "samples_written",
                "Records in completed jobs' outputs",
                m.samples_written.clone(),
            );
            r.register(
                "bytes_written",
                "Bytes of completed jobs' outputs",
                m.bytes_written.clone(),
            );
            r.register(
                "artifacts_published",
                "Artifacts published by running jobs (checkpoints)",
                m.artifacts_published.clone(),
            );
            r.register(
                "job_duration_seconds",
                "From lease to completion",
                m.job_duration.clone(),
            );
            r.register(
                "store_batch_size",
                "Calls served by one store transaction",
                m.batch_size.clone(),
            );
            r.register(
                "rpc_duration_seconds",
                "gRPC calls, from the request to the response's headers, by method",
                m.rpc_duration.clone(),
            );
            r.register(
                "training_step",
                "Optimiser steps done by a running train job",
                m.training_step.clone(),
            );
            r.register(
                "training_total_steps",
                "Optimiser steps of a running train job's whole run",
                m.training_total_steps.clone(),
            );
            r.register(
                "training_images_per_second",
                "Training images per second of a running train job",
                m.training_images_per_s.clone(),
            );
            r.register(
                "training_loss",
                "Mean training loss (normalised MSE) at the latest loss-curve point",
                m.training_loss.clone(),
            );
            r.register(
                "training_validation_loss",
                "Validation loss at the latest loss-curve point",
                m.training_validation_loss.clone(),
            );
        }
        m
    }

    pub(crate) fn campaign_submitted(&self) {
        self.campaigns_submitted.inc();
    }

    pub(crate) fn lease_granted(&self, kind: &str, stage: &str) {
        self.leases_granted
            .get_or_create(&labels(kind, stage))
            .inc();
    }

    pub(crate) fn lease_expired(&self, stage: &str, requeued: bool) {
        let l = labels(&kind_of(stage), stage);
        self.leases_expired.get_or_create(&l).inc();
        if requeued {
            self.retries.get_or_create(&l).inc();
        } else {
            self.jobs_failed.get_or_create(&l).inc();
        }
    }

    pub(crate) fn job_failed(&self, stage: &str, retried: bool) {
        let l = labels(&kind_of(stage), stage);
        if retried {
            self.retries.get_or_create(&l).inc();
        } else {
            self.jobs_failed.get_or_create(&l).inc();
        }
    }

    pub(crate) fn job_completed(&self, done: &Completed, outputs: &[v1::ArtifactRef]) {
        let l = labels(&kind_of(&done.stage), &done.stage);
        self.jobs_completed.get_or_create(&l).inc();
        let records: u64 = outputs.iter().map(|a| a.records).sum();
        let bytes: u64 = outputs.iter().map(|a| a.size_bytes).sum();
        self.samples_written.get_or_create(&l).inc_by(records);
        self.bytes_written.get_or_create(&l).inc_by(bytes);
        self.job_duration
            .get_or_create(&l)
            .observe(done.duration_ms.max(0) as f64 / 1000.0);
    }

    pub(crate) fn artifact_published(&self, _a: &v1::ArtifactRef) {
        self.artifacts_published.inc();
    }

    pub(crate) fn observe_batch(&self, op: &str, n: usize) {
        self.batch_size
            .get_or_create(&OpLabels { op: op.to_string() })
            .observe(n as f64);
    }

    pub(crate) fn observe_rpc(&self, rpc: &str, took: Duration) {
        self.rpc_duration
            .get_or_create(&RpcLabels {
                rpc: rpc.to_string(),
            })
            .observe(took.as_secs_f64());
    }

    /// Sets the training gauges to the live train jobs, and only those.
    fn set_training(&self, live: &[LiveTraining]) {
        self.training_step.clear();
        self.training_total_steps.clear();
        self.training_images_per_s.clear();
        self.training_loss.clear();
        self.training_validation_loss.clear();
        for t in live {
            let l = CampaignLabels {
                campaign: t.campaign_id.clone(),
            };
            let p = &t.progress;
            self.training_step
                .get_or_create(&l)
                .set(p.step.min(i64::MAX as u64) as i64);
            self.training_total_steps
                .get_or_create(&l)
                .set(p.total_steps.min(i64::MAX as u64) as i64);
            self.training_images_per_s
                .get_or_create(&l)
                .set(p.images_per_s);
            if p.loss_step > 0 {
                self.training_loss.get_or_create(&l).set(p.train_loss);
            }
            if let Some(v) = p.validation_loss {
                self.training_validation_loss.get_or_create(&l).set(v);
            }
        }
    }

    fn encode(&self) -> String {
        let mut out = String::new();
        let r = self.registry.lock().unwrap_or_else(|e| e.into_inner());
        if let Err(e) = prometheus_client::encoding::text::encode(&mut out, &r) {
            tracing::error!(error = %e, "encoding metrics");
        }
        out
    }
}

/// The metrics router (`/metrics`, `/status`).
pub(crate) fn router(core: Arc<Core>) -> Router {
    Router::new()
        .route("/metrics", get(metrics_handler))
        .route("/status", get(status_handler))
        .with_state(core)
}

async fn metrics_handler(State(core): State<Arc<Core>>) -> impl IntoResponse {
    match core.store.job_counts().await {
        Ok(counts) => {
            core.metrics.jobs.clear();
            for c in counts {
                core.metrics
                    .jobs
                    .get_or_create(&JobLabels {
                        kind: c.kind,
                        stage: c.stage,
                        state: c.state.name().to_string(),
                    })
                    .set(c.count);
            }
        }
        Err(e) => {
            return (
                StatusCode::SERVICE_UNAVAILABLE,
                [(header::CONTENT_TYPE, "text/plain; charset=utf-8")],
                format!("job store unavailable: {e}\n"),
            );
        }
    }
    core.metrics.live_workers.set(core.live_workers() as i64);
    core.metrics.set_training(&core.training.live());
    (
        StatusCode::OK,
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        core.metrics.encode(),
    )
}

/// Campaigns `/status` lists, newest first.
const STATUS_CAMPAIGNS: u32 = 20;

async fn status_handler(State(core): State<Arc<Core>>, headers: HeaderMap) -> Response {
    let authorized = headers
        .get(header::AUTHORIZATION)
        .is_some_and(|v| core.auth.accepts(v.as_bytes()));
    if !authorized {
        return (
            StatusCode::UNAUTHORIZED,
            [(header::WWW_AUTHENTICATE, "Bearer")],
            axum::Json(serde_json::json!({
                "error": "/status needs the coordinator's token: send \
                          `Authorization: Bearer <token>` (/metrics needs none)"
            })),
        )
            .into_response();
    }
    let unavailable = |e: String| {
        (
            StatusCode::SERVICE_UNAVAILABLE,
            axum::Json(serde_json::json!({ "error": e })),
        )
            .into_response()
    };
    let store = core.store.as_ref();
    let rows = match store.list_campaigns(STATUS_CAMPAIGNS).await {
        Ok(r) => r,
        Err(e) => return unavailable(e.to_string()),
    };
    let messages = match campaign_messages(store, &core.training, rows, false).await {
        Ok(m) => m,
        Err(e) => return unavailable(e.message().to_string()),
    };
    let campaigns: Vec<serde_json::Value> = messages
        .into_iter()
        .map(|c| {
            let t = c.totals.unwrap_or_default();
            serde_json::json!({
                "id": c.id,
                "name": c.name,
                "state": v1::CampaignState::try_from(c.state).unwrap_or_default().name(),
                "error": c.error,
                "jobs": {
                    "blocked": t.blocked, "ready": t.ready, "leased": t.leased,
                    "succeeded": t.succeeded, "failed": t.failed, "cancelled": t.cancelled,
                    "total": t.total,
                },
            })
        })
        .collect();
    let workers: Vec<serde_json::Value> = core
        .workers
        .snapshot()
        .into_iter()
        .map(|(id, w)| {
            serde_json::json!({
                "id": id,
                "name": w.name,
                "kinds": w.kinds.iter().map(|k| k.name()).collect::<Vec<_>>(),
                "seen_ms_ago": w.last_seen.elapsed().as_millis() as u64,
            })
        })
        .collect();
    (
        StatusCode::OK,
        axum::Json(serde_json::json!({
            "backend": core.store.backend(),
            "uptime_s": core.started.elapsed().as_secs_f64(),
            "live_workers": core.live_workers(),
            "workers": workers,
            "campaigns": campaigns,
        })),
    )
        .into_response()
}

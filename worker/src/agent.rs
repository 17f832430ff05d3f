//! The agent loop shared by every job runner: register, lease, heartbeat, complete.
//!
//! One job runs at a time per agent (a sim job is itself multi-threaded). While it runs, a
//! heartbeat every `heartbeat_interval` renews its lease and reports its progress; when the
//! coordinator says the lease is gone (expired and re-granted, cancelled), the job's
//! [`JobContext::lease_lost`] turns true, the job's task is aborted and nothing is reported:
//! the new holder's results are the ones that count. Shutdown (the `shutdown` watch turning
//! true) stops leasing; the current job may finish within `drain_timeout`, after which it is
//! released back to the queue.

use pushgen_artifacts::{ArtifactKind, ArtifactRef, ArtifactStore};
use pushgen_proto::v1::workers_client::WorkersClient;
use pushgen_proto::{AuthChannel, CampaignSpec, ClientTls, JobParams, connect_workers, v1};
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::watch;
use tokio::time::Instant;
use tonic::Code;

/// How an agent connects and what it runs.
#[derive(Debug, Clone)]
pub struct AgentConfig {
    /// The coordinator's gRPC endpoint, e.g. `http://127.0.0.1:7070`.
    pub endpoint: String,
    /// The bearer token.
    pub token: String,
    /// TLS settings, for an `https://` endpoint.
    pub tls: Option<ClientTls>,
    /// A name for logs and the coordinator's worker list.
    pub name: String,
    /// Job kinds it runs.
    pub kinds: Vec<v1::JobKind>,
    /// Policies of the `evaluate` jobs it runs.
    pub eval_policies: Vec<v1::EvalPolicy>,
    /// How long one lease request may wait on the coordinator for a job.
    pub lease_wait: Duration,
    /// After shutdown is asked for, how long the current job may still run before it is
    /// released back to the queue.
    pub drain_timeout: Duration,
    /// Stop after this many jobs (None: until shutdown).
    pub max_jobs: Option<u64>,
}

/// What an agent did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct AgentStats {
    /// Jobs completed (and accepted by the coordinator).
    pub completed: u64,
    /// Jobs reported failed.
    pub failed: u64,
    /// Jobs abandoned because their lease was lost or the coordinator fenced the report.
    pub lost: u64,
    /// Jobs released at shutdown.
    pub released: u64,
}

/// Why a job did not complete.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    /// Worth retrying (storage or network trouble).
    #[error("{0:#}")]
    Retryable(anyhow::Error),
    /// Retrying cannot help (bad inputs, a job this runner cannot run).
    #[error("{0:#}")]
    Permanent(anyhow::Error),
    /// The lease was lost while the job ran; nothing is reported.
    #[error("the lease was lost")]
    LeaseLost,
}

impl JobError {
    /// A permanent error with a message.
    pub fn permanent(message: impl std::fmt::Display) -> Self {
        JobError::Permanent(anyhow::anyhow!("{message}"))
    }
}

impl From<pushgen_artifacts::Error> for JobError {
    /// Storage trouble (including an object that reads back damaged, which a rewrite by the
    /// producing job's retry can repair) is retryable; bad keys, records and formats are not.
    fn from(e: pushgen_artifacts::Error) -> Self {
        use pushgen_artifacts::Error as E;
        match e {
            E::Store { .. }
            | E::NotFound { .. }
            | E::SizeMismatch { .. }
            | E::ChecksumMismatch { .. } => JobError::Retryable(anyhow::Error::new(e)),
            other => JobError::Permanent(anyhow::Error::new(other)),
        }
    }
}

/// What a finished job hands back.
#[derive(Debug, Clone, Default)]
pub struct JobOutcome {
    /// Every artifact it wrote.
    pub outputs: Vec<ArtifactRef>,
    /// A small JSON summary the coordinator stores with the job (an eval result, the report).
    pub summary_json: String,
}

/// Runs leased jobs.
pub trait JobExecutor: Send + Sync + 'static {
    /// Runs one job to its outcome.
    fn run(&self, ctx: JobContext) -> impl Future<Output = Result<JobOutcome, JobError>> + Send;
}

/// Progress a job reports, read by the heartbeat.
#[derive(Debug, Default)]
struct Progress {
    fraction: f64,
    samples: u64,
}

/// Everything a running job can see and do.
#[derive(Clone)]
pub struct JobContext {
    /// The lease as the coordinator granted it.
    pub job: v1::LeasedJob,
    /// Its typed parameters.
    pub params: JobParams,
    /// The campaign spec.
    pub spec: CampaignSpec,
    /// The artifact store the coordinator named.
    pub store: ArtifactStore,
    progress: Arc<Mutex<Progress>>,
    lost: Arc<AtomicBool>,
    client: WorkersClient<AuthChannel>,
}

impl JobContext {
    /// The campaign's id.
    pub fn campaign_id(&self) -> &str {
        &self.job.campaign_id
    }

    /// Reports progress (fraction in [0, 1]) and samples produced so far.
    pub fn set_progress(&self, fraction: f64, samples: u64) {
        let mut p = self.progress.lock().unwrap();
        p.fraction = fraction.clamp(0.0, 1.0);
        p.samples = samples;
    }

    /// A shareable progress reporter for worker threads: `(fraction, samples)`.
    pub fn progress_reporter(&self) -> impl Fn(f64, u64) + Send + Sync + 'static {
        let progress = self.progress.clone();
        move |fraction, samples| {
            let mut p = progress.lock().unwrap();
            p.fraction = fraction.clamp(0.0, 1.0);
            p.samples = samples;
        }
    }

    /// Whether the lease is gone: stop working, nothing will be accepted.
    pub fn lease_lost(&self) -> bool {
        self.lost.load(Ordering::Relaxed)
    }

    /// A flag worker threads can poll for [`JobContext::lease_lost`].
    pub fn lost_flag(&self) -> Arc<AtomicBool> {
        self.lost.clone()
    }

    /// The job's inputs (its dependencies' outputs) of one kind, in key order.
    pub fn inputs(&self, kind: ArtifactKind) -> Result<Vec<ArtifactRef>, JobError> {
        let mut out: Vec<ArtifactRef> = self
            .job
            .inputs
            .iter()
            .map(from_proto_ref)
            .collect::<Result<Vec<_>, _>>()?
            .into_iter()
            .filter(|r| r.kind == kind)
            .collect();
        out.sort_by(|a, b| a.key.cmp(&b.key));
        Ok(out)
    }

    /// Every input, in key order.
    pub fn all_inputs(&self) -> Result<Vec<ArtifactRef>, JobError> {
        let mut out = self
            .job
            .inputs
            .iter()
            .map(from_proto_ref)
            .collect::<Result<Vec<_>, _>>()?;
        out.sort_by(|a, b| a.key.cmp(&b.key));
        Ok(out)
    }

    /// Artifacts this job published under earlier leases (a trainer's checkpoints).
    pub fn published(&self) -> Result<Vec<ArtifactRef>, JobError> {
        self.job.published.iter().map(from_proto_ref).collect()
    }

    /// Registers an artifact before the job completes (a periodic checkpoint): clients see it
    /// at once, and a later lease of the same job gets it back in [`JobContext::published`].
    pub async fn publish(&self, artifact: &ArtifactRef) -> Result<(), JobError> {
        let mut client = self.client.clone();
        match client
            .publish_artifact(v1::PublishArtifactRequest {
                job_id: self.job.job_id,
                lease_token: self.job.lease_token.clone(),
                artifact: Some(to_proto_ref(artifact)),
            })
            .await
        {
            Ok(_) => Ok(()),
            Err(s) if s.code() == Code::FailedPrecondition || s.code() == Code::NotFound => {
                self.lost.store(true, Ordering::Relaxed);
                Err(JobError::LeaseLost)
            }
            Err(s) => Err(JobError::Retryable(anyhow::anyhow!(
                "publishing {}: {}",
                artifact.key,
                s.message()
            ))),
        }
    }
}

/// An artifact reference as the wire carries it.
pub fn to_proto_ref(r: &ArtifactRef) -> v1::ArtifactRef {
    v1::ArtifactRef {
        key: r.key.clone(),
        kind: r.kind.as_str().to_string(),
        size_bytes: r.size_bytes,
        records: r.records,
        sha256: r.sha256.clone(),
    }
}

/// The artifacts crate's reference of a wire reference.
pub fn from_proto_ref(r: &v1::ArtifactRef) -> Result<ArtifactRef, JobError> {
    let kind: ArtifactKind = r
        .kind
        .parse()
        .map_err(|e: String| JobError::permanent(format!("input {} has a bad kind: {e}", r.key)))?;
    Ok(ArtifactRef {
        key: r.key.clone(),
        kind,
        size_bytes: r.size_bytes,
        records: r.records,
        sha256: r.sha256.clone(),
    })
}

/// Runs the agent until `shutdown` turns true (or `max_jobs` jobs are done). Connection
/// trouble is retried with backoff; a refused token ends it with an error.
pub async fn run_agent<E: JobExecutor>(
    config: AgentConfig,
    executor: Arc<E>,
    mut shutdown: watch::Receiver<bool>,
) -> anyhow::Result<AgentStats> {
    let mut client = connect_with_retry(&config, &mut shutdown).await?;
    let Some(mut client_ok) = client.take() else {
        return Ok(AgentStats::default());
    };
    let reg = client_ok
        .register_worker(v1::RegisterWorkerRequest {
            name: config.name.clone(),
            kinds: config.kinds.iter().map(|k| *k as i32).collect(),
            eval_policies: config.eval_policies.iter().map(|p| *p as i32).collect(),
        })
        .await
        .map_err(|s| anyhow::anyhow!("registering with {}: {}", config.endpoint, s.message()))?
        .into_inner();
    let store = ArtifactStore::open(&reg.artifact_root)?;
    let heartbeat = Duration::from_millis(u64::from(reg.heartbeat_interval_ms.max(50)));
    tracing::info!(worker_id = %reg.worker_id, name = %config.name, artifacts = %reg.artifact_root, "registered");
    let mut stats = AgentStats::default();
    let mut backoff = Duration::from_millis(100);
    loop {
        if *shutdown.borrow() {
            break;
        }
        if config
            .max_jobs
            .is_some_and(|m| stats.completed + stats.failed >= m)
        {
            break;
        }
        let request = v1::LeaseJobsRequest {
            worker_id: reg.worker_id.clone(),
            kinds: config.kinds.iter().map(|k| *k as i32).collect(),
            eval_policies: config.eval_policies.iter().map(|p| *p as i32).collect(),
            max_jobs: 1,
            wait_ms: config.lease_wait.as_millis() as u32,
        };
        let leased = tokio::select! {
            _ = shutdown.changed() => continue,
            r = client_ok.lease_jobs(request) => r,
        };
        let jobs = match leased {
            Ok(r) => {
                backoff = Duration::from_millis(100);
                r.into_inner().jobs
            }
            Err(s) if s.code() == Code::Unauthenticated || s.code() == Code::PermissionDenied => {
                anyhow::bail!("the coordinator refused the token: {}", s.message());
            }
            Err(s) => {
                tracing::warn!(code = ?s.code(), error = %s.message(), "lease failed; retrying");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue;
            }
        };
        for job in jobs {
            let outcome = run_one(
                &config,
                &executor,
                &mut client_ok,
                &reg.worker_id,
                &store,
                heartbeat,
                job,
                &mut shutdown,
            )
            .await;
            match outcome {
                Finished::Completed => stats.completed += 1,
                Finished::Failed => stats.failed += 1,
                Finished::Lost => stats.lost += 1,
                Finished::Released => stats.released += 1,
            }
        }
    }
    tracing::info!(?stats, "agent stopped");
    Ok(stats)
}

async fn connect_with_retry(
    config: &AgentConfig,
    shutdown: &mut watch::Receiver<bool>,
) -> anyhow::Result<Option<WorkersClient<AuthChannel>>> {
    let mut backoff = Duration::from_millis(100);
    let started = Instant::now();
    loop {
        match connect_workers(&config.endpoint, &config.token, config.tls.clone()).await {
            Ok(c) => return Ok(Some(c)),
            Err(pushgen_proto::ClientError::BadToken) => {
                anyhow::bail!("the token must be printable ASCII without spaces")
            }
            Err(e) if started.elapsed() > Duration::from_secs(60) => {
                return Err(anyhow::Error::new(e).context("giving up after 60 s"));
            }
            Err(e) => tracing::warn!(error = %e, "cannot reach the coordinator yet; retrying"),
        }
        tokio::select! {
            _ = shutdown.changed() => return Ok(None),
            _ = tokio::time::sleep(backoff) => {}
        }
        backoff = (backoff * 2).min(Duration::from_secs(2));
    }
}

enum Finished {
    Completed,
    Failed,
    Lost,
    Released,
}

#[allow(clippy::too_many_arguments)]
async fn run_one<E: JobExecutor>(
    config: &AgentConfig,
    executor: &Arc<E>,
    client: &mut WorkersClient<AuthChannel>,
    worker_id: &str,
    store: &ArtifactStore,
    heartbeat: Duration,
    job: v1::LeasedJob,
    shutdown: &mut watch::Receiver<bool>,
) -> Finished {
    let (job_id, token) = (job.job_id, job.lease_token.clone());
    let span = tracing::info_span!("job", job_id, key = %job.key, attempt = job.attempt);
    let _enter = span.enter();
    let prepared = job
        .params
        .as_ref()
        .ok_or_else(|| JobError::permanent("the lease has no parameters"))
        .and_then(|p| JobParams::from_proto(p).map_err(JobError::permanent))
        .and_then(|params| {
            let spec = job
                .spec
                .as_ref()
                .ok_or_else(|| JobError::permanent("the lease has no campaign spec"))
                .and_then(|s| CampaignSpec::from_proto(s).map_err(JobError::permanent))?;
            Ok((params, spec))
        });
    let (params, spec) = match prepared {
        Ok(p) => p,
        Err(e) => return fail(client, job_id, &token, &e).await,
    };
    tracing::info!(stage = %params.stage(), "job started");
    let started = Instant::now();
    let ctx = JobContext {
        job,
        params,
        spec,
        store: store.clone(),
        progress: Arc::default(),
        lost: Arc::default(),
        client: client.clone(),
    };
    let (progress, lost) = (ctx.progress.clone(), ctx.lost.clone());
    let exec = executor.clone();
    let mut task = tokio::spawn(async move { exec.run(ctx).await });
    let mut ticker = tokio::time::interval(heartbeat);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut drain_deadline: Option<Instant> = None;
    let result = loop {
        let drain = async {
            match drain_deadline {
                Some(d) => tokio::time::sleep_until(d).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            r = &mut task => break Some(r),
            _ = ticker.tick() => {
                let (fraction, samples) = {
                    let p = progress.lock().unwrap();
                    (p.fraction, p.samples)
                };
                let beat = client.heartbeat(v1::HeartbeatRequest {
                    worker_id: worker_id.to_string(),
                    leases: vec![v1::LeaseProgress {
                        job_id,
                        lease_token: token.clone(),
                        progress: fraction,
                        samples,
                    }],
                }).await;
                match beat {
                    Ok(r) if r.get_ref().lost.iter().any(|l| l.job_id == job_id) => {
                        tracing::warn!("lease lost; abandoning the job");
                        lost.store(true, Ordering::Relaxed);
                        task.abort();
                        break None;
                    }
                    Ok(_) => {}
                    Err(s) => tracing::warn!(error = %s.message(), "heartbeat failed"),
                }
            }
            _ = shutdown.changed(), if drain_deadline.is_none() => {
                tracing::info!(timeout_s = config.drain_timeout.as_secs_f64(), "shutting down: finishing the current job");
                drain_deadline = Some(Instant::now() + config.drain_timeout);
            }
            _ = drain => {
                lost.store(true, Ordering::Relaxed);
                task.abort();
                let released = client.release_job(v1::ReleaseJobRequest {
                    job_id,
                    lease_token: token.clone(),
                }).await;
                if let Err(s) = released {
                    tracing::warn!(error = %s.message(), "releasing the job failed; its lease will expire");
                }
                return Finished::Released;
            }
        }
    };
    let Some(joined) = result else {
        return Finished::Lost;
    };
    let outcome = match joined {
        Ok(r) => r,
        Err(e) if e.is_panic() => Err(JobError::permanent(format!("the job panicked: {e}"))),
        Err(_) => Err(JobError::LeaseLost),
    };
    match outcome {
        Ok(out) => {
            let seconds = started.elapsed().as_secs_f64();
            let reply = client
                .complete_job(v1::CompleteJobRequest {
                    job_id,
                    lease_token: token.clone(),
                    outputs: out.outputs.iter().map(to_proto_ref).collect(),
                    summary_json: out.summary_json,
                })
                .await;
            match reply {
                Ok(_) => {
                    tracing::info!(seconds, outputs = out.outputs.len(), "job completed");
                    Finished::Completed
                }
                Err(s) if s.code() == Code::FailedPrecondition || s.code() == Code::NotFound => {
                    tracing::warn!(error = %s.message(), "completion refused (lease fenced)");
                    Finished::Lost
                }
                Err(s) => {
                    // The coordinator may not have seen it: the lease expires and the job is
                    // redone, rewriting the same keys with the same bytes.
                    tracing::warn!(error = %s.message(), "completion failed");
                    Finished::Lost
                }
            }
        }
        Err(JobError::LeaseLost) => Finished::Lost,
        Err(e) => fail(client, job_id, &token, &e).await,
    }
}

async fn fail(
    client: &mut WorkersClient<AuthChannel>,
    job_id: u64,
    token: &str,
    error: &JobError,
) -> Finished {
    let retryable = matches!(error, JobError::Retryable(_));
    tracing::warn!(error = %error, retryable, "job failed");
    let reply = client
        .fail_job(v1::FailJobRequest {
            job_id,
            lease_token: token.to_string(),
            error: error.to_string(),
            retryable,
        })
        .await;
    match reply {
        Ok(_) => Finished::Failed,
        Err(s) => {
            tracing::warn!(error = %s.message(), "reporting the failure failed");
            Finished::Lost
        }
    }
}

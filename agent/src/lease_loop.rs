//! The loop: register, lease, heartbeat, complete.
//!
//! One job runs at a time per agent (a sim job is itself multi-threaded). While it runs, a
//! heartbeat every `heartbeat_interval` (the coordinator's, at least 50 ms) renews its lease
//! and reports its progress; a heartbeat the coordinator refuses is logged and the job goes on
//! (the lease stays valid until it expires, and the next beat may get through). When the
//! coordinator says the lease is gone (expired and re-granted, cancelled), the job's
//! [`JobContext::lease_lost`] turns true, the job's task is aborted and nothing is reported:
//! the new holder's results are the ones that count. Shutdown (the `shutdown` watch turning
//! true) stops leasing; the current job may finish within `drain_timeout`, after which it is
//! released back to the queue.
//!
//! A lease is only as good as its last renewal: the agent keeps the lease's deadline (the
//! lease's time to live after it was granted, then after each heartbeat that got through) and
//! abandons the job by itself once the deadline passes without a successful heartbeat, as a
//! worker cut off from the coordinator must: by then the job may be someone else's.
//!
//! A completion the coordinator cannot take for a reason that retrying cannot fix (too large,
//! invalid) is reported with `FailJob` and that reason, not left to expire as a missing
//! heartbeat; a completion that fails in transit is retried until the lease's deadline.
//!
//! The coordinator keeps its worker registry in memory, so after it restarts it answers
//! `NOT_FOUND` to the worker id the agent registered under. The agent then registers again and
//! carries on under the new id, its running job included: the store fences a lease by its
//! token, not by the worker id, so the job's heartbeats and completion still count once they
//! come under the new id (or, if the coordinator stayed down past the lease TTL, the lease has
//! expired, the heartbeat says it is lost and the job is abandoned for its new holder).

use crate::client::{Connection, CoordinatorClient, GrpcCoordinator};
use crate::job::{JobContext, JobError, JobExecutor, is_fenced, to_proto_ref};
use pushgen_artifacts::ArtifactStore;
use pushgen_proto::{CampaignSpec, ClientError, JobParams, v1};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::watch;
use tokio::time::Instant;
use tonic::Code;

/// What an agent runs and how it paces itself.
#[derive(Debug, Clone)]
pub struct AgentConfig {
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
    /// Stop after this many jobs completed or failed (None: until shutdown).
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

/// Why an agent stopped before its shutdown was asked for.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// The token cannot be sent as a header.
    #[error("the token must be printable ASCII without spaces")]
    BadToken,
    /// The coordinator stayed unreachable.
    #[error("cannot reach the coordinator at {endpoint}: gave up after 60 s")]
    Unreachable {
        /// The endpoint tried.
        endpoint: String,
        /// The last connection error.
        #[source]
        source: ClientError,
    },
    /// `RegisterWorker` failed.
    #[error("registering with the coordinator: {}", .0.message())]
    Register(tonic::Status),
    /// The coordinator refused the token (unauthenticated or permission denied).
    #[error("the coordinator refused the token: {}", .0.message())]
    TokenRefused(tonic::Status),
    /// The artifact store the coordinator named cannot be opened.
    #[error("opening the coordinator's artifact store")]
    ArtifactStore(#[source] pushgen_artifacts::Error),
}

/// The shortest heartbeat interval the agent uses, whatever the coordinator asks for.
const MIN_HEARTBEAT: Duration = Duration::from_millis(50);
/// The wait before leasing again after a failed lease request; it doubles with each failure
/// in a row, up to [`LEASE_BACKOFF_MAX`].
const LEASE_BACKOFF_FIRST: Duration = Duration::from_millis(100);
/// The longest wait between failed lease requests.
const LEASE_BACKOFF_MAX: Duration = Duration::from_secs(5);
/// The first wait before retrying a completion that failed in transit; it doubles up to 2 s.
const COMPLETE_RETRY_FIRST: Duration = Duration::from_millis(200);

/// Connects to the coordinator (retrying while it is unreachable) and runs
/// [`run_agent_with`] on it.
pub async fn run_agent<E: JobExecutor>(
    connection: &Connection,
    config: AgentConfig,
    executor: Arc<E>,
    mut shutdown: watch::Receiver<bool>,
) -> Result<AgentStats, AgentError> {
    match GrpcCoordinator::connect_with_retry(connection, &mut shutdown).await? {
        Some(client) => run_agent_with(Arc::new(client), config, executor, shutdown).await,
        None => Ok(AgentStats::default()),
    }
}

/// Registers with `client` and runs jobs until `shutdown` turns true (or `max_jobs` jobs are
/// done). A failed lease request is retried with backoff; an unknown worker id (the
/// coordinator restarted) registers again; a refused token ends it with an error.
pub async fn run_agent_with<E: JobExecutor>(
    client: Arc<dyn CoordinatorClient>,
    config: AgentConfig,
    executor: Arc<E>,
    mut shutdown: watch::Receiver<bool>,
) -> Result<AgentStats, AgentError> {
    let mut backoff = LEASE_BACKOFF_FIRST;
    let reg = loop {
        match client.register(registration(&config)).await {
            Ok(reg) => break reg,
            Err(s) if s.code() == Code::Unauthenticated || s.code() == Code::PermissionDenied => {
                return Err(AgentError::TokenRefused(s));
            }
            // The coordinator is there (connected) but cannot take it now (its store is
            // restarting, it is overloaded): that passes.
            Err(s)
                if matches!(
                    s.code(),
                    Code::Unavailable | Code::DeadlineExceeded | Code::ResourceExhausted
                ) =>
            {
                tracing::warn!(code = ?s.code(), error = %s.message(), "registering failed; retrying");
                tokio::select! {
                    changed = shutdown.changed() => if changed.is_err() || *shutdown.borrow() {
                        return Ok(AgentStats::default());
                    },
                    _ = tokio::time::sleep(backoff) => {}
                }
                backoff = (backoff * 2).min(LEASE_BACKOFF_MAX);
            }
            Err(s) => return Err(AgentError::Register(s)),
        }
    };
    let store = ArtifactStore::open(&reg.artifact_root).map_err(AgentError::ArtifactStore)?;
    let heartbeat = Duration::from_millis(u64::from(reg.heartbeat_interval_ms)).max(MIN_HEARTBEAT);
    tracing::info!(worker_id = %reg.worker_id, name = %config.name, artifacts = %reg.artifact_root, "registered");
    let agent = Agent {
        config,
        executor,
        client,
        worker_id: Mutex::new(reg.worker_id),
        store,
        heartbeat,
    };
    let mut stats = AgentStats::default();
    backoff = LEASE_BACKOFF_FIRST;
    loop {
        if *shutdown.borrow() {
            break;
        }
        if agent
            .config
            .max_jobs
            .is_some_and(|m| stats.completed + stats.failed >= m)
        {
            break;
        }
        let request = v1::LeaseJobsRequest {
            worker_id: agent.worker_id(),
            kinds: agent.config.kinds.iter().map(|k| *k as i32).collect(),
            eval_policies: agent
                .config
                .eval_policies
                .iter()
                .map(|p| *p as i32)
                .collect(),
            max_jobs: 1,
            wait_ms: agent.config.lease_wait.as_millis() as u32,
        };
        let leased = tokio::select! {
            // A dropped sender can never ask for shutdown again: stop rather than spin on
            // `changed()` returning at once.
            changed = shutdown.changed() => match changed {
                Ok(()) => continue,
                Err(_) => break,
            },
            r = agent.client.lease(request) => r,
        };
        let (jobs, ttl) = match leased {
            Ok(r) => {
                backoff = LEASE_BACKOFF_FIRST;
                (r.jobs, Duration::from_millis(u64::from(r.lease_ttl_ms)))
            }
            Err(s) if s.code() == Code::Unauthenticated || s.code() == Code::PermissionDenied => {
                return Err(AgentError::TokenRefused(s));
            }
            Err(s) if s.code() == Code::NotFound => {
                tracing::warn!(error = %s.message(), "the coordinator does not know this worker; registering again");
                if let Err(e) = agent.register_again().await {
                    if e.code() == Code::Unauthenticated || e.code() == Code::PermissionDenied {
                        return Err(AgentError::TokenRefused(e));
                    }
                    tracing::warn!(code = ?e.code(), error = %e.message(), "registering again failed; retrying");
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(LEASE_BACKOFF_MAX);
                }
                continue;
            }
            Err(s) => {
                tracing::warn!(code = ?s.code(), error = %s.message(), "lease failed; retrying");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(LEASE_BACKOFF_MAX);
                continue;
            }
        };
        for job in jobs {
            match agent.run_one(job, ttl, &mut shutdown).await {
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

/// How one job ended, for [`AgentStats`].
enum Finished {
    Completed,
    Failed,
    Lost,
    Released,
}

/// The `RegisterWorker` request of an agent with `config`.
fn registration(config: &AgentConfig) -> v1::RegisterWorkerRequest {
    v1::RegisterWorkerRequest {
        name: config.name.clone(),
        kinds: config.kinds.iter().map(|k| *k as i32).collect(),
        eval_policies: config.eval_policies.iter().map(|p| *p as i32).collect(),
        spec_features: pushgen_proto::SPEC_FEATURES
            .iter()
            .map(|f| f.to_string())
            .collect(),
    }
}

/// A registered agent: what [`Agent::run_one`] needs for every job.
struct Agent<E> {
    config: AgentConfig,
    executor: Arc<E>,
    client: Arc<dyn CoordinatorClient>,
    /// The id of the latest registration; replaced when a restarted coordinator forgot it.
    worker_id: Mutex<String>,
    store: ArtifactStore,
    heartbeat: Duration,
}

/// Stops a job whose lease is gone: its lost flag for the threads that poll it, its task
/// aborted. Nothing is reported: the lease's next holder's results are the ones that count.
fn abandon<T>(why: &str, job: &JobContext, task: &tokio::task::JoinHandle<T>) -> Finished {
    tracing::warn!("{why}; abandoning the job");
    job.mark_lost();
    task.abort();
    Finished::Lost
}

/// Sleeps until `deadline`, or forever without one.
async fn until(deadline: Option<Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}

/// Whether a refused report would be refused again however often it is sent: the request
/// itself is wrong (too large, invalid), not the moment.
fn cannot_be_fixed_by_retrying(status: &tonic::Status) -> bool {
    matches!(
        status.code(),
        Code::InvalidArgument | Code::OutOfRange | Code::ResourceExhausted | Code::Unimplemented
    )
}

/// The typed parameters and spec of a lease.
fn prepare(job: &v1::LeasedJob) -> Result<(JobParams, CampaignSpec), JobError> {
    let params = job
        .params
        .as_ref()
        .ok_or_else(|| JobError::permanent("the lease has no parameters"))
        .and_then(|p| JobParams::from_proto(p).map_err(JobError::permanent))?;
    let spec = job
        .spec
        .as_ref()
        .ok_or_else(|| JobError::permanent("the lease has no campaign spec"))
        .and_then(|s| CampaignSpec::from_proto(s).map_err(JobError::permanent))?;
    Ok((params, spec))
}

impl<E: JobExecutor> Agent<E> {
    /// The id the agent is registered under now.
    fn worker_id(&self) -> String {
        self.worker_id
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// Registers again (the coordinator answered `NOT_FOUND` to the current id: it restarted)
    /// and uses the new id from then on. The artifact store and heartbeat interval of the
    /// first registration are kept: they are the coordinator's configuration, not the
    /// registration's.
    async fn register_again(&self) -> Result<(), tonic::Status> {
        let reg = self.client.register(registration(&self.config)).await?;
        let old = std::mem::replace(
            &mut *self.worker_id.lock().unwrap_or_else(|e| e.into_inner()),
            reg.worker_id.clone(),
        );
        tracing::info!(worker_id = %reg.worker_id, previous = %old, name = %self.config.name, "registered again");
        Ok(())
    }

    /// Runs one leased job to its end, heartbeating while it runs, and reports how it ended.
    /// `ttl` is the lease's time to live (0: unknown, and the agent never stops a job by its
    /// own clock).
    async fn run_one(
        &self,
        job: v1::LeasedJob,
        mut ttl: Duration,
        shutdown: &mut watch::Receiver<bool>,
    ) -> Finished {
        let (job_id, token) = (job.job_id, job.lease_token.clone());
        let span = tracing::info_span!("job", job_id, key = %job.key, attempt = job.attempt);
        let _enter = span.enter();
        // The lease was granted before it arrived: counting its time to live from now errs
        // late by one reply's latency, which fencing covers.
        let mut lease_deadline = (!ttl.is_zero()).then(|| Instant::now() + ttl);
        let (params, spec) = match prepare(&job) {
            Ok(p) => p,
            Err(e) => return self.fail(job_id, &token, &e).await,
        };
        tracing::info!(stage = %params.stage(), "job started");
        let started = Instant::now();
        let cpu_before = process_cpu_ms();
        let ctx = JobContext::new(job, params, spec, self.store.clone(), self.client.clone());
        let watched = ctx.clone();
        let exec = self.executor.clone();
        let mut task = tokio::spawn(async move { exec.run(ctx).await });
        let mut ticker = tokio::time::interval(self.heartbeat);
        ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut drain_deadline: Option<Instant> = None;
        let joined = loop {
            let drain = until(drain_deadline);
            let expiry = until(lease_deadline);
            tokio::select! {
                r = &mut task => break r,
                _ = expiry => {
                    return abandon("the lease's deadline passed without a successful heartbeat (cut off from the coordinator?)", &watched, &task);
                }
                _ = ticker.tick() => {
                    let (progress, samples, training) = watched.progress();
                    let sent = Instant::now();
                    let beat = self.client.heartbeat(v1::HeartbeatRequest {
                        worker_id: self.worker_id(),
                        leases: vec![v1::LeaseProgress {
                            job_id,
                            lease_token: token.clone(),
                            progress,
                            samples,
                            training,
                        }],
                    });
                    // A heartbeat that hangs must not carry the job past its deadline.
                    let beat = match lease_deadline {
                        Some(d) => match tokio::time::timeout_at(d, beat).await {
                            Ok(b) => b,
                            Err(_) => return abandon("the lease's deadline passed while a heartbeat was in flight", &watched, &task),
                        },
                        None => beat.await,
                    };
                    match beat {
                        Ok(r) if r.lost.iter().any(|l| l.job_id == job_id) => {
                            return abandon("lease lost", &watched, &task);
                        }
                        Ok(r) => {
                            if r.lease_ttl_ms > 0 {
                                ttl = Duration::from_millis(u64::from(r.lease_ttl_ms));
                            }
                            // Renewed no later than when the beat was sent.
                            if !ttl.is_zero() {
                                lease_deadline = Some(sent + ttl);
                            }
                        }
                        Err(s) if s.code() == Code::NotFound => {
                            // The lease is still the job's until it expires: the next beat,
                            // under the new id, renews it.
                            tracing::warn!(error = %s.message(), "the coordinator does not know this worker; registering again");
                            if let Err(e) = self.register_again().await {
                                tracing::warn!(code = ?e.code(), error = %e.message(), "registering again failed");
                            }
                        }
                        Err(s) => tracing::warn!(error = %s.message(), "heartbeat failed"),
                    }
                }
                _ = shutdown.changed(), if drain_deadline.is_none() => {
                    tracing::info!(timeout_s = self.config.drain_timeout.as_secs_f64(), "shutting down: finishing the current job");
                    drain_deadline = Some(Instant::now() + self.config.drain_timeout);
                }
                _ = drain => {
                    watched.mark_lost();
                    task.abort();
                    let released = self.client.release(v1::ReleaseJobRequest {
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
        let outcome = match joined {
            Ok(r) => r,
            Err(e) if e.is_panic() => Err(JobError::permanent(format!("the job panicked: {e}"))),
            Err(_) => Err(JobError::LeaseLost),
        };
        let out = match outcome {
            Ok(out) => out,
            Err(JobError::LeaseLost) => return Finished::Lost,
            Err(e) => return self.fail(job_id, &token, &e).await,
        };
        let seconds = started.elapsed().as_secs_f64();
        // One job at a time per runner: the process's CPU time over the attempt is the job's
        // (plus the heartbeats', which are noise).
        let cpu_ms = process_cpu_ms().saturating_sub(cpu_before);
        let request = v1::CompleteJobRequest {
            job_id,
            lease_token: token.clone(),
            outputs: out.outputs.iter().map(to_proto_ref).collect(),
            summary_json: out.summary_json,
            cpu_ms,
        };
        let mut retry_in = COMPLETE_RETRY_FIRST;
        loop {
            let refusal = match self.client.complete(request.clone()).await {
                Ok(_) => {
                    tracing::info!(
                        seconds,
                        cpu_ms,
                        outputs = out.outputs.len(),
                        "job completed"
                    );
                    return Finished::Completed;
                }
                Err(s) => s,
            };
            if is_fenced(&refusal) {
                tracing::warn!(error = %refusal.message(), "completion refused (lease fenced)");
                return Finished::Lost;
            }
            if cannot_be_fixed_by_retrying(&refusal) {
                let error = JobError::permanent(format!(
                    "the coordinator refused the job's completion ({:?}): {}",
                    refusal.code(),
                    refusal.message()
                ));
                return self.fail(job_id, &token, &error).await;
            }
            // In transit: the coordinator may or may not have seen it. Asking again is safe
            // (a completion that did land is answered as fenced), until the lease is gone.
            let next = Instant::now() + retry_in;
            if lease_deadline.is_some_and(|d| next >= d) {
                tracing::warn!(error = %refusal.message(), "completion failed until the lease's deadline; the job will be redone");
                return Finished::Lost;
            }
            tracing::warn!(code = ?refusal.code(), error = %refusal.message(), retry_in_s = retry_in.as_secs_f64(), "completion failed; retrying");
            tokio::time::sleep_until(next).await;
            retry_in = (retry_in * 2).min(Duration::from_secs(2));
        }
    }

    /// Reports a failed job (retryable unless the error is permanent).
    async fn fail(&self, job_id: u64, token: &str, error: &JobError) -> Finished {
        let retryable = matches!(error, JobError::Retryable(_));
        tracing::warn!(error = %error, retryable, "job failed");
        let reply = self
            .client
            .fail(v1::FailJobRequest {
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
}

/// User plus system CPU time of this process so far, all threads, ms (0 where the kernel does
/// not say).
pub fn process_cpu_ms() -> u64 {
    use nix::sys::resource::{UsageWho, getrusage};
    use nix::sys::time::TimeValLike;
    getrusage(UsageWho::RUSAGE_SELF).map_or(0, |u| {
        (u.user_time().num_milliseconds() + u.system_time().num_milliseconds()).max(0) as u64
    })
}

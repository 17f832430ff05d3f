//! The job store: campaigns, their job DAG, leases, artifacts. One trait, [`JobStore`], with a
//! SQLite backend (the embedded default, one file in WAL mode) and a PostgreSQL backend, both
//! sqlx with migrations; `tests/conformance.rs` runs one suite against both.
//!
//! One implementation, [`SqlStore`] (`sql_store.rs`), serves both backends: the statements
//! are named constants in `sql.rs`, and what differs between the dialects is each backend's
//! `Dialect` (`sqlite.rs`, `postgres.rs`).
//!
//! Every method that depends on time takes `now_ms` (ms since the Unix epoch), so the store is
//! deterministic under test and the suite needs no sleeps.
//!
//! Job states: `blocked` (dependencies pending) -> `ready` -> `leased` -> `succeeded`, or
//! back to `ready` (lease expired, retryable failure, released), or `failed` (attempts used
//! up, or a failure that is not retryable: the campaign fails and its other unfinished jobs
//! are `cancelled`), or `cancelled` (campaign cancelled). Every lease grant writes a fresh
//! random token; completing, failing, releasing, publishing and heartbeating need the current
//! token of a `leased` job, so a zombie's reports are refused and change nothing. A lease is
//! valid until the reaper requeues it (after `lease_expires_ms`) or it is re-granted.

pub mod postgres;
mod sql;
mod sql_store;
pub mod sqlite;

use async_trait::async_trait;
use pushgen_proto::v1;
use std::collections::HashMap;
use std::sync::Arc;

pub use postgres::PostgresStore;
pub use sql_store::{ColumnValue, Dialect, SqlStore};
pub use sqlite::SqliteStore;

/// Errors of the job store.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// No such campaign or job.
    #[error("{0}")]
    NotFound(String),
    /// A report carried a lease token that is no longer current; nothing changed.
    #[error("{0}")]
    Fenced(String),
    /// The request conflicts with what is stored (an artifact key owned by another job).
    #[error("{0}")]
    Conflict(String),
    /// The request is not valid (an artifact key outside its campaign's prefix).
    #[error("{0}")]
    Invalid(String),
    /// The database failed.
    #[error("job store database error: {0}")]
    Db(#[from] sqlx::Error),
    /// The migrations failed.
    #[error("job store migration failed: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// The URL names no supported database.
    #[error("unsupported job store URL {0:?}: use sqlite://FILE or postgres://USER@HOST/DB")]
    BadUrl(String),
    /// A stored row does not decode.
    #[error("corrupt job store row: {0}")]
    Corrupt(String),
}

/// Result of the store.
pub type StoreResult<T> = Result<T, StoreError>;

/// Most campaigns whose counts one query of [`JobStore::stage_counts_of`] reads (well under
/// the bind-parameter limits of SQLite and PostgreSQL).
pub const STAGE_COUNTS_PER_QUERY: usize = 1_000;

/// How failed attempts are retried.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetryPolicy {
    /// Leases a job may get; after the last failed one the job and its campaign fail.
    pub max_attempts: u32,
    /// Backoff after the first failed attempt, ms; it doubles with every attempt.
    pub backoff_base_ms: i64,
    /// Longest backoff, ms.
    pub backoff_max_ms: i64,
}

impl Default for RetryPolicy {
    fn default() -> Self {
        Self {
            max_attempts: 4,
            backoff_base_ms: 1_000,
            backoff_max_ms: 60_000,
        }
    }
}

impl RetryPolicy {
    /// Backoff after failed attempt number `attempt` (1-based): base * 2^(attempt-1), capped.
    pub fn backoff_ms(&self, attempt: u32) -> i64 {
        let shift = attempt.saturating_sub(1).min(30);
        self.backoff_base_ms
            .saturating_mul(1i64 << shift)
            .min(self.backoff_max_ms)
    }
}

/// A job to create with its campaign.
#[derive(Debug, Clone)]
pub struct NewJob {
    /// Artifact-key stem, unique in the campaign.
    pub key: String,
    /// Kind name.
    pub kind: String,
    /// Stage: the kind, or `evaluate/{policy}`.
    pub stage: String,
    /// prost-encoded `v1::JobParams`.
    pub params: Vec<u8>,
    /// Indices (into the campaign's job list) of the jobs it depends on; each earlier in it.
    pub deps: Vec<usize>,
}

/// A campaign to create.
#[derive(Debug, Clone)]
pub struct NewCampaign {
    /// Its id.
    pub id: String,
    /// Spec name.
    pub name: String,
    /// prost-encoded `v1::CampaignSpec`.
    pub spec: Vec<u8>,
    /// Its jobs, dependencies first.
    pub jobs: Vec<NewJob>,
    /// The spec features it uses, as `pushgen_proto::feature_mask` gives them: its jobs go
    /// only to workers whose [`LeaseRequest::spec_features`] covers every bit.
    pub spec_features: u64,
}

/// A stored campaign.
#[derive(Debug, Clone, PartialEq)]
pub struct CampaignRow {
    /// Id.
    pub id: String,
    /// Name.
    pub name: String,
    /// prost-encoded spec.
    pub spec: Vec<u8>,
    /// State.
    pub state: v1::CampaignState,
    /// Why it failed.
    pub error: String,
    /// Jobs in it.
    pub jobs_total: i64,
    /// Jobs not yet succeeded.
    pub jobs_left: i64,
    /// Creation time.
    pub created_ms: i64,
    /// Last state change.
    pub updated_ms: i64,
}

/// A stored job.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRow {
    /// Id.
    pub id: i64,
    /// Campaign.
    pub campaign_id: String,
    /// Artifact-key stem.
    pub key: String,
    /// Kind name.
    pub kind: String,
    /// Stage.
    pub stage: String,
    /// prost-encoded params.
    pub params: Vec<u8>,
    /// State.
    pub state: v1::JobState,
    /// Leases granted.
    pub attempt: u32,
    /// Not leasable before this time.
    pub run_after_ms: i64,
    /// Current lease's expiry.
    pub lease_expires_ms: i64,
    /// Worker of the current or last lease.
    pub worker_id: String,
    /// Last progress.
    pub progress: f64,
    /// Last samples.
    pub samples: i64,
    /// Last error.
    pub error: String,
    /// Completion summary JSON.
    pub summary_json: String,
    /// Creation time.
    pub created_ms: i64,
    /// Last lease time.
    pub started_ms: i64,
    /// Finish time.
    pub finished_ms: i64,
    /// Dependencies (filled by `list_jobs` and `get_job`).
    pub depends_on: Vec<i64>,
}

/// Job counts of one (stage, state) of a campaign.
#[derive(Debug, Clone, PartialEq)]
pub struct StageRow {
    /// Stage.
    pub stage: String,
    /// State.
    pub state: v1::JobState,
    /// Jobs.
    pub count: i64,
    /// Sum of their progress.
    pub progress: f64,
    /// Sum of their samples.
    pub samples: i64,
    /// The earliest lease grant among them (0: none was leased).
    pub first_started_ms: i64,
    /// The latest finish among them (0: none has finished).
    pub last_finished_ms: i64,
    /// Summed time from the last grant to the finish, of those that finished.
    pub job_ms: i64,
    /// Summed CPU time of those that finished (their completions' `cpu_ms`).
    pub cpu_ms: i64,
}

/// A stored artifact.
#[derive(Debug, Clone, PartialEq)]
pub struct ArtifactRow {
    /// Row id (increasing in recording order).
    pub id: i64,
    /// Campaign.
    pub campaign_id: String,
    /// Job that wrote it.
    pub job_id: i64,
    /// The job's stage.
    pub stage: String,
    /// Whether the job has succeeded.
    pub job_succeeded: bool,
    /// Published while the job ran (vs a completion output).
    pub published: bool,
    /// The artifact.
    pub artifact: v1::ArtifactRef,
    /// When recorded.
    pub created_ms: i64,
}

/// What a worker asks to lease.
#[derive(Debug, Clone)]
pub struct LeaseRequest {
    /// The worker.
    pub worker_id: String,
    /// Stages, in the order to try them.
    pub stages: Vec<String>,
    /// At most this many jobs.
    pub max: u32,
    /// Lease time to live, ms.
    pub ttl_ms: i64,
    /// The mask of the spec features the worker declared (`pushgen_proto::feature_mask`):
    /// it is leased only jobs of campaigns whose features all lie in it.
    pub spec_features: u64,
}

/// A granted lease.
#[derive(Debug, Clone)]
pub struct Lease {
    /// The job, as leased (attempt incremented).
    pub job: JobRow,
    /// Its fresh token.
    pub token: String,
    /// Outputs of its completed dependencies (report: every artifact of the campaign).
    pub inputs: Vec<v1::ArtifactRef>,
    /// What it published under earlier leases.
    pub published: Vec<v1::ArtifactRef>,
}

/// A heartbeat entry.
#[derive(Debug, Clone)]
pub struct Beat {
    /// Job.
    pub job_id: i64,
    /// Token.
    pub token: String,
    /// Progress in [0, 1].
    pub progress: f64,
    /// Samples so far.
    pub samples: i64,
}

/// A lease that is gone.
#[derive(Debug, Clone, PartialEq)]
pub struct LostLease {
    /// Job.
    pub job_id: i64,
    /// The token sent.
    pub token: String,
    /// Why.
    pub reason: v1::LeaseLoss,
}

/// A completion report.
#[derive(Debug, Clone)]
pub struct Completion {
    /// Job.
    pub job_id: i64,
    /// Token.
    pub token: String,
    /// Outputs.
    pub outputs: Vec<v1::ArtifactRef>,
    /// Summary JSON ('' for none).
    pub summary_json: String,
    /// CPU time the runner spent on the attempt, ms (0: not measured).
    pub cpu_ms: i64,
}

/// What a completion did.
#[derive(Debug, Clone, PartialEq)]
pub struct Completed {
    /// The job's campaign.
    pub campaign_id: String,
    /// The job's stage.
    pub stage: String,
    /// Dependants that became ready.
    pub unblocked: u32,
    /// Whether the campaign is now done.
    pub campaign_succeeded: bool,
    /// From lease to completion, ms.
    pub duration_ms: i64,
}

/// What a failure report did.
#[derive(Debug, Clone, PartialEq)]
pub struct Failed {
    /// The job's campaign.
    pub campaign_id: String,
    /// The job's stage.
    pub stage: String,
    /// Whether it will be retried.
    pub will_retry: bool,
    /// When it becomes leasable again (if retried).
    pub retry_at_ms: i64,
    /// Whether the campaign failed with it.
    pub campaign_failed: bool,
}

/// A lease the reaper took back.
#[derive(Debug, Clone, PartialEq)]
pub struct Expired {
    /// Job.
    pub job_id: i64,
    /// Campaign.
    pub campaign_id: String,
    /// Stage.
    pub stage: String,
    /// The worker that held it.
    pub worker_id: String,
    /// Requeued (true) or failed for good (false, attempts used up).
    pub requeued: bool,
}

/// What a cancel did.
#[derive(Debug, Clone, PartialEq)]
pub struct Cancelled {
    /// The campaign's state after it.
    pub state: v1::CampaignState,
    /// Jobs cancelled by it.
    pub jobs_cancelled: u32,
}

/// Jobs of one (stage, state) over all campaigns.
#[derive(Debug, Clone, PartialEq)]
pub struct StageCount {
    /// Kind name.
    pub kind: String,
    /// Stage.
    pub stage: String,
    /// State.
    pub state: v1::JobState,
    /// Jobs.
    pub count: i64,
}

/// The job store.
#[async_trait]
pub trait JobStore: Send + Sync + 'static {
    /// Which backend (`sqlite`, `postgres`).
    fn backend(&self) -> &'static str;

    /// How many write transactions the coordinator should run at once (1 for SQLite's single
    /// writer).
    fn parallel_batches(&self) -> usize;

    /// Creates a campaign and its whole job DAG in one transaction; jobs without dependencies
    /// are `ready`, the others `blocked`.
    async fn create_campaign(&self, campaign: NewCampaign, now_ms: i64) -> StoreResult<()>;

    /// One campaign.
    async fn get_campaign(&self, id: &str) -> StoreResult<Option<CampaignRow>>;

    /// Campaigns, newest first.
    async fn list_campaigns(&self, limit: u32) -> StoreResult<Vec<CampaignRow>>;

    /// Job counts of a campaign by (stage, state).
    async fn stage_counts(&self, campaign_id: &str) -> StoreResult<Vec<StageRow>>;

    /// [`JobStore::stage_counts`] of several campaigns by campaign id, in one query per
    /// [`STAGE_COUNTS_PER_QUERY`] campaigns (a list of campaigns costs a fixed number of
    /// queries, not one per campaign). An unknown id has no entry.
    async fn stage_counts_of(
        &self,
        campaign_ids: &[String],
    ) -> StoreResult<HashMap<String, Vec<StageRow>>>;

    /// A campaign's jobs by id, optionally in one state, with their dependencies.
    async fn list_jobs(
        &self,
        campaign_id: &str,
        state: Option<v1::JobState>,
    ) -> StoreResult<Vec<JobRow>>;

    /// One job with its dependencies.
    async fn get_job(&self, job_id: i64) -> StoreResult<Option<JobRow>>;

    /// Leases ready jobs for each request, in one transaction. A job is leasable when it is
    /// `ready` and `run_after_ms <= now_ms`; each grant gets a fresh token and attempt + 1.
    async fn lease(&self, requests: &[LeaseRequest], now_ms: i64) -> StoreResult<Vec<Vec<Lease>>>;

    /// Renews the leases whose token is current (to `now_ms + ttl_ms`) and records their
    /// progress; returns the others.
    async fn heartbeat(
        &self,
        beats: &[Beat],
        ttl_ms: i64,
        now_ms: i64,
    ) -> StoreResult<Vec<LostLease>>;

    /// Completes jobs in one transaction; each gets its own result (a fenced one changes
    /// nothing). Outputs are recorded, dependants whose last dependency this was become
    /// `ready`, and a campaign whose last job this was succeeds.
    async fn complete(
        &self,
        batch: &[Completion],
        now_ms: i64,
    ) -> StoreResult<Vec<StoreResult<Completed>>>;

    /// Fails the current attempt: requeued with backoff if `retryable` and attempts remain,
    /// else the job fails, its campaign fails with the error, the campaign's other unfinished
    /// jobs are cancelled.
    async fn fail(
        &self,
        job_id: i64,
        token: &str,
        error: &str,
        retryable: bool,
        retry: &RetryPolicy,
        now_ms: i64,
    ) -> StoreResult<Failed>;

    /// Gives a lease back: the job is `ready` at once and the attempt does not count.
    async fn release(&self, job_id: i64, token: &str, now_ms: i64) -> StoreResult<String>;

    /// Records an artifact of a running job (returned with its later leases).
    async fn publish(
        &self,
        job_id: i64,
        token: &str,
        artifact: &v1::ArtifactRef,
        now_ms: i64,
    ) -> StoreResult<String>;

    /// Takes back every lease that expired before `now_ms`: requeued, or failed for good
    /// (with its campaign) once its attempts are used up.
    async fn reap_expired(&self, retry: &RetryPolicy, now_ms: i64) -> StoreResult<Vec<Expired>>;

    /// Cancels a campaign's unfinished jobs. A finished campaign keeps its state.
    async fn cancel_campaign(&self, id: &str, now_ms: i64) -> StoreResult<Cancelled>;

    /// A campaign's artifacts with row id above `after_id`, by row id.
    async fn list_artifacts(
        &self,
        campaign_id: &str,
        after_id: i64,
    ) -> StoreResult<Vec<ArtifactRow>>;

    /// Job counts over every campaign by (kind, stage, state), for metrics.
    async fn job_counts(&self) -> StoreResult<Vec<StageCount>>;

    /// The query plan of one of the hot statements as the database explains it (to check
    /// that the claim uses the `jobs_ready` index and that renewals and completions look
    /// their jobs up by id, rather than scanning).
    async fn explain(&self, statement: HotStatement) -> StoreResult<String>;
}

/// The statements every lease, heartbeat and completion runs, whose plans are pinned by the
/// conformance suite.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HotStatement {
    /// The claim of ready jobs (LeaseJobs).
    Claim,
    /// The renewal of a batch of leases (Heartbeat).
    Renew,
    /// The completion of a batch of jobs (CompleteJob).
    Complete,
}

/// A shared store.
pub type SharedStore = Arc<dyn JobStore>;

/// Opens (and migrates) the store a URL names: `sqlite://FILE` (created if missing) or
/// `postgres://...`.
pub async fn open(url: &str) -> StoreResult<SharedStore> {
    if url.starts_with("sqlite:") {
        Ok(Arc::new(SqliteStore::open(url).await?))
    } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
        Ok(Arc::new(PostgresStore::open(url).await?))
    } else {
        Err(StoreError::BadUrl(url.to_string()))
    }
}

/// The state name as stored.
pub fn job_state_name(s: v1::JobState) -> &'static str {
    s.name()
}

/// A stored job state name.
pub fn parse_job_state(s: &str) -> StoreResult<v1::JobState> {
    Ok(match s {
        "blocked" => v1::JobState::Blocked,
        "ready" => v1::JobState::Ready,
        "leased" => v1::JobState::Leased,
        "succeeded" => v1::JobState::Succeeded,
        "failed" => v1::JobState::Failed,
        "cancelled" => v1::JobState::Cancelled,
        other => return Err(StoreError::Corrupt(format!("job state {other:?}"))),
    })
}

/// A stored campaign state name.
pub fn parse_campaign_state(s: &str) -> StoreResult<v1::CampaignState> {
    Ok(match s {
        "queued" => v1::CampaignState::Queued,
        "running" => v1::CampaignState::Running,
        "succeeded" => v1::CampaignState::Succeeded,
        "failed" => v1::CampaignState::Failed,
        "cancelled" => v1::CampaignState::Cancelled,
        other => return Err(StoreError::Corrupt(format!("campaign state {other:?}"))),
    })
}

/// Why a report with `token` about a job in `state` with `current` token is refused.
pub(crate) fn fence_message(
    job_id: i64,
    state: v1::JobState,
    current: Option<&str>,
    token: &str,
    attempt: u32,
) -> StoreError {
    let same = current == Some(token);
    let why = match state {
        v1::JobState::Succeeded if same => {
            "it is already completed by this lease; a completion is final".to_string()
        }
        v1::JobState::Succeeded => "it was completed under another lease".to_string(),
        v1::JobState::Leased => format!(
            "it was leased again (attempt {attempt}) after this lease expired; stop working on it"
        ),
        v1::JobState::Ready | v1::JobState::Blocked => {
            "this lease expired and the job went back to the queue; stop working on it".into()
        }
        v1::JobState::Cancelled => "it was cancelled with its campaign; stop working on it".into(),
        v1::JobState::Failed => "it has failed for good; stop working on it".into(),
        v1::JobState::Unspecified => "its state is unknown".into(),
    };
    StoreError::Fenced(format!("stale lease token for job {job_id}: {why}"))
}

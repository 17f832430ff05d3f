//! The SQL that both backends run, one named constant per statement. Placeholders are `$N`,
//! which PostgreSQL and SQLite (as the named parameter `$N`) both read, so the text is the
//! same for both. The statements whose dialects differ (the claim, the batch completion and
//! renewal, the row-locking `SELECT`s) are the `Dialect` constants in `sqlite.rs` and
//! `postgres.rs`.

/// The job columns every job query selects, in the order `SqlStore::job_from_row` reads
/// them (a macro so that statements can `concat!` it).
macro_rules! job_columns {
    () => {
        "id, campaign_id, key, kind, stage, params, state, attempt, run_after_ms, \
         lease_expires_ms, worker_id, progress, samples, error, summary_json, created_ms, \
         started_ms, finished_ms"
    };
}
pub(crate) use job_columns;

// ---- Campaign creation ----------------------------------------------------------------------

/// A new campaign, `queued`: `$1` id, `$2` name, `$3` spec, `$4` job count, `$5` now.
pub(crate) const INSERT_CAMPAIGN: &str = "INSERT INTO campaigns (id, name, spec, state, error, \
     jobs_total, jobs_left, created_ms, updated_ms) VALUES ($1, $2, $3, 'queued', '', $4, $4, $5, $5)";

/// The head of a multi-row job insert (the rows are pushed with `QueryBuilder::push_values`,
/// then [`INSERT_JOBS_RETURNING`]).
pub(crate) const INSERT_JOBS: &str = "INSERT INTO jobs (campaign_id, key, kind, stage, params, \
     state, deps_left, n_deps, n_dependants, created_ms, spec_features) ";

/// The tail of [`INSERT_JOBS`]: each new job's id by its key.
pub(crate) const INSERT_JOBS_RETURNING: &str = " RETURNING id, key";

/// The head of a multi-row dependency-edge insert (rows pushed with `push_values`).
pub(crate) const INSERT_JOB_DEPS: &str = "INSERT INTO job_deps (dep_id, job_id) ";

// ---- Reads ----------------------------------------------------------------------------------

/// One campaign: `$1` id.
pub(crate) const SELECT_CAMPAIGN: &str = "SELECT * FROM campaigns WHERE id = $1";

/// Campaigns newest first: `$1` limit.
pub(crate) const LIST_CAMPAIGNS: &str =
    "SELECT * FROM campaigns ORDER BY created_ms DESC, id DESC LIMIT $1";

/// The per-(stage, state) aggregates of jobs that [`STAGE_COUNTS`] and
/// [`STAGE_COUNTS_OF_CAMPAIGNS`] select: `n` jobs, `p` their summed progress, `s` their
/// summed samples, `t0` the first lease grant (0: none), `t1` the last finish (0: none), `busy`
/// the summed time from last grant to finish of the finished ones, `cpu` their summed CPU time
/// (a macro so that statements can `concat!` it).
macro_rules! stage_aggregates {
    () => {
        "stage, state, COUNT(*) AS n, \
         CAST(COALESCE(SUM(progress), 0.0) AS DOUBLE PRECISION) AS p, \
         CAST(COALESCE(SUM(samples), 0) AS BIGINT) AS s, \
         CAST(COALESCE(MIN(CASE WHEN started_ms > 0 THEN started_ms END), 0) AS BIGINT) AS t0, \
         CAST(COALESCE(MAX(finished_ms), 0) AS BIGINT) AS t1, \
         CAST(COALESCE(SUM(CASE WHEN started_ms > 0 AND finished_ms >= started_ms \
             THEN finished_ms - started_ms ELSE 0 END), 0) AS BIGINT) AS busy, \
         CAST(COALESCE(SUM(cpu_ms), 0) AS BIGINT) AS cpu"
    };
}

/// A campaign's job counts, progress and samples by (stage, state): `$1` campaign.
pub(crate) const STAGE_COUNTS: &str = concat!(
    "SELECT ",
    stage_aggregates!(),
    " FROM jobs WHERE campaign_id = $1 GROUP BY stage, state"
);

/// The head of [`STAGE_COUNTS`] for several campaigns at once, by (campaign, stage, state):
/// the campaign ids are pushed as binds separated by commas, then
/// [`STAGE_COUNTS_OF_CAMPAIGNS_TAIL`].
pub(crate) const STAGE_COUNTS_OF_CAMPAIGNS: &str = concat!(
    "SELECT campaign_id, ",
    stage_aggregates!(),
    " FROM jobs WHERE campaign_id IN ("
);

/// The tail of [`STAGE_COUNTS_OF_CAMPAIGNS`].
pub(crate) const STAGE_COUNTS_OF_CAMPAIGNS_TAIL: &str = ") GROUP BY campaign_id, stage, state";

/// A campaign's jobs by id: `$1` campaign.
pub(crate) const LIST_JOBS: &str = concat!(
    "SELECT ",
    job_columns!(),
    " FROM jobs WHERE campaign_id = $1 ORDER BY id"
);

/// A campaign's jobs in one state by id: `$1` campaign, `$2` state.
pub(crate) const LIST_JOBS_IN_STATE: &str = concat!(
    "SELECT ",
    job_columns!(),
    " FROM jobs WHERE campaign_id = $1 AND state = $2 ORDER BY id"
);

/// The dependency edges of a campaign's jobs: `$1` campaign.
pub(crate) const CAMPAIGN_DEPS: &str = "SELECT d.job_id AS job_id, d.dep_id AS dep_id \
     FROM job_deps d JOIN jobs j ON j.id = d.job_id WHERE j.campaign_id = $1 \
     ORDER BY d.job_id, d.dep_id";

/// One job: `$1` id.
pub(crate) const SELECT_JOB: &str = concat!("SELECT ", job_columns!(), " FROM jobs WHERE id = $1");

/// One job's dependencies: `$1` job.
pub(crate) const JOB_DEPS: &str = "SELECT dep_id FROM job_deps WHERE job_id = $1 ORDER BY dep_id";

/// A job's state: `$1` job.
pub(crate) const SELECT_JOB_STATE: &str = "SELECT state FROM jobs WHERE id = $1";

/// What a fencing error needs to say why a token is stale: `$1` job.
pub(crate) const SELECT_JOB_LEASE: &str =
    "SELECT state, lease_token, attempt FROM jobs WHERE id = $1";

/// A campaign's artifacts after a row id, with their job's stage and state: `$1` campaign,
/// `$2` last row id seen.
pub(crate) const LIST_ARTIFACTS: &str = "SELECT a.id AS id, a.campaign_id AS campaign_id, \
     a.job_id AS job_id, j.stage AS stage, j.state AS job_state, a.published AS published, \
     a.key AS key, a.kind AS kind, a.size_bytes AS size_bytes, a.records AS records, \
     a.sha256 AS sha256, a.created_ms AS created_ms \
     FROM artifacts a JOIN jobs j ON j.id = a.job_id \
     WHERE a.campaign_id = $1 AND a.id > $2 ORDER BY a.id";

/// Job counts over every campaign by (kind, stage, state).
pub(crate) const JOB_COUNTS: &str =
    "SELECT kind, stage, state, COUNT(*) AS n FROM jobs GROUP BY kind, stage, state";

// ---- Leases ---------------------------------------------------------------------------------

/// The inputs of a `report` job: every artifact of its campaign's succeeded jobs, by key:
/// `$1` campaign.
pub(crate) const REPORT_INPUTS: &str = "SELECT a.key, a.kind, a.size_bytes, a.records, a.sha256 \
     FROM artifacts a JOIN jobs j ON j.id = a.job_id \
     WHERE a.campaign_id = $1 AND j.state = 'succeeded' ORDER BY a.key";

/// The inputs of any other job: its dependencies' artifacts, by key: `$1` job.
pub(crate) const DEPENDENCY_OUTPUTS: &str = "SELECT a.key, a.kind, a.size_bytes, a.records, \
     a.sha256 FROM job_deps d JOIN artifacts a ON a.job_id = d.dep_id \
     WHERE d.job_id = $1 ORDER BY a.key";

/// What a job published under earlier leases, by key: `$1` job.
pub(crate) const PUBLISHED_BY_JOB: &str = "SELECT key, kind, size_bytes, records, sha256 \
     FROM artifacts WHERE job_id = $1 ORDER BY key";

/// A queued campaign whose first job was leased starts running: `$1` now, `$2` campaign.
pub(crate) const MARK_CAMPAIGN_RUNNING: &str = "UPDATE campaigns SET state = 'running', \
     updated_ms = $1 WHERE id = $2 AND state = 'queued'";

// ---- Completion -----------------------------------------------------------------------------

/// Completes one job under its current lease: `$1` now, `$2` summary, `$3` samples, `$4` job,
/// `$5` token, `$6` CPU time.
pub(crate) const COMPLETE_JOB: &str = "UPDATE jobs SET state = 'succeeded', finished_ms = $1, \
     summary_json = $2, progress = 1.0, samples = $3, error = '', cpu_ms = $6 \
     WHERE id = $4 AND state = 'leased' AND lease_token = $5 \
     RETURNING campaign_id, stage, started_ms, n_dependants";

/// Counts down the dependants of a completed job; the last dependency makes one `ready`:
/// `$1` the completed job.
pub(crate) const UNBLOCK_DEPENDANTS: &str = "UPDATE jobs SET deps_left = deps_left - 1, \
     state = CASE WHEN deps_left = 1 THEN 'ready' ELSE state END \
     WHERE state = 'blocked' AND id IN (SELECT job_id FROM job_deps WHERE dep_id = $1) \
     RETURNING state";

/// Counts down a campaign's unfinished jobs; the last one makes it succeed: `$1` jobs
/// completed, `$2` now, `$3` campaign.
pub(crate) const COUNT_DOWN_CAMPAIGN: &str = "UPDATE campaigns SET jobs_left = jobs_left - $1, \
     state = CASE WHEN jobs_left = $1 AND state IN ('queued', 'running') \
     THEN 'succeeded' ELSE state END, \
     updated_ms = CASE WHEN jobs_left = $1 THEN $2 ELSE updated_ms END \
     WHERE id = $3 RETURNING state";

/// Records or rewrites an artifact; a key that another job owns changes nothing (no row):
/// `$1` campaign, `$2` job, `$3` key, `$4` kind, `$5` size, `$6` records, `$7` sha256,
/// `$8` published, `$9` now.
pub(crate) const PUT_ARTIFACT: &str = "INSERT INTO artifacts (campaign_id, job_id, key, kind, \
     size_bytes, records, sha256, published, created_ms) \
     VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9) \
     ON CONFLICT (campaign_id, key) DO UPDATE SET kind = excluded.kind, \
     size_bytes = excluded.size_bytes, records = excluded.records, \
     sha256 = excluded.sha256, published = excluded.published, \
     created_ms = excluded.created_ms WHERE artifacts.job_id = excluded.job_id";

/// Counts an artifact a running job published: `$1` job.
pub(crate) const COUNT_PUBLISHED: &str =
    "UPDATE jobs SET n_published = n_published + 1 WHERE id = $1";

// ---- Failure, release, expiry, cancel -------------------------------------------------------

/// Requeues a failed attempt after its backoff: `$1` when it is leasable again, `$2` error,
/// `$3` job.
pub(crate) const REQUEUE_AFTER_BACKOFF: &str = "UPDATE jobs SET state = 'ready', \
     run_after_ms = $1, error = $2, lease_token = NULL WHERE id = $3";

/// Fails a job for good: `$1` error, `$2` now, `$3` job.
pub(crate) const FAIL_JOB: &str = "UPDATE jobs SET state = 'failed', error = $1, \
     finished_ms = $2, lease_token = NULL WHERE id = $3";

/// Fails an unfinished campaign: `$1` error, `$2` now, `$3` campaign.
pub(crate) const FAIL_CAMPAIGN: &str = "UPDATE campaigns SET state = 'failed', error = $1, \
     updated_ms = $2 WHERE id = $3 AND state IN ('queued', 'running')";

/// Cancels an unfinished campaign: `$1` now, `$2` campaign.
pub(crate) const CANCEL_CAMPAIGN: &str = "UPDATE campaigns SET state = 'cancelled', \
     updated_ms = $1 WHERE id = $2 AND state IN ('queued', 'running')";

/// Cancels a campaign's unfinished jobs: `$1` now, `$2` campaign.
pub(crate) const CANCEL_UNFINISHED_JOBS: &str = "UPDATE jobs SET state = 'cancelled', \
     finished_ms = $1 WHERE campaign_id = $2 AND state IN ('blocked', 'ready', 'leased')";

/// A campaign's state: `$1` campaign.
pub(crate) const SELECT_CAMPAIGN_STATE: &str = "SELECT state FROM campaigns WHERE id = $1";

/// Gives a lease back without using up its attempt: `$1` now, `$2` job, `$3` token.
pub(crate) const RELEASE_LEASE: &str = "UPDATE jobs SET state = 'ready', attempt = attempt - 1, \
     lease_token = NULL, run_after_ms = $1, progress = 0, samples = 0 \
     WHERE id = $2 AND state = 'leased' AND lease_token = $3 RETURNING campaign_id";

/// Requeues an expired lease at once: `$1` now, `$2` error, `$3` job.
pub(crate) const REQUEUE_EXPIRED: &str = "UPDATE jobs SET state = 'ready', lease_token = NULL, \
     run_after_ms = $1, error = $2 WHERE id = $3";

//! [`SqlStore`]: the [`JobStore`] over a sqlx database, written once for both backends. The
//! statements are the named constants of [`super::sql`] and, where the dialects differ, the
//! [`Dialect`] constants of `sqlite.rs` and `postgres.rs`.
//!
//! Transactions: campaign creation, a lease batch, a heartbeat batch, a completion batch, a
//! failure, the reaper pass, and a cancel are each one transaction. A completion with outputs
//! runs in a savepoint so that an artifact-key conflict undoes only that completion. Lease,
//! heartbeat and completion batches cost one statement per stage, one per heartbeat batch
//! (and one per lease it did not renew) and one per batch of completions without outputs
//! (each statement is a round trip to the database).

mod steps;

use super::sql;
use super::*;
use crate::bounded::FifoMap;
use pushgen_proto::v1;
use sqlx::{
    ColumnIndex, Database, Decode, Encode, Executor, IntoArguments, Pool, QueryBuilder, Row, Type,
};
use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};
use steps::round_robin;

/// Most campaigns a store remembers as running.
pub const MAX_KNOWN_RUNNING: usize = 4_096;

/// What differs between the databases the job store runs on.
pub trait Dialect: Database {
    /// The backend's name, as [`JobStore::backend`] gives it.
    const BACKEND: &'static str;
    /// Claims up to `$5` ready jobs of stage `$4` leasable at `$3` (now) in id order, each with
    /// a fresh random token, expiry `$1`, and its worker from the JSON array `$2` (row `k` in
    /// id order gets element `k`); returns the job columns, `lease_token`, `n_deps` and
    /// `n_published`.
    const CLAIM: &'static str;
    /// Completes the leased jobs of the JSON array `$2` of `{jid, tok, summ}` at `$1`, each
    /// only under its current token; returns `id, campaign_id, stage, started_ms,
    /// n_dependants` of those it completed.
    const COMPLETE_MANY: &'static str;
    /// Renews the leases of the JSON array `$2` of `{jid, tok, p, s}` (job, token, progress,
    /// samples) until `$1`, each only under its current token; returns `id, tok` of those
    /// it renewed.
    const RENEW_MANY: &'static str;
    /// `state, lease_token, attempt, campaign_id, stage, key` of job `$1`, locked until the
    /// transaction ends (a failure report).
    const LOCK_JOB: &'static str;
    /// `campaign_id` of job `$1` if it is leased under token `$2`, locked (a publish).
    const LOCK_LEASED_JOB: &'static str;
    /// `id, campaign_id, stage, key, worker_id, attempt` of the leases that expired before
    /// `$1`, by id, locked (rows another transaction holds are left to the next pass).
    const SELECT_EXPIRED: &'static str;
    /// What explains a statement's plan, put before [`Self::CLAIM`].
    const EXPLAIN: &'static str;
    /// The column of a plan row that describes it.
    const PLAN_COLUMN: &'static str;
    /// Rows a statement changed.
    fn rows_affected(result: &Self::QueryResult) -> u64;
}

/// A Rust type stored in columns of the schema: bound as a parameter and read back.
pub trait ColumnValue<DB: Database>:
    for<'q> Encode<'q, DB> + for<'r> Decode<'r, DB> + Type<DB>
{
}

impl<DB: Database, T> ColumnValue<DB> for T where
    T: for<'q> Encode<'q, DB> + for<'r> Decode<'r, DB> + Type<DB>
{
}

/// The job store on one sqlx database (`SqliteStore`, `PostgresStore`).
pub struct SqlStore<DB: Database> {
    write: Pool<DB>,
    read: Pool<DB>,
    /// Campaigns known to be past `queued` (their lease needs no campaign update), at most
    /// [`MAX_KNOWN_RUNNING`]: one forgotten costs one more (idempotent) update.
    running: Arc<Mutex<FifoMap<String, ()>>>,
    /// Write transactions to run at once.
    parallel: usize,
}

impl<DB: Database> Clone for SqlStore<DB> {
    fn clone(&self) -> Self {
        Self {
            write: self.write.clone(),
            read: self.read.clone(),
            running: self.running.clone(),
            parallel: self.parallel,
        }
    }
}

impl<DB: Database> std::fmt::Debug for SqlStore<DB> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SqlStore")
            .field("backend", &DB::NAME)
            .field("write", &self.write)
            .field("read", &self.read)
            .field("parallel", &self.parallel)
            .finish_non_exhaustive()
    }
}

impl<DB: Database> SqlStore<DB> {
    /// A store that writes through `write` (`parallel` transactions at once) and reads
    /// through `read`.
    pub(super) fn new(write: Pool<DB>, read: Pool<DB>, parallel: usize) -> Self {
        Self {
            write,
            read,
            running: Arc::new(Mutex::new(FifoMap::new(MAX_KNOWN_RUNNING))),
            parallel,
        }
    }
}

// The where clause says what the code needs of a database: its connections execute queries,
// and the schema's column types bind and decode. (`steps.rs` repeats it.)
#[async_trait::async_trait]
impl<DB> JobStore for SqlStore<DB>
where
    DB: Dialect,
    for<'c> &'c mut DB::Connection: Executor<'c, Database = DB>,
    DB::Arguments: IntoArguments<DB>,
    &'static str: ColumnIndex<DB::Row>,
    for<'a> &'a str: Encode<'a, DB> + Type<DB>,
    i64: ColumnValue<DB>,
    f64: ColumnValue<DB>,
    bool: ColumnValue<DB>,
    String: ColumnValue<DB>,
    Vec<u8>: ColumnValue<DB>,
{
    fn backend(&self) -> &'static str {
        DB::BACKEND
    }

    fn parallel_batches(&self) -> usize {
        self.parallel
    }

    async fn create_campaign(&self, c: NewCampaign, now: i64) -> StoreResult<()> {
        let mut dependants = vec![0i64; c.jobs.len()];
        for (i, j) in c.jobs.iter().enumerate() {
            for &d in &j.deps {
                if d >= i {
                    return Err(StoreError::Corrupt(format!(
                        "job {i} ({}) depends on a later job {d}",
                        j.key
                    )));
                }
                dependants[d] += 1;
            }
        }
        let mut tx = self.write.begin().await?;
        sqlx::query(sql::INSERT_CAMPAIGN)
            .bind(c.id.as_str())
            .bind(c.name.as_str())
            .bind(&c.spec)
            .bind(c.jobs.len() as i64)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        let mut ids: HashMap<String, i64> = HashMap::with_capacity(c.jobs.len());
        let indexed: Vec<(usize, &NewJob)> = c.jobs.iter().enumerate().collect();
        for chunk in indexed.chunks(500) {
            let mut qb = QueryBuilder::<DB>::new(sql::INSERT_JOBS);
            qb.push_values(chunk.iter(), |mut b, (i, j)| {
                let deps = j.deps.len() as i64;
                b.push_bind(c.id.clone())
                    .push_bind(j.key.clone())
                    .push_bind(j.kind.clone())
                    .push_bind(j.stage.clone())
                    .push_bind(j.params.clone())
                    .push_bind(if deps == 0 { "ready" } else { "blocked" })
                    .push_bind(deps)
                    .push_bind(deps)
                    .push_bind(dependants[*i])
                    .push_bind(now)
                    .push_bind(c.spec_features as i64);
            });
            qb.push(sql::INSERT_JOBS_RETURNING);
            for r in qb.build().fetch_all(&mut *tx).await? {
                ids.insert(r.try_get("key")?, r.try_get("id")?);
            }
        }
        let id_of = |j: &NewJob| {
            ids.get(&j.key).copied().ok_or_else(|| {
                StoreError::Corrupt(format!("job {} got no id (duplicate key?)", j.key))
            })
        };
        let mut edges = Vec::new();
        for j in &c.jobs {
            let me = id_of(j)?;
            for &d in &j.deps {
                edges.push((id_of(&c.jobs[d])?, me));
            }
        }
        for chunk in edges.chunks(1000) {
            let mut qb = QueryBuilder::<DB>::new(sql::INSERT_JOB_DEPS);
            qb.push_values(chunk.iter(), |mut b, (dep, job)| {
                b.push_bind(*dep).push_bind(*job);
            });
            qb.build().execute(&mut *tx).await?;
        }
        tx.commit().await?;
        Ok(())
    }

    async fn get_campaign(&self, id: &str) -> StoreResult<Option<CampaignRow>> {
        let r = sqlx::query(sql::SELECT_CAMPAIGN)
            .bind(id)
            .fetch_optional(&self.read)
            .await?;
        r.as_ref().map(Self::campaign_from_row).transpose()
    }

    async fn list_campaigns(&self, limit: u32) -> StoreResult<Vec<CampaignRow>> {
        let rows = sqlx::query(sql::LIST_CAMPAIGNS)
            .bind(limit as i64)
            .fetch_all(&self.read)
            .await?;
        rows.iter().map(Self::campaign_from_row).collect()
    }

    async fn stage_counts(&self, campaign_id: &str) -> StoreResult<Vec<StageRow>> {
        let rows = sqlx::query(sql::STAGE_COUNTS)
            .bind(campaign_id)
            .fetch_all(&self.read)
            .await?;
        rows.iter().map(Self::stage_row).collect()
    }

    async fn stage_counts_of(
        &self,
        campaign_ids: &[String],
    ) -> StoreResult<HashMap<String, Vec<StageRow>>> {
        let mut out: HashMap<String, Vec<StageRow>> = HashMap::new();
        for chunk in campaign_ids.chunks(STAGE_COUNTS_PER_QUERY) {
            let mut qb = QueryBuilder::<DB>::new(sql::STAGE_COUNTS_OF_CAMPAIGNS);
            let mut ids = qb.separated(", ");
            for id in chunk {
                ids.push_bind(id.clone());
            }
            qb.push(sql::STAGE_COUNTS_OF_CAMPAIGNS_TAIL);
            for r in qb.build().fetch_all(&self.read).await? {
                out.entry(r.try_get("campaign_id")?)
                    .or_default()
                    .push(Self::stage_row(&r)?);
            }
        }
        Ok(out)
    }

    async fn list_jobs(
        &self,
        campaign_id: &str,
        state: Option<v1::JobState>,
    ) -> StoreResult<Vec<JobRow>> {
        let rows = match state {
            None => {
                sqlx::query(sql::LIST_JOBS)
                    .bind(campaign_id)
                    .fetch_all(&self.read)
                    .await?
            }
            Some(s) => {
                sqlx::query(sql::LIST_JOBS_IN_STATE)
                    .bind(campaign_id)
                    .bind(s.name())
                    .fetch_all(&self.read)
                    .await?
            }
        };
        let mut jobs = rows
            .iter()
            .map(Self::job_from_row)
            .collect::<StoreResult<Vec<_>>>()?;
        self.attach_deps(campaign_id, &mut jobs).await?;
        Ok(jobs)
    }

    async fn get_job(&self, job_id: i64) -> StoreResult<Option<JobRow>> {
        let r = sqlx::query(sql::SELECT_JOB)
            .bind(job_id)
            .fetch_optional(&self.read)
            .await?;
        let Some(r) = r else { return Ok(None) };
        let mut job = Self::job_from_row(&r)?;
        let deps = sqlx::query(sql::JOB_DEPS)
            .bind(job_id)
            .fetch_all(&self.read)
            .await?;
        job.depends_on = deps
            .iter()
            .map(|r| r.try_get("dep_id"))
            .collect::<Result<_, _>>()?;
        Ok(Some(job))
    }

    async fn lease(&self, requests: &[LeaseRequest], now: i64) -> StoreResult<Vec<Vec<Lease>>> {
        // One claim statement per stage for the whole batch: the rows go round-robin to the
        // requests that lease that stage and still have room.
        let mut tx = self.write.begin().await?;
        let mut out: Vec<Vec<Lease>> = requests.iter().map(|_| Vec::new()).collect();
        let mut stages: Vec<&String> = Vec::new();
        for r in requests {
            for c in &r.stages {
                if !stages.contains(&c) {
                    stages.push(c);
                }
            }
        }
        let ttl = requests.iter().map(|r| r.ttl_ms).max().unwrap_or(0);
        let mut campaigns: Vec<String> = Vec::new();
        for stage in stages {
            let room: Vec<i64> = requests
                .iter()
                .zip(&out)
                .map(|(r, got)| r.max as i64 - got.len() as i64)
                .collect();
            let takers: Vec<usize> = (0..requests.len())
                .filter(|&i| requests[i].stages.contains(stage) && room[i] > 0)
                .collect();
            // One claim per set of declared spec features among them (one set, where every
            // worker runs the same version): each claims only jobs that set covers.
            let mut masks: Vec<u64> = takers.iter().map(|&i| requests[i].spec_features).collect();
            masks.sort_unstable();
            masks.dedup();
            for mask in masks {
                let takers: Vec<usize> = takers
                    .iter()
                    .copied()
                    .filter(|&i| requests[i].spec_features == mask)
                    .collect();
                let want: i64 = takers.iter().map(|&i| room[i]).sum();
                if want <= 0 {
                    continue;
                }
                let owners = round_robin(&takers, &room, want);
                for (owner, lease) in
                    Self::claim(&mut tx, requests, &owners, stage, mask, now + ttl, now).await?
                {
                    if !campaigns.contains(&lease.job.campaign_id) {
                        campaigns.push(lease.job.campaign_id.clone());
                    }
                    out[owner].push(lease);
                }
            }
        }
        campaigns.retain(|c| !self.running().contains_key(c));
        for c in &campaigns {
            sqlx::query(sql::MARK_CAMPAIGN_RUNNING)
                .bind(now)
                .bind(c.as_str())
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        let mut running = self.running();
        for c in campaigns {
            running.insert(c, ());
        }
        Ok(out)
    }

    async fn heartbeat(
        &self,
        beats: &[Beat],
        ttl_ms: i64,
        now: i64,
    ) -> StoreResult<Vec<LostLease>> {
        let mut tx = self.write.begin().await?;
        // One statement for the whole batch; the rare beats it did not renew are looked at
        // one by one to say why.
        let json = serde_json::Value::Array(
            beats
                .iter()
                .map(|b| {
                    serde_json::json!({
                        "jid": b.job_id,
                        "tok": b.token,
                        "p": b.progress.clamp(0.0, 1.0),
                        "s": b.samples,
                    })
                })
                .collect(),
        )
        .to_string();
        let renewed: HashSet<(i64, String)> = sqlx::query(DB::RENEW_MANY)
            .bind(now + ttl_ms)
            .bind(json)
            .fetch_all(&mut *tx)
            .await?
            .iter()
            .map(|r| Ok((r.try_get("id")?, r.try_get("tok")?)))
            .collect::<StoreResult<_>>()?;
        let mut lost = Vec::new();
        for b in beats {
            if renewed.contains(&(b.job_id, b.token.clone())) {
                continue;
            }
            let r = sqlx::query(sql::SELECT_JOB_STATE)
                .bind(b.job_id)
                .fetch_optional(&mut *tx)
                .await?;
            let reason = match r {
                None => v1::LeaseLoss::UnknownJob,
                Some(r) => match parse_job_state(&r.try_get::<String, _>("state")?)? {
                    v1::JobState::Cancelled => v1::LeaseLoss::Cancelled,
                    v1::JobState::Succeeded | v1::JobState::Failed => v1::LeaseLoss::Finished,
                    _ => v1::LeaseLoss::Expired,
                },
            };
            lost.push(LostLease {
                job_id: b.job_id,
                token: b.token.clone(),
                reason,
            });
        }
        tx.commit().await?;
        Ok(lost)
    }

    async fn complete(
        &self,
        batch: &[Completion],
        now: i64,
    ) -> StoreResult<Vec<StoreResult<Completed>>> {
        let mut tx = self.write.begin().await?;
        let mut slots: Vec<Option<StoreResult<Completed>>> = batch.iter().map(|_| None).collect();
        // Completions without outputs (most of them by count) in one statement.
        let (fast, with_outputs): (Vec<usize>, Vec<usize>) =
            (0..batch.len()).partition(|&i| batch[i].outputs.is_empty());
        if !fast.is_empty() {
            let fast_batch: Vec<&Completion> = fast.iter().map(|&i| &batch[i]).collect();
            let results = Self::complete_without_outputs(&mut tx, &fast_batch, now).await?;
            for (&i, r) in fast.iter().zip(results) {
                slots[i] = Some(r);
            }
        }
        for i in with_outputs {
            // A savepoint: an artifact conflict undoes only this completion.
            let mut sp = sqlx::Acquire::begin(&mut tx).await?;
            let r = Self::complete_one(&mut sp, &batch[i], now).await?;
            if r.is_ok() {
                sp.commit().await?;
            } else {
                sp.rollback().await?;
            }
            slots[i] = Some(r);
        }
        let mut out: Vec<StoreResult<Completed>> = slots
            .into_iter()
            .map(|s| s.unwrap_or_else(|| Err(StoreError::Corrupt("lost completion".into()))))
            .collect();
        // One campaign update per campaign in the batch (a hot row under load).
        let mut done: Vec<(String, i64)> = Vec::new();
        for c in out.iter().flatten() {
            match done.iter_mut().find(|(id, _)| *id == c.campaign_id) {
                Some((_, n)) => *n += 1,
                None => done.push((c.campaign_id.clone(), 1)),
            }
        }
        let mut succeeded = Vec::new();
        for (id, n) in &done {
            let r = sqlx::query(sql::COUNT_DOWN_CAMPAIGN)
                .bind(*n)
                .bind(now)
                .bind(id.as_str())
                .fetch_one(&mut *tx)
                .await?;
            if r.try_get::<String, _>("state")? == "succeeded" {
                succeeded.push(id.clone());
            }
        }
        tx.commit().await?;
        for c in out.iter_mut().flatten() {
            c.campaign_succeeded = succeeded.contains(&c.campaign_id);
        }
        Ok(out)
    }

    async fn fail(
        &self,
        job_id: i64,
        token: &str,
        error: &str,
        retryable: bool,
        retry: &RetryPolicy,
        now: i64,
    ) -> StoreResult<Failed> {
        let mut tx = self.write.begin().await?;
        let r = sqlx::query(DB::LOCK_JOB)
            .bind(job_id)
            .fetch_optional(&mut *tx)
            .await?;
        let Some(r) = r else {
            return Err(StoreError::NotFound(format!("no job {job_id}")));
        };
        let state: String = r.try_get("state")?;
        let current: Option<String> = r.try_get("lease_token")?;
        if state != "leased" || current.as_deref() != Some(token) {
            return Err(Self::fence(&mut tx, job_id, token).await);
        }
        let attempt = r.try_get::<i64, _>("attempt")? as u32;
        let campaign_id: String = r.try_get("campaign_id")?;
        let key: String = r.try_get("key")?;
        let mut f = Failed {
            campaign_id: campaign_id.clone(),
            stage: r.try_get("stage")?,
            will_retry: retryable && attempt < retry.max_attempts,
            retry_at_ms: 0,
            campaign_failed: false,
        };
        if f.will_retry {
            f.retry_at_ms = now + retry.backoff_ms(attempt);
            sqlx::query(sql::REQUEUE_AFTER_BACKOFF)
                .bind(f.retry_at_ms)
                .bind(format!("attempt {attempt} failed: {error}"))
                .bind(job_id)
                .execute(&mut *tx)
                .await?;
        } else {
            let why = if retryable {
                format!(
                    "attempt {attempt} of {} failed: {error}",
                    retry.max_attempts
                )
            } else {
                format!("attempt {attempt} failed (not retryable): {error}")
            };
            let campaign_error = format!("job {job_id} ({key}) failed: {why}");
            f.campaign_failed =
                Self::fail_for_good(&mut tx, job_id, &campaign_id, &why, &campaign_error, now)
                    .await?;
        }
        tx.commit().await?;
        Ok(f)
    }

    async fn release(&self, job_id: i64, token: &str, now: i64) -> StoreResult<String> {
        let mut tx = self.write.begin().await?;
        let r = sqlx::query(sql::RELEASE_LEASE)
            .bind(now)
            .bind(job_id)
            .bind(token)
            .fetch_optional(&mut *tx)
            .await?;
        let Some(r) = r else {
            return Err(Self::fence(&mut tx, job_id, token).await);
        };
        let id: String = r.try_get("campaign_id")?;
        tx.commit().await?;
        Ok(id)
    }

    async fn publish(
        &self,
        job_id: i64,
        token: &str,
        a: &v1::ArtifactRef,
        now: i64,
    ) -> StoreResult<String> {
        let mut tx = self.write.begin().await?;
        let r = sqlx::query(DB::LOCK_LEASED_JOB)
            .bind(job_id)
            .bind(token)
            .fetch_optional(&mut *tx)
            .await?;
        let Some(r) = r else {
            return Err(Self::fence(&mut tx, job_id, token).await);
        };
        let campaign_id: String = r.try_get("campaign_id")?;
        Self::put_artifact(&mut tx, &campaign_id, job_id, a, true, now).await?;
        sqlx::query(sql::COUNT_PUBLISHED)
            .bind(job_id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(campaign_id)
    }

    async fn reap_expired(&self, retry: &RetryPolicy, now: i64) -> StoreResult<Vec<Expired>> {
        let mut tx = self.write.begin().await?;
        let rows = sqlx::query(DB::SELECT_EXPIRED)
            .bind(now)
            .fetch_all(&mut *tx)
            .await?;
        let mut out = Vec::with_capacity(rows.len());
        for r in rows {
            let job_id: i64 = r.try_get("id")?;
            let campaign_id: String = r.try_get("campaign_id")?;
            let key: String = r.try_get("key")?;
            let worker_id: String = r.try_get("worker_id")?;
            let attempt = r.try_get::<i64, _>("attempt")? as u32;
            let why = format!(
                "attempt {attempt} of {}: the lease of worker {worker_id} expired \
                 (no heartbeat)",
                retry.max_attempts
            );
            let requeued = attempt < retry.max_attempts;
            if requeued {
                sqlx::query(sql::REQUEUE_EXPIRED)
                    .bind(now)
                    .bind(why.as_str())
                    .bind(job_id)
                    .execute(&mut *tx)
                    .await?;
            } else {
                let campaign_error = format!("job {job_id} ({key}) failed: {why}");
                Self::fail_for_good(&mut tx, job_id, &campaign_id, &why, &campaign_error, now)
                    .await?;
            }
            out.push(Expired {
                job_id,
                campaign_id,
                stage: r.try_get("stage")?,
                worker_id,
                requeued,
            });
        }
        tx.commit().await?;
        Ok(out)
    }

    async fn cancel_campaign(&self, id: &str, now: i64) -> StoreResult<Cancelled> {
        let mut tx = self.write.begin().await?;
        let cancelled = sqlx::query(sql::CANCEL_CAMPAIGN)
            .bind(now)
            .bind(id)
            .execute(&mut *tx)
            .await?;
        let mut jobs_cancelled = 0;
        if DB::rows_affected(&cancelled) > 0 {
            let jobs = sqlx::query(sql::CANCEL_UNFINISHED_JOBS)
                .bind(now)
                .bind(id)
                .execute(&mut *tx)
                .await?;
            jobs_cancelled = DB::rows_affected(&jobs) as u32;
        }
        let r = sqlx::query(sql::SELECT_CAMPAIGN_STATE)
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
        let Some(r) = r else {
            return Err(StoreError::NotFound(format!("no campaign {id}")));
        };
        let state = parse_campaign_state(&r.try_get::<String, _>("state")?)?;
        tx.commit().await?;
        Ok(Cancelled {
            state,
            jobs_cancelled,
        })
    }

    async fn list_artifacts(
        &self,
        campaign_id: &str,
        after_id: i64,
    ) -> StoreResult<Vec<ArtifactRow>> {
        let rows = sqlx::query(sql::LIST_ARTIFACTS)
            .bind(campaign_id)
            .bind(after_id)
            .fetch_all(&self.read)
            .await?;
        rows.iter()
            .map(|r| {
                Ok(ArtifactRow {
                    id: r.try_get("id")?,
                    campaign_id: r.try_get("campaign_id")?,
                    job_id: r.try_get("job_id")?,
                    stage: r.try_get("stage")?,
                    job_succeeded: r.try_get::<String, _>("job_state")? == "succeeded",
                    published: r.try_get("published")?,
                    artifact: Self::artifact_from_row(r)?,
                    created_ms: r.try_get("created_ms")?,
                })
            })
            .collect()
    }

    async fn job_counts(&self) -> StoreResult<Vec<StageCount>> {
        let rows = sqlx::query(sql::JOB_COUNTS).fetch_all(&self.read).await?;
        rows.iter()
            .map(|r| {
                Ok(StageCount {
                    kind: r.try_get("kind")?,
                    stage: r.try_get("stage")?,
                    state: parse_job_state(&r.try_get::<String, _>("state")?)?,
                    count: r.try_get("n")?,
                })
            })
            .collect()
    }

    async fn explain(&self, statement: HotStatement) -> StoreResult<String> {
        // Each statement with the parameters of a small batch (EXPLAIN runs nothing).
        let sql = match statement {
            HotStatement::Claim => DB::CLAIM,
            HotStatement::Renew => DB::RENEW_MANY,
            HotStatement::Complete => DB::COMPLETE_MANY,
        };
        let explain = format!("{} {sql}", DB::EXPLAIN);
        let query = sqlx::query(sqlx::AssertSqlSafe(explain)).bind(0i64);
        let query = match statement {
            // A 16-job `noop` lease by a worker that declares every spec feature.
            HotStatement::Claim => query
                .bind("[]")
                .bind(0i64)
                .bind("noop")
                .bind(16i64)
                .bind(pushgen_proto::feature_mask(&pushgen_proto::SPEC_FEATURES) as i64),
            HotStatement::Renew => query.bind(r#"[{"jid":1,"tok":"t","p":0.5,"s":0}]"#),
            HotStatement::Complete => query.bind(r#"[{"jid":1,"tok":"t","summ":""}]"#),
        };
        let rows = query.fetch_all(&self.read).await?;
        let lines = rows
            .iter()
            .map(|r| r.try_get::<String, _>(DB::PLAN_COLUMN))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(lines.join("\n"))
    }
}

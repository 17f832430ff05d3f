//! The PostgreSQL backend. The claim query takes rows with `FOR UPDATE SKIP LOCKED` from the
//! partial index `jobs_ready (stage, id) WHERE state = 'ready'`, so concurrent lease batches
//! never wait on each other and finished rows never enter the index (the conformance case
//! `claim_query_uses_the_ready_index` pins the plan).

use super::StoreError;
use super::sql::job_columns;
use super::sql_store::{Dialect, SqlStore};
use sqlx::Postgres;
use sqlx::postgres::{PgPoolOptions, PgQueryResult};
use std::time::Duration;

/// Longest a store call waits for a connection. It bounds what a call meets while the
/// database is down or restarting (sqlx keeps trying to connect until then, so a short outage
/// costs only a delay): then the call fails, and the RPC is answered `UNAVAILABLE`. Under load
/// the wait for a free connection of the pool is far shorter (BENCHMARKS.md, "Load").
pub const ACQUIRE_TIMEOUT: Duration = Duration::from_secs(5);

/// The PostgreSQL job store.
pub type PostgresStore = SqlStore<Postgres>;

/// The claim statement (PostgreSQL): a fresh random token per row, skipping locked rows.
const CLAIM: &str = concat!(
    "UPDATE jobs SET state = 'leased', attempt = attempt + 1, \
     lease_token = replace(gen_random_uuid()::text, '-', ''), lease_expires_ms = $1, \
     worker_id = ($2::json) ->> (p.rn - 1)::int, started_ms = $3, progress = 0, samples = 0 \
     FROM (SELECT pid, row_number() OVER (ORDER BY pid) AS rn FROM \
           (SELECT id AS pid FROM jobs WHERE state = 'ready' AND stage = $4 \
            AND run_after_ms <= $3 AND (spec_features & ~CAST($6 AS BIGINT)) = 0 \
            ORDER BY id LIMIT $5 FOR UPDATE SKIP LOCKED) s) AS p \
     WHERE jobs.id = p.pid \
     RETURNING ",
    job_columns!(),
    ", lease_token, n_deps, n_published"
);

/// The ids of the JSON batch `$2`, as an array. The batch statements restrict `jobs` by
/// `id = ANY (...)` besides joining on it: the planner cannot know how long the batch is
/// (it assumes 100 rows for a JSON array) and, with few leased rows, chose to hash-join every
/// leased row instead of looking the batch's rows up by id; the array condition makes the
/// primary-key lookup the only sensible access path (conformance case
/// `renewals_and_completions_look_jobs_up_by_id`).
macro_rules! batch_ids {
    () => {
        "jobs.id = ANY (ARRAY(SELECT (e ->> 'jid')::bigint FROM json_array_elements($2::json) e))"
    };
}

/// Completes the jobs of a JSON array of `{jid, tok, summ, cpu}` (PostgreSQL:
/// `json_to_recordset`).
const COMPLETE_MANY: &str = concat!(
    "UPDATE jobs SET state = 'succeeded', finished_ms = $1, \
     summary_json = v.summ, progress = 1.0, samples = 0, error = '', cpu_ms = v.cpu \
     FROM json_to_recordset($2::json) AS v(jid BIGINT, tok TEXT, summ TEXT, cpu BIGINT) \
     WHERE jobs.id = v.jid AND ",
    batch_ids!(),
    " AND jobs.state = 'leased' AND jobs.lease_token = v.tok \
     RETURNING id, campaign_id, stage, started_ms, n_dependants"
);

/// Renews the leases of a JSON array of `{jid, tok, p, s}` (PostgreSQL:
/// `json_to_recordset`).
const RENEW_MANY: &str = concat!(
    "UPDATE jobs SET lease_expires_ms = $1, progress = v.p, samples = v.s \
     FROM json_to_recordset($2::json) AS v(jid BIGINT, tok TEXT, p DOUBLE PRECISION, s BIGINT) \
     WHERE jobs.id = v.jid AND ",
    batch_ids!(),
    " AND jobs.state = 'leased' AND jobs.lease_token = v.tok \
     RETURNING jobs.id AS id, jobs.lease_token AS tok"
);

impl Dialect for Postgres {
    const BACKEND: &'static str = "postgres";
    const CLAIM: &'static str = CLAIM;
    const COMPLETE_MANY: &'static str = COMPLETE_MANY;
    const RENEW_MANY: &'static str = RENEW_MANY;
    const LOCK_JOB: &'static str = "SELECT state, lease_token, attempt, campaign_id, stage, \
         key FROM jobs WHERE id = $1 FOR UPDATE";
    const LOCK_LEASED_JOB: &'static str = "SELECT campaign_id FROM jobs WHERE id = $1 \
         AND state = 'leased' AND lease_token = $2 FOR UPDATE";
    const SELECT_EXPIRED: &'static str = "SELECT id, campaign_id, stage, key, worker_id, \
         attempt FROM jobs WHERE state = 'leased' AND lease_expires_ms < $1 ORDER BY id \
         FOR UPDATE SKIP LOCKED";
    const EXPLAIN: &'static str = "EXPLAIN";
    const PLAN_COLUMN: &'static str = "QUERY PLAN";

    fn rows_affected(result: &PgQueryResult) -> u64 {
        result.rows_affected()
    }
}

impl SqlStore<Postgres> {
    /// Connects to `postgres://...` and runs the migrations.
    pub async fn open(url: &str) -> Result<Self, StoreError> {
        let write = PgPoolOptions::new()
            .max_connections(16)
            .acquire_timeout(ACQUIRE_TIMEOUT)
            .connect(url)
            .await?;
        sqlx::migrate!("./migrations/postgres").run(&write).await?;
        Ok(Self::new(write.clone(), write, 4))
    }
}

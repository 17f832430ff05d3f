//! The SQLite backend: the embedded default, one database file in WAL mode with
//! `synchronous = NORMAL`. One writer connection (SQLite has one writer anyway, and a single
//! connection never meets `SQLITE_BUSY`), a small pool of readers beside it.
//!
//! The claim statement updates the rows of `SELECT id FROM jobs WHERE state = 'ready' AND
//! stage = $4 AND run_after_ms <= $3 ORDER BY id LIMIT $5`; its `state = 'ready'` term matches
//! the partial index `jobs_ready (stage, id) WHERE state = 'ready'` literally, which is what
//! SQLite needs to use a partial index, and the planner then searches it instead of scanning
//! the table (the conformance case `claim_query_uses_the_ready_index` pins the plan). One
//! statement claims the rows of a whole lease batch and writes each row's worker from a JSON
//! array; completions without outputs and lease renewals are likewise one statement each over
//! `json_each`.

use super::StoreError;
use super::sql::job_columns;
use super::sql_store::{Dialect, SqlStore};
use sqlx::Sqlite;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteQueryResult,
    SqliteSynchronous,
};
use std::str::FromStr;
use std::time::Duration;

/// The SQLite job store.
pub type SqliteStore = SqlStore<Sqlite>;

/// The claim statement (SQLite): a fresh random token per row.
const CLAIM: &str = concat!(
    "UPDATE jobs SET state = 'leased', attempt = attempt + 1, \
     lease_token = lower(hex(randomblob(16))), lease_expires_ms = $1, \
     worker_id = json_extract($2, '$[' || (p.rn - 1) || ']'), \
     started_ms = $3, progress = 0, samples = 0 \
     FROM (SELECT pid, row_number() OVER (ORDER BY pid) AS rn FROM \
           (SELECT id AS pid FROM jobs WHERE state = 'ready' AND stage = $4 \
            AND run_after_ms <= $3 AND (spec_features & ~CAST($6 AS BIGINT)) = 0 \
            ORDER BY id LIMIT $5)) AS p \
     WHERE jobs.id = p.pid \
     RETURNING ",
    job_columns!(),
    ", lease_token, n_deps, n_published"
);

/// The batch statements restrict `jobs` to the ids of the JSON batch `$2` besides joining on
/// them, and write the state test as `+jobs.state` (SQLite's way of saying "not through an
/// index"), so that SQLite looks each job up by rowid instead of scanning the `jobs_leased`
/// index against the batch (conformance case `renewals_and_completions_look_jobs_up_by_id`).
macro_rules! batch_ids {
    () => {
        "jobs.id IN (SELECT value ->> 'jid' FROM json_each($2))"
    };
}

/// Completes the jobs of a JSON array of `{jid, tok, summ, cpu}` (SQLite: `json_each`).
const COMPLETE_MANY: &str = concat!(
    "UPDATE jobs SET state = 'succeeded', finished_ms = $1, \
     summary_json = v.summ, progress = 1.0, samples = 0, error = '', cpu_ms = v.cpu \
     FROM (SELECT value ->> 'jid' AS jid, value ->> 'tok' AS tok, value ->> 'summ' AS summ, \
           value ->> 'cpu' AS cpu FROM json_each($2)) AS v \
     WHERE jobs.id = v.jid AND ",
    batch_ids!(),
    " AND +jobs.state = 'leased' AND jobs.lease_token = v.tok \
     RETURNING id, campaign_id, stage, started_ms, n_dependants"
);

/// Renews the leases of a JSON array of `{jid, tok, p, s}` (SQLite: `json_each`).
const RENEW_MANY: &str = concat!(
    "UPDATE jobs SET lease_expires_ms = $1, progress = v.p, samples = v.s \
     FROM (SELECT value ->> 'jid' AS jid, value ->> 'tok' AS tok, value ->> 'p' AS p, \
           value ->> 's' AS s FROM json_each($2)) AS v \
     WHERE jobs.id = v.jid AND ",
    batch_ids!(),
    " AND +jobs.state = 'leased' AND jobs.lease_token = v.tok \
     RETURNING id, lease_token AS tok"
);

impl Dialect for Sqlite {
    const BACKEND: &'static str = "sqlite";
    const CLAIM: &'static str = CLAIM;
    const COMPLETE_MANY: &'static str = COMPLETE_MANY;
    const RENEW_MANY: &'static str = RENEW_MANY;
    // The single writer connection serialises write transactions: no row locks needed.
    const LOCK_JOB: &'static str =
        "SELECT state, lease_token, attempt, campaign_id, stage, key FROM jobs WHERE id = $1";
    const LOCK_LEASED_JOB: &'static str = "SELECT campaign_id FROM jobs WHERE id = $1 \
         AND state = 'leased' AND lease_token = $2";
    const SELECT_EXPIRED: &'static str = "SELECT id, campaign_id, stage, key, worker_id, \
         attempt FROM jobs WHERE state = 'leased' AND lease_expires_ms < $1 ORDER BY id";
    const EXPLAIN: &'static str = "EXPLAIN QUERY PLAN";
    const PLAN_COLUMN: &'static str = "detail";

    fn rows_affected(result: &SqliteQueryResult) -> u64 {
        result.rows_affected()
    }
}

impl SqlStore<Sqlite> {
    /// Opens `sqlite://FILE` (created if missing) and runs the migrations.
    pub async fn open(url: &str) -> Result<Self, StoreError> {
        let opts = SqliteConnectOptions::from_str(url)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true)
            .pragma("temp_store", "memory")
            .pragma("cache_size", "-65536");
        let write = SqlitePoolOptions::new()
            .max_connections(1)
            .min_connections(1)
            .connect_with(opts.clone())
            .await?;
        sqlx::migrate!("./migrations/sqlite").run(&write).await?;
        let read = SqlitePoolOptions::new()
            .max_connections(4)
            .connect_with(opts)
            .await?;
        Ok(Self::new(write, read, 1))
    }
}

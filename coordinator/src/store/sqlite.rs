//! The SQLite backend: the embedded default, one database file in WAL mode with
//! `synchronous = NORMAL`. One writer connection (SQLite has one writer anyway, and a single
//! connection never meets `SQLITE_BUSY`), a small pool of readers beside it.
//!
//! The claim statement updates the rows of `SELECT id FROM jobs WHERE state = 'ready' AND
//! class = ? AND run_after_ms <= ? ORDER BY id LIMIT ?`; its `state = 'ready'` term matches
//! the partial index `jobs_ready (class, id) WHERE state = 'ready'` literally, which is what
//! SQLite needs to use a partial index, and the planner then searches it instead of scanning
//! the table (see [`SqliteStore::explain_claim_plan`] and the test that pins it). One
//! statement claims the rows of a whole lease batch and writes each row's worker from a JSON
//! array; completions without outputs are likewise one statement over `json_each`.

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{Pool, Sqlite};
use std::str::FromStr;
use std::time::Duration;

/// The SQLite job store.
#[derive(Debug, Clone)]
pub struct SqliteStore {
    write: Pool<Sqlite>,
    read: Pool<Sqlite>,
    running: std::sync::Arc<std::sync::Mutex<std::collections::HashSet<String>>>,
    parallel: usize,
}

fn same(sql: &'static str) -> &'static str {
    sql
}

/// The claim statement (SQLite): a fresh random token per row.
const CLAIM: &str = concat!(
    "UPDATE jobs SET state = 'leased', attempt = attempt + 1, \
     lease_token = lower(hex(randomblob(16))), lease_expires_ms = ?1, \
     worker_id = json_extract(?2, '$[' || (p.rn - 1) || ']'), \
     started_ms = ?3, progress = 0, samples = 0 \
     FROM (SELECT pid, row_number() OVER (ORDER BY pid) AS rn FROM \
           (SELECT id AS pid FROM jobs WHERE state = 'ready' AND class = ?4 \
            AND run_after_ms <= ?3 ORDER BY id LIMIT ?5)) AS p \
     WHERE jobs.id = p.pid \
     RETURNING ",
    crate::store::backend::job_cols!(),
    ", lease_token, n_deps, n_published"
);

/// Completes the jobs of a JSON array of `{jid, tok, summ}` (SQLite: `json_each`).
const COMPLETE_MANY: &str = "UPDATE jobs SET state = 'succeeded', finished_ms = ?1, \
     summary_json = v.summ, progress = 1.0, samples = 0, error = '' \
     FROM (SELECT value ->> 'jid' AS jid, value ->> 'tok' AS tok, value ->> 'summ' AS summ \
           FROM json_each(?2)) AS v \
     WHERE jobs.id = v.jid AND jobs.state = 'leased' AND jobs.lease_token = v.tok \
     RETURNING id, campaign_id, class, started_ms, n_dependants";

impl SqliteStore {
    /// Opens `sqlite://FILE` (created if missing) and runs the migrations.
    pub async fn open(url: &str) -> Result<Self, crate::store::StoreError> {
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
        Ok(Self {
            write,
            read,
            running: Default::default(),
            parallel: 1,
        })
    }

    /// `EXPLAIN QUERY PLAN` of the claim statement, one line per plan row.
    pub async fn explain_claim_plan(&self) -> Result<String, crate::store::StoreError> {
        use sqlx::Row;
        let sql: &'static str = const_format_explain();
        let rows = sqlx::query(sql)
            .bind(0i64)
            .bind("[]")
            .bind(0i64)
            .bind("noop")
            .bind(16i64)
            .fetch_all(&self.read)
            .await?;
        let mut out = Vec::new();
        for r in rows {
            out.push(r.try_get::<String, _>("detail")?);
        }
        Ok(out.join("\n"))
    }
}

fn const_format_explain() -> &'static str {
    static SQL: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    SQL.get_or_init(|| format!("EXPLAIN QUERY PLAN {CLAIM}"))
}

crate::store::backend::impl_job_store!(
    SqliteStore,
    Sqlite,
    "sqlite",
    same,
    CLAIM,
    COMPLETE_MANY,
    "",
    ""
);

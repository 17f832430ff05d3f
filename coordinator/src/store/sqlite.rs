//! The SQLite backend: the embedded default, one database file in WAL mode with
//! `synchronous = NORMAL`. One writer connection (SQLite has one writer anyway, and a single
//! connection never meets `SQLITE_BUSY`), a small pool of readers beside it.
//!
//! The claim query is `UPDATE ... WHERE id IN (SELECT id FROM jobs WHERE state = 'ready' AND
//! class = ? AND run_after_ms <= ? ORDER BY id LIMIT ?)`; its `state = 'ready'` term matches
//! the partial index `jobs_ready (class, id) WHERE state = 'ready'` literally, which is what
//! SQLite needs to use a partial index, and the planner then searches it instead of scanning
//! the table (see [`SqliteStore::explain_claim_plan`] and the test that pins it).

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{Pool, Sqlite};
use std::str::FromStr;
use std::time::Duration;

/// The SQLite job store.
#[derive(Debug, Clone)]
pub struct SqliteStore {
    write: Pool<Sqlite>,
    read: Pool<Sqlite>,
}

fn same(sql: &'static str) -> &'static str {
    sql
}

/// The claim statement (SQLite): a fresh random token per row.
const CLAIM: &str = concat!(
    "UPDATE jobs SET state = 'leased', attempt = attempt + 1, \
     lease_token = lower(hex(randomblob(16))), lease_expires_ms = ?1, worker_id = ?2, \
     started_ms = ?3, progress = 0, samples = 0 \
     WHERE id IN (SELECT id FROM jobs WHERE state = 'ready' AND class = ?4 \
     AND run_after_ms <= ?3 ORDER BY id LIMIT ?5) \
     RETURNING ",
    crate::store::backend::job_cols!(),
    ", lease_token, n_deps, n_published"
);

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
        Ok(Self { write, read })
    }

    /// `EXPLAIN QUERY PLAN` of the claim query's inner `SELECT`, one line per plan row.
    pub async fn explain_claim_plan(&self) -> Result<String, crate::store::StoreError> {
        use sqlx::Row;
        let rows = sqlx::query(
            "EXPLAIN QUERY PLAN SELECT id FROM jobs WHERE state = 'ready' AND class = ?1 \
             AND run_after_ms <= ?2 ORDER BY id LIMIT ?3",
        )
        .bind("noop")
        .bind(0i64)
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

crate::store::backend::impl_job_store!(SqliteStore, Sqlite, "sqlite", same, CLAIM, "", "");

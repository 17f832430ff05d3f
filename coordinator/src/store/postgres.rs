//! The PostgreSQL backend. The claim query takes rows with `FOR UPDATE SKIP LOCKED` from the
//! partial index `jobs_ready (class, id) WHERE state = 'ready'`, so concurrent lease batches
//! never wait on each other and finished rows never enter the index. Statements are written
//! with `?N` placeholders (shared with SQLite) and rewritten to `$N` once, at first use.

use sqlx::postgres::PgPoolOptions;
use sqlx::{Pool, Postgres};
use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

/// The PostgreSQL job store.
#[derive(Debug, Clone)]
pub struct PostgresStore {
    write: Pool<Postgres>,
    read: Pool<Postgres>,
    running: std::sync::Arc<std::sync::Mutex<std::collections::HashSet<String>>>,
    parallel: usize,
}

/// `?N` -> `$N`, cached (the result lives as long as the process, like the `&'static str`
/// it came from; there is a fixed, small set of statements).
fn dollar(sql: &'static str) -> &'static str {
    static CACHE: OnceLock<Mutex<HashMap<usize, &'static str>>> = OnceLock::new();
    let cache = CACHE.get_or_init(Default::default);
    let mut map = cache.lock().unwrap_or_else(|e| e.into_inner());
    map.entry(sql.as_ptr() as usize)
        .or_insert_with(|| Box::leak(to_dollar(sql).into_boxed_str()))
}

/// Rewrites `?N` placeholders outside string literals to `$N`.
fn to_dollar(sql: &str) -> String {
    let mut out = String::with_capacity(sql.len());
    let mut in_str = false;
    for ch in sql.chars() {
        match ch {
            '\'' => {
                in_str = !in_str;
                out.push(ch);
            }
            '?' if !in_str => out.push('$'),
            _ => out.push(ch),
        }
    }
    out
}

/// The claim statement (PostgreSQL): a fresh random token per row, skipping locked rows.
const CLAIM: &str = concat!(
    "UPDATE jobs SET state = 'leased', attempt = attempt + 1, \
     lease_token = replace(gen_random_uuid()::text, '-', ''), lease_expires_ms = ?1, \
     worker_id = (?2::json) ->> (p.rn - 1)::int, started_ms = ?3, progress = 0, samples = 0 \
     FROM (SELECT pid, row_number() OVER (ORDER BY pid) AS rn FROM \
           (SELECT id AS pid FROM jobs WHERE state = 'ready' AND class = ?4 \
            AND run_after_ms <= ?3 ORDER BY id LIMIT ?5 FOR UPDATE SKIP LOCKED) s) AS p \
     WHERE jobs.id = p.pid \
     RETURNING ",
    crate::store::backend::job_cols!(),
    ", lease_token, n_deps, n_published"
);

/// Completes the jobs of a JSON array of `{jid, tok, summ}` (PostgreSQL:
/// `json_to_recordset`).
const COMPLETE_MANY: &str = "UPDATE jobs SET state = 'succeeded', finished_ms = ?1, \
     summary_json = v.summ, progress = 1.0, samples = 0, error = '' \
     FROM json_to_recordset(?2::json) AS v(jid BIGINT, tok TEXT, summ TEXT) \
     WHERE jobs.id = v.jid AND jobs.state = 'leased' AND jobs.lease_token = v.tok \
     RETURNING id, campaign_id, class, started_ms, n_dependants";

impl PostgresStore {
    /// Connects to `postgres://...` and runs the migrations.
    pub async fn open(url: &str) -> Result<Self, crate::store::StoreError> {
        let write = PgPoolOptions::new()
            .max_connections(16)
            .acquire_timeout(Duration::from_secs(30))
            .connect(url)
            .await?;
        sqlx::migrate!("./migrations/postgres").run(&write).await?;
        Ok(Self {
            read: write.clone(),
            write,
            running: Default::default(),
            parallel: 4,
        })
    }

    /// `EXPLAIN` of the claim query's inner `SELECT`.
    pub async fn explain_claim_plan(&self) -> Result<String, crate::store::StoreError> {
        use sqlx::Row;
        let rows = sqlx::query(
            "EXPLAIN SELECT id FROM jobs WHERE state = 'ready' AND class = $1 \
             AND run_after_ms <= $2 ORDER BY id LIMIT $3 FOR UPDATE SKIP LOCKED",
        )
        .bind("noop")
        .bind(0i64)
        .bind(16i64)
        .fetch_all(&self.read)
        .await?;
        let mut out = Vec::new();
        for r in rows {
            out.push(r.try_get::<String, _>(0)?);
        }
        Ok(out.join("\n"))
    }
}

crate::store::backend::impl_job_store!(
    PostgresStore,
    Postgres,
    "postgres",
    dollar,
    CLAIM,
    COMPLETE_MANY,
    " FOR UPDATE",
    " FOR UPDATE SKIP LOCKED"
);

#[cfg(test)]
mod tests {
    use super::to_dollar;

    #[test]
    fn placeholders_are_rewritten_outside_literals() {
        assert_eq!(
            to_dollar("SELECT '?x' FROM t WHERE a = ?1 AND b = ?12"),
            "SELECT '?x' FROM t WHERE a = $1 AND b = $12"
        );
    }
}

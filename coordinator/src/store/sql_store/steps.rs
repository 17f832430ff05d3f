//! The steps that several [`JobStore`] methods of [`SqlStore`] share: decoding rows, and the
//! statements that run on a connection inside the caller's transaction (recording an
//! artifact, fencing, failing for good, unblocking dependants, completing, claiming).

use super::super::sql;
use super::super::*;
use super::{ColumnValue, Dialect, SqlStore};
use crate::bounded::FifoMap;
use pushgen_proto::v1;
use sqlx::{ColumnIndex, Encode, Executor, IntoArguments, Row, Type};
use std::collections::HashMap;

// The same where clause as the `JobStore` impl's: what the code needs of a database.
impl<DB> SqlStore<DB>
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
    pub(super) fn job_from_row(r: &DB::Row) -> StoreResult<JobRow> {
        Ok(JobRow {
            id: r.try_get("id")?,
            campaign_id: r.try_get("campaign_id")?,
            key: r.try_get("key")?,
            kind: r.try_get("kind")?,
            stage: r.try_get("stage")?,
            params: r.try_get("params")?,
            state: parse_job_state(&r.try_get::<String, _>("state")?)?,
            attempt: r.try_get::<i64, _>("attempt")? as u32,
            run_after_ms: r.try_get("run_after_ms")?,
            lease_expires_ms: r.try_get("lease_expires_ms")?,
            worker_id: r.try_get("worker_id")?,
            progress: r.try_get("progress")?,
            samples: r.try_get("samples")?,
            error: r.try_get("error")?,
            summary_json: r.try_get("summary_json")?,
            created_ms: r.try_get("created_ms")?,
            started_ms: r.try_get("started_ms")?,
            finished_ms: r.try_get("finished_ms")?,
            depends_on: Vec::new(),
        })
    }

    pub(super) fn campaign_from_row(r: &DB::Row) -> StoreResult<CampaignRow> {
        Ok(CampaignRow {
            id: r.try_get("id")?,
            name: r.try_get("name")?,
            spec: r.try_get("spec")?,
            state: parse_campaign_state(&r.try_get::<String, _>("state")?)?,
            error: r.try_get("error")?,
            jobs_total: r.try_get("jobs_total")?,
            jobs_left: r.try_get("jobs_left")?,
            created_ms: r.try_get("created_ms")?,
            updated_ms: r.try_get("updated_ms")?,
        })
    }

    /// A row of `sql::STAGE_COUNTS` (or `sql::STAGE_COUNTS_OF_CAMPAIGNS`).
    pub(super) fn stage_row(r: &DB::Row) -> StoreResult<StageRow> {
        Ok(StageRow {
            stage: r.try_get("stage")?,
            state: parse_job_state(&r.try_get::<String, _>("state")?)?,
            count: r.try_get("n")?,
            progress: r.try_get("p")?,
            samples: r.try_get("s")?,
            first_started_ms: r.try_get("t0")?,
            last_finished_ms: r.try_get("t1")?,
            job_ms: r.try_get("busy")?,
            cpu_ms: r.try_get("cpu")?,
        })
    }

    pub(super) fn artifact_from_row(r: &DB::Row) -> StoreResult<v1::ArtifactRef> {
        Ok(v1::ArtifactRef {
            key: r.try_get("key")?,
            kind: r.try_get("kind")?,
            size_bytes: r.try_get::<i64, _>("size_bytes")? as u64,
            records: r.try_get::<i64, _>("records")? as u64,
            sha256: r.try_get("sha256")?,
        })
    }

    pub(super) fn artifacts_from_rows(rows: &[DB::Row]) -> StoreResult<Vec<v1::ArtifactRef>> {
        rows.iter().map(Self::artifact_from_row).collect()
    }

    /// Inserts or rewrites an artifact of `job_id`; a key owned by another job conflicts.
    pub(super) async fn put_artifact(
        conn: &mut DB::Connection,
        campaign_id: &str,
        job_id: i64,
        a: &v1::ArtifactRef,
        published: bool,
        now: i64,
    ) -> StoreResult<()> {
        let prefix = pushgen_proto::campaign_prefix(campaign_id);
        if !a.key.starts_with(&prefix) {
            return Err(StoreError::Invalid(format!(
                "artifact key {:?} is outside its campaign: keys start with {prefix}",
                a.key
            )));
        }
        let result = sqlx::query(sql::PUT_ARTIFACT)
            .bind(campaign_id)
            .bind(job_id)
            .bind(a.key.as_str())
            .bind(a.kind.as_str())
            .bind(a.size_bytes as i64)
            .bind(a.records as i64)
            .bind(a.sha256.as_str())
            .bind(published)
            .bind(now)
            .execute(&mut *conn)
            .await?;
        if DB::rows_affected(&result) == 0 {
            return Err(StoreError::Conflict(format!(
                "artifact key {:?} already belongs to another job of campaign {campaign_id}",
                a.key
            )));
        }
        Ok(())
    }

    /// The fencing error for a report about `job_id` with `token`.
    pub(super) async fn fence(conn: &mut DB::Connection, job_id: i64, token: &str) -> StoreError {
        let row = sqlx::query(sql::SELECT_JOB_LEASE)
            .bind(job_id)
            .fetch_optional(&mut *conn)
            .await;
        match row {
            Err(e) => e.into(),
            Ok(None) => StoreError::NotFound(format!("no job {job_id}")),
            Ok(Some(r)) => {
                let state = r
                    .try_get::<String, _>("state")
                    .map_err(StoreError::from)
                    .and_then(|s| parse_job_state(&s));
                let state = match state {
                    Ok(s) => s,
                    Err(e) => return e,
                };
                let current: Option<String> = r.try_get("lease_token").unwrap_or(None);
                let attempt = r.try_get::<i64, _>("attempt").unwrap_or(0) as u32;
                fence_message(job_id, state, current.as_deref(), token, attempt)
            }
        }
    }

    /// Fails a job for good, fails its campaign with the error, cancels the rest; returns
    /// whether the campaign failed by it (it may have ended already).
    pub(super) async fn fail_for_good(
        conn: &mut DB::Connection,
        job_id: i64,
        campaign_id: &str,
        job_error: &str,
        campaign_error: &str,
        now: i64,
    ) -> StoreResult<bool> {
        sqlx::query(sql::FAIL_JOB)
            .bind(job_error)
            .bind(now)
            .bind(job_id)
            .execute(&mut *conn)
            .await?;
        let result = sqlx::query(sql::FAIL_CAMPAIGN)
            .bind(campaign_error)
            .bind(now)
            .bind(campaign_id)
            .execute(&mut *conn)
            .await?;
        sqlx::query(sql::CANCEL_UNFINISHED_JOBS)
            .bind(now)
            .bind(campaign_id)
            .execute(&mut *conn)
            .await?;
        Ok(DB::rows_affected(&result) > 0)
    }

    /// Counts down the dependants of a completed job; returns how many became ready.
    pub(super) async fn unblock(conn: &mut DB::Connection, job_id: i64) -> StoreResult<u32> {
        let rows = sqlx::query(sql::UNBLOCK_DEPENDANTS)
            .bind(job_id)
            .fetch_all(&mut *conn)
            .await?;
        let mut n = 0;
        for row in rows {
            if row.try_get::<String, _>("state")? == "ready" {
                n += 1;
            }
        }
        Ok(n)
    }

    /// The result of a completion whose job row said `started_ms` and `n_dependants`: its
    /// dependants counted down.
    pub(super) async fn completed(
        conn: &mut DB::Connection,
        job_id: i64,
        campaign_id: String,
        stage: String,
        started_ms: i64,
        n_dependants: i64,
        now: i64,
    ) -> StoreResult<Completed> {
        let unblocked = if n_dependants > 0 {
            Self::unblock(conn, job_id).await?
        } else {
            0
        };
        Ok(Completed {
            campaign_id,
            stage,
            unblocked,
            campaign_succeeded: false,
            duration_ms: now - started_ms,
        })
    }

    /// One completion on `conn`; `Ok(Err(_))` is a refusal (fenced, conflict, invalid key).
    pub(super) async fn complete_one(
        conn: &mut DB::Connection,
        c: &Completion,
        now: i64,
    ) -> StoreResult<StoreResult<Completed>> {
        let records: i64 = c.outputs.iter().map(|a| a.records as i64).sum();
        let r = sqlx::query(sql::COMPLETE_JOB)
            .bind(now)
            .bind(c.summary_json.as_str())
            .bind(records)
            .bind(c.job_id)
            .bind(c.token.as_str())
            .bind(c.cpu_ms)
            .fetch_optional(&mut *conn)
            .await?;
        let Some(r) = r else {
            return Ok(Err(Self::fence(conn, c.job_id, &c.token).await));
        };
        let campaign_id: String = r.try_get("campaign_id")?;
        for a in &c.outputs {
            match Self::put_artifact(conn, &campaign_id, c.job_id, a, false, now).await {
                Ok(()) => {}
                Err(e @ (StoreError::Conflict(_) | StoreError::Invalid(_))) => {
                    return Ok(Err(e));
                }
                Err(e) => return Err(e),
            }
        }
        let done = Self::completed(
            conn,
            c.job_id,
            campaign_id,
            r.try_get("stage")?,
            r.try_get("started_ms")?,
            r.try_get("n_dependants")?,
            now,
        )
        .await?;
        Ok(Ok(done))
    }

    /// Completes the completions without outputs in one statement ([`Dialect::COMPLETE_MANY`]);
    /// a fenced one gets its fencing error.
    pub(super) async fn complete_without_outputs(
        conn: &mut DB::Connection,
        batch: &[&Completion],
        now: i64,
    ) -> StoreResult<Vec<StoreResult<Completed>>> {
        let json = serde_json::Value::Array(
            batch
                .iter()
                .map(|c| {
                    serde_json::json!({
                        "jid": c.job_id,
                        "tok": c.token,
                        "summ": c.summary_json,
                        "cpu": c.cpu_ms,
                    })
                })
                .collect(),
        )
        .to_string();
        let rows = sqlx::query(DB::COMPLETE_MANY)
            .bind(now)
            .bind(json)
            .fetch_all(&mut *conn)
            .await?;
        let mut done: HashMap<i64, (String, String, i64, i64)> = HashMap::with_capacity(rows.len());
        for r in rows {
            done.insert(
                r.try_get("id")?,
                (
                    r.try_get("campaign_id")?,
                    r.try_get("stage")?,
                    r.try_get("started_ms")?,
                    r.try_get("n_dependants")?,
                ),
            );
        }
        let mut out = Vec::with_capacity(batch.len());
        for c in batch {
            out.push(match done.remove(&c.job_id) {
                Some((campaign_id, stage, started, n_dependants)) => Ok(Self::completed(
                    conn,
                    c.job_id,
                    campaign_id,
                    stage,
                    started,
                    n_dependants,
                    now,
                )
                .await?),
                None => Err(Self::fence(conn, c.job_id, &c.token).await),
            });
        }
        Ok(out)
    }

    /// Fills `depends_on` of a campaign's `jobs`.
    pub(super) async fn attach_deps(
        &self,
        campaign_id: &str,
        jobs: &mut [JobRow],
    ) -> StoreResult<()> {
        let rows = sqlx::query(sql::CAMPAIGN_DEPS)
            .bind(campaign_id)
            .fetch_all(&self.read)
            .await?;
        let mut by_job: HashMap<i64, Vec<i64>> = HashMap::new();
        for r in rows {
            by_job
                .entry(r.try_get("job_id")?)
                .or_default()
                .push(r.try_get("dep_id")?);
        }
        for j in jobs {
            j.depends_on = by_job.remove(&j.id).unwrap_or_default();
        }
        Ok(())
    }

    /// Claims up to `want` jobs of `stage` whose spec features `spec_features` covers, for
    /// `owners` (the request index of each row to come), and builds their leases with inputs
    /// and published artifacts.
    #[allow(clippy::too_many_arguments)]
    pub(super) async fn claim(
        conn: &mut DB::Connection,
        requests: &[LeaseRequest],
        owners: &[usize],
        stage: &str,
        spec_features: u64,
        expires_ms: i64,
        now: i64,
    ) -> StoreResult<Vec<(usize, Lease)>> {
        let workers = serde_json::Value::Array(
            owners
                .iter()
                .map(|&i| requests[i].worker_id.clone().into())
                .collect(),
        )
        .to_string();
        let rows = sqlx::query(DB::CLAIM)
            .bind(expires_ms)
            .bind(workers)
            .bind(now)
            .bind(stage)
            .bind(owners.len() as i64)
            .bind(spec_features as i64)
            .fetch_all(&mut *conn)
            .await?;
        // RETURNING gives no order: the worker of row k (in id order) is owners[k].
        let mut rows: Vec<_> = rows
            .iter()
            .map(|r| Ok((r.try_get::<i64, _>("id")?, r)))
            .collect::<StoreResult<_>>()?;
        rows.sort_by_key(|(id, _)| *id);
        let mut out = Vec::with_capacity(rows.len());
        for (k, (_, r)) in rows.into_iter().enumerate() {
            let job = Self::job_from_row(r)?;
            let token: String = r.try_get("lease_token")?;
            let n_deps: i64 = r.try_get("n_deps")?;
            let n_published: i64 = r.try_get("n_published")?;
            let inputs = if job.stage == "report" {
                sqlx::query(sql::REPORT_INPUTS)
                    .bind(job.campaign_id.as_str())
                    .fetch_all(&mut *conn)
                    .await?
            } else if n_deps > 0 {
                sqlx::query(sql::DEPENDENCY_OUTPUTS)
                    .bind(job.id)
                    .fetch_all(&mut *conn)
                    .await?
            } else {
                Vec::new()
            };
            let published = if n_published > 0 {
                sqlx::query(sql::PUBLISHED_BY_JOB)
                    .bind(job.id)
                    .fetch_all(&mut *conn)
                    .await?
            } else {
                Vec::new()
            };
            out.push((
                owners[k],
                Lease {
                    token,
                    inputs: Self::artifacts_from_rows(&inputs)?,
                    published: Self::artifacts_from_rows(&published)?,
                    job,
                },
            ));
        }
        Ok(out)
    }

    pub(super) fn running(&self) -> std::sync::MutexGuard<'_, FifoMap<String, ()>> {
        self.running.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// The owners of the rows a claim of `want` rows takes: round-robin over `takers` (request
/// indices), each up to its `room`.
pub(super) fn round_robin(takers: &[usize], room: &[i64], want: i64) -> Vec<usize> {
    let mut owners: Vec<usize> = Vec::with_capacity(want as usize);
    let mut left: Vec<i64> = takers.iter().map(|&i| room[i]).collect();
    while (owners.len() as i64) < want {
        for (t, &i) in takers.iter().enumerate() {
            if left[t] > 0 {
                left[t] -= 1;
                owners.push(i);
            }
        }
    }
    owners
}

#[cfg(test)]
mod tests {
    use super::round_robin;

    #[test]
    fn round_robin_deals_rows_in_turn_up_to_each_room() {
        // Requests 0 and 2 lease the stage, with room for 1 and 3 jobs.
        assert_eq!(round_robin(&[0, 2], &[1, 5, 3], 4), vec![0, 2, 2, 2]);
        assert_eq!(round_robin(&[0, 1], &[2, 2], 4), vec![0, 1, 0, 1]);
        assert_eq!(round_robin(&[1], &[0, 3], 3), vec![1, 1, 1]);
    }
}

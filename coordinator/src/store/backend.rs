//! The SQL of the job store, written once and expanded for each backend by
//! [`impl_job_store!`]: each expansion is concrete sqlx code for one database, so the two
//! backends run the same statements (placeholders `?N`; PostgreSQL's expansion rewrites them
//! to `$N`) and differ only where the dialects do: the claim query's token expression and
//! `FOR UPDATE SKIP LOCKED`, row locks, and `EXPLAIN`.
//!
//! Transactions: campaign creation, a lease batch, a completion batch, a failure, the reaper
//! pass, and a cancel are each one transaction. A completion with outputs runs in a savepoint
//! so that an artifact-key conflict undoes only that completion.

/// The job columns every job query selects, in [`row_to_job`]'s order.
macro_rules! job_cols {
    () => {
        "id, campaign_id, key, kind, class, params, state, attempt, run_after_ms, \
         lease_expires_ms, worker_id, progress, samples, error, summary_json, created_ms, \
         started_ms, finished_ms"
    };
}
pub(crate) use job_cols;

/// Expands the `JobStore` implementation for one backend.
///
/// - `$store`: the store type, with fields `write: Pool<$db>`, `read: Pool<$db>` and
///   `running: Arc<Mutex<HashSet<String>>>` (campaigns known to be past `queued`) and
///   `parallel: usize` (write transactions to run at once);
/// - `$db`: the sqlx database;
/// - `$q`: `fn(&'static str) -> &'static str`, the placeholder rewrite;
/// - `$claim`: the claim statement (`?1` expiry, `?2` a JSON array of the worker of each row to
///   come, in id order, `?3` now, `?4` class, `?5` limit);
/// - `$complete_many`: completes every job of a JSON array `?2` of `{jid, tok, summ}` at
///   `?1`, returning `id, campaign_id, class, started_ms, n_dependants` of those it completed;
/// - `$for_update`: the row-lock suffix of a `SELECT` (`""` for SQLite);
/// - `$skip_locked`: the suffix of the reaper's `SELECT` (`""` for SQLite).
macro_rules! impl_job_store {
    (
        $store:ty,
        $db:ty,
        $name:literal,
        $q:path,
        $claim:expr,
        $complete_many:expr,
        $for_update:literal,
        $skip_locked:literal
    ) => {
        use $crate::store::backend::job_cols;
        use $crate::store::*;
        use pushgen_proto::v1;
        use sqlx::Row;

        fn row_to_job(r: &<$db as sqlx::Database>::Row) -> StoreResult<JobRow> {
            Ok(JobRow {
                id: r.try_get("id")?,
                campaign_id: r.try_get("campaign_id")?,
                key: r.try_get("key")?,
                kind: r.try_get("kind")?,
                class: r.try_get("class")?,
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

        fn row_to_campaign(r: &<$db as sqlx::Database>::Row) -> StoreResult<CampaignRow> {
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

        fn row_to_artifact(r: &<$db as sqlx::Database>::Row) -> StoreResult<v1::ArtifactRef> {
            Ok(v1::ArtifactRef {
                key: r.try_get("key")?,
                kind: r.try_get("kind")?,
                size_bytes: r.try_get::<i64, _>("size_bytes")? as u64,
                records: r.try_get::<i64, _>("records")? as u64,
                sha256: r.try_get("sha256")?,
            })
        }

        type Tx<'a> = sqlx::Transaction<'a, $db>;
        type Conn = <$db as sqlx::Database>::Connection;

        /// Inserts or rewrites an artifact of `job_id`; a key owned by another job conflicts.
        async fn put_artifact(
            conn: &mut Conn,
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
            let n = sqlx::query($q(
                "INSERT INTO artifacts (campaign_id, job_id, key, kind, size_bytes, records, \
                 sha256, published, created_ms) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9) \
                 ON CONFLICT (campaign_id, key) DO UPDATE SET kind = excluded.kind, \
                 size_bytes = excluded.size_bytes, records = excluded.records, \
                 sha256 = excluded.sha256, published = excluded.published, \
                 created_ms = excluded.created_ms WHERE artifacts.job_id = excluded.job_id",
            ))
            .bind(campaign_id)
            .bind(job_id)
            .bind(&a.key)
            .bind(&a.kind)
            .bind(a.size_bytes as i64)
            .bind(a.records as i64)
            .bind(&a.sha256)
            .bind(published)
            .bind(now)
            .execute(&mut *conn)
            .await?
            .rows_affected();
            if n == 0 {
                return Err(StoreError::Conflict(format!(
                    "artifact key {:?} already belongs to another job of campaign {campaign_id}",
                    a.key
                )));
            }
            Ok(())
        }

        /// The fencing error for a report about `job_id` with `token`.
        async fn fence(conn: &mut Conn, job_id: i64, token: &str) -> StoreError {
            let row = sqlx::query($q(
                "SELECT state, lease_token, attempt FROM jobs WHERE id = ?1",
            ))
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

        /// Fails a job for good, fails its campaign with the error, cancels the rest.
        async fn fail_for_good(
            tx: &mut Tx<'_>,
            job_id: i64,
            campaign_id: &str,
            job_error: &str,
            campaign_error: &str,
            now: i64,
        ) -> StoreResult<bool> {
            sqlx::query($q(
                "UPDATE jobs SET state = 'failed', error = ?1, finished_ms = ?2, \
                 lease_token = NULL WHERE id = ?3",
            ))
            .bind(job_error)
            .bind(now)
            .bind(job_id)
            .execute(&mut **tx)
            .await?;
            let failed = sqlx::query($q(
                "UPDATE campaigns SET state = 'failed', error = ?1, updated_ms = ?2 \
                 WHERE id = ?3 AND state IN ('queued', 'running')",
            ))
            .bind(campaign_error)
            .bind(now)
            .bind(campaign_id)
            .execute(&mut **tx)
            .await?
            .rows_affected()
                > 0;
            sqlx::query($q(
                "UPDATE jobs SET state = 'cancelled', finished_ms = ?1 \
                 WHERE campaign_id = ?2 AND state IN ('blocked', 'ready', 'leased')",
            ))
            .bind(now)
            .bind(campaign_id)
            .execute(&mut **tx)
            .await?;
            Ok(failed)
        }

        /// Counts down the dependants of a completed job; returns how many became ready.
        async fn unblock(conn: &mut Conn, job_id: i64) -> StoreResult<u32> {
            let rows = sqlx::query($q(
                "UPDATE jobs SET deps_left = deps_left - 1, state = CASE \
                 WHEN deps_left = 1 THEN 'ready' ELSE state END \
                 WHERE state = 'blocked' AND id IN \
                 (SELECT job_id FROM job_deps WHERE dep_id = ?1) RETURNING state",
            ))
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

        /// One completion on `conn`; `Ok(Err(_))` is a refusal (fenced, conflict).
        async fn complete_one(
            conn: &mut Conn,
            c: &Completion,
            now: i64,
        ) -> StoreResult<StoreResult<Completed>> {
            let records: i64 = c.outputs.iter().map(|a| a.records as i64).sum();
            let r = sqlx::query($q(
                "UPDATE jobs SET state = 'succeeded', finished_ms = ?1, \
                 summary_json = ?2, progress = 1.0, samples = ?3, error = '' \
                 WHERE id = ?4 AND state = 'leased' AND lease_token = ?5 \
                 RETURNING campaign_id, class, started_ms, n_dependants",
            ))
            .bind(now)
            .bind(&c.summary_json)
            .bind(records)
            .bind(c.job_id)
            .bind(&c.token)
            .fetch_optional(&mut *conn)
            .await?;
            let Some(r) = r else {
                return Ok(Err(fence(conn, c.job_id, &c.token).await));
            };
            let campaign_id: String = r.try_get("campaign_id")?;
            let class: String = r.try_get("class")?;
            let started: i64 = r.try_get("started_ms")?;
            let n_dependants: i64 = r.try_get("n_dependants")?;
            for a in &c.outputs {
                match put_artifact(conn, &campaign_id, c.job_id, a, false, now).await {
                    Ok(()) => {}
                    Err(e @ (StoreError::Conflict(_) | StoreError::Invalid(_))) => {
                        return Ok(Err(e));
                    }
                    Err(e) => return Err(e),
                }
            }
            let unblocked = if n_dependants > 0 {
                unblock(conn, c.job_id).await?
            } else {
                0
            };
            Ok(Ok(Completed {
                campaign_id,
                class,
                unblocked,
                campaign_succeeded: false,
                duration_ms: now - started,
            }))
        }

        async fn attach_deps(
            pool: &sqlx::Pool<$db>,
            campaign_id: &str,
            jobs: &mut [JobRow],
        ) -> StoreResult<()> {
            let rows = sqlx::query($q(
                "SELECT d.job_id AS job_id, d.dep_id AS dep_id FROM job_deps d \
                 JOIN jobs j ON j.id = d.job_id WHERE j.campaign_id = ?1 \
                 ORDER BY d.job_id, d.dep_id",
            ))
            .bind(campaign_id)
            .fetch_all(pool)
            .await?;
            let mut by_job: std::collections::HashMap<i64, Vec<i64>> = Default::default();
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

        #[async_trait::async_trait]
        impl JobStore for $store {
            fn backend(&self) -> &'static str {
                $name
            }

            fn parallel_batches(&self) -> usize {
                self.parallel
            }

            async fn create_campaign(&self, c: NewCampaign, now: i64) -> StoreResult<()> {
                let mut tx = self.write.begin().await?;
                let n = c.jobs.len() as i64;
                sqlx::query($q(
                    "INSERT INTO campaigns (id, name, spec, state, error, jobs_total, jobs_left, \
                     created_ms, updated_ms) VALUES (?1, ?2, ?3, 'queued', '', ?4, ?4, ?5, ?5)",
                ))
                .bind(&c.id)
                .bind(&c.name)
                .bind(&c.spec)
                .bind(n)
                .bind(now)
                .execute(&mut *tx)
                .await?;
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
                let mut ids: std::collections::HashMap<String, i64> =
                    std::collections::HashMap::with_capacity(c.jobs.len());
                let indexed: Vec<(usize, &NewJob)> = c.jobs.iter().enumerate().collect();
                for chunk in indexed.chunks(500) {
                    let mut qb = sqlx::QueryBuilder::<$db>::new(
                        "INSERT INTO jobs (campaign_id, key, kind, class, params, state, \
                         deps_left, n_deps, n_dependants, created_ms) ",
                    );
                    qb.push_values(chunk.iter(), |mut b, (i, j)| {
                        let deps = j.deps.len() as i64;
                        b.push_bind(c.id.clone())
                            .push_bind(j.key.clone())
                            .push_bind(j.kind.clone())
                            .push_bind(j.class.clone())
                            .push_bind(j.params.clone())
                            .push_bind(if deps == 0 { "ready" } else { "blocked" })
                            .push_bind(deps)
                            .push_bind(deps)
                            .push_bind(dependants[*i])
                            .push_bind(now);
                    });
                    qb.push(" RETURNING id, key");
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
                    let mut qb =
                        sqlx::QueryBuilder::<$db>::new("INSERT INTO job_deps (dep_id, job_id) ");
                    qb.push_values(chunk.iter(), |mut b, (dep, job)| {
                        b.push_bind(*dep).push_bind(*job);
                    });
                    qb.build().execute(&mut *tx).await?;
                }
                tx.commit().await?;
                Ok(())
            }

            async fn get_campaign(&self, id: &str) -> StoreResult<Option<CampaignRow>> {
                let r = sqlx::query($q("SELECT * FROM campaigns WHERE id = ?1"))
                    .bind(id)
                    .fetch_optional(&self.read)
                    .await?;
                r.as_ref().map(row_to_campaign).transpose()
            }

            async fn list_campaigns(&self, limit: u32) -> StoreResult<Vec<CampaignRow>> {
                let rows = sqlx::query($q(
                    "SELECT * FROM campaigns ORDER BY created_ms DESC, id DESC LIMIT ?1",
                ))
                .bind(limit as i64)
                .fetch_all(&self.read)
                .await?;
                rows.iter().map(row_to_campaign).collect()
            }

            async fn stage_counts(&self, campaign_id: &str) -> StoreResult<Vec<StageRow>> {
                let rows = sqlx::query($q(
                    "SELECT class, state, COUNT(*) AS n, \
                     CAST(COALESCE(SUM(progress), 0.0) AS DOUBLE PRECISION) AS p, \
                     CAST(COALESCE(SUM(samples), 0) AS BIGINT) AS s \
                     FROM jobs WHERE campaign_id = ?1 GROUP BY class, state",
                ))
                .bind(campaign_id)
                .fetch_all(&self.read)
                .await?;
                rows.iter()
                    .map(|r| {
                        Ok(StageRow {
                            class: r.try_get("class")?,
                            state: parse_job_state(&r.try_get::<String, _>("state")?)?,
                            count: r.try_get("n")?,
                            progress: r.try_get("p")?,
                            samples: r.try_get("s")?,
                        })
                    })
                    .collect()
            }

            async fn list_jobs(
                &self,
                campaign_id: &str,
                state: Option<v1::JobState>,
            ) -> StoreResult<Vec<JobRow>> {
                let rows = match state {
                    None => {
                        sqlx::query($q(concat!(
                            "SELECT ",
                            job_cols!(),
                            " FROM jobs WHERE campaign_id = ?1 ORDER BY id"
                        )))
                        .bind(campaign_id)
                        .fetch_all(&self.read)
                        .await?
                    }
                    Some(s) => {
                        sqlx::query($q(concat!(
                            "SELECT ",
                            job_cols!(),
                            " FROM jobs WHERE campaign_id = ?1 AND state = ?2 ORDER BY id"
                        )))
                        .bind(campaign_id)
                        .bind(s.name())
                        .fetch_all(&self.read)
                        .await?
                    }
                };
                let mut jobs = rows.iter().map(row_to_job).collect::<StoreResult<Vec<_>>>()?;
                attach_deps(&self.read, campaign_id, &mut jobs).await?;
                Ok(jobs)
            }

            async fn get_job(&self, job_id: i64) -> StoreResult<Option<JobRow>> {
                let r = sqlx::query($q(concat!(
                    "SELECT ",
                    job_cols!(),
                    " FROM jobs WHERE id = ?1"
                )))
                .bind(job_id)
                .fetch_optional(&self.read)
                .await?;
                let Some(r) = r else { return Ok(None) };
                let mut job = row_to_job(&r)?;
                let deps = sqlx::query($q(
                    "SELECT dep_id FROM job_deps WHERE job_id = ?1 ORDER BY dep_id",
                ))
                .bind(job_id)
                .fetch_all(&self.read)
                .await?;
                job.depends_on = deps
                    .iter()
                    .map(|r| r.try_get("dep_id"))
                    .collect::<Result<_, _>>()?;
                Ok(Some(job))
            }

            async fn lease(
                &self,
                requests: &[LeaseRequest],
                now: i64,
            ) -> StoreResult<Vec<Vec<Lease>>> {
                // One claim statement per class for the whole batch (each statement is a
                // round trip to the database): the rows go round-robin to the requests that
                // lease that class and still have room.
                let mut tx = self.write.begin().await?;
                let mut out: Vec<Vec<Lease>> = requests.iter().map(|_| Vec::new()).collect();
                let mut classes: Vec<&String> = Vec::new();
                for r in requests {
                    for c in &r.classes {
                        if !classes.contains(&c) {
                            classes.push(c);
                        }
                    }
                }
                let ttl = requests.iter().map(|r| r.ttl_ms).max().unwrap_or(0);
                let room = |out: &Vec<Vec<Lease>>, i: usize| {
                    requests[i].max as i64 - out[i].len() as i64
                };
                let mut campaigns: Vec<String> = Vec::new();
                for class in classes {
                    let takers: Vec<usize> = (0..requests.len())
                        .filter(|&i| requests[i].classes.contains(class) && room(&out, i) > 0)
                        .collect();
                    let want: i64 = takers.iter().map(|&i| room(&out, i)).sum();
                    if want <= 0 {
                        continue;
                    }
                    // The owners of the rows to come, round-robin over the takers' room; the
                    // claim writes row k's worker from this list, so one statement serves all.
                    let mut owners: Vec<usize> = Vec::with_capacity(want as usize);
                    let mut left: Vec<i64> = takers.iter().map(|&i| room(&out, i)).collect();
                    while (owners.len() as i64) < want {
                        for (t, &i) in takers.iter().enumerate() {
                            if left[t] > 0 {
                                left[t] -= 1;
                                owners.push(i);
                            }
                        }
                    }
                    let workers = serde_json::Value::Array(
                        owners
                            .iter()
                            .map(|&i| requests[i].worker_id.clone().into())
                            .collect(),
                    )
                    .to_string();
                    let rows = sqlx::query($q($claim))
                        .bind(now + ttl)
                        .bind(workers)
                        .bind(now)
                        .bind(class)
                        .bind(want)
                        .fetch_all(&mut *tx)
                        .await?;
                    let mut rows: Vec<_> = rows
                        .iter()
                        .map(|r| Ok((r.try_get::<i64, _>("id")?, r)))
                        .collect::<StoreResult<_>>()?;
                    rows.sort_by_key(|(id, _)| *id);
                    for (k, (_, r)) in rows.into_iter().enumerate() {
                        let job = row_to_job(r)?;
                        let token: String = r.try_get("lease_token")?;
                        let n_deps: i64 = r.try_get("n_deps")?;
                        let n_published: i64 = r.try_get("n_published")?;
                        let inputs = if job.class == "report" {
                            sqlx::query($q(
                                "SELECT a.key, a.kind, a.size_bytes, a.records, a.sha256 \
                                 FROM artifacts a JOIN jobs j ON j.id = a.job_id \
                                 WHERE a.campaign_id = ?1 AND j.state = 'succeeded' \
                                 ORDER BY a.key",
                            ))
                            .bind(&job.campaign_id)
                            .fetch_all(&mut *tx)
                            .await?
                        } else if n_deps > 0 {
                            sqlx::query($q(
                                "SELECT a.key, a.kind, a.size_bytes, a.records, a.sha256 \
                                 FROM job_deps d JOIN artifacts a ON a.job_id = d.dep_id \
                                 WHERE d.job_id = ?1 ORDER BY a.key",
                            ))
                            .bind(job.id)
                            .fetch_all(&mut *tx)
                            .await?
                        } else {
                            Vec::new()
                        };
                        let published = if n_published > 0 {
                            sqlx::query($q(
                                "SELECT key, kind, size_bytes, records, sha256 \
                                 FROM artifacts WHERE job_id = ?1 ORDER BY key",
                            ))
                            .bind(job.id)
                            .fetch_all(&mut *tx)
                            .await?
                        } else {
                            Vec::new()
                        };
                        if !campaigns.contains(&job.campaign_id) {
                            campaigns.push(job.campaign_id.clone());
                        }
                        let owner = owners[k];
                        out[owner].push(Lease {
                            token,
                            inputs: inputs
                                .iter()
                                .map(row_to_artifact)
                                .collect::<StoreResult<_>>()?,
                            published: published
                                .iter()
                                .map(row_to_artifact)
                                .collect::<StoreResult<_>>()?,
                            job,
                        });
                    }
                }
                campaigns.retain(|c| {
                    !self
                        .running
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .contains(c)
                });
                for c in &campaigns {
                    sqlx::query($q(
                        "UPDATE campaigns SET state = 'running', updated_ms = ?1 \
                         WHERE id = ?2 AND state = 'queued'",
                    ))
                    .bind(now)
                    .bind(c)
                    .execute(&mut *tx)
                    .await?;
                }
                tx.commit().await?;
                self.running
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .extend(campaigns);
                Ok(out)
            }

            async fn heartbeat(
                &self,
                beats: &[Beat],
                ttl_ms: i64,
                now: i64,
            ) -> StoreResult<Vec<LostLease>> {
                let mut tx = self.write.begin().await?;
                let mut lost = Vec::new();
                for b in beats {
                    let n = sqlx::query($q(
                        "UPDATE jobs SET lease_expires_ms = ?1, progress = ?2, samples = ?3 \
                         WHERE id = ?4 AND state = 'leased' AND lease_token = ?5",
                    ))
                    .bind(now + ttl_ms)
                    .bind(b.progress.clamp(0.0, 1.0))
                    .bind(b.samples)
                    .bind(b.job_id)
                    .bind(&b.token)
                    .execute(&mut *tx)
                    .await?
                    .rows_affected();
                    if n == 1 {
                        continue;
                    }
                    let r = sqlx::query($q("SELECT state FROM jobs WHERE id = ?1"))
                        .bind(b.job_id)
                        .fetch_optional(&mut *tx)
                        .await?;
                    let reason = match r {
                        None => v1::LeaseLoss::UnknownJob,
                        Some(r) => match parse_job_state(&r.try_get::<String, _>("state")?)? {
                            v1::JobState::Cancelled => v1::LeaseLoss::Cancelled,
                            v1::JobState::Succeeded | v1::JobState::Failed => {
                                v1::LeaseLoss::Finished
                            }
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
                let mut slots: Vec<Option<StoreResult<Completed>>> =
                    batch.iter().map(|_| None).collect();
                // Completions without outputs (most of them by count) in one statement: each
                // statement is a round trip to the database.
                let fast: Vec<usize> = (0..batch.len())
                    .filter(|&i| batch[i].outputs.is_empty())
                    .collect();
                if !fast.is_empty() {
                    let json = serde_json::Value::Array(
                        fast.iter()
                            .map(|&i| {
                                serde_json::json!({
                                    "jid": batch[i].job_id,
                                    "tok": batch[i].token,
                                    "summ": batch[i].summary_json,
                                })
                            })
                            .collect(),
                    )
                    .to_string();
                    let rows = sqlx::query($q($complete_many))
                        .bind(now)
                        .bind(json)
                        .fetch_all(&mut *tx)
                        .await?;
                    let mut done: std::collections::HashMap<i64, (String, String, i64, i64)> =
                        std::collections::HashMap::with_capacity(rows.len());
                    for r in rows {
                        done.insert(
                            r.try_get("id")?,
                            (
                                r.try_get("campaign_id")?,
                                r.try_get("class")?,
                                r.try_get("started_ms")?,
                                r.try_get("n_dependants")?,
                            ),
                        );
                    }
                    for &i in &fast {
                        let c = &batch[i];
                        slots[i] = Some(match done.remove(&c.job_id) {
                            Some((campaign_id, class, started, n_dependants)) => {
                                let unblocked = if n_dependants > 0 {
                                    unblock(&mut tx, c.job_id).await?
                                } else {
                                    0
                                };
                                Ok(Completed {
                                    campaign_id,
                                    class,
                                    unblocked,
                                    campaign_succeeded: false,
                                    duration_ms: now - started,
                                })
                            }
                            None => Err(fence(&mut tx, c.job_id, &c.token).await),
                        });
                    }
                }
                for (i, c) in batch.iter().enumerate() {
                    if c.outputs.is_empty() {
                        continue;
                    }
                    // A savepoint: an artifact conflict undoes only this completion.
                    let mut sp = sqlx::Acquire::begin(&mut *tx).await?;
                    let r = complete_one(&mut sp, c, now).await?;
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
                    let r = sqlx::query($q(
                        "UPDATE campaigns SET jobs_left = jobs_left - ?1, \
                         state = CASE WHEN jobs_left = ?1 AND state IN ('queued', 'running') \
                         THEN 'succeeded' ELSE state END, \
                         updated_ms = CASE WHEN jobs_left = ?1 THEN ?2 ELSE updated_ms END \
                         WHERE id = ?3 RETURNING state",
                    ))
                    .bind(*n)
                    .bind(now)
                    .bind(id)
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
                let r = sqlx::query($q(concat!(
                    "SELECT state, lease_token, attempt, campaign_id, class, key FROM jobs \
                     WHERE id = ?1",
                    $for_update
                )))
                .bind(job_id)
                .fetch_optional(&mut *tx)
                .await?;
                let Some(r) = r else {
                    return Err(StoreError::NotFound(format!("no job {job_id}")));
                };
                let state: String = r.try_get("state")?;
                let current: Option<String> = r.try_get("lease_token")?;
                if state != "leased" || current.as_deref() != Some(token) {
                    return Err(fence(&mut tx, job_id, token).await);
                }
                let attempt = r.try_get::<i64, _>("attempt")? as u32;
                let campaign_id: String = r.try_get("campaign_id")?;
                let class: String = r.try_get("class")?;
                let key: String = r.try_get("key")?;
                let mut f = Failed {
                    campaign_id: campaign_id.clone(),
                    class,
                    will_retry: retryable && attempt < retry.max_attempts,
                    retry_at_ms: 0,
                    campaign_failed: false,
                };
                if f.will_retry {
                    f.retry_at_ms = now + retry.backoff_ms(attempt);
                    sqlx::query($q(
                        "UPDATE jobs SET state = 'ready', run_after_ms = ?1, error = ?2, \
                         lease_token = NULL WHERE id = ?3",
                    ))
                    .bind(f.retry_at_ms)
                    .bind(format!("attempt {attempt} failed: {error}"))
                    .bind(job_id)
                    .execute(&mut *tx)
                    .await?;
                } else {
                    let why = if retryable {
                        format!("attempt {attempt} of {} failed: {error}", retry.max_attempts)
                    } else {
                        format!("attempt {attempt} failed (not retryable): {error}")
                    };
                    let campaign_error = format!("job {job_id} ({key}) failed: {why}");
                    f.campaign_failed =
                        fail_for_good(&mut tx, job_id, &campaign_id, &why, &campaign_error, now)
                            .await?;
                }
                tx.commit().await?;
                Ok(f)
            }

            async fn release(&self, job_id: i64, token: &str, now: i64) -> StoreResult<String> {
                let mut tx = self.write.begin().await?;
                let r = sqlx::query($q(
                    "UPDATE jobs SET state = 'ready', attempt = attempt - 1, lease_token = NULL, \
                     run_after_ms = ?1, progress = 0, samples = 0 \
                     WHERE id = ?2 AND state = 'leased' AND lease_token = ?3 RETURNING campaign_id",
                ))
                .bind(now)
                .bind(job_id)
                .bind(token)
                .fetch_optional(&mut *tx)
                .await?;
                let Some(r) = r else {
                    return Err(fence(&mut tx, job_id, token).await);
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
                let r = sqlx::query($q(concat!(
                    "SELECT campaign_id FROM jobs WHERE id = ?1 AND state = 'leased' \
                     AND lease_token = ?2",
                    $for_update
                )))
                .bind(job_id)
                .bind(token)
                .fetch_optional(&mut *tx)
                .await?;
                let Some(r) = r else {
                    return Err(fence(&mut tx, job_id, token).await);
                };
                let campaign_id: String = r.try_get("campaign_id")?;
                put_artifact(&mut tx, &campaign_id, job_id, a, true, now).await?;
                sqlx::query($q(
                    "UPDATE jobs SET n_published = n_published + 1 WHERE id = ?1",
                ))
                .bind(job_id)
                .execute(&mut *tx)
                .await?;
                tx.commit().await?;
                Ok(campaign_id)
            }

            async fn reap_expired(
                &self,
                retry: &RetryPolicy,
                now: i64,
            ) -> StoreResult<Vec<Expired>> {
                let mut tx = self.write.begin().await?;
                let rows = sqlx::query($q(concat!(
                    "SELECT id, campaign_id, class, key, worker_id, attempt FROM jobs \
                     WHERE state = 'leased' AND lease_expires_ms < ?1 ORDER BY id",
                    $skip_locked
                )))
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
                        sqlx::query($q(
                            "UPDATE jobs SET state = 'ready', lease_token = NULL, \
                             run_after_ms = ?1, error = ?2 WHERE id = ?3",
                        ))
                        .bind(now)
                        .bind(&why)
                        .bind(job_id)
                        .execute(&mut *tx)
                        .await?;
                    } else {
                        let campaign_error = format!("job {job_id} ({key}) failed: {why}");
                        fail_for_good(&mut tx, job_id, &campaign_id, &why, &campaign_error, now)
                            .await?;
                    }
                    out.push(Expired {
                        job_id,
                        campaign_id,
                        class: r.try_get("class")?,
                        worker_id,
                        requeued,
                    });
                }
                tx.commit().await?;
                Ok(out)
            }

            async fn cancel_campaign(&self, id: &str, now: i64) -> StoreResult<Cancelled> {
                let mut tx = self.write.begin().await?;
                let changed = sqlx::query($q(
                    "UPDATE campaigns SET state = 'cancelled', updated_ms = ?1 \
                     WHERE id = ?2 AND state IN ('queued', 'running')",
                ))
                .bind(now)
                .bind(id)
                .execute(&mut *tx)
                .await?
                .rows_affected()
                    > 0;
                let mut jobs_cancelled = 0;
                if changed {
                    jobs_cancelled = sqlx::query($q(
                        "UPDATE jobs SET state = 'cancelled', finished_ms = ?1 \
                         WHERE campaign_id = ?2 AND state IN ('blocked', 'ready', 'leased')",
                    ))
                    .bind(now)
                    .bind(id)
                    .execute(&mut *tx)
                    .await?
                    .rows_affected() as u32;
                }
                let r = sqlx::query($q("SELECT state FROM campaigns WHERE id = ?1"))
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
                let rows = sqlx::query($q(
                    "SELECT a.id AS id, a.campaign_id AS campaign_id, a.job_id AS job_id, \
                     j.class AS class, j.state AS job_state, a.published AS published, \
                     a.key AS key, a.kind AS kind, a.size_bytes AS size_bytes, \
                     a.records AS records, a.sha256 AS sha256, a.created_ms AS created_ms \
                     FROM artifacts a JOIN jobs j ON j.id = a.job_id \
                     WHERE a.campaign_id = ?1 AND a.id > ?2 ORDER BY a.id",
                ))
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
                            class: r.try_get("class")?,
                            job_succeeded: r.try_get::<String, _>("job_state")? == "succeeded",
                            published: r.try_get("published")?,
                            artifact: row_to_artifact(r)?,
                            created_ms: r.try_get("created_ms")?,
                        })
                    })
                    .collect()
            }

            async fn job_counts(&self) -> StoreResult<Vec<ClassCount>> {
                let rows = sqlx::query($q(
                    "SELECT kind, class, state, COUNT(*) AS n FROM jobs GROUP BY kind, class, state",
                ))
                .fetch_all(&self.read)
                .await?;
                rows.iter()
                    .map(|r| {
                        Ok(ClassCount {
                            kind: r.try_get("kind")?,
                            class: r.try_get("class")?,
                            state: parse_job_state(&r.try_get::<String, _>("state")?)?,
                            count: r.try_get("n")?,
                        })
                    })
                    .collect()
            }

            async fn explain_claim(&self) -> StoreResult<String> {
                self.explain_claim_plan().await
            }
        }
    };
}
pub(crate) use impl_job_store;

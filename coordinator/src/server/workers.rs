//! The worker-facing `Workers` service: register, lease (long-polling), heartbeat, complete,
//! fail, release, publish. Leases and completions go through the batchers. Every handler
//! first checks its request against the limits of `validation`.

use super::errors::store_status;
use super::registry::WorkerInfo;
use super::shared::Core;
use super::validation::{Validate, check_capabilities, kept_error, parse_kinds, parse_policies};
use crate::dag;
use crate::now_ms;
use crate::store::{Beat, Completion, Lease, LeaseRequest, LostLease};
use prost::Message;
use pushgen_proto::v1::workers_server::Workers;
use pushgen_proto::{campaign_prefix, derive_seed, v1};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tonic::{Request, Response, Status};

/// The worker-facing service.
pub struct WorkersService(pub(crate) Arc<Core>);

impl WorkersService {
    /// The message of a granted lease: the job with its campaign's spec, seed and inputs.
    async fn leased_job(&self, l: Lease) -> Result<v1::LeasedJob, Status> {
        let spec = self
            .0
            .specs
            .get(self.0.store.as_ref(), &l.job.campaign_id)
            .await?;
        let params = v1::JobParams::decode(l.job.params.as_slice())
            .map_err(|e| Status::internal(format!("stored job params do not decode: {e}")))?;
        Ok(v1::LeasedJob {
            job_id: l.job.id as u64,
            kind: v1::JobKind::from_name(&l.job.kind).unwrap_or_default() as i32,
            params: Some(params),
            seed: derive_seed(spec.seed, &l.job.key),
            spec: Some((*spec).clone()),
            lease_token: l.token,
            attempt: l.job.attempt,
            inputs: l.inputs,
            published: l.published,
            key_prefix: campaign_prefix(&l.job.campaign_id),
            key: l.job.key,
            lease_expires_at_ms: l.job.lease_expires_ms,
            campaign_id: l.job.campaign_id,
        })
    }

    /// Puts the training progress of the renewed train leases of a heartbeat on the board
    /// (a lost lease's is dropped: its job is no longer this trainer's).
    async fn record_training(&self, leases: &[v1::LeaseProgress], lost: &[LostLease]) {
        let mut recorded = false;
        for l in leases {
            let Some(training) = &l.training else {
                continue;
            };
            if lost
                .iter()
                .any(|x| x.job_id as u64 == l.job_id && x.token == l.lease_token)
            {
                continue;
            }
            let board = &self.0.training;
            let campaign_id = match board.campaign_of(l.job_id) {
                Some(c) => c,
                // First report of this job: learn its campaign, and that it is a train job.
                None => match self.0.store.get_job(l.job_id as i64).await {
                    Ok(Some(job)) if job.kind == v1::JobKind::Train.name() => job.campaign_id,
                    Ok(_) => continue,
                    Err(e) => {
                        tracing::warn!(job_id = l.job_id, error = %e, "training progress not recorded");
                        continue;
                    }
                },
            };
            board.record(l.job_id, &campaign_id, *training);
            recorded = true;
        }
        if recorded {
            self.0.bump();
        }
    }
}

#[tonic::async_trait]
impl Workers for WorkersService {
    async fn register_worker(
        &self,
        req: Request<v1::RegisterWorkerRequest>,
    ) -> Result<Response<v1::RegisterWorkerResponse>, Status> {
        let r = req.into_inner();
        r.validate()?;
        let kinds = parse_kinds(&r.kinds)?;
        let policies = parse_policies(&r.eval_policies)?;
        check_capabilities(&kinds, &policies)?;
        let name = r.name;
        let worker_id = self.0.workers.register(WorkerInfo {
            name: name.clone(),
            kinds: kinds.clone(),
            policies: policies.clone(),
            spec_features: r.spec_features.clone(),
            last_seen: Instant::now(),
        });
        tracing::info!(worker = %worker_id, name = %name, ?kinds, ?policies,
            spec_features = ?r.spec_features, "worker registered");
        let c = &self.0.config;
        Ok(Response::new(v1::RegisterWorkerResponse {
            worker_id,
            lease_ttl_ms: c.lease_ttl.as_millis() as u32,
            heartbeat_interval_ms: c.heartbeat_interval.as_millis() as u32,
            artifact_root: c.artifact_root.clone(),
        }))
    }

    async fn lease_jobs(
        &self,
        req: Request<v1::LeaseJobsRequest>,
    ) -> Result<Response<v1::LeaseJobsResponse>, Status> {
        let r = req.into_inner();
        r.validate()?;
        let mut kinds = parse_kinds(&r.kinds)?;
        let mut policies = parse_policies(&r.eval_policies)?;
        let info = self.0.workers.touch(&r.worker_id)?;
        if kinds.is_empty() {
            kinds = info.kinds.clone();
        }
        if policies.is_empty() {
            policies = info.policies.clone();
        }
        check_capabilities(&kinds, &policies)?;
        let ttl = self.0.config.lease_ttl;
        let request = LeaseRequest {
            worker_id: r.worker_id.clone(),
            stages: dag::lease_stages(&kinds, &policies),
            max: r.max_jobs.max(1),
            ttl_ms: ttl.as_millis() as i64,
            spec_features: pushgen_proto::feature_mask(&info.spec_features),
        };
        let deadline = Instant::now() + Duration::from_millis(u64::from(r.wait_ms));
        let leases = loop {
            // Listen before asking, so that a wake-up between the answer and the wait is
            // not lost.
            let notified = self.0.ready.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            let leases = self.0.batches.lease(request.clone()).await?;
            let now = Instant::now();
            if !leases.is_empty() || now >= deadline {
                break leases;
            }
            // Retry backoffs end without a notification: look again at least every second.
            let wake = deadline.min(now + Duration::from_secs(1));
            tokio::select! {
                _ = &mut notified => {}
                _ = tokio::time::sleep_until(wake.into()) => {}
            }
        };
        let mut jobs = Vec::with_capacity(leases.len());
        let mut given_back = 0;
        for l in leases {
            let job = self.leased_job(l).await?;
            let spec = job.spec.as_ref().expect("leased_job sets the spec");
            let missing: Vec<&str> = pushgen_proto::features_used(spec)
                .into_iter()
                .filter(|f| !info.spec_features.iter().any(|d| d == f))
                .collect();
            if missing.is_empty() {
                jobs.push(job);
                continue;
            }
            // The claim passes over jobs whose spec features the worker does not declare;
            // a job stored before the store kept those (0 there) can still come here. An
            // older worker would drop the fields it does not know and run the job as if they
            // were not there: give the lease back at once (the attempt does not count) for a
            // worker that knows them.
            tracing::warn!(worker = %r.worker_id, job = job.job_id, campaign = %job.campaign_id,
                ?missing, "lease given back: the worker does not declare the campaign's spec features");
            // Best effort: a lease that cannot be given back (its campaign was cancelled in
            // between, say) must not cost this call the jobs already granted; one left
            // leased expires and is requeued by the reaper.
            match self
                .0
                .store
                .release(job.job_id as i64, &job.lease_token, now_ms())
                .await
            {
                Ok(_) => given_back += 1,
                Err(e) => tracing::warn!(job = job.job_id, error = %e,
                    "could not give back a lease the worker cannot run"),
            }
        }
        if given_back > 0 {
            self.0.ready.notify_waiters();
            self.0.bump();
            if jobs.is_empty() {
                // Not at once: this worker would ask again and be given the same job back.
                tokio::time::sleep_until(deadline.into()).await;
            }
        }
        Ok(Response::new(v1::LeaseJobsResponse {
            jobs,
            lease_ttl_ms: ttl.as_millis() as u32,
        }))
    }

    async fn heartbeat(
        &self,
        req: Request<v1::HeartbeatRequest>,
    ) -> Result<Response<v1::HeartbeatResponse>, Status> {
        let r = req.into_inner();
        r.validate()?;
        self.0.workers.touch(&r.worker_id)?;
        let beats: Vec<Beat> = r
            .leases
            .iter()
            .map(|l| Beat {
                job_id: l.job_id as i64,
                token: l.lease_token.clone(),
                progress: l.progress,
                samples: l.samples as i64,
            })
            .collect();
        let ttl = self.0.config.lease_ttl;
        let lost = if beats.is_empty() {
            Vec::new()
        } else {
            self.0.batches.heartbeat(beats).await?
        };
        self.record_training(&r.leases, &lost).await;
        Ok(Response::new(v1::HeartbeatResponse {
            lost: lost
                .into_iter()
                .map(|l| v1::LostLease {
                    job_id: l.job_id as u64,
                    lease_token: l.token,
                    reason: l.reason as i32,
                })
                .collect(),
            lease_ttl_ms: ttl.as_millis() as u32,
        }))
    }

    async fn complete_job(
        &self,
        req: Request<v1::CompleteJobRequest>,
    ) -> Result<Response<v1::CompleteJobResponse>, Status> {
        let r = req.into_inner();
        r.validate()?;
        let done = self
            .0
            .batches
            .complete(Completion {
                job_id: r.job_id as i64,
                token: r.lease_token,
                outputs: r.outputs,
                summary_json: r.summary_json,
                cpu_ms: r.cpu_ms as i64,
            })
            .await?;
        Ok(Response::new(v1::CompleteJobResponse {
            unblocked: done.unblocked,
        }))
    }

    async fn fail_job(
        &self,
        req: Request<v1::FailJobRequest>,
    ) -> Result<Response<v1::FailJobResponse>, Status> {
        let r = req.into_inner();
        r.validate()?;
        let error = kept_error(&r.error);
        let f = self
            .0
            .store
            .fail(
                r.job_id as i64,
                &r.lease_token,
                &error,
                r.retryable,
                &self.0.config.retry,
                now_ms(),
            )
            .await
            .map_err(store_status)?;
        self.0.metrics.job_failed(&f.stage, f.will_retry);
        tracing::warn!(job = r.job_id, campaign = %f.campaign_id, retry = f.will_retry,
            campaign_failed = f.campaign_failed, error = %error, "job attempt failed");
        if f.will_retry {
            // Wake the long-polling lessees when the backoff ends.
            let core = self.0.clone();
            let wait = Duration::from_millis((f.retry_at_ms - now_ms()).max(0) as u64);
            tokio::spawn(async move {
                tokio::time::sleep(wait).await;
                core.ready.notify_waiters();
            });
        }
        self.0.bump();
        Ok(Response::new(v1::FailJobResponse {
            will_retry: f.will_retry,
            retry_at_ms: f.retry_at_ms,
        }))
    }

    async fn release_job(
        &self,
        req: Request<v1::ReleaseJobRequest>,
    ) -> Result<Response<v1::ReleaseJobResponse>, Status> {
        let r = req.into_inner();
        r.validate()?;
        self.0
            .store
            .release(r.job_id as i64, &r.lease_token, now_ms())
            .await
            .map_err(store_status)?;
        self.0.ready.notify_waiters();
        self.0.bump();
        Ok(Response::new(v1::ReleaseJobResponse {}))
    }

    async fn publish_artifact(
        &self,
        req: Request<v1::PublishArtifactRequest>,
    ) -> Result<Response<v1::PublishArtifactResponse>, Status> {
        let r = req.into_inner();
        r.validate()?;
        // `validate` has refused a request without one.
        let a = r
            .artifact
            .ok_or_else(|| Status::internal("artifact: missing after validation"))?;
        self.0
            .store
            .publish(r.job_id as i64, &r.lease_token, &a, now_ms())
            .await
            .map_err(store_status)?;
        self.0.metrics.artifact_published(&a);
        self.0.bump();
        Ok(Response::new(v1::PublishArtifactResponse {}))
    }
}

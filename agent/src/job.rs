//! What a job runner implements and sees: the [`JobExecutor`] trait, the [`JobContext`] a
//! running job gets (its lease, typed parameters, spec, artifact store, progress reporting,
//! the lease-lost flag, publishing), its [`JobOutcome`] or [`JobError`], and the conversions
//! between the wire's artifact references and splits and the artifacts crate's.

use crate::client::CoordinatorClient;
use pushgen_artifacts::{ArtifactKind, ArtifactRef, ArtifactStore, Split};
use pushgen_proto::{CampaignSpec, JobParams, v1};
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use tonic::Code;

/// Why a job did not complete.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    /// Worth retrying (storage or network trouble).
    #[error("{0:#}")]
    Retryable(anyhow::Error),
    /// Retrying cannot help (bad inputs, a job this runner cannot run).
    #[error("{0:#}")]
    Permanent(anyhow::Error),
    /// The lease was lost while the job ran; nothing is reported.
    #[error("the lease was lost")]
    LeaseLost,
}

impl JobError {
    /// A permanent error with a message.
    pub fn permanent(message: impl std::fmt::Display) -> Self {
        JobError::Permanent(anyhow::anyhow!("{message}"))
    }
}

impl From<pushgen_artifacts::Error> for JobError {
    /// Storage trouble (the store unreachable past its own retries, an input not there yet, a
    /// full disk that may be freed) is retryable. An input that reads back damaged is not: a
    /// published key never changes (the artifacts crate's "Publish once"), so no retry, of
    /// this job or of the one that made the input, can repair it, and the failure, naming the
    /// key and both sha256s, fails the campaign at once. Neither are a key published with
    /// other bytes, nor bad keys, records and formats.
    fn from(e: pushgen_artifacts::Error) -> Self {
        use pushgen_artifacts::Error as E;
        match e {
            E::Store { .. } | E::NotFound { .. } | E::StorageFull { .. } => {
                JobError::Retryable(anyhow::Error::new(e))
            }
            other => JobError::Permanent(anyhow::Error::new(other)),
        }
    }
}

/// What a finished job hands back.
#[derive(Debug, Clone, Default)]
pub struct JobOutcome {
    /// Every artifact it wrote.
    pub outputs: Vec<ArtifactRef>,
    /// A small JSON summary the coordinator stores with the job (an eval result, the report).
    pub summary_json: String,
}

/// Runs leased jobs.
pub trait JobExecutor: Send + Sync + 'static {
    /// Runs one job to its outcome.
    fn run(&self, ctx: JobContext) -> impl Future<Output = Result<JobOutcome, JobError>> + Send;
}

/// Progress a job reports, read by the heartbeat.
#[derive(Debug, Default)]
struct Progress {
    fraction: f64,
    samples: u64,
    training: Option<v1::TrainingProgress>,
}

/// `t` as the coordinator accepts it: steps in order, numbers finite and not negative (a
/// value that is not is left out or 0), so one bad number cannot get a heartbeat refused.
fn accepted_training(mut t: v1::TrainingProgress) -> v1::TrainingProgress {
    let ok = |x: f64| x.is_finite() && x >= 0.0;
    t.step = t.step.min(t.total_steps);
    t.loss_step = t.loss_step.min(t.step);
    if !ok(t.images_per_s) {
        t.images_per_s = 0.0;
    }
    if !ok(t.train_loss) {
        t.train_loss = 0.0;
    }
    t.validation_loss = t.validation_loss.filter(|v| ok(*v));
    t
}

impl Progress {
    fn set(&mut self, fraction: f64, samples: u64) {
        // The coordinator refuses a progress outside [0, 1], NaN included.
        self.fraction = if fraction.is_nan() {
            0.0
        } else {
            fraction.clamp(0.0, 1.0)
        };
        self.samples = samples;
    }
}

/// Everything a running job can see and do.
#[derive(Clone)]
pub struct JobContext {
    /// The lease as the coordinator granted it.
    pub job: v1::LeasedJob,
    /// Its typed parameters.
    pub params: JobParams,
    /// The campaign spec.
    pub spec: CampaignSpec,
    /// The artifact store the coordinator named.
    pub store: ArtifactStore,
    progress: Arc<Mutex<Progress>>,
    lost: Arc<AtomicBool>,
    client: Arc<dyn CoordinatorClient>,
}

impl JobContext {
    /// A fresh context: no progress yet, the lease held.
    pub(crate) fn new(
        job: v1::LeasedJob,
        params: JobParams,
        spec: CampaignSpec,
        store: ArtifactStore,
        client: Arc<dyn CoordinatorClient>,
    ) -> Self {
        Self {
            job,
            params,
            spec,
            store,
            progress: Arc::default(),
            lost: Arc::default(),
            client,
        }
    }

    /// The campaign's id.
    pub fn campaign_id(&self) -> &str {
        &self.job.campaign_id
    }

    /// Reports progress (fraction in [0, 1]) and samples produced so far.
    pub fn set_progress(&self, fraction: f64, samples: u64) {
        self.progress.lock().unwrap().set(fraction, samples);
    }

    /// Reports a train job's training progress (sent with the next heartbeats).
    pub fn set_training(&self, training: v1::TrainingProgress) {
        self.progress.lock().unwrap().training = Some(accepted_training(training));
    }

    /// A shareable progress reporter for worker threads: `(fraction, samples)`.
    pub fn progress_reporter(&self) -> impl Fn(f64, u64) + Send + Sync + 'static {
        let progress = self.progress.clone();
        move |fraction, samples| progress.lock().unwrap().set(fraction, samples)
    }

    /// The progress last reported, `(fraction, samples, training)`.
    pub(crate) fn progress(&self) -> (f64, u64, Option<v1::TrainingProgress>) {
        let p = self.progress.lock().unwrap();
        (p.fraction, p.samples, p.training)
    }

    /// Whether the lease is gone: stop working, nothing will be accepted.
    pub fn lease_lost(&self) -> bool {
        self.lost.load(Ordering::Relaxed)
    }

    /// A flag worker threads can poll for [`JobContext::lease_lost`].
    pub fn lost_flag(&self) -> Arc<AtomicBool> {
        self.lost.clone()
    }

    /// Marks the lease lost (the job is being abandoned).
    pub(crate) fn mark_lost(&self) {
        self.lost.store(true, Ordering::Relaxed);
    }

    /// The job's inputs (its dependencies' outputs) of one kind, in key order.
    pub fn inputs(&self, kind: ArtifactKind) -> Result<Vec<ArtifactRef>, JobError> {
        let mut out = self.all_inputs()?;
        out.retain(|r| r.kind == kind);
        Ok(out)
    }

    /// Every input, in key order.
    pub fn all_inputs(&self) -> Result<Vec<ArtifactRef>, JobError> {
        let mut out = self
            .job
            .inputs
            .iter()
            .map(from_proto_ref)
            .collect::<Result<Vec<_>, _>>()?;
        out.sort_by(|a, b| a.key.cmp(&b.key));
        Ok(out)
    }

    /// Artifacts this job published under earlier leases (a trainer's checkpoints).
    pub fn published(&self) -> Result<Vec<ArtifactRef>, JobError> {
        self.job.published.iter().map(from_proto_ref).collect()
    }

    /// Registers an artifact before the job completes (a periodic checkpoint): clients see it
    /// at once, and a later lease of the same job gets it back in [`JobContext::published`].
    /// A fenced lease marks the lease lost and gives [`JobError::LeaseLost`].
    pub async fn publish(&self, artifact: &ArtifactRef) -> Result<(), JobError> {
        let reply = self
            .client
            .publish(v1::PublishArtifactRequest {
                job_id: self.job.job_id,
                lease_token: self.job.lease_token.clone(),
                artifact: Some(to_proto_ref(artifact)),
            })
            .await;
        match reply {
            Ok(_) => Ok(()),
            Err(s) if is_fenced(&s) => {
                self.mark_lost();
                Err(JobError::LeaseLost)
            }
            Err(s) => Err(JobError::Retryable(anyhow::anyhow!(
                "publishing {}: {}",
                artifact.key,
                s.message()
            ))),
        }
    }
}

/// Whether the coordinator refused a report because the lease is no longer this agent's
/// (re-leased, requeued, cancelled, finished, or the job is unknown).
pub(crate) fn is_fenced(status: &tonic::Status) -> bool {
    matches!(status.code(), Code::FailedPrecondition | Code::NotFound)
}

/// An artifact reference as the wire carries it.
pub fn to_proto_ref(r: &ArtifactRef) -> v1::ArtifactRef {
    v1::ArtifactRef {
        key: r.key.clone(),
        kind: r.kind.as_str().to_string(),
        size_bytes: r.size_bytes,
        records: r.records,
        sha256: r.sha256.clone(),
    }
}

/// The artifacts crate's reference of a wire reference.
pub fn from_proto_ref(r: &v1::ArtifactRef) -> Result<ArtifactRef, JobError> {
    let kind: ArtifactKind = r
        .kind
        .parse()
        .map_err(|e: String| JobError::permanent(format!("input {} has a bad kind: {e}", r.key)))?;
    Ok(ArtifactRef {
        key: r.key.clone(),
        kind,
        size_bytes: r.size_bytes,
        records: r.records,
        sha256: r.sha256.clone(),
    })
}

/// The artifacts crate's split of an `evaluate` job's wire split.
pub fn split_of(split: v1::SizeSplit) -> Result<Split, JobError> {
    match split {
        v1::SizeSplit::Training => Ok(Split::Training),
        v1::SizeSplit::Novel => Ok(Split::Novel),
        v1::SizeSplit::Unspecified => Err(JobError::permanent("evaluate job without a split")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wire_splits_map_to_the_artifact_splits() {
        assert_eq!(split_of(v1::SizeSplit::Training).unwrap(), Split::Training);
        assert_eq!(split_of(v1::SizeSplit::Novel).unwrap(), Split::Novel);
        let err = split_of(v1::SizeSplit::Unspecified).unwrap_err();
        assert!(matches!(err, JobError::Permanent(_)), "{err:?}");
        assert_eq!(err.to_string(), "evaluate job without a split");
    }

    #[test]
    fn artifact_refs_survive_the_wire_and_bad_kinds_are_named() {
        let r = ArtifactRef {
            key: "campaigns/c/shards/6x14/000000-000004.safetensors".into(),
            kind: ArtifactKind::Shard,
            size_bytes: 1234,
            records: 56,
            sha256: "ab".repeat(32),
        };
        let wire = to_proto_ref(&r);
        assert_eq!(wire.kind, "shard");
        assert_eq!(from_proto_ref(&wire).unwrap(), r);
        let bad = v1::ArtifactRef {
            kind: "nonsense".into(),
            ..wire
        };
        let err = from_proto_ref(&bad).unwrap_err();
        assert!(matches!(err, JobError::Permanent(_)), "{err:?}");
        assert!(err.to_string().contains(&r.key), "{err}");
    }

    #[test]
    fn storage_trouble_is_retryable_and_bad_data_is_not() {
        use pushgen_artifacts::Error as E;
        let missing = E::NotFound { key: "k".into() };
        assert!(matches!(JobError::from(missing), JobError::Retryable(_)));
        let bad_key = E::InvalidKey {
            key: "a/../b".into(),
            reason: "`..` segment".into(),
        };
        assert!(matches!(JobError::from(bad_key), JobError::Permanent(_)));
        // Damage at rest and a refused rewrite cannot be retried away; the message reaching
        // the campaign's error names the key and both sha256s.
        let (stored, read) = ("ab".repeat(32), "cd".repeat(32));
        let corrupt = JobError::from(E::ChecksumMismatch {
            key: "campaigns/c/experts/6x14/expert.pge".into(),
            expected: stored.clone(),
            actual: read.clone(),
        });
        assert!(matches!(corrupt, JobError::Permanent(_)), "{corrupt:?}");
        let text = corrupt.to_string();
        assert!(
            text.contains("campaigns/c/experts/6x14/expert.pge")
                && text.contains(&stored)
                && text.contains(&read),
            "{text}"
        );
        let truncated = E::SizeMismatch {
            key: "k".into(),
            expected: 5,
            actual: 4,
        };
        assert!(matches!(JobError::from(truncated), JobError::Permanent(_)));
        let rewrite = E::AlreadyPublished {
            key: "k".into(),
            existing_sha256: stored,
            new_sha256: read,
        };
        assert!(matches!(JobError::from(rewrite), JobError::Permanent(_)));
    }
}

//! The trainer as a service process: `pushgen-trainer serve` runs `pushgen-agent`'s lease
//! loop with a [`TrainerExecutor`], which runs the campaign's `train` job (shards read from
//! the artifact store, checkpoints written there and registered with the coordinator as they
//! are taken, resuming from the last one a previous lease published) and its
//! `evaluate(learned, size)` jobs (the same closed-loop harness and trials as the baseline's
//! and the expert's).

use crate::checkpoint::{Checkpoint, CheckpointError, CheckpointMeta, CheckpointStore, LossPoint};
use crate::data::{DataError, ShardInfo, ShardSource};
use crate::jobs::{TrainJobSpec, run_learned_eval_job, run_train_job, select_checkpoint};
use crate::train::Control;
use pushgen_agent::{JobContext, JobError, JobExecutor, JobOutcome, split_of};
use pushgen_artifacts::keys::{
    checkpoint_meta_key, checkpoint_weights_key, checkpoint_weights_key_of_meta,
    parse_checkpoint_key,
};
use pushgen_artifacts::{ArtifactKind, ArtifactRef, ArtifactStore, EvalRecord};
use pushgen_proto::{JobParams, derive_seed, v1};
use serde_json::json;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use tch::Device;
use tokio::runtime::Handle;

/// Runs `train` and `evaluate(learned)` jobs.
#[derive(Debug, Clone)]
pub struct TrainerExecutor {
    /// Where training runs (`Device::cuda_if_available()` by default).
    pub device: Device,
}

/// The job kinds and evaluation policies a [`TrainerExecutor`] runs.
pub fn trainer_job_kinds() -> (Vec<v1::JobKind>, Vec<v1::EvalPolicy>) {
    (
        vec![v1::JobKind::Train, v1::JobKind::Evaluate],
        vec![v1::EvalPolicy::Learned],
    )
}

impl JobExecutor for TrainerExecutor {
    async fn run(&self, ctx: JobContext) -> Result<JobOutcome, JobError> {
        match ctx.params {
            JobParams::Train => train_job(&ctx, self.device).await,
            JobParams::Evaluate {
                policy: v1::EvalPolicy::Learned,
                size,
                split,
            } => learned_eval_job(&ctx, size, split).await,
            other => Err(JobError::permanent(format!(
                "a pushgen-trainer does not run {} jobs (a pushgen-worker does)",
                other.stage()
            ))),
        }
    }
}

/// The train job's settings from the campaign spec; the seed derives from the campaign seed
/// and the job's key stem (`checkpoints`).
pub fn train_job_spec(spec: &pushgen_proto::CampaignSpec) -> Result<TrainJobSpec, JobError> {
    let t = spec
        .train
        .ok_or_else(|| JobError::permanent("the campaign spec has no [train] section"))?;
    Ok(TrainJobSpec {
        steps: t.steps,
        batch_size: t.batch_size as usize,
        learning_rate: t.learning_rate,
        checkpoint_every: t.checkpoint_every,
        validation_fraction: t.validation_fraction,
        lr_schedule: t.lr_schedule,
        head: t.head,
        seed: derive_seed(spec.seed, &JobParams::Train.key_stem()),
        ..TrainJobSpec::default()
    })
}

/// Shards of the job's inputs, read from the artifact store (the data loader verifies sizes
/// and checksums).
struct StoreShards {
    store: ArtifactStore,
    handle: Handle,
    shards: Vec<ShardInfo>,
}

impl ShardSource for StoreShards {
    fn shards(&self) -> Vec<ShardInfo> {
        self.shards.clone()
    }
    fn read(&self, shard: &ShardInfo) -> Result<Vec<u8>, DataError> {
        self.handle
            .block_on(self.store.get_unverified(&shard.key))
            .map(|b| b.to_vec())
            .map_err(|e| DataError::Read {
                key: shard.key.clone(),
                reason: e.to_string(),
            })
    }
}

/// Checkpoints in the artifact store, each registered with the coordinator when saved; the
/// latest is the highest step among those published under this job's leases.
struct StoreCheckpoints {
    ctx: JobContext,
    handle: Handle,
    published: Vec<ArtifactRef>,
    written: Vec<ArtifactRef>,
}

fn store_error(what: &str, e: impl std::fmt::Display) -> CheckpointError {
    CheckpointError::Metadata {
        path: what.to_string(),
        reason: e.to_string(),
    }
}

impl StoreCheckpoints {
    /// Every checkpoint this job has (published under earlier leases, or written by this
    /// one), as `(weights, meta)` pairs.
    fn pairs(&self) -> Vec<(ArtifactRef, ArtifactRef)> {
        let known: Vec<&ArtifactRef> = self.published.iter().chain(&self.written).collect();
        known
            .iter()
            .filter(|r| r.kind == ArtifactKind::CheckpointMeta)
            .filter_map(|m| {
                let wk = checkpoint_weights_key_of_meta(&m.key)?;
                let w = known.iter().find(|r| r.key == wk)?;
                Some(((*w).clone(), (*m).clone()))
            })
            .collect()
    }

    /// The stored `(weights, meta)` of checkpoint `c`, if this job has stored it.
    fn pair_of(&self, c: &Checkpoint) -> Option<(ArtifactRef, ArtifactRef)> {
        let meta_key =
            checkpoint_meta_key(self.ctx.campaign_id(), c.meta.step, &c.meta.weights_sha256);
        self.pairs().into_iter().find(|(_, m)| m.key == meta_key)
    }
}

/// Reads the checkpoint `(weights, meta)` back, verified.
fn read_checkpoint(
    handle: &Handle,
    store: &ArtifactStore,
    weights: &ArtifactRef,
    meta: &ArtifactRef,
) -> Result<Checkpoint, CheckpointError> {
    let w = handle
        .block_on(store.get_verified(weights))
        .map_err(|e| store_error(&weights.key, e))?;
    let m = handle
        .block_on(store.get_verified(meta))
        .map_err(|e| store_error(&meta.key, e))?;
    Checkpoint::from_parts(&m, w.to_vec(), &meta.key)
}

impl CheckpointStore for StoreCheckpoints {
    fn latest(&self) -> Result<Option<Checkpoint>, CheckpointError> {
        let latest = self
            .pairs()
            .into_iter()
            .max_by_key(|(_, m)| parse_checkpoint_key(&m.key));
        match latest {
            Some((w, m)) => read_checkpoint(&self.handle, &self.ctx.store, &w, &m).map(Some),
            None => Ok(None),
        }
    }

    fn save(&mut self, c: &Checkpoint) -> Result<(), CheckpointError> {
        let step = c.meta.step;
        let cid = self.ctx.campaign_id().to_string();
        let store = self.ctx.store.clone();
        let (weights, meta) = self
            .handle
            .block_on(async {
                let w = store
                    .put(
                        &checkpoint_weights_key(&cid, step, &c.meta.weights_sha256),
                        c.weights.clone(),
                        ArtifactKind::Checkpoint,
                        step,
                    )
                    .await?;
                let m = store
                    .put(
                        &checkpoint_meta_key(&cid, step, &c.meta.weights_sha256),
                        c.meta_json(),
                        ArtifactKind::CheckpointMeta,
                        step,
                    )
                    .await?;
                Ok::<_, pushgen_artifacts::Error>((w, m))
            })
            .map_err(|e| store_error("checkpoint", e))?;
        for r in [&weights, &meta] {
            self.handle
                .block_on(self.ctx.publish(r))
                .map_err(|e| store_error(&r.key, e))?;
        }
        self.written.extend([weights, meta]);
        Ok(())
    }
}

async fn train_job(ctx: &JobContext, device: Device) -> Result<JobOutcome, JobError> {
    let spec = train_job_spec(&ctx.spec)?;
    if let Some(t) = ctx.spec.train
        && t.threads > 0
    {
        tch::set_num_threads(t.threads as i32);
    }
    let shards: Vec<ShardInfo> = ctx
        .inputs(ArtifactKind::Shard)?
        .into_iter()
        .map(|r| ShardInfo {
            key: r.key,
            size_bytes: r.size_bytes,
            sha256: r.sha256,
            records: r.records,
        })
        .collect();
    if shards.is_empty() {
        return Err(JobError::permanent("the train job got no shards"));
    }
    let handle = Handle::current();
    let source = Arc::new(StoreShards {
        store: ctx.store.clone(),
        handle: handle.clone(),
        shards,
    });
    let mut checkpoints = StoreCheckpoints {
        ctx: ctx.clone(),
        handle,
        published: ctx.published()?,
        written: Vec::new(),
    };
    let reporter = ctx.clone();
    let lost = ctx.lost_flag();
    let outcome = tokio::task::spawn_blocking(move || {
        // The latest loss-curve point: what the coordinator shows until the next one.
        let mut point: Option<LossPoint> = None;
        let r = run_train_job(&spec, source, &mut checkpoints, device, &mut |p| {
            reporter.set_progress(p.step as f64 / p.total_steps.max(1) as f64, p.step);
            if p.loss_point.is_some() {
                point = p.loss_point;
            }
            reporter.set_training(v1::TrainingProgress {
                step: p.step,
                total_steps: p.total_steps,
                images_per_s: p.images_per_s,
                loss_step: point.as_ref().map_or(0, |pt| pt.step),
                train_loss: point.as_ref().map_or(0.0, |pt| pt.train),
                validation_loss: point.as_ref().and_then(|pt| pt.validation),
            });
            if lost.load(Ordering::Relaxed) {
                Control::Stop
            } else {
                Control::Continue
            }
        });
        (r, checkpoints)
    })
    .await
    .map_err(|e| JobError::permanent(format!("training panicked: {e}")))?;
    let (result, checkpoints) = outcome;
    let outcome = result.map_err(|e| JobError::Retryable(anyhow::Error::new(e)))?;
    if outcome.stopped {
        return Err(JobError::LeaseLost);
    }
    let last = outcome
        .checkpoint
        .as_ref()
        .ok_or_else(|| JobError::permanent("training ended without a checkpoint"))?;
    let (w, m) = checkpoints.pair_of(last).ok_or_else(|| {
        JobError::permanent("the final checkpoint was not written to the artifact store")
    })?;
    Ok(JobOutcome {
        outputs: vec![w, m],
        summary_json: json!({
            "step": outcome.step,
            "resumed_from": outcome.resumed_from,
            "images_per_s": outcome.images_per_s,
            "losses": last.meta.losses,
        })
        .to_string(),
    })
}

async fn learned_eval_job(
    ctx: &JobContext,
    size: pushgen_sim::CuboidSize,
    split: v1::SizeSplit,
) -> Result<JobOutcome, JobError> {
    let split = split_of(split)?;
    let metas = ctx.inputs(ArtifactKind::CheckpointMeta)?;
    let weights = ctx.inputs(ArtifactKind::Checkpoint)?;
    let last = metas
        .iter()
        .max_by_key(|r| parse_checkpoint_key(&r.key))
        .ok_or_else(|| JobError::permanent("evaluate(learned) got no checkpoint"))?
        .clone();
    // Read here, not on the blocking pool, so that the store's error keeps its class: a
    // corrupt checkpoint fails the job at once, an unreachable store is retried.
    let last_bytes = ctx.store.get_verified(&last).await?;
    let curve = serde_json::from_slice::<CheckpointMeta>(&last_bytes)
        .map_err(|e| JobError::permanent(format!("checkpoint metadata {}: {e}", last.key)))?
        .losses;
    let steps: Vec<u64> = metas
        .iter()
        .filter_map(|r| parse_checkpoint_key(&r.key))
        .collect();
    let chosen = select_checkpoint(&steps, &curve);
    let meta = metas
        .iter()
        .find(|r| parse_checkpoint_key(&r.key) == chosen)
        .unwrap_or(&last)
        .clone();
    let w = checkpoint_weights_key_of_meta(&meta.key)
        .and_then(|wk| weights.iter().find(|r| r.key == wk))
        .ok_or_else(|| JobError::permanent(format!("no weights for {}", meta.key)))?
        .clone();
    let weights_bytes = ctx.store.get_verified(&w).await?;
    let meta_bytes = if meta.key == last.key {
        last_bytes
    } else {
        ctx.store.get_verified(&meta).await?
    };
    let protocol = ctx.spec.evaluation_protocol(size);
    let shape = ctx.spec.shape;
    let variant = ctx.spec.learned_variant().ok_or_else(|| {
        JobError::permanent("evaluate(learned) in a campaign that does not train")
    })?;
    let built_from = vec![meta.clone(), w.clone()];
    let summary = tokio::task::spawn_blocking(move || {
        let c = Checkpoint::from_parts(&meta_bytes, weights_bytes.to_vec(), &meta.key)
            .map_err(|e| JobError::Permanent(anyhow::Error::new(e)))?;
        run_learned_eval_job(
            &c,
            pushgen_sim::CuboidParams::of(pushgen_sim::Body::new(shape, size)),
            &pushgen_sim::DepthCamera::default(),
            &protocol,
        )
        .map_err(|e| JobError::Permanent(anyhow::Error::new(e)))
    })
    .await
    .map_err(|e| JobError::permanent(format!("evaluation panicked: {e}")))??;
    let record = EvalRecord::new(split, summary)
        .built_from(built_from)
        .with_variant(variant);
    let out = record.write(&ctx.store, ctx.campaign_id()).await?;
    Ok(JobOutcome {
        outputs: vec![out],
        summary_json: record.completion_summary_json(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_train_settings_come_from_the_spec() {
        let spec = pushgen_proto::CampaignSpec::smoke();
        let t = train_job_spec(&spec).unwrap();
        assert_eq!(t.steps, spec.train.unwrap().steps);
        assert_eq!(t.seed, derive_seed(spec.seed, "checkpoints"));
        assert!(train_job_spec(&spec.with_no_train()).is_err());
    }
}

//! The trainer as a service process: `pushgen-trainer serve` runs `pushgen-agent`'s lease
//! loop with a [`TrainerExecutor`], which runs the campaign's `train` jobs (shards read from
//! the artifact store, checkpoints written there and registered with the coordinator as they
//! are taken, resuming from the last one a previous lease published; a DAgger round's
//! starting from its previous round's chosen checkpoint), its `dagger` jobs (the learned
//! policy rolled out, every state it visits labelled by the expert, one shard a job) and its
//! `evaluate(learned, size)` jobs (the same closed-loop harness and trials as the baseline's
//! and the expert's).
//!
//! Which checkpoint of a training a `dagger` job rolls out, the next round starts from and
//! an `evaluate(learned)` job evaluates is one rule, [`select_checkpoint`], applied to the
//! checkpoints of the job's one `train` dependency.

use crate::checkpoint::{Checkpoint, CheckpointError, CheckpointMeta, CheckpointStore, LossPoint};
use crate::data::{DataError, ShardInfo, ShardSource};
use crate::jobs::{TrainJobSpec, run_learned_eval_job, run_train_job, select_checkpoint};
use crate::policy::LearnedPolicy;
use crate::train::{Control, TrainError};
use pushgen_agent::{JobContext, JobError, JobExecutor, JobOutcome, split_of};
use pushgen_artifacts::keys::{
    checkpoint_meta_key, checkpoint_weights_key, checkpoint_weights_key_of_meta,
    parse_checkpoint_key,
};
use pushgen_artifacts::{
    ArtifactKind, ArtifactRef, ArtifactStore, EvalRecord, ShardWriter, read_the_expert,
};
use pushgen_proto::{JobParams, derive_seed, v1};
use pushgen_sim::evaluation::TrialResult;
use pushgen_sim::rollout::{Randomisation, RolloutPlan};
use rayon::prelude::*;
use serde_json::json;
use std::sync::Arc;
use std::sync::atomic::AtomicU64;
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
        vec![
            v1::JobKind::Train,
            v1::JobKind::Evaluate,
            v1::JobKind::Dagger,
        ],
        vec![v1::EvalPolicy::Learned],
    )
}

impl JobExecutor for TrainerExecutor {
    async fn run(&self, ctx: JobContext) -> Result<JobOutcome, JobError> {
        match ctx.params {
            JobParams::Train { round } => train_job(&ctx, round, self.device).await,
            JobParams::Dagger {
                round,
                size,
                sequence_begin,
                sequence_end,
            } => dagger_job(&ctx, round, size, sequence_begin, sequence_end).await,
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

/// The settings of DAgger round `round`'s train job (0: the first training) from the
/// campaign spec. The seed derives from the campaign seed and round 0's key stem
/// (`checkpoints`) in every round: it decides the train/validation split by sequence, so a
/// round validates on no expert sequence its parent trained on (a round's own draws, the
/// shard order and shuffle, change with its dataset). A round trains `[dagger] steps` steps
/// at its learning rate, counted from its parent's step (set when the parent is read).
pub fn train_job_spec(
    spec: &pushgen_proto::CampaignSpec,
    round: u32,
) -> Result<TrainJobSpec, JobError> {
    let t = spec
        .train
        .ok_or_else(|| JobError::permanent("the campaign spec has no [train] section"))?;
    let mut out = TrainJobSpec {
        steps: t.steps,
        batch_size: t.batch_size as usize,
        learning_rate: t.learning_rate,
        checkpoint_every: t.checkpoint_every,
        validation_fraction: t.validation_fraction,
        lr_schedule: t.lr_schedule,
        head: t.head,
        seed: derive_seed(spec.seed, &JobParams::Train { round: 0 }.key_stem()),
        ..TrainJobSpec::default()
    };
    if round > 0 {
        let d = dagger_round_of(spec, round)?;
        out.steps = d.steps;
        out.learning_rate = d.learning_rate_or(t.learning_rate);
        out.checkpoint_every = t.checkpoint_every.min(d.steps);
    }
    Ok(out)
}

/// The spec's DAgger settings, if it has round `round`.
fn dagger_round_of(
    spec: &pushgen_proto::CampaignSpec,
    round: u32,
) -> Result<pushgen_proto::DaggerSpec, JobError> {
    spec.dagger
        .clone()
        .filter(|d| (1..=d.rounds).contains(&round))
        .ok_or_else(|| {
            JobError::permanent(format!(
                "DAgger round {round} is not in the campaign spec ({} rounds)",
                spec.dagger.as_ref().map_or(0, |d| d.rounds)
            ))
        })
}

/// A checkpoint chosen among a job's inputs, with its bytes.
struct ChosenCheckpoint {
    meta: ArtifactRef,
    weights: ArtifactRef,
    meta_bytes: Vec<u8>,
    weights_bytes: Vec<u8>,
}

impl ChosenCheckpoint {
    /// The decoded checkpoint (CPU work: call it off the runtime).
    fn decode(self) -> Result<Checkpoint, JobError> {
        Checkpoint::from_parts(&self.meta_bytes, self.weights_bytes, &self.meta.key)
            .map_err(|e| JobError::Permanent(anyhow::Error::new(e)))
    }
}

/// The checkpoint of the job's `train` dependency that its learned policy is: of the
/// input checkpoints, [`select_checkpoint`]'s by the loss curve of the last one. Read here,
/// on the runtime, so that the store's error keeps its class: a corrupt checkpoint fails the
/// job at once, an unreachable store is retried.
async fn chosen_checkpoint(ctx: &JobContext) -> Result<ChosenCheckpoint, JobError> {
    let metas = ctx.inputs(ArtifactKind::CheckpointMeta)?;
    let weights = ctx.inputs(ArtifactKind::Checkpoint)?;
    let last = metas
        .iter()
        .max_by_key(|r| parse_checkpoint_key(&r.key))
        .ok_or_else(|| JobError::permanent(format!("{} got no checkpoint", ctx.params.stage())))?
        .clone();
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
    let weights_bytes = ctx.store.get_verified(&w).await?.to_vec();
    let meta_bytes = if meta.key == last.key {
        last_bytes.to_vec()
    } else {
        ctx.store.get_verified(&meta).await?.to_vec()
    };
    Ok(ChosenCheckpoint {
        meta,
        weights: w,
        meta_bytes,
        weights_bytes,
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

async fn train_job(ctx: &JobContext, round: u32, device: Device) -> Result<JobOutcome, JobError> {
    let mut spec = train_job_spec(&ctx.spec, round)?;
    let parent = if round > 0 {
        let chosen = chosen_checkpoint(ctx).await?;
        let parent = tokio::task::spawn_blocking(move || chosen.decode())
            .await
            .map_err(|e| {
                JobError::permanent(format!("reading the parent checkpoint panicked: {e}"))
            })??;
        spec.first_step = parent.meta.step;
        Some(parent)
    } else {
        None
    };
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
    // A DAgger round's steps continue its parent's count; its progress is its own steps'.
    let first_step = spec.first_step;
    let outcome = tokio::task::spawn_blocking(move || {
        // The latest loss-curve point: what the coordinator shows until the next one.
        let mut point: Option<LossPoint> = None;
        let r = run_train_job(
            &spec,
            source,
            &mut checkpoints,
            device,
            parent.as_ref(),
            &mut |p| {
                let done = p.step.saturating_sub(first_step);
                let total = p.total_steps.saturating_sub(first_step).max(1);
                reporter.set_progress(done as f64 / total as f64, p.step);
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
            },
        );
        (r, checkpoints)
    })
    .await
    .map_err(|e| JobError::permanent(format!("training panicked: {e}")))?;
    let (result, checkpoints) = outcome;
    // A configuration or a parent checkpoint that does not fit fails the same way on every
    // attempt: no retry, so that its error is the campaign's.
    let outcome = result.map_err(|e| match e {
        TrainError::Config(_) | TrainError::Incompatible { .. } => {
            JobError::Permanent(anyhow::Error::new(e))
        }
        e => JobError::Retryable(anyhow::Error::new(e)),
    })?;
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

/// A `dagger` job: sequences `begin..end` of `size` in DAgger round `round`, each a
/// [`RolloutPlan::learner_rollout`] of the previous round's chosen checkpoint from the
/// round's seeded starts ([`pushgen_proto::CampaignSpec::dagger_protocol`]), under the
/// rollouts' randomisation if the spec has one, labelled by the size's expert; one shard at
/// `shards/dagger-{round}/{size}/{begin:06}-{end:06}.safetensors`. libtorch runs
/// single-threaded per sequence and sequences run on rayon's pool, as learned evaluations do,
/// so the shard's bytes do not depend on the thread count.
async fn dagger_job(
    ctx: &JobContext,
    round: u32,
    size: pushgen_sim::CuboidSize,
    begin: u64,
    end: u64,
) -> Result<JobOutcome, JobError> {
    let d = dagger_round_of(&ctx.spec, round)?;
    if begin >= end || end > u64::from(d.sequences_per_size) {
        return Err(JobError::permanent(format!(
            "sequence range {begin}..{end} is not inside the spec's {} DAgger sequences",
            d.sequences_per_size
        )));
    }
    let body = pushgen_sim::Body::new(ctx.spec.shape, size);
    let solution = Arc::new(read_the_expert(&ctx.store, &ctx.all_inputs()?, body).await?);
    let chosen = chosen_checkpoint(ctx).await?;
    let policy_key = chosen.meta.key.clone();
    let spec = ctx.spec.clone();
    let report = ctx.progress_reporter();
    let lost = ctx.lost_flag();
    let rolled = tokio::task::spawn_blocking(move || {
        let checkpoint = chosen.decode()?;
        let permanent = |e: pushgen_sim::SimError| JobError::Permanent(anyhow::Error::new(e));
        let plan = RolloutPlan::of_expert(
            solution,
            spec.dagger_protocol(size, round),
            spec.rollouts.max_steps as usize,
            spec.rollouts.randomise.unwrap_or(Randomisation::NONE),
        )
        .map_err(permanent)?;
        let before = tch::get_num_threads();
        tch::set_num_threads(1);
        let done = AtomicU64::new(0);
        let pairs = AtomicU64::new(0);
        let total = (end - begin) as f64;
        let rolled: Result<Vec<_>, JobError> = (begin..end)
            .into_par_iter()
            .map_init(
                || LearnedPolicy::from_checkpoint(&checkpoint).map_err(|e| e.to_string()),
                |policy, i| {
                    if lost.load(Ordering::Relaxed) {
                        return Err(JobError::LeaseLost);
                    }
                    let policy = policy
                        .as_mut()
                        .map_err(|e| JobError::permanent(e.clone()))?;
                    let (rollout, trial) = plan.learner_rollout(policy, i).map_err(permanent)?;
                    let n = done.fetch_add(1, Ordering::Relaxed) + 1;
                    let p = pairs.fetch_add(rollout.steps.len() as u64, Ordering::Relaxed);
                    report(n as f64 / total, p + rollout.steps.len() as u64);
                    Ok((rollout, trial))
                },
            )
            .collect();
        tch::set_num_threads(before);
        let rolled = rolled?;
        let mut writer = ShardWriter::new(size, begin, end).in_dagger_round(round);
        for (sequence, (rollout, _)) in (begin..end).zip(&rolled) {
            writer.push_rollout(sequence, rollout)?;
        }
        // A learner's sequence is labelled up to the first state off the expert's grid.
        let off_grid = rolled
            .iter()
            .map(|(rollout, trial)| {
                (trial.pushes + trial.error.is_some() as usize).saturating_sub(rollout.steps.len())
            })
            .sum::<usize>();
        let left_the_grid = rolled
            .iter()
            .filter(|(rollout, trial)| {
                rollout.steps.len() < trial.pushes + trial.error.is_some() as usize
            })
            .count();
        let trials: Vec<TrialResult> = rolled.into_iter().map(|(_, t)| t).collect();
        Ok::<_, JobError>((writer, trials, off_grid, left_the_grid))
    })
    .await
    .map_err(|e| JobError::permanent(format!("the DAgger rollouts panicked: {e}")))??;
    let (writer, trials, off_grid, left_the_grid) = rolled;
    let out = writer.write(&ctx.store, ctx.campaign_id()).await?;
    Ok(JobOutcome {
        summary_json: json!({
            "sequences": end - begin,
            "pairs": out.records,
            "policy": policy_key,
            "learner_reached_goal": trials.iter().filter(|t| t.success).count(),
            "learner_refused_pushes": trials.iter().filter(|t| t.error.is_some()).count(),
            "learner_left_the_expert_grid": left_the_grid,
            "states_off_the_expert_grid_unlabelled": off_grid,
        })
        .to_string(),
        outputs: vec![out],
    })
}

async fn learned_eval_job(
    ctx: &JobContext,
    size: pushgen_sim::CuboidSize,
    split: v1::SizeSplit,
) -> Result<JobOutcome, JobError> {
    let split = split_of(split)?;
    let chosen = chosen_checkpoint(ctx).await?;
    let protocol = ctx.spec.evaluation_protocol(size);
    let shape = ctx.spec.shape;
    let variant = ctx.spec.learned_variant().ok_or_else(|| {
        JobError::permanent("evaluate(learned) in a campaign that does not train")
    })?;
    let built_from = vec![chosen.meta.clone(), chosen.weights.clone()];
    let randomisation = ctx.spec.eval.trial_randomisation();
    let summary = tokio::task::spawn_blocking(move || {
        let c = chosen.decode()?;
        run_learned_eval_job(
            &c,
            pushgen_sim::CuboidParams::of(pushgen_sim::Body::new(shape, size)),
            &pushgen_sim::DepthCamera::default(),
            &randomisation,
            &protocol,
        )
        .map_err(|e| JobError::Permanent(anyhow::Error::new(e)))
    })
    .await
    .map_err(|e| JobError::permanent(format!("evaluation panicked: {e}")))??;
    let record = EvalRecord::new(split, summary)
        .built_from(built_from)
        .with_variant(variant)
        .in_worlds(&randomisation);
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
        let t = train_job_spec(&spec, 0).unwrap();
        assert_eq!(t.steps, spec.train.unwrap().steps);
        assert_eq!(t.seed, derive_seed(spec.seed, "checkpoints"));
        assert_eq!(t.first_step, 0);
        assert!(train_job_spec(&spec.clone().with_no_train(), 0).is_err());
        // No DAgger section: no round 1.
        assert!(train_job_spec(&spec, 1).is_err());
    }

    #[test]
    fn a_dagger_rounds_train_settings_are_the_dagger_sections() {
        let mut spec = pushgen_proto::CampaignSpec::smoke();
        spec.dagger = Some(pushgen_proto::DaggerSpec {
            rounds: 2,
            sequences_per_size: 4,
            sequences_per_job: 2,
            steps: 30,
            learning_rate: Some(2e-4),
            extra_sizes: vec![],
        });
        let t = train_job_spec(&spec, 2).unwrap();
        assert_eq!(t.steps, 30);
        assert_eq!(t.learning_rate, 2e-4);
        // The smoke preset checkpoints every 50 steps: a 30-step round still gets one.
        assert_eq!(t.checkpoint_every, 30);
        // Round 0's seed: the same train/validation split of the expert's sequences.
        assert_eq!(t.seed, derive_seed(spec.seed, "checkpoints"));
        assert_eq!(t.batch_size, 32);
        assert!(train_job_spec(&spec, 3).is_err());
    }
}

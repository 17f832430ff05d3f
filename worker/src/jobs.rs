//! The simulation jobs a worker runs. Each reads its inputs (verified) from the artifact
//! store, computes on the blocking pool (rayon inside), writes its outputs under the
//! campaign's deterministic keys and returns their references. Everything an output holds is
//! a function of the spec and the job's parameters ([`crate::seeds`] and the spec's
//! rollout and evaluation protocols), so a retried job rewrites the same keys with the same
//! bytes.

use crate::seeds;
use anyhow::Context;
use pushgen_agent::{JobContext, JobError, JobExecutor, JobOutcome, split_of};
use pushgen_artifacts::keys::{
    checkpoints_prefix, expert_key, parse_checkpoint_key, transitions_key,
};
use pushgen_artifacts::report::{LossPoint, losses_of_checkpoint_meta};
use pushgen_artifacts::{
    ArtifactKind, ArtifactRef, DatasetCounts, EvalRecord, Manifest, Provenance, RenderedReport,
    ShardWriter, Table1, example_strips, read_the_expert,
};
use pushgen_proto::{JobParams, v1};
use pushgen_sim::baseline::BaselinePolicy;
use pushgen_sim::evaluation::{EvalSummary, TrialWorlds, evaluate_in};
use pushgen_sim::mdp::{
    ExpertPolicy, Solution, TransitionTable, estimate_transitions, merge_chunks, value_iteration,
};
use pushgen_sim::rollout::{Randomisation, Rollout, RolloutPlan};
use pushgen_sim::{Body, CuboidParams, CuboidSize, DepthCamera, PhysicsParams, PushWorld};
use rayon::prelude::*;
use serde_json::json;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

/// Runs `transitions`, `solve`, `rollouts`, `evaluate(baseline|expert)` and `report`.
#[derive(Debug, Clone, Default)]
pub struct SimExecutor;

/// The job kinds and evaluation policies a [`SimExecutor`] runs.
pub fn sim_job_kinds() -> (Vec<v1::JobKind>, Vec<v1::EvalPolicy>) {
    (
        vec![
            v1::JobKind::Transitions,
            v1::JobKind::Solve,
            v1::JobKind::Rollouts,
            v1::JobKind::Evaluate,
            v1::JobKind::Report,
        ],
        vec![v1::EvalPolicy::Baseline, v1::EvalPolicy::Expert],
    )
}

impl JobExecutor for SimExecutor {
    async fn run(&self, ctx: JobContext) -> Result<JobOutcome, JobError> {
        match ctx.params {
            JobParams::Transitions {
                size,
                state_begin,
                state_end,
            } => transitions(&ctx, size, state_begin, state_end).await,
            JobParams::Solve { size } => solve(&ctx, size).await,
            JobParams::Rollouts {
                size,
                sequence_begin,
                sequence_end,
            } => rollouts(&ctx, size, sequence_begin, sequence_end).await,
            JobParams::Evaluate {
                policy: policy @ (v1::EvalPolicy::Baseline | v1::EvalPolicy::Expert),
                size,
                split,
            } => evaluate_job(&ctx, policy, size, split).await,
            JobParams::Report => report(&ctx).await,
            other => Err(JobError::permanent(format!(
                "a pushgen-worker does not run {} jobs (a pushgen-trainer does)",
                other.stage()
            ))),
        }
    }
}

/// Runs CPU-bound work on the blocking pool.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, JobError> + Send + 'static,
) -> Result<T, JobError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| JobError::permanent(format!("the job's computation panicked: {e}")))?
}

fn sim_error(e: impl std::error::Error + Send + Sync + 'static) -> JobError {
    JobError::Permanent(anyhow::Error::new(e))
}

async fn transitions(
    ctx: &JobContext,
    size: CuboidSize,
    begin: u64,
    end: u64,
) -> Result<JobOutcome, JobError> {
    let params = seeds::transition_params(&ctx.spec, size);
    let n = params.space.len() as u64;
    if begin >= end || end > n {
        return Err(JobError::permanent(format!(
            "state range {begin}..{end} is not inside the {n} states of the MDP"
        )));
    }
    let report = ctx.progress_reporter();
    let done = Arc::new(AtomicU64::new(0));
    let table = blocking(move || {
        let total = (end - begin) as f64;
        estimate_transitions(&params, begin as usize..end as usize, &|k| {
            let d = done.fetch_add(k, Ordering::Relaxed) + k;
            report(d as f64 / total, d);
        })
        .map_err(sim_error)
    })
    .await?;
    let entries = table.next.len();
    let bytes = table.to_bytes();
    let key = transitions_key(ctx.campaign_id(), size, begin, end);
    let out = ctx
        .store
        .put(&key, bytes, ArtifactKind::Transitions, end - begin)
        .await?;
    Ok(JobOutcome {
        outputs: vec![out],
        summary_json: json!({ "states": end - begin, "entries": entries }).to_string(),
    })
}

async fn solve(ctx: &JobContext, size: CuboidSize) -> Result<JobOutcome, JobError> {
    let inputs = ctx.inputs(ArtifactKind::Transitions)?;
    if inputs.is_empty() {
        return Err(JobError::permanent("solve got no transition tables"));
    }
    let mut chunks = Vec::with_capacity(inputs.len());
    for r in &inputs {
        let bytes = ctx.store.get_verified(r).await?;
        let t = TransitionTable::from_bytes(&bytes)
            .with_context(|| format!("reading {}", r.key))
            .map_err(JobError::Permanent)?;
        chunks.push(t);
    }
    let expected = seeds::transition_params(&ctx.spec, size);
    if let Some(c) = chunks.iter().find(|c| c.params != expected) {
        return Err(JobError::permanent(format!(
            "a transition chunk ({:?}) was made with other parameters than this campaign's {size} cm MDP",
            c.states
        )));
    }
    chunks.sort_by_key(|c| c.states.start);
    let started = std::time::Instant::now();
    let solve = seeds::solve_params(&ctx.spec);
    let solution = blocking(move || {
        let table = merge_chunks(chunks).map_err(sim_error)?;
        value_iteration(&table, &solve).map_err(sim_error)
    })
    .await?;
    let seconds = started.elapsed().as_secs_f64();
    let out = ctx
        .store
        .put(
            &expert_key(ctx.campaign_id(), size),
            solution.to_bytes(),
            ArtifactKind::Expert,
            solution.values.len() as u64,
        )
        .await?;
    Ok(JobOutcome {
        outputs: vec![out],
        summary_json: json!({
            "states": solution.values.len(),
            "sweeps": solution.sweeps,
            "residual": solution.residual,
            "merge_and_solve_s": seconds,
        })
        .to_string(),
    })
}

/// Loads the expert among the job's inputs and checks it is that of `size` (in the spec's
/// shape).
async fn load_expert(ctx: &JobContext, size: CuboidSize) -> Result<Solution, JobError> {
    let inputs = ctx.all_inputs()?;
    Ok(read_the_expert(&ctx.store, &inputs, Body::new(ctx.spec.shape, size)).await?)
}

/// The nominal world of `body`.
fn world_of(body: Body) -> Result<PushWorld, JobError> {
    PushWorld::new(CuboidParams::of(body), PhysicsParams::default()).map_err(sim_error)
}

/// Rolls the expert out over `sequences` (in parallel, results in order).
pub fn rollouts_of(
    spec: &pushgen_proto::CampaignSpec,
    solution: Arc<Solution>,
    sequences: std::ops::Range<u64>,
    progress: &(dyn Fn(u64) + Sync),
    stop: &(dyn Fn() -> bool + Sync),
) -> Result<Vec<Rollout>, JobError> {
    let size = solution.params.cuboid.size;
    let plan = RolloutPlan::of_expert(
        solution,
        spec.rollout_protocol(size),
        spec.rollouts.max_steps as usize,
        spec.rollouts.randomise.unwrap_or(Randomisation::NONE),
    )
    .map_err(sim_error)?;
    sequences
        .into_par_iter()
        .map_init(
            || plan.renderer(),
            |renderer, i| {
                if stop() {
                    return Err(JobError::LeaseLost);
                }
                let r = plan.rollout(renderer, i).map_err(sim_error)?;
                progress(r.steps.len() as u64);
                Ok(r)
            },
        )
        .collect()
}

async fn rollouts(
    ctx: &JobContext,
    size: CuboidSize,
    begin: u64,
    end: u64,
) -> Result<JobOutcome, JobError> {
    if begin >= end || end > u64::from(ctx.spec.rollouts.sequences_per_size) {
        return Err(JobError::permanent(format!(
            "sequence range {begin}..{end} is not inside the spec's {} sequences",
            ctx.spec.rollouts.sequences_per_size
        )));
    }
    let solution = Arc::new(load_expert(ctx, size).await?);
    let spec = ctx.spec.clone();
    let report = ctx.progress_reporter();
    let lost = ctx.lost_flag();
    let writer = blocking(move || {
        let done = AtomicU64::new(0);
        let samples = AtomicU64::new(0);
        let total = (end - begin) as f64;
        let rolled = rollouts_of(
            &spec,
            solution,
            begin..end,
            &|steps| {
                let d = done.fetch_add(1, Ordering::Relaxed) + 1;
                let s = samples.fetch_add(steps, Ordering::Relaxed) + steps;
                report(d as f64 / total, s);
            },
            &|| lost.load(Ordering::Relaxed),
        )?;
        let mut writer = ShardWriter::new(size, begin, end);
        for (seq, rollout) in (begin..end).zip(&rolled) {
            writer.push_rollout(seq, rollout)?;
        }
        let reached = rolled.iter().filter(|r| r.reached_goal).count();
        Ok((writer, reached))
    })
    .await?;
    let (writer, reached) = writer;
    let out = writer.write(&ctx.store, ctx.campaign_id()).await?;
    Ok(JobOutcome {
        summary_json: json!({
            "sequences": end - begin,
            "pairs": out.records,
            "reached_goal": reached,
        })
        .to_string(),
        outputs: vec![out],
    })
}

/// Evaluates the baseline or an expert on `size` (in the spec's shape) with the campaign's
/// protocol.
pub fn evaluate_sim_policy(
    spec: &pushgen_proto::CampaignSpec,
    size: CuboidSize,
    expert: Option<Arc<Solution>>,
) -> Result<EvalSummary, JobError> {
    let body = Body::new(spec.shape, size);
    let world = world_of(body)?;
    let worlds = TrialWorlds::randomised(
        &world,
        DepthCamera::default(),
        spec.eval.trial_randomisation(),
    )
    .map_err(sim_error)?;
    let protocol = spec.evaluation_protocol(size);
    Ok(match expert {
        Some(solution) => evaluate_in(&worlds, || ExpertPolicy::new(solution.clone()), &protocol),
        None => evaluate_in(&worlds, || BaselinePolicy::new(body), &protocol),
    })
}

async fn evaluate_job(
    ctx: &JobContext,
    policy: v1::EvalPolicy,
    size: CuboidSize,
    split: v1::SizeSplit,
) -> Result<JobOutcome, JobError> {
    let split = split_of(split)?;
    let expert = match policy {
        v1::EvalPolicy::Expert => Some(Arc::new(load_expert(ctx, size).await?)),
        _ => None,
    };
    let built_from = match policy {
        v1::EvalPolicy::Expert => ctx.inputs(ArtifactKind::Expert)?,
        _ => Vec::new(),
    };
    let spec = ctx.spec.clone();
    let summary = blocking(move || evaluate_sim_policy(&spec, size, expert)).await?;
    let mut record = EvalRecord::new(split, summary)
        .built_from(built_from)
        .in_worlds(&ctx.spec.eval.trial_randomisation());
    if let (v1::EvalPolicy::Expert, Some(variant)) = (policy, ctx.spec.expert_variant()) {
        record = record.with_variant(variant);
    }
    let out = record.write(&ctx.store, ctx.campaign_id()).await?;
    Ok(JobOutcome {
        outputs: vec![out],
        summary_json: record.completion_summary_json(),
    })
}

async fn report(ctx: &JobContext) -> Result<JobOutcome, JobError> {
    let inputs: Vec<ArtifactRef> = ctx.all_inputs()?;
    let swept = sweep_unregistered_checkpoints(ctx, &inputs).await?;
    let mut records = Vec::new();
    for r in inputs.iter().filter(|r| r.kind == ArtifactKind::Eval) {
        records.push(EvalRecord::read(&ctx.store, r).await?);
    }
    // Every input came from a completed job; the lease carries no producer ids, so the
    // manifest names the producing stage by its key instead.
    let spec_json = serde_json::to_value(&ctx.spec)
        .map_err(|e| JobError::permanent(format!("spec JSON: {e}")))?;
    let mut listed: Vec<(String, ArtifactRef)> = inputs
        .iter()
        .map(|r| (producer_of(ctx.campaign_id(), &r.key), r.clone()))
        .collect();
    let partial = Manifest::build(ctx.campaign_id(), spec_json.clone(), listed.clone())?;
    let dataset: DatasetCounts = partial.dataset_counts();
    let provenance = Provenance {
        spec_toml: ctx.spec.to_toml(),
        dataset_sha256: (dataset.shards > 0).then(|| partial.dataset_sha256()),
    };
    let table = Table1::build(&records, dataset, &provenance)?;
    let losses = final_loss_curve(ctx, &inputs, &records).await?;
    let batch_size = ctx.spec.train.map_or(0, |t| u64::from(t.batch_size));
    let rendered = RenderedReport::render(
        table,
        &provenance,
        example_strips(&records)?,
        losses.as_deref().map(|l| (l, batch_size)),
    )?;
    let report_refs = rendered.write(&ctx.store, ctx.campaign_id()).await?;
    listed.extend(
        report_refs
            .iter()
            .map(|r| ("report".to_string(), r.clone())),
    );
    let manifest = Manifest::build(ctx.campaign_id(), spec_json, listed)?;
    let manifest_ref = manifest.write(&ctx.store).await?;
    let markdown = rendered.table.to_markdown();
    let table_json: serde_json::Value = serde_json::from_slice(&rendered.table.to_json_bytes())
        .map_err(|e| JobError::permanent(format!("table JSON: {e}")))?;
    let mut outputs = report_refs;
    outputs.push(manifest_ref);
    Ok(JobOutcome {
        outputs,
        summary_json: json!({ "markdown": markdown, "json": table_json, "swept": swept })
            .to_string(),
    })
}

/// The loss curve the report plots, if the campaign trained: that of the training run whose
/// checkpoint the learned column evaluated, read from the run's last checkpoint. A run is the
/// checkpoints of one `train` job, which share `training.first_step`; DAgger rounds write
/// theirs beside round 0's, and a round that continued an early checkpoint can end below
/// round 0's last step, so the highest step alone could be another round's. With no learned
/// column, the highest step's.
async fn final_loss_curve(
    ctx: &JobContext,
    inputs: &[ArtifactRef],
    records: &[EvalRecord],
) -> Result<Option<Vec<LossPoint>>, JobError> {
    let mut metas: Vec<&ArtifactRef> = inputs
        .iter()
        .filter(|r| r.kind == ArtifactKind::CheckpointMeta)
        .collect();
    metas.sort_by_key(|r| (parse_checkpoint_key(&r.key), r.key.clone()));
    let first_step_of = |json: &[u8]| {
        serde_json::from_slice::<serde_json::Value>(json)
            .ok()
            .and_then(|v| v["training"]["first_step"].as_u64())
            .unwrap_or(0)
    };
    let evaluated = records
        .iter()
        .filter(|r| r.summary.policy == "learned")
        .flat_map(|r| &r.policy_artifacts)
        .find(|a| a.kind == ArtifactKind::CheckpointMeta);
    // Records name their artifacts below the campaign's prefix, the inputs in full.
    let evaluated = evaluated.and_then(|e| {
        metas
            .iter()
            .find(|m| pushgen_artifacts::keys::campaign_relative_key(&m.key) == e.key)
    });
    let run = match evaluated {
        Some(e) => Some(first_step_of(&ctx.store.get_verified(e).await?)),
        None => None,
    };
    for meta in metas.iter().rev() {
        let json = ctx.store.get_verified(meta).await?;
        if run.is_none_or(|r| first_step_of(&json) == r) {
            return Ok(Some(losses_of_checkpoint_meta(&meta.key, &json)?));
        }
    }
    Ok(None)
}

/// Deletes every object under the campaign's `checkpoints/` that no registered artifact
/// names, and returns their keys. Those are the checkpoints of train attempts whose lease was
/// lost (a zombie trainer, or one killed between writing a checkpoint and registering it):
/// checkpoint keys carry their content's hash (training depends on the thread count), so
/// such attempts write beside the registered ones instead of over them. The report job runs
/// last, once the train job and everything reading its checkpoints have succeeded, and its
/// inputs are every registered artifact of the campaign.
async fn sweep_unregistered_checkpoints(
    ctx: &JobContext,
    registered: &[ArtifactRef],
) -> Result<Vec<String>, JobError> {
    let registered: std::collections::BTreeSet<&str> =
        registered.iter().map(|r| r.key.as_str()).collect();
    let mut swept = Vec::new();
    for object in ctx
        .store
        .list(&checkpoints_prefix(ctx.campaign_id()))
        .await?
    {
        if !registered.contains(object.key.as_str()) {
            ctx.store.delete(&object.key).await?;
            tracing::info!(key = %object.key, "deleted an unregistered checkpoint");
            swept.push(object.key);
        }
    }
    Ok(swept)
}

/// The stage that wrote `key` (its first path component under the campaign prefix).
fn producer_of(campaign_id: &str, key: &str) -> String {
    let rest = key
        .strip_prefix(&pushgen_artifacts::keys::campaign_prefix(campaign_id))
        .unwrap_or(key);
    rest.split('/').next().unwrap_or(rest).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;
    use pushgen_artifacts::keys::{campaign_prefix, eval_key, shard_key};

    /// Jobs are named by their key stem (`pushgen_proto::JobParams::key_stem`); what they
    /// write is keyed by `pushgen_artifacts::keys`. For the jobs with one output the two must
    /// agree, so that a job's name says where its output lies and `producer_of` finds it.
    #[test]
    fn key_stems_name_the_storage_keys() {
        let c = "c7";
        let size = CuboidSize::parse_cm("6x14").unwrap();
        let stored =
            |p: &JobParams, ext: &str| format!("{}{}{ext}", campaign_prefix(c), p.key_stem());
        let t = JobParams::Transitions {
            size,
            state_begin: 4096,
            state_end: 8192,
        };
        assert_eq!(stored(&t, ".pgt"), transitions_key(c, size, 4096, 8192));
        let s = JobParams::Solve { size };
        assert_eq!(stored(&s, ".pge"), expert_key(c, size));
        let r = JobParams::Rollouts {
            size,
            sequence_begin: 50,
            sequence_end: 100,
        };
        assert_eq!(stored(&r, ".safetensors"), shard_key(c, size, 50, 100));
        let e = JobParams::Evaluate {
            policy: v1::EvalPolicy::Learned,
            size,
            split: v1::SizeSplit::Training,
        };
        assert_eq!(stored(&e, ".json"), eval_key(c, "learned", size));
        assert_eq!(producer_of(c, &shard_key(c, size, 50, 100)), "shards");
        assert_eq!(producer_of(c, &eval_key(c, "expert", size)), "eval");
    }

    /// A campaign's shape reaches every job that builds a world: the transitions' parameters
    /// (so its expert), the baseline's evaluation and its record.
    #[test]
    fn the_spec_shape_reaches_the_jobs_worlds() {
        let mut spec = pushgen_proto::CampaignSpec::smoke();
        spec.eval.trials_per_size = 2;
        let size = spec.training_sizes[0];
        for shape in pushgen_sim::Shape::ALL {
            spec.shape = shape;
            assert_eq!(seeds::transition_params(&spec, size).cuboid.shape, shape);
            let summary = evaluate_sim_policy(&spec, size, None).unwrap();
            assert_eq!(summary.shape, shape);
            assert_eq!(summary.trials, 2);
        }
    }

    /// `[eval.randomise]` puts each of a campaign's trials in the world drawn for its index:
    /// the job's summary is the harness's in those worlds, not the nominal world's.
    #[test]
    fn the_spec_eval_randomisation_gives_each_trial_its_drawn_world() {
        let mut spec = pushgen_proto::CampaignSpec::smoke();
        spec.eval.trials_per_size = 6;
        let size = spec.training_sizes[0];
        let nominal = evaluate_sim_policy(&spec, size, None).unwrap();
        let randomisation = Randomisation {
            table_friction: [0.5, 1.5],
            mass: [0.5, 2.0],
            centre_of_mass_shift: 0.5,
            ..Randomisation::NONE
        };
        spec.eval.randomise = Some(randomisation);
        let randomised = evaluate_sim_policy(&spec, size, None).unwrap();
        let body = Body::new(spec.shape, size);
        let world = world_of(body).unwrap();
        let worlds =
            TrialWorlds::randomised(&world, DepthCamera::default(), randomisation).unwrap();
        let expected = evaluate_in(
            &worlds,
            || BaselinePolicy::new(body),
            &spec.evaluation_protocol(size),
        );
        assert_eq!(randomised, expected);
        assert_ne!(
            randomised.results, nominal.results,
            "friction, mass and centre of mass drawn per trial change where the pushes lead"
        );
    }
}

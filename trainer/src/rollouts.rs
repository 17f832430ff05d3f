//! Expert data for training without the service: build an MDP expert with `pushgen_sim::mdp`,
//! roll it out from random initial scenes with `pushgen_sim::rollout::expert_rollout` (the
//! rollout the workers' `rollouts` jobs run, with its rules for a start in the goal and a
//! refused push), and write the shards and the manifest into a local artifact directory the
//! way a campaign does: `ShardWriter::write` at `campaigns/{id}/shards/...` and
//! `Manifest::write` at `campaigns/{id}/manifest.json`. `pushgen-trainer gen-data`, the tests
//! and the architecture measurements use it; `train --data` reads the result like a
//! campaign's artifacts.
//!
//! Sequence `i` of a size starts from `pushgen_sim::evaluation::initial_scene` with the
//! data seed (so starts follow the evaluation protocol's distribution but, with a seed other
//! than the evaluation's, not its scenes).

use pushgen_artifacts::keys::size_label;
use pushgen_artifacts::{ArtifactStore, Manifest, ShardWriter};
use pushgen_sim::evaluation::EvalProtocol;
use pushgen_sim::mdp::{self, MdpError, Solution, StateSpace, TransitionParams};
use pushgen_sim::rollout::{Randomisation, Rollout, RolloutPlan};
use pushgen_sim::{CuboidParams, CuboidSize, PhysicsParams, SimError};
use rayon::prelude::*;
use serde::Serialize;
use std::path::Path;
use std::sync::Arc;

/// Why rollouts could not be generated.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    /// Building the expert failed.
    #[error(transparent)]
    Mdp(#[from] MdpError),
    /// The world could not be built.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// The world refused a push of a sequence (see `pushgen_sim::rollout`).
    #[error("sequence {sequence} of {size}: {source}")]
    Rollout {
        /// The size, as keys write it.
        size: String,
        /// The sequence.
        sequence: u64,
        /// The world's refusal.
        source: SimError,
    },
    /// A record was refused by the shard writer, or the artifact directory refused a write.
    #[error(transparent)]
    Artifact(#[from] pushgen_artifacts::Error),
    /// The runtime the artifact store's writes run on could not be started.
    #[error("cannot start the runtime for the artifact writes: {0}")]
    Runtime(std::io::Error),
}

/// The state space of a quick expert: 2 cm cells over +-32 cm, 36 orientation bins (36,864
/// states; about a quarter of the default's sampling time).
pub fn coarse_space() -> StateSpace {
    StateSpace {
        cell: 0.02,
        ..StateSpace::default()
    }
}

/// Builds the expert of `size` on `space` with `samples` per state-action.
pub fn build_expert(
    size: CuboidSize,
    space: StateSpace,
    samples: usize,
    seed: u64,
) -> Result<Solution, RolloutError> {
    let params = TransitionParams {
        cuboid: CuboidParams::new(size),
        physics: PhysicsParams::default(),
        space,
        samples,
        seed,
        randomisation: pushgen_sim::evaluation::Randomisation::NONE,
    };
    params.validate()?;
    let table = mdp::estimate_transitions(&params, 0..space.len(), &|_| {})?;
    Ok(mdp::value_iteration(&table, &mdp::SolveParams::default())?)
}

/// Rolls the expert out for sequences `begin..end` (in parallel, in order) and returns them
/// as one shard, recorded as a rollouts job records them.
pub fn rollout_shard(
    solution: &Arc<Solution>,
    seed: u64,
    begin: u64,
    end: u64,
    max_steps: usize,
) -> Result<ShardWriter, RolloutError> {
    let cuboid = solution.params.cuboid;
    let protocol = EvalProtocol {
        seed,
        ..EvalProtocol::default()
    };
    let plan = RolloutPlan::of_expert(solution.clone(), protocol, max_steps, Randomisation::NONE)?;
    let rollouts: Vec<Rollout> = (begin..end)
        .into_par_iter()
        .map_init(
            || plan.renderer(),
            |renderer, sequence| {
                plan.rollout(renderer, sequence)
                    .map_err(|source| RolloutError::Rollout {
                        size: size_label(cuboid.size),
                        sequence,
                        source,
                    })
            },
        )
        .collect::<Result<_, _>>()?;
    let mut shard = ShardWriter::new(cuboid.size, begin, end);
    for (sequence, rollout) in (begin..end).zip(&rollouts) {
        shard.push_rollout(sequence, rollout)?;
    }
    Ok(shard)
}

/// What [`generate`] is asked for (recorded as the manifest's `spec`).
#[derive(Debug, Clone, Serialize)]
pub struct GenerateSpec {
    /// The campaign id the artifacts are written under (`campaigns/{id}/`).
    pub campaign_id: String,
    /// Cuboid sizes.
    pub sizes: Vec<CuboidSize>,
    /// Sequences per size.
    pub sequences: u64,
    /// Sequences per shard.
    pub sequences_per_shard: u64,
    /// Expert state space.
    pub space: StateSpace,
    /// Transition samples per state-action.
    pub samples: usize,
    /// Seed of the expert's transitions.
    pub expert_seed: u64,
    /// Seed of the initial scenes.
    pub data_seed: u64,
    /// Pushes allowed per sequence.
    pub max_steps: usize,
}

/// The producer every generated artifact's manifest entry names (where a campaign's entries
/// name the stage of the job that wrote them).
const GENERATOR: &str = "gen-data";

/// Builds each size's expert and writes its shards and then the manifest into the artifact
/// directory `root` (created if missing), under `campaigns/{spec.campaign_id}/`. Returns the
/// manifest. `log` hears one line per size. The writes block on a runtime of their own, so
/// call it from synchronous code, not from inside a tokio runtime.
pub fn generate(
    root: &Path,
    spec: &GenerateSpec,
    log: &mut dyn FnMut(&str),
) -> Result<Manifest, RolloutError> {
    let url = root
        .to_str()
        .ok_or_else(|| pushgen_artifacts::Error::InvalidUrl {
            url: root.display().to_string(),
            reason: "the artifact directory's path is not UTF-8".into(),
        })?;
    let store = ArtifactStore::open(url)?;
    // The store's writes are async (object_store); this tool is not.
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(RolloutError::Runtime)?;
    let mut written = Vec::new();
    for &size in &spec.sizes {
        let t0 = std::time::Instant::now();
        let solution = Arc::new(build_expert(
            size,
            spec.space,
            spec.samples,
            spec.expert_seed,
        )?);
        let built = t0.elapsed().as_secs_f64();
        let mut records = 0;
        let mut begin = 0;
        while begin < spec.sequences {
            let end = (begin + spec.sequences_per_shard.max(1)).min(spec.sequences);
            let shard = rollout_shard(&solution, spec.data_seed, begin, end, spec.max_steps)?;
            records += shard.len();
            let reference = runtime.block_on(shard.write(&store, &spec.campaign_id))?;
            written.push((GENERATOR.to_string(), reference));
            begin = end;
        }
        log(&format!(
            "{}: expert {built:.1} s, {} sequences, {records} pairs, {:.1} s",
            size_label(size),
            spec.sequences,
            t0.elapsed().as_secs_f64()
        ));
    }
    let spec_json = serde_json::to_value(spec).expect("a generate spec serialises");
    let manifest = Manifest::build(&spec.campaign_id, spec_json, written)?;
    runtime.block_on(manifest.write(&store))?;
    Ok(manifest)
}

//! Expert rollouts rendered into shards, for training without the service: build an MDP
//! expert with `pushgen_sim::mdp`, roll it out from random initial scenes, record what the
//! depth camera sees and what the expert does. `pushgen-trainer gen-data`, the tests and the
//! architecture measurements use it; in a campaign the workers' `rollouts` jobs write the
//! shards.
//!
//! Sequence `i` of a size starts from `pushgen_sim::evaluation::initial_scene` with the
//! data seed (so starts follow the evaluation protocol's distribution but, with a seed other
//! than the evaluation's, not its scenes) and runs until the cuboid is in the goal region or
//! `max_steps` pushes were made (or the world refuses a push). Every step records the
//! observation before the push.

use crate::data::{DirShardSource, ShardInfo, hex};
use pushgen_artifacts::keys::size_label;
use pushgen_artifacts::shard::state_vector;
use pushgen_artifacts::{ShardRecord, ShardWriter};
use pushgen_sim::evaluation::{EvalProtocol, initial_scene};
use pushgen_sim::geometry::in_goal_region;
use pushgen_sim::mdp::{self, ExpertPolicy, MdpError, Solution, StateSpace, TransitionParams};
use pushgen_sim::{
    CuboidParams, CuboidSize, DepthCamera, Observation, PhysicsParams, PushWorld, Renderer,
    SimError,
};
use rayon::prelude::*;
use sha2::{Digest, Sha256};
use std::path::Path;
use std::sync::Arc;

/// Why rollouts could not be generated.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    /// Building the expert failed.
    #[error(transparent)]
    Mdp(#[from] MdpError),
    /// The world refused a push.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// A record was refused by the shard writer.
    #[error(transparent)]
    Shard(#[from] pushgen_artifacts::Error),
    /// A file could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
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
    };
    params.validate()?;
    let table = mdp::estimate_transitions(&params, 0..space.len(), &|_| {})?;
    Ok(mdp::value_iteration(&table, &mdp::SolveParams::default())?)
}

/// One recorded step of a sequence (owned, so sequences can be rolled out in parallel).
struct Step {
    observation: Vec<f32>,
    action: [f32; 2],
    state: [f32; 5],
    state_index: i64,
    q_values: [f32; mdp::ACTIONS],
    step: i64,
}

/// Rolls the expert out for sequences `begin..end` and returns them as one shard.
pub fn rollout_shard(
    solution: &Arc<Solution>,
    seed: u64,
    begin: u64,
    end: u64,
    max_steps: usize,
) -> Result<ShardWriter, RolloutError> {
    let cuboid = solution.params.cuboid;
    let world = PushWorld::new(cuboid, PhysicsParams::default())?;
    let protocol = EvalProtocol {
        seed,
        ..EvalProtocol::default()
    };
    let space = solution.params.space;
    let sequences: Vec<Vec<Step>> = (begin..end)
        .into_par_iter()
        .map(|seq| {
            let mut out = Vec::new();
            let expert = ExpertPolicy::new(solution.clone());
            let mut renderer = Renderer::new(DepthCamera::default(), cuboid);
            let mut obs = Observation::empty(0, 0);
            let mut scene = initial_scene(&world, &protocol, seq as usize);
            for step in 0..max_steps {
                renderer.observe_into(&scene, None, &mut obs);
                let d = expert.action(&scene).displacement(cuboid.size, &scene);
                let rel = scene.fingertip - scene.cuboid.centre();
                let (s, _) = space.discretise(rel, scene.cuboid.ori_deg());
                let mut q_values = [0f32; mdp::ACTIONS];
                q_values.copy_from_slice(&solution.q[s * mdp::ACTIONS..(s + 1) * mdp::ACTIONS]);
                out.push(Step {
                    observation: obs.data.clone(),
                    action: [d.x as f32, d.y as f32],
                    state: state_vector(&scene),
                    state_index: s as i64,
                    q_values,
                    step: step as i64,
                });
                // A push the world refuses (the fingertip starting too deep inside the
                // cuboid) ends the sequence; the records before it are still the expert's.
                match world.push(&scene, d) {
                    Ok(o) => scene = o.after,
                    Err(_) => break,
                }
                if in_goal_region(scene.cuboid.ori_deg()) {
                    break;
                }
            }
            out
        })
        .collect();
    let mut shard = ShardWriter::new(cuboid.size, begin, end);
    for (seq, steps) in (begin..end).zip(&sequences) {
        for st in steps {
            shard.push(&ShardRecord {
                observation: &st.observation,
                action: st.action,
                state: st.state,
                state_index: st.state_index,
                q_values: st.q_values,
                sequence_id: seq as i64,
                step_id: st.step,
            })?;
        }
    }
    Ok(shard)
}

/// Writes `shard` under `root` at its contract key (relative to the campaign prefix:
/// `shards/{size}/{begin:06}-{end:06}.safetensors`) and returns its listing.
pub fn write_shard(root: &Path, shard: &ShardWriter) -> Result<ShardInfo, RolloutError> {
    let m = shard.meta();
    let key = format!(
        "shards/{}/{:06}-{:06}.safetensors",
        m.size_label, m.sequence_begin, m.sequence_end
    );
    let bytes = shard.to_bytes();
    let path = root.join(&key);
    let io = |source| RolloutError::Io {
        path: path.display().to_string(),
        source,
    };
    std::fs::create_dir_all(path.parent().unwrap_or(root)).map_err(io)?;
    std::fs::write(&path, &bytes).map_err(io)?;
    Ok(ShardInfo {
        key,
        size_bytes: bytes.len() as u64,
        sha256: hex(&Sha256::digest(&bytes)),
        records: shard.len() as u64,
    })
}

/// What [`generate`] is asked for.
#[derive(Debug, Clone)]
pub struct GenerateSpec {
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

/// Builds each size's expert, writes its shards under `root` and `root/manifest.json`, and
/// returns the listing. `log` hears one line per size.
pub fn generate(
    root: &Path,
    spec: &GenerateSpec,
    log: &mut dyn FnMut(&str),
) -> Result<Vec<ShardInfo>, RolloutError> {
    let mut shards = Vec::new();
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
            shards.push(write_shard(root, &shard)?);
            begin = end;
        }
        log(&format!(
            "{}: expert {built:.1} s, {} sequences, {records} pairs, {:.1} s",
            size_label(size),
            spec.sequences,
            t0.elapsed().as_secs_f64()
        ));
    }
    DirShardSource::write_manifest(root, &shards).map_err(|source| RolloutError::Io {
        path: root.join("manifest.json").display().to_string(),
        source,
    })?;
    Ok(shards)
}

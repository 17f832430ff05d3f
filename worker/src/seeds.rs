//! Seeds and sim settings of the jobs, derived from the campaign spec alone (the service
//! contract's "Determinism and seeds"): every job of a size shares the per-size seeds below,
//! so chunked work merges to what one run would give and every policy of an `evaluate` stage
//! sees the same trials.
//!
//! | what | seed |
//! | --- | --- |
//! | transition samples of a size | `derive_seed(seed, "transitions/{size}")` |
//! | initial scene of rollout sequence `i` of a size | stream `i` of `derive_seed(seed, "shards/{size}")` |
//! | evaluation trials of a size (every policy) | `derive_seed(seed, "eval/{size}")` |

use pushgen_proto::{CampaignSpec, derive_seed};
use pushgen_sim::evaluation::EvalProtocol;
use pushgen_sim::mdp::TransitionParams;
use pushgen_sim::{CuboidParams, CuboidSize, PhysicsParams};

/// The transition parameters of `size` in `spec` (every `transitions` chunk of the size).
pub fn transition_params(spec: &CampaignSpec, size: CuboidSize) -> TransitionParams {
    TransitionParams {
        cuboid: CuboidParams::new(size),
        physics: PhysicsParams::default(),
        space: spec.mdp.state_space(),
        samples: spec.mdp.samples_per_state_action as usize,
        seed: derive_seed(spec.seed, &format!("transitions/{size}")),
    }
}

/// The protocol of the initial scenes of `size`'s rollout sequences: sequence `i` starts from
/// `initial_scene(world, &protocol, i)`, the evaluation's distribution with its own seed.
pub fn rollout_protocol(spec: &CampaignSpec, size: CuboidSize) -> EvalProtocol {
    EvalProtocol {
        trials: spec.rollouts.sequences_per_size as usize,
        seed: derive_seed(spec.seed, &format!("shards/{size}")),
        push_budget: spec.rollouts.max_steps as usize,
        ..EvalProtocol::default()
    }
}

/// The evaluation protocol of `size`, the same for every policy.
pub fn evaluation_protocol(spec: &CampaignSpec, size: CuboidSize) -> EvalProtocol {
    EvalProtocol {
        trials: spec.eval.trials_per_size as usize,
        seed: derive_seed(spec.seed, &format!("eval/{size}")),
        push_budget: spec.eval.push_budget as usize,
        ..EvalProtocol::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_depend_on_the_size_and_the_campaign_seed_only() {
        let spec = CampaignSpec::smoke();
        let size = spec.training_sizes[0];
        let other = CuboidSize::from_cm(4.0, 10.0).unwrap();
        assert_eq!(
            transition_params(&spec, size),
            transition_params(&spec, size)
        );
        assert_ne!(
            transition_params(&spec, size).seed,
            transition_params(&spec, other).seed
        );
        let reseeded = CampaignSpec {
            seed: 2,
            ..spec.clone()
        };
        assert_ne!(
            evaluation_protocol(&spec, size).seed,
            evaluation_protocol(&reseeded, size).seed
        );
        // Rollouts and evaluations never share initial scenes.
        assert_ne!(
            rollout_protocol(&spec, size).seed,
            evaluation_protocol(&spec, size).seed
        );
        assert_eq!(
            evaluation_protocol(&spec, size).trials,
            spec.eval.trials_per_size as usize
        );
    }
}

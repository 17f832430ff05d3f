//! The MDP settings of the `transitions` and `solve` jobs, derived from the campaign spec
//! alone (the service contract's "Determinism and seeds"): every chunk of a size samples from
//! the per-size seed `derive_seed(seed, "transitions/{size}")`, so the chunks merge to what
//! one run would give. The rollout and evaluation protocols, which the trainer shares, are
//! [`CampaignSpec::rollout_protocol`] and [`CampaignSpec::evaluation_protocol`].

use pushgen_proto::{CampaignSpec, derive_seed};
use pushgen_sim::mdp::{SolveParams, TransitionParams};
use pushgen_sim::{Body, CuboidParams, CuboidSize, PhysicsParams};

/// The transition parameters of `size` in `spec` (every `transitions` chunk of the size), for
/// the spec's shape.
pub fn transition_params(spec: &CampaignSpec, size: CuboidSize) -> TransitionParams {
    TransitionParams {
        cuboid: CuboidParams::of(Body::new(spec.shape, size)),
        physics: PhysicsParams::default(),
        space: spec.mdp.state_space(),
        samples: spec.mdp.samples_per_state_action as usize,
        seed: derive_seed(spec.seed, &format!("transitions/{size}")),
        randomisation: spec.mdp.randomise.unwrap_or_default(),
    }
}

/// How the `solve` job of every size runs value iteration: the spec's `[mdp] cost`, the
/// simulator's discount and stopping rule.
pub fn solve_params(spec: &CampaignSpec) -> SolveParams {
    SolveParams {
        cost: spec.mdp.cost,
        ..SolveParams::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The seed is pinned to a value computed outside Rust (sha256 of the little-endian seed
    /// and `transitions/{size}`, first 8 bytes little-endian); the space and samples come from the spec.
    #[test]
    fn transition_params_come_from_the_spec_and_a_per_size_seed() {
        let spec = CampaignSpec::smoke();
        let size = spec.training_sizes[0];
        let params = transition_params(&spec, size);
        assert_eq!(params.seed, 5_517_663_976_894_419_315);
        assert_eq!(params.cuboid.size, size);
        // The smoke MDP: 2 cm cells over +-24 cm, 12 orientation bins, 2 samples.
        assert_eq!(params.space.len(), 24 * 24 * 12);
        assert_eq!(params.samples, 2);
        let other = CuboidSize::from_cm(4.0, 10.0).unwrap();
        assert_eq!(
            transition_params(&spec, other).seed,
            15_964_401_610_808_839_762
        );
        let reseeded = CampaignSpec { seed: 2, ..spec };
        assert_eq!(
            transition_params(&reseeded, size).seed,
            9_687_531_487_394_353_260
        );
    }

    /// The solve job charges what the spec's `[mdp] cost` names, with the simulator's
    /// discount and stopping rule.
    #[test]
    fn solve_params_take_the_cost_from_the_spec() {
        let mut spec = CampaignSpec::smoke();
        assert_eq!(solve_params(&spec), SolveParams::default());
        spec.mdp.cost = pushgen_proto::PushCost::PerTravel;
        let travel = solve_params(&spec);
        assert_eq!(travel.cost, pushgen_sim::mdp::PushCost::PerTravel);
        assert_eq!(travel.discount, SolveParams::default().discount);
    }
}

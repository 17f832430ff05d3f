//! How the MDP expert is charged for a push: the paper's -1 per push, or -1 per 3 cm of
//! commanded fingertip travel. The spec's `[mdp] cost` names it, the `solve` job and
//! `pushgen expert build --cost` apply it (`pushgen_sim::mdp::SolveParams::cost`).

use serde::{Deserialize, Serialize};

/// Reward (cost) of a push under [`PushCost::PerPush`], and of [`TRAVEL_COST_UNIT_M`] of
/// travel under [`PushCost::PerTravel`].
pub const PUSH_REWARD: f64 = -1.0;
/// Travel that [`PushCost::PerTravel`] charges [`PUSH_REWARD`] for, m: the paper's longest
/// push, so a 3 cm push costs what every push costs under [`PushCost::PerPush`].
pub const TRAVEL_COST_UNIT_M: f64 = 0.03;

/// How value iteration charges a push.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PushCost {
    /// The paper's reward: -1 for every push, whatever its length.
    #[default]
    PerPush,
    /// -1 per [`TRAVEL_COST_UNIT_M`] of the action's commanded fingertip travel.
    PerTravel,
}

impl PushCost {
    /// The reward of a push whose commanded fingertip travel is `commanded_travel_m`.
    pub fn reward(self, commanded_travel_m: f64) -> f64 {
        match self {
            PushCost::PerPush => PUSH_REWARD,
            PushCost::PerTravel => PUSH_REWARD * commanded_travel_m / TRAVEL_COST_UNIT_M,
        }
    }

    /// The name a spec and the command line give it: `per-push` or `per-travel`.
    pub fn name(self) -> &'static str {
        match self {
            PushCost::PerPush => "per-push",
            PushCost::PerTravel => "per-travel",
        }
    }

    /// The cost named `name` (empty is the paper's `per-push`, as an older spec on the wire
    /// leaves it); `None` for any other name.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "" | "per-push" => Some(PushCost::PerPush),
            "per-travel" => Some(PushCost::PerTravel),
            _ => None,
        }
    }

    /// Whether this is the paper's cost (a spec that leaves `cost` out).
    pub fn is_paper(&self) -> bool {
        *self == PushCost::PerPush
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_travel_charges_a_3_cm_push_what_every_push_costs_per_push() {
        assert_eq!(PushCost::PerPush.reward(0.01), PUSH_REWARD);
        assert_eq!(PushCost::PerTravel.reward(0.03), PUSH_REWARD);
        assert!((PushCost::PerTravel.reward(0.01) - PUSH_REWARD / 3.0).abs() < 1e-12);
        assert_eq!(PushCost::default(), PushCost::PerPush);
        for c in [PushCost::PerPush, PushCost::PerTravel] {
            assert_eq!(PushCost::from_name(c.name()), Some(c));
        }
        assert_eq!(PushCost::from_name(""), Some(PushCost::PerPush));
        assert_eq!(PushCost::from_name("per-metre"), None);
    }
}

//! The parameters of a closed-loop evaluation: how many seeded trials, their seed, the push
//! budget and the range of initial fingertip gaps. The spec, the coordinator's validation and
//! the harness (`pushgen_sim::evaluation`, whose module documentation states the protocol in
//! full) share them.

use serde::{Deserialize, Serialize};

/// How an evaluation is run; the protocol itself is documented in
/// `pushgen_sim::evaluation`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalProtocol {
    /// Number of trials (default 50).
    pub trials: usize,
    /// Seed of the initial scenes (default 1).
    pub seed: u64,
    /// Pushes allowed per trial before it counts as a failure (default 50).
    pub push_budget: usize,
    /// Smallest initial gap between the fingertip's surface and the cuboid, m (default 0.05).
    pub min_start_gap: f64,
    /// Largest initial gap between the fingertip's surface and the cuboid, m (default 0.20).
    pub max_start_gap: f64,
}

impl Default for EvalProtocol {
    fn default() -> Self {
        Self {
            trials: 50,
            seed: 1,
            push_budget: 50,
            min_start_gap: 0.05,
            max_start_gap: 0.20,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_the_papers_protocol() {
        let p = EvalProtocol::default();
        assert_eq!((p.trials, p.seed, p.push_budget), (50, 1, 50));
        assert_eq!((p.min_start_gap, p.max_start_gap), (0.05, 0.20));
    }
}

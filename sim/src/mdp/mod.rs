//! The MDP expert: a discretised state space, a transition table learned by sampling pushes in
//! the physics world, value iteration, and the expert policy that looks its action up.
//!
//! State: the fingertip's position relative to the cuboid's centre, in world axes, on a square
//! grid of `cell` metres over `[x_min, x_max) x [y_min, y_max)`, and the cuboid's orientation
//! `ori` in `ori_bins` equal bins over [0, 180). The bins are aligned with the goal region
//! (75 and 105 degrees are bin edges), so "the state is a goal state" and "the cuboid is in the
//! goal region" are the same statement. A position outside the grid is clamped to the nearest
//! boundary cell (documented rule: the grid is chosen large enough that this happens only far
//! from the cuboid, where every action is a pure fingertip move).
//!
//! The state space itself is `pushgen_core::state_space` (re-exported here: the spec and the
//! coordinator size jobs with it without linking physics).
//!
//! Transitions: for each non-goal state and action, `samples` continuous states are drawn
//! uniformly inside the cell (rejecting fingertips that overlap the cuboid) from a generator
//! seeded by (seed, state, action) alone, pushed, and the next cells counted. Estimation over a
//! range of state indices is therefore independent of how the states are split into chunks:
//! merged chunks equal one run over all states, byte for byte.
//!
//! Rewards: +10 on reaching the goal region, and a cost for every push ([`PushCost`]): the
//! paper's -1 per push (the default), or -1 per 3 cm of commanded fingertip travel (a 3 cm
//! push costs the paper's -1, a 1 cm push a third of it). Charging travel lowers the expert's
//! travel by 3-5% but, on a 1 cm grid, lets it loop on tiny pushes in a few trials (8x18:
//! 0.96 success); see BENCHMARKS.md. Discount [`DISCOUNT`]; value iteration stops when no
//! value changes by more than [`TOLERANCE`] in a sweep. All three are [`SolveParams`] fields.

//!
//! Modules: [`transitions`] (sampling the table, merging chunks), [`solve`] (value
//! iteration), [`expert`] (the policy that looks actions up), [`format`] (the versioned binary
//! files `transitions.bin` and `expert.bin`).

pub mod expert;
pub mod format;
pub mod solve;
pub mod transitions;

pub use expert::{ExpertDecision, ExpertPolicy};
pub use format::FORMAT_VERSION;
pub use pushgen_core::cost::{PUSH_REWARD, PushCost, TRAVEL_COST_UNIT_M};
pub use pushgen_core::state_space::{InvalidParameter, StateSpace};
pub use solve::{Solution, value_iteration};
pub use transitions::{TransitionTable, estimate_transitions, merge_chunks};

use crate::actions::PushAction;
use crate::evaluation::Randomisation;
use crate::world::{CuboidParams, PhysicsParams, SimError};
use serde::{Deserialize, Serialize};

/// Number of actions.
pub const ACTIONS: usize = PushAction::ALL.len();
/// Reward for a push that reaches the goal region.
pub const GOAL_REWARD: f64 = 10.0;
/// Default discount factor of value iteration.
pub const DISCOUNT: f64 = 0.95;
/// Default stopping tolerance: value iteration stops when the largest change of a value in one
/// sweep is at most this.
pub const TOLERANCE: f64 = 1e-6;
/// Default limit of sweeps.
pub const MAX_SWEEPS: usize = 2000;

/// How an MDP is solved.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SolveParams {
    /// The cost of a push.
    pub cost: PushCost,
    /// Discount factor, in (0, 1).
    pub discount: f64,
    /// Stop when no value changes by more than this in a sweep.
    pub tolerance: f64,
    /// Stop after this many sweeps even if the tolerance is not met.
    pub max_sweeps: usize,
}

impl Default for SolveParams {
    fn default() -> Self {
        Self {
            cost: PushCost::PerPush,
            discount: DISCOUNT,
            tolerance: TOLERANCE,
            max_sweeps: MAX_SWEEPS,
        }
    }
}

impl SolveParams {
    /// Checks the fields.
    pub fn validate(&self) -> Result<(), MdpError> {
        if !(self.discount > 0.0 && self.discount < 1.0) {
            return Err(InvalidParameter::new(
                "discount",
                format!("{} is outside (0, 1)", self.discount),
            )
            .into());
        }
        if !(self.tolerance >= 0.0 && self.tolerance.is_finite()) {
            return Err(InvalidParameter::new(
                "tolerance",
                format!("{} is not a finite number >= 0", self.tolerance),
            )
            .into());
        }
        if !(1..=1_000_000).contains(&self.max_sweeps) {
            return Err(InvalidParameter::new(
                "max_sweeps",
                format!("{} is outside [1, 1000000]", self.max_sweeps),
            )
            .into());
        }
        Ok(())
    }

    /// Value of a state from which no sampled push was possible (the cell lies inside the
    /// cuboid): the value of paying the dearest push forever without reaching the goal.
    pub fn blocked_value(&self) -> f64 {
        let dearest = PushAction::ALL
            .iter()
            .map(|a| self.cost.reward(a.nominal_length()))
            .fold(0.0, f64::min);
        dearest / (1.0 - self.discount)
    }
}

/// Errors of the MDP expert.
#[derive(Debug, thiserror::Error)]
pub enum MdpError {
    /// A parameter is out of range.
    #[error(transparent)]
    InvalidParameter(#[from] InvalidParameter),
    /// The physics refused a sampled push.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// Chunks do not cover the state space exactly once, in order.
    #[error("transition chunks do not tile the state space: {0}")]
    BadChunks(String),
    /// A file is not a pushgen expert artifact, or is damaged.
    #[error("not a valid pushgen {what} file: {reason}")]
    BadFormat {
        /// Which artifact was expected.
        what: &'static str,
        /// What was wrong.
        reason: String,
    },
}

/// Everything that determines a transition table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TransitionParams {
    /// The cuboid.
    pub cuboid: CuboidParams,
    /// The physics settings.
    pub physics: PhysicsParams,
    /// The discretisation.
    pub space: StateSpace,
    /// Continuous samples per (state, action).
    pub samples: usize,
    /// Seed of the samples.
    pub seed: u64,
    /// The physics each sample is pushed under, drawn per sample from these ranges (a robust
    /// expert: its table counts where a push leads across the ranges, so its plan is the one
    /// that does best on average over them). The sensor-noise range must stay `[0, 0]`: the
    /// table sees no camera. Written into the files only when randomised, so tables and
    /// experts of a uniform object keep their bytes.
    #[serde(default, skip_serializing_if = "Randomisation::is_none")]
    pub randomisation: Randomisation,
}

impl TransitionParams {
    /// Checks the fields.
    pub fn validate(&self) -> Result<(), MdpError> {
        self.space.validate()?;
        self.cuboid.validate()?;
        self.physics.validate()?;
        if self.randomisation.sensor_noise != [0.0, 0.0] {
            return Err(InvalidParameter::new(
                "randomisation.sensor_noise",
                "a transition table sees no camera: leave the sensor-noise range at [0, 0]",
            )
            .into());
        }
        crate::evaluation::check_randomisation(&self.cuboid, &self.randomisation)?;
        if !(1..=1000).contains(&self.samples) {
            return Err(InvalidParameter::new(
                "samples",
                format!("{} is outside [1, 1000]", self.samples),
            )
            .into());
        }
        Ok(())
    }
}

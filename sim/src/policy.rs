//! The policy interface shared by the MDP expert, the scripted baseline and (later) the learned
//! CNN policy: given the observation and the simulator state, choose the next push.

use crate::camera::Observation;
use crate::geometry::Vec2;
use crate::world::SceneState;

/// One decision of a policy: optionally travel collision-free to a new fingertip position
/// (the baseline navigates to its push point), then push along a straight segment.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyStep {
    /// Waypoints the fingertip travels through before pushing, starting at its current
    /// position; empty when it pushes from where it is. Must keep clear of the cuboid.
    pub approach: Vec<Vec2>,
    /// Fingertip displacement of the push, m.
    pub push: Vec2,
}

impl PolicyStep {
    /// A push from where the fingertip is.
    pub fn push(displacement: Vec2) -> Self {
        Self {
            approach: Vec::new(),
            push: displacement,
        }
    }

    /// Length of the approach path, m.
    pub fn approach_length(&self) -> f64 {
        self.approach.windows(2).map(|w| w[0].distance(w[1])).sum()
    }
}

/// Why a policy could not choose a push.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PolicyError {
    /// The policy cannot act in this state (e.g. navigation found no path).
    #[error("policy {policy} cannot act: {reason}")]
    CannotAct {
        /// Policy name.
        policy: String,
        /// What went wrong.
        reason: String,
    },
}

/// A push policy. Implementations must be deterministic functions of their inputs.
pub trait Policy {
    /// Name used in reports: `expert`, `baseline`, `learned`.
    fn name(&self) -> &str;
    /// Whether [`Policy::act`] reads the observation (so the harness renders one).
    fn needs_observation(&self) -> bool {
        false
    }
    /// The next push. `observation` is `Some` when [`Policy::needs_observation`] says so.
    fn act(
        &mut self,
        observation: Option<&Observation>,
        scene: &SceneState,
    ) -> Result<PolicyStep, PolicyError>;
}

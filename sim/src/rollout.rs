//! Expert rollouts: the training data of the learned policy, the one implementation that the
//! worker's `rollouts` jobs (campaigns) and `pushgen-trainer gen-data` (local data) both call.
//! From an initial scene the expert pushes until the cuboid rests in the goal region or
//! `max_steps` pushes were made; every step records what the depth camera saw before the push,
//! the push, and the expert's state and Q-values.
//!
//! The rules at the edges (pinned by `sim/tests/rollout.rs`):
//!
//! - **A start already in the goal region** gives a rollout with no step, `reached_goal` set
//!   and `last` equal to the start: the task is done before the first push. Goal states are
//!   terminal in the MDP (every Q-value 0, the action a placeholder), so a record there would
//!   teach the network a push the expert never chose. (The evaluation protocol, whose starts
//!   the rollouts use, redraws such starts, so campaigns do not meet one.)
//! - **A push the world refuses** (the fingertip starting more than
//!   [`crate::world::START_PENETRATION_TOLERANCE`] inside the cuboid) fails the whole rollout
//!   with the world's error and no partial rollout. Every recorded step's push is one the world
//!   carried out, leading to the next step's scene (or to `last`); a start or an expert push
//!   that the simulator cannot continue from is a fault to report, not a sequence to end
//!   silently (the worker's `rollouts` job fails with it, `gen-data` stops with it).
//! - Nothing here is random: the same world, expert and start give the same rollout.

use crate::camera::{Observation, Renderer};
use crate::geometry::{Vec2, in_goal_region};
use crate::mdp::{ACTIONS, ExpertPolicy};
use crate::world::{PushWorld, SceneState, SimError};

/// One recorded step of a rollout.
#[derive(Debug, Clone, PartialEq)]
pub struct RolloutStep {
    /// The scene before the push.
    pub scene: SceneState,
    /// What the camera saw before the push.
    pub observation: Observation,
    /// The fingertip's world-frame displacement the expert commanded, m.
    pub action: Vec2,
    /// The expert's discrete state.
    pub state_index: usize,
    /// The expert's Q-values of the state.
    pub q_values: [f32; ACTIONS],
}

/// A whole rollout.
#[derive(Debug, Clone, PartialEq)]
pub struct Rollout {
    /// The steps, in order.
    pub steps: Vec<RolloutStep>,
    /// Whether the cuboid ended in the goal region.
    pub reached_goal: bool,
    /// The scene after the last push.
    pub last: SceneState,
}

/// Rolls the expert out from `initial` for at most `max_steps` pushes (the rules at the edges
/// are in the module documentation). The renderer's camera and cuboid must be those of the
/// data set.
///
/// # Errors
///
/// The world's error when it refuses a push; no partial rollout is returned.
pub fn expert_rollout(
    world: &PushWorld,
    renderer: &mut Renderer,
    expert: &ExpertPolicy,
    initial: SceneState,
    max_steps: usize,
) -> Result<Rollout, SimError> {
    let size = world.cuboid().size;
    let mut scene = initial;
    let mut steps = Vec::new();
    let mut reached_goal = in_goal_region(scene.cuboid.ori_deg());
    while !reached_goal && steps.len() < max_steps {
        let decision = expert.decide(&scene);
        let action = decision.action.displacement(size, &scene);
        let observation = renderer.observe(&scene, None);
        let outcome = world.push(&scene, action)?;
        steps.push(RolloutStep {
            scene,
            observation,
            action,
            state_index: decision.state,
            q_values: decision.q,
        });
        scene = outcome.after;
        reached_goal = in_goal_region(scene.cuboid.ori_deg());
    }
    Ok(Rollout {
        steps,
        reached_goal,
        last: scene,
    })
}

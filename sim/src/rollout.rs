//! Expert rollouts: the training data of the learned policy. From an initial scene the expert
//! pushes until the cuboid rests in the goal region (or a step limit); every step records what
//! the depth camera saw before the push, the push, and the expert's state and Q-values.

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

/// Rolls the expert out from `initial` for at most `max_steps` pushes. The renderer's camera
/// and cuboid must be those of the data set; nothing here is random.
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

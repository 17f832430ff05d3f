//! The MDP expert as a [`Policy`]: discretise the simulator state, look the greedy action up.

use super::{ACTIONS, Solution};
use crate::actions::PushAction;
use crate::policy::{Policy, PolicyError, PolicyStep};
use crate::world::SceneState;
use std::sync::Arc;

/// What the expert decided in one scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertDecision {
    /// The discrete state the scene falls in.
    pub state: usize,
    /// The greedy action.
    pub action: PushAction,
    /// Q-values of the state, in [`PushAction::ALL`] order.
    pub q: [f32; ACTIONS],
    /// Whether the fingertip lay outside the state grid (farther than its bound from the
    /// cuboid) and was clamped to the nearest edge cell: the action is that cell's, which the
    /// transition table learned only from pushes that started inside the grid.
    pub clamped: bool,
}

/// The MDP expert as a policy: discretise the simulator state, look the action up.
#[derive(Debug, Clone)]
pub struct ExpertPolicy {
    solution: Arc<Solution>,
}

impl ExpertPolicy {
    /// The expert of a solved MDP.
    pub fn new(solution: Arc<Solution>) -> Self {
        Self { solution }
    }
    /// The action the expert takes in `scene`.
    pub fn action(&self, scene: &SceneState) -> PushAction {
        self.decide(scene).action
    }

    /// The expert's decision in `scene`: its discrete state, the action and the Q-values.
    pub fn decide(&self, scene: &SceneState) -> ExpertDecision {
        let rel = scene.fingertip - scene.cuboid.centre();
        let (s, clamped) = self
            .solution
            .params
            .space
            .discretise(rel, scene.cuboid.ori_deg());
        let mut q = [0.0f32; ACTIONS];
        q.copy_from_slice(&self.solution.q[s * ACTIONS..(s + 1) * ACTIONS]);
        ExpertDecision {
            state: s,
            action: PushAction::ALL[self.solution.policy[s] as usize],
            q,
            clamped,
        }
    }

    /// The solution it looks actions up in.
    pub fn solution(&self) -> &Solution {
        &self.solution
    }
}

impl Policy for ExpertPolicy {
    fn name(&self) -> &str {
        "expert"
    }
    fn act(
        &mut self,
        _observation: Option<&crate::camera::Observation>,
        scene: &SceneState,
    ) -> Result<PolicyStep, PolicyError> {
        let a = self.action(scene);
        Ok(PolicyStep::push(
            a.displacement(self.solution.params.cuboid.body(), scene),
        ))
    }
}

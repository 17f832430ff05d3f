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
//!
//! [`RolloutPlan`] is a data set's rollouts: sequence `i` starts from the evaluation protocol's
//! initial scene `i`. With [`Randomisation`] on (domain randomisation), each sequence is also
//! seen through a sensor and pushed under physics drawn for it: the Kinect-like noise scaled
//! by a factor, the table's and fingertip's friction and the mass multiplied by factors, each
//! uniform in its range, and the centre of mass shifted along each axis uniformly within the
//! largest shift (drawn in that order; a fixed range draws nothing, so specs without the mass
//! ranges draw exactly what they drew before those existed). Sequence `i`'s world is trial
//! `i`'s of a randomised evaluation ([`crate::evaluation::TrialWorlds`],
//! [`crate::evaluation::trial_conditions`]): stream `2^62 + i` of the protocol's seed for the
//! draw and `2^63 + i` for the sensor noise, so a sequence's data depends only on
//! (seed, size, i), never on how sequences are split into jobs. The initial scenes are those
//! of the unrandomised data set, and with randomisation off the rollouts are exactly
//! [`expert_rollout`]'s.
//!
//! [`RolloutPlan::learner_rollout`] is DAgger's data: another policy (the learned one) acts,
//! through the evaluation harness's trial loop, and every state it visits is recorded with
//! what the expert would have pushed there (action, state, Q-values) as the label. Its
//! sequences use the plan's starts and conditions exactly as expert sequences do; a push the
//! world refuses ends the sequence (it is the learner's error, not a fault), keeping every
//! state recorded up to it, the refused one included (with the expert's label: the state is
//! real, only the learner's push was impossible).

use crate::camera::{DepthCamera, Observation, Renderer};
use crate::evaluation::{
    TrialConditions, TrialResult, TrialWorlds, check_randomisation, initial_scene,
    run_recorded_trial_seen_by, sensor_noise_rng, trial_conditions,
};
use crate::geometry::Body;
use crate::geometry::{Vec2, in_goal_region};
use crate::mdp::{ACTIONS, ExpertPolicy, Solution};
use crate::policy::{Policy, PolicyError, PolicyStep};
use crate::world::{PhysicsParams, PushWorld, SceneState, SimError};
use pushgen_core::EvalProtocol;
pub use pushgen_core::Randomisation;
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;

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
    /// Whether the scene lay off the expert's state grid ([`crate::mdp::ExpertDecision::clamped`]): its
    /// label is the nearest edge cell's action.
    pub off_grid: bool,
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
    rollout_seen(world, renderer, expert, initial, max_steps, None)
}

/// [`expert_rollout`] with the renderer's sensor noise drawn from `noise` (given when the
/// renderer's camera is noisy).
fn rollout_seen(
    world: &PushWorld,
    renderer: &mut Renderer,
    expert: &ExpertPolicy,
    initial: SceneState,
    max_steps: usize,
    mut noise: Option<&mut ChaCha8Rng>,
) -> Result<Rollout, SimError> {
    let body = world.cuboid().body();
    let mut scene = initial;
    let mut steps = Vec::new();
    let mut reached_goal = in_goal_region(scene.cuboid.ori_deg());
    while !reached_goal && steps.len() < max_steps {
        let decision = expert.decide(&scene);
        let action = decision.action.displacement(body, &scene);
        let observation = renderer.observe(
            &scene,
            noise.as_deref_mut().map(|g| g as &mut dyn rand::RngCore),
        );
        let outcome = world.push(&scene, action)?;
        steps.push(RolloutStep {
            scene,
            observation,
            action,
            state_index: decision.state,
            q_values: decision.q,
            off_grid: decision.clamped,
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

/// A data set's expert rollouts: the nominal world, the expert, the protocol whose initial
/// scenes the sequences start from, the push limit and the randomisation (see the module
/// documentation). Shared by the worker's `rollouts` jobs and `pushgen-trainer gen-data`.
pub struct RolloutPlan {
    world: PushWorld,
    expert: ExpertPolicy,
    protocol: EvalProtocol,
    max_steps: usize,
    randomisation: Randomisation,
}

impl RolloutPlan {
    /// The plan, with `randomisation` checked.
    ///
    /// # Errors
    ///
    /// [`SimError::InvalidParameter`] naming the range out of bounds, or the friction that a
    /// range's end would give the cuboid when the world does not support it.
    pub fn new(
        world: PushWorld,
        expert: ExpertPolicy,
        protocol: EvalProtocol,
        max_steps: usize,
        randomisation: Randomisation,
    ) -> Result<Self, SimError> {
        check_randomisation(world.cuboid(), &randomisation)?;
        Ok(Self {
            world,
            expert,
            protocol,
            max_steps,
            randomisation,
        })
    }

    /// The plan of the object `solution` was solved for, in the default physics, labelled by
    /// that expert: what a campaign's `rollouts` and `dagger` jobs and `gen-data` roll out.
    ///
    /// # Errors
    ///
    /// As [`RolloutPlan::new`].
    pub fn of_expert(
        solution: Arc<Solution>,
        protocol: EvalProtocol,
        max_steps: usize,
        randomisation: Randomisation,
    ) -> Result<Self, SimError> {
        let world = PushWorld::new(solution.params.cuboid, PhysicsParams::default())?;
        Self::new(
            world,
            ExpertPolicy::new(solution),
            protocol,
            max_steps,
            randomisation,
        )
    }

    /// A renderer for this plan's rollouts (one per thread; its noise is set per sequence).
    pub fn renderer(&self) -> Renderer {
        Renderer::new(crate::camera::DepthCamera::default(), *self.world.cuboid())
    }

    /// The conditions sequence `sequence` is rolled out under.
    pub fn conditions(&self, sequence: u64) -> TrialConditions {
        trial_conditions(&self.randomisation, self.protocol.seed, sequence)
    }

    /// The worlds of this plan's sequences: sequence `i` is trial `i` of them.
    fn worlds(&self) -> TrialWorlds<'_> {
        TrialWorlds::randomised(&self.world, DepthCamera::default(), self.randomisation)
            .expect("RolloutPlan::new checked the randomisation against this world")
    }

    /// Rolls sequence `sequence` out (with `renderer` from [`RolloutPlan::renderer`]).
    ///
    /// # Errors
    ///
    /// The world's error when it refuses a push, or when a drawn friction is outside the
    /// world's supported range.
    pub fn rollout(&self, renderer: &mut Renderer, sequence: u64) -> Result<Rollout, SimError> {
        let start = initial_scene(&self.world, &self.protocol, sequence as usize);
        // Without randomisation this is the nominal world and the perfect sensor, with no
        // noise generator: the same bytes as before randomisation existed.
        let (world, camera) = self.worlds().trial(self.protocol.seed, sequence)?;
        renderer.set_noise(camera.noise);
        let mut noise = sensor_noise_rng(self.protocol.seed, sequence);
        rollout_seen(
            &world,
            renderer,
            &self.expert,
            start,
            self.max_steps,
            (!camera.noise.is_none()).then_some(&mut noise),
        )
    }

    /// Sequence `sequence` with `learner` pushing and the plan's expert labelling (DAgger):
    /// the same start, sensor and physics as [`RolloutPlan::rollout`]'s sequence, at most
    /// the plan's `max_steps` pushes; each step records the observation the learner acted
    /// on and the push, state and Q-values of the expert in that state. Also returns the
    /// learner's trial (its success, pushes, travel and any refused push).
    ///
    /// The labelled steps end before the first state off the expert's grid: the expert has
    /// no decision there (its clamped cell's action labels another state), and a learner
    /// that has left the grid has lost the cuboid. A regression network is piecewise linear,
    /// and its input is the cuboid's points relative to the fingertip, so such a learner's
    /// pushes can grow with its distance from the cuboid, each step longer than the last:
    /// kept, those states put inputs of hundreds of kilometres into the data set. The
    /// trial goes on to its end; its pushes (plus a refused one) less the steps recorded
    /// are the states left unlabelled.
    ///
    /// # Errors
    ///
    /// When a drawn friction is outside the world's supported range.
    pub fn learner_rollout<P: Policy>(
        &self,
        learner: &mut P,
        sequence: u64,
    ) -> Result<(Rollout, TrialResult), SimError> {
        let (world, camera) = self.worlds().trial(self.protocol.seed, sequence)?;
        let protocol = EvalProtocol {
            push_budget: self.max_steps,
            ..self.protocol
        };
        let mut labelled = LabelledByExpert {
            learner,
            expert: &self.expert,
            body: self.world.cuboid().body(),
            steps: Vec::new(),
            left_the_grid: false,
        };
        let (trial, frames) = run_recorded_trial_seen_by(
            &world,
            &camera,
            &mut labelled,
            &protocol,
            sequence as usize,
        );
        let rollout = Rollout {
            steps: labelled.steps,
            reached_goal: trial.success,
            last: *frames.last().expect("a trial records its start"),
        };
        Ok((rollout, trial))
    }
}

/// A policy that acts as `learner` does and records, for every state it is asked about
/// until the first one off the expert's grid, the observation and the expert's decision
/// there.
struct LabelledByExpert<'a, P> {
    learner: &'a mut P,
    expert: &'a ExpertPolicy,
    body: Body,
    steps: Vec<RolloutStep>,
    left_the_grid: bool,
}

impl<P: Policy> Policy for LabelledByExpert<'_, P> {
    fn name(&self) -> &str {
        self.learner.name()
    }

    fn needs_observation(&self) -> bool {
        true
    }

    fn act(
        &mut self,
        observation: Option<&Observation>,
        scene: &SceneState,
    ) -> Result<PolicyStep, PolicyError> {
        let observation = observation.ok_or_else(|| PolicyError::CannotAct {
            policy: self.learner.name().to_string(),
            reason: "no observation was rendered".into(),
        })?;
        let decision = self.expert.decide(scene);
        self.left_the_grid |= decision.clamped;
        if !self.left_the_grid {
            self.steps.push(RolloutStep {
                scene: *scene,
                observation: observation.clone(),
                action: decision.action.displacement(self.body, scene),
                state_index: decision.state,
                q_values: decision.q,
                off_grid: false,
            });
        }
        self.learner.act(Some(observation), scene)
    }
}

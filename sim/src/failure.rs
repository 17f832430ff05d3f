//! Why a closed-loop trial failed, and where a policy first departed from the expert.
//!
//! [`classify`] names the way a failed trial ended from its recorded scenes (the scene before
//! the first push and after every push, as [`crate::evaluation::run_recorded_trial`] returns
//! them); the first rule that holds wins:
//!
//! 1. [`FailureMode::PolicyError`]: the policy or the world refused a step (the trial's error).
//! 2. [`FailureMode::OutOfView`]: the camera sees fewer than a quarter of the cuboid pixels it
//!    saw at the start: the cuboid was pushed out of the image.
//! 3. [`FailureMode::Overshot`]: one push turned the cuboid across the whole goal region.
//! 4. [`FailureMode::Stuck`]: the last [`STUCK_PUSHES`] pushes together moved the cuboid less
//!    than [`STUCK_MOVE_M`] and turned it less than [`STUCK_TURN_DEG`]: the fingertip pushes
//!    nothing, or presses against the cuboid without moving it.
//! 5. [`FailureMode::Oscillating`]: the cuboid's turning changed direction at least
//!    [`OSCILLATION_REVERSALS`] times (counting pushes that turned it at least
//!    [`TURN_NOISE_DEG`]): the policy undoes its own pushes.
//! 6. [`FailureMode::WrongWay`]: the cuboid ended farther from the goal than it started.
//! 7. [`FailureMode::SlowProgress`]: none of these; the budget ran out while it turned toward
//!    the goal too slowly.
//!
//! [`first_departure`] replays a failed trial's scenes through the policy and the MDP expert:
//! the first step at which the policy's push is nearest to an action other than the expert's
//! and the expert values that action lower ([`Departure`]). [`diagnose`] does both for one
//! trial, [`diagnose_failures`] for every failed trial of a protocol.

use crate::actions::PushAction;
use crate::camera::{DepthCamera, Renderer};
use crate::evaluation::{EvalProtocol, TrialResult, run_recorded_trial};
use crate::geometry::{Body, Vec2, in_goal_region};
use crate::mdp::ExpertPolicy;
use crate::policy::Policy;
use crate::world::{PushWorld, SceneState};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::fmt;

/// Pushes at the end of a trial that [`FailureMode::Stuck`] looks at.
pub const STUCK_PUSHES: usize = 5;
/// Cuboid travel below which those pushes count as stuck, m.
pub const STUCK_MOVE_M: f64 = 0.002;
/// Cuboid rotation below which those pushes count as stuck, degrees.
pub const STUCK_TURN_DEG: f64 = 1.0;
/// A push turning the cuboid less than this is not counted as turning either way, degrees.
pub const TURN_NOISE_DEG: f64 = 0.5;
/// Reversals of the turning direction that make a trial [`FailureMode::Oscillating`].
pub const OSCILLATION_REVERSALS: usize = 3;
/// The share of its starting cuboid pixels below which the camera has lost the cuboid.
pub const OUT_OF_VIEW_SHARE: f64 = 0.25;

/// How a failed trial ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureMode {
    /// The policy or the world refused a step.
    PolicyError,
    /// The cuboid left the camera's view.
    OutOfView,
    /// One push carried the cuboid across the goal region.
    Overshot,
    /// The last pushes moved the cuboid hardly at all.
    Stuck,
    /// The cuboid was turned back and forth.
    Oscillating,
    /// The cuboid ended farther from the goal than it started.
    WrongWay,
    /// The budget ran out while the cuboid turned toward the goal too slowly.
    SlowProgress,
}

impl FailureMode {
    /// Every mode, in rule order.
    pub const ALL: [FailureMode; 7] = [
        FailureMode::PolicyError,
        FailureMode::OutOfView,
        FailureMode::Overshot,
        FailureMode::Stuck,
        FailureMode::Oscillating,
        FailureMode::WrongWay,
        FailureMode::SlowProgress,
    ];

    /// Its name in JSON and tables.
    pub fn name(self) -> &'static str {
        match self {
            FailureMode::PolicyError => "policy_error",
            FailureMode::OutOfView => "out_of_view",
            FailureMode::Overshot => "overshot",
            FailureMode::Stuck => "stuck",
            FailureMode::Oscillating => "oscillating",
            FailureMode::WrongWay => "wrong_way",
            FailureMode::SlowProgress => "slow_progress",
        }
    }
}

impl fmt::Display for FailureMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.pad(self.name())
    }
}

/// Signed rotation from orientation `a` to `b` (both in [0, 180) degrees; the long axis has no
/// head), wrapped into (-90, 90].
pub fn turn_deg(a: f64, b: f64) -> f64 {
    let mut d = (b - a) % 180.0;
    if d > 90.0 {
        d -= 180.0;
    } else if d <= -90.0 {
        d += 180.0;
    }
    d
}

/// Distance of an orientation from the goal orientation (90 degrees), degrees in [0, 90].
pub fn goal_distance_deg(ori_deg: f64) -> f64 {
    turn_deg(ori_deg, 90.0).abs()
}

/// How the cuboid moved during a trial, from its recorded scenes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrialMotion {
    /// Distance from the goal orientation at the start, degrees.
    pub start_goal_distance_deg: f64,
    /// Distance from the goal orientation at the end, degrees.
    pub end_goal_distance_deg: f64,
    /// Sum of the absolute rotations of all pushes, degrees.
    pub total_turn_deg: f64,
    /// Reversals of the turning direction (pushes turning less than [`TURN_NOISE_DEG`] are
    /// skipped).
    pub reversals: usize,
    /// The largest single push's rotation, degrees.
    pub largest_turn_deg: f64,
    /// Whether one push turned the cuboid from one side of the goal region to the other.
    pub jumped_over_goal: bool,
    /// Straight-line distance of the cuboid's centre from its start to its end, m.
    pub displacement_m: f64,
    /// Cuboid travel over the last [`STUCK_PUSHES`] pushes, m (all pushes if fewer).
    pub recent_move_m: f64,
    /// Absolute rotation over the last [`STUCK_PUSHES`] pushes, degrees.
    pub recent_turn_deg: f64,
}

impl TrialMotion {
    /// The motion of `frames` (the scene before the first push, then after every push).
    pub fn of(frames: &[SceneState]) -> Self {
        let ori: Vec<f64> = frames.iter().map(|s| s.cuboid.ori_deg()).collect();
        let turns: Vec<f64> = ori.windows(2).map(|w| turn_deg(w[0], w[1])).collect();
        let mut reversals = 0;
        let mut last_sign = 0.0;
        for t in turns.iter().filter(|t| t.abs() >= TURN_NOISE_DEG) {
            let sign = t.signum();
            if last_sign != 0.0 && sign != last_sign {
                reversals += 1;
            }
            last_sign = sign;
        }
        let jumped_over_goal = ori.windows(2).any(|w| {
            let (a, b) = (turn_deg(90.0, w[0]), turn_deg(90.0, w[1]));
            // Opposite sides of 90 degrees, and the shorter turn between them (the one a push
            // makes) passes through 90 rather than through 0.
            !in_goal_region(w[0])
                && !in_goal_region(w[1])
                && a.signum() != b.signum()
                && a.abs() + b.abs() <= 90.0
        });
        let recent = frames.len().saturating_sub(STUCK_PUSHES + 1);
        let centre = |s: &SceneState| s.cuboid.centre();
        let recent_move_m = frames[recent..]
            .windows(2)
            .map(|w| centre(&w[0]).distance(centre(&w[1])))
            .sum();
        let recent_turn_deg = turns[recent.min(turns.len())..]
            .iter()
            .map(|t| t.abs())
            .sum();
        let (first, last) = (frames.first(), frames.last());
        Self {
            start_goal_distance_deg: first.map_or(0.0, |s| goal_distance_deg(s.cuboid.ori_deg())),
            end_goal_distance_deg: last.map_or(0.0, |s| goal_distance_deg(s.cuboid.ori_deg())),
            total_turn_deg: turns.iter().map(|t| t.abs()).sum(),
            reversals,
            largest_turn_deg: turns.iter().fold(0.0, |m, t| m.max(t.abs())),
            jumped_over_goal,
            displacement_m: match (first, last) {
                (Some(a), Some(b)) => centre(a).distance(centre(b)),
                _ => 0.0,
            },
            recent_move_m,
            recent_turn_deg,
        }
    }
}

/// The mode of a failed trial: its error, how the cuboid moved, and how many cuboid pixels the
/// camera saw at the start and at the end.
pub fn classify(
    error: Option<&str>,
    motion: &TrialMotion,
    start_pixels: usize,
    end_pixels: usize,
) -> FailureMode {
    if error.is_some() {
        FailureMode::PolicyError
    } else if (end_pixels as f64) < OUT_OF_VIEW_SHARE * start_pixels as f64 {
        FailureMode::OutOfView
    } else if motion.jumped_over_goal {
        FailureMode::Overshot
    } else if motion.recent_move_m < STUCK_MOVE_M && motion.recent_turn_deg < STUCK_TURN_DEG {
        FailureMode::Stuck
    } else if motion.reversals >= OSCILLATION_REVERSALS {
        FailureMode::Oscillating
    } else if motion.end_goal_distance_deg > motion.start_goal_distance_deg {
        FailureMode::WrongWay
    } else {
        FailureMode::SlowProgress
    }
}

/// The first step at which a policy did other than the expert.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Departure {
    /// Push index (0: the first push).
    pub step: usize,
    /// The expert's action in that scene.
    pub expert_action: String,
    /// The action whose displacement is nearest the policy's push.
    pub nearest_action: String,
    /// The policy's push, m.
    pub push: [f64; 2],
    /// The expert's push, m.
    pub expert_push: [f64; 2],
    /// Distance from the policy's push to the nearest action's displacement, m (large when
    /// the push lies between actions).
    pub off_action_m: f64,
    /// Q(expert action) - Q(nearest action): what the expert thinks the step costs.
    pub q_gap: f64,
}

/// The action whose displacement in `scene` is nearest `push`, and that distance.
pub fn nearest_action(body: Body, scene: &SceneState, push: Vec2) -> (PushAction, f64) {
    PushAction::ALL
        .iter()
        .map(|a| (*a, a.displacement(body, scene).distance(push)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .expect("there are eight actions")
}

/// The first of `pushes` (the policy's push in each of `frames`) whose nearest action is not
/// the expert's and is valued lower by the expert; `None` if the policy followed the expert
/// (or chose actions the expert values as highly) at every step.
pub fn first_departure(
    expert: &ExpertPolicy,
    frames: &[SceneState],
    pushes: &[Vec2],
) -> Option<Departure> {
    let body = expert.solution().params.cuboid.body();
    frames
        .iter()
        .zip(pushes)
        .enumerate()
        .find_map(|(i, (scene, push))| {
            let decision = expert.decide(scene);
            let (nearest, off) = nearest_action(body, scene, *push);
            let gap = f64::from(decision.q[decision.action.index()] - decision.q[nearest.index()]);
            (nearest != decision.action && gap > 0.0).then(|| {
                let e = decision.action.displacement(body, scene);
                Departure {
                    step: i,
                    expert_action: decision.action.name().to_string(),
                    nearest_action: nearest.name().to_string(),
                    push: [push.x, push.y],
                    expert_push: [e.x, e.y],
                    off_action_m: off,
                    q_gap: gap,
                }
            })
        })
}

/// Why one failed trial failed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialDiagnosis {
    /// Trial index.
    pub index: usize,
    /// How it ended.
    pub mode: FailureMode,
    /// Pushes made.
    pub pushes: usize,
    /// The cuboid's final orientation, degrees.
    pub final_ori_deg: f64,
    /// The trial's error, if one ended it.
    pub error: Option<String>,
    /// Cuboid pixels the camera saw before the first push.
    pub start_pixels: usize,
    /// Cuboid pixels the camera saw at the end.
    pub end_pixels: usize,
    /// How the cuboid moved.
    pub motion: TrialMotion,
    /// Where the policy first departed from the expert (no expert given: not looked for).
    pub departure: Option<Departure>,
    /// Pushes at which the policy's push was nearer another action than the expert's, of the
    /// pushes replayed.
    pub departures: usize,
}

fn cuboid_pixels(renderer: &mut Renderer, scene: &SceneState) -> usize {
    let o = renderer.observe(scene, None);
    let n = o.width * o.height;
    (0..n)
        .filter(|&i| o.data[i] != 0.0 || o.data[n + i] != 0.0)
        .count()
}

/// Runs trial `index` and, if it failed, says why; `expert` (the MDP expert of the world's
/// size) also finds where the policy departed from it. The policy must be stateless (its push
/// depends only on the scene and its observation, as the learned policy's does): the trial's
/// scenes are replayed through it.
pub fn diagnose<P: Policy>(
    world: &PushWorld,
    policy: &mut P,
    expert: Option<&ExpertPolicy>,
    protocol: &EvalProtocol,
    index: usize,
) -> Option<TrialDiagnosis> {
    let (result, frames): (TrialResult, Vec<SceneState>) =
        run_recorded_trial(world, policy, protocol, index);
    if result.success {
        return None;
    }
    let mut renderer = Renderer::new(DepthCamera::default(), *world.cuboid());
    let start_pixels = cuboid_pixels(&mut renderer, &frames[0]);
    let end_pixels = cuboid_pixels(&mut renderer, frames.last().expect("a first scene"));
    let motion = TrialMotion::of(&frames);
    let (departure, departures) = match expert {
        Some(expert) => {
            let pushed = &frames[..result.pushes.min(frames.len())];
            let pushes: Vec<Vec2> = pushed
                .iter()
                .map_while(|scene| {
                    let obs = policy
                        .needs_observation()
                        .then(|| renderer.observe(scene, None));
                    policy.act(obs.as_ref(), scene).ok().map(|s| s.push)
                })
                .collect();
            let body = world.cuboid().body();
            let count = pushed
                .iter()
                .zip(&pushes)
                .filter(|(scene, push)| {
                    nearest_action(body, scene, **push).0 != expert.action(scene)
                })
                .count();
            (first_departure(expert, pushed, &pushes), count)
        }
        None => (None, 0),
    };
    Some(TrialDiagnosis {
        index,
        mode: classify(result.error.as_deref(), &motion, start_pixels, end_pixels),
        pushes: result.pushes,
        final_ori_deg: result.final_ori_deg,
        error: result.error,
        start_pixels,
        end_pixels,
        motion,
        departure,
        departures,
    })
}

/// Every failed trial of `protocol`, diagnosed (trials in parallel, each with its own policy
/// from `make_policy`), in trial order.
pub fn diagnose_failures<P: Policy, F: Fn() -> P + Sync>(
    world: &PushWorld,
    make_policy: F,
    expert: Option<&ExpertPolicy>,
    protocol: &EvalProtocol,
) -> Vec<TrialDiagnosis> {
    (0..protocol.trials)
        .into_par_iter()
        .filter_map(|i| diagnose(world, &mut make_policy(), expert, protocol, i))
        .collect()
}

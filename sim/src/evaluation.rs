//! The closed-loop evaluation harness: run a policy from many random initial scenes and report
//! its success rate (with a Wilson score interval), travel and push counts.
//!
//! # Protocol
//!
//! Trial `i` of an [`EvalProtocol`] with seed `s` draws its initial scene from
//! `ChaCha8Rng::seed_from_u64(s)` after `set_stream(i as u64)`, so each trial is reproducible
//! from (seed, trial index) whatever thread runs it. In this order:
//!
//! 1. The cuboid is placed at the origin with `theta` drawn uniformly from [0, pi); a draw
//!    inside the goal region (ori in (75, 105) degrees) is discarded and redrawn.
//! 2. The fingertip is drawn uniformly from the box x in [-0.35, 0.35] m, y in [-0.40, 0] m
//!    (x first, then y) and redrawn until both hold:
//!    - its surface gap, the distance from its centre to the footprint minus
//!      `FINGERTIP_RADIUS`, lies in [`EvalProtocol::min_start_gap`],
//!      [`EvalProtocol::max_start_gap`]] (default [0.05, 0.20] m);
//!    - it is on the robot's side of the cuboid: `fingertip.y <
//!      footprint.closest_point(fingertip).y`.
//!
//! A trial then repeats, at most [`EvalProtocol::push_budget`] times: render an observation
//! (default [`DepthCamera`], no noise) if the policy asks for one; ask the policy for a step;
//! move the fingertip along its approach (the policy keeps it collision-free) and push. It
//! succeeds as soon as the cuboid's orientation is in the goal region after a push. An error
//! from the policy or the world ends the trial as a failure and keeps the message. Travel is
//! the approach length plus the push length, summed over the trial.

use crate::camera::{DepthCamera, Renderer};
use crate::geometry::{Footprint, Pose2, Shape, Vec2, in_goal_region};
use crate::policy::Policy;
use crate::world::{FINGERTIP_RADIUS, PushWorld, SceneState};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// z of the two-sided 95% normal quantile, for the Wilson score interval.
pub const Z95: f64 = 1.959964;

pub use pushgen_core::protocol::EvalProtocol;

/// What happened in one trial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialResult {
    /// Trial index (the RNG stream of its initial scene).
    pub index: usize,
    /// Whether the cuboid reached the goal region within the push budget.
    pub success: bool,
    /// Pushes made.
    pub pushes: usize,
    /// Fingertip travel, approaches plus pushes, m.
    pub travel_m: f64,
    /// Orientation of the cuboid at the end, degrees in [0, 180).
    pub final_ori_deg: f64,
    /// The error that ended the trial, if one did.
    pub error: Option<String>,
}

/// The result of evaluating one policy on one cuboid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// Policy name.
    pub policy: String,
    /// Object sides in cm, paper order (short, long), rounded to 1e-6 cm.
    pub size_cm: (f64, f64),
    /// The object's shape (written out only when it is not the paper's cuboid, so cuboid
    /// summaries and the reports made from them keep their bytes).
    #[serde(default, skip_serializing_if = "Shape::is_cuboid")]
    pub shape: Shape,
    /// Number of trials.
    pub trials: usize,
    /// Successful trials.
    pub successes: usize,
    /// successes / trials (0 for no trials).
    pub success_rate: f64,
    /// 95% Wilson score interval of the success rate.
    pub success_ci95: (f64, f64),
    /// Mean travel over the successful trials, m (None without any).
    pub mean_travel_m: Option<f64>,
    /// Mean number of pushes over the successful trials (None without any).
    pub mean_pushes: Option<f64>,
    /// Every trial, ordered by index.
    pub results: Vec<TrialResult>,
    /// The scenes of one trial, for pictures (the reports' rollout strips); `None` when the
    /// summary was read from JSON written without it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub example: Option<TrialFrames>,
}

/// The scenes of one trial: before the first push, then after each push (approach included).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialFrames {
    /// Trial index.
    pub index: usize,
    /// Whether the trial succeeded.
    pub success: bool,
    /// `1 + pushes` scenes.
    pub frames: Vec<SceneState>,
}

impl EvalSummary {
    /// The JSON object of `pushgen eval --json` (and of the reports).
    pub fn to_json(&self) -> serde_json::Value {
        let s = self;
        let mut json = serde_json::json!({
            "policy": s.policy,
            "size_cm": [s.size_cm.0, s.size_cm.1],
            "trials": s.trials,
            "successes": s.successes,
            "success_rate": s.success_rate,
            "success_ci95": [s.success_ci95.0, s.success_ci95.1],
            "mean_travel_m": s.mean_travel_m,
            "mean_pushes": s.mean_pushes,
            "failures": s.results.iter().filter(|r| !r.success).map(|r| serde_json::json!({
                "trial": r.index, "pushes": r.pushes, "final_ori_deg": r.final_ori_deg, "error": r.error,
            })).collect::<Vec<_>>(),
        });
        if !s.shape.is_cuboid() {
            json["shape"] = s.shape.name().into();
        }
        json
    }

    /// A Table I row: `(L, W)  policy  success [ci] / travel m (pushes)`, the size preceded by
    /// the shape's name when it is not the cuboid.
    pub fn table_row(&self) -> String {
        let s = self;
        let travel = s
            .mean_travel_m
            .map_or("-".to_string(), |t| format!("{t:.2}"));
        let pushes = s.mean_pushes.map_or("-".to_string(), |p| format!("{p:.1}"));
        let shape = if s.shape.is_cuboid() {
            String::new()
        } else {
            format!("{} ", s.shape)
        };
        format!(
            "{shape}({}, {})  {:<8}  {:.2} [{:.2}, {:.2}] / {} m  ({} pushes, {} trials)",
            s.size_cm.0,
            s.size_cm.1,
            s.policy,
            s.success_rate,
            s.success_ci95.0,
            s.success_ci95.1,
            travel,
            pushes,
            s.trials
        )
    }
}

/// The 95% Wilson score interval (z = 1.959964) of a binomial proportion; (0, 1) for no trials.
pub fn wilson_interval(successes: usize, trials: usize) -> (f64, f64) {
    if trials == 0 {
        return (0.0, 1.0);
    }
    let n = trials as f64;
    let p = successes as f64 / n;
    let z2 = Z95 * Z95;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = Z95 / denom * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    // The bounds are exactly 0 for no successes and exactly 1 for all; rounding would miss.
    let lo = if successes == 0 {
        0.0
    } else {
        (centre - half).max(0.0)
    };
    let hi = if successes >= trials {
        1.0
    } else {
        (centre + half).min(1.0)
    };
    (lo, hi)
}

/// The initial scene of trial `index` (see the module documentation).
pub fn initial_scene(world: &PushWorld, protocol: &EvalProtocol, index: usize) -> SceneState {
    let mut rng = ChaCha8Rng::seed_from_u64(protocol.seed);
    rng.set_stream(index as u64);
    let cuboid = loop {
        let pose = Pose2::new(0.0, 0.0, rng.random_range(0.0..std::f64::consts::PI));
        if !in_goal_region(pose.ori_deg()) {
            break pose;
        }
    };
    let fp = world.footprint(cuboid);
    let fingertip = loop {
        let x = rng.random_range(-0.35..=0.35);
        let y = rng.random_range(-0.40..=0.0);
        let p = Vec2::new(x, y);
        if start_is_valid(&fp, protocol, p) {
            break p;
        }
    };
    SceneState { cuboid, fingertip }
}

/// The generator of the sensor noise of trial (or sequence) `index` under `seed`: stream
/// `2^63 + index`, apart from the initial scenes' streams.
pub fn sensor_noise_rng(seed: u64, index: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream((1 << 63) | index);
    rng
}

/// Whether `p` satisfies the protocol's initial fingertip rule for the footprint `fp`.
fn start_is_valid(fp: &Footprint, protocol: &EvalProtocol, p: Vec2) -> bool {
    let gap = fp.distance_to_point(p) - FINGERTIP_RADIUS;
    (protocol.min_start_gap..=protocol.max_start_gap).contains(&gap) && p.y < fp.closest_point(p).y
}

/// Runs trial `index` of `protocol` with `policy`.
pub fn run_trial<P: Policy>(
    world: &PushWorld,
    policy: &mut P,
    protocol: &EvalProtocol,
    index: usize,
) -> TrialResult {
    run_recorded_trial(world, policy, protocol, index).0
}

/// [`run_trial`], also returning the scene before the first push and after every push.
pub fn run_recorded_trial<P: Policy>(
    world: &PushWorld,
    policy: &mut P,
    protocol: &EvalProtocol,
    index: usize,
) -> (TrialResult, Vec<SceneState>) {
    run_recorded_trial_seen_by(world, &DepthCamera::default(), policy, protocol, index)
}

/// [`run_recorded_trial`] with the policy's observations rendered by `camera` (its noise, if
/// any, drawn from stream `2^63 + index` of the protocol's seed, apart from the initial
/// scenes' streams, so a trial's noise depends only on (seed, index)).
pub fn run_recorded_trial_seen_by<P: Policy>(
    world: &PushWorld,
    camera: &DepthCamera,
    policy: &mut P,
    protocol: &EvalProtocol,
    index: usize,
) -> (TrialResult, Vec<SceneState>) {
    let mut scene = initial_scene(world, protocol, index);
    let mut frames = vec![scene];
    let mut renderer = policy
        .needs_observation()
        .then(|| Renderer::new(*camera, *world.cuboid()));
    let mut noise =
        (!camera.noise.is_none()).then(|| sensor_noise_rng(protocol.seed, index as u64));
    let mut pushes = 0;
    let mut travel_m = 0.0;
    let mut success = false;
    let mut error = None;
    while pushes < protocol.push_budget {
        let observation = renderer
            .as_mut()
            .map(|r| r.observe(&scene, noise.as_mut().map(|g| g as &mut dyn rand::RngCore)));
        let step = match policy.act(observation.as_ref(), &scene) {
            Ok(step) => step,
            Err(e) => {
                error = Some(e.to_string());
                break;
            }
        };
        if let Some(first) = step.approach.first()
            && first.distance(scene.fingertip) > 1e-9
        {
            error = Some(format!(
                "policy {} started its approach at ({:.4}, {:.4}) m, not at the fingertip ({:.4}, {:.4}) m",
                policy.name(),
                first.x,
                first.y,
                scene.fingertip.x,
                scene.fingertip.y
            ));
            break;
        }
        travel_m += step.approach_length();
        if let Some(last) = step.approach.last() {
            scene.fingertip = *last;
        }
        let outcome = match world.push(&scene, step.push) {
            Ok(outcome) => outcome,
            Err(e) => {
                error = Some(e.to_string());
                break;
            }
        };
        pushes += 1;
        travel_m += outcome.travel;
        scene = outcome.after;
        frames.push(scene);
        if in_goal_region(scene.cuboid.ori_deg()) {
            success = true;
            break;
        }
    }
    let result = TrialResult {
        index,
        success,
        pushes,
        travel_m,
        final_ori_deg: scene.cuboid.ori_deg(),
        error,
    };
    (result, frames)
}

/// Runs every trial of `protocol` in parallel, each with its own policy from `make_policy`.
///
/// Results are ordered by trial index and every trial depends only on (seed, index), so the
/// summary is identical whatever the number of threads. Its example is the first successful
/// trial (trial 0 when none succeeded).
pub fn evaluate<P: Policy, F: Fn() -> P + Sync>(
    world: &PushWorld,
    make_policy: F,
    protocol: &EvalProtocol,
) -> EvalSummary {
    evaluate_seen_by(world, &DepthCamera::default(), make_policy, protocol)
}

/// [`evaluate`] with the policies' observations rendered by `camera` (a noisy sensor, for
/// example; see [`run_recorded_trial_seen_by`]).
pub fn evaluate_seen_by<P: Policy, F: Fn() -> P + Sync>(
    world: &PushWorld,
    camera: &DepthCamera,
    make_policy: F,
    protocol: &EvalProtocol,
) -> EvalSummary {
    let (results, mut frames): (Vec<TrialResult>, Vec<Vec<SceneState>>) = (0..protocol.trials)
        .into_par_iter()
        .map(|i| run_recorded_trial_seen_by(world, camera, &mut make_policy(), protocol, i))
        .unzip();
    let example = results
        .iter()
        .position(|r| r.success)
        .or((!results.is_empty()).then_some(0))
        .map(|i| TrialFrames {
            index: results[i].index,
            success: results[i].success,
            frames: std::mem::take(&mut frames[i]),
        });
    let trials = results.len();
    let won: Vec<&TrialResult> = results.iter().filter(|r| r.success).collect();
    let successes = won.len();
    let mean = |f: fn(&TrialResult) -> f64| {
        (successes > 0).then(|| won.iter().map(|r| f(r)).sum::<f64>() / successes as f64)
    };
    EvalSummary {
        policy: make_policy().name().to_string(),
        size_cm: {
            // Round off the m -> cm conversion's last bits (0.14 m is 14.000000000000002 cm).
            let (a, b) = world.cuboid().size.cm();
            let r = |v: f64| (v * 1e6).round() / 1e6;
            (r(a), r(b))
        },
        shape: world.cuboid().shape,
        trials,
        successes,
        success_rate: if trials > 0 {
            successes as f64 / trials as f64
        } else {
            0.0
        },
        success_ci95: wilson_interval(successes, trials),
        mean_travel_m: mean(|r| r.travel_m),
        mean_pushes: mean(|r| r.pushes as f64),
        results,
        example,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: (f64, f64), b: (f64, f64)) -> bool {
        (a.0 - b.0).abs() < 1e-4 && (a.1 - b.1).abs() < 1e-4
    }

    #[test]
    fn wilson_interval_matches_known_values() {
        assert!(close(wilson_interval(50, 50), (0.9287, 1.0)));
        assert!(close(wilson_interval(0, 10), (0.0, 0.2775)));
        // 5/10: 0.5 +- 0.2634 (symmetric).
        assert!(close(wilson_interval(5, 10), (0.2366, 0.7634)));
        // 45/50: (0.7864, 0.9565).
        assert!(close(wilson_interval(45, 50), (0.7864, 0.9565)));
        assert_eq!(wilson_interval(0, 0), (0.0, 1.0));
        assert_eq!(wilson_interval(7, 7).1, 1.0);
        assert_eq!(wilson_interval(0, 7).0, 0.0);
    }
}

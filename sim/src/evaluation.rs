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
//!
//! # Per-trial conditions
//!
//! [`TrialWorlds`] runs each trial in a world of its own: with a [`Randomisation`], trial `i`
//! is pushed under the physics and seen through the sensor noise that [`trial_conditions`]
//! draws for index `i` (stream `2^62 + i` of the protocol's seed), exactly as sequence `i` of
//! a randomised data set is (`crate::rollout`). The drawn friction and mass factors multiply,
//! and the drawn centre-of-mass shift adds to, whatever the nominal world already has; the
//! drawn sensor noise replaces the camera's own only where the sensor-noise range is not
//! `[0, 0]`. The initial scenes do not depend on the draws.

use crate::camera::{DepthCamera, DepthNoise, Renderer};
use crate::geometry::{Footprint, Pose2, Shape, Vec2, in_goal_region};
use crate::policy::Policy;
use crate::world::{
    CuboidParams, FINGERTIP_RADIUS, PhysicsPerturbation, PushWorld, SceneState, SimError,
};
pub use pushgen_core::Randomisation;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::borrow::Cow;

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

/// The sensor and physics one trial (or one sequence of a data set) runs under.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrialConditions {
    /// The sensor's errors.
    pub noise: DepthNoise,
    /// The physics' multipliers and centre-of-mass shift.
    pub physics: PhysicsPerturbation,
}

/// The conditions of trial (or sequence) `index` under `seed`, drawn from `randomisation`
/// (stream `2^62 + index`): the sensor-noise factor, the table's and the fingertip's friction
/// factors, the mass factor, then the centre-of-mass shift along and across, each uniform in
/// its range. A fixed range draws nothing, so ranges added later leave earlier draws alone.
pub fn trial_conditions(randomisation: &Randomisation, seed: u64, index: u64) -> TrialConditions {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream((1 << 62) | index);
    let mut uniform = |[lo, hi]: [f64; 2]| {
        if lo == hi {
            lo
        } else {
            rng.random_range(lo..=hi)
        }
    };
    let noise = DepthNoise::KINECT.scaled(uniform(randomisation.sensor_noise));
    let mu_table = uniform(randomisation.table_friction);
    let mu_finger = uniform(randomisation.fingertip_friction);
    let mass = uniform(randomisation.mass);
    let s = randomisation.centre_of_mass_shift;
    let along = uniform([-s, s]);
    let across = uniform([-s, s]);
    let physics = PhysicsPerturbation {
        mu_table,
        mu_finger,
        mass,
        com_shift: [along, across],
    };
    TrialConditions { noise, physics }
}

/// Checks `randomisation`'s ranges and that every friction, mass and centre of mass it can
/// draw is one the simulator accepts for `cuboid`, so that a plan or an evaluation is refused
/// before its first trial rather than failing halfway. The accepted set is a box, so its
/// corners decide.
///
/// # Errors
///
/// [`SimError::InvalidParameter`] naming the range out of bounds, or the parameter that a
/// range's end would put outside the supported range.
pub fn check_randomisation(
    cuboid: &CuboidParams,
    randomisation: &Randomisation,
) -> Result<(), SimError> {
    randomisation
        .validate()
        .map_err(|e| SimError::InvalidParameter {
            name: e.field,
            message: e.message,
        })?;
    let s = randomisation.centre_of_mass_shift;
    for mu_table in randomisation.table_friction {
        for mu_finger in randomisation.fingertip_friction {
            for mass in randomisation.mass {
                for along in [-s, s] {
                    for across in [-s, s] {
                        cuboid.perturbed(&PhysicsPerturbation {
                            mu_table,
                            mu_finger,
                            mass,
                            com_shift: [along, across],
                        })?;
                    }
                }
            }
        }
    }
    Ok(())
}

/// The worlds an evaluation's trials run in: a nominal world and camera and, optionally, a
/// [`Randomisation`] that gives each trial its own physics and sensor noise (see the module
/// documentation).
#[derive(Clone, Copy)]
pub struct TrialWorlds<'a> {
    nominal: &'a PushWorld,
    camera: DepthCamera,
    randomisation: Randomisation,
}

impl<'a> TrialWorlds<'a> {
    /// Every trial in `world`, seen by `camera`.
    pub fn fixed(world: &'a PushWorld, camera: DepthCamera) -> Self {
        Self {
            nominal: world,
            camera,
            randomisation: Randomisation::NONE,
        }
    }

    /// Each trial in `world` under conditions drawn from `randomisation`.
    ///
    /// # Errors
    ///
    /// As [`check_randomisation`].
    pub fn randomised(
        world: &'a PushWorld,
        camera: DepthCamera,
        randomisation: Randomisation,
    ) -> Result<Self, SimError> {
        check_randomisation(world.cuboid(), &randomisation)?;
        Ok(Self {
            nominal: world,
            camera,
            randomisation,
        })
    }

    /// The world every trial's conditions are applied to.
    pub fn nominal(&self) -> &'a PushWorld {
        self.nominal
    }

    /// The ranges each trial's conditions are drawn from.
    pub fn randomisation(&self) -> &Randomisation {
        &self.randomisation
    }

    /// The world and camera of trial `index` under `seed` (the nominal ones, borrowed, when
    /// nothing is randomised).
    ///
    /// # Errors
    ///
    /// The world's error for a drawn condition it does not support (not reached for worlds
    /// made by [`TrialWorlds::randomised`], which checked every corner).
    pub fn trial(
        &self,
        seed: u64,
        index: u64,
    ) -> Result<(Cow<'a, PushWorld>, DepthCamera), SimError> {
        if self.randomisation.is_none() {
            return Ok((Cow::Borrowed(self.nominal), self.camera));
        }
        let conditions = trial_conditions(&self.randomisation, seed, index);
        let world = PushWorld::new(
            self.nominal.cuboid().perturbed(&conditions.physics)?,
            *self.nominal.physics(),
        )?;
        let mut camera = self.camera;
        if self.randomisation.sensor_noise != [0.0, 0.0] {
            camera.noise = conditions.noise;
        }
        Ok((Cow::Owned(world), camera))
    }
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

/// Trial `index` of `protocol` in its world of `worlds` ([`TrialWorlds::trial`]), recorded as
/// [`run_recorded_trial_seen_by`] records it. A world that cannot be built for the trial ends
/// it before its first push, as a failure carrying the world's error.
pub fn run_recorded_trial_in<P: Policy>(
    worlds: &TrialWorlds<'_>,
    policy: &mut P,
    protocol: &EvalProtocol,
    index: usize,
) -> (TrialResult, Vec<SceneState>) {
    match worlds.trial(protocol.seed, index as u64) {
        Ok((world, camera)) => run_recorded_trial_seen_by(&world, &camera, policy, protocol, index),
        Err(e) => {
            let scene = initial_scene(worlds.nominal(), protocol, index);
            let result = TrialResult {
                index,
                success: false,
                pushes: 0,
                travel_m: 0.0,
                final_ori_deg: scene.cuboid.ori_deg(),
                error: Some(e.to_string()),
            };
            (result, vec![scene])
        }
    }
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
    evaluate_in(&TrialWorlds::fixed(world, *camera), make_policy, protocol)
}

/// [`evaluate`] with each trial in its world of `worlds` (per-trial physics and sensor noise
/// when they are randomised; see the module documentation).
pub fn evaluate_in<P: Policy, F: Fn() -> P + Sync>(
    worlds: &TrialWorlds<'_>,
    make_policy: F,
    protocol: &EvalProtocol,
) -> EvalSummary {
    let world = worlds.nominal();
    let (results, mut frames): (Vec<TrialResult>, Vec<Vec<SceneState>>) = (0..protocol.trials)
        .into_par_iter()
        .map(|i| run_recorded_trial_in(worlds, &mut make_policy(), protocol, i))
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

//! The failure classifier on hand-made trials of each kind, the first departure from a
//! hand-made expert, and a real failed trial diagnosed end to end.

use pushgen_sim::PushAction;
use pushgen_sim::evaluation::EvalProtocol;
use pushgen_sim::failure::{
    FailureMode, TrialMotion, classify, diagnose, diagnose_failures, first_departure, turn_deg,
};
use pushgen_sim::mdp::{ExpertPolicy, Solution, SolveParams, StateSpace, TransitionParams};
use pushgen_sim::{
    CuboidParams, CuboidSize, Observation, PhysicsParams, Policy, PolicyError, PolicyStep, Pose2,
    PushWorld, SceneState, Vec2,
};
use std::sync::Arc;

/// Scenes with the cuboid at `(x, 0)` with orientation `ori` degrees, one per entry.
fn frames(poses: &[(f64, f64)]) -> Vec<SceneState> {
    poses
        .iter()
        .map(|&(x, ori)| SceneState {
            cuboid: Pose2::from_deg(x, 0.0, ori),
            fingertip: Vec2::new(x, -0.1),
        })
        .collect()
}

fn mode(poses: &[(f64, f64)]) -> FailureMode {
    classify(None, &TrialMotion::of(&frames(poses)), 200, 180)
}

#[test]
fn turns_wrap_around_the_long_axis() {
    assert_eq!(turn_deg(10.0, 20.0), 10.0);
    assert_eq!(turn_deg(170.0, 10.0), 20.0);
    assert_eq!(turn_deg(10.0, 170.0), -20.0);
    assert_eq!(turn_deg(0.0, 90.0), 90.0);
}

#[test]
fn each_kind_of_failure_is_named() {
    let moving = |i: usize| i as f64 * 0.01;
    // A refused step is a policy error whatever the motion.
    let m = TrialMotion::of(&frames(&[(0.0, 30.0), (0.01, 35.0)]));
    assert_eq!(
        classify(Some("network output NaN"), &m, 200, 200),
        FailureMode::PolicyError
    );
    // The camera lost the cuboid.
    assert_eq!(classify(None, &m, 200, 49), FailureMode::OutOfView);
    assert_ne!(classify(None, &m, 200, 50), FailureMode::OutOfView);
    // One push from 60 to 120 degrees jumps the goal region (75, 105).
    assert_eq!(
        mode(&[(0.0, 50.0), (0.01, 60.0), (0.02, 120.0)]),
        FailureMode::Overshot
    );
    // ... but 10 to 170 is a 20-degree turn through 0, not across the goal.
    assert_ne!(mode(&[(0.0, 10.0), (0.01, 170.0)]), FailureMode::Overshot);
    // Five pushes that move nothing at the end.
    let mut stuck: Vec<(f64, f64)> = (0..4).map(|i| (moving(i), 30.0 + 5.0 * i as f64)).collect();
    stuck.extend(std::iter::repeat_n((0.0301, 45.2), 6));
    assert_eq!(mode(&stuck), FailureMode::Stuck);
    // Back and forth: three reversals.
    let osc: Vec<(f64, f64)> = [30.0, 40.0, 32.0, 41.0, 33.0, 34.0]
        .iter()
        .enumerate()
        .map(|(i, o)| (moving(i), *o))
        .collect();
    assert_eq!(mode(&osc), FailureMode::Oscillating);
    // Small wobbles below the noise floor are not reversals.
    let wobble: Vec<(f64, f64)> = [30.0, 35.0, 34.8, 40.0, 39.9, 45.0]
        .iter()
        .enumerate()
        .map(|(i, o)| (moving(i), *o))
        .collect();
    assert_eq!(TrialMotion::of(&frames(&wobble)).reversals, 0);
    assert_eq!(mode(&wobble), FailureMode::SlowProgress);
    // Turned away from the goal.
    let away: Vec<(f64, f64)> = [60.0, 55.0, 50.0, 45.0]
        .iter()
        .enumerate()
        .map(|(i, o)| (moving(i), *o))
        .collect();
    assert_eq!(mode(&away), FailureMode::WrongWay);
    // Toward the goal from the other side (150 -> 120) is progress.
    let other_side: Vec<(f64, f64)> = [150.0, 140.0, 130.0, 120.0]
        .iter()
        .enumerate()
        .map(|(i, o)| (moving(i), *o))
        .collect();
    assert_eq!(mode(&other_side), FailureMode::SlowProgress);
    let m = TrialMotion::of(&frames(&other_side));
    assert!((m.start_goal_distance_deg - 60.0).abs() < 1e-9, "{m:?}");
    assert!((m.end_goal_distance_deg - 30.0).abs() < 1e-9, "{m:?}");
    assert!((m.displacement_m - 0.03).abs() < 1e-12);
}

/// An expert whose greedy action is `forward2` in every state, valuing `forward1` as highly
/// and every other action lower.
fn forward_expert(size: CuboidSize) -> ExpertPolicy {
    let space = StateSpace::default();
    let n = space.len();
    let mut q = vec![0.0f32; n * 8];
    for s in 0..n {
        q[s * 8 + PushAction::Forward2.index()] = 1.0;
        q[s * 8 + PushAction::Forward1.index()] = 1.0;
    }
    ExpertPolicy::new(Arc::new(Solution {
        params: TransitionParams {
            cuboid: CuboidParams::new(size),
            physics: PhysicsParams::default(),
            space,
            samples: 1,
            seed: 0,
            randomisation: pushgen_sim::evaluation::Randomisation::NONE,
        },
        values: vec![1.0; n],
        q,
        policy: vec![PushAction::Forward2.index() as u8; n],
        solve: SolveParams::default(),
        sweeps: 1,
        residual: 0.0,
    }))
}

#[test]
fn the_first_departure_is_the_first_push_nearer_a_worse_action() {
    let size = CuboidSize::from_cm(6.0, 14.0).unwrap();
    let expert = forward_expert(size);
    let scenes = frames(&[(0.0, 30.0), (0.0, 32.0), (0.0, 34.0), (0.0, 36.0)]);
    let pushes = [
        Vec2::new(0.001, 0.019),  // forward2: the expert's
        Vec2::new(0.0, 0.011),    // forward1: another action, valued as highly
        Vec2::new(-0.018, 0.003), // left2: worse
        Vec2::new(0.0, 0.02),
    ];
    let d = first_departure(&expert, &scenes, &pushes).unwrap();
    assert_eq!(d.step, 2);
    assert_eq!(
        (&*d.expert_action, &*d.nearest_action),
        ("forward2", "left2")
    );
    assert_eq!(d.q_gap, 1.0);
    assert!((d.off_action_m - (0.002f64.hypot(0.003))).abs() < 1e-9);
    assert_eq!(d.expert_push, [0.0, 0.02]);
    assert!(first_departure(&expert, &scenes[..2], &pushes[..2]).is_none());
}

/// Pushes 1 cm to the right whatever it sees: it walks away from the cuboid.
struct RightOnly;

impl Policy for RightOnly {
    fn name(&self) -> &str {
        "right-only"
    }
    fn needs_observation(&self) -> bool {
        true
    }
    fn act(
        &mut self,
        _observation: Option<&Observation>,
        _scene: &SceneState,
    ) -> Result<PolicyStep, PolicyError> {
        Ok(PolicyStep::push(Vec2::new(0.01, 0.0)))
    }
}

#[test]
fn a_real_failed_trial_is_diagnosed() {
    let size = CuboidSize::from_cm(6.0, 14.0).unwrap();
    let world = PushWorld::new(CuboidParams::new(size), PhysicsParams::default()).unwrap();
    let protocol = EvalProtocol {
        trials: 3,
        push_budget: 12,
        ..EvalProtocol::default()
    };
    let expert = forward_expert(size);
    let d = diagnose(&world, &mut RightOnly, Some(&expert), &protocol, 0).unwrap();
    assert_eq!(d.index, 0);
    assert_eq!(d.pushes, 12);
    assert!(d.start_pixels > 50, "{d:?}");
    // Pushing sideways from a start 5-20 cm away never touches the cuboid.
    assert_eq!(d.mode, FailureMode::Stuck, "{d:?}");
    assert_eq!(d.motion.total_turn_deg, 0.0);
    let dep = d.departure.as_ref().unwrap();
    assert_eq!((dep.step, &*dep.nearest_action), (0, "right1"));
    assert_eq!(d.departures, 12);
    let all = diagnose_failures(&world, || RightOnly, Some(&expert), &protocol);
    assert_eq!(all.iter().map(|d| d.index).collect::<Vec<_>>(), [0, 1, 2]);
    assert_eq!(all[0], d);
}

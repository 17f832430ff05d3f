//! The edge rules of `pushgen_sim::rollout::expert_rollout`, the one rollout implementation
//! that campaigns and `pushgen-trainer gen-data` share: a start already in the goal records no
//! step, a push the world refuses fails the rollout (no partial sequence), and `max_steps`
//! bounds the pushes. (`tests/evaluation.rs` checks full rollouts of a real expert.)

use pushgen_sim::evaluation::{EvalProtocol, initial_scene};
use pushgen_sim::geometry::in_goal_region;
use pushgen_sim::mdp::{
    ExpertPolicy, SolveParams, StateSpace, TransitionParams, estimate_transitions, value_iteration,
};
use pushgen_sim::rollout::expert_rollout;
use pushgen_sim::{
    CuboidParams, CuboidSize, DepthCamera, PhysicsParams, Pose2, PushWorld, Renderer, SceneState,
    SimError, Vec2,
};
use std::sync::{Arc, OnceLock};

fn cuboid() -> CuboidParams {
    CuboidParams::new(CuboidSize::from_cm(6.0, 14.0).unwrap())
}

fn world() -> PushWorld {
    PushWorld::new(cuboid(), PhysicsParams::default()).unwrap()
}

fn renderer() -> Renderer {
    Renderer::new(DepthCamera::default(), cuboid())
}

/// A very coarse expert (4 cm cells, 15-degree bins, one sample: 3,072 states, a second or
/// two to build). Its quality does not matter here, only that it decides something.
fn expert() -> ExpertPolicy {
    static SOLUTION: OnceLock<Arc<pushgen_sim::mdp::Solution>> = OnceLock::new();
    let solution = SOLUTION.get_or_init(|| {
        let params = TransitionParams {
            cuboid: cuboid(),
            physics: PhysicsParams::default(),
            space: StateSpace {
                cell: 0.04,
                ori_bins: 12,
                ..StateSpace::default()
            },
            samples: 1,
            seed: 1,
        };
        let table = estimate_transitions(&params, 0..params.space.len(), &|_| {}).unwrap();
        Arc::new(value_iteration(&table, &SolveParams::default()).unwrap())
    });
    ExpertPolicy::new(solution.clone())
}

#[test]
fn a_start_in_the_goal_region_records_no_step() {
    let w = world();
    // 90 degrees is the middle of the goal region; the fingertip 15 cm in front of the cuboid.
    let start = SceneState {
        cuboid: Pose2::from_deg(0.0, 0.0, 90.0),
        fingertip: Vec2::new(0.0, -0.15),
    };
    assert!(in_goal_region(start.cuboid.ori_deg()));
    let r = expert_rollout(&w, &mut renderer(), &expert(), start, 50).unwrap();
    assert!(r.steps.is_empty(), "{} steps recorded", r.steps.len());
    assert!(r.reached_goal);
    assert_eq!(r.last, start);
    // Even with no push allowed the start counts as reached.
    let r = expert_rollout(&w, &mut renderer(), &expert(), start, 0).unwrap();
    assert!(r.steps.is_empty() && r.reached_goal);
}

#[test]
fn a_refused_push_fails_the_rollout_without_a_partial_sequence() {
    let w = world();
    // The fingertip at the cuboid's centre: the world refuses any push from there. The start
    // is outside the goal region, so the expert decides and the rollout tries its push.
    let start = SceneState {
        cuboid: Pose2::from_deg(0.0, 0.0, 30.0),
        fingertip: Vec2::new(0.0, 0.0),
    };
    assert!(!in_goal_region(start.cuboid.ori_deg()));
    let expert = expert();
    let push = expert.action(&start).displacement(w.cuboid().size, &start);
    let refused = w.push(&start, push).unwrap_err();
    assert!(
        matches!(refused, SimError::FingertipInsideCuboid { .. }),
        "{refused}"
    );
    let e = expert_rollout(&w, &mut renderer(), &expert, start, 50).unwrap_err();
    assert_eq!(e, refused);
}

#[test]
fn max_steps_bounds_the_pushes_and_every_step_is_a_push_the_world_made() {
    let w = world();
    let expert = expert();
    let start = initial_scene(&w, &EvalProtocol::default(), 0);
    assert!(!in_goal_region(start.cuboid.ori_deg()));
    let none = expert_rollout(&w, &mut renderer(), &expert, start, 0).unwrap();
    assert!(none.steps.is_empty());
    assert!(!none.reached_goal);
    assert_eq!(none.last, start);
    for max_steps in [1, 3] {
        let r = expert_rollout(&w, &mut renderer(), &expert, start, max_steps).unwrap();
        assert!((1..=max_steps).contains(&r.steps.len()), "{max_steps}");
        // Fewer steps than allowed only when the goal was reached.
        assert!(r.reached_goal || r.steps.len() == max_steps, "{max_steps}");
        assert_eq!(r.reached_goal, in_goal_region(r.last.cuboid.ori_deg()));
        assert_eq!(r.steps[0].scene, start);
        for (k, step) in r.steps.iter().enumerate() {
            let after = w.push(&step.scene, step.action).unwrap().after;
            let next = r.steps.get(k + 1).map_or(r.last, |s| s.scene);
            assert_eq!(after, next, "step {k} leads to the next record");
        }
    }
}

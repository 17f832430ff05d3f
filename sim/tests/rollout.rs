//! The edge rules of `pushgen_sim::rollout::expert_rollout`, the one rollout implementation
//! that campaigns and `pushgen-trainer gen-data` share: a start already in the goal records no
//! step, a push the world refuses fails the rollout (no partial sequence), and `max_steps`
//! bounds the pushes. (`tests/evaluation.rs` checks full rollouts of a real expert.) And
//! `RolloutPlan`, which campaigns roll sequences out with: without randomisation exactly
//! `expert_rollout`, with it reproducible per sequence and seen and pushed under the sensor
//! and friction drawn for that sequence; and its DAgger sequences (`learner_rollout`): another
//! policy pushes, the expert labels every state it visits.

use pushgen_sim::camera::DepthNoise;
use pushgen_sim::evaluation::trial_conditions;
use pushgen_sim::evaluation::{EvalProtocol, initial_scene, sensor_noise_rng};
use pushgen_sim::geometry::in_goal_region;
use pushgen_sim::mdp::{
    ExpertPolicy, SolveParams, StateSpace, TransitionParams, estimate_transitions, value_iteration,
};
use pushgen_sim::rollout::{Randomisation, RolloutPlan, expert_rollout};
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
            randomisation: pushgen_sim::evaluation::Randomisation::NONE,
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

/// A fingertip farther from the cuboid than the grid's bound is labelled by the nearest edge
/// cell, and the decision says so; one inside the grid is not clamped, and neither is any
/// state an expert rollout from the protocol's starts visits.
#[test]
fn a_fingertip_off_the_state_grid_is_clamped_and_the_decision_says_so() {
    let e = expert();
    let bound = StateSpace::default().x_max;
    let cuboid = Pose2::new(0.0, 0.0, 0.3);
    let at = |x: f64, y: f64| SceneState {
        cuboid,
        fingertip: Vec2::new(x, y),
    };
    let inside = e.decide(&at(0.0, -0.1));
    assert!(!inside.clamped);
    let beyond = e.decide(&at(0.0, -(bound + 0.05)));
    assert!(beyond.clamped);
    let edge = e.decide(&at(0.0, -(bound - 0.01)));
    assert!(!edge.clamped);
    assert_eq!(
        beyond.state, edge.state,
        "clamped to the edge cell below it"
    );
    assert!(e.decide(&at(bound + 0.3, 0.0)).clamped);
    let w = world();
    for trial in 0..4 {
        let start = initial_scene(&w, &EvalProtocol::default(), trial);
        let r = expert_rollout(&w, &mut renderer(), &e, start, 20).unwrap();
        assert!(r.steps.iter().all(|s| !s.off_grid), "trial {trial}");
    }
}

fn plan(randomisation: Randomisation, max_steps: usize) -> RolloutPlan {
    let protocol = EvalProtocol {
        seed: 7,
        ..EvalProtocol::default()
    };
    RolloutPlan::new(world(), expert(), protocol, max_steps, randomisation).unwrap()
}

const RANDOMISED: Randomisation = Randomisation {
    sensor_noise: [0.5, 1.5],
    table_friction: [0.7, 1.3],
    fingertip_friction: [0.7, 1.3],
    ..Randomisation::NONE
};

/// [`RANDOMISED`] with the mass and the centre of mass randomised too.
const RANDOMISED_MASS: Randomisation = Randomisation {
    mass: [0.5, 2.0],
    centre_of_mass_shift: 0.5,
    ..RANDOMISED
};

#[test]
fn a_plan_without_randomisation_is_expert_rollout_from_the_protocols_starts() {
    let p = plan(Randomisation::NONE, 4);
    let protocol = EvalProtocol {
        seed: 7,
        ..EvalProtocol::default()
    };
    let mut r = p.renderer();
    for sequence in 0..3 {
        let start = initial_scene(&world(), &protocol, sequence as usize);
        let expected = expert_rollout(&world(), &mut renderer(), &expert(), start, 4).unwrap();
        assert_eq!(p.rollout(&mut r, sequence).unwrap(), expected, "{sequence}");
    }
}

#[test]
fn drawn_conditions_lie_in_their_ranges_differ_between_sequences_and_repeat_per_seed() {
    let draws: Vec<_> = (0..20)
        .map(|i| trial_conditions(&RANDOMISED, 7, i))
        .collect();
    for c in &draws {
        assert!((0.7..=1.3).contains(&c.physics.mu_table), "{c:?}");
        assert!((0.7..=1.3).contains(&c.physics.mu_finger), "{c:?}");
        assert_eq!(c.physics.mass, 1.0);
        let k = DepthNoise::KINECT;
        let s = c.noise.sigma_at_1m / k.sigma_at_1m;
        assert!((0.5..=1.5).contains(&s), "{c:?}");
        // Every field is the Kinect's scaled by the one drawn factor (to rounding).
        let e = k.scaled(s);
        for (got, want) in [
            (c.noise.quantisation_at_1m, e.quantisation_at_1m),
            (c.noise.max_incidence_deg, e.max_incidence_deg),
            (c.noise.edge_dropout, e.edge_dropout),
            (c.noise.edge_jump, e.edge_jump),
        ] {
            assert!((got - want).abs() < 1e-12, "{c:?} against {e:?}");
        }
    }
    assert!(draws.windows(2).all(|w| w[0] != w[1]));
    assert_eq!(trial_conditions(&RANDOMISED, 7, 3), draws[3]);
    assert_ne!(trial_conditions(&RANDOMISED, 8, 3), draws[3]);
    let fixed = Randomisation {
        table_friction: [1.2, 1.2],
        ..Randomisation::NONE
    };
    let c = trial_conditions(&fixed, 7, 0);
    assert_eq!(c.physics.mu_table, 1.2);
    assert!(c.noise.is_none());
    assert_eq!(DepthNoise::KINECT.scaled(1.0), DepthNoise::KINECT);
    assert!(DepthNoise::KINECT.scaled(0.0).is_none());
}

/// The mass and centre-of-mass draws come after the sensor's and friction's, so a spec that
/// randomises only those draws exactly what it drew before mass randomisation existed.
#[test]
fn mass_and_centre_of_mass_draws_lie_in_their_ranges_and_leave_the_other_draws_alone() {
    for i in 0..20 {
        let c = trial_conditions(&RANDOMISED_MASS, 7, i);
        let without = trial_conditions(&RANDOMISED, 7, i);
        assert_eq!(c.noise, without.noise);
        assert_eq!(
            (c.physics.mu_table, c.physics.mu_finger),
            (without.physics.mu_table, without.physics.mu_finger)
        );
        assert_eq!(
            (without.physics.mass, without.physics.com_shift),
            (1.0, [0.0, 0.0])
        );
        assert!((0.5..=2.0).contains(&c.physics.mass), "{c:?}");
        for shift in c.physics.com_shift {
            assert!((-0.5..=0.5).contains(&shift), "{c:?}");
        }
    }
    let shifts: Vec<_> = (0..20)
        .map(|i| trial_conditions(&RANDOMISED_MASS, 7, i).physics.com_shift)
        .collect();
    assert!(shifts.iter().any(|s| s[0] < 0.0) && shifts.iter().any(|s| s[0] > 0.0));
    assert!(shifts.iter().any(|s| s[1] < 0.0) && shifts.iter().any(|s| s[1] > 0.0));
    // A sequence under a heavier, off-centre object is pushed differently and repeats.
    let p = plan(RANDOMISED_MASS, 20);
    let first = p.rollout(&mut p.renderer(), 0).unwrap();
    assert_eq!(p.rollout(&mut p.renderer(), 0).unwrap(), first);
    let light = plan(RANDOMISED, 20).rollout(&mut renderer(), 0).unwrap();
    assert_ne!(first, light);
}

#[test]
fn a_randomised_sequence_is_seen_and_pushed_under_its_own_conditions_and_repeats() {
    let p = plan(RANDOMISED, 20);
    let mut r = p.renderer();
    let first = p.rollout(&mut r, 0).unwrap();
    // The same renderer after another sequence, and a fresh one: the same bytes.
    p.rollout(&mut r, 1).unwrap();
    assert_eq!(p.rollout(&mut r, 0).unwrap(), first);
    assert_eq!(p.rollout(&mut p.renderer(), 0).unwrap(), first);

    let nominal = plan(Randomisation::NONE, 20)
        .rollout(&mut renderer(), 0)
        .unwrap();
    assert_eq!(
        first.steps[0].scene, nominal.steps[0].scene,
        "the same start"
    );
    let scenes = |r: &pushgen_sim::rollout::Rollout| {
        let mut s: Vec<SceneState> = r.steps.iter().map(|s| s.scene).collect();
        s.push(r.last);
        s
    };
    assert_ne!(
        scenes(&first),
        scenes(&nominal),
        "pushed under other friction"
    );
    assert_ne!(
        first.steps[0].observation, nominal.steps[0].observation,
        "seen through a noisy sensor"
    );
    // The first image is the drawn sensor's, with the noise from stream 2^63 + sequence.
    let c = p.conditions(0);
    let mut noisy = Renderer::new(
        DepthCamera {
            noise: c.noise,
            ..DepthCamera::default()
        },
        cuboid(),
    );
    let mut rng = sensor_noise_rng(7, 0);
    assert_eq!(
        noisy.observe(&first.steps[0].scene, Some(&mut rng)),
        first.steps[0].observation
    );
    // Every push is the drawn friction's world's.
    let drawn = PushWorld::new(
        cuboid().perturbed(&c.physics).unwrap(),
        PhysicsParams::default(),
    )
    .unwrap();
    for (k, step) in first.steps.iter().enumerate() {
        let after = drawn.push(&step.scene, step.action).unwrap().after;
        let next = first.steps.get(k + 1).map_or(first.last, |s| s.scene);
        assert_eq!(after, next, "step {k}");
    }
}

#[test]
fn the_widest_ranges_fit_the_worlds_supported_friction_and_a_narrower_world_is_refused() {
    use pushgen_core::randomisation::{
        FRICTION_FACTOR_BOUNDS, MASS_FACTOR_BOUNDS, MAX_CENTRE_OF_MASS_SHIFT, SENSOR_NOISE_BOUNDS,
    };
    let widest = Randomisation {
        sensor_noise: SENSOR_NOISE_BOUNDS,
        table_friction: FRICTION_FACTOR_BOUNDS,
        fingertip_friction: FRICTION_FACTOR_BOUNDS,
        mass: MASS_FACTOR_BOUNDS,
        centre_of_mass_shift: MAX_CENTRE_OF_MASS_SHIFT,
    };
    // The default cuboid: every spec the coordinator accepts can be rolled out.
    RolloutPlan::new(world(), expert(), EvalProtocol::default(), 4, widest).unwrap();
    // A slipperier table than the default: 0.1x would leave the world's range, and the plan
    // says so before any sequence runs.
    let slippery = PushWorld::new(
        CuboidParams {
            mu_table: 0.3,
            ..cuboid()
        },
        PhysicsParams::default(),
    )
    .unwrap();
    let e = RolloutPlan::new(slippery, expert(), EvalProtocol::default(), 4, widest)
        .err()
        .unwrap();
    assert!(e.to_string().contains("mu_table"), "{e}");
}

#[test]
fn a_plan_refuses_a_range_out_of_bounds_naming_it() {
    let bad = Randomisation {
        fingertip_friction: [0.5, 4.0],
        ..Randomisation::NONE
    };
    let e = RolloutPlan::new(world(), expert(), EvalProtocol::default(), 4, bad)
        .err()
        .unwrap();
    assert!(e.to_string().contains("fingertip_friction"), "{e}");
}

/// The expert as the learner: DAgger's sequence is then the expert's own rollout, step for
/// step, with and without randomisation (the same start, sensor, noise stream and physics).
#[test]
fn a_learner_rollout_of_the_expert_is_the_experts_rollout() {
    for randomisation in [Randomisation::NONE, RANDOMISED] {
        let p = plan(randomisation, 6);
        let mut r = p.renderer();
        for sequence in 0..3 {
            let expected = p.rollout(&mut r, sequence).unwrap();
            let (got, trial) = p.learner_rollout(&mut expert(), sequence).unwrap();
            assert_eq!(got, expected, "sequence {sequence}");
            assert_eq!(trial.pushes, expected.steps.len());
            assert_eq!(trial.success, expected.reached_goal);
        }
    }
}

/// A learner that always pushes 2 cm forward.
struct PushForward;

impl pushgen_sim::Policy for PushForward {
    fn name(&self) -> &str {
        "forward"
    }
    fn needs_observation(&self) -> bool {
        true
    }
    fn act(
        &mut self,
        observation: Option<&pushgen_sim::Observation>,
        _scene: &SceneState,
    ) -> Result<pushgen_sim::PolicyStep, pushgen_sim::PolicyError> {
        assert!(observation.is_some());
        Ok(pushgen_sim::PolicyStep::push(Vec2::new(0.0, 0.02)))
    }
}

/// Another learner: the world carries out its pushes, and every state it visits is labelled
/// with the expert's decision there, seen by the camera as the learner saw it.
#[test]
fn a_learner_rollout_records_the_learners_states_with_the_experts_labels() {
    let p = plan(Randomisation::NONE, 8);
    let w = world();
    let e = expert();
    let mut r = renderer();
    for sequence in 0..2 {
        let (got, trial) = p.learner_rollout(&mut PushForward, sequence).unwrap();
        assert!(!got.steps.is_empty());
        assert_eq!(
            got.steps.len(),
            trial.pushes + trial.error.is_some() as usize
        );
        let protocol = EvalProtocol {
            seed: 7,
            ..EvalProtocol::default()
        };
        assert_eq!(
            got.steps[0].scene,
            initial_scene(&w, &protocol, sequence as usize)
        );
        for (i, step) in got.steps.iter().enumerate() {
            let decision = e.decide(&step.scene);
            assert_eq!(step.state_index, decision.state);
            assert_eq!(step.q_values, decision.q);
            assert_eq!(step.off_grid, decision.clamped);
            assert_eq!(
                step.action,
                decision.action.displacement(cuboid().body(), &step.scene)
            );
            assert_eq!(step.observation, r.observe(&step.scene, None));
            // The next state is the learner's push carried out, not the expert's.
            let after = w.push(&step.scene, Vec2::new(0.0, 0.02));
            match got.steps.get(i + 1) {
                Some(next) => assert_eq!(next.scene, after.unwrap().after),
                None if trial.error.is_none() => assert_eq!(got.last, after.unwrap().after),
                None => assert!(after.is_err()),
            }
        }
        assert_eq!(got.reached_goal, trial.success);
    }
}

/// A learner that always pushes 3 cm towards the robot, away from the cuboid's start.
struct PushAway;

impl pushgen_sim::Policy for PushAway {
    fn name(&self) -> &str {
        "away"
    }
    fn needs_observation(&self) -> bool {
        true
    }
    fn act(
        &mut self,
        _observation: Option<&pushgen_sim::Observation>,
        _scene: &SceneState,
    ) -> Result<pushgen_sim::PolicyStep, pushgen_sim::PolicyError> {
        Ok(pushgen_sim::PolicyStep::push(Vec2::new(0.0, -0.03)))
    }
}

/// A learner that walks off the expert's state grid is labelled up to its last state on
/// the grid and no further (the expert has no decision off it), while its trial runs to the
/// push budget: the labels stop, the learner does not.
#[test]
fn a_learner_rollout_is_labelled_only_while_the_learner_is_on_the_experts_grid() {
    let e = expert();
    // 3 cm a push from the protocol's starts leaves the grid well within 40 pushes.
    let p = plan(Randomisation::NONE, 40);
    for sequence in 0..2 {
        let (got, trial) = p.learner_rollout(&mut PushAway, sequence).unwrap();
        assert!(!trial.success);
        assert_eq!(trial.pushes, 40, "the learner pushes on to the budget");
        assert!(!got.steps.is_empty() && got.steps.len() < trial.pushes);
        assert!(
            got.steps
                .iter()
                .all(|s| !s.off_grid && !e.decide(&s.scene).clamped)
        );
        // The step after the last labelled one is the first state off the grid.
        let last = got.steps.last().unwrap().scene;
        let next = world().push(&last, Vec2::new(0.0, -0.03)).unwrap().after;
        assert!(e.decide(&next).clamped, "sequence {sequence}");
    }
}

//! The evaluation harness: the initial-scene protocol, reproducibility, and the scripted
//! baseline's closed-loop performance and collision-free approaches.

use pushgen_sim::baseline::BaselinePolicy;
use pushgen_sim::evaluation::{EvalProtocol, evaluate, initial_scene, run_trial};
use pushgen_sim::geometry::in_goal_region;
use pushgen_sim::mdp::{ExpertPolicy, SolveParams, estimate_transitions, value_iteration};
use pushgen_sim::world::FINGERTIP_RADIUS;
use pushgen_sim::{CuboidParams, CuboidSize, PhysicsParams, Policy, PushWorld};
use std::sync::{Arc, OnceLock};

fn size_6x14() -> CuboidSize {
    CuboidSize::from_cm(6.0, 14.0).unwrap()
}

fn world() -> PushWorld {
    PushWorld::new(CuboidParams::new(size_6x14()), PhysicsParams::default()).unwrap()
}

fn protocol(trials: usize) -> EvalProtocol {
    EvalProtocol {
        trials,
        ..EvalProtocol::default()
    }
}

#[test]
fn initial_scenes_respect_the_protocol() {
    let w = world();
    let p = EvalProtocol::default();
    for i in 0..200 {
        let s = initial_scene(&w, &p, i);
        assert_eq!((s.cuboid.x, s.cuboid.y), (0.0, 0.0));
        assert!(
            (0.0..std::f64::consts::PI).contains(&s.cuboid.theta),
            "{s:?}"
        );
        assert!(!in_goal_region(s.cuboid.ori_deg()), "trial {i}: {s:?}");
        let fp = w.footprint(s.cuboid);
        let gap = fp.distance_to_point(s.fingertip) - FINGERTIP_RADIUS;
        assert!((0.05..=0.20).contains(&gap), "trial {i}: gap {gap}");
        assert!(s.fingertip.y < fp.closest_point(s.fingertip).y, "trial {i}");
        assert!(s.fingertip.y <= 0.0 && s.fingertip.x.abs() <= 0.35);
    }
    // Different indices and seeds give different scenes.
    assert_ne!(initial_scene(&w, &p, 0), initial_scene(&w, &p, 1));
    let other = EvalProtocol { seed: 2, ..p };
    assert_ne!(initial_scene(&w, &p, 0), initial_scene(&w, &other, 0));
}

#[test]
fn trials_and_summaries_are_reproducible() {
    let w = world();
    let p = protocol(4);
    let mut a = BaselinePolicy::new(size_6x14());
    let mut b = BaselinePolicy::new(size_6x14());
    assert_eq!(run_trial(&w, &mut a, &p, 3), run_trial(&w, &mut b, &p, 3));
    let make = || BaselinePolicy::new(size_6x14());
    let first = evaluate(&w, make, &p);
    assert_eq!(first, evaluate(&w, make, &p));
    assert_eq!(
        first.results.iter().map(|r| r.index).collect::<Vec<_>>(),
        [0, 1, 2, 3]
    );
    // A trial run alone equals the same trial inside a parallel evaluation.
    assert_eq!(first.results[2], run_trial(&w, &mut a, &p, 2));
}

#[test]
fn baseline_turns_6x14_into_the_goal() {
    let w = world();
    let summary = evaluate(&w, || BaselinePolicy::new(size_6x14()), &protocol(10));
    assert_eq!(summary.policy, "baseline");
    assert_eq!(summary.size_cm, (6.0, 14.0));
    assert!(summary.successes >= 9, "{summary:#?}");
    for r in summary.results.iter().filter(|r| r.success) {
        assert!(
            in_goal_region(r.final_ori_deg) && r.error.is_none(),
            "{r:?}"
        );
    }
    let travel = summary.mean_travel_m.unwrap();
    assert!((0.05..=1.0).contains(&travel), "mean travel {travel} m");
    let (lo, hi) = summary.success_ci95;
    assert!(lo <= summary.success_rate && summary.success_rate <= hi);
}

/// Replays baseline trials and checks every approach leg against the cuboid: at least the
/// fingertip radius away, except that the first leg may stay as close as the fingertip starts
/// (one left resting against the cuboid by the last push backs straight out from there).
#[test]
fn baseline_approaches_keep_clear_of_the_cuboid() {
    let w = world();
    let p = EvalProtocol::default();
    let mut legs = 0;
    for i in 0..5 {
        let mut scene = initial_scene(&w, &p, i);
        let mut policy = BaselinePolicy::new(size_6x14());
        for _ in 0..p.push_budget {
            let step = policy.act(None, &scene).unwrap();
            let fp = w.footprint(scene.cuboid);
            let start_distance = fp.distance_to_point(scene.fingertip);
            for (k, seg) in step.approach.windows(2).enumerate() {
                let allowed = if k == 0 {
                    start_distance
                } else {
                    f64::INFINITY
                };
                let need = FINGERTIP_RADIUS.min(allowed) - 1e-9;
                let d = fp.distance_to_segment(seg[0], seg[1]);
                assert!(d >= need, "trial {i}: leg {seg:?} is {d} m from the cuboid");
                legs += 1;
            }
            if let Some(last) = step.approach.last() {
                scene.fingertip = *last;
            }
            scene = w.push(&scene, step.push).unwrap().after;
            if in_goal_region(scene.cuboid.ori_deg()) {
                break;
            }
        }
    }
    assert!(legs > 5);
}

/// A coarse 6x14 expert (2 cm cells over +-32 cm, 36 bins; a few seconds to build), shared by
/// the tests that need one.
fn coarse_expert() -> ExpertPolicy {
    static SOLUTION: OnceLock<Arc<pushgen_sim::mdp::Solution>> = OnceLock::new();
    let solution = SOLUTION.get_or_init(|| {
        let params = pushgen_sim::workload::coarse_transition_params();
        assert_eq!(params.cuboid.size, size_6x14());
        let table = estimate_transitions(&params, 0..params.space.len(), &|_| {}).unwrap();
        Arc::new(value_iteration(&table, &SolveParams::default()).unwrap())
    });
    ExpertPolicy::new(solution.clone())
}

#[test]
fn expert_trials_are_reproducible() {
    let w = world();
    let p = protocol(6);
    let (mut a, mut b) = (coarse_expert(), coarse_expert());
    assert_eq!(run_trial(&w, &mut a, &p, 5), run_trial(&w, &mut b, &p, 5));
    // Built outside the rayon pool: a pool thread blocked on the OnceLock would starve the
    // build's own parallel sampling.
    let expert = coarse_expert();
    let first = evaluate(&w, || expert.clone(), &p);
    assert_eq!(first, evaluate(&w, || expert.clone(), &p));
    assert_eq!(first.results[4], run_trial(&w, &mut a, &p, 4));
}

/// The point of the expert: on the same seeded trials it succeeds as often as the baseline
/// and its fingertip travels less (even this coarse one: about 0.88 x on 50 trials).
#[test]
fn expert_travels_less_than_the_baseline_on_the_same_trials() {
    let w = world();
    let p = protocol(30);
    let policy = coarse_expert();
    let expert = evaluate(&w, || policy.clone(), &p);
    let baseline = evaluate(&w, || BaselinePolicy::new(size_6x14()), &p);
    assert_eq!(expert.policy, "expert");
    assert!(expert.successes >= 29, "{expert:#?}");
    assert!(baseline.successes >= 29, "{baseline:#?}");
    let (e, b) = (
        expert.mean_travel_m.unwrap(),
        baseline.mean_travel_m.unwrap(),
    );
    assert!(e < 0.95 * b, "expert travel {e:.3} m vs baseline {b:.3} m");
}

/// Expert rollouts (the training data): they end in the goal, every step's record is the
/// scene before its push, the camera saw the cuboid, and a rerun gives the same records.
#[test]
fn expert_rollouts_reach_the_goal_and_record_every_step() {
    use pushgen_sim::rollout::expert_rollout;
    use pushgen_sim::{DepthCamera, Renderer};
    let w = world();
    let expert = coarse_expert();
    let mut renderer = Renderer::new(DepthCamera::default(), *w.cuboid());
    let p = protocol(4);
    for i in 0..4 {
        let start = initial_scene(&w, &p, i);
        let r = expert_rollout(&w, &mut renderer, &expert, start, 50).unwrap();
        assert!(
            r.reached_goal && in_goal_region(r.last.cuboid.ori_deg()),
            "{i}"
        );
        assert!(!r.steps.is_empty());
        assert_eq!(r.steps[0].scene, start);
        for (k, step) in r.steps.iter().enumerate() {
            assert!(
                step.observation.point_count() > 50,
                "step {k} saw the cuboid"
            );
            let d = expert.decide(&step.scene);
            assert_eq!(d.state, step.state_index);
            let best = d.q.iter().cloned().fold(f32::MIN, f32::max);
            assert_eq!(step.q_values[d.action.index()], best);
            let after = w.push(&step.scene, step.action).unwrap().after;
            let next = r.steps.get(k + 1).map_or(r.last, |s| s.scene);
            assert_eq!(after, next, "step {k} leads to the next record");
        }
        let again = expert_rollout(&w, &mut renderer, &expert, start, 50).unwrap();
        assert_eq!(again, r);
    }
}

/// A policy that sees: it pushes 3 cm from the fingertip toward the centroid of the observed
/// points' x (channel 0) and y (channel 1), and records every observation it got.
struct Centroid {
    seen: Vec<Vec<f32>>,
}

impl pushgen_sim::Policy for Centroid {
    fn name(&self) -> &str {
        "centroid"
    }
    fn needs_observation(&self) -> bool {
        true
    }
    fn act(
        &mut self,
        observation: Option<&pushgen_sim::Observation>,
        _scene: &pushgen_sim::SceneState,
    ) -> Result<pushgen_sim::PolicyStep, pushgen_sim::PolicyError> {
        let obs = observation.expect("the harness renders for a policy that needs it");
        let n = obs.width * obs.height;
        let (mut x, mut y, mut k) = (0.0, 0.0, 0.0);
        for i in 0..n {
            if obs.data[i] != 0.0 || obs.data[n + i] != 0.0 {
                x += obs.data[i] as f64;
                y += obs.data[n + i] as f64;
                k += 1.0;
            }
        }
        self.seen.push(obs.data.clone());
        let d = if k > 0.0 {
            let (x, y) = (x / k, y / k);
            let len = (x * x + y * y).sqrt().max(1e-9);
            pushgen_sim::Vec2::new(0.03 * x / len, 0.03 * y / len)
        } else {
            pushgen_sim::Vec2::new(0.0, 0.03)
        };
        Ok(pushgen_sim::PolicyStep::push(d))
    }
}

#[test]
fn a_noisy_sensor_is_drawn_per_trial_from_the_seed_and_a_perfect_one_changes_nothing() {
    use pushgen_sim::DepthCamera;
    use pushgen_sim::camera::DepthNoise;
    use pushgen_sim::evaluation::{evaluate_seen_by, run_recorded_trial_seen_by};
    let w = world();
    let p = protocol(6);
    let perfect = DepthCamera::default();
    let kinect = DepthCamera {
        noise: DepthNoise::KINECT,
        ..perfect
    };
    let make = || Centroid { seen: Vec::new() };
    // The perfect sensor is the default harness's.
    assert_eq!(
        evaluate(&w, make, &p).to_json(),
        evaluate_seen_by(&w, &perfect, make, &p).to_json()
    );
    // A noisy trial depends only on (seed, index): again, and alone, it sees the same.
    let seen = |camera: &DepthCamera, index| {
        let mut policy = make();
        run_recorded_trial_seen_by(&w, camera, &mut policy, &p, index);
        policy.seen
    };
    assert_eq!(seen(&kinect, 3), seen(&kinect, 3));
    assert_eq!(
        evaluate_seen_by(&w, &kinect, make, &p).to_json(),
        evaluate_seen_by(&w, &kinect, make, &p).to_json()
    );
    // And the noise is there: the first observation differs from the perfect sensor's.
    let (clean, noisy) = (seen(&perfect, 3), seen(&kinect, 3));
    assert_ne!(clean[0], noisy[0]);
    let set = |o: &Vec<f32>| o.iter().filter(|v| **v != 0.0).count();
    assert!(
        set(&noisy[0]) < set(&clean[0]),
        "grazing and edge returns are dropped"
    );
}

/// Per-trial physics: trial `i` of a randomised evaluation is the nominal trial run in the
/// world `trial_conditions` draws for `i`, so a trial alone equals the same trial inside the
/// evaluation; different trials get different worlds; no randomisation is the fixed world;
/// and a range that could draw an unsupported object is refused before any trial.
#[test]
fn randomised_trials_each_run_in_the_world_drawn_for_their_index() {
    use pushgen_sim::DepthCamera;
    use pushgen_sim::evaluation::{
        Randomisation, TrialWorlds, evaluate_in, run_recorded_trial_in, run_recorded_trial_seen_by,
        trial_conditions,
    };
    let w = world();
    let p = protocol(6);
    let camera = DepthCamera::default();
    let ranges = Randomisation {
        table_friction: [0.4, 2.0],
        mass: [0.5, 2.0],
        centre_of_mass_shift: 0.6,
        ..Randomisation::NONE
    };
    let worlds = TrialWorlds::randomised(&w, camera, ranges).unwrap();
    let make = || BaselinePolicy::new(size_6x14());
    let summary = evaluate_in(&worlds, make, &p);
    for i in [0, 4] {
        let drawn = trial_conditions(&ranges, p.seed, i as u64);
        let world_i =
            PushWorld::new(w.cuboid().perturbed(&drawn.physics).unwrap(), *w.physics()).unwrap();
        let alone = run_recorded_trial_seen_by(&world_i, &camera, &mut make(), &p, i);
        assert_eq!(summary.results[i], alone.0);
        assert_eq!(run_recorded_trial_in(&worlds, &mut make(), &p, i), alone);
    }
    let draws: Vec<_> = (0..6)
        .map(|i| trial_conditions(&ranges, p.seed, i).physics)
        .collect();
    assert!(draws.windows(2).all(|d| d[0] != d[1]), "{draws:?}");
    assert!(
        draws
            .iter()
            .all(|d| (0.4..=2.0).contains(&d.mu_table) && d.com_shift[0].abs() <= 0.6)
    );
    let nominal = evaluate(&w, make, &p);
    assert_ne!(summary.results, nominal.results);
    let unrandomised = TrialWorlds::randomised(&w, camera, Randomisation::NONE).unwrap();
    assert_eq!(evaluate_in(&unrandomised, make, &p), nominal);

    let shifted = PushWorld::new(
        w.cuboid()
            .perturbed(&pushgen_sim::PhysicsPerturbation {
                com_shift: [0.5, 0.0],
                ..pushgen_sim::PhysicsPerturbation::NONE
            })
            .unwrap(),
        *w.physics(),
    )
    .unwrap();
    let too_far = Randomisation {
        centre_of_mass_shift: 0.5,
        ..Randomisation::NONE
    };
    assert!(TrialWorlds::randomised(&shifted, camera, too_far).is_err());
    let bad_range = Randomisation {
        mass: [2.0, 0.5],
        ..Randomisation::NONE
    };
    let e = TrialWorlds::randomised(&w, camera, bad_range)
        .err()
        .unwrap();
    assert!(e.to_string().contains("mass"), "{e}");
}

//! The MDP expert: value iteration, chunked transition estimation, the file format.

use pushgen_sim::PushAction;
use pushgen_sim::mdp::{
    self, ACTIONS, DISCOUNT, PushCost, SolveParams, StateSpace, TransitionParams, TransitionTable,
    estimate_transitions, merge_chunks, value_iteration,
};
use pushgen_sim::{CuboidParams, CuboidSize, PhysicsParams};

/// A one-cell grid with 12 orientation bins: states 0..12 are the bins, 5 and 6 are goals.
fn tiny_params() -> TransitionParams {
    TransitionParams {
        cuboid: CuboidParams::new(CuboidSize::from_cm(4.0, 10.0).unwrap()),
        physics: PhysicsParams::default(),
        space: StateSpace {
            x_min: 0.0,
            x_max: 0.01,
            y_min: 0.0,
            y_max: 0.01,
            cell: 0.01,
            ori_bins: 12,
        },
        samples: 1,
        seed: 0,
        randomisation: pushgen_sim::evaluation::Randomisation::NONE,
    }
}

/// Builds a table from explicit successor lists `(state, action) -> [(next, count)]`.
/// (state, action, successors with counts)
type Edge<'a> = (usize, usize, &'a [(u32, u16)]);

fn hand_made(edges: &[Edge]) -> TransitionTable {
    let params = tiny_params();
    let n = params.space.len();
    let mut offsets = vec![0u32];
    let (mut next, mut counts) = (vec![], vec![]);
    for s in 0..n {
        for a in 0..ACTIONS {
            if let Some((_, _, succ)) = edges.iter().find(|(es, ea, _)| *es == s && *ea == a) {
                for (ns, c) in succ.iter() {
                    next.push(*ns);
                    counts.push(*c);
                }
            }
            offsets.push(next.len() as u32);
        }
    }
    TransitionTable {
        params,
        states: 0..n,
        offsets,
        next,
        counts,
    }
}

#[test]
fn value_iteration_gives_the_known_optimal_values_of_a_small_mdp() {
    assert!(tiny_params().space.is_goal(5) && tiny_params().space.is_goal(6));
    assert!(!tiny_params().space.is_goal(4) && !tiny_params().space.is_goal(7));
    let t = hand_made(&[
        (4, 0, &[(5, 1)]),         // one push to the goal
        (4, 1, &[(4, 1)]),         // a push that does nothing
        (3, 2, &[(4, 1)]),         // two pushes away
        (3, 3, &[(0, 1)]),         // toward the trap
        (2, 0, &[(3, 1), (2, 1)]), // half the time it works
        (0, 0, &[(0, 1)]),         // a trap: never reaches the goal
        (7, 5, &[(6, 3), (8, 1)]), // mostly one push to the goal
        (8, 0, &[(7, 1)]),
    ]);
    let per_push = SolveParams {
        cost: PushCost::PerPush,
        ..SolveParams::default()
    };
    let sol = value_iteration(&t, &per_push).unwrap();
    let g = DISCOUNT;
    let v4 = -1.0 + 10.0;
    let v3 = -1.0 + g * v4;
    let v2 = (-1.0 + g * 0.5 * v3) / (1.0 - g * 0.5);
    let v0 = -1.0 / (1.0 - g);
    // v7 = 0.75 * 9 + 0.25 * (-1 + g v8), v8 = -1 + g v7
    let v7 = (0.75 * 9.0 + 0.25 * (-1.0 - g)) / (1.0 - 0.25 * g * g);
    let v8 = -1.0 + g * v7;
    for (s, want) in [
        (4, v4),
        (3, v3),
        (2, v2),
        (0, v0),
        (7, v7),
        (8, v8),
        (5, 0.0),
    ] {
        let got = sol.values[s] as f64;
        assert!((got - want).abs() < 1e-4, "V({s}) = {got}, expected {want}");
    }
    assert_eq!(sol.policy[4], 0);
    assert_eq!(sol.policy[3], 2, "the expert avoids the trap");
    assert_eq!(sol.policy[7], 5);
    assert!((sol.q[3 * ACTIONS + 3] as f64 - (-1.0 + g * v0)).abs() < 1e-4);
}

#[test]
fn travel_cost_prefers_the_shorter_of_two_ways_to_the_goal() {
    // From state 4: forward3 (action 2, 3 cm) reaches the goal at once; left1 (action 3, 1 cm)
    // reaches state 3, from which left1 again reaches the goal. Per push the single long push
    // wins; per travel the two 1 cm pushes (2 cm in all) win, given a discount close enough
    // to 1 (at 0.95 the discounted goal reward lost by the extra push outweighs 1 cm).
    let t = hand_made(&[(4, 2, &[(5, 1)]), (4, 3, &[(3, 1)]), (3, 3, &[(6, 1)])]);
    assert_eq!(
        value_iteration(&t, &SolveParams::default()).unwrap().policy[4],
        2
    );
    let far_sighted_per_travel = SolveParams {
        cost: PushCost::PerTravel,
        discount: 0.99,
        ..SolveParams::default()
    };
    let per_travel = value_iteration(&t, &far_sighted_per_travel).unwrap();
    assert_eq!(SolveParams::default().cost, PushCost::PerPush);
    assert_eq!(per_travel.policy[4], 3);
    let c1 = PushCost::PerTravel.reward(PushAction::Left1.nominal_length());
    assert!((c1 + 1.0 / 3.0).abs() < 1e-12);
    let v3 = c1 + 10.0;
    let v4 = c1 + 0.99 * v3;
    assert!((per_travel.values[4] as f64 - v4).abs() < 1e-4);
    // Bad solve parameters are refused with the field's name.
    let bad = SolveParams {
        discount: 1.0,
        ..SolveParams::default()
    };
    let err = value_iteration(&t, &bad).unwrap_err().to_string();
    assert!(err.contains("discount"), "{err}");
}

fn small_real_params() -> TransitionParams {
    TransitionParams {
        cuboid: CuboidParams::new(CuboidSize::from_cm(4.0, 10.0).unwrap()),
        physics: PhysicsParams::default(),
        space: StateSpace {
            x_min: -0.1,
            x_max: 0.1,
            y_min: -0.1,
            y_max: 0.1,
            cell: 0.025,
            ori_bins: 12,
        },
        samples: 2,
        seed: 9,
        randomisation: pushgen_sim::evaluation::Randomisation::NONE,
    }
}

#[test]
fn merged_chunks_equal_one_run_byte_for_byte() {
    let p = small_real_params();
    let n = p.space.len();
    let whole = estimate_transitions(&p, 0..n, &|_| {}).unwrap();
    let cuts = [0, 1, 100, 333, n];
    let chunks = cuts
        .windows(2)
        .map(|w| estimate_transitions(&p, w[0]..w[1], &|_| {}).unwrap())
        .collect();
    let merged = merge_chunks(chunks).unwrap();
    assert_eq!(merged.to_bytes(), whole.to_bytes());
    // The pushes near the cuboid really moved it: some transitions change orientation.
    let turned = (0..n).any(|s| {
        (0..ACTIONS).any(|a| {
            whole
                .successors(s, a)
                .any(|(sn, _)| p.space.coords(sn).2 != p.space.coords(s).2)
        })
    });
    assert!(turned);
    // Out-of-order or incomplete chunks are refused.
    let a = estimate_transitions(&p, 0..10, &|_| {}).unwrap();
    let b = estimate_transitions(&p, 20..n, &|_| {}).unwrap();
    assert!(merge_chunks(vec![a, b]).is_err());
}

#[test]
fn files_round_trip_and_damage_is_detected() {
    let p = small_real_params();
    let t = estimate_transitions(&p, 0..p.space.len(), &|_| {}).unwrap();
    let bytes = t.to_bytes();
    assert!(
        TransitionTable::from_bytes(&bytes).unwrap() == t,
        "transition table round trip"
    );
    let sol = value_iteration(&t, &SolveParams::default()).unwrap();
    let sbytes = sol.to_bytes();
    assert!(
        mdp::Solution::from_bytes(&sbytes).unwrap() == sol,
        "solution round trip"
    );
    let mut damaged = sbytes.clone();
    damaged[40] ^= 1;
    let err = mdp::Solution::from_bytes(&damaged).unwrap_err().to_string();
    assert!(err.contains("checksum"), "{err}");
    // A chunk round-trips with its state range.
    let chunk = estimate_transitions(&p, 100..333, &|_| {}).unwrap();
    let back = TransitionTable::from_bytes(&chunk.to_bytes()).unwrap();
    assert_eq!(back.states, 100..333);
    assert!(back == chunk, "chunk round trip");
    // A transition table is not a solution.
    let err = mdp::Solution::from_bytes(&bytes).unwrap_err().to_string();
    assert!(err.contains("kind"), "{err}");
}

#[test]
fn bad_parameters_name_the_field() {
    let mut p = small_real_params();
    p.space.ori_bins = 10;
    let err = estimate_transitions(&p, 0..1, &|_| {})
        .unwrap_err()
        .to_string();
    assert!(err.contains("ori_bins"), "{err}");
    let mut p = small_real_params();
    p.samples = 0;
    assert!(
        estimate_transitions(&p, 0..1, &|_| {})
            .unwrap_err()
            .to_string()
            .contains("samples")
    );
    // Bounds narrower than half a cell would leave no cells at all.
    let mut p = small_real_params();
    p.space.x_max = p.space.x_min + p.space.cell * 0.4;
    let err = estimate_transitions(&p, 0..1, &|_| {})
        .unwrap_err()
        .to_string();
    assert!(err.contains("bounds"), "{err}");
}

/// A robust table (each sample under physics drawn from ranges): chunked estimation still
/// merges to one run's bytes, the table differs from the uniform object's, its parameters
/// survive the file, a uniform object's file carries no randomisation at all (old bytes), and
/// ranges the table cannot use are refused by name.
#[test]
fn a_table_sampled_under_randomised_physics_is_deterministic_and_refuses_sensor_noise() {
    use pushgen_sim::evaluation::Randomisation;
    let nominal = small_real_params();
    let p = TransitionParams {
        randomisation: Randomisation {
            centre_of_mass_shift: 0.6,
            table_friction: [0.7, 1.3],
            ..Randomisation::NONE
        },
        ..nominal
    };
    let n = p.space.len();
    let whole = estimate_transitions(&p, 0..n, &|_| {}).unwrap();
    let chunks = [0, 77, 250, n]
        .windows(2)
        .map(|w| estimate_transitions(&p, w[0]..w[1], &|_| {}).unwrap())
        .collect();
    assert_eq!(merge_chunks(chunks).unwrap().to_bytes(), whole.to_bytes());
    let uniform = estimate_transitions(&nominal, 0..n, &|_| {}).unwrap();
    assert_ne!(whole.next, uniform.next);
    assert_eq!(
        TransitionTable::from_bytes(&whole.to_bytes())
            .unwrap()
            .params,
        p
    );
    let text = String::from_utf8_lossy(&uniform.to_bytes()).into_owned();
    assert!(!text.contains("randomisation"));
    assert!(String::from_utf8_lossy(&whole.to_bytes()).contains("centre_of_mass_shift"));

    let with_sensor = TransitionParams {
        randomisation: Randomisation {
            sensor_noise: [0.0, 1.0],
            ..Randomisation::NONE
        },
        ..nominal
    };
    let e = with_sensor.validate().unwrap_err().to_string();
    assert!(e.contains("sensor_noise"), "{e}");
    let too_far = TransitionParams {
        randomisation: Randomisation {
            centre_of_mass_shift: 0.9,
            ..Randomisation::NONE
        },
        ..nominal
    };
    let e = too_far.validate().unwrap_err().to_string();
    assert!(e.contains("centre_of_mass_shift"), "{e}");
}

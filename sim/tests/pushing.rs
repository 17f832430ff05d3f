//! Pushing mechanics the rest of pushgen relies on, checked against the physics and an
//! independent quasi-static model.

use pushgen_sim::quasi_static::{QuasiStaticModel, Support};
use pushgen_sim::world::FINGERTIP_RADIUS;
use pushgen_sim::{
    CuboidParams, CuboidSize, PhysicsParams, Pose2, PushAction, PushWorld, SceneState, Vec2,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn size_6x14() -> CuboidSize {
    CuboidSize::from_cm(6.0, 14.0).unwrap()
}

fn world(physics: PhysicsParams) -> PushWorld {
    PushWorld::new(CuboidParams::new(size_6x14()), physics).unwrap()
}

/// Fingertip 0.5 mm short of touching the robot-facing long side, at `frac` of the way from
/// the left corner, pushing 3 cm forward (perpendicular to that side).
fn push_along_long_side(w: &PushWorld, frac: f64) -> Pose2 {
    let x = -0.07 + frac * 0.14;
    let scene = SceneState {
        cuboid: Pose2::default(),
        fingertip: Vec2::new(x, -0.03 - FINGERTIP_RADIUS - 0.0005),
    };
    let out = w.push(&scene, Vec2::new(0.0, 0.03)).unwrap();
    assert!(out.contact && !out.fast_path && out.settled, "{out:?}");
    out.after.cuboid
}

#[test]
fn centre_push_on_long_side_translates_without_turning() {
    let after = push_along_long_side(&world(PhysicsParams::default()), 0.5);
    assert!(after.theta.to_degrees().abs() < 2.0, "{after:?}");
    assert!(
        after.y > 0.025,
        "the cuboid moved forward with the fingertip: {after:?}"
    );
}

#[test]
fn push_at_85_percent_turns_the_way_the_voting_theorem_says() {
    let w = world(PhysicsParams::default());
    let centre = push_along_long_side(&w, 0.5);
    let off = push_along_long_side(&w, 0.85);
    // Pushing +y at a contact right of the centre of friction, with the whole friction cone
    // passing right of it, votes counter-clockwise: theta grows.
    assert!(off.theta > 0.0, "{off:?}");
    assert!(off.theta.abs() > centre.theta.abs() + 3f64.to_radians());
    // And pushing left of the centre turns the other way, by the mirror amount.
    let mirror = push_along_long_side(&w, 0.15);
    assert!(mirror.theta < 0.0);
    assert!(
        (mirror.theta + off.theta).abs() < 1f64.to_radians(),
        "{mirror:?} vs {off:?}"
    );
}

#[test]
fn rotation_agrees_with_the_quasi_static_model_and_with_finer_time_steps() {
    let mut turns = Vec::new();
    for dt in [1.0 / 60.0, 1.0 / 120.0, 1.0 / 240.0] {
        let w = world(PhysicsParams {
            dt,
            ..PhysicsParams::default()
        });
        turns.push(push_along_long_side(&w, 0.85).theta.to_degrees());
    }
    for t in &turns {
        assert!(
            (t - turns[0]).abs() < 2.0,
            "rotation depends on the time step: {turns:?}"
        );
    }
    // The quasi-static model brackets the answer by its two support assumptions: weight on
    // the four corners (rapier's box-on-plane manifold) and uniform pressure.
    let start = Vec2::new(0.049, -0.03 - FINGERTIP_RADIUS - 0.0005);
    let qs = |support| {
        QuasiStaticModel::new(size_6x14(), FINGERTIP_RADIUS, 0.3, support)
            .push(Pose2::default(), start, Vec2::new(0.0, 0.03), 1e-5)
            .theta
            .to_degrees()
    };
    let (corners, uniform) = (qs(Support::Corners), qs(Support::Uniform));
    assert!(corners > 5.0 && uniform > corners, "{corners} {uniform}");
    assert!(
        turns[0] > 0.8 * corners && turns[0] < 1.2 * uniform,
        "rapier turned {} deg, quasi-static model {corners}..{uniform}",
        turns[0]
    );
}

#[test]
fn a_push_that_misses_leaves_the_cuboid_exactly_where_it_was() {
    let w = world(PhysicsParams::default());
    let scene = SceneState {
        cuboid: Pose2::from_deg(0.01, -0.02, 37.0),
        fingertip: Vec2::new(-0.2, -0.1),
    };
    // Passing 1 cm beyond touching distance of the cuboid.
    for d in [
        Vec2::new(0.03, 0.0),
        Vec2::new(0.0, 0.03),
        Vec2::new(-0.02, 0.0),
    ] {
        let fast = w.push(&scene, d).unwrap();
        let (sim, _) = w.push_simulated(&scene, d).unwrap();
        assert!(fast.fast_path && !sim.fast_path);
        assert_eq!(fast.after, sim.after, "fast path and physics disagree");
        assert_eq!(sim.after.cuboid, scene.cuboid);
        assert!(!fast.contact && !sim.contact);
        assert_eq!(fast.travel, sim.travel);
    }
    // A near miss (1 cm of clearance, the case the engine's defaults got wrong).
    let near = SceneState {
        cuboid: Pose2::default(),
        fingertip: Vec2::new(0.07 + FINGERTIP_RADIUS + 0.01, -0.05),
    };
    let fast = w.push(&near, Vec2::new(0.0, 0.03)).unwrap();
    let (sim, _) = w.push_simulated(&near, Vec2::new(0.0, 0.03)).unwrap();
    assert!(fast.fast_path);
    assert_eq!(fast.after, sim.after);
}

#[test]
fn after_random_pushes_the_cuboid_rests_flat_and_clear_of_the_fingertip() {
    let w = world(PhysicsParams::default());
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut contacts = 0;
    for _ in 0..60 {
        let scene = random_touching_scene(&w, &mut rng);
        // Half the pushes go straight at the cuboid, the rest are any action.
        let action = if rng.random_bool(0.5) {
            PushAction::Perpendicular3
        } else {
            PushAction::ALL[rng.random_range(0..8)]
        };
        let d = action.displacement(size_6x14(), &scene);
        let (out, rest) = w.push_simulated(&scene, d).unwrap();
        contacts += out.contact as usize;
        assert!(
            (rest.centre_z - 0.025).abs() < 0.5e-3,
            "cuboid not resting on the table: {rest:?}"
        );
        assert!(rest.tilt < 1f64.to_radians(), "cuboid tipped: {rest:?}");
        assert!(
            rest.fingertip_clearance > -1e-3,
            "fingertip interpenetrates the cuboid by more than 1 mm: {rest:?}"
        );
    }
    assert!(
        contacts > 20,
        "too few pushes touched the cuboid: {contacts}"
    );
}

#[test]
fn a_fingertip_starting_inside_the_cuboid_is_refused() {
    let w = world(PhysicsParams::default());
    let scene = SceneState {
        cuboid: Pose2::default(),
        fingertip: Vec2::new(0.0, -0.035),
    };
    let err = w.push(&scene, Vec2::new(0.0, 0.01)).unwrap_err();
    assert!(err.to_string().contains("overlaps the cuboid"), "{err}");
}

#[test]
fn out_of_range_parameters_are_refused_with_their_name() {
    let mut p = CuboidParams::new(size_6x14());
    p.mass = -1.0;
    let err = PushWorld::new(p, PhysicsParams::default()).unwrap_err();
    assert!(err.to_string().contains("mass"), "{err}");
    let err = PushWorld::new(
        CuboidParams::new(size_6x14()),
        PhysicsParams {
            dt: 1.0,
            ..PhysicsParams::default()
        },
    )
    .unwrap_err();
    assert!(err.to_string().contains("dt"), "{err}");
}

/// A random scene whose fingertip starts within a few cm of the cuboid (often touching soon).
pub fn random_touching_scene(w: &PushWorld, rng: &mut ChaCha8Rng) -> SceneState {
    loop {
        let cuboid = Pose2::new(
            rng.random_range(-0.05..0.05),
            rng.random_range(-0.05..0.05),
            rng.random_range(0.0..std::f64::consts::PI),
        );
        let fingertip = cuboid.centre()
            + Vec2::new(rng.random_range(-0.12..0.12), rng.random_range(-0.12..0.12));
        let d = w.footprint(cuboid).distance_to_point(fingertip);
        if (FINGERTIP_RADIUS..FINGERTIP_RADIUS + 0.015).contains(&d) {
            return SceneState { cuboid, fingertip };
        }
    }
}

/// A centre push of an object whose centre of mass is shifted along its long axis: the
/// support's pressure, and so its friction, gathers under the heavier end, the push passes
/// beside that centre of friction, and the heavier end lags (as a push off centre the other
/// way would turn it). Shifted across the long axis instead, the object stays symmetric about
/// the push and does not turn.
#[test]
fn a_centre_push_turns_an_object_with_an_off_centre_mass_its_heavier_end_lagging() {
    use pushgen_sim::PhysicsPerturbation;
    let push = |com_shift: [f64; 2]| {
        let params = CuboidParams::new(size_6x14())
            .perturbed(&PhysicsPerturbation {
                com_shift,
                ..PhysicsPerturbation::NONE
            })
            .unwrap();
        push_along_long_side(
            &PushWorld::new(params, PhysicsParams::default()).unwrap(),
            0.5,
        )
    };
    let (heavy_right, heavy_left) = (push([0.5, 0.0]), push([-0.5, 0.0]));
    // Heavier at +x: the push at the centre is left of the centre of friction, clockwise.
    assert!(heavy_right.theta < -2f64.to_radians(), "{heavy_right:?}");
    assert!(heavy_left.theta > 2f64.to_radians(), "{heavy_left:?}");
    assert!(
        (heavy_right.theta + heavy_left.theta).abs() < 1f64.to_radians(),
        "not mirror images: {heavy_right:?} vs {heavy_left:?}"
    );
    // The pose is still the footprint's centre, pushed forward with the fingertip.
    assert!(
        heavy_right.y > 0.02 && heavy_right.x.abs() < 0.02,
        "{heavy_right:?}"
    );
    let across = push([0.0, 0.5]);
    assert!(across.theta.to_degrees().abs() < 2.0, "{across:?}");
    assert!(across.y > 0.025, "{across:?}");
    // A shift that would put the centre of mass outside the object is refused by name.
    let e = CuboidParams::new(size_6x14())
        .perturbed(&PhysicsPerturbation {
            com_shift: [0.9, 0.0],
            ..PhysicsPerturbation::NONE
        })
        .unwrap_err();
    assert!(e.to_string().contains("com_shift"), "{e}");
}

#[test]
fn a_scaled_world_has_the_scaled_physics_and_refuses_what_it_cannot_simulate() {
    use pushgen_sim::PhysicsPerturbation;
    let nominal = CuboidParams::new(size_6x14());
    let scale = PhysicsPerturbation {
        mu_table: 0.7,
        mu_finger: 1.3,
        mass: 2.0,
        com_shift: [0.0, 0.0],
    };
    let scaled = nominal.perturbed(&scale).unwrap();
    assert!((scaled.mu_table - 0.7 * nominal.mu_table).abs() < 1e-12);
    assert!((scaled.mu_finger - 1.3 * nominal.mu_finger).abs() < 1e-12);
    assert!((scaled.mass - 2.0 * nominal.mass).abs() < 1e-12);
    assert_eq!(
        nominal.perturbed(&PhysicsPerturbation::NONE).unwrap(),
        nominal
    );
    // A friction the simulator does not support is refused by name, as are silly scales.
    let e = nominal
        .perturbed(&PhysicsPerturbation {
            mu_table: 10.0,
            ..PhysicsPerturbation::NONE
        })
        .unwrap_err();
    assert!(e.to_string().contains("mu_table"), "{e}");
    for bad in [0.0, -1.0, f64::NAN] {
        let e = nominal
            .perturbed(&PhysicsPerturbation {
                mass: bad,
                ..PhysicsPerturbation::NONE
            })
            .unwrap_err();
        assert!(e.to_string().contains("mass scale"), "{e}");
    }
    // The scaled world pushes differently: fingertip friction changes how an off-centre
    // push turns the cuboid.
    let physics = PhysicsParams::default();
    let turn = |params: CuboidParams| {
        let w = PushWorld::new(params, physics).unwrap();
        push_along_long_side(&w, 0.85).theta
    };
    let grippy = nominal
        .perturbed(&PhysicsPerturbation {
            mu_finger: 2.0,
            ..PhysicsPerturbation::NONE
        })
        .unwrap();
    let (a, b) = (turn(nominal), turn(grippy));
    assert!((a - b).abs() > 1e-3, "nominal {a} rad, grippy {b} rad");
}

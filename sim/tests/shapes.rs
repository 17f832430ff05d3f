//! The ellipsoid and the capsule in the physics and through the camera, checked like the cuboid:
//! a centre push of a symmetric shape slides it without turning it, a push off centre turns it
//! the way the voting theorem says (and its mirror the other way by as much), it rests on the
//! table as tall as its short side, and every point the camera sees lies on its surface.

use pushgen_sim::camera::SurfaceKind;
use pushgen_sim::world::FINGERTIP_RADIUS;
use pushgen_sim::{
    Body, CuboidParams, CuboidSize, DepthCamera, PhysicsParams, Pose2, PushWorld, Renderer,
    SceneState, Shape, Vec2,
};

const CURVED: [Shape; 2] = [Shape::Ellipsoid, Shape::Capsule];

fn size_6x14() -> CuboidSize {
    CuboidSize::from_cm(6.0, 14.0).unwrap()
}

fn params(shape: Shape) -> CuboidParams {
    CuboidParams::of(Body::new(shape, size_6x14()))
}

fn world(shape: Shape) -> PushWorld {
    PushWorld::new(params(shape), PhysicsParams::default()).unwrap()
}

/// The fingertip at local x = `x`, on the robot's side of the object at the origin (long axis
/// along x), `gap` m short of touching its surface.
fn fingertip_before(w: &PushWorld, x: f64, gap: f64) -> Vec2 {
    let fp = w.footprint(Pose2::default());
    let target = FINGERTIP_RADIUS + gap;
    // The distance grows as the fingertip backs away: bisect on y below the object.
    let (mut near, mut far) = (0.0, -0.2);
    for _ in 0..80 {
        let mid = (near + far) / 2.0;
        if fp.distance_to_point(Vec2::new(x, mid)) < target {
            near = mid;
        } else {
            far = mid;
        }
    }
    Vec2::new(x, far)
}

/// Pushes 3 cm forward (+y, across the long axis) from local x = `frac` of the long side.
fn push_across(w: &PushWorld, frac: f64) -> Pose2 {
    let x = (frac - 0.5) * 0.14;
    let scene = SceneState {
        cuboid: Pose2::default(),
        fingertip: fingertip_before(w, x, 0.0005),
    };
    let out = w.push(&scene, Vec2::new(0.0, 0.03)).unwrap();
    assert!(out.contact && !out.fast_path && out.settled, "{out:?}");
    out.after.cuboid
}

#[test]
fn a_centre_push_slides_a_curved_shape_without_turning_it() {
    for shape in CURVED {
        let after = push_across(&world(shape), 0.5);
        assert!(
            after.theta.to_degrees().abs() < 1.0,
            "{shape}: turned {:.3} deg",
            after.theta.to_degrees()
        );
        assert!(after.y > 0.02, "{shape}: moved forward only {after:?}");
        assert!(after.x.abs() < 0.003, "{shape}: slid sideways {after:?}");
    }
}

#[test]
fn an_off_centre_push_turns_a_curved_shape_the_expected_way() {
    for shape in CURVED {
        let w = world(shape);
        // Pushing +y right of the centre turns it counter-clockwise (theta grows), as for
        // the cuboid; left of the centre clockwise by the mirror amount.
        let right = push_across(&w, 0.85);
        let left = push_across(&w, 0.15);
        assert!(
            right.theta.to_degrees() > 2.0,
            "{shape}: turned only {:.3} deg",
            right.theta.to_degrees()
        );
        assert!(
            left.theta < 0.0 && (left.theta + right.theta).abs().to_degrees() < 1.0,
            "{shape}: {left:?} vs {right:?}"
        );
    }
}

#[test]
fn a_curved_shape_rests_on_the_table_as_tall_as_its_short_side() {
    for shape in CURVED {
        let w = world(shape);
        let scene = SceneState {
            cuboid: Pose2::default(),
            fingertip: fingertip_before(&w, 0.03, 0.0005),
        };
        let (out, rest) = w.push_simulated(&scene, Vec2::new(0.0, 0.03)).unwrap();
        assert!(out.contact, "{shape}: {out:?}");
        assert!(
            (rest.centre_z - 0.03).abs() < 1e-3,
            "{shape}: centre at z = {} m",
            rest.centre_z
        );
        assert!(rest.tilt.to_degrees() < 0.5, "{shape}: tilted {rest:?}");
        // The fingertip stays outside the shape by the solver's penetration at most.
        assert!(rest.fingertip_clearance > -1e-3, "{shape}: {rest:?}");
    }
}

/// Distance of a point in the object's frame (centre at the origin) to the shape's surface.
fn surface_distance(shape: Shape, size: CuboidSize, q: [f64; 3]) -> f64 {
    let (a, r) = (size.long / 2.0, size.short / 2.0);
    match shape {
        Shape::Capsule => {
            let x = q[0].clamp(-(a - r), a - r);
            ((q[0] - x).powi(2) + q[1].powi(2) + q[2].powi(2)).sqrt() - r
        }
        Shape::Ellipsoid => {
            // First-order distance to the level set f = 1, exact enough within a millimetre.
            let f = (q[0] / a).powi(2) + (q[1] / r).powi(2) + (q[2] / r).powi(2);
            let grad = 2.0
                * ((q[0] / (a * a)).powi(2) + (q[1] / (r * r)).powi(2) + (q[2] / (r * r)).powi(2))
                    .sqrt();
            (f - 1.0) / grad
        }
        Shape::Cuboid => unreachable!(),
    }
}

#[test]
fn every_point_the_camera_sees_lies_on_the_curved_shape() {
    for shape in CURVED {
        let p = params(shape);
        let scene = SceneState {
            cuboid: Pose2::from_deg(0.02, 0.03, 30.0),
            fingertip: Vec2::new(-0.2, -0.15),
        };
        let mut r = Renderer::new(DepthCamera::default(), p);
        let hits: Vec<_> = r
            .cast(&scene, None)
            .iter()
            .filter(|h| h.kind == SurfaceKind::Cuboid)
            .cloned()
            .collect();
        assert!(hits.len() > 50, "{shape}: only {} pixels", hits.len());
        for h in &hits {
            let l = scene
                .cuboid
                .to_local(Vec2::new(h.point[0] as f64, h.point[1] as f64));
            let z = h.point[2] as f64 - 0.03;
            let d = surface_distance(shape, p.size, [l.x, l.y, z]);
            // Both shapes are exact in the camera; f32 rays and the first-order distance leave
            // a few micrometres.
            assert!(d.abs() < 1e-4, "{shape}: point {:?} is {d} m off", h.point);
        }
        let obs = r.observe(&scene, None);
        assert_eq!(obs.point_count(), hits.len(), "{shape}");
    }
}

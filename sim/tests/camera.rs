//! The simulated depth camera: what it sees is what is in the scene.

use pushgen_sim::camera::SurfaceKind;
use pushgen_sim::world::FINGERTIP_RADIUS;
use pushgen_sim::{CuboidParams, CuboidSize, DepthCamera, Pose2, Renderer, SceneState, Vec2};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn params() -> CuboidParams {
    CuboidParams::new(CuboidSize::from_cm(6.0, 14.0).unwrap())
}

fn known_scene() -> SceneState {
    SceneState {
        cuboid: Pose2::from_deg(0.02, 0.03, 30.0),
        fingertip: Vec2::new(-0.2, -0.15),
    }
}

/// Signed distance of a world point to the cuboid's surface (0 on the surface).
fn surface_distance(p: &CuboidParams, pose: Pose2, q: [f32; 3]) -> f64 {
    let l = pose.to_local(Vec2::new(q[0] as f64, q[1] as f64));
    let h = p.size.half_extents();
    let hz = p.height / 2.0;
    let d = [
        l.x.abs() - h.x,
        l.y.abs() - h.y,
        (q[2] as f64 - hz).abs() - hz,
    ];
    let outside = d.iter().map(|v| v.max(0.0).powi(2)).sum::<f64>().sqrt();
    outside + d.iter().cloned().fold(f64::MIN, f64::max).min(0.0)
}

/// Where the ray through a pixel meets the top face, if it does.
fn top_face_hit(
    cam: &DepthCamera,
    p: &CuboidParams,
    pose: Pose2,
    row: usize,
    col: usize,
) -> Option<Vec2> {
    let d = cam.pixel_ray(row, col);
    let t = (p.height - cam.eye[2]) / d[2] as f64;
    let q = Vec2::new(cam.eye[0] + t * d[0] as f64, cam.eye[1] + t * d[1] as f64);
    let l = pose.to_local(q);
    let h = p.size.half_extents();
    (l.x.abs() < h.x && l.y.abs() < h.y).then_some(q)
}

#[test]
fn every_point_lies_on_the_cuboid_and_the_top_face_is_covered() {
    let cam = DepthCamera::default();
    let p = params();
    let scene = known_scene();
    let mut r = Renderer::new(cam, p);
    let hits: Vec<_> = r.cast(&scene, None).to_vec();
    let obs = r.observe(&scene, None);
    let cuboid_hits: Vec<_> = hits
        .iter()
        .filter(|h| h.kind == SurfaceKind::Cuboid)
        .collect();
    assert!(
        cuboid_hits.len() > 50,
        "only {} cuboid pixels",
        cuboid_hits.len()
    );
    for h in &cuboid_hits {
        let d = surface_distance(&p, scene.cuboid, h.point);
        assert!(
            d.abs() < 1e-3,
            "point {:?} is {d} m off the surface",
            h.point
        );
        let (x, y) = obs.at(h.row, h.col);
        assert!((x as f64 - (h.point[0] as f64 - scene.fingertip.x)).abs() < 1e-6);
        assert!((y as f64 - (h.point[1] as f64 - scene.fingertip.y)).abs() < 1e-6);
    }
    let mut top = 0;
    for row in 0..cam.height {
        for col in 0..cam.width {
            if let Some(q) = top_face_hit(&cam, &p, scene.cuboid, row, col) {
                top += 1;
                assert!(
                    obs.is_set(row, col),
                    "top-face pixel ({row},{col}) at {q:?} is empty"
                );
            }
        }
    }
    assert!(top > 30, "the top face covers {top} pixels");
    // Nothing outside the cuboid's points is set.
    assert_eq!(obs.point_count(), cuboid_hits.len());
}

#[test]
fn no_table_or_fingertip_point_survives_segmentation_and_the_fingertip_occludes() {
    let cam = DepthCamera::default();
    let p = params();
    // Fingertip touching the robot-facing long side, between the camera and the cuboid.
    let scene = SceneState {
        cuboid: Pose2::default(),
        fingertip: Vec2::new(0.01, -0.03 - FINGERTIP_RADIUS),
    };
    let mut r = Renderer::new(cam, p);
    let hits: Vec<_> = r.cast(&scene, None).to_vec();
    let obs = r.observe(&scene, None);
    let finger: Vec<_> = hits
        .iter()
        .filter(|h| h.kind == SurfaceKind::Fingertip)
        .collect();
    let table = hits.iter().filter(|h| h.kind == SurfaceKind::Table).count();
    assert!(
        !finger.is_empty() && table > 0,
        "the scene should show fingertip and table"
    );
    for h in &finger {
        assert!(!obs.is_set(h.row, h.col), "fingertip pixel kept");
    }
    for h in hits.iter().filter(|h| h.kind == SurfaceKind::Table) {
        assert!(!obs.is_set(h.row, h.col), "table pixel kept");
    }
    // Every kept point, put back in world coordinates, lies on the cuboid.
    for row in 0..cam.height {
        for col in 0..cam.width {
            if obs.is_set(row, col) {
                let (x, y) = obs.at(row, col);
                let q = Vec2::new(x as f64 + scene.fingertip.x, y as f64 + scene.fingertip.y);
                let l = scene.cuboid.to_local(q);
                assert!(
                    l.x.abs() <= 0.07 + 1e-3 && l.y.abs() <= 0.03 + 1e-3,
                    "{q:?}"
                );
            }
        }
    }
    // Occlusion: some pixel that sees the fingertip would see the cuboid without it.
    let mut alone = Renderer::new(cam, p);
    let far = SceneState {
        fingertip: Vec2::new(-0.3, -0.3),
        ..scene
    };
    let unoccluded = alone.observe(&far, None);
    assert!(finger.iter().any(|h| unoccluded.is_set(h.row, h.col)));
}

#[test]
fn a_cuboid_out_of_view_gives_an_empty_image() {
    let mut r = Renderer::new(DepthCamera::default(), params());
    let scene = SceneState {
        cuboid: Pose2::new(3.0, 3.0, 0.3),
        fingertip: Vec2::new(0.0, -0.1),
    };
    let obs = r.observe(&scene, None);
    assert_eq!(obs.point_count(), 0);
    assert_eq!(obs.data.len(), 2 * 100 * 100);
}

#[test]
fn depth_noise_is_seeded_and_of_the_configured_size() {
    let cam = DepthCamera {
        depth_noise_at_1m: 0.002,
        ..DepthCamera::default()
    };
    let mut r = Renderer::new(cam, params());
    let scene = known_scene();
    let a = r.observe(&scene, Some(&mut ChaCha8Rng::seed_from_u64(1)));
    let b = r.observe(&scene, Some(&mut ChaCha8Rng::seed_from_u64(1)));
    let c = r.observe(&scene, Some(&mut ChaCha8Rng::seed_from_u64(2)));
    assert_eq!(a, b);
    assert_ne!(a, c);
    let clean = Renderer::new(DepthCamera::default(), params()).observe(&scene, None);
    let mut worst = 0f32;
    for (n, z) in a.data.iter().zip(&clean.data) {
        if *z != 0.0 && *n != 0.0 {
            worst = worst.max((n - z).abs());
        }
    }
    // Depth ~0.9 m: sigma ~1.6 mm along the ray; 6 sigma bounds every pixel here.
    assert!(worst > 1e-4 && worst < 0.01, "{worst}");
}

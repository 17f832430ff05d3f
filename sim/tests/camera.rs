//! The simulated depth camera: what it sees is what is in the scene.

use pushgen_sim::camera::{DepthNoise, PixelHit, SurfaceKind};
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

/// A renderer's picture of a scene does not depend on the scenes it rendered before. The
/// scenes that matter are ties: a ray meeting the table exactly where the cuboid stands on
/// it hits both at one distance, and a renderer once let its query tree, shaped by its
/// history, pick between them (two workers rendered one scene of a shard one pixel apart).
/// Here each scene puts a cuboid's edge on a ray's table point, and a renderer that has
/// rendered every other scene before must give the fresh renderer's picture.
#[test]
fn a_scene_renders_the_same_whatever_the_renderer_rendered_before() {
    use rand::Rng;
    let cam = DepthCamera::default();
    let p = params();
    let h = p.size.half_extents();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let scenes: Vec<SceneState> = (0..300)
        .map(|_| {
            let (row, col) = (rng.random_range(20..80), rng.random_range(20..80));
            let d = cam.pixel_ray(row, col);
            let t = -cam.eye[2] / d[2] as f64;
            let on_table = Vec2::new(cam.eye[0] + t * d[0] as f64, cam.eye[1] + t * d[1] as f64);
            let theta: f64 = rng.random_range(0.0..std::f64::consts::PI);
            // The centre half a short side away from that point, across the long axis: the
            // point lies on a long side's bottom edge.
            let across = Vec2::new(-theta.sin(), theta.cos()).scale(h.y);
            let along =
                Vec2::new(theta.cos(), theta.sin()).scale(rng.random_range(-0.8..0.8) * h.x);
            let centre = on_table - across + along;
            SceneState {
                cuboid: Pose2::new(centre.x, centre.y, theta),
                fingertip: centre + Vec2::new(0.0, -0.12),
            }
        })
        .collect();
    let mut warm = Renderer::new(cam, p);
    for scene in &scenes {
        warm.observe(scene, None);
    }
    for (i, scene) in scenes.iter().enumerate().rev() {
        let fresh = Renderer::new(cam, p).observe(scene, None);
        let again = warm.observe(scene, None);
        let differing = (again.data.iter().zip(&fresh.data))
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(differing, 0, "scene {i} ({scene:?}): values differ");
    }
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
        noise: DepthNoise {
            sigma_at_1m: 0.002,
            ..DepthNoise::NONE
        },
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
    // Depth ~0.8 m: sigma ~1.3 mm; 6 sigma bounds every pixel here.
    assert!(worst > 1e-4 && worst < 0.01, "{worst}");
}

/// Depth along the optical axis of a world point.
fn axis_depth(cam: &DepthCamera, p: [f32; 3]) -> f64 {
    let f = [
        cam.target[0] - cam.eye[0],
        cam.target[1] - cam.eye[1],
        cam.target[2] - cam.eye[2],
    ];
    let n = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
    (0..3).map(|i| (p[i] as f64 - cam.eye[i]) * f[i] / n).sum()
}

fn hits_by_pixel(hits: &[PixelHit]) -> std::collections::HashMap<(usize, usize), PixelHit> {
    hits.iter().map(|h| ((h.row, h.col), *h)).collect()
}

#[test]
fn the_kinect_noise_is_seeded_off_by_default_and_grows_with_depth_squared() {
    let scene = known_scene();
    let clean =
        hits_by_pixel(Renderer::new(DepthCamera::default(), params()).cast_all(&scene, None));
    let noisy_cam = DepthCamera {
        noise: DepthNoise {
            sigma_at_1m: 0.004,
            ..DepthNoise::NONE
        },
        ..DepthCamera::default()
    };
    let mut r = Renderer::new(noisy_cam, params());
    let a = r
        .cast_all(&scene, Some(&mut ChaCha8Rng::seed_from_u64(3)))
        .to_vec();
    let b = r
        .cast_all(&scene, Some(&mut ChaCha8Rng::seed_from_u64(3)))
        .to_vec();
    assert_eq!(a, b, "the same seed draws the same noise");
    assert_eq!(a.len(), clean.len(), "depth noise drops no pixel");
    // Depth error against depth, over the table's returns, in two bands of depth.
    let (mut near, mut far) = (Vec::new(), Vec::new());
    for h in &a {
        let c = clean[&(h.row, h.col)];
        if c.kind != SurfaceKind::Table {
            continue;
        }
        let z = axis_depth(&noisy_cam, c.point);
        let err = axis_depth(&noisy_cam, h.point) - z;
        if z < 0.8 {
            near.push((z, err));
        } else if z > 0.95 {
            far.push((z, err));
        }
    }
    let std_ratio = |v: &[(f64, f64)]| {
        // Measured standard deviation over the model's mean sigma in the band.
        let n = v.len() as f64;
        let sd = (v.iter().map(|(_, e)| e * e).sum::<f64>() / n).sqrt();
        let model = v.iter().map(|(z, _)| 0.004 * z * z).sum::<f64>() / n;
        sd / model
    };
    assert!(
        near.len() > 1000 && far.len() > 1000,
        "{} {}",
        near.len(),
        far.len()
    );
    for (band, v) in [("near", &near), ("far", &far)] {
        let ratio = std_ratio(v);
        assert!(
            (0.9..1.1).contains(&ratio),
            "{band}: measured / model sigma {ratio}"
        );
    }
}

#[test]
fn quantised_depths_lie_on_disparity_steps() {
    let cam = DepthCamera {
        noise: DepthNoise {
            quantisation_at_1m: DepthNoise::KINECT.quantisation_at_1m,
            ..DepthNoise::NONE
        },
        ..DepthCamera::default()
    };
    let q = cam.noise.quantisation_at_1m;
    let mut r = Renderer::new(cam, params());
    let hits = r
        .cast_all(&known_scene(), Some(&mut ChaCha8Rng::seed_from_u64(1)))
        .to_vec();
    let mut steps = std::collections::BTreeSet::new();
    for h in &hits {
        let z = axis_depth(&cam, h.point);
        let n = 1.0 / (z * q);
        assert!(
            (n - n.round()).abs() < 1e-3,
            "depth {z} is not on a step ({n})"
        );
        steps.insert(n.round() as i64);
    }
    // The table spans about 0.7-1.1 m: a few hundred steps of 2-3.5 mm.
    assert!(steps.len() > 50, "{} distinct depths", steps.len());
}

#[test]
fn grazing_returns_and_edges_are_dropped_as_configured() {
    let p = params();
    let top = p.height as f32 - 1e-4;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut clean_r = Renderer::new(DepthCamera::default(), p);
    let grazing = DepthCamera {
        noise: DepthNoise {
            max_incidence_deg: 60.0,
            ..DepthNoise::NONE
        },
        ..DepthCamera::default()
    };
    let edges = DepthCamera {
        noise: DepthNoise {
            edge_dropout: 0.5,
            ..DepthNoise::NONE
        },
        ..DepthCamera::default()
    };
    let (mut sides_lost, mut top_lost, mut edge_px, mut edge_lost, mut inner_lost) =
        (0, 0, 0, 0, 0);
    let mut inner = 0;
    for i in 0..20 {
        let scene = SceneState {
            cuboid: Pose2::from_deg(0.01 * (i % 5) as f64, 0.02, 9.0 * i as f64),
            fingertip: Vec2::new(-0.25, -0.2),
        };
        let clean = clean_r.cast(&scene, None).to_vec();
        let mut g = Renderer::new(grazing, p);
        let kept = hits_by_pixel(g.cast(&scene, Some(&mut rng)));
        for h in clean.iter().filter(|h| h.kind == SurfaceKind::Cuboid) {
            let lost = !kept.contains_key(&(h.row, h.col));
            if h.point[2] >= top {
                top_lost += lost as usize;
            } else {
                sides_lost += lost as usize;
            }
        }
        // Edges by the model's definition, from the perfect sensor's depths: a return with a
        // 4-neighbour more than 2 cm nearer or farther.
        let by_px = hits_by_pixel(&clean);
        let depth = |h: &PixelHit| axis_depth(&edges, h.point);
        let mut e = Renderer::new(edges, p);
        let kept = hits_by_pixel(e.cast(&scene, Some(&mut rng)));
        for h in &clean {
            let at_edge = [(0, 1), (2, 1), (1, 0), (1, 2)].iter().any(|&(dr, dc)| {
                by_px
                    .get(&((h.row + dr).wrapping_sub(1), (h.col + dc).wrapping_sub(1)))
                    .is_some_and(|n| (depth(n) - depth(h)).abs() > edges.noise.edge_jump)
            });
            let lost = !kept.contains_key(&(h.row, h.col));
            if at_edge {
                edge_px += 1;
                edge_lost += lost as usize;
            } else {
                inner += 1;
                inner_lost += lost as usize;
            }
        }
    }
    assert_eq!(
        top_lost, 0,
        "the top face is seen within 60 degrees of its normal"
    );
    assert!(
        sides_lost > 20,
        "oblique side faces return nothing: {sides_lost} lost"
    );
    assert!(inner > 500, "{inner} returns away from edges");
    assert_eq!(inner_lost, 0, "no return away from an edge is dropped");
    let rate = edge_lost as f64 / edge_px as f64;
    assert!(
        edge_px > 300 && (0.4..0.6).contains(&rate),
        "{edge_lost} of {edge_px} edges"
    );
}

#[test]
fn noise_settings_out_of_range_are_refused_by_name() {
    assert!(DepthNoise::NONE.validate().is_ok() && DepthNoise::KINECT.validate().is_ok());
    assert!(DepthNoise::NONE.is_none() && !DepthNoise::KINECT.is_none());
    let e = DepthNoise {
        edge_dropout: 1.5,
        ..DepthNoise::KINECT
    }
    .validate()
    .unwrap_err();
    assert!(e.contains("edge_dropout"), "{e}");
    let e = DepthNoise {
        max_incidence_deg: f64::NAN,
        ..DepthNoise::KINECT
    }
    .validate()
    .unwrap_err();
    assert!(e.contains("max_incidence_deg"), "{e}");
}

//! Point cloud in, the simulator's image out: a depth sensor's cloud of a scene, turned into
//! the observation by `pushgen_sim::point_cloud`, is the image the renderer draws of it.

use pushgen_sim::point_cloud::{
    CloudImager, OpticalPose, PointCloudError, Segmentation, optical_point_cloud,
};
use pushgen_sim::world::FINGERTIP_RADIUS;
use pushgen_sim::{
    CuboidParams, CuboidSize, DepthCamera, Footprint, Observation, Pose2, Renderer, SceneState,
    Vec2,
};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Scenes of every kind the policy meets: fingertip far, near, and touching a side (where
/// it occludes the cuboid and the two are nearest).
fn scenes(size: CuboidSize, rng: &mut ChaCha8Rng, n: usize) -> Vec<SceneState> {
    (0..n)
        .map(|i| {
            let cuboid = Pose2::from_deg(
                rng.random_range(-0.08..0.08),
                rng.random_range(-0.08..0.08),
                rng.random_range(0.0..180.0),
            );
            let fp = Footprint::new(cuboid, size);
            let fingertip = loop {
                let f = Vec2::new(
                    cuboid.x + rng.random_range(-0.2..0.2),
                    cuboid.y + rng.random_range(-0.2..0.2),
                );
                let gap = match i % 3 {
                    0 => 0.0,
                    1 => rng.random_range(0.0..0.01),
                    _ => rng.random_range(0.01..0.2),
                };
                // Move it along the outward normal so that it is `gap` clear of the side.
                let c = fp.closest_point(f);
                let out = Vec2::new(f.x - c.x, f.y - c.y);
                let len = (out.x * out.x + out.y * out.y).sqrt();
                if fp.contains(f) || len < 1e-6 {
                    continue;
                }
                let k = (FINGERTIP_RADIUS + gap) / len;
                break Vec2::new(c.x + out.x * k, c.y + out.y * k);
            };
            SceneState { cuboid, fingertip }
        })
        .collect()
}

/// Asserts two images have the same set pixels and values within 1e-5 m; returns the set
/// pixel count.
fn assert_same_image(rendered: &Observation, rebuilt: &Observation, what: &str) -> usize {
    assert_eq!(rendered.data.len(), rebuilt.data.len(), "{what}");
    let mut set = 0;
    for row in 0..rendered.height {
        for col in 0..rendered.width {
            assert_eq!(
                rendered.is_set(row, col),
                rebuilt.is_set(row, col),
                "{what}: pixel ({row}, {col}) rendered {:?}, rebuilt {:?}",
                rendered.at(row, col),
                rebuilt.at(row, col)
            );
            let (a, b) = (rendered.at(row, col), rebuilt.at(row, col));
            assert!(
                (a.0 - b.0).abs() <= 1e-5 && (a.1 - b.1).abs() <= 1e-5,
                "{what}: pixel ({row}, {col}) rendered {a:?}, rebuilt {b:?}"
            );
            set += rendered.is_set(row, col) as usize;
        }
    }
    set
}

#[test]
fn the_point_cloud_of_a_scene_gives_the_image_the_simulator_renders_of_it() {
    let camera = DepthCamera::default();
    let pose = OpticalPose::of_camera(&camera).unwrap();
    let mut imager = CloudImager::new(camera, Segmentation::SIMULATOR).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (mut images, mut pixels, mut fingertip_points) = (0, 0, 0);
    for (w, l) in [(4.0, 10.0), (6.0, 14.0), (8.0, 22.0), (7.0, 13.0)] {
        let size = CuboidSize::from_cm(w, l).unwrap();
        let mut renderer = Renderer::new(camera, CuboidParams::new(size));
        for (i, scene) in scenes(size, &mut rng, 60).into_iter().enumerate() {
            let rendered = renderer.observe(&scene, None);
            let cloud = optical_point_cloud(&pose, renderer.cast_all(&scene, None));
            assert_eq!(
                cloud.len(),
                3 * camera.width * camera.height,
                "every ray meets the table"
            );
            let (rebuilt, counts) = imager.image(&cloud, &pose, scene.fingertip).unwrap();
            let set = assert_same_image(&rendered, &rebuilt, &format!("{w}x{l} scene {i}"));
            assert_eq!(counts.cuboid, set);
            assert_eq!(counts.points, camera.width * camera.height);
            assert_eq!(counts.outside_image + counts.occluded, 0);
            assert_eq!(
                counts.table + counts.fingertip + counts.cuboid,
                counts.points
            );
            images += 1;
            pixels += set;
            fingertip_points += counts.fingertip;
        }
    }
    assert_eq!(images, 240);
    assert!(
        pixels > 240 * 50,
        "the scenes show the cuboid: {pixels} pixels"
    );
    assert!(fingertip_points > 0, "some scenes show the fingertip");
}

#[test]
fn an_unordered_cloud_with_hidden_and_stray_points_gives_the_same_image() {
    let camera = DepthCamera::default();
    let pose = OpticalPose::of_camera(&camera).unwrap();
    let mut imager = CloudImager::new(camera, Segmentation::SIMULATOR).unwrap();
    let size = CuboidSize::from_cm(6.0, 14.0).unwrap();
    let mut renderer = Renderer::new(camera, CuboidParams::new(size));
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for scene in scenes(size, &mut rng, 9) {
        let rendered = renderer.observe(&scene, None);
        let organised = optical_point_cloud(&pose, renderer.cast_all(&scene, None));
        let mut points: Vec<[f32; 3]> = organised
            .chunks_exact(3)
            .map(|p| [p[0], p[1], p[2]])
            .collect();
        let n = points.len();
        // Every tenth point again, 5 cm farther along its ray: hidden behind the original.
        let hidden: Vec<[f32; 3]> = points
            .iter()
            .step_by(10)
            .map(|p| {
                let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                p.map(|v| v * (r + 0.05) / r)
            })
            .collect();
        // Points no pixel of the camera can see: behind it, and far off to one side.
        let stray = [[0.0, 0.0, -0.5], [5.0, 0.0, 1.0], [0.0, -3.0, 0.5]];
        points.extend(&hidden);
        points.extend(stray);
        points.shuffle(&mut rng);
        let flat: Vec<f32> = points.concat();
        let (rebuilt, counts) = imager.image(&flat, &pose, scene.fingertip).unwrap();
        assert_same_image(&rendered, &rebuilt, "unordered");
        assert_eq!(counts.occluded, hidden.len());
        assert_eq!(counts.outside_image, stray.len());
        assert_eq!(counts.points, n + hidden.len() + stray.len());
    }
}

#[test]
fn a_cloud_in_another_sensor_frame_with_its_pose_gives_the_same_image() {
    let camera = DepthCamera::default();
    let pose = OpticalPose::of_camera(&camera).unwrap();
    let other = OpticalPose::look_at([0.3, -0.6, 0.9], [-0.05, 0.1, 0.02]).unwrap();
    let mut imager = CloudImager::new(camera, Segmentation::SIMULATOR).unwrap();
    let size = CuboidSize::from_cm(8.0, 18.0).unwrap();
    let mut renderer = Renderer::new(camera, CuboidParams::new(size));
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    for scene in scenes(size, &mut rng, 6) {
        let rendered = renderer.observe(&scene, None);
        let cloud = optical_point_cloud(&other, renderer.cast_all(&scene, None));
        let (rebuilt, _) = imager.image(&cloud, &other, scene.fingertip).unwrap();
        assert!(assert_same_image(&rendered, &rebuilt, "other frame") > 0);
        // The same cloud read as if it were in the policy camera's frame is another scene.
        let (wrong, _) = imager.image(&cloud, &pose, scene.fingertip).unwrap();
        assert_ne!(wrong.data, rendered.data);
    }
    // The frames are rigid: a point goes there and back.
    let p = [0.12, -0.3, 0.07];
    let back = other.to_world(other.to_optical(p));
    assert!((0..3).all(|i| (back[i] - p[i]).abs() < 1e-12), "{back:?}");
}

#[test]
fn bad_clouds_poses_and_margins_are_refused_with_what_is_wrong() {
    let camera = DepthCamera::default();
    let pose = OpticalPose::of_camera(&camera).unwrap();
    let mut imager = CloudImager::new(camera, Segmentation::SIMULATOR).unwrap();
    let tip = Vec2::new(0.0, -0.1);
    assert_eq!(
        imager.image(&[0.0; 7], &pose, tip).unwrap_err(),
        PointCloudError::NotWholePoints(7)
    );
    let e = imager
        .image(&[0.0, 0.1, 0.9, 0.2, f32::NAN, 1.0], &pose, tip)
        .unwrap_err();
    assert!(
        matches!(e, PointCloudError::NotFinite { index: 1, .. }),
        "{e}"
    );
    let e = imager
        .image(&[0.0, 0.1, 0.9], &pose, Vec2::new(f64::INFINITY, 0.0))
        .unwrap_err();
    assert!(matches!(e, PointCloudError::BadFingertip(_)), "{e}");
    let e = OpticalPose::look_at([0.0, 0.0, 1.0], [0.0, 0.0, 0.0]).unwrap_err();
    assert!(e.to_string().contains("straight up or down"), "{e}");
    let e = OpticalPose::look_at([0.1, 0.2, 1.0], [0.1, 0.2, 1.0]).unwrap_err();
    assert!(e.to_string().contains("same point"), "{e}");
    for bad in [-1e-3, 0.2, f64::NAN] {
        let seg = Segmentation {
            table_margin: bad,
            ..Segmentation::SIMULATOR
        };
        assert!(CloudImager::new(camera, seg).is_err(), "{bad}");
    }
    // An empty cloud is a valid observation of nothing.
    let (obs, counts) = imager.image(&[], &pose, tip).unwrap();
    assert_eq!(obs.point_count(), 0);
    assert_eq!(counts.points, 0);
}

#[test]
fn a_real_sensor_margin_loses_only_the_lowest_cuboid_points() {
    // With a 5 mm table margin (a real sensor's), the image keeps every cuboid pixel whose
    // point is higher than that and loses the rest: what a robot user trades for noise.
    let camera = DepthCamera::default();
    let pose = OpticalPose::of_camera(&camera).unwrap();
    let seg = Segmentation {
        table_margin: 0.005,
        fingertip_margin: 0.002,
    };
    let mut imager = CloudImager::new(camera, seg).unwrap();
    let size = CuboidSize::from_cm(6.0, 14.0).unwrap();
    let mut renderer = Renderer::new(camera, CuboidParams::new(size));
    let scene = SceneState {
        cuboid: Pose2::from_deg(0.0, 0.02, 30.0),
        fingertip: Vec2::new(-0.2, -0.15),
    };
    let rendered = renderer.observe(&scene, None);
    let hits = renderer.cast_all(&scene, None).to_vec();
    let (rebuilt, _) = imager
        .image(&optical_point_cloud(&pose, &hits), &pose, scene.fingertip)
        .unwrap();
    let low = hits
        .iter()
        .filter(|h| h.kind == pushgen_sim::camera::SurfaceKind::Cuboid && h.point[2] <= 0.005)
        .count();
    assert!(low > 0, "the view sees a side face down to the table");
    assert_eq!(rebuilt.point_count(), rendered.point_count() - low);
}

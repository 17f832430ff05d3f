//! `pushgen render`: PNG pictures of a seeded scene. A top view (table grid, cuboid, fingertip,
//! the goal orientations), the two observation channels, and with `--pushes N` a strip of the
//! scene after each of N random pushes. Also the depth sensor's whole point cloud of the scene
//! (`point_cloud.f32`, with the fingertip and the frame in `point_cloud.json`), what a robot
//! would send the policy server (`trainer/python/act_client.py`).

use anyhow::Context;
use clap::Args;
use pushgen_sim::geometry::{GOAL_MAX_DEG, GOAL_MIN_DEG};
use pushgen_sim::point_cloud::{OpticalPose, optical_point_cloud};
use pushgen_sim::world::FINGERTIP_RADIUS;
use pushgen_sim::{
    Body, CuboidParams, CuboidSize, DepthCamera, Observation, PhysicsParams, Pose2, PushAction,
    PushWorld, Renderer, SceneState, Shape, Vec2,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Stroke, Transform};

/// Flags of `pushgen render`.
#[derive(Args, Debug)]
pub struct RenderArgs {
    /// Footprint in cm, e.g. 6x14.
    #[arg(long, env = "PUSHGEN_SIZE")]
    size: String,
    /// The pushed object: cuboid, ellipsoid or capsule.
    #[arg(long, env = "PUSHGEN_SHAPE", default_value_t = Shape::Cuboid)]
    shape: Shape,
    /// Seed of the initial pose and of the random pushes.
    #[arg(long, env = "PUSHGEN_SEED", default_value_t = 0)]
    seed: u64,
    /// Output directory (created if missing).
    #[arg(long, env = "PUSHGEN_OUT")]
    out: PathBuf,
    /// Also render N random pushes as a strip of frames.
    #[arg(long, env = "PUSHGEN_PUSHES", default_value_t = 0)]
    pushes: usize,
}

/// Writes the sensor's point cloud of `scene` as raw little-endian f32 (x, y, z a point,
/// optical frame of the camera) and what it is in a JSON file beside it.
fn write_point_cloud(
    renderer: &mut Renderer,
    scene: &SceneState,
    size: CuboidSize,
    out: &Path,
) -> anyhow::Result<Vec<PathBuf>> {
    let camera = *renderer.camera();
    let pose = OpticalPose::of_camera(&camera)?;
    let cloud = optical_point_cloud(&pose, renderer.cast_all(scene, None));
    let bytes: Vec<u8> = cloud.iter().flat_map(|v| v.to_le_bytes()).collect();
    let data = out.join("point_cloud.f32");
    std::fs::write(&data, bytes).with_context(|| format!("writing {}", data.display()))?;
    let about = serde_json::json!({
        "data": "point_cloud.f32",
        "format": "little-endian float32, x y z a point, m",
        "frame": "optical frame of the camera (x right in its image, y down, z along its axis)",
        "points": cloud.len() / 3,
        "camera": camera,
        "fingertip": [scene.fingertip.x, scene.fingertip.y],
        "cuboid": {"x": scene.cuboid.x, "y": scene.cuboid.y, "ori_deg": scene.cuboid.ori_deg()},
        "size_cm": size.cm(),
    });
    let meta = out.join("point_cloud.json");
    std::fs::write(&meta, serde_json::to_vec_pretty(&about)?)
        .with_context(|| format!("writing {}", meta.display()))?;
    Ok(vec![data, meta])
}

/// Side of a top-view picture, pixels, and the table span it shows, m.
const VIEW_PX: u32 = 480;
const VIEW_SPAN_M: f64 = 0.5;
/// Observation channels are drawn this many times larger than the sensor's pixels.
const OBS_ZOOM: u32 = 4;

pub fn run(a: RenderArgs) -> anyhow::Result<()> {
    let size = CuboidSize::parse_cm(&a.size)?;
    let body = Body::new(a.shape, size);
    let params = CuboidParams::of(body);
    let world = PushWorld::new(params, PhysicsParams::default())?;
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed);
    let mut scene = initial_scene(&world, &mut rng);
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create output directory {}", a.out.display()))?;
    let mut renderer = Renderer::new(DepthCamera::default(), params);
    let centre = scene.cuboid.centre();

    let mut written = vec![];
    let top = top_view(&scene, body, centre)?;
    written.push(save(&top, &a.out.join("scene.png"))?);
    let obs = renderer.observe(&scene, None);
    let (x, y) = observation_channels(&obs)?;
    written.push(save(&x, &a.out.join("observation_x.png"))?);
    written.push(save(&y, &a.out.join("observation_y.png"))?);
    written.extend(write_point_cloud(&mut renderer, &scene, size, &a.out)?);

    if a.pushes > 0 {
        let mut frames = vec![top];
        let mut obs_frames = vec![observation_channels(&obs)?.0];
        for _ in 0..a.pushes {
            let action = random_push(&world, &scene, &mut rng);
            let d = action.displacement(body, &scene);
            scene = world.push(&scene, d)?.after;
            frames.push(top_view(&scene, body, centre)?);
            obs_frames.push(observation_channels(&renderer.observe(&scene, None))?.0);
        }
        written.push(save(&strip(&frames)?, &a.out.join("pushes.png"))?);
        written.push(save(
            &strip(&obs_frames)?,
            &a.out.join("pushes_observation_x.png"),
        )?);
    }
    for p in written {
        println!("{}", p.display());
    }
    Ok(())
}

/// The evaluation protocol's kind of start: orientation uniform in [0, 180), fingertip on the
/// robot's side of the cuboid, 5 to 20 cm from its surface.
fn initial_scene(world: &PushWorld, rng: &mut ChaCha8Rng) -> SceneState {
    let cuboid = Pose2::new(0.0, 0.0, rng.random_range(0.0..std::f64::consts::PI));
    let fp = world.footprint(cuboid);
    loop {
        let f = Vec2::new(rng.random_range(-0.25..0.25), rng.random_range(-0.3..0.0));
        let d = fp.distance_to_point(f) - FINGERTIP_RADIUS;
        if (0.05..=0.20).contains(&d) && f.y < fp.closest_point(f).y {
            return SceneState {
                cuboid,
                fingertip: f,
            };
        }
    }
}

/// Any of the eight actions, or the perpendicular push when the fingertip is far away, so a
/// short strip shows the cuboid moving.
fn random_push(world: &PushWorld, scene: &SceneState, rng: &mut ChaCha8Rng) -> PushAction {
    let far = world
        .footprint(scene.cuboid)
        .distance_to_point(scene.fingertip)
        > 0.03;
    if far || rng.random_bool(0.5) {
        PushAction::Perpendicular3
    } else {
        PushAction::ALL[rng.random_range(0..PushAction::ALL.len())]
    }
}

fn save(p: &Pixmap, path: &Path) -> anyhow::Result<PathBuf> {
    p.save_png(path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(path.to_path_buf())
}

fn paint(r: u8, g: u8, b: u8, a: u8) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color(Color::from_rgba8(r, g, b, a));
    p.anti_alias = true;
    p
}

/// Top view centred on `centre`: +x right, +y (away from the robot) up.
fn top_view(scene: &SceneState, body: Body, centre: Vec2) -> anyhow::Result<Pixmap> {
    let size = body.size;
    let mut pm = Pixmap::new(VIEW_PX, VIEW_PX).context("allocating a picture")?;
    pm.fill(Color::from_rgba8(236, 232, 222, 255));
    let scale = VIEW_PX as f64 / VIEW_SPAN_M;
    let to_px = |p: Vec2| {
        (
            ((p.x - centre.x) * scale + VIEW_PX as f64 / 2.0) as f32,
            (VIEW_PX as f64 / 2.0 - (p.y - centre.y) * scale) as f32,
        )
    };
    // 5 cm grid.
    let grid = paint(200, 195, 185, 255);
    let thin = Stroke {
        width: 1.0,
        ..Stroke::default()
    };
    let half = VIEW_SPAN_M / 2.0;
    let mut k = -half;
    while k <= half + 1e-9 {
        let mut pb = PathBuilder::new();
        let (a, b) = (
            to_px(centre + Vec2::new(k, -half)),
            to_px(centre + Vec2::new(k, half)),
        );
        pb.move_to(a.0, a.1);
        pb.line_to(b.0, b.1);
        let (a, b) = (
            to_px(centre + Vec2::new(-half, k)),
            to_px(centre + Vec2::new(half, k)),
        );
        pb.move_to(a.0, a.1);
        pb.line_to(b.0, b.1);
        if let Some(path) = pb.finish() {
            pm.stroke_path(&path, &grid, &thin, Transform::identity(), None);
        }
        k += 0.05;
    }
    // Goal orientations: wedges of (75, 105) and (255, 285) degrees around the cuboid's centre.
    let c = scene.cuboid.centre();
    let reach = 0.6 * size.long + 0.03;
    for base in [0.0, 180.0] {
        let mut pb = PathBuilder::new();
        let o = to_px(c);
        pb.move_to(o.0, o.1);
        let n = 12;
        for i in 0..=n {
            let deg = base + GOAL_MIN_DEG + (GOAL_MAX_DEG - GOAL_MIN_DEG) * i as f64 / n as f64;
            let p = to_px(c + Vec2::new(1.0, 0.0).rotated(deg.to_radians()).scale(reach));
            pb.line_to(p.0, p.1);
        }
        pb.close();
        if let Some(path) = pb.finish() {
            pm.fill_path(
                &path,
                &paint(70, 170, 90, 70),
                FillRule::Winding,
                Transform::identity(),
                None,
            );
        }
    }
    // The object, seen from above.
    let fp = body.at(scene.cuboid);
    let mut pb = PathBuilder::new();
    for (i, corner) in fp.outline().iter().enumerate() {
        let p = to_px(*corner);
        if i == 0 {
            pb.move_to(p.0, p.1);
        } else {
            pb.line_to(p.0, p.1);
        }
    }
    pb.close();
    let body = pb.finish().context("cuboid outline")?;
    pm.fill_path(
        &body,
        &paint(60, 110, 200, 255),
        FillRule::Winding,
        Transform::identity(),
        None,
    );
    let edge = Stroke {
        width: 2.0,
        ..Stroke::default()
    };
    pm.stroke_path(
        &body,
        &paint(25, 50, 110, 255),
        &edge,
        Transform::identity(),
        None,
    );
    // Long axis.
    let mut pb = PathBuilder::new();
    let (a, b) = (
        to_px(scene.cuboid.to_world(Vec2::new(-size.long / 2.0, 0.0))),
        to_px(scene.cuboid.to_world(Vec2::new(size.long / 2.0, 0.0))),
    );
    pb.move_to(a.0, a.1);
    pb.line_to(b.0, b.1);
    if let Some(path) = pb.finish() {
        pm.stroke_path(
            &path,
            &paint(255, 255, 255, 200),
            &thin,
            Transform::identity(),
            None,
        );
    }
    // Fingertip.
    let f = to_px(scene.fingertip);
    let r = (FINGERTIP_RADIUS * scale) as f32;
    if let Some(path) = PathBuilder::from_circle(f.0, f.1, r) {
        pm.fill_path(
            &path,
            &paint(40, 160, 60, 255),
            FillRule::Winding,
            Transform::identity(),
            None,
        );
        pm.stroke_path(
            &path,
            &paint(10, 80, 20, 255),
            &thin,
            Transform::identity(),
            None,
        );
    }
    Ok(pm)
}

/// The x and y channels as diverging colour maps (blue negative, red positive, scaled to the
/// largest magnitude in the image); pixels without a cuboid point are dark grey.
fn observation_channels(obs: &Observation) -> anyhow::Result<(Pixmap, Pixmap)> {
    let n = obs.width * obs.height;
    let draw = |channel: &[f32]| -> anyhow::Result<Pixmap> {
        let w = obs.width as u32 * OBS_ZOOM;
        let h = obs.height as u32 * OBS_ZOOM;
        let mut pm = Pixmap::new(w, h).context("allocating a picture")?;
        let max = channel.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
        let pixels = pm.pixels_mut();
        for row in 0..obs.height {
            for col in 0..obs.width {
                let i = row * obs.width + col;
                let set = obs.data[i] != 0.0 || obs.data[n + i] != 0.0;
                let (r, g, b) = if set {
                    let t = channel[i] / max;
                    if t >= 0.0 {
                        (255, (255.0 * (1.0 - t)) as u8, (255.0 * (1.0 - t)) as u8)
                    } else {
                        ((255.0 * (1.0 + t)) as u8, (255.0 * (1.0 + t)) as u8, 255)
                    }
                } else {
                    (40, 40, 40)
                };
                let px = tiny_skia::PremultipliedColorU8::from_rgba(r, g, b, 255)
                    .context("opaque colour")?;
                for dy in 0..OBS_ZOOM as usize {
                    for dx in 0..OBS_ZOOM as usize {
                        let y = row * OBS_ZOOM as usize + dy;
                        let x = col * OBS_ZOOM as usize + dx;
                        pixels[y * w as usize + x] = px;
                    }
                }
            }
        }
        Ok(pm)
    };
    Ok((draw(&obs.data[..n])?, draw(&obs.data[n..])?))
}

/// Frames side by side, wrapping after 6, with a 4-pixel gutter.
fn strip(frames: &[Pixmap]) -> anyhow::Result<Pixmap> {
    let (fw, fh) = (frames[0].width(), frames[0].height());
    let cols = frames.len().min(6) as u32;
    let rows = frames.len().div_ceil(6) as u32;
    let gutter = 4;
    let mut out = Pixmap::new(cols * (fw + gutter) - gutter, rows * (fh + gutter) - gutter)
        .context("allocating a picture")?;
    out.fill(Color::WHITE);
    for (i, f) in frames.iter().enumerate() {
        let (c, r) = (i as u32 % 6, i as u32 / 6);
        out.draw_pixmap(
            (c * (fw + gutter)) as i32,
            (r * (fh + gutter)) as i32,
            f.as_ref(),
            &tiny_skia::PixmapPaint::default(),
            Transform::identity(),
            None,
        );
    }
    Ok(out)
}

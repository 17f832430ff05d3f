//! A simulated Kinect-like depth camera, rendered by ray casting the rapier scene through its
//! query pipeline, and the fingertip-relative observation image built from it.
//!
//! Pixel (row `v`, column `u`) looks along the ray through the pixel's centre of a pinhole
//! camera at [`DepthCamera::eye`] looking at [`DepthCamera::target`]; `u` grows to the image's
//! right, `v` downward. A ray sees the first thing it meets (table, cuboid or fingertip), so the
//! fingertip occludes the cuboid as it would a real sensor. Tabletop segmentation then keeps the
//! points that belong to the cuboid, using the simulator's object identity as the mask (as
//! V-REP's segmentation does), so no table or fingertip point survives.
//!
//! Only the pixels inside the projection of the cuboid's bounding box can see it, so only those
//! rays are cast: every other pixel is empty (zero) by construction.
//!
//! [`DepthNoise`] is the sensor's error model after a Kinect's (off by default): depth noise
//! growing with the square of the depth, depth quantised in disparity steps, no return where a
//! ray meets a surface too obliquely, and returns dropped at depth edges. It is drawn from the
//! generator the caller passes, in pixel order, so a seed gives the same image everywhere.

use crate::world::{CuboidParams, FINGERTIP_RADIUS, FINGERTIP_TABLE_GAP, SceneState, yaw_rotation};
use rand::Rng;
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

/// Side of the square observation image, pixels (the paper's 100 x 100).
pub const OBSERVATION_SIDE: usize = 100;

/// Intrinsics, pose and noise of the depth camera. All lengths in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthCamera {
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// Field of view across the width, degrees (square pixels).
    pub fov_x_deg: f64,
    /// Optical centre (camera position) in the world.
    pub eye: [f64; 3],
    /// Point the optical axis passes through.
    pub target: [f64; 3],
    /// The sensor's errors ([`DepthNoise::NONE`], the default, is a perfect sensor).
    pub noise: DepthNoise,
    /// Rays longer than this see nothing, m.
    pub max_range: f64,
}

impl Default for DepthCamera {
    /// A Kinect-like view from behind the robot's side of the table: 0.75 m up, 0.45 m toward
    /// the robot, looking at a point 5 cm beyond the origin; 45 degrees across 100 pixels, so a
    /// pixel spans about 7.6 mm at the origin.
    fn default() -> Self {
        Self {
            width: OBSERVATION_SIDE,
            height: OBSERVATION_SIDE,
            fov_x_deg: 45.0,
            eye: [0.0, -0.45, 0.75],
            target: [0.0, 0.05, 0.0],
            noise: DepthNoise::NONE,
            max_range: 4.0,
        }
    }
}

/// A depth sensor's errors, after the Kinect's (Khoshelham and Elberink, "Accuracy and
/// resolution of Kinect depth data", 2012: random error and depth resolution both grow with
/// the square of the depth; no return from grazing surfaces and at depth edges).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthNoise {
    /// Standard deviation of the depth error 1 m from the sensor, m; `sigma(z) = k z^2`.
    pub sigma_at_1m: f64,
    /// Depth step 1 m from the sensor, m: depth is quantised in disparity (`1/z` in steps of
    /// this), so the step grows as `z^2`. 0: not quantised.
    pub quantisation_at_1m: f64,
    /// A ray meeting a surface at more than this angle from its normal returns nothing,
    /// degrees. 90: every surface returns.
    pub max_incidence_deg: f64,
    /// Probability that a return at a depth edge (a 4-neighbour more than
    /// [`DepthNoise::edge_jump`] nearer or farther) is dropped.
    pub edge_dropout: f64,
    /// The depth difference that makes an edge, m.
    pub edge_jump: f64,
}

impl DepthNoise {
    /// A perfect sensor.
    pub const NONE: DepthNoise = DepthNoise {
        sigma_at_1m: 0.0,
        quantisation_at_1m: 0.0,
        max_incidence_deg: 90.0,
        edge_dropout: 0.0,
        edge_jump: 0.02,
    };

    /// A Kinect v1 at its published figures: about 1.4 mm of depth noise and a 2.9 mm depth
    /// step at 1 m (1/8 pixel of disparity at a 580 px focal length and 7.5 cm baseline), no
    /// return beyond 75 degrees of incidence, half the returns dropped at 2 cm depth edges.
    pub const KINECT: DepthNoise = DepthNoise {
        sigma_at_1m: 1.4e-3,
        quantisation_at_1m: 2.9e-3,
        max_incidence_deg: 75.0,
        edge_dropout: 0.5,
        edge_jump: 0.02,
    };

    /// This sensor's errors scaled by `s` from a perfect sensor's: the depth noise, the depth
    /// step and the edge dropout (at most 1) times `s`, and the grazing angle beyond which
    /// nothing returns `s` times as far below 90 degrees (at least 10). `scaled(0.0)` is
    /// [`DepthNoise::NONE`] and `scaled(1.0)` is `self`: what domain randomisation draws from.
    pub fn scaled(&self, s: f64) -> DepthNoise {
        let s = s.max(0.0);
        DepthNoise {
            sigma_at_1m: self.sigma_at_1m * s,
            quantisation_at_1m: self.quantisation_at_1m * s,
            max_incidence_deg: (90.0 - (90.0 - self.max_incidence_deg) * s).clamp(10.0, 90.0),
            edge_dropout: (self.edge_dropout * s).min(1.0),
            edge_jump: self.edge_jump,
        }
    }

    /// Whether this is a perfect sensor (no generator needed).
    pub fn is_none(&self) -> bool {
        self.sigma_at_1m == 0.0
            && self.quantisation_at_1m == 0.0
            && self.max_incidence_deg >= 90.0
            && self.edge_dropout == 0.0
    }

    /// Checks every field against its supported range.
    pub fn validate(&self) -> Result<(), String> {
        let checks = [
            ("sigma_at_1m", self.sigma_at_1m, 0.0, 0.05),
            ("quantisation_at_1m", self.quantisation_at_1m, 0.0, 0.05),
            ("max_incidence_deg", self.max_incidence_deg, 10.0, 90.0),
            ("edge_dropout", self.edge_dropout, 0.0, 1.0),
            ("edge_jump", self.edge_jump, 1e-3, 1.0),
        ];
        for (name, v, lo, hi) in checks {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return Err(format!("depth noise {name} = {v} is outside [{lo}, {hi}]"));
            }
        }
        Ok(())
    }
}

impl Default for DepthNoise {
    fn default() -> Self {
        Self::NONE
    }
}

impl DepthCamera {
    pub(crate) fn frame(&self) -> CameraFrame {
        let eye = Vector::new(self.eye[0] as f32, self.eye[1] as f32, self.eye[2] as f32);
        let target = Vector::new(
            self.target[0] as f32,
            self.target[1] as f32,
            self.target[2] as f32,
        );
        let forward = (target - eye).normalize();
        let right = forward.cross(Vector::Z).normalize();
        let up = right.cross(forward);
        let focal = (self.width as f64 / 2.0) / libm::tan(self.fov_x_deg.to_radians() / 2.0);
        CameraFrame {
            eye,
            forward,
            right,
            up,
            focal: focal as f32,
            cx: self.width as f32 / 2.0,
            cy: self.height as f32 / 2.0,
        }
    }

    /// The unit ray direction through the centre of pixel (`row`, `col`), world frame.
    pub fn pixel_ray(&self, row: usize, col: usize) -> [f32; 3] {
        let d = self.frame().ray(row, col);
        [d.x, d.y, d.z]
    }

    /// Where a world point lands in the image, as fractional (row, col) with pixel centres at
    /// whole numbers, or None behind the camera. The same arithmetic (f32) as the renderer's
    /// rays, so the point a pixel's ray met projects back onto that pixel.
    pub fn project(&self, p: [f64; 3]) -> Option<(f64, f64)> {
        self.frame()
            .project(Vector::new(p[0] as f32, p[1] as f32, p[2] as f32))
            .map(|(r, c)| (r as f64, c as f64))
    }
}

/// The camera's basis and intrinsics in f32, the arithmetic every ray and projection uses.
#[derive(Clone, Copy)]
pub(crate) struct CameraFrame {
    eye: Vector,
    forward: Vector,
    right: Vector,
    up: Vector,
    focal: f32,
    cx: f32,
    cy: f32,
}

impl CameraFrame {
    fn ray(&self, row: usize, col: usize) -> Vector {
        let u = (col as f32 + 0.5 - self.cx) / self.focal;
        let v = (row as f32 + 0.5 - self.cy) / self.focal;
        (self.forward + self.right * u - self.up * v).normalize()
    }

    pub(crate) fn project(&self, p: Vector) -> Option<(f32, f32)> {
        let rel = p - self.eye;
        let z = rel.dot(self.forward);
        if z <= 1e-6 {
            return None;
        }
        let col = rel.dot(self.right) / z * self.focal + self.cx - 0.5;
        let row = -rel.dot(self.up) / z * self.focal + self.cy - 0.5;
        Some((row, col))
    }
}

/// What a pixel's ray met first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SurfaceKind {
    /// The pushed cuboid.
    Cuboid,
    /// The fingertip.
    Fingertip,
    /// The table.
    Table,
}

/// One pixel's return: the surface met and the (possibly noisy) point, world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelHit {
    /// Image row.
    pub row: usize,
    /// Image column.
    pub col: usize,
    /// What the ray met first.
    pub kind: SurfaceKind,
    /// The measured point.
    pub point: [f32; 3],
}

/// The policy's input: two channels (x then y) of cuboid points relative to the fingertip,
/// each `height x width`, row-major, zero where no cuboid point was seen.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// `[channel][row][col]`, channel 0 = x, channel 1 = y, metres.
    pub data: Vec<f32>,
}

impl Observation {
    /// An all-zero image.
    pub fn empty(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0.0; 2 * width * height],
        }
    }
    /// The (x, y) stored at a pixel.
    pub fn at(&self, row: usize, col: usize) -> (f32, f32) {
        let i = row * self.width + col;
        (self.data[i], self.data[self.width * self.height + i])
    }
    /// Whether a pixel holds a cuboid point.
    pub fn is_set(&self, row: usize, col: usize) -> bool {
        self.at(row, col) != (0.0, 0.0)
    }
    /// Number of pixels holding a cuboid point.
    pub fn point_count(&self) -> usize {
        (0..self.height)
            .flat_map(|r| (0..self.width).map(move |c| (r, c)))
            .filter(|&(r, c)| self.is_set(r, c))
            .count()
    }
}

/// Renders observations of one cuboid. Keeps a rapier scene of parentless colliders (table,
/// cuboid, fingertip) that is moved to each scene state, so rendering allocates nothing.
pub struct Renderer {
    camera: DepthCamera,
    frame: CameraFrame,
    cuboid: CuboidParams,
    world: PhysicsWorld,
    table: ColliderHandle,
    cuboid_collider: ColliderHandle,
    fingertip: ColliderHandle,
    hits: Vec<PixelHit>,
}

impl Renderer {
    /// A renderer for `cuboid` seen by `camera`.
    pub fn new(camera: DepthCamera, cuboid: CuboidParams) -> Self {
        let mut world = PhysicsWorld::default();
        let t = crate::world::TABLE_HALF_EXTENT;
        let table = world.colliders.insert(
            ColliderBuilder::cuboid(t, t, 0.025).translation(Vector::new(0.0, 0.0, -0.025)),
        );
        let cuboid_collider = world
            .colliders
            .insert(ColliderBuilder::new(crate::world::object_collider(&cuboid)));
        let fingertip = world
            .colliders
            .insert(ColliderBuilder::ball(FINGERTIP_RADIUS as f32));
        Self {
            frame: camera.frame(),
            camera,
            cuboid,
            world,
            table,
            cuboid_collider,
            fingertip,
            hits: Vec::new(),
        }
    }

    /// The camera.
    pub fn camera(&self) -> &DepthCamera {
        &self.camera
    }

    /// Sees from now on through a sensor with `noise` (the camera's pose and intrinsics stay).
    pub fn set_noise(&mut self, noise: DepthNoise) {
        self.camera.noise = noise;
    }

    /// Casts the rays that can see the cuboid in `scene` and returns what each met. With
    /// noise on, `rng` draws it (and must be given).
    pub fn cast(&mut self, scene: &SceneState, rng: Option<&mut dyn rand::RngCore>) -> &[PixelHit] {
        self.place(scene);
        self.hits.clear();
        let Some(window) = self.cuboid_pixel_window(scene) else {
            return &self.hits;
        };
        self.cast_window(window, rng);
        &self.hits
    }

    /// Casts every pixel's ray in `scene`, as a real depth sensor does: table, fingertip and
    /// cuboid returns (a ray that meets nothing within range gives none). This is what
    /// [`crate::point_cloud`] turns back into the observation.
    pub fn cast_all(
        &mut self,
        scene: &SceneState,
        rng: Option<&mut dyn rand::RngCore>,
    ) -> &[PixelHit] {
        self.place(scene);
        self.hits.clear();
        let window = (0, self.camera.height - 1, 0, self.camera.width - 1);
        self.cast_window(window, rng);
        &self.hits
    }

    /// Casts the rays of the inclusive pixel window (rows, cols) into `self.hits`, with the
    /// camera's noise drawn from `rng` in pixel order (depth noise and quantisation per
    /// return, then edge dropout per return at an edge).
    fn cast_window(
        &mut self,
        (r0, r1, c0, c1): (usize, usize, usize, usize),
        rng: Option<&mut dyn rand::RngCore>,
    ) {
        let noise = self.camera.noise;
        let mut rng = rng;
        assert!(
            noise.is_none() || rng.is_some(),
            "depth noise is on: pass a seeded generator to draw it"
        );
        // Each ray's nearest return among the three surfaces, a tie going to the earlier in
        // this order (where the object meets the table, the sensor sees the object). Not the
        // query pipeline: its answer to a tie followed its tree, and the tree the scenes the
        // renderer had been moved through before, so one renderer could give two pictures
        // of one scene (measured: 1 pixel of 163,754 in a paper-preset shard, rendered by two
        // workers).
        let surfaces = [
            (SurfaceKind::Cuboid, self.cuboid_collider),
            (SurfaceKind::Fingertip, self.fingertip),
            (SurfaceKind::Table, self.table),
        ]
        .map(|(kind, handle)| {
            let collider = &self.world.colliders[handle];
            (kind, collider.shape(), *collider.position())
        });
        let max = self.camera.max_range as f32;
        let cos_max_incidence = libm::cos(noise.max_incidence_deg.to_radians()) as f32;
        let grazing_matters = noise.max_incidence_deg < 90.0;
        // Depth along the optical axis of every pixel of the window that returned (for edges).
        let width = c1 + 1 - c0;
        let mut depths = vec![f32::NAN; width * (r1 + 1 - r0)];
        for row in r0..=r1 {
            for col in c0..=c1 {
                let dir = self.frame.ray(row, col);
                let ray = Ray::new(self.frame.eye, dir);
                // Without the incidence rule the plain cast is used, so that a perfect
                // sensor's returns stay the ones the golden digests pin.
                let mut nearest: Option<(SurfaceKind, f32, Option<Vector>)> = None;
                for (kind, shape, pose) in &surfaces {
                    let hit = if grazing_matters {
                        shape
                            .cast_ray_and_get_normal(pose, &ray, max, true)
                            .map(|i| (i.time_of_impact, Some(i.normal)))
                    } else {
                        shape.cast_ray(pose, &ray, max, true).map(|t| (t, None))
                    };
                    if let Some((toi, normal)) = hit
                        && nearest.is_none_or(|(_, best, _)| toi < best)
                    {
                        nearest = Some((*kind, toi, normal));
                    }
                }
                // A return too grazing for the sensor is no return (not the surface behind).
                let Some((kind, toi, _)) = nearest.filter(|(_, _, normal)| {
                    normal.is_none_or(|n| n.dot(dir).abs() >= cos_max_incidence)
                }) else {
                    continue;
                };
                let along = dir.dot(self.frame.forward);
                let (toi, depth) = match rng.as_deref_mut() {
                    Some(rng) if noise.sigma_at_1m > 0.0 || noise.quantisation_at_1m > 0.0 => {
                        let z = noisy_depth(&noise, (toi * along) as f64, rng);
                        ((z / along as f64) as f32, z as f32)
                    }
                    _ => (toi, toi * along),
                };
                depths[(row - r0) * width + (col - c0)] = depth;
                let p = ray.point_at(toi);
                self.hits.push(PixelHit {
                    row,
                    col,
                    kind,
                    point: [p.x, p.y, p.z],
                });
            }
        }
        if noise.edge_dropout > 0.0
            && let Some(rng) = rng
        {
            let depth_at = |r: usize, c: usize| depths[(r - r0) * width + (c - c0)];
            let jump = noise.edge_jump as f32;
            self.hits.retain(|h| {
                let d = depth_at(h.row, h.col);
                let neighbours = [
                    (h.row > r0).then(|| depth_at(h.row - 1, h.col)),
                    (h.row < r1).then(|| depth_at(h.row + 1, h.col)),
                    (h.col > c0).then(|| depth_at(h.row, h.col - 1)),
                    (h.col < c1).then(|| depth_at(h.row, h.col + 1)),
                ];
                let at_edge = neighbours
                    .iter()
                    .flatten()
                    .any(|n| n.is_nan() || (n - d).abs() > jump);
                !(at_edge && rng.random::<f64>() < noise.edge_dropout)
            });
        }
    }

    /// Renders the observation of `scene` into `out` (resized and cleared as needed).
    pub fn observe_into(
        &mut self,
        scene: &SceneState,
        rng: Option<&mut dyn rand::RngCore>,
        out: &mut Observation,
    ) {
        let (w, h) = (self.camera.width, self.camera.height);
        if out.width != w || out.height != h || out.data.len() != 2 * w * h {
            *out = Observation::empty(w, h);
        } else {
            out.data.fill(0.0);
        }
        let f = scene.fingertip;
        self.cast(scene, rng);
        for hit in &self.hits {
            if hit.kind != SurfaceKind::Cuboid {
                continue;
            }
            let i = hit.row * w + hit.col;
            out.data[i] = hit.point[0] - f.x as f32;
            out.data[w * h + i] = hit.point[1] - f.y as f32;
        }
    }

    /// Renders the observation of `scene`.
    pub fn observe(
        &mut self,
        scene: &SceneState,
        rng: Option<&mut dyn rand::RngCore>,
    ) -> Observation {
        let mut out = Observation::empty(self.camera.width, self.camera.height);
        self.observe_into(scene, rng, &mut out);
        out
    }

    fn place(&mut self, scene: &SceneState) {
        let c = scene.cuboid;
        self.world.colliders[self.cuboid_collider].set_position(Pose::from_parts(
            Vector::new(
                c.x as f32,
                c.y as f32,
                (self.cuboid.body_height() / 2.0) as f32,
            ),
            yaw_rotation(c.theta),
        ));
        self.world.colliders[self.fingertip].set_translation(Vector::new(
            scene.fingertip.x as f32,
            scene.fingertip.y as f32,
            (FINGERTIP_RADIUS + FINGERTIP_TABLE_GAP) as f32,
        ));
    }

    /// Inclusive pixel window (rows, cols) covering the cuboid's projected bounding box, or
    /// None when it lies wholly outside the image.
    fn cuboid_pixel_window(&self, scene: &SceneState) -> Option<(usize, usize, usize, usize)> {
        // Every shape fits in the box of its footprint's rectangle and its height.
        let fp = crate::geometry::Footprint::new(scene.cuboid, self.cuboid.size);
        let (mut rmin, mut rmax, mut cmin, mut cmax) = (f32::MAX, f32::MIN, f32::MAX, f32::MIN);
        for corner in fp.corners() {
            for z in [0.0, self.cuboid.body_height()] {
                let p = Vector::new(corner.x as f32, corner.y as f32, z as f32);
                // A corner behind the camera: the cuboid may cover any part of the image.
                let Some((r, c)) = self.frame.project(p) else {
                    return Some((0, self.camera.height - 1, 0, self.camera.width - 1));
                };
                rmin = rmin.min(r);
                rmax = rmax.max(r);
                cmin = cmin.min(c);
                cmax = cmax.max(c);
            }
        }
        // One pixel of padding covers rays that graze the box's silhouette.
        let (h, w) = (self.camera.height as f32, self.camera.width as f32);
        let (r0, r1) = (
            (rmin - 1.0).floor().max(0.0),
            (rmax + 1.0).ceil().min(h - 1.0),
        );
        let (c0, c1) = (
            (cmin - 1.0).floor().max(0.0),
            (cmax + 1.0).ceil().min(w - 1.0),
        );
        if r0 > r1 || c0 > c1 {
            return None;
        }
        Some((r0 as usize, r1 as usize, c0 as usize, c1 as usize))
    }
}

/// A return's depth with the sensor's noise: Gaussian (Box-Muller over the generator) with
/// sigma = k * depth^2, then quantised in disparity steps.
fn noisy_depth(noise: &DepthNoise, depth: f64, rng: &mut dyn rand::RngCore) -> f64 {
    let mut z = depth;
    if noise.sigma_at_1m > 0.0 {
        let u1: f64 = 1.0 - rng.random::<f64>();
        let u2: f64 = rng.random::<f64>();
        let g = (-2.0 * libm::log(u1)).sqrt() * libm::cos(2.0 * std::f64::consts::PI * u2);
        z += g * noise.sigma_at_1m * depth * depth;
    }
    if noise.quantisation_at_1m > 0.0 && z > 0.0 {
        // Disparity is proportional to 1/z; one step of it is a depth step of q z^2.
        let q = noise.quantisation_at_1m;
        let steps = (1.0 / (z * q)).round().max(1.0);
        z = 1.0 / (steps * q);
    }
    z
}

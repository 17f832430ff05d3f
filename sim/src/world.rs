//! The physics world: a cuboid (or another [`Shape`]) on a table pushed by a kinematic spherical
//! fingertip, in rapier3d.
//!
//! Every push builds a fresh rapier world from the planar scene state, so a push is a pure
//! function of (parameters, scene, displacement): no history, no hidden state, and the same
//! bits on every machine (rapier's `enhanced-determinism`). The cuboid starts asleep, so a
//! fingertip that never touches it leaves it exactly where it was; a swept-disc test decides
//! such misses before any stepping (the analytic fast path).
//!
//! Settings that matter, all measured (see BENCHMARKS.md and the tests):
//! - Coulomb friction per contact point: rapier's default "simplified" model barely turns a
//!   cuboid pushed off-centre.
//! - No contact recycling and a 2 mm prediction distance: with the defaults a contact computed
//!   for a near miss was kept and moved the cuboid.
//! - Zero contact skin: a skin floats the cuboid and changes the rotation.
//!
//! The ellipsoid and the capsule lie on their side and are bodies of revolution about their
//! long axis: free to roll, any push across them would roll them away, which is rolling, not
//! the planar pushing the paper studies. So their roll and pitch are locked (only the cuboid
//! is fully free); they slide and turn about the vertical like the cuboid. The capsule is
//! rapier's exact capsule; the ellipsoid is the exact spheroid of [`crate::spheroid`], which
//! rests on a small patch of four points around its lowest point (one point has no friction
//! against turning, and a pushed spheroid spun without end). The capsule rests on a line, its
//! two ends' contacts. With per-point Coulomb friction and 4 solver iterations a 3 cm push at
//! the capsule's centre turned it 14 degrees, and the spheroid 2.9 (always counter-clockwise:
//! the first point solved takes more of the friction), so the curved shapes' worlds use
//! rapier's simplified friction model, which solves a manifold's friction at its centre
//! (tangent and twist): the same pushes turn them by under a degree. The cuboid keeps the
//! per-point model its physics was checked with.

use crate::geometry::{Body, CuboidSize, Footprint, Pose2, Shape, Vec2};
pub use pushgen_core::randomisation::MAX_CENTRE_OF_MASS_SHIFT;
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

/// Radius of the fingertip sphere (2 cm diameter, as in the paper), m.
pub const FINGERTIP_RADIUS: f64 = 0.01;
/// Gap between the fingertip sphere and the table, m: it moves "just above" the table.
pub const FINGERTIP_TABLE_GAP: f64 = 0.001;

/// Physical properties of the pushed object (the paper's cuboid unless `shape` says otherwise).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CuboidParams {
    /// Footprint.
    pub size: CuboidSize,
    /// The object's shape (default the cuboid; written out only when it is not, so every
    /// cuboid's serialised parameters, and the files and digests made from them, stay as they
    /// were before shapes existed).
    #[serde(default, skip_serializing_if = "Shape::is_cuboid")]
    pub shape: Shape,
    /// Height of the cuboid, m (default 0.05; at least the fingertip's diameter plus its table
    /// gap). The other shapes are as tall as their short side, see [`Body::height`].
    pub height: f64,
    /// Mass, kg (default 0.2).
    pub mass: f64,
    /// Coulomb friction coefficient between table and cuboid (default 0.5).
    pub mu_table: f64,
    /// Coulomb friction coefficient between fingertip and cuboid (default 0.3).
    pub mu_finger: f64,
    /// Where the centre of mass lies from the footprint's centre, m, along the long axis
    /// and across it (default `[0, 0]`: a uniform object; written out only when it is not,
    /// so the nominal object's serialised parameters stay as they were). The pose is still
    /// the footprint's centre; the inertia is the uniform object's, about the shifted centre.
    #[serde(default, skip_serializing_if = "is_zero_offset")]
    pub com_offset_m: [f64; 2],
}

fn is_zero_offset(offset: &[f64; 2]) -> bool {
    *offset == [0.0, 0.0]
}

/// Default cuboid height, m.
pub const DEFAULT_HEIGHT: f64 = 0.05;
/// Default cuboid mass, kg.
pub const DEFAULT_MASS: f64 = 0.2;
/// Default table-cuboid friction coefficient.
pub const DEFAULT_MU_TABLE: f64 = 0.5;
/// Default fingertip-cuboid friction coefficient.
pub const DEFAULT_MU_FINGER: f64 = 0.3;

impl CuboidParams {
    /// A cuboid of the given footprint with the documented defaults.
    pub fn new(size: CuboidSize) -> Self {
        Self::of(Body::cuboid(size))
    }

    /// An object of `body`'s shape and size with the documented defaults.
    pub fn of(body: Body) -> Self {
        Self {
            size: body.size,
            shape: body.shape,
            height: DEFAULT_HEIGHT,
            mass: DEFAULT_MASS,
            mu_table: DEFAULT_MU_TABLE,
            mu_finger: DEFAULT_MU_FINGER,
            com_offset_m: [0.0, 0.0],
        }
    }

    /// The object's shape and size.
    pub fn body(&self) -> Body {
        Body::new(self.shape, self.size)
    }

    /// How tall the object stands, m.
    pub fn body_height(&self) -> f64 {
        self.body().height(self.height)
    }

    /// Checks every field against its supported range.
    pub fn validate(&self) -> Result<(), SimError> {
        let min_h = 2.0 * FINGERTIP_RADIUS + FINGERTIP_TABLE_GAP;
        check_range("height", self.height, min_h, 0.5)?;
        check_range("mass", self.mass, 0.005, 20.0)?;
        check_range("mu_table", self.mu_table, 0.05, 2.0)?;
        check_range("mu_finger", self.mu_finger, 0.0, 2.0)?;
        for (name, offset, side) in [
            (
                "com_offset_m along the long axis",
                self.com_offset_m[0],
                self.size.long,
            ),
            (
                "com_offset_m across it",
                self.com_offset_m[1],
                self.size.short,
            ),
        ] {
            let limit = MAX_CENTRE_OF_MASS_SHIFT * side / 2.0;
            check_range(name, offset, -limit, limit)?;
        }
        CuboidSize::new(self.size.long, self.size.short)
            .map(|_| ())
            .map_err(|e| SimError::InvalidParameter {
                name: "size",
                message: e.to_string(),
            })?;
        // `CuboidSize::new` orders the sides; fields set by hand (or read from a file) may not.
        if self.size.long < self.size.short {
            return Err(SimError::InvalidParameter {
                name: "size",
                message: format!(
                    "long side {} m shorter than the short side {} m",
                    self.size.long, self.size.short
                ),
            });
        }
        Ok(())
    }
}

/// How an object's physics differs from the world a policy was trained in (robustness
/// tables, domain randomisation): friction and mass multipliers and a centre-of-mass shift;
/// [`PhysicsPerturbation::NONE`] is the training world.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PhysicsPerturbation {
    /// Multiplies the table-cuboid friction coefficient.
    pub mu_table: f64,
    /// Multiplies the fingertip-cuboid friction coefficient.
    pub mu_finger: f64,
    /// Multiplies the mass.
    pub mass: f64,
    /// Shifts the centre of mass along the long axis and across it, as fractions of the
    /// half-sides, each in [-[`MAX_CENTRE_OF_MASS_SHIFT`], [`MAX_CENTRE_OF_MASS_SHIFT`]] (written out only when not
    /// zero).
    #[serde(default, skip_serializing_if = "is_zero_offset")]
    pub com_shift: [f64; 2],
}

impl PhysicsPerturbation {
    /// No change.
    pub const NONE: PhysicsPerturbation = PhysicsPerturbation {
        mu_table: 1.0,
        mu_finger: 1.0,
        mass: 1.0,
        com_shift: [0.0, 0.0],
    };

    /// Whether this changes nothing.
    pub fn is_none(&self) -> bool {
        *self == Self::NONE
    }
}

impl Default for PhysicsPerturbation {
    fn default() -> Self {
        Self::NONE
    }
}

/// Parses a centre-of-mass shift written `ALONG,ACROSS` (fractions of the half-sides, as
/// the command-line flags take it); the range is checked where it is applied.
pub fn parse_com_shift(text: &str) -> Result<[f64; 2], String> {
    let parse = |s: &str| {
        s.trim()
            .parse::<f64>()
            .map_err(|_| format!("{s:?} is not a number"))
    };
    match text.split_once(',') {
        Some((along, across)) => Ok([parse(along)?, parse(across)?]),
        None => Err(format!("expects two numbers ALONG,ACROSS, got {text:?}")),
    }
}

impl CuboidParams {
    /// These parameters with the friction coefficients and the mass multiplied by
    /// `perturbation`'s factors and the centre of mass shifted by its shift (added to any
    /// offset these already have), checked against the supported ranges.
    pub fn perturbed(self, perturbation: &PhysicsPerturbation) -> Result<Self, SimError> {
        for (name, v) in [
            ("mu_table scale", perturbation.mu_table),
            ("mu_finger scale", perturbation.mu_finger),
            ("mass scale", perturbation.mass),
        ] {
            check_range(name, v, 0.01, 100.0)?;
        }
        for shift in perturbation.com_shift {
            check_range(
                "com_shift",
                shift,
                -MAX_CENTRE_OF_MASS_SHIFT,
                MAX_CENTRE_OF_MASS_SHIFT,
            )?;
        }
        let [along, across] = perturbation.com_shift;
        let perturbed = Self {
            mu_table: self.mu_table * perturbation.mu_table,
            mu_finger: self.mu_finger * perturbation.mu_finger,
            mass: self.mass * perturbation.mass,
            com_offset_m: [
                self.com_offset_m[0] + along * self.size.long / 2.0,
                self.com_offset_m[1] + across * self.size.short / 2.0,
            ],
            ..self
        };
        perturbed.validate()?;
        Ok(perturbed)
    }
}

/// How the physics is stepped and when a push counts as finished.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PhysicsParams {
    /// Time step, s (default 1/60: within 0.1 degree of 240 Hz for a 3 cm push).
    pub dt: f64,
    /// Solver iterations per step (default 4).
    pub solver_iterations: usize,
    /// Fingertip speed along a push, m/s (default 0.05: slow enough to be quasi-static).
    pub push_speed: f64,
    /// The cuboid is at rest when its linear speed is below this, m/s (default 1e-3).
    pub settle_linear_speed: f64,
    /// ... and its angular speed below this, rad/s (default 1e-2).
    pub settle_angular_speed: f64,
    /// At most this many steps are spent settling after the fingertip stops (default 120 = 2 s).
    pub max_settle_steps: usize,
}

impl Default for PhysicsParams {
    fn default() -> Self {
        Self {
            dt: 1.0 / 60.0,
            solver_iterations: 4,
            push_speed: 0.05,
            settle_linear_speed: 1e-3,
            settle_angular_speed: 1e-2,
            max_settle_steps: 120,
        }
    }
}

impl PhysicsParams {
    /// Checks every field against its supported range.
    pub fn validate(&self) -> Result<(), SimError> {
        check_range("dt", self.dt, 1e-4, 0.05)?;
        check_range(
            "solver_iterations",
            self.solver_iterations as f64,
            1.0,
            64.0,
        )?;
        check_range("push_speed", self.push_speed, 0.001, 1.0)?;
        check_range("settle_linear_speed", self.settle_linear_speed, 1e-6, 0.1)?;
        check_range("settle_angular_speed", self.settle_angular_speed, 1e-6, 1.0)?;
        check_range(
            "max_settle_steps",
            self.max_settle_steps as f64,
            0.0,
            100_000.0,
        )
    }
}

/// Errors of the pushing world.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SimError {
    /// A parameter is out of range.
    #[error("invalid {name}: {message}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// What is wrong and what is allowed.
        message: String,
    },
    /// The fingertip starts overlapping the cuboid.
    #[error(
        "the fingertip at ({x:.4}, {y:.4}) m overlaps the cuboid: its centre must be at least {min:.3} m (its radius) from the footprint"
    )]
    FingertipInsideCuboid {
        /// Fingertip x, m.
        x: f64,
        /// Fingertip y, m.
        y: f64,
        /// Required clearance, m.
        min: f64,
    },
}

fn check_range(name: &'static str, v: f64, lo: f64, hi: f64) -> Result<(), SimError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(SimError::InvalidParameter {
            name,
            message: format!("{v} is outside the allowed range [{lo}, {hi}]"),
        })
    }
}

/// The planar state of the scene: where the cuboid and the fingertip are.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SceneState {
    /// Cuboid pose.
    pub cuboid: Pose2,
    /// Fingertip centre on the table plane, m.
    pub fingertip: Vec2,
}

/// What one push did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PushOutcome {
    /// Scene after the push (fingertip at the segment's end, cuboid at rest).
    pub after: SceneState,
    /// Length of the fingertip's path, m.
    pub travel: f64,
    /// Whether the fingertip pushed on the cuboid.
    pub contact: bool,
    /// Whether the analytic fast path answered (no stepping).
    pub fast_path: bool,
    /// Physics steps taken (0 on the fast path).
    pub steps: usize,
    /// Whether the cuboid came to rest within the settle bound.
    pub settled: bool,
}

/// The full 3-D resting state of the cuboid, for checks that the planar pose hides.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CuboidRest {
    /// Height of the centre above the table, m.
    pub centre_z: f64,
    /// Angle between the cuboid's up axis and world up, radians.
    pub tilt: f64,
    /// Smallest distance between the fingertip sphere's surface and the cuboid, m
    /// (negative when they interpenetrate).
    pub fingertip_clearance: f64,
}

/// The pushing world for one object: parameters plus the push primitive.
#[derive(Clone)]
pub struct PushWorld {
    cuboid: CuboidParams,
    physics: PhysicsParams,
    /// The object's collision shape, built once.
    collider: SharedShape,
}

impl std::fmt::Debug for PushWorld {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PushWorld")
            .field("cuboid", &self.cuboid)
            .field("physics", &self.physics)
            .finish_non_exhaustive()
    }
}

/// The object's collision shape in its own frame (long axis along x, centre at the origin).
pub(crate) fn object_collider(params: &CuboidParams) -> SharedShape {
    let h = params.size.half_extents();
    match params.shape {
        Shape::Cuboid => SharedShape::cuboid(h.x as f32, h.y as f32, (params.height / 2.0) as f32),
        Shape::Capsule => {
            let r = h.y;
            SharedShape::capsule_x((h.x - r).max(0.0) as f32, r as f32)
        }
        Shape::Ellipsoid => SharedShape::new(crate::spheroid::Spheroid::new(h.x, h.y)),
    }
}

/// Distance beyond contact at which rapier starts generating (speculative) contacts, m.
const PREDICTION_DISTANCE: f64 = 0.002;
/// How far inside the cuboid a push may start, m (covers the solver's resting penetration).
pub const START_PENETRATION_TOLERANCE: f64 = 0.002;
/// Extra clearance required before the fast path may skip the physics, m.
const FAST_PATH_MARGIN: f64 = 0.001;

impl PushWorld {
    /// A world for `cuboid`, stepped as `physics` says.
    pub fn new(cuboid: CuboidParams, physics: PhysicsParams) -> Result<Self, SimError> {
        cuboid.validate()?;
        physics.validate()?;
        Ok(Self {
            collider: object_collider(&cuboid),
            cuboid,
            physics,
        })
    }

    /// The cuboid's parameters.
    pub fn cuboid(&self) -> &CuboidParams {
        &self.cuboid
    }

    /// The physics settings.
    pub fn physics(&self) -> &PhysicsParams {
        &self.physics
    }

    /// The object's footprint at `pose`.
    pub fn footprint(&self, pose: Pose2) -> Footprint {
        self.cuboid.body().at(pose)
    }

    /// Whether the fingertip at `p` is clear of the cuboid at `pose` (touching counts as clear).
    pub fn fingertip_is_clear(&self, pose: Pose2, p: Vec2) -> bool {
        self.footprint(pose).distance_to_point(p) >= FINGERTIP_RADIUS
    }

    /// True when the fingertip swept along `start -> start + displacement` cannot touch the
    /// cuboid, so the physics would leave everything as it is.
    pub fn sweep_misses(&self, scene: &SceneState, displacement: Vec2) -> bool {
        let end = scene.fingertip + displacement;
        let clear = FINGERTIP_RADIUS + PREDICTION_DISTANCE + FAST_PATH_MARGIN;
        let fp = self.footprint(scene.cuboid);
        // Every shape lies within the box of its footprint and height, and the fingertip's
        // centre moves inside that box's height, so the distance to the box's rectangle is a
        // lower bound: a far miss is decided by it in closed form, without the curved shape's
        // iterative distance (the same answer, as the exact distance is at least the bound).
        if !fp.shape.is_cuboid()
            && Footprint::new(fp.pose, fp.size).distance_to_segment(scene.fingertip, end) > clear
        {
            return true;
        }
        fp.distance_to_segment(scene.fingertip, end) > clear
    }

    /// Moves the fingertip along a straight segment and lets the cuboid come to rest.
    ///
    /// Misses take the analytic fast path; everything else is simulated.
    pub fn push(&self, scene: &SceneState, displacement: Vec2) -> Result<PushOutcome, SimError> {
        self.check_start(scene)?;
        if self.sweep_misses(scene, displacement) {
            return Ok(PushOutcome {
                after: SceneState {
                    cuboid: scene.cuboid,
                    fingertip: scene.fingertip + displacement,
                },
                travel: displacement.norm(),
                contact: false,
                fast_path: true,
                steps: 0,
                settled: true,
            });
        }
        Ok(self.simulate(scene, displacement).0)
    }

    /// Like [`PushWorld::push`] but always steps the physics, and also reports the cuboid's
    /// 3-D resting state: the reference the fast path and the tests are checked against.
    pub fn push_simulated(
        &self,
        scene: &SceneState,
        displacement: Vec2,
    ) -> Result<(PushOutcome, CuboidRest), SimError> {
        self.check_start(scene)?;
        Ok(self.simulate(scene, displacement))
    }

    /// The fraction of the segment the fingertip covers before it first comes within
    /// fast-path distance of the cuboid (0 when it starts that close).
    fn approach_fraction(&self, scene: &SceneState, displacement: Vec2) -> f64 {
        let fp = self.footprint(scene.cuboid);
        let near = FINGERTIP_RADIUS + PREDICTION_DISTANCE + FAST_PATH_MARGIN;
        let at = |s: f64| fp.distance_to_point(scene.fingertip + displacement.scale(s));
        if at(0.0) <= near {
            return 0.0;
        }
        // The distance to a convex set is convex along a line: bisect for the first crossing
        // between the start (far) and the segment's closest point (near, or this is a miss).
        let (mut lo, mut hi) = (0.0, 1.0);
        if at(1.0) > near {
            // The closest point lies inside the segment: find it by ternary search.
            let (mut a, mut b) = (0.0, 1.0);
            for _ in 0..60 {
                let (m1, m2) = (a + (b - a) / 3.0, b - (b - a) / 3.0);
                if at(m1) < at(m2) { b = m2 } else { a = m1 }
            }
            hi = (a + b) / 2.0;
            if at(hi) > near {
                return 0.0; // a miss the caller chose to simulate anyway
            }
        }
        for _ in 0..50 {
            let mid = (lo + hi) / 2.0;
            if at(mid) > near { lo = mid } else { hi = mid }
        }
        lo
    }

    fn check_start(&self, scene: &SceneState) -> Result<(), SimError> {
        // A fingertip left resting against the cuboid by the previous push may sit a fraction
        // of a millimetre inside it (the solver's penetration): that is a valid start.
        let min = FINGERTIP_RADIUS - START_PENETRATION_TOLERANCE;
        if self
            .footprint(scene.cuboid)
            .distance_to_point(scene.fingertip)
            < min
        {
            return Err(SimError::FingertipInsideCuboid {
                x: scene.fingertip.x,
                y: scene.fingertip.y,
                min: FINGERTIP_RADIUS,
            });
        }
        Ok(())
    }

    fn simulate(&self, scene: &SceneState, displacement: Vec2) -> (PushOutcome, CuboidRest) {
        let distance = displacement.norm();
        // Until the fingertip comes within prediction distance nothing can happen (the
        // cuboid sleeps), so the physics starts where the swept disc first gets that close.
        let approach = self.approach_fraction(scene, displacement);
        let start = scene.fingertip + displacement.scale(approach);
        let remaining = displacement.scale(1.0 - approach);
        let mut w = Scene::build(
            &self.cuboid,
            &self.collider,
            &self.physics,
            &SceneState {
                cuboid: scene.cuboid,
                fingertip: start,
            },
        );
        let per_step = self.physics.push_speed * self.physics.dt;
        let motion_steps = (remaining.norm() / per_step).ceil() as usize;
        let mut contact = false;
        let mut woke = false;
        let mut steps = 0;
        for k in 1..=motion_steps {
            let s = (k as f64 / motion_steps as f64).min(1.0);
            w.move_fingertip_to(start + remaining.scale(s));
            w.world.step();
            steps += 1;
            contact |= w.fingertip_pushed();
            woke |= w.cuboid_awake();
        }
        let mut settled = false;
        for _ in 0..self.physics.max_settle_steps {
            if w.cuboid_at_rest(&self.physics) {
                settled = true;
                break;
            }
            w.world.step();
            steps += 1;
            contact |= w.fingertip_pushed();
        }
        settled |= w.cuboid_at_rest(&self.physics);
        let end = scene.fingertip + displacement;
        // A cuboid that never woke did not move: report its pose as given rather than its
        // f32 copy inside rapier, so misses agree bit for bit with the fast path.
        let cuboid = if woke {
            w.cuboid_pose(scene.cuboid.theta)
        } else {
            scene.cuboid
        };
        let rest = w.rest_state(&self.cuboid, end);
        (
            PushOutcome {
                after: SceneState {
                    cuboid,
                    fingertip: end,
                },
                travel: distance,
                contact,
                fast_path: false,
                steps,
                settled,
            },
            rest,
        )
    }
}

/// A rapier world holding the table, the cuboid and the fingertip.
pub(crate) struct Scene {
    pub(crate) world: PhysicsWorld,
    pub(crate) cuboid_body: RigidBodyHandle,
    pub(crate) cuboid_collider: ColliderHandle,
    pub(crate) fingertip_body: RigidBodyHandle,
    pub(crate) fingertip_collider: ColliderHandle,
    fingertip_z: f32,
}

/// Half extent of the square table the camera sees, m (physics uses a half-space).
pub(crate) const TABLE_HALF_EXTENT: f32 = 2.0;

/// Quaternion of a yaw about +z, from libm so it is the same on every platform.
pub(crate) fn yaw_rotation(theta: f64) -> Rotation {
    let h = theta / 2.0;
    Rotation::from_xyzw(0.0, 0.0, libm::sin(h) as f32, libm::cos(h) as f32)
}

impl Scene {
    pub(crate) fn build(
        cuboid: &CuboidParams,
        collider: &SharedShape,
        physics: &PhysicsParams,
        s: &SceneState,
    ) -> Self {
        let mut world = PhysicsWorld {
            gravity: Vector::new(0.0, 0.0, -9.81),
            ..PhysicsWorld::default()
        };
        let ip = &mut world.integration_parameters;
        ip.dt = physics.dt as f32;
        ip.num_solver_iterations = physics.solver_iterations;
        ip.friction_model = if !cuboid.shape.is_cuboid() {
            // See the module documentation: the curved shapes' contacts need it.
            FrictionModel::Simplified
        } else {
            FrictionModel::Coulomb
        };
        ip.contact_recycling = false;
        ip.normalized_prediction_distance = PREDICTION_DISTANCE as f32;

        world.insert(
            RigidBodyBuilder::fixed(),
            ColliderBuilder::new(SharedShape::halfspace(Vector::Z))
                .friction(cuboid.mu_table as f32)
                .friction_combine_rule(CoefficientCombineRule::Min)
                .contact_skin(0.0),
        );
        let mut body = RigidBodyBuilder::dynamic()
            .pose(Pose::from_parts(
                Vector::new(
                    s.cuboid.x as f32,
                    s.cuboid.y as f32,
                    (cuboid.body_height() / 2.0) as f32,
                ),
                yaw_rotation(s.cuboid.theta),
            ))
            .sleeping(true);
        if !cuboid.shape.is_cuboid() {
            // Bodies of revolution lying on their side: see the module documentation.
            body = body.enabled_rotations(false, false, true);
        }
        let object = ColliderBuilder::new(collider.clone());
        let object = if is_zero_offset(&cuboid.com_offset_m) {
            object.mass(cuboid.mass as f32)
        } else {
            // The uniform object's inertia, moved to the offset centre of mass (the collider's
            // frame is the body's, so the pose stays the footprint's centre).
            let mut mass = collider.mass_properties(1.0);
            mass.set_mass(cuboid.mass as f32, true);
            mass.local_com = Vector::new(
                cuboid.com_offset_m[0] as f32,
                cuboid.com_offset_m[1] as f32,
                0.0,
            );
            object.mass_properties(mass)
        };
        let (cuboid_body, cuboid_collider) = world.insert(
            body,
            object
                // The pair's friction is the smaller of the two coefficients: the cuboid's
                // is set high so the table and the fingertip each decide their own pair.
                .friction(10.0)
                .friction_combine_rule(CoefficientCombineRule::Min)
                .restitution(0.0)
                .contact_skin(0.0),
        );
        let fingertip_z = (FINGERTIP_RADIUS + FINGERTIP_TABLE_GAP) as f32;
        let (fingertip_body, fingertip_collider) = world.insert(
            RigidBodyBuilder::kinematic_position_based().translation(Vector::new(
                s.fingertip.x as f32,
                s.fingertip.y as f32,
                fingertip_z,
            )),
            ColliderBuilder::ball(FINGERTIP_RADIUS as f32)
                .friction(cuboid.mu_finger as f32)
                .friction_combine_rule(CoefficientCombineRule::Min)
                .contact_skin(0.0),
        );
        // A contact that starts wakes the bodies it touches: let the cuboid-table contact
        // start now, then put the cuboid back to sleep, so only the fingertip can wake it.
        world.detect_collisions(&(), &());
        world.bodies[cuboid_body].sleep();
        Self {
            world,
            cuboid_body,
            cuboid_collider,
            fingertip_body,
            fingertip_collider,
            fingertip_z,
        }
    }

    fn move_fingertip_to(&mut self, p: Vec2) {
        self.world.bodies[self.fingertip_body].set_next_kinematic_translation(Vector::new(
            p.x as f32,
            p.y as f32,
            self.fingertip_z,
        ));
    }

    fn fingertip_pushed(&self) -> bool {
        self.world
            .narrow_phase
            .contact_pair(self.fingertip_collider, self.cuboid_collider)
            .is_some_and(|p| p.total_impulse_magnitude() > 0.0)
    }

    fn cuboid_awake(&self) -> bool {
        !self.world.bodies[self.cuboid_body].is_sleeping()
    }

    fn cuboid_at_rest(&self, physics: &PhysicsParams) -> bool {
        let b = &self.world.bodies[self.cuboid_body];
        b.is_sleeping()
            || (b.linvel().length() < physics.settle_linear_speed as f32
                && b.angvel().length() < physics.settle_angular_speed as f32)
    }

    /// Planar pose of the cuboid, with theta unwrapped to lie within a half turn of `near`.
    fn cuboid_pose(&self, near: f64) -> Pose2 {
        let b = &self.world.bodies[self.cuboid_body];
        let t = b.translation();
        let q = b.rotation();
        let (x, y, z, w) = (q.x as f64, q.y as f64, q.z as f64, q.w as f64);
        let yaw = libm::atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z));
        let two_pi = 2.0 * std::f64::consts::PI;
        let theta = yaw + two_pi * libm::round((near - yaw) / two_pi);
        Pose2::new(t.x as f64, t.y as f64, theta)
    }

    fn rest_state(&self, params: &CuboidParams, fingertip: Vec2) -> CuboidRest {
        let b = &self.world.bodies[self.cuboid_body];
        let up = b.rotation() * Vector::Z;
        let tilt = libm::acos((up.z as f64).clamp(-1.0, 1.0));
        if !params.shape.is_cuboid() {
            // Roll and pitch are locked: the planar pose places the shape exactly.
            let pose = self.cuboid_pose(0.0);
            return CuboidRest {
                centre_z: b.translation().z as f64,
                tilt,
                fingertip_clearance: params.body().at(pose).distance_to_point(fingertip)
                    - FINGERTIP_RADIUS,
            };
        }
        // Exact sphere-box distance in the cuboid's frame.
        let inv = b.rotation().inverse();
        let rel = inv
            * (Vector::new(fingertip.x as f32, fingertip.y as f32, self.fingertip_z)
                - b.translation());
        let he = params.size.half_extents();
        let hz = params.height / 2.0;
        let d = |v: f32, h: f64| ((v as f64).abs() - h).max(0.0);
        let (dx, dy, dz) = (d(rel.x, he.x), d(rel.y, he.y), d(rel.z, hz));
        let outside = (dx * dx + dy * dy + dz * dz).sqrt();
        let inside_depth = if outside == 0.0 {
            // Centre inside the box: negative of the distance to the nearest face.
            -[
                he.x - (rel.x as f64).abs(),
                he.y - (rel.y as f64).abs(),
                hz - (rel.z as f64).abs(),
            ]
            .into_iter()
            .fold(f64::INFINITY, f64::min)
        } else {
            outside
        };
        CuboidRest {
            centre_z: b.translation().z as f64,
            tilt,
            fingertip_clearance: inside_depth - FINGERTIP_RADIUS,
        }
    }
}

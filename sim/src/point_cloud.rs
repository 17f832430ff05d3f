//! From a depth sensor's point cloud to the policy's observation image, by the simulator's
//! pipeline, so that a robot (or the policy server, `pushgen-trainer serve-policy`) can feed
//! the learned policy what the simulator would have rendered.
//!
//! The pipeline, in this order, as [`crate::camera::Renderer::observe`] does it:
//! 1. every point goes from its sensor's optical frame ([`OpticalPose`]: x to the image's
//!    right, y down, z along the optical axis) to the world;
//! 2. it lands on the pixel of the policy's camera (the one it was trained with) whose ray
//!    passes nearest it, by the renderer's own projection; points behind that camera or off
//!    its image are dropped;
//! 3. each pixel keeps its point nearest the camera (a ray sees the first surface it meets);
//! 4. segmentation: a pixel whose point lies at most [`Segmentation::table_margin`] above the
//!    table plane is table, one within the fingertip's radius plus
//!    [`Segmentation::fingertip_margin`] of the fingertip's centre is fingertip; the rest is
//!    the cuboid, stored as x and y relative to the fingertip.
//!
//! The simulator segments by object identity; geometry reproduces that when the margins are
//! above the points' rounding error (about 1e-6 m for f32 points a metre away) and below any
//! cuboid point's height or distance from the fingertip. The defaults (10 µm) are such:
//! a simulated cloud gives the rendered image, the same pixels with values within 1e-5 m
//! (`sim/tests/point_cloud.rs`). A real sensor needs margins above its noise (a Kinect's is
//! a few mm at 1 m), and then loses the cuboid's points that low or that near the fingertip,
//! which the training images had.

use crate::camera::{DepthCamera, Observation, PixelHit};
use crate::geometry::Vec2;
use crate::world::{FINGERTIP_RADIUS, FINGERTIP_TABLE_GAP};
use rapier3d::prelude::Vector;
use serde::{Deserialize, Serialize};

/// Most points one cloud may hold (a 640 x 480 sensor gives 307,200).
pub const MAX_CLOUD_POINTS: usize = 1 << 20;

/// How points are told apart after the nearest-point-per-pixel step, m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Segmentation {
    /// A point at most this high above the table plane (z = 0) is table.
    pub table_margin: f64,
    /// A point within the fingertip's radius plus this of the fingertip's centre is
    /// fingertip.
    pub fingertip_margin: f64,
}

impl Segmentation {
    /// Margins that reproduce the simulator's segmentation from its own (noise-free) points.
    pub const SIMULATOR: Segmentation = Segmentation {
        table_margin: 1e-5,
        fingertip_margin: 1e-5,
    };

    /// Checks that both margins are finite and non-negative and below a cuboid's scale.
    pub fn validate(&self) -> Result<(), PointCloudError> {
        for (name, v) in [
            ("table margin", self.table_margin),
            ("fingertip margin", self.fingertip_margin),
        ] {
            if !(v.is_finite() && (0.0..=0.05).contains(&v)) {
                return Err(PointCloudError::BadSegmentation(format!(
                    "the {name} must be in [0, 0.05] m, not {v}"
                )));
            }
        }
        Ok(())
    }
}

impl Default for Segmentation {
    fn default() -> Self {
        Self::SIMULATOR
    }
}

/// Why a point cloud cannot be made into an image.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PointCloudError {
    /// The flat coordinate list is not whole points.
    #[error("a point cloud is 3 floats a point; {0} floats is not a whole number of points")]
    NotWholePoints(usize),
    /// Too many points.
    #[error("a point cloud holds at most {max} points, not {0}", max = MAX_CLOUD_POINTS)]
    TooManyPoints(usize),
    /// A coordinate is NaN or infinite.
    #[error("point {index} is not finite: {point:?}")]
    NotFinite {
        /// Which point.
        index: usize,
        /// Its coordinates.
        point: [f32; 3],
    },
    /// The sensor pose cannot define an optical frame.
    #[error("sensor pose: {0}")]
    BadPose(String),
    /// The segmentation margins are out of range.
    #[error("segmentation: {0}")]
    BadSegmentation(String),
    /// The fingertip position is not finite.
    #[error("the fingertip position {0:?} is not finite")]
    BadFingertip(Vec2),
}

/// A sensor's optical frame in the world: its centre and its right, down and forward axes,
/// in f64.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OpticalPose {
    eye: [f64; 3],
    right: [f64; 3],
    down: [f64; 3],
    forward: [f64; 3],
}

impl OpticalPose {
    /// The optical frame of a sensor at `eye` looking at `target`, with the image's right
    /// `forward x +z` as the simulator's camera has it.
    pub fn look_at(eye: [f64; 3], target: [f64; 3]) -> Result<Self, PointCloudError> {
        if !eye.iter().chain(&target).all(|v| v.is_finite()) {
            return Err(PointCloudError::BadPose(format!(
                "eye {eye:?} and target {target:?} must be finite"
            )));
        }
        let forward = normalise(sub(target, eye)).ok_or_else(|| {
            PointCloudError::BadPose(format!("eye and target are the same point {eye:?}"))
        })?;
        let right = normalise(cross(forward, [0.0, 0.0, 1.0])).ok_or_else(|| {
            PointCloudError::BadPose(
                "the sensor looks straight up or down, so its image's right is undefined".into(),
            )
        })?;
        let up = cross(right, forward);
        Ok(Self {
            eye,
            right,
            down: [-up[0], -up[1], -up[2]],
            forward,
        })
    }

    /// The optical frame of a camera's pose.
    pub fn of_camera(camera: &DepthCamera) -> Result<Self, PointCloudError> {
        Self::look_at(camera.eye, camera.target)
    }

    /// A world point in this optical frame.
    pub fn to_optical(&self, world: [f64; 3]) -> [f64; 3] {
        let rel = sub(world, self.eye);
        [
            dot(rel, self.right),
            dot(rel, self.down),
            dot(rel, self.forward),
        ]
    }

    /// An optical-frame point in the world.
    pub fn to_world(&self, optical: [f64; 3]) -> [f64; 3] {
        let mut p = self.eye;
        for (axis, k) in [(self.right, optical[0]), (self.down, optical[1])]
            .into_iter()
            .chain([(self.forward, optical[2])])
        {
            for i in 0..3 {
                p[i] += axis[i] * k;
            }
        }
        p
    }
}

/// The rendered pixels' points as a sensor at `pose` reports them: a flat x, y, z list in its
/// optical frame, in pixel order.
pub fn optical_point_cloud(pose: &OpticalPose, hits: &[PixelHit]) -> Vec<f32> {
    hits.iter()
        .flat_map(|h| {
            let p = [h.point[0] as f64, h.point[1] as f64, h.point[2] as f64];
            pose.to_optical(p).map(|v| v as f32)
        })
        .collect()
}

/// How a cloud's points were sorted by [`CloudImager::image`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct CloudCounts {
    /// Points received.
    pub points: usize,
    /// Behind the camera or off its image.
    pub outside_image: usize,
    /// Hidden behind a nearer point of the same pixel.
    pub occluded: usize,
    /// Nearest in their pixel, removed as table.
    pub table: usize,
    /// Nearest in their pixel, removed as fingertip.
    pub fingertip: usize,
    /// Nearest in their pixel and kept: the image's set pixels.
    pub cuboid: usize,
}

/// Builds observation images from point clouds for one camera (the policy's) and one
/// segmentation. Holds its z-buffer, so one imager per thread allocates once.
pub struct CloudImager {
    camera: DepthCamera,
    camera_pose: OpticalPose,
    segmentation: Segmentation,
    nearest: Vec<(f64, [f64; 3])>,
}

impl CloudImager {
    /// An imager for the images of `camera`.
    pub fn new(camera: DepthCamera, segmentation: Segmentation) -> Result<Self, PointCloudError> {
        segmentation.validate()?;
        Ok(Self {
            camera_pose: OpticalPose::of_camera(&camera)?,
            camera,
            segmentation,
            nearest: Vec::new(),
        })
    }

    /// The camera the images are built for.
    pub fn camera(&self) -> &DepthCamera {
        &self.camera
    }

    /// The optical frame of that camera (the sensor pose to assume when none is given).
    pub fn camera_pose(&self) -> &OpticalPose {
        &self.camera_pose
    }

    /// The segmentation margins.
    pub fn segmentation(&self) -> &Segmentation {
        &self.segmentation
    }

    /// The observation of `xyz` (3 floats a point, optical frame of `sensor`) with the
    /// fingertip's centre at `fingertip` on the table.
    pub fn image(
        &mut self,
        xyz: &[f32],
        sensor: &OpticalPose,
        fingertip: Vec2,
    ) -> Result<(Observation, CloudCounts), PointCloudError> {
        if !xyz.len().is_multiple_of(3) {
            return Err(PointCloudError::NotWholePoints(xyz.len()));
        }
        let n = xyz.len() / 3;
        if n > MAX_CLOUD_POINTS {
            return Err(PointCloudError::TooManyPoints(n));
        }
        if !(fingertip.x.is_finite() && fingertip.y.is_finite()) {
            return Err(PointCloudError::BadFingertip(fingertip));
        }
        let (w, h) = (self.camera.width, self.camera.height);
        let frame = self.camera.frame();
        self.nearest.clear();
        self.nearest.resize(w * h, (f64::INFINITY, [0.0; 3]));
        let mut counts = CloudCounts {
            points: n,
            ..CloudCounts::default()
        };
        let mut kept = 0usize;
        for (index, q) in xyz.chunks_exact(3).enumerate() {
            let point = [q[0], q[1], q[2]];
            if !point.iter().all(|v| v.is_finite()) {
                return Err(PointCloudError::NotFinite { index, point });
            }
            let p = sensor.to_world(point.map(|v| v as f64));
            let depth = dot(sub(p, self.camera_pose.eye), self.camera_pose.forward);
            let projected = frame.project(Vector::new(p[0] as f32, p[1] as f32, p[2] as f32));
            let Some((row, col)) = projected.filter(|_| depth > 0.0) else {
                counts.outside_image += 1;
                continue;
            };
            let (row, col) = (row.round(), col.round());
            if !(0.0..h as f32).contains(&row) || !(0.0..w as f32).contains(&col) {
                counts.outside_image += 1;
                continue;
            }
            let slot = &mut self.nearest[row as usize * w + col as usize];
            if slot.0.is_infinite() {
                kept += 1;
            }
            if depth < slot.0 {
                *slot = (depth, p);
            }
        }
        counts.occluded = n - counts.outside_image - kept;

        let tip = [
            fingertip.x,
            fingertip.y,
            FINGERTIP_RADIUS + FINGERTIP_TABLE_GAP,
        ];
        let tip_reach = FINGERTIP_RADIUS + self.segmentation.fingertip_margin;
        let mut obs = Observation::empty(w, h);
        for (i, &(depth, p)) in self.nearest.iter().enumerate() {
            if depth.is_infinite() {
                continue;
            }
            if p[2] <= self.segmentation.table_margin {
                counts.table += 1;
            } else if norm(sub(p, tip)) <= tip_reach {
                counts.fingertip += 1;
            } else {
                counts.cuboid += 1;
                obs.data[i] = (p[0] - fingertip.x) as f32;
                obs.data[w * h + i] = (p[1] - fingertip.y) as f32;
            }
        }
        Ok((obs, counts))
    }
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

fn normalise(a: [f64; 3]) -> Option<[f64; 3]> {
    let n = norm(a);
    (n > 1e-9).then(|| [a[0] / n, a[1] / n, a[2] / n])
}

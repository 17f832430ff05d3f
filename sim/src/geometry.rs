//! Planar geometry of the tabletop: cuboid poses, orientation conventions, the goal region,
//! and exact point/segment distances to a cuboid's footprint.
//!
//! Frame: the table top is the plane z = 0; +x points to the robot's right, +y away from the
//! robot ("forward"), +z up. All lengths in metres, angles in radians unless a name says `_deg`.
//! Transcendental functions go through `libm` so results are bit-identical on every platform.

use serde::{Deserialize, Serialize};
use std::fmt;

/// A 2-D vector or point on the table plane (metres).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Vec2 {
    /// x coordinate (to the robot's right).
    pub x: f64,
    /// y coordinate (away from the robot).
    pub y: f64,
}

impl Vec2 {
    /// Builds a vector from its components.
    pub const fn new(x: f64, y: f64) -> Self {
        Self { x, y }
    }
    /// Dot product.
    pub fn dot(self, o: Self) -> f64 {
        self.x * o.x + self.y * o.y
    }
    /// z component of the 3-D cross product.
    pub fn cross(self, o: Self) -> f64 {
        self.x * o.y - self.y * o.x
    }
    /// Euclidean length.
    pub fn norm(self) -> f64 {
        self.dot(self).sqrt()
    }
    /// Scales by `k`.
    pub fn scale(self, k: f64) -> Self {
        Self::new(self.x * k, self.y * k)
    }
    /// Unit vector in the same direction, or zero for the zero vector.
    pub fn normalized(self) -> Self {
        let n = self.norm();
        if n > 0.0 { self.scale(1.0 / n) } else { self }
    }
    /// Rotates by `angle` radians counter-clockwise (seen from above).
    pub fn rotated(self, angle: f64) -> Self {
        let (s, c) = (libm::sin(angle), libm::cos(angle));
        Self::new(c * self.x - s * self.y, s * self.x + c * self.y)
    }
    /// Distance between two points.
    pub fn distance(self, o: Self) -> f64 {
        (self - o).norm()
    }
}

impl std::ops::Add for Vec2 {
    type Output = Self;
    fn add(self, o: Self) -> Self {
        Self::new(self.x + o.x, self.y + o.y)
    }
}
impl std::ops::Sub for Vec2 {
    type Output = Self;
    fn sub(self, o: Self) -> Self {
        Self::new(self.x - o.x, self.y - o.y)
    }
}
impl std::ops::Neg for Vec2 {
    type Output = Self;
    fn neg(self) -> Self {
        Self::new(-self.x, -self.y)
    }
}

/// The footprint of a cuboid on the table: its long and short side (metres).
///
/// The paper writes sizes as (L, W) in cm with L the short side, e.g. (6, 14); [`CuboidSize::parse_cm`]
/// accepts either order and [`fmt::Display`] writes the paper's order ("6x14").
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CuboidSize {
    /// Length of the long side, m.
    pub long: f64,
    /// Length of the short side, m.
    pub short: f64,
}

/// Smallest footprint side accepted, m.
pub const MIN_SIDE_M: f64 = 0.03;
/// Largest footprint side accepted, m.
pub const MAX_SIDE_M: f64 = 0.30;

/// Errors from building or parsing scene geometry.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GeometryError {
    /// A footprint side lies outside the supported range.
    #[error("cuboid side {side_cm} cm is outside the supported range 3..=30 cm")]
    SideOutOfRange {
        /// The offending side, cm.
        side_cm: f64,
    },
    /// A size string did not look like `AxB`.
    #[error("cannot read cuboid size {text:?}: expected two sides in cm like 6x14")]
    BadSizeText {
        /// What was given.
        text: String,
    },
}

impl CuboidSize {
    /// A footprint from two sides in metres, in either order.
    pub fn new(a: f64, b: f64) -> Result<Self, GeometryError> {
        for side in [a, b] {
            // Tolerate the rounding of cm -> m conversions at the range ends.
            if !(side.is_finite() && (MIN_SIDE_M - 1e-9..=MAX_SIDE_M + 1e-9).contains(&side)) {
                return Err(GeometryError::SideOutOfRange {
                    side_cm: side * 100.0,
                });
            }
        }
        Ok(Self {
            long: a.max(b),
            short: a.min(b),
        })
    }

    /// A footprint from two sides in cm, in either order.
    pub fn from_cm(a_cm: f64, b_cm: f64) -> Result<Self, GeometryError> {
        Self::new(a_cm / 100.0, b_cm / 100.0)
    }

    /// Parses `"6x14"` (cm).
    pub fn parse_cm(text: &str) -> Result<Self, GeometryError> {
        let bad = || GeometryError::BadSizeText {
            text: text.to_string(),
        };
        let (a, b) = text.trim().split_once(['x', 'X']).ok_or_else(bad)?;
        let a: f64 = a.trim().parse().map_err(|_| bad())?;
        let b: f64 = b.trim().parse().map_err(|_| bad())?;
        Self::from_cm(a, b)
    }

    /// Half extents along the cuboid's own (long, short) axes.
    pub fn half_extents(&self) -> Vec2 {
        Vec2::new(self.long / 2.0, self.short / 2.0)
    }

    /// Sides in cm, paper order (short, long).
    pub fn cm(&self) -> (f64, f64) {
        (self.short * 100.0, self.long * 100.0)
    }
}

impl fmt::Display for CuboidSize {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (s, l) = self.cm();
        write!(f, "{}x{}", trim_float(s), trim_float(l))
    }
}

fn trim_float(v: f64) -> String {
    let s = format!("{:.2}", v);
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// Pose of a cuboid on the table: centre position and yaw of its long axis from +x.
///
/// `theta` is kept continuous (it may leave [0, pi)); [`Pose2::ori_deg`] gives the
/// orientation modulo the cuboid's half-turn symmetry.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Pose2 {
    /// Centre x, m.
    pub x: f64,
    /// Centre y, m.
    pub y: f64,
    /// Yaw of the long axis from +x, radians, counter-clockwise seen from above.
    pub theta: f64,
}

impl Pose2 {
    /// Builds a pose.
    pub const fn new(x: f64, y: f64, theta: f64) -> Self {
        Self { x, y, theta }
    }
    /// A pose with its orientation given in degrees.
    pub fn from_deg(x: f64, y: f64, ori_deg: f64) -> Self {
        Self::new(x, y, ori_deg.to_radians())
    }
    /// Centre as a point.
    pub fn centre(&self) -> Vec2 {
        Vec2::new(self.x, self.y)
    }
    /// Orientation of the long axis in [0, 180) degrees.
    pub fn ori_deg(&self) -> f64 {
        normalize_ori_deg(self.theta.to_degrees())
    }
    /// A world point expressed in the cuboid's frame (x along the long axis).
    pub fn to_local(&self, p: Vec2) -> Vec2 {
        (p - self.centre()).rotated(-self.theta)
    }
    /// A cuboid-frame point expressed in world coordinates.
    pub fn to_world(&self, p: Vec2) -> Vec2 {
        p.rotated(self.theta) + self.centre()
    }
}

/// Maps any angle in degrees into [0, 180).
pub fn normalize_ori_deg(deg: f64) -> f64 {
    let r = deg.rem_euclid(180.0);
    // rem_euclid can round up to exactly 180 for tiny negative inputs.
    if r >= 180.0 { 0.0 } else { r }
}

/// Lower bound (exclusive) of the goal region, degrees.
pub const GOAL_MIN_DEG: f64 = 75.0;
/// Upper bound (exclusive) of the goal region, degrees.
pub const GOAL_MAX_DEG: f64 = 105.0;

/// True when the narrow side faces the robot: ori in (75, 105) degrees, which with the
/// half-turn symmetry is the paper's (75, 105) U (255, 285).
pub fn in_goal_region(ori_deg: f64) -> bool {
    let o = normalize_ori_deg(ori_deg);
    o > GOAL_MIN_DEG && o < GOAL_MAX_DEG
}

/// The four sides of a cuboid's footprint, named in its own frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Side {
    /// The long side at local +y.
    LongPlus,
    /// The long side at local -y.
    LongMinus,
    /// The short side at local +x.
    ShortPlus,
    /// The short side at local -x.
    ShortMinus,
}

impl Side {
    /// All four sides.
    pub const ALL: [Side; 4] = [
        Side::LongPlus,
        Side::LongMinus,
        Side::ShortPlus,
        Side::ShortMinus,
    ];
    /// Outward normal in the cuboid frame.
    pub fn local_normal(self) -> Vec2 {
        match self {
            Side::LongPlus => Vec2::new(0.0, 1.0),
            Side::LongMinus => Vec2::new(0.0, -1.0),
            Side::ShortPlus => Vec2::new(1.0, 0.0),
            Side::ShortMinus => Vec2::new(-1.0, 0.0),
        }
    }
}

/// A cuboid footprint placed on the table: the rectangle every planar query works on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Footprint {
    /// Pose of the centre and long axis.
    pub pose: Pose2,
    /// Side lengths.
    pub size: CuboidSize,
}

impl Footprint {
    /// Places `size` at `pose`.
    pub fn new(pose: Pose2, size: CuboidSize) -> Self {
        Self { pose, size }
    }

    /// Corners in world coordinates, counter-clockwise, starting at local (+x, +y).
    pub fn corners(&self) -> [Vec2; 4] {
        let h = self.size.half_extents();
        [
            Vec2::new(h.x, h.y),
            Vec2::new(-h.x, h.y),
            Vec2::new(-h.x, -h.y),
            Vec2::new(h.x, -h.y),
        ]
        .map(|c| self.pose.to_world(c))
    }

    /// Distance from a point to the rectangle (0 inside).
    pub fn distance_to_point(&self, p: Vec2) -> f64 {
        let l = self.pose.to_local(p);
        let h = self.size.half_extents();
        let dx = (l.x.abs() - h.x).max(0.0);
        let dy = (l.y.abs() - h.y).max(0.0);
        (dx * dx + dy * dy).sqrt()
    }

    /// The closest point of the rectangle to `p` (p itself when inside).
    pub fn closest_point(&self, p: Vec2) -> Vec2 {
        let l = self.pose.to_local(p);
        let h = self.size.half_extents();
        self.pose
            .to_world(Vec2::new(l.x.clamp(-h.x, h.x), l.y.clamp(-h.y, h.y)))
    }

    /// True when the point lies inside the rectangle or on its boundary.
    pub fn contains(&self, p: Vec2) -> bool {
        let l = self.pose.to_local(p);
        let h = self.size.half_extents();
        l.x.abs() <= h.x && l.y.abs() <= h.y
    }

    /// Smallest distance between the segment `a -> b` and the rectangle (0 if they meet).
    pub fn distance_to_segment(&self, a: Vec2, b: Vec2) -> f64 {
        let (la, lb) = (self.pose.to_local(a), self.pose.to_local(b));
        let h = self.size.half_extents();
        let local = [
            Vec2::new(h.x, h.y),
            Vec2::new(-h.x, h.y),
            Vec2::new(-h.x, -h.y),
            Vec2::new(h.x, -h.y),
        ];
        if segment_crosses_box(la, lb, h) {
            return 0.0;
        }
        let rect = Footprint::new(Pose2::default(), self.size);
        // Disjoint convex sets: the minimum is attained at an endpoint of one of them.
        let mut best = rect.distance_to_point(la).min(rect.distance_to_point(lb));
        for c in local {
            best = best.min(point_segment_distance(c, la, lb));
        }
        best
    }

    /// The side (as a segment) nearest to `p`. Ties go to the first in [`Side::ALL`].
    pub fn nearest_side(&self, p: Vec2) -> Side {
        let l = self.pose.to_local(p);
        let h = self.size.half_extents();
        let mut best = (f64::INFINITY, Side::LongPlus);
        for side in Side::ALL {
            let (offset, half_len, along) = match side {
                Side::LongPlus => (l.y - h.y, h.x, l.x),
                Side::LongMinus => (-l.y - h.y, h.x, l.x),
                Side::ShortPlus => (l.x - h.x, h.y, l.y),
                Side::ShortMinus => (-l.x - h.x, h.y, l.y),
            };
            // Distance to the side as a segment, so a point beyond a corner picks correctly.
            let beyond = (along.abs() - half_len).max(0.0);
            let d = (offset * offset + beyond * beyond).sqrt();
            if d < best.0 {
                best = (d, side);
            }
        }
        best.1
    }

    /// Outward normal of `side` in world coordinates.
    pub fn world_normal(&self, side: Side) -> Vec2 {
        side.local_normal().rotated(self.pose.theta)
    }
}

/// Distance from point `p` to segment `a -> b`.
pub fn point_segment_distance(p: Vec2, a: Vec2, b: Vec2) -> f64 {
    let ab = b - a;
    let len2 = ab.dot(ab);
    let t = if len2 > 0.0 {
        ((p - a).dot(ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    p.distance(a + ab.scale(t))
}

/// Liang-Barsky clip of the segment against the axis-aligned box [-h, h].
fn segment_crosses_box(a: Vec2, b: Vec2, h: Vec2) -> bool {
    let d = b - a;
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-d.x, a.x + h.x),
        (d.x, h.x - a.x),
        (-d.y, a.y + h.y),
        (d.y, h.y - a.y),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return false;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
            if t0 > t1 {
                return false;
            }
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fp() -> Footprint {
        Footprint::new(Pose2::default(), CuboidSize::from_cm(6.0, 14.0).unwrap())
    }

    #[test]
    fn orientation_wraps_half_turn() {
        assert_eq!(normalize_ori_deg(190.0), 10.0);
        assert_eq!(normalize_ori_deg(-10.0), 170.0);
        assert!(in_goal_region(265.0));
        assert!(!in_goal_region(75.0));
        assert!(!in_goal_region(105.0));
    }

    #[test]
    fn size_parsing_accepts_either_order_and_rejects_out_of_range() {
        let s = CuboidSize::parse_cm("14x6").unwrap();
        assert_eq!(s.to_string(), "6x14");
        assert!(matches!(
            CuboidSize::parse_cm("2x14"),
            Err(GeometryError::SideOutOfRange { .. })
        ));
        assert!(matches!(
            CuboidSize::parse_cm("6-14"),
            Err(GeometryError::BadSizeText { .. })
        ));
    }

    #[test]
    fn segment_distance_matches_brute_force() {
        let f = Footprint::new(
            Pose2::from_deg(0.01, -0.02, 33.0),
            CuboidSize::from_cm(6.0, 14.0).unwrap(),
        );
        let a = Vec2::new(-0.2, -0.15);
        for (bx, by) in [(0.2, -0.12), (0.0, 0.3), (-0.2, 0.2), (-0.19, -0.149)] {
            let b = Vec2::new(bx, by);
            let brute = (0..=20000)
                .map(|i| f.distance_to_point(a + (b - a).scale(i as f64 / 20000.0)))
                .fold(f64::INFINITY, f64::min);
            let exact = f.distance_to_segment(a, b);
            assert!((exact - brute).abs() < 2e-5, "{exact} vs {brute}");
        }
    }

    #[test]
    fn nearest_side_of_points_around_the_cuboid() {
        let f = fp();
        assert_eq!(f.nearest_side(Vec2::new(0.0, -0.1)), Side::LongMinus);
        assert_eq!(f.nearest_side(Vec2::new(0.0, 0.1)), Side::LongPlus);
        assert_eq!(f.nearest_side(Vec2::new(0.2, 0.0)), Side::ShortPlus);
        assert_eq!(f.nearest_side(Vec2::new(-0.2, 0.01)), Side::ShortMinus);
    }
}

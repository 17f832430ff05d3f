//! Planar geometry of the tabletop: cuboid poses, footprints and exact point/segment distances
//! to them. The shared vocabulary (`Vec2`, `CuboidSize`, the orientation convention and the goal
//! region) is `pushgen_core::geometry`, re-exported here.
//!
//! Frame: the table top is the plane z = 0; +x points to the robot's right, +y away from the
//! robot ("forward"), +z up. All lengths in metres, angles in radians unless a name says `_deg`.
//! Transcendental functions go through `libm` so results are bit-identical on every platform.

pub use pushgen_core::geometry::{
    CuboidSize, GOAL_MAX_DEG, GOAL_MIN_DEG, GeometryError, MAX_SIDE_M, MIN_SIDE_M, Vec2,
    in_goal_region, normalize_ori_deg,
};
use serde::{Deserialize, Serialize};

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

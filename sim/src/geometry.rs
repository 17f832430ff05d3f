//! Planar geometry of the tabletop: object poses, footprints and exact point/segment distances
//! to them. The shared vocabulary (`Vec2`, `CuboidSize`, `Shape`, the orientation convention and
//! the goal region) is `pushgen_core::geometry`, re-exported here.
//!
//! Every distance here is the one the fingertip meets: from the fingertip sphere's centre, which
//! moves in the plane z = [`FINGERTIP_CENTRE_HEIGHT`], to the object's surface in 3-D. For the
//! cuboid, whose walls are vertical, that is the planar distance to its rectangle. For the
//! ellipsoid and the capsule, whose sides curve in under the fingertip, it is the exact 3-D
//! distance (point to spheroid by Eberly's robust bisection, point to capsule in closed form),
//! so "the fingertip is clear" means the same thing for every shape.
//!
//! Frame: the table top is the plane z = 0; +x points to the robot's right, +y away from the
//! robot ("forward"), +z up. All lengths in metres, angles in radians unless a name says `_deg`.
//! Transcendental functions go through `libm` so results are bit-identical on every platform.

pub use pushgen_core::geometry::{
    CuboidSize, GOAL_MAX_DEG, GOAL_MIN_DEG, GeometryError, MAX_SIDE_M, MIN_SIDE_M, Shape, Vec2,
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

/// Height of the fingertip sphere's centre above the table, m.
pub const FINGERTIP_CENTRE_HEIGHT: f64 =
    crate::world::FINGERTIP_RADIUS + crate::world::FINGERTIP_TABLE_GAP;

/// Points of a curved shape's outline in [`Footprint::outline`].
const OUTLINE_POINTS: usize = 48;

/// What is pushed: a shape and the `long x short` rectangle it fills.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Body {
    /// The shape.
    pub shape: Shape,
    /// Its footprint's extent (the shape fills this rectangle).
    pub size: CuboidSize,
}

impl Body {
    /// The paper's cuboid of `size`.
    pub fn cuboid(size: CuboidSize) -> Self {
        Self::new(Shape::Cuboid, size)
    }

    /// A body of `shape` filling `size`.
    pub fn new(shape: Shape, size: CuboidSize) -> Self {
        Self { shape, size }
    }

    /// The body placed at `pose`.
    pub fn at(&self, pose: Pose2) -> Footprint {
        Footprint {
            pose,
            size: self.size,
            shape: self.shape,
        }
    }

    /// Its height above the table, m: `cuboid_height` for the cuboid, the short side for the
    /// shapes that lie on their side.
    pub fn height(&self, cuboid_height: f64) -> f64 {
        match self.shape {
            Shape::Cuboid => cuboid_height,
            Shape::Ellipsoid | Shape::Capsule => self.size.short,
        }
    }
}

impl From<CuboidSize> for Body {
    /// A bare size is the paper's cuboid.
    fn from(size: CuboidSize) -> Self {
        Body::cuboid(size)
    }
}

impl std::fmt::Display for Body {
    /// `6x14` for the cuboid (as sizes have always been written), `ellipsoid 6x14` otherwise.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.shape {
            Shape::Cuboid => write!(f, "{}", self.size),
            shape => write!(f, "{shape} {}", self.size),
        }
    }
}

/// An object placed on the table: the footprint every planar query works on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Footprint {
    /// Pose of the centre and long axis.
    pub pose: Pose2,
    /// Extent along and across the long axis.
    pub size: CuboidSize,
    /// The object's shape.
    pub shape: Shape,
}

impl Footprint {
    /// Places a cuboid of `size` at `pose`.
    pub fn new(pose: Pose2, size: CuboidSize) -> Self {
        Body::cuboid(size).at(pose)
    }

    /// The shape and size placed here.
    pub fn body(&self) -> Body {
        Body::new(self.shape, self.size)
    }

    /// Corners of the `long x short` rectangle in world coordinates, counter-clockwise,
    /// starting at local (+x, +y): the cuboid itself, and the box every shape fits in.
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

    /// The outline of the object seen from above, counter-clockwise in world coordinates: the
    /// cuboid's four corners, or a curved shape's widest section sampled at 48 points.
    pub fn outline(&self) -> Vec<Vec2> {
        let h = self.size.half_extents();
        let local = |t: f64| -> Vec2 {
            let (c, s) = (libm::cos(t), libm::sin(t));
            match self.shape {
                Shape::Cuboid => unreachable!("the cuboid's outline is its corners"),
                Shape::Ellipsoid => Vec2::new(h.x * c, h.y * s),
                // The stadium: the two half circles' centres are a radius in from the ends.
                Shape::Capsule => Vec2::new((h.x - h.y) * c.signum() + h.y * c, h.y * s),
            }
        };
        match self.shape {
            Shape::Cuboid => self.corners().to_vec(),
            _ => (0..OUTLINE_POINTS)
                .map(|i| {
                    let t = 2.0 * std::f64::consts::PI * i as f64 / OUTLINE_POINTS as f64;
                    self.pose.to_world(local(t))
                })
                .collect(),
        }
    }

    /// Distance from the fingertip's centre at `p` to the object's surface (0 inside).
    pub fn distance_to_point(&self, p: Vec2) -> f64 {
        let l = self.pose.to_local(p);
        match self.shape {
            Shape::Cuboid => {
                let h = self.size.half_extents();
                let dx = (l.x.abs() - h.x).max(0.0);
                let dy = (l.y.abs() - h.y).max(0.0);
                (dx * dx + dy * dy).sqrt()
            }
            Shape::Capsule => {
                let (s, r) = capsule_axes(self.size);
                let along = (l.x.abs() - s).max(0.0);
                capsule_distance((along * along + l.y * l.y).sqrt(), r)
            }
            Shape::Ellipsoid => spheroid_query(self.size, l).distance,
        }
    }

    /// The point of the object nearest the fingertip's centre at `p`, seen from above (the
    /// planar position of the nearest surface point; p itself when inside).
    pub fn closest_point(&self, p: Vec2) -> Vec2 {
        let l = self.pose.to_local(p);
        let local = match self.shape {
            Shape::Cuboid => {
                let h = self.size.half_extents();
                Vec2::new(l.x.clamp(-h.x, h.x), l.y.clamp(-h.y, h.y))
            }
            Shape::Capsule => {
                let (s, r) = capsule_axes(self.size);
                let axis = Vec2::new(l.x.clamp(-s, s), 0.0);
                let dz = FINGERTIP_CENTRE_HEIGHT - r;
                let off = l - axis;
                let reach = (off.dot(off) + dz * dz).sqrt();
                if reach <= r {
                    return p;
                }
                axis + off.scale(r / reach)
            }
            Shape::Ellipsoid => {
                let q = spheroid_query(self.size, l);
                if q.distance == 0.0 {
                    return p;
                }
                q.closest
            }
        };
        self.pose.to_world(local)
    }

    /// True when the fingertip's centre at `p` lies inside the object or on its surface.
    pub fn contains(&self, p: Vec2) -> bool {
        self.distance_to_point(p) == 0.0
    }

    /// Smallest distance between the fingertip's centre moving along `a -> b` and the object
    /// (0 if they meet).
    pub fn distance_to_segment(&self, a: Vec2, b: Vec2) -> f64 {
        let (la, lb) = (self.pose.to_local(a), self.pose.to_local(b));
        match self.shape {
            Shape::Cuboid => {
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
            Shape::Capsule => {
                let (s, r) = capsule_axes(self.size);
                let planar =
                    segment_segment_distance(la, lb, Vec2::new(-s, 0.0), Vec2::new(s, 0.0));
                capsule_distance(planar, r)
            }
            Shape::Ellipsoid => {
                // The distance to a convex body is convex along a line: golden-section search
                // for its minimum, then the endpoints for a minimum at either end.
                let at = |t: f64| spheroid_query(self.size, la + (lb - la).scale(t)).distance;
                let g = (5f64.sqrt() - 1.0) / 2.0;
                let (mut lo, mut hi) = (0.0f64, 1.0f64);
                let (mut x1, mut x2) = (hi - g * (hi - lo), lo + g * (hi - lo));
                let (mut f1, mut f2) = (at(x1), at(x2));
                for _ in 0..80 {
                    if f1 == 0.0 || f2 == 0.0 {
                        return 0.0;
                    }
                    if f1 < f2 {
                        hi = x2;
                        (x2, f2) = (x1, f1);
                        x1 = hi - g * (hi - lo);
                        f1 = at(x1);
                    } else {
                        lo = x1;
                        (x1, f1) = (x2, f2);
                        x2 = lo + g * (hi - lo);
                        f2 = at(x2);
                    }
                }
                f1.min(f2).min(at(0.0)).min(at(1.0))
            }
        }
    }

    /// The side (as a segment) nearest to `p`. Ties go to the first in [`Side::ALL`]. This is
    /// the cuboid's rectangle: other shapes have no sides, see [`Footprint::push_normal`].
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

    /// Outward normal of the rectangle's `side` in world coordinates.
    pub fn world_normal(&self, side: Side) -> Vec2 {
        side.local_normal().rotated(self.pose.theta)
    }

    /// The outward horizontal normal of the surface nearest the fingertip at `p`, in world
    /// coordinates: for the cuboid the normal of its nearest side; for a curved shape the
    /// horizontal direction from the nearest surface point to the fingertip's centre (the
    /// surface normal there, seen from above). A perpendicular push goes against it.
    pub fn push_normal(&self, p: Vec2) -> Vec2 {
        if self.shape == Shape::Cuboid {
            return self.world_normal(self.nearest_side(p));
        }
        let away = p - self.closest_point(p);
        if away.norm() > 1e-12 {
            return away.normalized();
        }
        // Inside (or on) the surface: the normal of the widest section, from the local
        // gradient of its implicit equation.
        let l = self.pose.to_local(p);
        let h = self.size.half_extents();
        let local = match self.shape {
            Shape::Capsule => {
                let (s, _) = capsule_axes(self.size);
                Vec2::new(l.x - l.x.clamp(-s, s), l.y)
            }
            _ => Vec2::new(l.x / (h.x * h.x), l.y / (h.y * h.y)),
        };
        let n = local.rotated(self.pose.theta).normalized();
        if n == Vec2::default() {
            Vec2::new(0.0, -1.0)
        } else {
            n
        }
    }

    /// How far the outline reaches along the local unit direction `n` (its support function):
    /// every point of the object seen from above lies within `n . x <= support(n)`.
    pub(crate) fn local_support(&self, n: Vec2) -> f64 {
        let h = self.size.half_extents();
        match self.shape {
            Shape::Cuboid => h.x * n.x.abs() + h.y * n.y.abs(),
            Shape::Ellipsoid => (h.x * h.x * n.x * n.x + h.y * h.y * n.y * n.y).sqrt(),
            Shape::Capsule => (h.x - h.y) * n.x.abs() + h.y,
        }
    }
}

/// A capsule's half axis (between its end spheres' centres) and radius.
fn capsule_axes(size: CuboidSize) -> (f64, f64) {
    let r = size.short / 2.0;
    ((size.long / 2.0 - r).max(0.0), r)
}

/// Distance from the fingertip's centre to a capsule of radius `r`, given the planar
/// distance from the centre to the capsule's axis (the axis lies `r` above the table).
fn capsule_distance(planar: f64, r: f64) -> f64 {
    let dz = FINGERTIP_CENTRE_HEIGHT - r;
    ((planar * planar + dz * dz).sqrt() - r).max(0.0)
}

/// The fingertip's centre against a spheroid lying on the table.
struct SpheroidQuery {
    /// Distance to the surface, 0 inside.
    distance: f64,
    /// The nearest surface point's planar position in the body's frame.
    closest: Vec2,
}

/// The fingertip's centre at the local planar point `l` against the prolate spheroid of semi-
/// axes (long/2, short/2, short/2) resting on the table (its centre short/2 up). A body of
/// revolution about its long axis: the 3-D query is the 2-D one in the plane through that axis
/// and the point, answered by Eberly's bisection ("Distance from a point to an ellipse, an
/// ellipsoid, or a hyperellipsoid", 2013), which needs only arithmetic and square roots, so it
/// is the same bits everywhere.
fn spheroid_query(size: CuboidSize, l: Vec2) -> SpheroidQuery {
    let (a, b) = (size.long / 2.0, size.short / 2.0);
    let dz = FINGERTIP_CENTRE_HEIGHT - b;
    // Radial distance from the long axis (never 0: the fingertip's centre is below the axis
    // for every supported size, since b >= 1.5 cm > 1.1 cm).
    let rho = (l.y * l.y + dz * dz).sqrt();
    let (y0, y1) = (l.x.abs(), rho);
    let (x0, x1) = closest_on_ellipse(a, b, y0, y1);
    let inside = (y0 / a) * (y0 / a) + (y1 / b) * (y1 / b) <= 1.0;
    let distance = if inside {
        0.0
    } else {
        ((x0 - y0) * (x0 - y0) + (x1 - y1) * (x1 - y1)).sqrt()
    };
    SpheroidQuery {
        distance,
        closest: Vec2::new(x0.copysign(l.x), x1 * l.y / rho),
    }
}

/// The point of the ellipse x^2/e0^2 + y^2/e1^2 = 1 (e0 >= e1 > 0) nearest (y0, y1), both
/// coordinates >= 0 (Eberly's robust algorithm; the first quadrant holds the answer).
pub(crate) fn closest_on_ellipse(e0: f64, e1: f64, y0: f64, y1: f64) -> (f64, f64) {
    if y1 > 0.0 {
        if y0 > 0.0 {
            let (z0, z1) = (y0 / e0, y1 / e1);
            let g = z0 * z0 + z1 * z1 - 1.0;
            if g == 0.0 {
                return (y0, y1);
            }
            let r0 = (e0 / e1) * (e0 / e1);
            let n0 = r0 * z0;
            let (mut s0, mut s1) = (
                z1 - 1.0,
                if g < 0.0 {
                    0.0
                } else {
                    (n0 * n0 + z1 * z1).sqrt() - 1.0
                },
            );
            let mut s = 0.0;
            // Bisection to the last representable midpoint (at most ~1100 halvings of an f64
            // interval; in practice about 60).
            for _ in 0..1100 {
                s = (s0 + s1) / 2.0;
                if s == s0 || s == s1 {
                    break;
                }
                let (t0, t1) = (n0 / (s + r0), z1 / (s + 1.0));
                let gs = t0 * t0 + t1 * t1 - 1.0;
                if gs > 0.0 {
                    s0 = s;
                } else if gs < 0.0 {
                    s1 = s;
                } else {
                    break;
                }
            }
            (r0 * y0 / (s + r0), y1 / (s + 1.0))
        } else {
            (0.0, e1)
        }
    } else {
        let (numer, denom) = (e0 * y0, e0 * e0 - e1 * e1);
        if numer < denom {
            let x = numer / denom;
            (e0 * x, e1 * (1.0 - x * x).sqrt())
        } else {
            (e0, 0.0)
        }
    }
}

/// Smallest distance between the segments `a -> b` and `c -> d` (0 when they cross).
pub fn segment_segment_distance(a: Vec2, b: Vec2, c: Vec2, d: Vec2) -> f64 {
    let side = |p: Vec2, q: Vec2, r: Vec2| (q - p).cross(r - p);
    let (d1, d2) = (side(c, d, a), side(c, d, b));
    let (d3, d4) = (side(a, b, c), side(a, b, d));
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return 0.0;
    }
    // Touching or collinear overlaps put an endpoint on the other segment: distance 0 below.
    point_segment_distance(a, c, d)
        .min(point_segment_distance(b, c, d))
        .min(point_segment_distance(c, a, b))
        .min(point_segment_distance(d, a, b))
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

    /// The smallest 3-D distance from the fingertip's centre at `p` to points sampled densely
    /// on the shape's surface (parametrised directly, independent of the closed forms).
    fn brute_distance(fp: &Footprint, p: Vec2) -> f64 {
        let l = fp.pose.to_local(p);
        let q = [l.x, l.y, FINGERTIP_CENTRE_HEIGHT];
        let h = fp.size.half_extents();
        let n = 600;
        let mut best = f64::INFINITY;
        for i in 0..=n {
            let u = std::f64::consts::PI * i as f64 / n as f64;
            for j in 0..n {
                let v = 2.0 * std::f64::consts::PI * j as f64 / n as f64;
                let point = match fp.shape {
                    Shape::Ellipsoid => [
                        h.x * u.cos(),
                        h.y * u.sin() * v.cos(),
                        h.y + h.y * u.sin() * v.sin(),
                    ],
                    Shape::Capsule => {
                        // u sweeps the axis and both end caps: [0, pi/4] cap, then the
                        // cylinder, then the other cap.
                        let (s, r) = (h.x - h.y, h.y);
                        let t = u / std::f64::consts::PI;
                        let (x, cap) = if t < 0.25 {
                            (-s, -(1.0 - 4.0 * t))
                        } else if t > 0.75 {
                            (s, 4.0 * t - 3.0)
                        } else {
                            (-s + 2.0 * s * (t - 0.25) * 2.0, 0.0)
                        };
                        let w = (1.0f64 - cap * cap).sqrt();
                        [x + r * cap, r * w * v.cos(), r + r * w * v.sin()]
                    }
                    Shape::Cuboid => unreachable!(),
                };
                let d = ((q[0] - point[0]).powi(2)
                    + (q[1] - point[1]).powi(2)
                    + (q[2] - point[2]).powi(2))
                .sqrt();
                best = best.min(d);
            }
        }
        best
    }

    #[test]
    fn curved_shapes_distances_match_their_sampled_surfaces() {
        let size = CuboidSize::from_cm(6.0, 14.0).unwrap();
        for shape in [Shape::Ellipsoid, Shape::Capsule] {
            let fp = Body::new(shape, size).at(Pose2::from_deg(0.02, -0.01, 30.0));
            for (x, y) in [
                (0.0, -0.08),
                (0.12, 0.05),
                (-0.09, 0.0),
                (0.05, -0.04),
                (0.2, 0.2),
            ] {
                let p = Vec2::new(x, y);
                let exact = fp.distance_to_point(p);
                let brute = brute_distance(&fp, p);
                // The sampled surface is at most ~0.4 mm off the true one between samples.
                assert!(
                    exact <= brute + 1e-9 && brute - exact < 4e-4,
                    "{shape} at {p:?}: {exact} vs sampled {brute}"
                );
            }
            // The centre is inside; a point 1 cm out along the short axis at the fingertip's
            // height is clear by more than 1 cm (the side curves in under the widest section,
            // which is 3 cm up): sqrt(0.04^2 + 0.019^2) - 0.03 = 1.43 cm.
            assert_eq!(fp.distance_to_point(fp.pose.centre()), 0.0);
            assert!(fp.contains(fp.pose.centre()));
            let beside = fp.pose.to_world(Vec2::new(0.0, -0.04));
            let d = fp.distance_to_point(beside);
            assert!((d - 0.014283).abs() < 1e-5, "{shape}: {d}");
        }
    }

    #[test]
    fn curved_shapes_segment_distance_matches_brute_force() {
        let size = CuboidSize::from_cm(7.0, 18.0).unwrap();
        for shape in [Shape::Ellipsoid, Shape::Capsule] {
            let fp = Body::new(shape, size).at(Pose2::from_deg(0.01, 0.02, 120.0));
            let a = Vec2::new(-0.2, -0.15);
            for (bx, by) in [
                (0.2, -0.12),
                (0.0, 0.3),
                (-0.2, 0.2),
                (-0.19, -0.149),
                (0.3, 0.3),
            ] {
                let b = Vec2::new(bx, by);
                let brute = (0..=20000)
                    .map(|i| fp.distance_to_point(a + (b - a).scale(i as f64 / 20000.0)))
                    .fold(f64::INFINITY, f64::min);
                let exact = fp.distance_to_segment(a, b);
                assert!((exact - brute).abs() < 2e-5, "{shape}: {exact} vs {brute}");
            }
        }
    }

    #[test]
    fn a_curved_shapes_push_normal_is_its_surface_normal_seen_from_above() {
        let size = CuboidSize::from_cm(6.0, 14.0).unwrap();
        for shape in [Shape::Ellipsoid, Shape::Capsule] {
            let fp = Body::new(shape, size).at(Pose2::from_deg(0.0, 0.0, 90.0));
            // Long axis along world y: beside the middle the normal is -x, off an end +y.
            let n = fp.push_normal(Vec2::new(-0.06, 0.0));
            assert!(
                (n.x + 1.0).abs() < 1e-9 && n.y.abs() < 1e-9,
                "{shape}: {n:?}"
            );
            let n = fp.push_normal(Vec2::new(0.0, 0.12));
            assert!(
                n.x.abs() < 1e-9 && (n.y - 1.0).abs() < 1e-9,
                "{shape}: {n:?}"
            );
            // The closest point lies on the outline's side of the fingertip, within the box.
            let p = Vec2::new(-0.05, 0.05);
            let c = fp.closest_point(p);
            assert!(
                c.x < 0.0 && c.x > -0.03 && c.y > 0.0 && c.y < 0.07,
                "{shape}: {c:?}"
            );
            // Along the normal the fingertip gets farther away (by less than it moves: the
            // 3-D normal also points down to the fingertip's height).
            let gain =
                fp.distance_to_point(p + fp.push_normal(p).scale(0.01)) - fp.distance_to_point(p);
            assert!(gain > 0.005 && gain <= 0.01 + 1e-12, "{shape}: {gain}");
        }
        // The cuboid's push normal is its nearest side's, as before.
        let f = fp();
        assert_eq!(
            f.push_normal(Vec2::new(0.0, -0.1)),
            f.world_normal(Side::LongMinus)
        );
    }

    #[test]
    fn outlines_lie_within_the_box_and_on_the_support() {
        let size = CuboidSize::from_cm(6.0, 14.0).unwrap();
        for shape in Shape::ALL {
            let fp = Body::new(shape, size).at(Pose2::default());
            let outline = fp.outline();
            for n in [
                Vec2::new(1.0, 0.0),
                Vec2::new(0.0, 1.0),
                Vec2::new(0.6, 0.8),
            ] {
                let reach = outline.iter().map(|p| p.dot(n)).fold(f64::MIN, f64::max);
                let support = fp.local_support(n);
                assert!(
                    reach <= support + 1e-12 && support - reach < 2e-3,
                    "{shape} {n:?}"
                );
            }
        }
        assert_eq!(Body::cuboid(size).to_string(), "6x14");
        assert_eq!(Body::new(Shape::Capsule, size).to_string(), "capsule 6x14");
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

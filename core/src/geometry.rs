//! Planar vocabulary of the tabletop shared by every crate: 2-D vectors, cuboid sizes, the
//! shapes of the pushed object, the orientation convention and the goal region.
//!
//! Frame: the table top is the plane z = 0; +x points to the robot's right, +y away from the
//! robot ("forward"), +z up. All lengths in metres, angles in radians unless a name says `_deg`.
//! Transcendental functions go through `libm` so results are bit-identical on every platform.
//! Poses, footprints and distances to them live in `pushgen_sim::geometry`.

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
    /// A shape name that is not one of [`Shape::ALL`].
    #[error("unknown shape {text:?}: expected one of cuboid, ellipsoid, capsule")]
    UnknownShape {
        /// What was given.
        text: String,
    },
}

/// What the pushed object is. Every shape lies on the table with a long axis, is the same
/// under a half turn about the vertical (so the orientation convention and the goal region
/// hold unchanged) and fills the `long x short` rectangle of its size:
/// - `Cuboid`: the paper's box, `long x short` footprint, its height a parameter;
/// - `Ellipsoid`: a prolate spheroid (the paper's rugby ball), semi-axes `long/2` along its
///   long axis and `short/2` across and up, so it is `short` tall;
/// - `Capsule`: a cylinder of diameter `short` with hemispherical ends, `long` from end to
///   end, lying on its side, so it is `short` tall.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Shape {
    /// A box (the paper's object).
    #[default]
    Cuboid,
    /// A prolate spheroid lying on its side.
    Ellipsoid,
    /// A capsule lying on its side.
    Capsule,
}

impl Shape {
    /// Every shape, in the order help texts list them.
    pub const ALL: [Shape; 3] = [Shape::Cuboid, Shape::Ellipsoid, Shape::Capsule];

    /// The shape's name as specs and flags write it.
    pub fn name(self) -> &'static str {
        match self {
            Shape::Cuboid => "cuboid",
            Shape::Ellipsoid => "ellipsoid",
            Shape::Capsule => "capsule",
        }
    }

    /// Whether this is the paper's cuboid (the default, which specs may leave unsaid).
    pub fn is_cuboid(&self) -> bool {
        *self == Shape::Cuboid
    }
}

impl fmt::Display for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Shape {
    type Err = GeometryError;
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        Shape::ALL
            .into_iter()
            .find(|s| s.name() == text.trim().to_ascii_lowercase())
            .ok_or_else(|| GeometryError::UnknownShape {
                text: text.to_string(),
            })
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orientation_wraps_half_turn() {
        assert_eq!(normalize_ori_deg(190.0), 10.0);
        assert_eq!(normalize_ori_deg(-10.0), 170.0);
        assert_eq!(normalize_ori_deg(-1e-18), 0.0);
        assert!(in_goal_region(265.0));
        assert!(!in_goal_region(75.0));
        assert!(!in_goal_region(105.0));
    }

    #[test]
    fn size_parsing_accepts_either_order_and_rejects_out_of_range() {
        let s = CuboidSize::parse_cm("14x6").unwrap();
        assert_eq!(s.to_string(), "6x14");
        assert_eq!((s.long, s.short), (0.14, 0.06));
        assert_eq!(
            CuboidSize::parse_cm("5.5X19").unwrap().to_string(),
            "5.5x19"
        );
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
    fn shapes_round_trip_through_their_names() {
        for shape in Shape::ALL {
            assert_eq!(shape.name().parse::<Shape>(), Ok(shape));
            assert_eq!(shape.to_string(), shape.name());
        }
        assert_eq!(" Ellipsoid".parse::<Shape>(), Ok(Shape::Ellipsoid));
        assert_eq!(
            "ball".parse::<Shape>(),
            Err(GeometryError::UnknownShape {
                text: "ball".into()
            })
        );
        assert_eq!(Shape::default(), Shape::Cuboid);
    }

    #[test]
    fn rotation_by_a_quarter_turn_swaps_axes() {
        let r = Vec2::new(1.0, 0.0).rotated(std::f64::consts::FRAC_PI_2);
        assert!(r.x.abs() < 1e-15 && (r.y - 1.0).abs() < 1e-15, "{r:?}");
        assert_eq!(Vec2::new(3.0, 4.0).norm(), 5.0);
    }
}

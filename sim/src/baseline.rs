//! The paper's scripted baseline: push the robot-facing long side near its far end.
//!
//! Given the cuboid's pose, the baseline takes the long side that faces the robot (the long
//! side whose outward world normal points toward -y) and the point 85% of the way along it,
//! measured from its corner nearer the robot (lower world y) toward the other corner. The
//! fingertip travels collision-free to just outside that point and pushes 3 cm straight into
//! the side.
//!
//! Why this turns the cuboid toward 90 degrees: the push point lies on the half of the side
//! whose corner is farther from the robot, i.e. on the end of the long axis that already
//! points away from the robot. A perpendicular push there, off the centre, rotates the cuboid
//! about a point near its other end, swinging the far end further away from the robot: the
//! long axis turns toward +y (counter-clockwise for ori in (0, 90), clockwise for ori in
//! (90, 180)), until the narrow side faces the robot.

use crate::geometry::{CuboidSize, Footprint, Side, Vec2};
use crate::navigation::Navigator;
use crate::policy::{Policy, PolicyError, PolicyStep};
use crate::world::{FINGERTIP_RADIUS, SceneState};

/// Fraction of the robot-facing long side, from its corner nearer the robot, where the
/// baseline pushes.
pub const PUSH_FRACTION: f64 = 0.85;
/// Length of the baseline's perpendicular push, m.
pub const PUSH_LENGTH: f64 = 0.03;
/// Gap between the fingertip's surface and the side before the push, m.
pub const PRE_PUSH_GAP: f64 = 0.001;
/// Within this distance of the pre-push position the fingertip pushes from where it is, m.
const AT_GOAL_TOLERANCE: f64 = 0.001;

/// The scripted baseline policy (name `baseline`); see the module documentation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaselinePolicy {
    size: CuboidSize,
    navigator: Navigator,
}

impl BaselinePolicy {
    /// A baseline for a cuboid of `size`, navigating with the default [`Navigator`].
    pub fn new(size: CuboidSize) -> Self {
        Self::with_navigator(size, Navigator::default())
    }

    /// A baseline that plans its approach paths with `navigator`.
    pub fn with_navigator(size: CuboidSize, navigator: Navigator) -> Self {
        Self { size, navigator }
    }

    /// The robot-facing long side of the cuboid in `scene`, its push point and its outward
    /// world normal. At ori = 90 degrees (both long normals horizontal) `LongMinus` is taken.
    pub fn push_point(&self, scene: &SceneState) -> (Side, Vec2, Vec2) {
        let fp = Footprint::new(scene.cuboid, self.size);
        let side = if fp.world_normal(Side::LongMinus).y <= 0.0 {
            Side::LongMinus
        } else {
            Side::LongPlus
        };
        let normal = fp.world_normal(side);
        let c = fp.corners();
        // Corners are counter-clockwise from local (+x, +y): LongPlus is c[0]-c[1],
        // LongMinus is c[2]-c[3]. Ties in y go to the first of the pair.
        let (a, b) = match side {
            Side::LongPlus => (c[0], c[1]),
            _ => (c[2], c[3]),
        };
        let (near, far) = if b.y < a.y { (b, a) } else { (a, b) };
        (side, near + (far - near).scale(PUSH_FRACTION), normal)
    }

    /// Where the fingertip's centre stands before the push in `scene`.
    pub fn pre_push_position(&self, scene: &SceneState) -> Vec2 {
        let (_, point, normal) = self.push_point(scene);
        point + normal.scale(FINGERTIP_RADIUS + PRE_PUSH_GAP)
    }

    fn cannot_act(reason: String) -> PolicyError {
        PolicyError::CannotAct {
            policy: "baseline".to_string(),
            reason,
        }
    }
}

impl Policy for BaselinePolicy {
    fn name(&self) -> &str {
        "baseline"
    }

    /// Navigates to the pre-push position and pushes 3 cm along the side's inward normal.
    ///
    /// A fingertip left resting against the cuboid by the previous push may sit a fraction of
    /// a millimetre inside the fingertip radius; it first backs straight out to the radius
    /// (that leg is the first of the approach), then plans from there.
    fn act(
        &mut self,
        _observation: Option<&crate::camera::Observation>,
        scene: &SceneState,
    ) -> Result<PolicyStep, PolicyError> {
        let (_, point, normal) = self.push_point(scene);
        let goal = point + normal.scale(FINGERTIP_RADIUS + PRE_PUSH_GAP);
        let push = normal.scale(-PUSH_LENGTH);
        let start = scene.fingertip;
        if start.distance(goal) <= AT_GOAL_TOLERANCE {
            return Ok(PolicyStep::push(push));
        }
        let fp = Footprint::new(scene.cuboid, self.size);
        let mut approach = vec![start];
        let mut from = start;
        if fp.distance_to_point(start) < FINGERTIP_RADIUS {
            let closest = fp.closest_point(start);
            let out = (start - closest).normalized();
            if out == Vec2::default() {
                return Err(Self::cannot_act(format!(
                    "the fingertip at ({:.4}, {:.4}) m is inside the cuboid",
                    start.x, start.y
                )));
            }
            from = closest + out.scale(FINGERTIP_RADIUS + 1e-6);
            approach.push(from);
        }
        let path = self
            .navigator
            .plan(&fp, from, goal)
            .map_err(|e| Self::cannot_act(e.to_string()))?;
        approach.extend_from_slice(&path.points[1..]);
        Ok(PolicyStep { approach, push })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose2;

    fn scene(ori_deg: f64) -> SceneState {
        SceneState {
            cuboid: Pose2::from_deg(0.0, 0.0, ori_deg),
            fingertip: Vec2::new(0.0, -0.2),
        }
    }

    #[test]
    fn pushes_the_far_end_of_the_robot_facing_long_side() {
        let b = BaselinePolicy::new(CuboidSize::from_cm(6.0, 14.0).unwrap());
        // ori 30: the right end is the far one; the push goes in along +y-ish.
        let (side, p, n) = b.push_point(&scene(30.0));
        assert_eq!(side, Side::LongMinus);
        assert!(n.y < 0.0 && p.x > 0.0, "{p:?} {n:?}");
        // ori 150 (= -30): the far end is on the left, and LongPlus faces the robot.
        let (side, p, n) = b.push_point(&scene(150.0));
        assert_eq!(side, Side::LongPlus);
        assert!(n.y < 0.0 && p.x < 0.0, "{p:?} {n:?}");
        // The same physical push for theta and theta + 180 degrees.
        let (_, q, _) = b.push_point(&scene(330.0));
        assert!(p.distance(q) < 1e-12);
        // ori 0: 85% along the side at y = -3 cm, 0.35 * 14 cm from the centre.
        let (_, p, _) = b.push_point(&scene(0.0));
        assert!((p.y + 0.03).abs() < 1e-12 && (p.x.abs() - 0.049).abs() < 1e-12);
    }

    #[test]
    fn act_ends_at_the_pre_push_position_and_pushes_inward() {
        let mut b = BaselinePolicy::new(CuboidSize::from_cm(6.0, 14.0).unwrap());
        let s = scene(40.0);
        let step = b.act(None, &s).unwrap();
        assert_eq!(step.approach[0], s.fingertip);
        assert_eq!(*step.approach.last().unwrap(), b.pre_push_position(&s));
        let (_, _, n) = b.push_point(&s);
        assert!((step.push.norm() - PUSH_LENGTH).abs() < 1e-12 && step.push.dot(n) < 0.0);
        let there = SceneState {
            fingertip: b.pre_push_position(&s),
            ..s
        };
        assert!(b.act(None, &there).unwrap().approach.is_empty());
    }
}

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
//!
//! Other shapes have no sides, so the same push is defined by the long axis: the push goes
//! perpendicular to the long axis, into the robot-facing half of the object (the half whose
//! outward normal, rotated like `LongMinus`/`LongPlus`, points toward -y), along the line across
//! the axis at 85% of its length from the end nearer the robot. The push point is where that
//! line meets the object's widest outline seen from above; the fingertip stands on the line,
//! its surface [`PRE_PUSH_GAP`] from the object's (curved) surface, and pushes 3 cm from there.

use crate::geometry::{Body, Footprint, Shape, Side, Vec2};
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
    body: Body,
    navigator: Navigator,
}

impl BaselinePolicy {
    /// A baseline for `body` (a bare size is the cuboid), navigating with the default
    /// [`Navigator`].
    pub fn new(body: impl Into<Body>) -> Self {
        Self::with_navigator(body, Navigator::default())
    }

    /// A baseline that plans its approach paths with `navigator`.
    pub fn with_navigator(body: impl Into<Body>, navigator: Navigator) -> Self {
        Self {
            body: body.into(),
            navigator,
        }
    }

    /// The robot-facing long side of the object in `scene`, its push point and its outward
    /// world normal (for a curved shape, the normal of the rectangle's side: the push is
    /// perpendicular to the long axis). At ori = 90 degrees (both long normals horizontal)
    /// `LongMinus` is taken.
    pub fn push_point(&self, scene: &SceneState) -> (Side, Vec2, Vec2) {
        let fp = self.body.at(scene.cuboid);
        let side = if fp.world_normal(Side::LongMinus).y <= 0.0 {
            Side::LongMinus
        } else {
            Side::LongPlus
        };
        let normal = fp.world_normal(side);
        if fp.shape != Shape::Cuboid {
            return (side, curved_push_point(&fp, side), normal);
        }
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
        let stand_off = FINGERTIP_RADIUS + PRE_PUSH_GAP;
        if self.body.shape == Shape::Cuboid {
            return point + normal.scale(stand_off);
        }
        // The curved surface may reach out under the fingertip less (or, across a thick
        // body's flank, more) than its outline does: the point along the normal where the
        // surface is the stand-off away.
        clear_along(&self.body.at(scene.cuboid), point, normal, stand_off)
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
        let (_, _, normal) = self.push_point(scene);
        let goal = self.pre_push_position(scene);
        let push = normal.scale(-PUSH_LENGTH);
        let start = scene.fingertip;
        if start.distance(goal) <= AT_GOAL_TOLERANCE {
            return Ok(PolicyStep::push(push));
        }
        let fp = self.body.at(scene.cuboid);
        let mut approach = vec![start];
        let mut from = start;
        if fp.distance_to_point(start) < FINGERTIP_RADIUS {
            let closest = fp.closest_point(start);
            let out = (start - closest).normalized();
            if out == Vec2::default() {
                return Err(Self::cannot_act(format!(
                    "the fingertip at ({:.4}, {:.4}) m is inside the object",
                    start.x, start.y
                )));
            }
            from = closest + out.scale(FINGERTIP_RADIUS + 1e-6);
            if fp.distance_to_point(from) < FINGERTIP_RADIUS {
                // A curved side seen from above: the radius out from its outline is not yet
                // the radius clear of its surface.
                from = clear_along(&fp, closest, out, FINGERTIP_RADIUS + 1e-6);
            }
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

/// The first point `p + dir * t` (t >= 0, `dir` a unit vector pointing away from the object)
/// at least `clear` from the surface of `fp`: the bracket [0, clear] is widened by doubling
/// until its end is clear, then bisected. The distance grows monotonically outward along such
/// a line (it is convex along the line and zero inside), so the answer is unique.
fn clear_along(fp: &Footprint, p: Vec2, dir: Vec2, clear: f64) -> Vec2 {
    let at = |t: f64| fp.distance_to_point(p + dir.scale(t));
    let (mut inside, mut outside) = (0.0, clear);
    while at(outside) < clear && outside < 1.0 {
        (inside, outside) = (outside, 2.0 * outside);
    }
    for _ in 0..60 {
        let mid = (inside + outside) / 2.0;
        if at(mid) < clear {
            inside = mid;
        } else {
            outside = mid;
        }
    }
    p + dir.scale(outside)
}

/// Where the line across a curved shape's long axis, 85% of the axis from its end nearer the
/// robot, meets the widest outline on `side`.
fn curved_push_point(fp: &Footprint, side: Side) -> Vec2 {
    let h = fp.size.half_extents();
    // The axis end farther from the robot (higher world y; on a tie, local -x).
    let plus_end = fp.pose.to_world(Vec2::new(h.x, 0.0));
    let minus_end = fp.pose.to_world(Vec2::new(-h.x, 0.0));
    let far_sign = if plus_end.y > minus_end.y { 1.0 } else { -1.0 };
    let x = far_sign * (2.0 * PUSH_FRACTION - 1.0) * h.x;
    let half_width = match fp.shape {
        Shape::Capsule => {
            let s = h.x - h.y;
            let beyond = (x.abs() - s).max(0.0);
            (h.y * h.y - beyond * beyond).max(0.0).sqrt()
        }
        _ => h.y * (1.0 - (x / h.x) * (x / h.x)).max(0.0).sqrt(),
    };
    let y = side.local_normal().y * half_width;
    fp.pose.to_world(Vec2::new(x, y))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{CuboidSize, Pose2};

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

    #[test]
    fn curved_shapes_are_pushed_across_the_axis_at_the_far_end_from_a_gap() {
        // 6x14, and near-round small sizes whose flanks curve away under the fingertip.
        let sizes = [(6.0, 14.0), (3.0, 3.0), (3.0, 5.0)];
        for (shape, (short, long)) in [Shape::Ellipsoid, Shape::Capsule]
            .into_iter()
            .flat_map(|shape| sizes.map(|size| (shape, size)))
        {
            let body = Body::new(shape, CuboidSize::from_cm(short, long).unwrap());
            let mut b = BaselinePolicy::new(body);
            for ori in [30.0, 150.0, 10.0, 170.0] {
                let s = scene(ori);
                let fp = body.at(s.cuboid);
                let (_, p, n) = b.push_point(&s);
                // Perpendicular to the long axis, out toward the robot.
                let axis = Vec2::new(1.0, 0.0).rotated(s.cuboid.theta);
                assert!(
                    n.dot(axis).abs() < 1e-12 && n.y < 0.0,
                    "{shape} {ori}: {n:?}"
                );
                // On the far half, 0.7 of the half axis from the centre.
                let along = fp.pose.to_local(p).x;
                assert!(
                    (along.abs() - 0.7 * long / 200.0).abs() < 1e-12,
                    "{shape} {ori}: {along}"
                );
                let end = |sign: f64| fp.pose.to_world(Vec2::new(sign * long / 200.0, 0.0)).y;
                assert!(
                    end(along.signum()) > end(-along.signum()),
                    "{shape} {ori}: the push is on the half farther from the robot"
                );
                let pre = b.pre_push_position(&s);
                let gap = fp.distance_to_point(pre) - FINGERTIP_RADIUS;
                assert!(
                    (gap - PRE_PUSH_GAP).abs() < 1e-9,
                    "{shape} {ori}: gap {gap}"
                );
                let step = b.act(None, &s).unwrap();
                assert_eq!(*step.approach.last().unwrap(), pre);
                assert!((step.push + n.scale(PUSH_LENGTH)).norm() < 1e-12);
                // A fingertip left 5 mm deep in the object backs out to a clear start.
                let deep = SceneState {
                    fingertip: fp.closest_point(pre) + n.scale(0.005),
                    ..s
                };
                assert!(fp.distance_to_point(deep.fingertip) < FINGERTIP_RADIUS);
                let step = b.act(None, &deep).unwrap();
                let out = step.approach[1];
                assert!(
                    fp.distance_to_point(out) >= FINGERTIP_RADIUS,
                    "{shape} {short}x{long} {ori}: backed out to {out:?}"
                );
            }
        }
    }
}

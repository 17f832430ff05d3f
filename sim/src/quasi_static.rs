//! An independent quasi-static pushing model, to check the physics engine against.
//!
//! The classic pusher-slider model (Lynch, Maekawa and Tanie 1992; Hogan and Rodriguez 2016):
//! the slider's limit surface is approximated by an ellipsoid, so its twist is parallel to
//! (F, tau / c^2), where c is the ratio of its maximal frictional torque to its maximal frictional
//! force. A point pusher either sticks (the contact point moves with the pusher) or slides on the
//! edge of its friction cone. Integrating in small steps along the pusher's path gives the
//! slider's final pose. No inertia, no time step: a physics engine that is set up correctly for
//! slow pushes should agree with it in sense and rough size.

use crate::geometry::{CuboidSize, Footprint, Pose2, Vec2};

/// How the slider's weight is spread over its footprint (decides `c`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Support {
    /// Uniform pressure over the footprint.
    Uniform,
    /// All weight on the four corners (what a box-on-plane contact manifold of 4 points gives).
    Corners,
}

/// The quasi-static reference model for one slider.
#[derive(Debug, Clone, Copy)]
pub struct QuasiStaticModel {
    /// Footprint of the slider.
    pub size: CuboidSize,
    /// Pusher radius, m.
    pub pusher_radius: f64,
    /// Pusher-slider friction coefficient.
    pub mu_pusher: f64,
    /// Torque-to-force ratio of the limit surface, m.
    pub c: f64,
}

impl QuasiStaticModel {
    /// A model for `size` with `c` from the given support distribution.
    pub fn new(size: CuboidSize, pusher_radius: f64, mu_pusher: f64, support: Support) -> Self {
        let h = size.half_extents();
        let c = match support {
            Support::Corners => (h.x * h.x + h.y * h.y).sqrt(),
            Support::Uniform => {
                // Mean distance from the centre over the rectangle, by the midpoint rule.
                let n = 400;
                let mut sum = 0.0;
                for i in 0..n {
                    for j in 0..n {
                        let x = -h.x + (i as f64 + 0.5) * 2.0 * h.x / n as f64;
                        let y = -h.y + (j as f64 + 0.5) * 2.0 * h.y / n as f64;
                        sum += (x * x + y * y).sqrt();
                    }
                }
                sum / (n * n) as f64
            }
        };
        Self {
            size,
            pusher_radius,
            mu_pusher,
            c,
        }
    }

    /// Slider twist (velocity of its centre, angular velocity) for a pusher moving at `vp`
    /// while touching the slider at world point `q` with inward normal `n`.
    fn twist(&self, pose: &Pose2, q: Vec2, n: Vec2, vp: Vec2) -> (Vec2, f64) {
        let c2 = self.c * self.c;
        let rho = q - pose.centre();
        // Contact-point velocity produced by a unit-scaled force F: v = M F.
        let m = |f: Vec2| -> Vec2 {
            let tau = rho.cross(f);
            Vec2::new(f.x - tau * rho.y / c2, f.y + tau * rho.x / c2)
        };
        let (a, b, d) = (
            1.0 + rho.y * rho.y / c2,
            -rho.x * rho.y / c2,
            1.0 + rho.x * rho.x / c2,
        );
        let det = a * d - b * b;
        let f_stick = Vec2::new((d * vp.x - b * vp.y) / det, (-b * vp.x + a * vp.y) / det);
        let t = Vec2::new(-n.y, n.x);
        let (fn_, ft) = (f_stick.dot(n), f_stick.dot(t));
        let f = if ft.abs() <= self.mu_pusher * fn_ {
            f_stick
        } else {
            // Sliding: the force lies on the cone edge; scale it so the normal velocities match.
            let dir = n + t.scale(self.mu_pusher * ft.signum());
            dir.scale(vp.dot(n) / m(dir).dot(n))
        };
        (f, rho.cross(f) / c2)
    }

    /// Pushes the slider from `pose` with the pusher moving from `start` by `displacement`,
    /// integrating every `ds` metres of pusher travel. Returns the slider's final pose.
    pub fn push(&self, pose: Pose2, start: Vec2, displacement: Vec2, ds: f64) -> Pose2 {
        let steps = (displacement.norm() / ds).ceil().max(1.0) as usize;
        let dp = displacement.scale(1.0 / steps as f64);
        let mut pose = pose;
        let mut p = start;
        for _ in 0..steps {
            let fp = Footprint::new(pose, self.size);
            let q = fp.closest_point(p);
            let gap = p.distance(q) - self.pusher_radius;
            if gap <= 1e-9 {
                let n = (q - p).normalized();
                if dp.dot(n) > 0.0 {
                    let (v, w) = self.twist(&pose, q, n, dp);
                    pose = Pose2::new(pose.x + v.x, pose.y + v.y, pose.theta + w);
                    // Undo the first-order drift into the slider along the normal.
                    let fp = Footprint::new(pose, self.size);
                    let q2 = fp.closest_point(p + dp);
                    let pen = self.pusher_radius - (p + dp).distance(q2);
                    if pen > 0.0 {
                        pose.x += n.x * pen;
                        pose.y += n.y * pen;
                    }
                }
            }
            p = p + dp;
        }
        pose
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centre_push_translates_and_offset_push_turns_toward_the_offset() {
        let size = CuboidSize::from_cm(6.0, 14.0).unwrap();
        let m = QuasiStaticModel::new(size, 0.01, 0.3, Support::Uniform);
        let start = Vec2::new(0.0, -0.04);
        let centre = m.push(Pose2::default(), start, Vec2::new(0.0, 0.03), 1e-4);
        assert!(
            centre.theta.abs() < 1e-9 && (centre.y - 0.03).abs() < 1e-4,
            "{centre:?}"
        );
        let off = m.push(
            Pose2::default(),
            Vec2::new(0.049, -0.04),
            Vec2::new(0.0, 0.03),
            1e-4,
        );
        assert!(off.theta > 0.05, "{off:?}");
    }
}

//! Collision-free fingertip navigation on the table around the cuboid.
//!
//! The free space is everything at least `clearance` (the fingertip radius plus a margin) from
//! the cuboid's footprint, whose boundary is a rounded rectangle. A polygon circumscribing that
//! rounded rectangle gives the visibility-graph nodes; A* over start, goal and those nodes,
//! with an edge wherever the straight segment keeps the required distance (an exact
//! segment-rectangle distance), finds the shortest path up to the polygon's approximation
//! (within 1% of the true geodesic for the default 4 vertices per corner).

use crate::geometry::{Footprint, Shape, Vec2};
use serde::{Deserialize, Serialize};
use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// A planned fingertip path: waypoints from start to goal, and their total length.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Path {
    /// Waypoints, first = start, last = goal.
    pub points: Vec<Vec2>,
    /// Sum of segment lengths, m.
    pub length: f64,
}

/// Why no path was found.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum NavigationError {
    /// The goal lies too close to (or inside) the cuboid.
    #[error(
        "navigation goal ({x:.4}, {y:.4}) is {distance:.4} m from the cuboid, closer than the fingertip radius {radius:.4} m"
    )]
    GoalBlocked {
        /// Goal x, m.
        x: f64,
        /// Goal y, m.
        y: f64,
        /// Its distance to the footprint, m.
        distance: f64,
        /// The fingertip radius, m.
        radius: f64,
    },
    /// The start overlaps the cuboid.
    #[error("navigation start ({x:.4}, {y:.4}) overlaps the cuboid")]
    StartBlocked {
        /// Start x, m.
        x: f64,
        /// Start y, m.
        y: f64,
    },
}

/// Navigation settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Navigator {
    /// Radius of the moving disc (the fingertip), m.
    pub radius: f64,
    /// Extra distance kept from the cuboid while travelling, m.
    pub margin: f64,
    /// Polygon vertices per rounded corner.
    pub corner_vertices: usize,
}

impl Default for Navigator {
    fn default() -> Self {
        Self {
            radius: crate::world::FINGERTIP_RADIUS,
            margin: 0.005,
            corner_vertices: 4,
        }
    }
}

#[derive(PartialEq)]
struct Open {
    f: f64,
    node: usize,
}
impl Eq for Open {}
impl Ord for Open {
    fn cmp(&self, o: &Self) -> Ordering {
        // Min-heap on f; ties by node index so the search order is deterministic.
        o.f.total_cmp(&self.f).then_with(|| o.node.cmp(&self.node))
    }
}
impl PartialOrd for Open {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}

impl Navigator {
    /// Shortest collision-free path from `start` to `goal` around the cuboid `footprint`.
    ///
    /// The start and goal only need to be clear of the cuboid by the radius (a fingertip about
    /// to push stands next to a side); the legs that leave the start or reach the goal may
    /// keep as little distance as those endpoints have, every other leg keeps radius + margin.
    pub fn plan(
        &self,
        footprint: &Footprint,
        start: Vec2,
        goal: Vec2,
    ) -> Result<Path, NavigationError> {
        let d_start = footprint.distance_to_point(start);
        let d_goal = footprint.distance_to_point(goal);
        let tol = 1e-9;
        if d_start < self.radius - tol {
            return Err(NavigationError::StartBlocked {
                x: start.x,
                y: start.y,
            });
        }
        if d_goal < self.radius - tol {
            return Err(NavigationError::GoalBlocked {
                x: goal.x,
                y: goal.y,
                distance: d_goal,
                radius: self.radius,
            });
        }
        let travel_clearance = self.radius + self.margin;
        // Edges are checked against a slightly smaller distance than the polygon keeps, so
        // the polygon's own edges (tangent to the rounded rectangle) always pass.
        let edge_clearance = self.radius + 0.5 * self.margin;
        let mut nodes = vec![start, goal];
        nodes.extend(self.polygon(footprint, travel_clearance));
        let need = |i: usize, j: usize| -> f64 {
            let mut c = edge_clearance;
            for k in [i, j] {
                match k {
                    0 => c = c.min(d_start - tol),
                    1 => c = c.min(d_goal - tol),
                    _ => {}
                }
            }
            c
        };
        let visible =
            |i: usize, j: usize| footprint.distance_to_segment(nodes[i], nodes[j]) >= need(i, j);
        let n = nodes.len();
        let mut g = vec![f64::INFINITY; n];
        let mut parent = vec![usize::MAX; n];
        let mut closed = vec![false; n];
        let mut open = BinaryHeap::new();
        g[0] = 0.0;
        open.push(Open {
            f: start.distance(goal),
            node: 0,
        });
        while let Some(Open { node, .. }) = open.pop() {
            if closed[node] {
                continue;
            }
            closed[node] = true;
            if node == 1 {
                break;
            }
            for next in 1..n {
                if closed[next] || !visible(node, next) {
                    continue;
                }
                let cand = g[node] + nodes[node].distance(nodes[next]);
                if cand < g[next] {
                    g[next] = cand;
                    parent[next] = node;
                    open.push(Open {
                        f: cand + nodes[next].distance(goal),
                        node: next,
                    });
                }
            }
        }
        if !g[1].is_finite() {
            // Every point at the required clearance sees the polygon, so this cannot happen for
            // valid endpoints; report the goal as the culprit rather than panic.
            return Err(NavigationError::GoalBlocked {
                x: goal.x,
                y: goal.y,
                distance: d_goal,
                radius: self.radius,
            });
        }
        let mut points = vec![goal];
        let mut at = 1;
        while at != 0 {
            at = parent[at];
            points.push(nodes[at]);
        }
        points.reverse();
        Ok(Path {
            points,
            length: g[1],
        })
    }

    /// Vertices of a polygon whose edges are tangent to the rounded rectangle at distance
    /// `clearance` around the footprint, counter-clockwise.
    fn polygon(&self, footprint: &Footprint, clearance: f64) -> Vec<Vec2> {
        if footprint.shape != Shape::Cuboid {
            return self.support_polygon(footprint, clearance);
        }
        let k = self.corner_vertices.max(1);
        let step = std::f64::consts::FRAC_PI_2 / k as f64;
        // Vertices of the circumscribed polygon sit at the half-angles, radius c / cos(step/2).
        let r = clearance / libm::cos(step / 2.0);
        let h = footprint.size.half_extents();
        let corners = [
            (Vec2::new(h.x, h.y), 0.0),
            (Vec2::new(-h.x, h.y), std::f64::consts::FRAC_PI_2),
            (Vec2::new(-h.x, -h.y), std::f64::consts::PI),
            (Vec2::new(h.x, -h.y), 1.5 * std::f64::consts::PI),
        ];
        let mut out = Vec::with_capacity(4 * k + 4);
        for (corner, base) in corners {
            // The two tangent points where the corner's arc meets the straight sides, and the
            // circumscribed vertices between them.
            out.push(
                footprint.pose.to_world(
                    corner + Vec2::new(libm::cos(base), libm::sin(base)).scale(clearance),
                ),
            );
            for i in 0..k {
                let a = base + step * (i as f64 + 0.5);
                out.push(
                    footprint
                        .pose
                        .to_world(corner + Vec2::new(libm::cos(a), libm::sin(a)).scale(r)),
                );
            }
            let end = base + std::f64::consts::FRAC_PI_2;
            out.push(
                footprint
                    .pose
                    .to_world(corner + Vec2::new(libm::cos(end), libm::sin(end)).scale(clearance)),
            );
        }
        out
    }

    /// For a curved shape: the polygon circumscribing its outline seen from above grown by
    /// `clearance`, from 8 support lines per corner's worth of vertices (32 by default). The
    /// outline contains the shape's projection, and the distance in 3-D is at least the
    /// planar distance to the projection, so every edge keeps `clearance` from the shape.
    fn support_polygon(&self, footprint: &Footprint, clearance: f64) -> Vec<Vec2> {
        let n = 8 * self.corner_vertices.max(1);
        let step = 2.0 * std::f64::consts::PI / n as f64;
        let line = |i: usize| {
            let a = step * i as f64;
            let normal = Vec2::new(libm::cos(a), libm::sin(a));
            (normal, footprint.local_support(normal) + clearance)
        };
        (0..n)
            .map(|i| {
                // The vertex where support lines i and i + 1 meet.
                let ((n0, h0), (n1, h1)) = (line(i), line(i + 1));
                let det = n0.cross(n1);
                let local =
                    Vec2::new(h0 * n1.y - h1 * n0.y, n0.x * h1 - n1.x * h0).scale(1.0 / det);
                footprint.pose.to_world(local)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{CuboidSize, Pose2};

    fn footprint(deg: f64) -> Footprint {
        Footprint::new(
            Pose2::from_deg(0.0, 0.0, deg),
            CuboidSize::from_cm(6.0, 14.0).unwrap(),
        )
    }

    #[test]
    fn straight_line_when_nothing_is_in_the_way() {
        let p = Navigator::default()
            .plan(&footprint(0.0), Vec2::new(-0.2, -0.1), Vec2::new(0.2, -0.1))
            .unwrap();
        assert_eq!(p.points.len(), 2);
        assert!((p.length - 0.4).abs() < 1e-12);
    }

    #[test]
    fn goes_around_curved_shapes_and_keeps_clearance() {
        let nav = Navigator::default();
        for shape in [Shape::Ellipsoid, Shape::Capsule] {
            let body = crate::geometry::Body::new(shape, CuboidSize::from_cm(7.0, 18.0).unwrap());
            let f = body.at(Pose2::from_deg(0.01, 0.0, 70.0));
            let (a, b) = (Vec2::new(0.0, -0.12), Vec2::new(0.0, 0.12));
            let p = nav.plan(&f, a, b).unwrap();
            assert!(p.points.len() > 2, "{shape}");
            for w in p.points.windows(2) {
                let d = f.distance_to_segment(w[0], w[1]);
                assert!(d >= nav.radius + 0.5 * nav.margin - 1e-9, "{shape}: {d}");
            }
            // Around the shape, not a detour: within 10 cm of the straight line's length.
            assert!(p.length < a.distance(b) + 0.1, "{shape}: {}", p.length);
        }
    }

    #[test]
    fn goes_around_and_keeps_clearance() {
        let nav = Navigator::default();
        let f = footprint(20.0);
        let (a, b) = (Vec2::new(0.0, -0.12), Vec2::new(0.0, 0.12));
        let p = nav.plan(&f, a, b).unwrap();
        assert!(p.points.len() > 2);
        for w in p.points.windows(2) {
            assert!(f.distance_to_segment(w[0], w[1]) >= nav.radius + 0.5 * nav.margin - 1e-9);
        }
        // Going around a 6 cm side at >= 1.5 cm clearance: longer than straight, shorter than
        // the box path around the inflated rectangle.
        let straight = a.distance(b);
        assert!(
            p.length > straight && p.length < straight + 0.2,
            "{}",
            p.length
        );
        let sum: f64 = p.points.windows(2).map(|w| w[0].distance(w[1])).sum();
        assert!((sum - p.length).abs() < 1e-12);
    }

    #[test]
    fn reaches_a_push_point_touching_distance_from_a_side() {
        let nav = Navigator::default();
        let f = footprint(0.0);
        // Just outside the far long side, 1 mm beyond the fingertip radius.
        let goal = Vec2::new(0.049, 0.03 + nav.radius + 0.001);
        let p = nav.plan(&f, Vec2::new(0.0, -0.15), goal).unwrap();
        assert_eq!(*p.points.last().unwrap(), goal);
        assert!(
            nav.plan(&f, Vec2::new(0.0, -0.15), Vec2::new(0.0, 0.035))
                .is_err()
        );
    }
}

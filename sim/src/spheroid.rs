//! The ellipsoid (a prolate spheroid, the paper's rugby ball) as an exact rapier/parry shape.
//!
//! Parry has no ellipsoid, and its convex polyhedra are not a substitute here: measured on
//! parry 0.31.1, the GJK point projection it uses for a ball against the convex hull of points
//! on this spheroid (from 26 to 482 points) was off by up to 12 mm (4 mm true distance, 10 mm
//! reported, with a hull vertex 4.9 mm away), while the same code on the hull of a box's
//! corners was exact. So the spheroid is a custom shape whose every query the physics and the
//! camera ask is answered in closed form: point projection by Eberly's robust bisection (the
//! ball-fingertip contacts), the support point and a small contact patch (the table's
//! contact), ray casting by the ray-quadric equation (the camera) and the exact mass
//! properties. Queries are computed in f64 from f32 inputs, with only arithmetic and square
//! roots, so they are the same bits on every platform.

use crate::geometry::closest_on_ellipse;
use rapier3d::parry::bounding_volume::{Aabb, BoundingSphere};
use rapier3d::parry::mass_properties::MassProperties;
use rapier3d::parry::query::{PointProjection, PointQuery, Ray, RayCast, RayIntersection};
use rapier3d::parry::shape::{
    FeatureId, PackedFeatureId, PolygonalFeature, PolygonalFeatureMap, Shape, ShapeType,
    SupportMap, TypedShape,
};
use rapier3d::prelude::{Real, Vector};

/// A prolate spheroid centred at the origin: semi-axis `a` along x, radius `b` (<= a) about it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spheroid {
    /// Semi-axis along the long (x) axis, m.
    pub a: f64,
    /// Radius of its circular sections across the long axis, m.
    pub b: f64,
}

impl Spheroid {
    /// The spheroid of semi-axes (a, b, b); `b <= a`.
    pub fn new(a: f64, b: f64) -> Self {
        assert!(
            0.0 < b && b <= a,
            "a prolate spheroid needs 0 < b <= a, got {a} {b}"
        );
        Self { a, b }
    }

    /// The point of the surface nearest `p` (local frame, f64) and whether `p` is inside.
    pub fn project(&self, p: [f64; 3]) -> ([f64; 3], bool) {
        let rho = (p[1] * p[1] + p[2] * p[2]).sqrt();
        let (u, v) = (p[0] / self.a, rho / self.b);
        let inside = u * u + v * v <= 1.0;
        let (x0, r0) = closest_on_ellipse(self.a, self.b, p[0].abs(), rho);
        // On the axis every direction about it is as near: take +y.
        let (cy, cz) = if rho > 0.0 {
            (p[1] / rho, p[2] / rho)
        } else {
            (1.0, 0.0)
        };
        ([x0.copysign(p[0]), r0 * cy, r0 * cz], inside)
    }

    /// Outward (unnormalised) normal at a surface point: the implicit equation's gradient.
    fn gradient(&self, q: [f64; 3]) -> [f64; 3] {
        let (a2, b2) = (self.a * self.a, self.b * self.b);
        [q[0] / a2, q[1] / b2, q[2] / b2]
    }
}

fn to_f64(v: Vector) -> [f64; 3] {
    [v.x as f64, v.y as f64, v.z as f64]
}

fn to_vector(v: [f64; 3]) -> Vector {
    Vector::new(v[0] as Real, v[1] as Real, v[2] as Real)
}

fn normalised(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if n > 0.0 {
        [v[0] / n, v[1] / n, v[2] / n]
    } else {
        v
    }
}

impl PointQuery for Spheroid {
    fn project_local_point(&self, pt: Vector, solid: bool) -> PointProjection {
        let p = to_f64(pt);
        let (q, inside) = self.project(p);
        if inside && solid {
            PointProjection::new(true, pt)
        } else {
            PointProjection::new(inside, to_vector(q))
        }
    }

    fn project_local_point_and_get_feature(&self, pt: Vector) -> (PointProjection, FeatureId) {
        (self.project_local_point(pt, false), FeatureId::Face(0))
    }
}

impl RayCast for Spheroid {
    fn cast_local_ray_and_get_normal(
        &self,
        ray: &Ray,
        max_time_of_impact: Real,
        solid: bool,
    ) -> Option<RayIntersection> {
        // In the frame scaled to the unit sphere: |o + t d|^2 = 1.
        let (o, d) = (to_f64(ray.origin), to_f64(ray.dir));
        let s = [1.0 / self.a, 1.0 / self.b, 1.0 / self.b];
        let (o, d) = (
            [o[0] * s[0], o[1] * s[1], o[2] * s[2]],
            [d[0] * s[0], d[1] * s[1], d[2] * s[2]],
        );
        let dot = |u: [f64; 3], v: [f64; 3]| u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
        let (qa, qb, qc) = (dot(d, d), dot(o, d), dot(o, o) - 1.0);
        if qa == 0.0 {
            return None;
        }
        let disc = qb * qb - qa * qc;
        if disc < 0.0 {
            return None;
        }
        let root = disc.sqrt();
        let inside = qc <= 0.0;
        if inside && solid {
            return Some(RayIntersection::new(0.0, Vector::ZERO, FeatureId::Face(0)));
        }
        // The entry root, or from inside the exit root.
        let t = if inside {
            (-qb + root) / qa
        } else {
            (-qb - root) / qa
        };
        if t < 0.0 || t > max_time_of_impact as f64 {
            return None;
        }
        let hit = to_f64(ray.point_at(t as Real));
        let mut n = normalised(self.gradient(hit));
        if inside {
            n = [-n[0], -n[1], -n[2]];
        }
        Some(RayIntersection::new(
            t as Real,
            to_vector(n),
            FeatureId::Face(0),
        ))
    }
}

impl SupportMap for Spheroid {
    fn local_support_point(&self, dir: Vector) -> Vector {
        // The support of the image of the unit ball under A = diag(a, b, b): A^2 d / |A d|.
        let d = to_f64(dir);
        let (a, b) = (self.a, self.b);
        let ad = [a * d[0], b * d[1], b * d[2]];
        let n = (ad[0] * ad[0] + ad[1] * ad[1] + ad[2] * ad[2]).sqrt();
        if n == 0.0 {
            return Vector::ZERO;
        }
        to_vector([a * ad[0] / n, b * ad[1] / n, b * ad[2] / n])
    }
}

/// Radius of the spheroid's contact patch with the table, m: the four points the table's
/// contact is made of lie this far from the lowest point (see [`Spheroid`]'s
/// `PolygonalFeatureMap`).
pub const CONTACT_PATCH_RADIUS: f64 = 0.004;

impl PolygonalFeatureMap for Spheroid {
    /// The support point surrounded by a small square patch across `dir`. A rigid smooth body
    /// touches a plane at one point, where friction can resist sliding but not turning: pushed
    /// off its centre, such a spheroid spun without end (with the fingertip gone, nothing
    /// stopped it), turning 140 degrees in one 3 cm push of the baseline. A real ball rests on
    /// a small flattened patch whose friction stops its spin; four points
    /// [`CONTACT_PATCH_RADIUS`] from the lowest point give the table's contact that torsional
    /// friction (as much as a uniform disc of 1.5 times that radius), at 0.3 mm of the height
    /// the true surface has there.
    fn local_support_feature(&self, dir: Vector, out_feature: &mut PolygonalFeature) {
        let p = self.local_support_point(dir);
        let n = dir.normalize_or(Vector::Z);
        // Any two unit vectors across the normal.
        let helper = if n.x.abs() < 0.9 {
            Vector::X
        } else {
            Vector::Y
        };
        let t1 = n.cross(helper).normalize();
        let t2 = n.cross(t1);
        let r = CONTACT_PATCH_RADIUS as Real;
        *out_feature = PolygonalFeature {
            num_vertices: 4,
            ..PolygonalFeature::default()
        };
        for (i, offset) in [t1, t2, -t1, -t2].into_iter().enumerate() {
            out_feature.vertices[i] = p + offset * r;
            out_feature.vids[i] = PackedFeatureId::vertex(i as u32);
        }
    }
}

impl Shape for Spheroid {
    fn compute_local_aabb(&self) -> Aabb {
        let h = Vector::new(self.a as Real, self.b as Real, self.b as Real);
        Aabb::new(-h, h)
    }

    fn compute_local_bounding_sphere(&self) -> BoundingSphere {
        BoundingSphere::new(Vector::ZERO, self.a as Real)
    }

    fn clone_dyn(&self) -> Box<dyn Shape> {
        Box::new(*self)
    }

    fn scale_dyn(&self, _scale: Vector, _num_subdivisions: u32) -> Option<Box<dyn Shape>> {
        // Not needed: pushgen builds every object at its size.
        None
    }

    fn mass_properties(&self, density: Real) -> MassProperties {
        let (a, b) = (self.a, self.b);
        let mass = density as f64 * 4.0 / 3.0 * std::f64::consts::PI * a * b * b;
        let inertia = Vector::new(
            (mass * 2.0 * b * b / 5.0) as Real,
            (mass * (a * a + b * b) / 5.0) as Real,
            (mass * (a * a + b * b) / 5.0) as Real,
        );
        MassProperties::new(Vector::ZERO, mass as Real, inertia)
    }

    fn is_convex(&self) -> bool {
        true
    }

    fn shape_type(&self) -> ShapeType {
        ShapeType::Custom
    }

    fn as_typed_shape(&self) -> TypedShape<'_> {
        TypedShape::Custom(self)
    }

    fn ccd_thickness(&self) -> Real {
        self.b as Real
    }

    fn ccd_angular_thickness(&self) -> Real {
        std::f64::consts::FRAC_PI_2 as Real
    }

    fn as_support_map(&self) -> Option<&dyn SupportMap> {
        Some(self as &dyn SupportMap)
    }

    fn as_polygonal_feature_map(&self) -> Option<(&dyn PolygonalFeatureMap, Real)> {
        Some((self as &dyn PolygonalFeatureMap, 0.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ball() -> Spheroid {
        Spheroid::new(0.07, 0.03)
    }

    fn on_surface(s: &Spheroid, q: [f64; 3]) -> f64 {
        (q[0] / s.a).powi(2) + (q[1] / s.b).powi(2) + (q[2] / s.b).powi(2) - 1.0
    }

    #[test]
    fn projections_land_on_the_surface_no_farther_than_any_sampled_point() {
        let s = ball();
        for p in [
            [0.038, -0.035, -0.019],
            [0.09, 0.01, 0.0],
            [0.0, 0.0, 0.05],
            [0.01, 0.005, 0.002],
            [-0.06, 0.03, -0.02],
        ] {
            let (q, inside) = s.project(p);
            assert!(on_surface(&s, q).abs() < 1e-9, "{p:?} -> {q:?}");
            assert_eq!(inside, on_surface(&s, p) <= 0.0);
            let d = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
            let mut best = f64::INFINITY;
            for i in 0..=300 {
                let u = std::f64::consts::PI * i as f64 / 300.0;
                for j in 0..300 {
                    let v = 2.0 * std::f64::consts::PI * j as f64 / 300.0;
                    let w = [
                        s.a * u.cos(),
                        s.b * u.sin() * v.cos(),
                        s.b * u.sin() * v.sin(),
                    ];
                    let e = ((p[0] - w[0]).powi(2) + (p[1] - w[1]).powi(2) + (p[2] - w[2]).powi(2))
                        .sqrt();
                    best = best.min(e);
                }
            }
            assert!(d <= best + 1e-9 && best - d < 1e-3, "{p:?}: {d} vs {best}");
        }
    }

    #[test]
    fn rays_hit_the_surface_from_outside_and_leave_it_from_inside() {
        let s = ball();
        let ray = Ray::new(Vector::new(0.05, -0.01, 0.5), Vector::new(0.0, 0.0, -1.0));
        let hit = s.cast_local_ray_and_get_normal(&ray, 10.0, true).unwrap();
        let q = to_f64(ray.point_at(hit.time_of_impact));
        assert!(on_surface(&s, q).abs() < 1e-5, "{q:?}");
        assert!(hit.normal.z > 0.0);
        // Missing rays miss; a ray from the centre leaves at the long semi-axis.
        let miss = Ray::new(Vector::new(0.2, 0.0, 0.5), Vector::new(0.0, 0.0, -1.0));
        assert!(s.cast_local_ray(&miss, 10.0, true).is_none());
        let out = Ray::new(Vector::ZERO, Vector::new(1.0, 0.0, 0.0));
        assert_eq!(s.cast_local_ray(&out, 10.0, true), Some(0.0));
        let t = s.cast_local_ray(&out, 10.0, false).unwrap();
        assert!((t - 0.07).abs() < 1e-6, "{t}");
    }

    #[test]
    fn support_points_are_the_farthest_along_their_direction() {
        let s = ball();
        for k in 0..50 {
            let (u, v) = (k as f64 * 0.37, k as f64 * 1.13);
            let d = Vector::new(
                (u.sin() * v.cos()) as Real,
                (u.sin() * v.sin()) as Real,
                u.cos() as Real,
            );
            let p = to_f64(s.local_support_point(d));
            assert!(on_surface(&s, p).abs() < 1e-5);
            let dp = p[0] * d.x as f64 + p[1] * d.y as f64 + p[2] * d.z as f64;
            let support = ((s.a * d.x as f64).powi(2)
                + (s.b * d.y as f64).powi(2)
                + (s.b * d.z as f64).powi(2))
            .sqrt();
            assert!((dp - support).abs() < 1e-6);
        }
    }
}

//! The face geometries a CAD nominal can have, evaluated with their first
//! and second derivatives, and the closest point on each (the foot of a
//! measured point).
//!
//! Parameterisations and normals are those of ISO 10303-42, in a placement
//! `(o, x, y, z)` (AXIS2_PLACEMENT_3D, `y = z × x`):
//!
//! | surface | S(u, v) | normal S_u × S_v |
//! |---|---|---|
//! | PLANE | o + u x + v y | z, the axis |
//! | CYLINDRICAL_SURFACE | o + R (cos u x + sin u y) + v z | radially outward |
//! | CONICAL_SURFACE | o + (R + v tan α)(cos u x + sin u y) + v z | away from the axis |
//! | SPHERICAL_SURFACE | o + R cos v (cos u x + sin u y) + R sin v z | outward |
//! | B_SPLINE_SURFACE_WITH_KNOTS | Σ N_a(u) N_b(v) w_ab P_ab / Σ N_a N_b w_ab | S_u × S_v, `a` the outer index of the control points |
//!
//! The analytic surfaces have closed-form closest points (a cone's foot
//! beyond its apex is the apex: one nappe, the side of R). A NURBS foot is
//! Newton's iteration on the orthogonality conditions (P&T §6.1), as the
//! fit's own projection, clamped to the knot domain, started from the
//! nearest point of a sample grid or from a neighbour's foot. The basis
//! functions and their derivatives are `surface::bspline`'s.

use crate::surface::bspline::{SurfaceDerivs, MAX_DEGREE};
use crate::surface::KnotVector;
use crate::util::vec3::{cross, dot, norm, normalise as unit, sub};

/// An AXIS2_PLACEMENT_3D: origin and a right-handed orthonormal frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    pub origin: [f64; 3],
    pub x: [f64; 3],
    pub y: [f64; 3],
    pub z: [f64; 3],
}

impl Frame {
    /// The frame of an axis `z` and a reference direction (ISO 10303-42's
    /// `build_axes`: x is the reference direction made orthogonal to z;
    /// without one, the first of X, Y, Z not parallel to the axis).
    pub fn new(
        origin: [f64; 3],
        axis: Option<[f64; 3]>,
        reference: Option<[f64; 3]>,
    ) -> Option<Frame> {
        let z = unit(axis.unwrap_or([0.0, 0.0, 1.0]))?;
        let orthogonal = |r: [f64; 3]| {
            let d = dot(r, z);
            unit([r[0] - d * z[0], r[1] - d * z[1], r[2] - d * z[2]])
        };
        let x = match reference.and_then(orthogonal) {
            Some(x) => x,
            None => [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
                .into_iter()
                .find_map(|r| (dot(r, z).abs() < 0.9).then(|| orthogonal(r)).flatten())?,
        };
        Some(Frame {
            origin,
            x,
            y: cross(z, x),
            z,
        })
    }

    /// Local coordinates of `p`.
    fn local(&self, p: [f64; 3]) -> [f64; 3] {
        let d = sub(p, self.origin);
        [dot(d, self.x), dot(d, self.y), dot(d, self.z)]
    }

    /// The world point of local coordinates.
    fn world(&self, l: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|a| self.origin[a] + l[0] * self.x[a] + l[1] * self.y[a] + l[2] * self.z[a])
    }

    fn direction(&self, l: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|a| l[0] * self.x[a] + l[1] * self.y[a] + l[2] * self.z[a])
    }
}

/// A (possibly rational) tensor-product B-spline on any knot domain.
#[derive(Clone, Debug, PartialEq)]
pub struct Nurbs {
    pub knots_u: KnotVector,
    pub knots_v: KnotVector,
    /// `(a, b)` at `a * ncv + b`, mm.
    pub control: Vec<[f64; 3]>,
    /// One positive weight per control point; `None`: all 1.
    pub weights: Option<Vec<f64>>,
}

/// A face's underlying (untrimmed) surface.
#[derive(Clone, Debug, PartialEq)]
pub enum Surface {
    Plane(Frame),
    Cylinder {
        frame: Frame,
        radius: f64,
    },
    Cone {
        frame: Frame,
        radius: f64,
        semi_angle: f64,
    },
    Sphere {
        frame: Frame,
        radius: f64,
    },
    Nurbs(Box<Nurbs>),
}

/// A point of a surface: parameters, position and unit normal `S_u × S_v`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurfacePoint {
    pub u: f64,
    pub v: f64,
    pub point: [f64; 3],
    pub normal: [f64; 3],
}

/// The parameter box of a surface (infinite where it is unbounded).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Domain {
    pub u: (f64, f64),
    pub v: (f64, f64),
    /// Whether u is an angle (2π-periodic).
    pub(crate) periodic_u: bool,
}

impl Surface {
    /// Which entity this is, for messages.
    pub fn entity(&self) -> &'static str {
        match self {
            Surface::Plane(_) => "PLANE",
            Surface::Cylinder { .. } => "CYLINDRICAL_SURFACE",
            Surface::Cone { .. } => "CONICAL_SURFACE",
            Surface::Sphere { .. } => "SPHERICAL_SURFACE",
            Surface::Nurbs(_) => "B_SPLINE_SURFACE_WITH_KNOTS",
        }
    }

    pub fn domain(&self) -> Domain {
        use std::f64::consts::{FRAC_PI_2, PI};
        let inf = (f64::NEG_INFINITY, f64::INFINITY);
        match self {
            Surface::Plane(_) => Domain {
                u: inf,
                v: inf,
                periodic_u: false,
            },
            Surface::Cylinder { .. } | Surface::Cone { .. } => Domain {
                u: (0.0, 2.0 * PI),
                v: inf,
                periodic_u: true,
            },
            Surface::Sphere { .. } => Domain {
                u: (0.0, 2.0 * PI),
                v: (-FRAC_PI_2, FRAC_PI_2),
                periodic_u: true,
            },
            Surface::Nurbs(n) => Domain {
                u: knot_domain(&n.knots_u),
                v: knot_domain(&n.knots_v),
                periodic_u: false,
            },
        }
    }

    /// The point and its derivatives up to second order at `(u, v)`.
    pub(crate) fn derivs(&self, u: f64, v: f64) -> SurfaceDerivs {
        match self {
            Surface::Plane(f) => SurfaceDerivs {
                s: f.world([u, v, 0.0]),
                su: f.x,
                sv: f.y,
                ..Default::default()
            },
            Surface::Cylinder { frame, radius } => revolved(frame, *radius, 0.0, u, v),
            Surface::Cone {
                frame,
                radius,
                semi_angle,
            } => revolved(frame, *radius, semi_angle.tan(), u, v),
            Surface::Sphere { frame, radius } => sphere(frame, *radius, u, v),
            Surface::Nurbs(n) => n.derivs(u, v),
        }
    }

    /// The point of parameters `(u, v)` with its unit normal (`None` where
    /// the surface is singular: a sphere's pole, a cone's apex).
    pub fn at(&self, u: f64, v: f64) -> Option<SurfacePoint> {
        let d = self.derivs(u, v);
        Some(SurfacePoint {
            u,
            v,
            point: d.s,
            normal: self.normal_at(u, v, &d)?,
        })
    }

    fn normal_at(&self, u: f64, v: f64, d: &SurfaceDerivs) -> Option<[f64; 3]> {
        match self {
            // The pole of a sphere: the radial direction is still the normal.
            Surface::Sphere { frame, .. } => {
                let (cu, su, cv, sv) = (u.cos(), u.sin(), v.cos(), v.sin());
                Some(frame.direction([cv * cu, cv * su, sv]))
            }
            _ => unit(cross(d.su, d.sv)),
        }
    }

    /// The closest point of the untrimmed surface to `p`, starting Newton
    /// (NURBS) from `start` if given.
    pub fn closest(&self, p: [f64; 3], start: Option<(f64, f64)>) -> Option<SurfacePoint> {
        match self {
            Surface::Plane(f) => {
                let l = f.local(p);
                Some(SurfacePoint {
                    u: l[0],
                    v: l[1],
                    point: f.world([l[0], l[1], 0.0]),
                    normal: f.z,
                })
            }
            Surface::Cylinder { frame, .. } => {
                let l = frame.local(p);
                self.at(angle(l[1], l[0]), l[2])
            }
            Surface::Cone {
                frame,
                radius,
                semi_angle,
            } => {
                let l = frame.local(p);
                let u = angle(l[1], l[0]);
                let rho = (l[0] * l[0] + l[1] * l[1]).sqrt();
                let (t, c2) = (semi_angle.tan(), semi_angle.cos().powi(2));
                let mut v = c2 * ((rho - radius) * t + l[2]);
                // Beyond the apex: the apex (its normal is that of the
                // generator through the point's azimuth).
                if radius + v * t < 0.0 && t != 0.0 {
                    v = -radius / t;
                }
                let d = self.derivs(u, v);
                let n = self.normal_at(u, v, &d).or_else(|| {
                    let e = frame.direction([u.cos(), u.sin(), -t]);
                    unit(e)
                })?;
                Some(SurfacePoint {
                    u,
                    v,
                    point: d.s,
                    normal: n,
                })
            }
            Surface::Sphere { frame, .. } => {
                let l = frame.local(p);
                let rho = (l[0] * l[0] + l[1] * l[1]).sqrt();
                let (u, v) = (angle(l[1], l[0]), l[2].atan2(rho));
                self.at(u, v)
            }
            Surface::Nurbs(n) => n.closest(p, start),
        }
    }
}

/// `atan2(y, x)` in [0, 2π).
fn angle(y: f64, x: f64) -> f64 {
    let a = y.atan2(x);
    if a < 0.0 {
        a + 2.0 * std::f64::consts::PI
    } else {
        a
    }
}

/// A cylinder (t = 0) or cone (t = tan α): ρ(v) = R + v t.
fn revolved(f: &Frame, r: f64, t: f64, u: f64, v: f64) -> SurfaceDerivs {
    let (c, s) = (u.cos(), u.sin());
    let rho = r + v * t;
    SurfaceDerivs {
        s: f.world([rho * c, rho * s, v]),
        su: f.direction([-rho * s, rho * c, 0.0]),
        sv: f.direction([t * c, t * s, 1.0]),
        suu: f.direction([-rho * c, -rho * s, 0.0]),
        suv: f.direction([-t * s, t * c, 0.0]),
        svv: [0.0; 3],
    }
}

fn sphere(f: &Frame, r: f64, u: f64, v: f64) -> SurfaceDerivs {
    let (cu, su, cv, sv) = (u.cos(), u.sin(), v.cos(), v.sin());
    SurfaceDerivs {
        s: f.world([r * cv * cu, r * cv * su, r * sv]),
        su: f.direction([-r * cv * su, r * cv * cu, 0.0]),
        sv: f.direction([-r * sv * cu, -r * sv * su, r * cv]),
        suu: f.direction([-r * cv * cu, -r * cv * su, 0.0]),
        suv: f.direction([r * sv * su, -r * sv * cu, 0.0]),
        svv: f.direction([-r * cv * cu, -r * cv * su, -r * sv]),
    }
}

/// The parameter interval `[t_p, t_n]` a knot vector defines (clamped or
/// not).
pub(crate) fn knot_domain(k: &KnotVector) -> (f64, f64) {
    (k.knots()[k.degree()], k.knots()[k.n_ctrl()])
}

/// Samples per direction of the grid Newton starts from without a start.
const SAMPLES: usize = 24;

impl Nurbs {
    pub fn ncv(&self) -> usize {
        self.knots_v.n_ctrl()
    }

    /// Point and derivatives up to second order (P&T A3.6 on the
    /// homogeneous points, then the quotient rule of A4.4).
    pub(crate) fn derivs(&self, u: f64, v: f64) -> SurfaceDerivs {
        let (p, q) = (self.knots_u.degree(), self.knots_v.degree());
        let su = self.knots_u.find_span(u);
        let sv = self.knots_v.find_span(v);
        let mut du = [[0.0; MAX_DEGREE + 1]; 3];
        let mut dv = [[0.0; MAX_DEGREE + 1]; 3];
        self.knots_u.basis_derivs2(su, u, &mut du);
        self.knots_v.basis_derivs2(sv, v, &mut dv);
        let ncv = self.ncv();
        // Homogeneous sums: [x w, y w, z w, w] and their derivatives
        // (index: 0 value, 1 u, 2 v, 3 uu, 4 uv, 5 vv).
        let mut h = [[0.0f64; 4]; 6];
        for r in 0..=p {
            let a = su - p + r;
            let mut t = [[0.0f64; 4]; 3];
            for c in 0..=q {
                let k = a * ncv + sv - q + c;
                let w = self.weights.as_ref().map_or(1.0, |w| w[k]);
                let cp = self.control[k];
                let hp = [cp[0] * w, cp[1] * w, cp[2] * w, w];
                for d in 0..3 {
                    for e in 0..4 {
                        t[d][e] += dv[d][c] * hp[e];
                    }
                }
            }
            for e in 0..4 {
                h[0][e] += du[0][r] * t[0][e];
                h[1][e] += du[1][r] * t[0][e];
                h[2][e] += du[0][r] * t[1][e];
                h[3][e] += du[2][r] * t[0][e];
                h[4][e] += du[1][r] * t[1][e];
                h[5][e] += du[0][r] * t[2][e];
            }
        }
        let w = h[0][3];
        let a = |k: usize| [h[k][0], h[k][1], h[k][2]];
        let s = a(0).map(|x| x / w);
        let quot = |num: [f64; 3], terms: &[(f64, [f64; 3])]| {
            let mut out = num;
            for (c, v) in terms {
                for d in 0..3 {
                    out[d] -= c * v[d];
                }
            }
            out.map(|x| x / w)
        };
        let su_ = quot(a(1), &[(h[1][3], s)]);
        let sv_ = quot(a(2), &[(h[2][3], s)]);
        SurfaceDerivs {
            s,
            su: su_,
            sv: sv_,
            suu: quot(a(3), &[(2.0 * h[1][3], su_), (h[3][3], s)]),
            suv: quot(a(4), &[(h[1][3], sv_), (h[2][3], su_), (h[4][3], s)]),
            svv: quot(a(5), &[(2.0 * h[2][3], sv_), (h[5][3], s)]),
        }
    }

    /// Newton's closest point from `start`, or from the nearest of a
    /// `SAMPLES`² grid over the domain.
    pub fn closest(&self, p: [f64; 3], start: Option<(f64, f64)>) -> Option<SurfacePoint> {
        let (u0, u1) = knot_domain(&self.knots_u);
        let (v0, v1) = knot_domain(&self.knots_v);
        let (u, v) = start.unwrap_or_else(|| {
            let mut best = (f64::INFINITY, (u0, v0));
            for i in 0..=SAMPLES {
                for j in 0..=SAMPLES {
                    let u = u0 + (u1 - u0) * i as f64 / SAMPLES as f64;
                    let v = v0 + (v1 - v0) * j as f64 / SAMPLES as f64;
                    let e = sub(self.derivs(u, v).s, p);
                    let d2 = dot(e, e);
                    if d2 < best.0 {
                        best = (d2, (u, v));
                    }
                }
            }
            best.1
        });
        let (u, v, d) = newton(self, p, (u, v), ((u0, u1), (v0, v1)));
        let normal = unit(cross(d.su, d.sv))?;
        Some(SurfacePoint {
            u,
            v,
            point: d.s,
            normal,
        })
    }
}

/// The closest point by Newton on `(S − p)·S_u = (S − p)·S_v = 0`, each step
/// clamped to the box and halved until the distance does not grow (the
/// safeguard of `surface::fit::project_point`, on any domain).
fn newton(
    s: &Nurbs,
    p: [f64; 3],
    start: (f64, f64),
    bounds: ((f64, f64), (f64, f64)),
) -> (f64, f64, SurfaceDerivs) {
    let clamp = |u: f64, v: f64| {
        (
            u.clamp(bounds.0 .0, bounds.0 .1),
            v.clamp(bounds.1 .0, bounds.1 .1),
        )
    };
    let (mut u, mut v) = clamp(start.0, start.1);
    let mut d = s.derivs(u, v);
    let mut e = sub(d.s, p);
    let mut dist2 = dot(e, e);
    for _ in 0..40 {
        let f = dot(d.su, e);
        let g = dot(d.sv, e);
        let j11 = dot(d.su, d.su) + dot(e, d.suu);
        let j12 = dot(d.su, d.sv) + dot(e, d.suv);
        let j22 = dot(d.sv, d.sv) + dot(e, d.svv);
        let det = j11 * j22 - j12 * j12;
        let (mut du, mut dv) = if det > 0.0 && j11 > 0.0 {
            (-(j22 * f - j12 * g) / det, -(j11 * g - j12 * f) / det)
        } else {
            let g11 = dot(d.su, d.su);
            let g12 = dot(d.su, d.sv);
            let g22 = dot(d.sv, d.sv);
            let gdet = g11 * g22 - g12 * g12;
            if !(gdet > 0.0) {
                break;
            }
            (-(g22 * f - g12 * g) / gdet, -(g11 * g - g12 * f) / gdet)
        };
        // A step this short is inside Newton's quadratic convergence, where
        // the distance's rounding (ulp of the coordinates times the
        // distance) can no longer tell better from worse: taken as it is.
        let length = norm([0, 1, 2].map(|a| du * d.su[a] + dv * d.sv[a]));
        if length < 1e-7 {
            let (un, vn) = clamp(u + du, v + dv);
            d = s.derivs(un, vn);
            u = un;
            v = vn;
            if length < 1e-13 {
                break;
            }
            e = sub(d.s, p);
            dist2 = dot(e, e);
            continue;
        }
        let mut accepted = false;
        for _ in 0..30 {
            let (un, vn) = clamp(u + du, v + dv);
            let dn = s.derivs(un, vn);
            let en = sub(dn.s, p);
            let dist2n = dot(en, en);
            if dist2n <= dist2 {
                let moved = (un - u).abs() + (vn - v).abs();
                let step = norm([0, 1, 2].map(|a| (un - u) * d.su[a] + (vn - v) * d.sv[a]));
                u = un;
                v = vn;
                d = dn;
                e = en;
                dist2 = dist2n;
                accepted = moved > 0.0 && step > 1e-11;
                break;
            }
            du *= 0.5;
            dv *= 0.5;
        }
        if !accepted {
            break;
        }
    }
    (u, v, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> Frame {
        Frame::new(
            [1.0, -2.0, 0.5],
            Some([0.0, 0.6, 0.8]),
            Some([1.0, 0.0, 0.0]),
        )
        .unwrap()
    }

    fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
        (0..3).all(|k| (a[k] - b[k]).abs() <= tol)
    }

    #[test]
    fn analytic_feet_lie_on_the_surface_along_its_outward_normal() {
        let surfaces = [
            Surface::Plane(frame()),
            Surface::Cylinder {
                frame: frame(),
                radius: 5.0,
            },
            Surface::Cone {
                frame: frame(),
                radius: 5.0,
                semi_angle: 0.3,
            },
            Surface::Sphere {
                frame: frame(),
                radius: 5.0,
            },
        ];
        for s in &surfaces {
            for &(u, v) in &[(0.3, 0.7), (2.0, -1.1), (4.5, 0.2)] {
                let q = s.at(u, v).unwrap();
                // A point 0.25 mm outside along the normal has q as its foot
                // and that distance as its signed residual.
                let p = [0, 1, 2].map(|a| q.point[a] + 0.25 * q.normal[a]);
                let f = s.closest(p, None).unwrap();
                assert!(
                    close(f.point, q.point, 1e-12),
                    "{}: {f:?} {q:?}",
                    s.entity()
                );
                assert!((dot(sub(p, f.point), f.normal) - 0.25).abs() < 1e-12);
                // Outward: away from the axis or centre.
                if !matches!(s, Surface::Plane(_)) {
                    let l = frame().local(q.point);
                    let radial = frame().direction([l[0], l[1], 0.0]);
                    assert!(dot(radial, q.normal) > 0.0, "{}", s.entity());
                }
            }
        }
    }

    #[test]
    fn rational_derivatives_match_central_differences() {
        // A quarter circle times a line: weights 1, √½, 1.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let n = Nurbs {
            knots_u: KnotVector::new(2, vec![0.0, 0.0, 0.0, 2.0, 2.0, 2.0]),
            knots_v: KnotVector::new(1, vec![-1.0, -1.0, 3.0, 3.0]),
            control: vec![
                [4.0, 0.0, 0.0],
                [4.0, 0.0, 1.0],
                [4.0, 4.0, 0.0],
                [4.0, 4.0, 1.0],
                [0.0, 4.0, 0.0],
                [0.0, 4.0, 1.0],
            ],
            weights: Some(vec![1.0, 1.0, h, h, 1.0, 1.0]),
        };
        let e = 1e-6;
        for &(u, v) in &[(0.3, 0.1), (1.2, 2.5), (1.9, -0.7)] {
            let d = n.derivs(u, v);
            // On the circle of radius 4 about the z axis.
            assert!((d.s[0].hypot(d.s[1]) - 4.0).abs() < 1e-12);
            let f = |u: f64, v: f64| n.derivs(u, v);
            for a in 0..3 {
                let su = (f(u + e, v).s[a] - f(u - e, v).s[a]) / (2.0 * e);
                let sv = (f(u, v + e).s[a] - f(u, v - e).s[a]) / (2.0 * e);
                let suu = (f(u + e, v).su[a] - f(u - e, v).su[a]) / (2.0 * e);
                let suv = (f(u, v + e).su[a] - f(u, v - e).su[a]) / (2.0 * e);
                assert!((d.su[a] - su).abs() < 1e-7 && (d.sv[a] - sv).abs() < 1e-7);
                assert!((d.suu[a] - suu).abs() < 1e-6 && (d.suv[a] - suv).abs() < 1e-6);
            }
            let q = n.closest([6.0 * (u * 0.7).cos(), 6.0 * (u * 0.7).sin(), 0.5], None);
            let q = q.unwrap();
            assert!((q.point[0].hypot(q.point[1]) - 4.0).abs() < 1e-10, "{q:?}");
        }
    }
}

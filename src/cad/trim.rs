//! Whether a foot on a face's untrimmed surface lies within the face's
//! edge loops, and by how much it lies outside.
//!
//! Each loop is a polyline along its edges ([`super::step::geometry`]);
//! its points are taken into the surface's parameters by the closest
//! point, each from the last (on an angular direction the angle is
//! unwrapped, so a loop across the seam stays one polygon). The test is
//! then in parameters:
//!
//! - a loop that closes in parameters is a polygon: the face's outer loop
//!   (the FACE_OUTER_BOUND, else the one of the largest area) holds the
//!   face, every other one is a hole;
//! - a loop that goes once around an angular direction (a cylinder's or
//!   cone's circle, a sphere's parallel) bounds a band: the face is on the
//!   side to the left of the loop seen from the face's normal (ISO
//!   10303-42's orientation of a face's bounds: u to the right, v up when
//!   the normal is `S_u × S_v`, the other way round when `same_sense` is
//!   false); with no closed loop, only these bound the face.
//!
//! A foot outside is measured in space: its distance to the nearest loop
//! polyline (mm), which the reference compares with the lattice spacing.

use super::surfaces::Surface;
use crate::util::vec3::{cross, dot, sub};
use std::f64::consts::TAU;

/// One bound of a face: its points in space, in the bound's sense.
#[derive(Clone, Debug, PartialEq)]
pub struct Loop {
    /// A FACE_OUTER_BOUND.
    pub(crate) outer: bool,
    pub points: Vec<[f64; 3]>,
}

/// A polygon in parameters with its bounding box.
#[derive(Clone, Debug, PartialEq)]
struct Polygon {
    uv: Vec<(f64, f64)>,
    min: (f64, f64),
    max: (f64, f64),
}

impl Polygon {
    fn new(uv: Vec<(f64, f64)>) -> Polygon {
        let mut min = (f64::INFINITY, f64::INFINITY);
        let mut max = (f64::NEG_INFINITY, f64::NEG_INFINITY);
        for &(u, v) in &uv {
            min = (min.0.min(u), min.1.min(v));
            max = (max.0.max(u), max.1.max(v));
        }
        Polygon { uv, min, max }
    }

    /// Even-odd ray casting along +u.
    fn contains(&self, (u, v): (f64, f64)) -> bool {
        if u < self.min.0 || u > self.max.0 || v < self.min.1 || v > self.max.1 {
            return false;
        }
        let n = self.uv.len();
        let mut inside = false;
        for k in 0..n {
            let (a, b) = (self.uv[k], self.uv[(k + 1) % n]);
            if (a.1 > v) != (b.1 > v) {
                let cross = a.0 + (v - a.1) / (b.1 - a.1) * (b.0 - a.0);
                if u < cross {
                    inside = !inside;
                }
            }
        }
        inside
    }

    /// Twice the signed area (positive: counterclockwise).
    fn area2(&self) -> f64 {
        let n = self.uv.len();
        (0..n)
            .map(|k| {
                let (a, b) = (self.uv[k], self.uv[(k + 1) % n]);
                a.0 * b.1 - b.0 * a.1
            })
            .sum()
    }
}

/// A face's bounds in its surface's parameters, and in space.
#[derive(Clone, Debug, PartialEq)]
pub struct Trim {
    /// The surface's u is an angle.
    periodic: bool,
    /// The loop holding the face, if one closes in parameters.
    outer: Option<Polygon>,
    holes: Vec<Polygon>,
    /// Loops around the angular direction, each closed on the face's side
    /// by a far edge: a point inside it is on the face's side of that loop.
    bands: Vec<Polygon>,
    /// The loops' segments in space.
    segments: Vec<([f64; 3], [f64; 3])>,
    /// The loops as closed polylines in space, in their sense.
    loops: Vec<Vec<[f64; 3]>>,
    /// Decide inside by the side of the nearest edge (a sphere's or a
    /// cone's parameters are singular at a pole or apex, where loops in
    /// parameters are not polygons).
    by_edges: bool,
}

/// A v beyond any face (mm or rad): the far edge of a band's polygon.
const FAR: f64 = 1e12;

impl Trim {
    /// The trim of `loops` on `surface`.
    pub fn new(surface: &Surface, same_sense: bool, loops: Vec<Loop>) -> Result<Trim, String> {
        let periodic = surface.domain().periodic_u;
        let by_edges = matches!(surface, Surface::Sphere { .. } | Surface::Cone { .. });
        let mut closed: Vec<(bool, Polygon)> = Vec::new();
        let mut bands = Vec::new();
        let mut segments = Vec::new();
        let mut polylines = Vec::new();
        for l in loops {
            if l.points.len() < 2 {
                continue;
            }
            for w in l.points.windows(2) {
                segments.push((w[0], w[1]));
            }
            polylines.push(l.points.clone());
            if by_edges {
                continue;
            }
            let uv = parameters(surface, &l.points)?;
            let net = uv[uv.len() - 1].0 - uv[0].0;
            if periodic && net.abs() > std::f64::consts::PI {
                // Left of the loop: larger v when going towards +u with the
                // normal S_u × S_v.
                let up = (net > 0.0) == same_sense;
                let far = if up { FAR } else { -FAR };
                let (first, last) = (uv[0], uv[uv.len() - 1]);
                let mut poly = uv;
                poly.push((last.0, far));
                poly.push((first.0, far));
                bands.push(Polygon::new(poly));
            } else {
                closed.push((l.outer, Polygon::new(uv)));
            }
        }
        let outer = match bands.is_empty() {
            false => None,
            true => closed.iter().position(|(o, _)| *o).or_else(|| {
                (0..closed.len()).max_by(|&a, &b| {
                    closed[a]
                        .1
                        .area2()
                        .abs()
                        .total_cmp(&closed[b].1.area2().abs())
                })
            }),
        };
        let outer = outer.map(|k| closed.remove(k).1);
        Ok(Trim {
            periodic,
            outer,
            holes: closed.into_iter().map(|(_, p)| p).collect(),
            bands,
            segments,
            loops: polylines,
            by_edges,
        })
    }

    /// Whether parameters `(u, v)` are within the face.
    pub fn contains(&self, (u, v): (f64, f64)) -> bool {
        let shifts: &[f64] = match self.periodic {
            true => &[0.0, TAU, -TAU, 2.0 * TAU, -2.0 * TAU],
            false => &[0.0],
        };
        let any = |p: &Polygon| shifts.iter().any(|s| p.contains((u + s, v)));
        self.outer.as_ref().is_none_or(any)
            && !self.holes.iter().any(any)
            && self.bands.iter().all(any)
    }

    /// 0 for a foot within the face, else its distance (mm) to the nearest
    /// edge of the face.
    pub fn outside_mm(&self, point: [f64; 3], uv: (f64, f64), normal: [f64; 3]) -> f64 {
        if self.segments.is_empty() {
            return 0.0;
        }
        if self.by_edges {
            return self.outside_by_edges(point, normal);
        }
        if self.contains(uv) {
            return 0.0;
        }
        self.distance_to_edges(point)
    }

    /// Inside when the foot is on the face's side of its nearest edge: to
    /// the left of the loop seen from the face's normal (at a corner, of
    /// both edges for a convex one, of either for a reflex one).
    fn outside_by_edges(&self, q: [f64; 3], normal: [f64; 3]) -> f64 {
        let mut best = (f64::INFINITY, 0usize, 0usize, 0.0f64);
        for (l, pts) in self.loops.iter().enumerate() {
            for k in 0..pts.len() - 1 {
                let (d2, t) = segment_parameter(q, pts[k], pts[k + 1]);
                if d2 < best.0 {
                    best = (d2, l, k, t);
                }
            }
        }
        let (d2, l, k, t) = best;
        let pts = &self.loops[l];
        let n = pts.len() - 1;
        let left = |k: usize| {
            let (a, b) = (pts[k], pts[k + 1]);
            let m = cross(normal, sub(b, a));
            let c = [0, 1, 2].map(|i| a[i] + t.clamp(0.0, 1.0) * (b[i] - a[i]));
            (dot(sub(q, c), m), sub(b, a))
        };
        let inside = match t {
            t if t > 0.0 && t < 1.0 => left(k).0 >= 0.0,
            _ => {
                // The corner at the segment's start or end, with the segment
                // before or after it (the loop is closed: point n is point 0).
                let (k1, k2) = if t <= 0.0 {
                    ((k + n - 1) % n, k)
                } else {
                    (k, (k + 1) % n)
                };
                let (s1, d1) = side_at(q, pts[k1], pts[k1 + 1], normal);
                let (s2, d2_) = side_at(q, pts[k2], pts[k2 + 1], normal);
                let convex = dot(cross(d1, d2_), normal) >= 0.0;
                match convex {
                    true => s1 >= 0.0 && s2 >= 0.0,
                    false => s1 >= 0.0 || s2 >= 0.0,
                }
            }
        };
        if inside {
            0.0
        } else {
            d2.sqrt()
        }
    }

    /// The mean of the loops' segment midpoints, weighted by length (the
    /// centroid of the face's edges); `None` without loops.
    pub fn centroid(&self) -> Option<[f64; 3]> {
        let (mut c, mut total) = ([0.0; 3], 0.0);
        for &(a, b) in &self.segments {
            let d = sub(b, a);
            let w = dot(d, d).sqrt();
            for k in 0..3 {
                c[k] += w * 0.5 * (a[k] + b[k]);
            }
            total += w;
        }
        (total > 0.0).then(|| c.map(|x| x / total))
    }

    /// The distance of `p` to the nearest loop segment (infinite without).
    pub(crate) fn distance_to_edges(&self, p: [f64; 3]) -> f64 {
        self.segments
            .iter()
            .map(|&(a, b)| segment_distance2(p, a, b))
            .fold(f64::INFINITY, f64::min)
            .sqrt()
    }
}

/// The closest-point parameters of a loop's points, each started from the
/// last, angles unwrapped.
fn parameters(surface: &Surface, points: &[[f64; 3]]) -> Result<Vec<(f64, f64)>, String> {
    let periodic = surface.domain().periodic_u;
    let mut uv: Vec<(f64, f64)> = Vec::with_capacity(points.len());
    for p in points {
        let start = uv.last().copied();
        let f = surface
            .closest(*p, start)
            .ok_or("an edge passes through a singular point of its surface")?;
        let mut u = f.u;
        if let (true, Some((last, _))) = (periodic, start) {
            u += TAU * ((last - u) / TAU).round();
        }
        uv.push((u, f.v));
    }
    Ok(uv)
}

/// Which side of the line of segment `ab` point `q` is on, seen from
/// `normal` (positive: left), and the segment's direction.
fn side_at(q: [f64; 3], a: [f64; 3], b: [f64; 3], normal: [f64; 3]) -> (f64, [f64; 3]) {
    let d = sub(b, a);
    (dot(sub(q, a), cross(normal, d)), d)
}

/// The squared distance of `p` to segment `ab` and the parameter of its
/// nearest point (unclamped ends are 0 and 1).
fn segment_parameter(p: [f64; 3], a: [f64; 3], b: [f64; 3]) -> (f64, f64) {
    let ab = sub(b, a);
    let len2 = dot(ab, ab);
    let t = match len2 > 0.0 {
        true => (dot(sub(p, a), ab) / len2).clamp(0.0, 1.0),
        false => 0.0,
    };
    let q = [0, 1, 2].map(|k| a[k] + t * ab[k]);
    let d = sub(p, q);
    (dot(d, d), t)
}

fn segment_distance2(p: [f64; 3], a: [f64; 3], b: [f64; 3]) -> f64 {
    let ab = sub(b, a);
    let len2 = dot(ab, ab);
    let t = match len2 > 0.0 {
        true => (dot(sub(p, a), ab) / len2).clamp(0.0, 1.0),
        false => 0.0,
    };
    let q = [0, 1, 2].map(|k| a[k] + t * ab[k]);
    let d = sub(p, q);
    dot(d, d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cad::surfaces::Frame;

    fn frame() -> Frame {
        Frame::new([0.0; 3], None, None).unwrap()
    }

    #[test]
    fn a_square_with_a_hole_on_a_plane_holds_what_is_between() {
        let square = |h: f64| {
            vec![
                [-h, -h, 0.0],
                [h, -h, 0.0],
                [h, h, 0.0],
                [-h, h, 0.0],
                [-h, -h, 0.0],
            ]
        };
        let mut hole = square(1.0);
        hole.reverse();
        let loops = vec![
            Loop {
                outer: true,
                points: square(3.0),
            },
            Loop {
                outer: false,
                points: hole,
            },
        ];
        let t = Trim::new(&Surface::Plane(frame()), true, loops).unwrap();
        assert!(t.contains((2.0, 0.0)) && !t.contains((0.0, 0.0)) && !t.contains((4.0, 0.0)));
        assert_eq!(
            t.outside_mm([5.0, 0.0, 0.0], (5.0, 0.0), [0.0, 0.0, 1.0]),
            2.0
        );
        assert_eq!(
            t.outside_mm([0.5, 0.0, 0.0], (0.5, 0.0), [0.0, 0.0, 1.0]),
            0.5
        );
    }

    #[test]
    fn two_circles_on_a_cylinder_hold_the_band_between_them_across_the_seam() {
        let circle = |z: f64, ccw: bool| -> Vec<[f64; 3]> {
            (0..=72)
                .map(|k| {
                    let t = (k as f64 / 72.0) * TAU * if ccw { 1.0 } else { -1.0 } + 0.5;
                    [2.0 * t.cos(), 2.0 * t.sin(), z]
                })
                .collect()
        };
        let cyl = Surface::Cylinder {
            frame: frame(),
            radius: 2.0,
        };
        // The bottom circle runs towards +u (face above it), the top one
        // back (face below it).
        let loops = vec![
            Loop {
                outer: true,
                points: circle(0.0, true),
            },
            Loop {
                outer: false,
                points: circle(5.0, false),
            },
        ];
        let t = Trim::new(&cyl, true, loops).unwrap();
        for u in [0.0, 0.3, 3.0, 6.2] {
            assert!(t.contains((u, 2.5)), "u {u}");
            assert!(!t.contains((u, -0.5)) && !t.contains((u, 5.5)), "u {u}");
        }
        // 1 mm above the top circle, within the chords' sagitta (5° steps
        // on R 2 mm: 2 µm).
        assert!((t.outside_mm([2.0, 0.0, 6.0], (0.0, 6.0), [1.0, 0.0, 0.0]) - 1.0).abs() < 1e-5);
    }
}

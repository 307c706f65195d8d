//! A freeform face known in closed form, written as STEP and STL by the
//! tests themselves: `x = 30 u`, `y = 21 v`, `z = f(u, v)` a polynomial of
//! degree 3 in each of u, v with 4 mm of sag. Its B-spline control points
//! are the polynomial's blossoms at the knots (Marsden's identity), so the
//! B-spline is the polynomial exactly, and the tests evaluate the surface,
//! its derivatives and normals from the polynomial, never through
//! freeformd's spline code. The rational variant multiplies numerator and
//! denominator by a positive weight polynomial `w(u, v)` of degree (2, 1):
//! a degree-(5, 4) NURBS with non-trivial weights that is the same surface.
//!
//! Include with `#[path = "common/freeform.rs"] mod freeform;`.
#![allow(dead_code)]

use std::fmt::Write as _;

pub const LX: f64 = 30.0;
pub const LY: f64 = 21.0;

/// A polynomial `Σ c[a][b] u^a v^b`.
#[derive(Clone, Debug, PartialEq)]
pub struct Poly(pub Vec<Vec<f64>>);

impl Poly {
    pub fn zero(du: usize, dv: usize) -> Poly {
        Poly(vec![vec![0.0; dv + 1]; du + 1])
    }
    fn du(&self) -> usize {
        self.0.len() - 1
    }
    fn dv(&self) -> usize {
        self.0[0].len() - 1
    }
    pub fn mul(&self, o: &Poly) -> Poly {
        let mut r = Poly::zero(self.du() + o.du(), self.dv() + o.dv());
        for (a, row) in self.0.iter().enumerate() {
            for (b, c) in row.iter().enumerate() {
                for (e, orow) in o.0.iter().enumerate() {
                    for (f, d) in orow.iter().enumerate() {
                        r.0[a + e][b + f] += c * d;
                    }
                }
            }
        }
        r
    }
    pub fn add(&self, o: &Poly) -> Poly {
        let mut r = Poly::zero(self.du().max(o.du()), self.dv().max(o.dv()));
        for p in [self, o] {
            for (a, row) in p.0.iter().enumerate() {
                for (b, c) in row.iter().enumerate() {
                    r.0[a][b] += c;
                }
            }
        }
        r
    }
    pub fn scale(&self, k: f64) -> Poly {
        Poly(
            self.0
                .iter()
                .map(|r| r.iter().map(|c| c * k).collect())
                .collect(),
        )
    }
    /// The value and the partial derivatives (∂u, ∂v).
    pub fn eval(&self, u: f64, v: f64) -> (f64, f64, f64) {
        let (mut f, mut fu, mut fv) = (0.0, 0.0, 0.0);
        for (a, row) in self.0.iter().enumerate() {
            for (b, c) in row.iter().enumerate() {
                let (ua, vb) = (u.powi(a as i32), v.powi(b as i32));
                f += c * ua * vb;
                if a > 0 {
                    fu += c * a as f64 * u.powi(a as i32 - 1) * vb;
                }
                if b > 0 {
                    fv += c * b as f64 * ua * v.powi(b as i32 - 1);
                }
            }
        }
        (f, fu, fv)
    }
    /// The blossom at `tu` (degree `tu.len()` in u) and `tv`.
    pub fn blossom(&self, tu: &[f64], tv: &[f64]) -> f64 {
        let mut s = 0.0;
        for (a, row) in self.0.iter().enumerate() {
            for (b, c) in row.iter().enumerate() {
                if *c != 0.0 {
                    s += c * symmetric(tu, a) * symmetric(tv, b);
                }
            }
        }
        s
    }
}

/// The blossom of t^k in degree n: e_k(t_1..t_n) / C(n, k).
fn symmetric(t: &[f64], k: usize) -> f64 {
    let n = t.len();
    assert!(k <= n, "degree too low for the polynomial");
    // e_k by the recurrence over the variables.
    let mut e = vec![0.0; n + 1];
    e[0] = 1.0;
    for &x in t {
        for j in (1..=n).rev() {
            e[j] += e[j - 1] * x;
        }
    }
    let binom = (0..k).fold(1.0, |acc, i| acc * (n - i) as f64 / (i + 1) as f64);
    e[k] / binom
}

/// `(s)^k` with s = 2t − 1, as a polynomial in u (`along_u`) or v.
fn shifted_power(k: usize, along_u: bool) -> Poly {
    let mut p = Poly(vec![vec![1.0]]);
    let s = match along_u {
        true => Poly(vec![vec![-1.0], vec![2.0]]),
        false => Poly(vec![vec![-1.0, 2.0]]),
    };
    for _ in 0..k {
        p = p.mul(&s);
    }
    p
}

/// The height: 4 mm of sag along x and 1 mm along y, a cubic, a twist
/// and a cubic-by-quadratic term (every rigid motion is well determined
/// by the face's shape).
pub fn height() -> Poly {
    let s = |k| shifted_power(k, true);
    let t = |k| shifted_power(k, false);
    let one = Poly(vec![vec![1.0]]);
    one.add(&s(2).scale(-1.0))
        .scale(4.0)
        .add(&s(3).scale(0.6))
        .add(&s(1).mul(&t(1)).scale(0.3))
        .add(&t(2).scale(1.0))
        .add(&s(2).mul(&t(3)).scale(0.15))
}

/// x, y, z as polynomials.
pub fn coordinates() -> [Poly; 3] {
    [
        Poly(vec![vec![0.0], vec![LX]]),
        Poly(vec![vec![0.0, LY]]),
        height(),
    ]
}

/// The weight of the rational variant: 1 + 0.5 u (1 − u) + 0.25 v.
pub fn weight() -> Poly {
    Poly(vec![vec![1.0, 0.25], vec![0.5, 0.0], vec![-0.5, 0.0]])
}

/// The surface point, its tangents and unit normal `S_u × S_v` at (u, v),
/// from the polynomials.
pub fn exact(u: f64, v: f64) -> ([f64; 3], [f64; 3], [f64; 3], [f64; 3]) {
    let c = coordinates();
    let e: Vec<(f64, f64, f64)> = c.iter().map(|p| p.eval(u, v)).collect();
    let s = [e[0].0, e[1].0, e[2].0];
    let su = [e[0].1, e[1].1, e[2].1];
    let sv = [e[0].2, e[1].2, e[2].2];
    let n = cross(su, sv);
    let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    (s, su, sv, n.map(|x| x / l))
}

pub fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// A B-spline's degrees, knots (with multiplicities) and control net.
pub struct Spline {
    pub p: usize,
    pub q: usize,
    pub knots_u: Vec<(f64, usize)>,
    pub knots_v: Vec<(f64, usize)>,
    /// `[a][b]`: point (mm) and weight.
    pub net: Vec<Vec<([f64; 3], f64)>>,
    pub rational: bool,
}

fn expand(k: &[(f64, usize)]) -> Vec<f64> {
    k.iter()
        .flat_map(|&(x, m)| std::iter::repeat_n(x, m))
        .collect()
}

/// The face as a B-spline: degree 3 × 3 on non-uniform knots, or the
/// rational degree 5 × 4 variant.
pub fn spline(rational: bool) -> Spline {
    let (p, q, ku, kv) = match rational {
        false => (
            3,
            3,
            vec![(0.0, 4), (0.3, 1), (0.55, 1), (1.0, 4)],
            vec![(0.0, 4), (0.5, 1), (1.0, 4)],
        ),
        true => (
            5,
            4,
            vec![(0.0, 6), (0.45, 2), (1.0, 6)],
            vec![(0.0, 5), (0.5, 1), (1.0, 5)],
        ),
    };
    let (eu, ev) = (expand(&ku), expand(&kv));
    let (nu, nv) = (eu.len() - p - 1, ev.len() - q - 1);
    let w = match rational {
        true => weight(),
        false => Poly(vec![vec![1.0]]),
    };
    let num: Vec<Poly> = coordinates().iter().map(|c| c.mul(&w)).collect();
    let net = (0..nu)
        .map(|a| {
            (0..nv)
                .map(|b| {
                    let (tu, tv) = (&eu[a + 1..=a + p], &ev[b + 1..=b + q]);
                    let wt = w.blossom(tu, tv);
                    let pt = [0, 1, 2].map(|k| num[k].blossom(tu, tv) / wt);
                    (pt, wt)
                })
                .collect()
        })
        .collect();
    Spline {
        p,
        q,
        knots_u: ku,
        knots_v: kv,
        net,
        rational,
    }
}

/// A STEP file being written: instances numbered in order.
pub struct Step {
    pub data: String,
    next: usize,
    /// mm per file unit (1 for mm, 25.4 for inch).
    pub unit_mm: f64,
    pub faces: Vec<usize>,
}

fn real(x: f64) -> String {
    let s = format!("{x:?}");
    if s.contains('.') || s.contains('e') || s.contains("inf") || s.contains("NaN") {
        s.replace('e', "E")
    } else {
        format!("{s}.")
    }
}

impl Step {
    pub fn new(unit_mm: f64) -> Step {
        Step {
            data: String::new(),
            next: 100,
            unit_mm,
            faces: Vec::new(),
        }
    }

    pub fn add(&mut self, body: &str) -> usize {
        let id = self.next;
        self.next += 1;
        let _ = writeln!(self.data, "#{id}={body};");
        id
    }

    pub fn point(&mut self, p: [f64; 3]) -> usize {
        let p = p.map(|x| real(x / self.unit_mm));
        self.add(&format!("CARTESIAN_POINT('',({},{},{}))", p[0], p[1], p[2]))
    }

    pub fn direction(&mut self, d: [f64; 3]) -> usize {
        let d = d.map(real);
        self.add(&format!("DIRECTION('',({},{},{}))", d[0], d[1], d[2]))
    }

    pub fn placement(&mut self, o: [f64; 3], z: [f64; 3], x: [f64; 3]) -> usize {
        let (o, z, x) = (self.point(o), self.direction(z), self.direction(x));
        self.add(&format!("AXIS2_PLACEMENT_3D('',#{o},#{z},#{x})"))
    }

    pub fn vertex(&mut self, p: [f64; 3]) -> usize {
        let c = self.point(p);
        self.add(&format!("VERTEX_POINT('',#{c})"))
    }

    fn refs(ids: &[usize]) -> String {
        ids.iter()
            .map(|i| format!("#{i}"))
            .collect::<Vec<_>>()
            .join(",")
    }

    /// A face of `surface` bounded by one loop of `(edge curve, orientation)`.
    pub fn face(
        &mut self,
        surface: usize,
        loops: &[Vec<(usize, bool)>],
        same_sense: bool,
    ) -> usize {
        let mut bounds = Vec::new();
        for (k, l) in loops.iter().enumerate() {
            let oriented: Vec<usize> = l
                .iter()
                .map(|&(e, o)| {
                    self.add(&format!(
                        "ORIENTED_EDGE('',*,*,#{e},{})",
                        if o { ".T." } else { ".F." }
                    ))
                })
                .collect();
            let lp = self.add(&format!("EDGE_LOOP('',({}))", Self::refs(&oriented)));
            let kind = if k == 0 {
                "FACE_OUTER_BOUND"
            } else {
                "FACE_BOUND"
            };
            bounds.push(self.add(&format!("{kind}('',#{lp},.T.)")));
        }
        let sense = if same_sense { ".T." } else { ".F." };
        let f = self.add(&format!(
            "ADVANCED_FACE('',({}),#{surface},{sense})",
            Self::refs(&bounds)
        ));
        self.faces.push(f);
        f
    }

    pub fn edge(&mut self, a: usize, b: usize, curve: usize) -> usize {
        self.add(&format!("EDGE_CURVE('',#{a},#{b},#{curve},.T.)"))
    }

    pub fn line(&mut self, a: [f64; 3], b: [f64; 3]) -> usize {
        let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let l = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let p = self.point(a);
        let dir = self.direction(d.map(|x| x / l));
        let v = self.add(&format!("VECTOR('',#{dir},{})", real(l / self.unit_mm)));
        self.add(&format!("LINE('',#{p},#{v})"))
    }

    /// A B-spline curve of control points and weights on knots.
    pub fn spline_curve(
        &mut self,
        degree: usize,
        pts: &[([f64; 3], f64)],
        knots: &[(f64, usize)],
        rational: bool,
    ) -> usize {
        let ids: Vec<usize> = pts.iter().map(|(p, _)| self.point(*p)).collect();
        let mults: Vec<String> = knots.iter().map(|k| k.1.to_string()).collect();
        let ks: Vec<String> = knots.iter().map(|k| real(k.0)).collect();
        match rational {
            false => self.add(&format!(
                "B_SPLINE_CURVE_WITH_KNOTS('',{degree},({}),.UNSPECIFIED.,.F.,.F.,({}),({}),.UNSPECIFIED.)",
                Self::refs(&ids),
                mults.join(","),
                ks.join(",")
            )),
            true => {
                let ws: Vec<String> = pts.iter().map(|(_, w)| real(*w)).collect();
                self.add(&format!(
                    "(BOUNDED_CURVE()B_SPLINE_CURVE({degree},({}),.UNSPECIFIED.,.F.,.F.)B_SPLINE_CURVE_WITH_KNOTS(({}),({}),.UNSPECIFIED.)CURVE()GEOMETRIC_REPRESENTATION_ITEM()RATIONAL_B_SPLINE_CURVE(({}))REPRESENTATION_ITEM(''))",
                    Self::refs(&ids),
                    mults.join(","),
                    ks.join(","),
                    ws.join(",")
                ))
            }
        }
    }

    /// The freeform face: its B-spline surface and the four boundary
    /// curves (the net's edge rows), counterclockwise in (u, v).
    pub fn freeform(&mut self, s: &Spline) -> usize {
        let rows: Vec<String> = s
            .net
            .iter()
            .map(|row| {
                let ids: Vec<usize> = row.iter().map(|(p, _)| self.point(*p)).collect();
                format!("({})", Self::refs(&ids))
            })
            .collect();
        let m = |k: &[(f64, usize)]| {
            k.iter()
                .map(|k| k.1.to_string())
                .collect::<Vec<_>>()
                .join(",")
        };
        let kk = |k: &[(f64, usize)]| k.iter().map(|k| real(k.0)).collect::<Vec<_>>().join(",");
        let (p, q) = (s.p, s.q);
        let surface = match s.rational {
            false => self.add(&format!(
                "B_SPLINE_SURFACE_WITH_KNOTS('freeform',{p},{q},({}),.UNSPECIFIED.,.F.,.F.,.F.,({}),({}),({}),({}),.UNSPECIFIED.)",
                rows.join(","),
                m(&s.knots_u),
                m(&s.knots_v),
                kk(&s.knots_u),
                kk(&s.knots_v)
            )),
            true => {
                let ws: Vec<String> = s
                    .net
                    .iter()
                    .map(|row| format!("({})", row.iter().map(|(_, w)| real(*w)).collect::<Vec<_>>().join(",")))
                    .collect();
                self.add(&format!(
                    "(BOUNDED_SURFACE()B_SPLINE_SURFACE({p},{q},({}),.UNSPECIFIED.,.F.,.F.,.F.)B_SPLINE_SURFACE_WITH_KNOTS(({}),({}),({}),({}),.UNSPECIFIED.)GEOMETRIC_REPRESENTATION_ITEM()RATIONAL_B_SPLINE_SURFACE(({}))REPRESENTATION_ITEM('freeform')SURFACE())",
                    rows.join(","),
                    m(&s.knots_u),
                    m(&s.knots_v),
                    kk(&s.knots_u),
                    kk(&s.knots_v),
                    ws.join(",")
                ))
            }
        };
        let (nu, nv) = (s.net.len(), s.net[0].len());
        let corner = |a: usize, b: usize| s.net[a][b].0;
        let v00 = self.vertex(corner(0, 0));
        let v10 = self.vertex(corner(nu - 1, 0));
        let v11 = self.vertex(corner(nu - 1, nv - 1));
        let v01 = self.vertex(corner(0, nv - 1));
        let col = |b: usize| -> Vec<([f64; 3], f64)> { s.net.iter().map(|row| row[b]).collect() };
        let c_v0 = self.spline_curve(p, &col(0), &s.knots_u, s.rational);
        let c_v1 = self.spline_curve(p, &col(nv - 1), &s.knots_u, s.rational);
        let c_u0 = self.spline_curve(q, &s.net[0], &s.knots_v, s.rational);
        let c_u1 = self.spline_curve(q, &s.net[nu - 1], &s.knots_v, s.rational);
        let e_v0 = self.edge(v00, v10, c_v0);
        let e_u1 = self.edge(v10, v11, c_u1);
        let e_v1 = self.edge(v01, v11, c_v1);
        let e_u0 = self.edge(v00, v01, c_u0);
        self.face(
            surface,
            &[vec![
                (e_v0, true),
                (e_u1, true),
                (e_v1, false),
                (e_u0, false),
            ]],
            true,
        )
    }

    /// A rectangular PLANE face at height z (x, y from x0, y0 over w × h).
    pub fn plane_face(&mut self, x0: f64, y0: f64, w: f64, h: f64, z: f64) -> usize {
        let pl = self.placement([x0, y0, z], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]);
        let surface = self.add(&format!("PLANE('',#{pl})"));
        let c = [
            [x0, y0, z],
            [x0 + w, y0, z],
            [x0 + w, y0 + h, z],
            [x0, y0 + h, z],
        ];
        let v: Vec<usize> = c.iter().map(|p| self.vertex(*p)).collect();
        let mut l = Vec::new();
        for k in 0..4 {
            let line = self.line(c[k], c[(k + 1) % 4]);
            l.push((self.edge(v[k], v[(k + 1) % 4], line), true));
        }
        self.face(surface, &[l], true)
    }

    /// A CYLINDRICAL_SURFACE face of radius r about the z axis through
    /// (x0, y0), between z0 and z1, bounded by its two circles.
    pub fn cylinder_face(&mut self, x0: f64, y0: f64, r: f64, z0: f64, z1: f64) -> usize {
        let ax = self.placement([x0, y0, z0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]);
        let surface = self.add(&format!(
            "CYLINDRICAL_SURFACE('',#{ax},{})",
            real(r / self.unit_mm)
        ));
        let mut loops = Vec::new();
        for (z, forward) in [(z0, true), (z1, false)] {
            let pl = self.placement([x0, y0, z], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]);
            let circle = self.add(&format!("CIRCLE('',#{pl},{})", real(r / self.unit_mm)));
            let v = self.vertex([x0 + r, y0, z]);
            let e = self.edge(v, v, circle);
            loops.push(vec![(e, forward)]);
        }
        self.face(surface, &loops, true)
    }

    /// The whole file, with the length unit and a shell of the faces.
    pub fn file(&mut self) -> String {
        let faces = Self::refs(&self.faces.clone());
        let shell = self.add(&format!("OPEN_SHELL('',({faces}))"));
        let model = self.add(&format!("SHELL_BASED_SURFACE_MODEL('',(#{shell}))"));
        let mm_unit = "(LENGTH_UNIT()NAMED_UNIT(*)SI_UNIT(.MILLI.,.METRE.))";
        let length = match self.unit_mm == 1.0 {
            true => mm_unit.to_string(),
            false => {
                let mm = self.add(mm_unit);
                let dims = self.add("DIMENSIONAL_EXPONENTS(1.,0.,0.,0.,0.,0.,0.)");
                let m = self.add(&format!(
                    "LENGTH_MEASURE_WITH_UNIT(LENGTH_MEASURE({}),#{mm})",
                    real(self.unit_mm)
                ));
                format!("(CONVERSION_BASED_UNIT('INCH',#{m})LENGTH_UNIT()NAMED_UNIT(#{dims}))")
            }
        };
        let lu = self.add(&length);
        let au = self.add("(NAMED_UNIT(*)PLANE_ANGLE_UNIT()SI_UNIT($,.RADIAN.))");
        let ctx = self.add(&format!(
            "(GEOMETRIC_REPRESENTATION_CONTEXT(3)GLOBAL_UNIT_ASSIGNED_CONTEXT((#{lu},#{au}))REPRESENTATION_CONTEXT('',''))"
        ));
        self.add(&format!(
            "MANIFOLD_SURFACE_SHAPE_REPRESENTATION('',(#{model}),#{ctx})"
        ));
        format!(
            "ISO-10303-21;\nHEADER;\nFILE_DESCRIPTION(('freeformd test face'),'2;1');\nFILE_NAME('face.stp','2024-01-01T00:00:00',(''),(''),'','','');\nFILE_SCHEMA(('AUTOMOTIVE_DESIGN {{ 1 0 10303 214 3 1 1 }}'));\nENDSEC;\nDATA;\n{}ENDSEC;\nEND-ISO-10303-21;\n",
            self.data
        )
    }
}

/// The freeform face alone as STEP (in mm, or in inches).
pub fn freeform_step(rational: bool, unit_mm: f64) -> String {
    let mut s = Step::new(unit_mm);
    s.freeform(&spline(rational));
    s.file()
}

/// Three faces: a plane 5 mm below, the freeform (face 2), a cylinder off
/// to the side.
pub fn three_faces_step() -> String {
    let mut s = Step::new(1.0);
    s.plane_face(0.0, 0.0, LX, LY, -5.0);
    s.freeform(&spline(false));
    s.cylinder_face(80.0, 10.0, 8.0, -5.0, 15.0);
    s.file()
}

/// The face as a binary STL of `n × m` parameter cells, two triangles
/// each, wound so that their normals are `S_u × S_v`'s.
pub fn freeform_stl(n: usize, m: usize) -> Vec<u8> {
    let mut b = vec![b' '; 80];
    b.extend(((2 * n * m) as u32).to_le_bytes());
    let p = |i: usize, j: usize| exact(i as f64 / n as f64, j as f64 / m as f64).0;
    for i in 0..n {
        for j in 0..m {
            let (a, c, d, e) = (p(i, j), p(i + 1, j), p(i + 1, j + 1), p(i, j + 1));
            for t in [[a, c, d], [a, d, e]] {
                b.extend([0u8; 12]);
                for v in t {
                    for x in v {
                        b.extend((x as f32).to_le_bytes());
                    }
                }
                b.extend([0u8; 2]);
            }
        }
    }
    b
}

//! Tensor-product B-spline surfaces (NURBS with unit weights).
//!
//! Conventions: parameters live in `[0, 1] × [0, 1]` (clamped knot vectors),
//! control points are in mm and stored row-major, index `a * ncv + b` for
//! control point `(a, b)`; `a` runs along `u`, `b` along `v`. Algorithms follow
//! Piegl & Tiller, *The NURBS Book* (2nd ed.), cited as P&T with their numbers.

use crate::util::vec3::{cross, normalise};

/// A clamped knot vector of a given degree.
#[derive(Clone, Debug, PartialEq)]
pub struct KnotVector {
    degree: usize,
    knots: Vec<f64>,
}

impl KnotVector {
    /// Builds a knot vector; `knots` must be non-decreasing with `degree + 1`
    /// equal values at each end.
    pub fn new(degree: usize, knots: Vec<f64>) -> Self {
        debug_assert!(knots.len() >= 2 * (degree + 1));
        debug_assert!(knots.windows(2).all(|w| w[0] <= w[1]));
        KnotVector { degree, knots }
    }

    /// Uniform clamped knots on `[0, 1]` for `n_ctrl` control points.
    pub fn uniform(degree: usize, n_ctrl: usize) -> Self {
        let inner = n_ctrl - degree - 1;
        let mut knots = vec![0.0; degree + 1];
        for k in 1..=inner {
            knots.push(k as f64 / (inner + 1) as f64);
        }
        knots.extend(std::iter::repeat_n(1.0, degree + 1));
        KnotVector { degree, knots }
    }

    pub fn degree(&self) -> usize {
        self.degree
    }

    pub fn knots(&self) -> &[f64] {
        &self.knots
    }

    /// Number of control points (basis functions) this knot vector carries.
    pub fn n_ctrl(&self) -> usize {
        self.knots.len() - self.degree - 1
    }

    /// Knot span index `s` with `knots[s] <= u < knots[s+1]` (P&T A2.1);
    /// `u` at or beyond the last knot maps to the last non-empty span.
    pub(crate) fn find_span(&self, u: f64) -> usize {
        let n = self.n_ctrl() - 1;
        let p = self.degree;
        if u >= self.knots[n + 1] {
            return n;
        }
        if u <= self.knots[p] {
            return p;
        }
        let (mut low, mut high) = (p, n + 1);
        let mut mid = (low + high) / 2;
        while u < self.knots[mid] || u >= self.knots[mid + 1] {
            if u < self.knots[mid] {
                high = mid;
            } else {
                low = mid;
            }
            mid = (low + high) / 2;
        }
        mid
    }

    /// Non-zero basis functions `N[span-p..=span](u)` (P&T A2.2), written to
    /// `out[0..=p]`.
    pub fn basis(&self, span: usize, u: f64, out: &mut [f64]) {
        // As in `basis_derivs2`: the common degrees unrolled, same digits.
        match self.degree {
            1 => basis(1, &self.knots, span, u, out),
            2 => basis(2, &self.knots, span, u, out),
            3 => basis(3, &self.knots, span, u, out),
            p => basis(p, &self.knots, span, u, out),
        }
    }

    /// Basis functions and their derivatives up to order 2:
    /// `ders[d][r]` is the d-th derivative of `N[span-p+r]` at `u`.
    ///
    /// The triangular table of P&T A2.2/A2.3 gives the basis functions of
    /// degrees p, p−1 and p−2 and the knot differences; the derivatives then
    /// follow from `N'_{i,p} = p (N_{i,p−1}/(u_{i+p}−u_i) − N_{i+1,p−1}/(u_{i+p+1}−u_{i+1}))`
    /// applied once and twice, with the same divisions A2.3 makes but
    /// without its general-order bookkeeping (it is the inner loop of every
    /// foot-point projection). Checked against A2.3 in the tests.
    pub(crate) fn basis_derivs2(&self, span: usize, u: f64, ders: &mut [[f64; MAX_DEGREE + 1]; 3]) {
        // One copy per common degree with `p` a constant, so the loops
        // unroll (the same operations in the same order: the same digits).
        let k = &self.knots;
        match self.degree {
            1 => basis_derivs2::<{ MAX_DEGREE + 1 }>(1, k, span, u, ders),
            2 => basis_derivs2::<{ MAX_DEGREE + 1 }>(2, k, span, u, ders),
            3 => basis_derivs2::<{ MAX_DEGREE + 1 }>(3, k, span, u, ders),
            p => basis_derivs2::<{ MAX_DEGREE + 1 }>(p, k, span, u, ders),
        }
    }
}

#[inline(always)]
fn basis(p: usize, k: &[f64], span: usize, u: f64, out: &mut [f64]) {
    let mut left = [0.0f64; MAX_DEGREE + 1];
    let mut right = [0.0f64; MAX_DEGREE + 1];
    out[0] = 1.0;
    for j in 1..=p {
        left[j] = u - k[span + 1 - j];
        right[j] = k[span + j] - u;
        let mut saved = 0.0;
        for r in 0..j {
            let temp = out[r] / (right[r + 1] + left[j - r]);
            out[r] = saved + right[r + 1] * temp;
            saved = left[j - r] * temp;
        }
        out[j] = saved;
    }
}

/// The triangular table of P&T A2.3: `ndu[r][j]` (r ≤ j) is
/// `N[span−j+r]` of degree j, `ndu[j][r]` (r < j) the knot difference
/// that divides it.
///
/// `N > p` is the tables' size: `p + 1` where the degree is a constant
/// (nothing to clear beyond the table), `MAX_DEGREE + 1` otherwise.
#[inline(always)]
fn basis_triangle<const N: usize>(p: usize, k: &[f64], span: usize, u: f64) -> [[f64; N]; N] {
    let mut ndu = [[0.0f64; N]; N];
    let mut left = [0.0f64; N];
    let mut right = [0.0f64; N];
    ndu[0][0] = 1.0;
    for j in 1..=p {
        left[j] = u - k[span + 1 - j];
        right[j] = k[span + j] - u;
        let mut saved = 0.0;
        for r in 0..j {
            ndu[j][r] = right[r + 1] + left[j - r];
            let temp = ndu[r][j - 1] / ndu[j][r];
            ndu[r][j] = saved + right[r + 1] * temp;
            saved = left[j - r] * temp;
        }
        ndu[j][j] = saved;
    }
    ndu
}

#[inline(always)]
fn basis_derivs2<const N: usize>(
    p: usize,
    knots: &[f64],
    span: usize,
    u: f64,
    ders: &mut [[f64; N]; 3],
) {
    let ndu = basis_triangle::<N>(p, knots, span, u);
    for row in ders.iter_mut() {
        row.fill(0.0);
    }
    for r in 0..=p {
        ders[0][r] = ndu[r][p];
    }
    if p == 0 {
        return;
    }
    // First derivatives: q_r = N_{r, p−1} / D_r, D_r = ndu[p][r].
    let mut q = [0.0f64; N];
    for r in 0..p {
        q[r] = ndu[r][p - 1] / ndu[p][r];
    }
    let pf = p as f64;
    ders[1][0] = -pf * q[0];
    for r in 1..p {
        ders[1][r] = pf * (q[r - 1] - q[r]);
    }
    ders[1][p] = pf * q[p - 1];
    if p == 1 {
        return;
    }
    // Second: g_s = N_{s, p−2} / E_s (E_s = ndu[p−1][s]), the degree
    // p−1 derivatives (p−1)(g_{r−1} − g_r), each divided by D_r.
    let mut g = [0.0f64; N];
    for s in 0..p - 1 {
        g[s] = ndu[s][p - 2] / ndu[p - 1][s];
    }
    let mut h = [0.0f64; N];
    let p1 = (p - 1) as f64;
    for r in 0..p {
        let below = if r >= 1 { g[r - 1] } else { 0.0 };
        let above = if r < p - 1 { g[r] } else { 0.0 };
        h[r] = p1 * (below - above) / ndu[p][r];
    }
    ders[2][0] = -pf * h[0];
    for r in 1..p {
        ders[2][r] = pf * (h[r - 1] - h[r]);
    }
    ders[2][p] = pf * h[p - 1];
}

/// Highest supported degree in either direction; fixed-size scratch keeps
/// evaluation allocation-free.
pub(crate) const MAX_DEGREE: usize = 7;

/// A point and its partial derivatives up to second order.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct SurfaceDerivs {
    pub s: [f64; 3],
    pub su: [f64; 3],
    pub sv: [f64; 3],
    pub(crate) suu: [f64; 3],
    pub(crate) suv: [f64; 3],
    pub(crate) svv: [f64; 3],
}

/// Tensor-product B-spline surface.
#[derive(Clone, Debug, PartialEq)]
pub struct BSplineSurface {
    pub knots_u: KnotVector,
    pub knots_v: KnotVector,
    /// Row-major `(a, b)` → `a * ncv + b`, in mm.
    pub control: Vec<[f64; 3]>,
}

impl BSplineSurface {
    pub fn new(knots_u: KnotVector, knots_v: KnotVector, control: Vec<[f64; 3]>) -> Self {
        assert_eq!(control.len(), knots_u.n_ctrl() * knots_v.n_ctrl());
        assert!(knots_u.degree() <= MAX_DEGREE && knots_v.degree() <= MAX_DEGREE);
        BSplineSurface {
            knots_u,
            knots_v,
            control,
        }
    }

    pub fn ncu(&self) -> usize {
        self.knots_u.n_ctrl()
    }

    pub fn ncv(&self) -> usize {
        self.knots_v.n_ctrl()
    }

    /// Surface point at `(u, v)`.
    pub fn eval(&self, u: f64, v: f64) -> [f64; 3] {
        let (p, q) = (self.knots_u.degree(), self.knots_v.degree());
        let su = self.knots_u.find_span(u);
        let sv = self.knots_v.find_span(v);
        let mut nu = [0.0; MAX_DEGREE + 1];
        let mut nv = [0.0; MAX_DEGREE + 1];
        self.knots_u.basis(su, u, &mut nu);
        self.knots_v.basis(sv, v, &mut nv);
        let ncv = self.ncv();
        let mut out = [0.0; 3];
        for (r, &bu) in nu.iter().enumerate().take(p + 1) {
            let a = su - p + r;
            for (c, &bv) in nv.iter().enumerate().take(q + 1) {
                let cp = &self.control[a * ncv + sv - q + c];
                let w = bu * bv;
                for d in 0..3 {
                    out[d] += w * cp[d];
                }
            }
        }
        out
    }

    /// Point and derivatives up to second order at `(u, v)` (P&T A3.6).
    pub(crate) fn eval_derivs(&self, u: f64, v: f64) -> SurfaceDerivs {
        // The inner loop of every foot-point projection: one copy for the
        // common degrees with them constant, so the loops unroll (the same
        // operations in the same order: the same digits).
        // Every pair of degrees up to 3 (auto fits mix them: a cubic u
        // with a quadratic v on a short patch); higher ones stay generic.
        const M: usize = MAX_DEGREE + 1;
        match (self.knots_u.degree(), self.knots_v.degree()) {
            (3, 3) => eval_derivs::<4, 4>(self, 3, 3, u, v),
            (3, 2) => eval_derivs::<4, 3>(self, 3, 2, u, v),
            (2, 3) => eval_derivs::<3, 4>(self, 2, 3, u, v),
            (2, 2) => eval_derivs::<3, 3>(self, 2, 2, u, v),
            (3, 1) => eval_derivs::<4, 2>(self, 3, 1, u, v),
            (1, 3) => eval_derivs::<2, 4>(self, 1, 3, u, v),
            (2, 1) => eval_derivs::<3, 2>(self, 2, 1, u, v),
            (1, 2) => eval_derivs::<2, 3>(self, 1, 2, u, v),
            (1, 1) => eval_derivs::<2, 2>(self, 1, 1, u, v),
            (p, q) => eval_derivs::<M, M>(self, p, q, u, v),
        }
    }

    /// Unit normal `n = S_u × S_v / |S_u × S_v|`; `None` where the surface is
    /// singular (parallel tangents).
    pub fn normal(&self, u: f64, v: f64) -> Option<[f64; 3]> {
        let d = self.eval_derivs(u, v);
        normalise(cross(d.su, d.sv))
    }
}

/// `NU > p` and `NV > q` size the basis tables (see [`basis_triangle`]).
#[inline(always)]
fn eval_derivs<const NU: usize, const NV: usize>(
    s: &BSplineSurface,
    p: usize,
    q: usize,
    u: f64,
    v: f64,
) -> SurfaceDerivs {
    let su = s.knots_u.find_span(u);
    let sv = s.knots_v.find_span(v);
    let mut du = [[0.0; NU]; 3];
    let mut dv = [[0.0; NV]; 3];
    basis_derivs2::<NU>(p, &s.knots_u.knots, su, u, &mut du);
    basis_derivs2::<NV>(q, &s.knots_v.knots, sv, v, &mut dv);
    let ncv = s.ncv();
    let mut out = SurfaceDerivs::default();
    for r in 0..=p {
        let a = su - p + r;
        // Partial sums over v of the row's control points.
        let mut t0 = [0.0; 3];
        let mut t1 = [0.0; 3];
        let mut t2 = [0.0; 3];
        for c in 0..=q {
            let cp = &s.control[a * ncv + sv - q + c];
            for d in 0..3 {
                t0[d] += dv[0][c] * cp[d];
                t1[d] += dv[1][c] * cp[d];
                t2[d] += dv[2][c] * cp[d];
            }
        }
        for d in 0..3 {
            out.s[d] += du[0][r] * t0[d];
            out.su[d] += du[1][r] * t0[d];
            out.suu[d] += du[2][r] * t0[d];
            out.sv[d] += du[0][r] * t1[d];
            out.suv[d] += du[1][r] * t1[d];
            out.svv[d] += du[0][r] * t2[d];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// P&T A2.3 as printed, the reference for `basis_derivs2`.
    fn reference_derivs2(
        kv: &KnotVector,
        span: usize,
        u: f64,
        ders: &mut [[f64; MAX_DEGREE + 1]; 3],
    ) {
        // The table is shared (it is A2.2's); the derivative part below is
        // A2.3's as printed.
        let p = kv.degree;
        let ndu = basis_triangle::<{ MAX_DEGREE + 1 }>(p, &kv.knots, span, u);
        for row in ders.iter_mut() {
            row.fill(0.0);
        }
        for j in 0..=p {
            ders[0][j] = ndu[j][p];
        }
        let n = 2.min(p);
        let mut a = [[0.0f64; MAX_DEGREE + 1]; 2];
        for r in 0..=p {
            let (mut s1, mut s2) = (0usize, 1usize);
            a[0][0] = 1.0;
            for kk in 1..=n {
                let mut d = 0.0;
                let rk = r as isize - kk as isize;
                let pk = p - kk;
                if r >= kk {
                    a[s2][0] = a[s1][0] / ndu[pk + 1][rk as usize];
                    d = a[s2][0] * ndu[rk as usize][pk];
                }
                let j1 = if rk >= -1 { 1 } else { (-rk) as usize };
                let j2 = if (r as isize - 1) <= pk as isize {
                    kk - 1
                } else {
                    p - r
                };
                for j in j1..=j2 {
                    let idx = (rk + j as isize) as usize;
                    a[s2][j] = (a[s1][j] - a[s1][j - 1]) / ndu[pk + 1][idx];
                    d += a[s2][j] * ndu[idx][pk];
                }
                if r <= pk {
                    a[s2][kk] = -a[s1][kk - 1] / ndu[pk + 1][r];
                    d += a[s2][kk] * ndu[r][pk];
                }
                ders[kk][r] = d;
                std::mem::swap(&mut s1, &mut s2);
            }
        }
        let mut factor = p as f64;
        for (kk, row) in ders.iter_mut().enumerate().take(n + 1).skip(1) {
            for v in row.iter_mut().take(p + 1) {
                *v *= factor;
            }
            factor *= (p - kk) as f64;
        }
    }

    #[test]
    fn second_order_basis_derivatives_equal_the_p_and_t_algorithm() {
        // Degrees 1..=7, a repeated interior knot, every span, 1e-12
        // relative: the two compute the same quantities in another order.
        for p in 1..=MAX_DEGREE {
            let mut knots = vec![0.0; p + 1];
            knots.extend([0.13, 0.3, 0.3, 0.58, 0.71, 0.9]);
            knots.extend(vec![1.0; p + 1]);
            let kv = KnotVector::new(p, knots);
            for i in 0..=200 {
                let u = i as f64 / 200.0;
                let span = kv.find_span(u);
                let mut fast = [[0.0; MAX_DEGREE + 1]; 3];
                let mut slow = [[0.0; MAX_DEGREE + 1]; 3];
                kv.basis_derivs2(span, u, &mut fast);
                reference_derivs2(&kv, span, u, &mut slow);
                for d in 0..3 {
                    let scale = slow[d].iter().fold(1.0f64, |m, x| m.max(x.abs()));
                    for r in 0..=p {
                        assert!(
                            (fast[d][r] - slow[d][r]).abs() <= 1e-12 * scale,
                            "p {p} u {u} d {d} r {r}: {} vs {}",
                            fast[d][r],
                            slow[d][r]
                        );
                    }
                }
            }
        }
    }

    fn sample_surface() -> BSplineSurface {
        let ku = KnotVector::new(3, vec![0.0, 0.0, 0.0, 0.0, 0.3, 0.7, 1.0, 1.0, 1.0, 1.0]);
        let kv = KnotVector::new(2, vec![0.0, 0.0, 0.0, 0.5, 1.0, 1.0, 1.0]);
        let mut control = Vec::new();
        for a in 0..ku.n_ctrl() {
            for b in 0..kv.n_ctrl() {
                let (x, y) = (a as f64, b as f64);
                control.push([x, y, (x * 0.7).sin() + (y * 1.3).cos() * 0.5]);
            }
        }
        BSplineSurface::new(ku, kv, control)
    }

    #[test]
    fn basis_is_a_partition_of_unity() {
        let k = KnotVector::new(
            3,
            vec![0.0, 0.0, 0.0, 0.0, 0.2, 0.2, 0.6, 1.0, 1.0, 1.0, 1.0],
        );
        for i in 0..=100 {
            let u = i as f64 / 100.0;
            let s = k.find_span(u);
            let mut n = [0.0; MAX_DEGREE + 1];
            k.basis(s, u, &mut n);
            let sum: f64 = n[..4].iter().sum();
            assert!((sum - 1.0).abs() < 1e-14, "u={u} sum={sum}");
            assert!(n[..4].iter().all(|&x| x >= -1e-15));
        }
    }

    #[test]
    fn derivatives_match_central_differences() {
        let s = sample_surface();
        let h = 1e-6;
        for &(u, v) in &[(0.1, 0.2), (0.45, 0.77), (0.9, 0.05), (0.31, 0.52)] {
            let d = s.eval_derivs(u, v);
            let p = s.eval(u, v);
            for k in 0..3 {
                assert!((d.s[k] - p[k]).abs() < 1e-13);
            }
            let fu = |uu: f64| s.eval_derivs(uu, v);
            let fv = |vv: f64| s.eval_derivs(u, vv);
            for k in 0..3 {
                let su = (s.eval(u + h, v)[k] - s.eval(u - h, v)[k]) / (2.0 * h);
                let sv = (s.eval(u, v + h)[k] - s.eval(u, v - h)[k]) / (2.0 * h);
                let suu = (fu(u + h).su[k] - fu(u - h).su[k]) / (2.0 * h);
                let suv = (fv(v + h).su[k] - fv(v - h).su[k]) / (2.0 * h);
                let svv = (fv(v + h).sv[k] - fv(v - h).sv[k]) / (2.0 * h);
                // Central differences of a C^1 piecewise polynomial: error O(h^2 · |S'''|).
                assert!((d.su[k] - su).abs() < 1e-6, "su");
                assert!((d.sv[k] - sv).abs() < 1e-6, "sv");
                assert!(
                    (d.suu[k] - suu).abs() < 1e-5,
                    "suu at ({u},{v}): {} vs {suu}",
                    d.suu[k]
                );
                assert!((d.suv[k] - suv).abs() < 1e-5, "suv");
                assert!((d.svv[k] - svv).abs() < 1e-5, "svv");
            }
        }
    }

    #[test]
    fn bilinear_control_net_is_reproduced_exactly() {
        // Linear precision: control points on a bilinear map give that map.
        let ku = KnotVector::uniform(3, 6);
        let kv = KnotVector::uniform(2, 5);
        // Greville abscissae make the spline reproduce linear functions.
        let grev = |k: &KnotVector, i: usize| {
            let p = k.degree();
            k.knots()[i + 1..=i + p].iter().sum::<f64>() / p as f64
        };
        let f = |u: f64, v: f64| [2.0 * u + 1.0, 3.0 * v - 1.0, 0.5 * u * v + u - v];
        let mut control = Vec::new();
        for a in 0..6 {
            for b in 0..5 {
                control.push(f(grev(&ku, a), grev(&kv, b)));
            }
        }
        let s = BSplineSurface::new(ku, kv, control);
        for &(u, v) in &[(0.0, 0.0), (0.33, 0.81), (1.0, 1.0), (0.5, 0.25)] {
            let p = s.eval(u, v);
            let e = f(u, v);
            for k in 0..3 {
                assert!((p[k] - e[k]).abs() < 1e-14);
            }
        }
    }
}

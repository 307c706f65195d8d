//! Edge curves as polylines: knot vectors with their multiplicities, conics
//! sampled at a fixed angle, B-spline curves (rational or not) sampled on
//! their knot spans.

use super::*;

/// The knot vector of `n` control points of degree `p` from the knots and
/// their multiplicities, checked.
pub(super) fn knot_vector(
    s: &Instance,
    p: usize,
    n: usize,
    mults: &Value,
    knots: &Value,
    dir: &str,
) -> R<KnotVector> {
    let dir = if dir.is_empty() {
        String::new()
    } else {
        format!("{dir} ")
    };
    let m = list(mults, s, "knot multiplicities")?;
    let k = reals(knots, s, "knots")?;
    if m.len() != k.len() {
        return Err(bad(
            s,
            format!("its {dir}knots and multiplicities differ in number"),
        ));
    }
    let mut expanded = Vec::new();
    for (mult, knot) in m.iter().zip(&k) {
        let mult = integer(mult, s, "knot multiplicities")?;
        if !(1..=p as i64 + 1).contains(&mult) || !knot.is_finite() {
            return Err(bad(
                s,
                format!("its {dir}knot {knot} has multiplicity {mult}"),
            ));
        }
        expanded.extend(std::iter::repeat_n(*knot, mult as usize));
    }
    if n < p + 1 || expanded.len() != n + p + 1 {
        return Err(bad(
            s,
            format!(
                "its {n} {dir}control points of degree {p} need {} knots, it has {}",
                n + p + 1,
                expanded.len()
            ),
        ));
    }
    if expanded.windows(2).any(|w| w[1] < w[0]) {
        return Err(bad(s, format!("its {dir}knots decrease")));
    }
    let kv = KnotVector::new(p, expanded);
    let (a, b) = knot_domain(&kv);
    if !(b > a) {
        return Err(bad(s, format!("its {dir}knot domain is empty")));
    }
    Ok(kv)
}

/// Radians per sample along a conic (2°: a chord of a 25 mm circle is
/// then within 4 µm of the arc).
pub(super) const ARC_STEP: f64 = 2.0 * std::f64::consts::PI / 180.0;

/// The points of an ellipse (a circle when a = b) from `start` to `end`,
/// counterclockwise about the frame's axis when `sense`.
pub(super) fn conic(
    f: &Frame,
    a: f64,
    b: f64,
    start: [f64; 3],
    end: [f64; 3],
    closed: bool,
    sense: bool,
) -> Vec<[f64; 3]> {
    use std::f64::consts::TAU;
    let angle = |p: [f64; 3]| {
        let d = sub(p, f.origin);
        (dot(d, f.y) / b).atan2(dot(d, f.x) / a)
    };
    let (t0, t1) = (angle(start), angle(end));
    let mut sweep = match sense {
        true => (t1 - t0).rem_euclid(TAU),
        false => -(t0 - t1).rem_euclid(TAU),
    };
    if closed || sweep.abs() < 1e-12 {
        sweep = if sense { TAU } else { -TAU };
    }
    let n = ((sweep.abs() / ARC_STEP).ceil() as usize).clamp(2, 360);
    (0..=n)
        .map(|k| {
            let t = t0 + sweep * k as f64 / n as f64;
            let (c, s) = (a * t.cos(), b * t.sin());
            [0, 1, 2].map(|i| f.origin[i] + c * f.x[i] + s * f.y[i])
        })
        .collect()
}

/// A (rational) B-spline curve of an edge.
pub(super) struct SplineCurve {
    pub(super) knots: KnotVector,
    pub(super) control: Vec<[f64; 3]>,
    pub(super) weights: Vec<f64>,
}

impl SplineCurve {
    pub(super) fn eval(&self, t: f64) -> [f64; 3] {
        let p = self.knots.degree();
        let span = self.knots.find_span(t);
        let mut n = [0.0; MAX_DEGREE + 1];
        self.knots.basis(span, t, &mut n);
        let mut h = [0.0; 4];
        for r in 0..=p {
            let k = span - p + r;
            let w = self.weights[k] * n[r];
            for a in 0..3 {
                h[a] += w * self.control[k][a];
            }
            h[3] += w;
        }
        [h[0] / h[3], h[1] / h[3], h[2] / h[3]]
    }

    /// The parameter of the curve's point nearest `p`: the nearest of 512
    /// samples, refined by golden sections on its neighbours.
    pub(super) fn parameter(&self, p: [f64; 3]) -> f64 {
        let (a, b) = knot_domain(&self.knots);
        let n = 512;
        let d2 = |t: f64| {
            let e = sub(self.eval(t), p);
            dot(e, e)
        };
        let at = |k: usize| a + (b - a) * k as f64 / n as f64;
        let best = (0..=n)
            .min_by(|&i, &j| d2(at(i)).total_cmp(&d2(at(j))))
            .unwrap_or(0);
        let (mut lo, mut hi) = (at(best.saturating_sub(1)), at((best + 1).min(n)));
        let g = 0.618_033_988_749_895;
        for _ in 0..60 {
            let (x1, x2) = (hi - g * (hi - lo), lo + g * (hi - lo));
            if d2(x1) < d2(x2) {
                hi = x2;
            } else {
                lo = x1;
            }
        }
        0.5 * (lo + hi)
    }

    /// Its points between the vertices' parameters (the whole curve, in
    /// its sense, for a closed edge).
    pub(super) fn between(
        &self,
        start: [f64; 3],
        end: [f64; 3],
        closed: bool,
        sense: bool,
    ) -> Vec<[f64; 3]> {
        let (a, b) = knot_domain(&self.knots);
        let (t0, t1) = match closed {
            true if sense => (a, b),
            true => (b, a),
            false => (self.parameter(start), self.parameter(end)),
        };
        let spans = self.knots.n_ctrl() - self.knots.degree();
        let n = (16 * spans * self.knots.degree()).clamp(16, 4096);
        (0..=n)
            .map(|k| self.eval(t0 + (t1 - t0) * k as f64 / n as f64))
            .collect()
    }
}

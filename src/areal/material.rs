//! The areal material ratio curve and the parameters read from it
//! (ISO 25178-2 and, for the Sk family, the ISO 13565-2 method).
//!
//! The curve is built from one sort of the evaluated heights (about the
//! region's mean): vertex `k` of the descending order, of area `aₖ`, covers
//! the material ratios `(Qₖ₋₁, Qₖ]`, `Qₖ = Σ_{j≤k} aⱼ / Σ a`, and the curve
//! `c(p)` is the straight line through the midpoints `(qₖ, zₖ)` of those
//! intervals (constant before the first and after the last). So ties, uneven
//! vertex areas and a handful of nodes all give a continuous, monotone curve
//! whose integral over `[0, 1]` is the mean height for equal areas; every
//! parameter below is an exact functional of that curve (no histogram), and
//! each evaluation is a binary search (a walk, for the central region's
//! increasing ratios), so the whole family costs `O(n log n)`: the sort.
//!
//! Material ratios `p` are fractions here and percent in the results.

/// Material ratio width of the ISO 13565-2 central region (40 %).
pub(crate) const CENTRAL_WIDTH: f64 = 0.4;

/// Positions tried for the start of the central region: `0, 1/STEPS, ...,
/// 0.6` (a step of 0.01 % of material ratio).
const SECANT_STEPS: usize = 10_000;

/// Samples of the curve in the central region for the least-squares line:
/// the midpoints of this many equal steps of material ratio (as the
/// ISO 13565-2 points of a profile are evenly spaced in their count), so
/// the sums are the midpoint rule of the continuous fit (error ~ 1/n²).
const LINE_SAMPLES: usize = 4001;

/// The material ratio curve of one evaluated region.
#[derive(Clone, Debug)]
pub struct MaterialCurve {
    /// Midpoint material ratio of each vertex, increasing (fractions).
    q: Vec<f64>,
    /// Heights about the mean, non-increasing.
    z: Vec<f64>,
    /// `∫₀^{qₖ} c(p) dp`.
    integral: Vec<f64>,
}

/// The Sk family: ISO 13565-2's equivalent straight line and what it cuts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CoreParameters {
    /// Height of the equivalent line at 0 % minus at 100 % (mm).
    pub(crate) sk: f64,
    /// Reduced peak height: the triangle of the peak area over Smr1 (mm).
    pub spk: f64,
    /// Reduced dale depth: the triangle of the dale area over 100 % − Smr2 (mm).
    pub svk: f64,
    /// Material ratio at the line's 0 % height (fraction).
    pub smr1: f64,
    /// Material ratio at the line's 100 % height (fraction).
    pub smr2: f64,
}

impl MaterialCurve {
    /// The curve of `heights − mean` over the selected vertices, weighted
    /// by `area`; `None` when the selection has no area.
    pub fn new(
        heights: &[f64],
        area: &[f64],
        select: impl Fn(usize) -> bool,
        mean: f64,
    ) -> Option<MaterialCurve> {
        let pairs: Vec<(f64, f64)> = heights
            .iter()
            .zip(area)
            .enumerate()
            .filter(|&(v, _)| select(v))
            .map(|(_, (&z, &a))| (z - mean, a))
            .collect();
        let total: f64 = pairs.iter().map(|p| p.1).sum();
        if !(total > 0.0) {
            return None;
        }
        let pairs = sorted_descending(pairs);
        let mut q = Vec::with_capacity(pairs.len());
        let mut below = 0.0;
        for &(_, a) in &pairs {
            q.push((below + 0.5 * a) / total);
            below += a;
        }
        let z: Vec<f64> = pairs.into_iter().map(|p| p.0).collect();
        let mut integral = Vec::with_capacity(z.len());
        integral.push(z[0] * q[0]);
        for k in 1..z.len() {
            let step = 0.5 * (z[k - 1] + z[k]) * (q[k] - q[k - 1]);
            integral.push(integral[k - 1] + step);
        }
        Some(MaterialCurve { q, z, integral })
    }

    /// The segment `[k, k + 1]` holding `p`, for `q₀ < p < q_last`.
    fn segment(&self, p: f64) -> usize {
        self.q.partition_point(|&q| q <= p) - 1
    }

    /// `Smc(p)`: the height at material ratio `p` (clamped to [0, 1]).
    pub(crate) fn height_at(&self, p: f64) -> f64 {
        let last = self.q.len() - 1;
        if p <= self.q[0] || p >= self.q[last] {
            return self.z[if p <= self.q[0] { 0 } else { last }];
        }
        self.height_in(self.segment(p), p)
    }

    /// The curve at `p` on the segment `[k, k + 1]` that holds it.
    fn height_in(&self, k: usize, p: f64) -> f64 {
        let t = (p - self.q[k]) / (self.q[k + 1] - self.q[k]);
        self.z[k] + t * (self.z[k + 1] - self.z[k])
    }

    /// [`Self::height_at`] for increasing `p`, walking the segments instead
    /// of searching them: the central region and its line read the curve
    /// at 14 000 increasing ratios, the same for 2 000 nodes as for 10⁶,
    /// so on a small lattice the searches were most of the parameters'
    /// time. The same segment, the same arithmetic: the same digits.
    fn walk(&self) -> impl FnMut(f64) -> f64 + '_ {
        let mut k = 0;
        move |p| {
            let last = self.q.len() - 1;
            if p <= self.q[0] || p >= self.q[last] {
                return self.height_at(p);
            }
            while self.q[k + 1] <= p {
                k += 1;
            }
            self.height_in(k, p)
        }
    }

    /// `∫₀^p c(s) ds`.
    fn integral_to(&self, p: f64) -> f64 {
        let last = self.q.len() - 1;
        if p <= self.q[0] {
            return self.z[0] * p;
        }
        if p >= self.q[last] {
            return self.integral[last] + self.z[last] * (p - self.q[last]);
        }
        let k = self.segment(p);
        self.integral[k] + 0.5 * (self.z[k] + self.height_at(p)) * (p - self.q[k])
    }

    /// `Smr(c)`: the material ratio at height `c`, the measure of the
    /// ratios where the curve lies above `c` (0 at or above the highest
    /// height, 1 below the lowest).
    pub(crate) fn ratio_at(&self, c: f64) -> f64 {
        let last = self.z.len() - 1;
        if c >= self.z[0] {
            return 0.0;
        }
        if c < self.z[last] {
            return 1.0;
        }
        // z[..k] > c >= z[k]; 1 <= k <= last.
        let k = self.z.partition_point(|&z| z > c);
        let (z0, z1) = (self.z[k - 1], self.z[k]);
        let (q0, q1) = (self.q[k - 1], self.q[k]);
        q0 + (z0 - c) / (z0 - z1) * (q1 - q0)
    }

    /// `Vm(p)`: the material volume per unit area above the height at `p`
    /// (mm³/mm² when heights are in mm).
    pub(crate) fn material_volume(&self, p: f64) -> f64 {
        (self.integral_to(p) - p * self.height_at(p)).max(0.0)
    }

    /// `Vv(p)`: the void volume per unit area below the height at `p`.
    pub(crate) fn void_volume(&self, p: f64) -> f64 {
        let above = self.integral_to(1.0) - self.integral_to(p);
        ((1.0 - p) * self.height_at(p) - above).max(0.0)
    }

    /// ISO 13565-2: the central region is the 40 % window whose secant
    /// has the least gradient (the first on ties); the equivalent straight
    /// line is the least-squares line of the curve over that window; Sk is
    /// its fall from 0 % to 100 %, Smr1 and Smr2 the material ratios at its
    /// two ends, Spk and Svk the heights of the triangles with the areas the
    /// curve encloses above and below them.
    pub fn core(&self) -> CoreParameters {
        let start = self.central_region();
        let (slope, at_zero) = self.least_squares_line(start);
        let upper = at_zero;
        let lower = at_zero + slope;
        let smr1 = self.ratio_at(upper);
        let smr2 = self.ratio_at(lower);
        let peak_area = (self.integral_to(smr1) - upper * smr1).max(0.0);
        let above_smr2 = self.integral_to(1.0) - self.integral_to(smr2);
        let dale_area = (lower * (1.0 - smr2) - above_smr2).max(0.0);
        CoreParameters {
            sk: upper - lower,
            spk: triangle_height(peak_area, smr1),
            svk: triangle_height(dale_area, 1.0 - smr2),
            smr1,
            smr2,
        }
    }

    /// The start of the 40 % window of least secant gradient.
    fn central_region(&self) -> f64 {
        let span = 1.0 - CENTRAL_WIDTH;
        let mut best = (f64::NEG_INFINITY, 0.0);
        let (mut top, mut bottom) = (self.walk(), self.walk());
        for k in 0..=SECANT_STEPS {
            let p = span * k as f64 / SECANT_STEPS as f64;
            // Non-positive: the curve falls; the least gradient is the largest.
            let fall = bottom(p + CENTRAL_WIDTH) - top(p);
            if fall > best.0 {
                best = (fall, p);
            }
        }
        best.1
    }

    /// Slope (per unit material ratio) and value at 0 of the least-squares
    /// line through the curve sampled evenly over `[start, start + 40 %]`.
    fn least_squares_line(&self, start: f64) -> (f64, f64) {
        let n = LINE_SAMPLES as f64;
        let (mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0);
        let mut curve = self.walk();
        for k in 0..LINE_SAMPLES {
            // Centred abscissa: the normal equations stay well conditioned.
            let x = CENTRAL_WIDTH * ((k as f64 + 0.5) / n - 0.5);
            let y = curve(start + 0.5 * CENTRAL_WIDTH + x);
            sx += x;
            sy += y;
            sxx += x * x;
            sxy += x * y;
        }
        let slope = (n * sxy - sx * sy) / (n * sxx - sx * sx);
        let at_centre = (sy - slope * sx) / n;
        (slope, at_centre - slope * (start + 0.5 * CENTRAL_WIDTH))
    }
}

/// `pairs` in descending order of height (`f64::total_cmp`; equal heights
/// keep their order): a least-significant-digit radix sort on the heights'
/// bits, 8 at a time. The sort is most of the curve's cost, and on 10⁶
/// heights this takes about a third of a comparison sort's time.
fn sorted_descending(mut pairs: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    // Unsigned order of the key is descending total order of the height.
    let key = |z: f64| {
        let b = z.to_bits();
        let ascending = if b >> 63 == 1 { !b } else { b | 1 << 63 };
        !ascending
    };
    let mut counts = [[0usize; 256]; 8];
    for &(z, _) in &pairs {
        let k = key(z);
        for (d, c) in counts.iter_mut().enumerate() {
            c[(k >> (8 * d)) as usize & 255] += 1;
        }
    }
    let mut buf = vec![(0.0, 0.0); pairs.len()];
    for (d, c) in counts.iter().enumerate() {
        // A digit all heights share moves nothing.
        if c.contains(&pairs.len()) {
            continue;
        }
        let mut next = [0usize; 256];
        let mut start = 0;
        for (n, &count) in next.iter_mut().zip(c) {
            *n = start;
            start += count;
        }
        for &pair in &pairs {
            let digit = (key(pair.0) >> (8 * d)) as usize & 255;
            buf[next[digit]] = pair;
            next[digit] += 1;
        }
        std::mem::swap(&mut pairs, &mut buf);
    }
    pairs
}

/// The height of a triangle of `area` over `base` (0 for an empty zone).
fn triangle_height(area: f64, base: f64) -> f64 {
    if area > 0.0 && base > 0.0 {
        2.0 * area / base
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_radix_sort_orders_heights_as_a_descending_comparison_sort_does() {
        // Signs, both zeros, ties, subnormals, infinities and magnitudes
        // from 1e-300 to 1e300; the area records each pair's input index.
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut heights: Vec<f64> = (0..20_000)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                let mantissa = (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
                mantissa * 10f64.powi((state % 600) as i32 - 300)
            })
            .collect();
        heights.extend([
            0.0,
            -0.0,
            0.0,
            5e-324,
            -5e-324,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ]);
        heights.extend_from_within(..500);
        let pairs: Vec<(f64, f64)> = heights
            .iter()
            .enumerate()
            .map(|(k, &z)| (z, k as f64))
            .collect();
        let mut want = pairs.clone();
        want.sort_by(|a, b| b.0.total_cmp(&a.0));
        let got = sorted_descending(pairs);
        let bits = |v: &[(f64, f64)]| {
            v.iter()
                .map(|p| (p.0.to_bits(), p.1.to_bits()))
                .collect::<Vec<_>>()
        };
        // Stable, as `sort_by` is: even the ties' order agrees.
        assert_eq!(bits(&got), bits(&want));
    }

    #[test]
    fn the_radix_sort_keeps_one_height_or_none() {
        assert!(sorted_descending(Vec::new()).is_empty());
        let same = vec![(1.5, 1.0), (1.5, 2.0), (1.5, 3.0)];
        assert_eq!(sorted_descending(same.clone()), same);
    }
}

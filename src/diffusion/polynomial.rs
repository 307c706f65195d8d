//! `exp(−tA) f` as a Chebyshev polynomial in `A = M⁻¹K` itself: no
//! factorisation, no solves, one stencil product per degree.
//!
//! `M` is the lumped (diagonal) mass, so `A` is similar to the symmetric
//! `M^{-1/2} K M^{-1/2}`: real eigenvalues `μ ≥ 0` (K is positive
//! semi-definite) with `M`-orthogonal eigenvectors. Gershgorin's theorem on
//! the rows of `A` bounds them by `L = max_i (K_ii + Σ_j |K_ij|) / m_i`.
//! On `x ∈ [0, L]`, with `x = L(1 + s)/2` and `β = tL/2`,
//!
//! `e^{−tx} = e^{−β} e^{−βs} = Σ_j c_j T_j(s)`, `c_0 = Ĩ_0`, `c_j = 2(−1)^j Ĩ_j`,
//!
//! where `Ĩ_j = e^{−β} I_j(β)` are scaled modified Bessel functions (the
//! generating function `e^{z cos θ} = I_0(z) + 2 Σ I_j(z) cos jθ`). The
//! series is cut after degree `d` and `c_0` is raised by the cut tail at
//! `s = −1` so that `p(0) = 1` exactly: constants stay constant and the
//! mass-weighted mean is preserved, as with the resolvent scheme. With the
//! tail `T_d = Σ_{j>d} Ĩ_j`, every mode's transmission error is at most
//! `|cut series| + |correction| ≤ 2T_d + 2T_d = 4T_d`, a bound that holds on
//! any mesh because it holds on all of `[0, L]`.
//!
//! The degree grows like `√(tL)`, i.e. like cut-off / node spacing: about
//! 270 for a 2.5 mm cut-off on a regular 0.01 mm lattice, 298 on the
//! benchmark's lattice with 10 % probe jitter (closer nodes raise `L`). Each degree costs one pass
//! over the lattice (memory bound, both cores), against a factor with
//! ~55 non-zeros per node read twice per solve for the resolvent scheme; see
//! `docs/benchmarks.md` for where one beats the other.

use crate::mesh::Operators;
use rayon::prelude::*;

/// The stiffness matrix as a lattice stencil in node numbering, padded by
/// one row and one node on both sides so that every neighbour index of an
/// interior node is in range (padding and missing nodes carry zero weights).
pub(super) struct Stencil {
    nv: usize,
    nodes: usize,
    pad: usize,
    /// `K_ii`.
    diag: Vec<f64>,
    /// Weights `w` (`K_ij = −w`) to nodes `n + 1`, `n + nv`, `n + nv + 1`.
    forward: Vec<[f64; 3]>,
    /// `1/m_i`, zero where a node has no vertex or no area.
    inv_mass: Vec<f64>,
    /// Padded position of each vertex.
    position_of_vertex: Vec<usize>,
}

impl Stencil {
    pub(super) fn new(ops: &Operators) -> Stencil {
        let (nu, nv, node_of_vertex) = ops.lattice();
        let nodes = nu * nv;
        let pad = nv + 1;
        let len = nodes + 2 * pad;
        let mut diag = vec![0.0; len];
        let mut forward = vec![[0.0; 3]; len];
        let mut inv_mass = vec![0.0; len];
        let position_of_vertex: Vec<usize> = node_of_vertex.iter().map(|&n| n + pad).collect();
        for (v, &p) in position_of_vertex.iter().enumerate() {
            if ops.mass[v] > 0.0 {
                diag[p] = ops.diag[v];
                forward[p] = ops.forward[v];
                inv_mass[p] = 1.0 / ops.mass[v];
            }
        }
        Stencil {
            nv,
            nodes,
            pad,
            diag,
            forward,
            inv_mass,
            position_of_vertex,
        }
    }

    /// `(K x)` at padded position `p`.
    #[inline(always)]
    fn apply_at(&self, x: &[f64], p: usize) -> f64 {
        let nv = self.nv;
        let f = &self.forward;
        self.diag[p] * x[p]
            - f[p][0] * x[p + 1]
            - f[p][1] * x[p + nv]
            - f[p][2] * x[p + nv + 1]
            - f[p - 1][0] * x[p - 1]
            - f[p - nv][1] * x[p - nv]
            - f[p - nv - 1][2] * x[p - nv - 1]
    }

    /// Gershgorin's upper bound on the eigenvalues of `M⁻¹K` (1/mm²).
    pub(super) fn spectral_bound(&self) -> f64 {
        let (nv, f) = (self.nv, &self.forward);
        (self.pad..self.pad + self.nodes)
            .filter(|&p| self.inv_mass[p] > 0.0)
            .map(|p| {
                let off = f[p][0].abs()
                    + f[p][1].abs()
                    + f[p][2].abs()
                    + f[p - 1][0].abs()
                    + f[p - nv][1].abs()
                    + f[p - nv - 1][2].abs();
                (self.diag[p] + off) * self.inv_mass[p]
            })
            .fold(0.0, f64::max)
    }
}

/// Largest `β = tL/2` the polynomial scheme takes on: degree about
/// `√(2β·ln(1/tolerance))`, some 20 000 at 1e-4.
pub(super) const MAX_BETA: f64 = 2.0e7;

/// Degree and coefficients of the polynomial for one time.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct Polynomial {
    /// `c_j` in `T_j(s)`, `s = 2x/L − 1`.
    pub(crate) coefficients: Vec<f64>,
    /// `4 T_d`: bound on `|p(x) − e^{−tx}|` on `[0, L]` (corrected: the
    /// measured maximum of `|p(x) − e^{−t(x + sx²)}|` on a dense grid).
    pub(crate) error_bound: f64,
    /// `s` (mm²) of the bias correction the polynomial carries, 0 for none.
    pub(crate) correction_mm2: f64,
}

/// Above this degree the bias correction is left out (its coefficients
/// cost `O(d²)`, its error check `O(d²)` too); `auto` hands such times to
/// the resolvent anyway, which corrects them.
pub(super) const MAX_CORRECTED_DEGREE: usize = 3000;

impl Polynomial {
    /// The lowest degree (at least 1) whose bound is at most `tolerance`.
    pub(super) fn new(time: f64, spectral_bound: f64, tolerance: f64) -> Polynomial {
        let beta = 0.5 * time * spectral_bound;
        let bessel = scaled_bessel_i(beta);
        // tail[d] = Σ_{j>d} Ĩ_j, summed from the small end.
        let mut tail = vec![0.0; bessel.len()];
        for d in (0..bessel.len() - 1).rev() {
            tail[d] = tail[d + 1] + bessel[d + 1];
        }
        let degree = (1..bessel.len())
            .find(|&d| 4.0 * tail[d] <= tolerance)
            .unwrap_or(bessel.len() - 1);
        let mut coefficients: Vec<f64> = (0..=degree)
            .map(|j| match j {
                0 => bessel[0],
                _ if j % 2 == 0 => 2.0 * bessel[j],
                _ => -2.0 * bessel[j],
            })
            .collect();
        coefficients[0] += 2.0 * tail[degree];
        Polynomial {
            coefficients,
            error_bound: 4.0 * tail[degree],
            correction_mm2: 0.0,
        }
    }

    /// This polynomial (that of `exp(−tx)`) replaced by the interpolant of
    /// the bias-corrected `exp(−t(x + s x²))` at the Lobatto points of
    /// `[0, L]`, from this degree up until its error, measured on a dense
    /// grid, is at most `tolerance`. Near `x = 0`, where the transmission
    /// lives, the two functions differ little, so the degree hardly grows.
    /// `s = 0`, or a degree above [`MAX_CORRECTED_DEGREE`] (coefficients
    /// cost `O(d²)`), keeps the exact Bessel series.
    pub(super) fn corrected(
        self,
        time: f64,
        s: f64,
        spectral_bound: f64,
        tolerance: f64,
    ) -> Polynomial {
        if !(s > 0.0) || self.degree() > MAX_CORRECTED_DEGREE {
            return self;
        }
        let g = |x: f64| {
            let x = 0.5 * spectral_bound * (1.0 + x);
            (-time * (x + s * x * x)).exp()
        };
        let mut d = self.degree().max(2);
        loop {
            let mut c = super::lobatto_coefficients(g, d);
            // p(−1) = p(x = 0) = 1 exactly: constants stay constant.
            let at_zero: f64 = c
                .iter()
                .enumerate()
                .map(|(j, cj)| if j % 2 == 0 { *cj } else { -cj })
                .sum();
            c[0] += 1.0 - at_zero;
            let error = super::dense_error(&c, g);
            if error <= tolerance || d >= MAX_CORRECTED_DEGREE {
                return Polynomial {
                    coefficients: c,
                    error_bound: error,
                    correction_mm2: s,
                };
            }
            d += (d / 10).max(2);
        }
    }

    pub(super) fn degree(&self) -> usize {
        self.coefficients.len() - 1
    }

    /// `p` at `x ∈ [0, L]` (Clenshaw), for tests.
    #[cfg(test)]
    fn eval(&self, x: f64, spectral_bound: f64) -> f64 {
        super::chebyshev_eval(&self.coefficients, 2.0 * x / spectral_bound - 1.0)
    }
}

/// `Ĩ_j = e^{−β} I_j(β)` for `j = 0..=J`, with `J` far enough that the rest
/// is below 1e-30 of the total, by Miller's backward recurrence
/// `I_{j−1} = (2j/β) I_j + I_{j+1}` normalised with
/// `I_0 + 2 Σ_{j≥1} I_j = e^β`. All terms are positive: no cancellation.
fn scaled_bessel_i(beta: f64) -> Vec<f64> {
    if !(beta > 0.0) {
        return vec![1.0, 0.0];
    }
    // I_j/I_0 ≈ exp(−j²/2β) while j ≪ β and falls faster beyond: 12√β + 40
    // terms leave out less than exp(−72).
    let top = (12.0 * beta.sqrt() + 40.0).ceil() as usize;
    let mut b = vec![0.0; top + 2];
    b[top] = 1e-280;
    for j in (1..=top).rev() {
        b[j - 1] = (2.0 * j as f64 / beta) * b[j] + b[j + 1];
        if b[j - 1] > 1e250 {
            for x in &mut b[j - 1..] {
                *x *= 1e-250;
            }
        }
    }
    b.truncate(top + 1);
    let norm = b[0] + 2.0 * b[1..].iter().sum::<f64>();
    for x in &mut b {
        *x /= norm;
    }
    b
}

/// Node rows per parallel task.
const ROWS_PER_TASK: usize = 16;

/// `p_q(A) f` for every polynomial, sharing one Chebyshev recurrence
/// `w_{j+1} = 2 S w_j − w_{j−1}`, `S = (2/L) A − I`. Returns one vector per
/// polynomial in vertex numbering (vertices without area keep `f`) and the
/// number of stencil products.
///
/// One pass over the lattice per degree computes `w_{j+1}` and adds it to
/// the partial sums of the polynomials whose degree reaches `j + 1`; a
/// short polynomial stops costing memory traffic once it is complete.
///
/// Longer than most functions here on purpose: the recurrence, the
/// parallel row sweep and the partial sums share three buffers rotated in
/// place per degree; split, they would need copies per degree or lifetimes
/// that hide the recurrence.
pub(super) fn apply(
    stencil: &Stencil,
    spectral_bound: f64,
    f: &[f64],
    polynomials: &[Polynomial],
) -> (Vec<Vec<f64>>, usize) {
    let nodes = stencil.nodes;
    let pad = stencil.pad;
    let len = stencil.diag.len();
    // Longest first, so the polynomials still running are a prefix.
    let mut order: Vec<usize> = (0..polynomials.len()).collect();
    order.sort_by_key(|&q| std::cmp::Reverse(polynomials[q].degree()));
    let degree = order.first().map_or(0, |&q| polynomials[q].degree());
    let running = |j: usize| {
        order
            .iter()
            .take_while(|&&q| polynomials[q].degree() >= j)
            .count()
    };
    // S x at position p = scale[p]·(K x)[p] − x[p].
    let scale: Vec<f64> = stencil
        .inv_mass
        .iter()
        .map(|m| 2.0 * m / spectral_bound)
        .collect();
    let mut w_prev = vec![0.0; len];
    for (v, &p) in stencil.position_of_vertex.iter().enumerate() {
        w_prev[p] = f[v];
    }
    let c = |q: usize, j: usize| polynomials[order[q]].coefficients[j];
    // sums[q][p − pad]: partial sum of polynomial order[q]; c_0 f to start.
    let mut sums: Vec<Vec<f64>> = (0..order.len())
        .map(|q| {
            w_prev[pad..pad + nodes]
                .iter()
                .map(|x| c(q, 0) * x)
                .collect()
        })
        .collect();
    let mut w = vec![0.0; len];
    let chunk = ROWS_PER_TASK * stencil.nv.max(1);
    for j in 1..=degree {
        let active = running(j);
        let coefficients: Vec<f64> = (0..active).map(|q| c(q, j)).collect();
        let mut sum_chunks: Vec<Vec<&mut [f64]>> = (0..nodes.div_ceil(chunk))
            .map(|_| Vec::with_capacity(active))
            .collect();
        for sum in sums.iter_mut().take(active) {
            for (t, part) in sum.chunks_mut(chunk).enumerate() {
                sum_chunks[t].push(part);
            }
        }
        // j = 1: w_1 = S w_0 (into `w`); then w_{j+1} = 2 S w_j − w_{j−1}
        // (into `w_prev`, which is then swapped in).
        let first = j == 1;
        let (x, out): (&[f64], &mut [f64]) = if first {
            (&w_prev, &mut w)
        } else {
            (&w, &mut w_prev)
        };
        out[pad..pad + nodes]
            .par_chunks_mut(chunk)
            .zip(sum_chunks.par_iter_mut())
            .enumerate()
            .for_each(|(t, (out, parts))| {
                let start = pad + t * chunk;
                for (o, wp) in out.iter_mut().enumerate() {
                    let p = start + o;
                    let sx = scale[p] * stencil.apply_at(x, p) - x[p];
                    let next = if first { sx } else { 2.0 * sx - *wp };
                    *wp = next;
                    for (part, cq) in parts.iter_mut().zip(&coefficients) {
                        part[o] += cq * next;
                    }
                }
            });
        if !first {
            std::mem::swap(&mut w, &mut w_prev);
        }
    }
    let mut values = vec![Vec::new(); polynomials.len()];
    for (q, sum) in sums.iter().enumerate() {
        values[order[q]] = stencil
            .position_of_vertex
            .iter()
            .enumerate()
            .map(|(v, &p)| {
                if stencil.inv_mass[p] > 0.0 {
                    sum[p - pad]
                } else {
                    f[v]
                }
            })
            .collect();
    }
    (values, degree.max(1))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// I_0(1) = 1.2660658777520082, I_1(1) = 0.5651591039924851,
    /// I_5(10) = 777.1882864032599 (Abramowitz & Stegun, table 9.8/9.11).
    #[test]
    fn scaled_bessel_values_match_tables() {
        let b = scaled_bessel_i(1.0);
        let e = (-1.0f64).exp();
        assert!((b[0] - 1.2660658777520082 * e).abs() < 1e-15);
        assert!((b[1] - 0.5651591039924851 * e).abs() < 1e-15);
        let b = scaled_bessel_i(10.0);
        assert!((b[5] / (777.1882864032599 * (-10.0f64).exp()) - 1.0).abs() < 1e-13);
        // Large argument: normalised and decaying like exp(−j²/2β).
        let b = scaled_bessel_i(5000.0);
        let total = b[0] + 2.0 * b[1..].iter().sum::<f64>();
        assert!((total - 1.0).abs() < 1e-14);
        let asymptotic = 1.0 / (2.0 * std::f64::consts::PI * 5000.0f64).sqrt();
        assert!((b[0] / asymptotic - 1.0).abs() < 1e-4);
    }

    /// The bound holds against the true exponential on a dense grid, the
    /// polynomial is 1 at 0 to rounding, and the degree grows like √(tL).
    #[test]
    fn polynomial_error_is_within_its_bound_and_exact_at_zero() {
        for &(t, l) in &[
            (0.0011, 8.0e4),
            (0.0112, 8.0e4),
            (0.11, 8.0e4),
            (0.11, 8.0),
            (1e-9, 1.0),
        ] {
            for tol in [1e-4, 1e-8] {
                let p = Polynomial::new(t, l, tol);
                assert!(p.error_bound <= tol);
                assert!((p.eval(0.0, l) - 1.0).abs() < 1e-13);
                let worst = (0..=20_000)
                    .map(|i| {
                        let x = l * i as f64 / 20_000.0;
                        (p.eval(x, l) - (-t * x).exp()).abs()
                    })
                    .fold(0.0, f64::max);
                assert!(
                    worst <= p.error_bound + 1e-13,
                    "t {t} L {l}: {worst} > {}",
                    p.error_bound
                );
            }
        }
        let d1 = Polynomial::new(0.11, 8.0e4, 1e-4).degree();
        let d4 = Polynomial::new(0.11 * 16.0, 8.0e4, 1e-4).degree();
        assert!((3.5..4.5).contains(&(d4 as f64 / d1 as f64)), "{d1} {d4}");
    }
}

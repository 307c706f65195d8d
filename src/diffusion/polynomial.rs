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
//! benchmark's lattice with 10 % probe jitter (closer nodes raise `L`). Each degree costs one
//! stencil product per node, several degrees fused per pass over the
//! lattice so that the passes are not memory bound ([`apply`]), against a
//! factor with ~55 non-zeros per node read twice per solve for the
//! resolvent scheme; see `docs/benchmarks.md` for where one beats the other.

use crate::mesh::Operators;
use rayon::prelude::*;
use std::ops::Range;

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

    /// `(K x)` at padded position `p`: the operations [`Stencil::apply_s`]
    /// repeats, for the tests' reference recurrence.
    #[cfg(test)]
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

    /// `S x = scale·(K x) − x` on positions `a .. a + out.len()`, from `x`
    /// on `a − (nv + 1) .. a + out.len() + nv + 1` and `scale` on the
    /// positions themselves. The operations of `apply_at` in its order, one
    /// node at a time, on slices all cut to `out`'s length so that the loop
    /// needs no bounds checks.
    fn apply_s(&self, a: usize, scale: &[f64], x: &[f64], out: &mut [f64]) {
        let n = out.len();
        let reach = self.nv + 1;
        let (x_mr, x_mnv) = (&x[..n], &x[1..n + 1]);
        let (x_m1, x_0, x_p1) = (
            &x[reach - 1..reach - 1 + n],
            &x[reach..reach + n],
            &x[reach + 1..reach + 1 + n],
        );
        let (x_pnv, x_pr) = (
            &x[2 * reach - 1..2 * reach - 1 + n],
            &x[2 * reach..2 * reach + n],
        );
        let f = &self.forward[a - reach..a + n];
        let (f_mr, f_mnv, f_m1, f_0) = (
            &f[..n],
            &f[1..n + 1],
            &f[reach - 1..reach - 1 + n],
            &f[reach..reach + n],
        );
        let (diag, scale) = (&self.diag[a..a + n], &scale[..n]);
        for i in 0..n {
            let k = diag[i] * x_0[i]
                - f_0[i][0] * x_p1[i]
                - f_0[i][1] * x_pnv[i]
                - f_0[i][2] * x_pr[i]
                - f_m1[i][0] * x_m1[i]
                - f_mnv[i][1] * x_mnv[i]
                - f_mr[i][2] * x_mr[i];
            out[i] = scale[i] * k - x_0[i];
        }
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

/// How a run of the recurrence is cut into sweeps, bands and chunks. Every
/// blocking gives the same bits: it changes which degrees of which nodes
/// are computed together, never the operations on a node or their order.
#[derive(Clone, Copy, Debug)]
struct Blocking {
    /// Degrees fused into one sweep over the lattice.
    degrees_per_sweep: usize,
    /// Lattice rows a band (one parallel task) owns.
    band_rows: usize,
    /// Positions one degree advances by per pipeline step.
    chunk: usize,
}

/// Measured on the 1000 × 1000 benchmark (docs/benchmarks.md, issue 27).
const BLOCKING: Blocking = Blocking {
    degrees_per_sweep: 8,
    band_rows: 128,
    chunk: 1024,
};

/// `p_q(A) f` for every polynomial, sharing one Chebyshev recurrence
/// `w_{j+1} = 2 S w_j − w_{j−1}`, `S = (2/L) A − I`. Returns one vector per
/// polynomial in vertex numbering (vertices without area keep `f`) and the
/// number of stencil products.
///
/// One degree at a time, the recurrence would stream the stencil, two
/// vectors and the partial sums from memory once per degree (about 100
/// bytes a node); it would be memory bound. Instead each sweep over the
/// lattice takes [`Blocking::degrees_per_sweep`] degrees at once
/// (temporal blocking, see [`Sweep`]): the intermediate degrees live in
/// windows of a few rows that stay in cache, and the stencil is read once
/// per sweep. A short polynomial stops costing additions once it is
/// complete.
pub(super) fn apply(
    stencil: &Stencil,
    spectral_bound: f64,
    f: &[f64],
    polynomials: &[Polynomial],
) -> (Vec<Vec<f64>>, usize) {
    apply_blocked(stencil, spectral_bound, f, polynomials, BLOCKING)
}

/// [`apply`] with a given blocking (the tests vary it).
fn apply_blocked(
    stencil: &Stencil,
    spectral_bound: f64,
    f: &[f64],
    polynomials: &[Polynomial],
    blocking: Blocking,
) -> (Vec<Vec<f64>>, usize) {
    // Longest first, so the polynomials still running are a prefix.
    let mut order: Vec<usize> = (0..polynomials.len()).collect();
    order.sort_by_key(|&q| std::cmp::Reverse(polynomials[q].degree()));
    let coefficients: Vec<&[f64]> = order
        .iter()
        .map(|&q| &polynomials[q].coefficients[..])
        .collect();
    let degree = coefficients.first().map_or(0, |c| c.len() - 1);
    // S x at position p = scale[p]·(K x)[p] − x[p].
    let scale: Vec<f64> = stencil
        .inv_mass
        .iter()
        .map(|m| 2.0 * m / spectral_bound)
        .collect();
    let len = stencil.diag.len();
    let mut cur = vec![0.0; len];
    for (v, &p) in stencil.position_of_vertex.iter().enumerate() {
        cur[p] = f[v];
    }
    let inside = stencil.pad..stencil.pad + stencil.nodes;
    // sums[q][p − pad]: partial sum of polynomial order[q]; c_0 f to start.
    let mut sums: Vec<Vec<f64>> = coefficients
        .iter()
        .map(|c| cur[inside.clone()].iter().map(|x| c[0] * x).collect())
        .collect();
    // w_{−1}: degree 1 is S w_0 alone and never reads it.
    let mut prev = vec![0.0; len];
    // Each sweep reads (prev, cur) and writes its last two degrees here, so
    // that no band reads what another writes.
    let mut next = [vec![0.0; len], vec![0.0; len]];
    let mut done = 0;
    while done < degree {
        let levels = blocking.degrees_per_sweep.min(degree - done);
        let sweep = Sweep::new(stencil, &scale, &coefficients, done, levels, blocking);
        sweep.run([&prev, &cur], &mut next, &mut sums);
        std::mem::swap(&mut prev, &mut next[0]);
        std::mem::swap(&mut cur, &mut next[1]);
        done += levels;
    }
    (by_vertex(stencil, f, &sums, &order), degree.max(1))
}

/// The partial sums (padded positions, longest polynomial first) as one
/// vector per polynomial in vertex numbering; vertices without area keep
/// `f`.
fn by_vertex(stencil: &Stencil, f: &[f64], sums: &[Vec<f64>], order: &[usize]) -> Vec<Vec<f64>> {
    let mut values = vec![Vec::new(); order.len()];
    for (q, sum) in sums.iter().enumerate() {
        values[order[q]] = stencil
            .position_of_vertex
            .iter()
            .enumerate()
            .map(|(v, &p)| {
                if stencil.inv_mass[p] > 0.0 {
                    sum[p - stencil.pad]
                } else {
                    f[v]
                }
            })
            .collect();
    }
    values
}

/// One sweep over the lattice: degrees `base + 1 ..= base + levels` (level
/// `t` is degree `base + t`) from `w_{base−1}` and `w_base`.
///
/// Level `t` at position `p` needs level `t − 1` on `p ± (nv + 1)` (the
/// stencil's reach) and level `t − 2` at `p`, so the levels run as a skewed
/// pipeline along the positions, each `nv + 1` behind the one below. The
/// lattice is cut into bands of rows, one parallel task each; a band
/// recomputes, from the sweep's input, the `(levels − t)(nv + 1)` positions
/// on either side of its own that level `t` needs (overlapped tiling), so
/// the bands share nothing but that input.
struct Sweep<'a> {
    stencil: &'a Stencil,
    scale: &'a [f64],
    /// Degree of the sweep's input `w_base`.
    base: usize,
    /// Per level `1..=levels`: the coefficients of that degree of the
    /// polynomials still running (a prefix, longest first).
    coefficients: Vec<Vec<f64>>,
    blocking: Blocking,
}

impl<'a> Sweep<'a> {
    fn new(
        stencil: &'a Stencil,
        scale: &'a [f64],
        longest_first: &[&[f64]],
        base: usize,
        levels: usize,
        blocking: Blocking,
    ) -> Sweep<'a> {
        let coefficients = (base + 1..=base + levels)
            .map(|j| {
                longest_first
                    .iter()
                    .take_while(|c| c.len() > j)
                    .map(|c| c[j])
                    .collect()
            })
            .collect();
        Sweep {
            stencil,
            scale,
            base,
            coefficients,
            blocking,
        }
    }

    fn levels(&self) -> usize {
        self.coefficients.len()
    }

    /// The stencil's reach in positions: `p ± (nv + 1)`.
    fn reach(&self) -> usize {
        self.stencil.nv + 1
    }

    /// Adds the sweep's degrees to `sums` and writes its last two degrees
    /// (`w_{base+levels−1}`, `w_{base+levels}`) to `output`, from `input`
    /// (`w_{base−1}`, `w_base`).
    fn run(&self, input: [&[f64]; 2], output: &mut [Vec<f64>; 2], sums: &mut [Vec<f64>]) {
        let (pad, nodes) = (self.stencil.pad, self.stencil.nodes);
        let band = (self.blocking.band_rows * self.stencil.nv).max(1);
        let mut parts: Vec<Vec<&mut [f64]>> = (0..nodes.div_ceil(band))
            .map(|_| Vec::with_capacity(sums.len()))
            .collect();
        for sum in sums.iter_mut() {
            for (b, part) in sum.chunks_mut(band).enumerate() {
                parts[b].push(part);
            }
        }
        let [out_prev, out_cur] = output;
        out_prev[pad..pad + nodes]
            .par_chunks_mut(band)
            .zip(out_cur[pad..pad + nodes].par_chunks_mut(band))
            .zip(parts.par_iter_mut())
            .enumerate()
            .for_each(|(b, ((prev, cur), parts))| {
                let start = pad + b * band;
                Band::new(self, input, start..start + cur.len()).run([prev, cur], parts);
            });
    }

    /// Level values on positions `start .. start + out.len()`: zero on the
    /// padding, `S x` (degree 1) or `2 S x − wp` on the lattice, where `x`
    /// is the level below and `wp` the one below that.
    fn step(&self, start: usize, x: View, wp: Option<View>, out: &mut [f64]) {
        let end = start + out.len();
        let (pad, nodes) = (self.stencil.pad, self.stencil.nodes);
        let a = start.max(pad).min(end);
        let b = end.min(pad + nodes).max(a);
        out[..a - start].fill(0.0);
        out[b - start..].fill(0.0);
        if a == b {
            return;
        }
        let body = &mut out[a - start..b - start];
        let reach = self.reach();
        let x = x.get(a - reach..b + reach);
        self.stencil.apply_s(a, &self.scale[a..b], x, body);
        if let Some(wp) = wp {
            for (o, w) in body.iter_mut().zip(wp.get(a..b)) {
                *o = 2.0 * *o - w;
            }
        }
    }
}

/// One band's share of a sweep: level by level, its own positions `owned`
/// and the halo the levels above need, in windows that slide along it.
struct Band<'a> {
    sweep: &'a Sweep<'a>,
    /// `w_{base−1}`, `w_base`: levels −1 and 0.
    input: [&'a [f64]; 2],
    owned: Range<usize>,
    /// Level `t` in `windows[t − 1]`.
    windows: Vec<Window>,
}

impl<'a> Band<'a> {
    fn new(sweep: &'a Sweep<'a>, input: [&'a [f64]; 2], owned: Range<usize>) -> Band<'a> {
        let levels = sweep.levels();
        let reach = sweep.reach();
        let len = input[1].len();
        let capacity = 2 * reach + 4 * sweep.blocking.chunk;
        let windows = (1..=levels)
            .map(|t| {
                let halo = (levels - t) * reach;
                let span = owned.start.saturating_sub(halo)..(owned.end + halo).min(len);
                Window::new(span, capacity)
            })
            .collect();
        Band {
            sweep,
            input,
            owned,
            windows,
        }
    }

    /// Steps every level on, lowest first, until the top level has all the
    /// owned positions; `out` gets the top two levels there.
    fn run(mut self, mut out: [&mut [f64]; 2], sums: &mut [&mut [f64]]) {
        let top = self.windows.len();
        if top == 1 {
            out[0].copy_from_slice(&self.input[1][self.owned.clone()]);
        }
        while !self.windows[top - 1].is_complete() {
            for t in 1..=top {
                if let Some(chunk) = self.advance(t) {
                    self.emit(t, chunk, &mut out, sums);
                }
            }
        }
    }

    /// Computes level `t` on the next positions it can (at most a chunk)
    /// and returns them.
    fn advance(&mut self, t: usize) -> Option<Range<usize>> {
        let start = self.windows[t - 1].end;
        let end = self.reachable(t);
        if end <= start {
            return None;
        }
        let keep = self.still_read(t);
        let (below, rest) = self.windows.split_at_mut(t - 1);
        let x = stage(below, self.input, t);
        let wp = (self.sweep.base + t > 1).then(|| stage(below, self.input, t - 1));
        let out = rest[0].append(end - start, keep);
        self.sweep.step(start, x, wp, out);
        Some(start..end)
    }

    /// Where level `t`'s next chunk can end: a chunk on, but no further
    /// than the level below has the stencil's reach beyond it (unless that
    /// level is complete) and the level two below has the position itself.
    fn reachable(&self, t: usize) -> usize {
        let own = &self.windows[t - 1];
        let mut end = own.stop.min(own.end + self.sweep.blocking.chunk);
        if t >= 2 && !self.windows[t - 2].is_complete() {
            end = end.min(self.windows[t - 2].end.saturating_sub(self.sweep.reach()));
        }
        if t >= 3 {
            end = end.min(self.windows[t - 3].end);
        }
        end
    }

    /// The first position of level `t` the two levels above still read.
    fn still_read(&self, t: usize) -> usize {
        let reach = self.sweep.reach();
        let above = self
            .windows
            .get(t)
            .map_or(usize::MAX, |w| w.end.saturating_sub(reach));
        let two_above = self.windows.get(t + 1).map_or(usize::MAX, |w| w.end);
        above.min(two_above)
    }

    /// Adds level `t` on the owned part of `chunk` to the partial sums of
    /// the polynomials still running, and copies the top two levels to
    /// `out`.
    fn emit(
        &self,
        t: usize,
        chunk: Range<usize>,
        out: &mut [&mut [f64]; 2],
        sums: &mut [&mut [f64]],
    ) {
        let (lo, hi) = (
            chunk.start.max(self.owned.start),
            chunk.end.min(self.owned.end),
        );
        if lo >= hi {
            return;
        }
        let values = self.windows[t - 1].view().get(lo..hi);
        let at = lo - self.owned.start..hi - self.owned.start;
        for (sum, c) in sums.iter_mut().zip(&self.sweep.coefficients[t - 1]) {
            for (s, w) in sum[at.clone()].iter_mut().zip(values) {
                *s += c * w;
            }
        }
        let top = self.windows.len();
        if t + 1 >= top {
            out[t + 1 - top][at].copy_from_slice(values);
        }
    }
}

/// Stage `u` of a band's pipeline, level `u − 1`: the sweep's input for
/// levels −1 and 0, else the window of the level (`below` holds levels 1
/// up to the one being computed).
fn stage<'b>(below: &'b [Window], input: [&'b [f64]; 2], u: usize) -> View<'b> {
    match u {
        0 | 1 => View {
            origin: 0,
            values: input[u],
        },
        _ => below[u - 2].view(),
    }
}

/// One level's values on a stretch of consecutive positions that slides
/// along the band: what the two levels above still read and the chunk
/// being written, a few rows that stay in cache. Not a circular buffer, so
/// that every read is one slice; when full, what is still read moves to the
/// front (about two rows, every four chunks).
struct Window {
    /// Position of `values[0]`.
    origin: usize,
    /// The positions computed so far end here.
    end: usize,
    /// All the positions of the level end here.
    stop: usize,
    values: Vec<f64>,
}

impl Window {
    fn new(span: Range<usize>, capacity: usize) -> Window {
        Window {
            origin: span.start,
            end: span.start,
            stop: span.end,
            values: vec![0.0; capacity.min(span.len())],
        }
    }

    fn is_complete(&self) -> bool {
        self.end == self.stop
    }

    fn view(&self) -> View<'_> {
        View {
            origin: self.origin,
            values: &self.values[..self.end - self.origin],
        }
    }

    /// Room for the next `n` positions; if there is none, the positions
    /// before `keep` are dropped first.
    fn append(&mut self, n: usize, keep: usize) -> &mut [f64] {
        if self.end + n - self.origin > self.values.len() {
            let keep = keep.clamp(self.origin, self.end);
            self.values
                .copy_within(keep - self.origin..self.end - self.origin, 0);
            self.origin = keep;
            let needed = self.end + n - self.origin;
            if needed > self.values.len() {
                self.values.resize(needed, 0.0);
            }
        }
        let at = self.end - self.origin;
        self.end += n;
        &mut self.values[at..at + n]
    }
}

/// Values of one level on consecutive positions from `origin`.
#[derive(Clone, Copy)]
struct View<'a> {
    origin: usize,
    values: &'a [f64],
}

impl<'a> View<'a> {
    fn get(self, positions: Range<usize>) -> &'a [f64] {
        &self.values[positions.start - self.origin..positions.end - self.origin]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Node rows per parallel task.
    const ROWS_PER_TASK: usize = 16;

    /// The recurrence one degree per pass over the lattice, as `apply` was
    /// before temporal blocking: the bits [`apply`] must reproduce.
    ///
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
    fn reference_apply(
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
        // The layout back to vertices is shared: only the recurrence is
        // the reference.
        (by_vertex(stencil, f, &sums, &order), degree.max(1))
    }

    /// splitmix64: a small generator, so that the tests need no crate.
    struct Random(u64);

    impl Random {
        fn next(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^ (z >> 31)
        }

        /// Uniform on [0, 1).
        fn unit(&mut self) -> f64 {
            (self.next() >> 11) as f64 / (1u64 << 53) as f64
        }

        fn chance(&mut self, p: f64) -> bool {
            self.unit() < p
        }
    }

    /// A random `nu × nv` stencil with a fraction `missing` of its nodes
    /// without a vertex and as many vertices without area, some zero
    /// weights, and `f` with some zeros of either sign.
    fn random_problem(nu: usize, nv: usize, missing: f64, seed: u64) -> (Stencil, Vec<f64>) {
        let mut rng = Random(seed);
        let (nodes, pad) = (nu * nv, nv + 1);
        let len = nodes + 2 * pad;
        let mut stencil = Stencil {
            nv,
            nodes,
            pad,
            diag: vec![0.0; len],
            forward: vec![[0.0; 3]; len],
            inv_mass: vec![0.0; len],
            position_of_vertex: Vec::new(),
        };
        for p in pad..pad + nodes {
            if rng.chance(missing) {
                continue;
            }
            stencil.position_of_vertex.push(p);
            if rng.chance(missing) {
                continue;
            }
            stencil.diag[p] = 0.5 + 3.0 * rng.unit();
            for w in &mut stencil.forward[p] {
                *w = if rng.chance(0.1) { 0.0 } else { rng.unit() };
            }
            stencil.inv_mass[p] = 0.5 + 1.5 * rng.unit();
        }
        let f = (0..stencil.position_of_vertex.len())
            .map(|_| match rng.next() % 10 {
                0 => 0.0,
                1 => -0.0,
                _ => 2.0 * rng.unit() - 1.0,
            })
            .collect();
        (stencil, f)
    }

    fn random_polynomial(degree: usize, rng: &mut Random) -> Polynomial {
        Polynomial {
            coefficients: (0..=degree).map(|_| 2.0 * rng.unit() - 1.0).collect(),
            error_bound: 0.0,
            correction_mm2: 0.0,
        }
    }

    /// Blockings with tiny bands, chunks and sweeps besides the one used,
    /// so that small lattices cross band edges, window shifts and sweeps.
    fn blockings() -> Vec<Blocking> {
        let mut all = vec![BLOCKING];
        for degrees_per_sweep in [1, 2, 3, BLOCKING.degrees_per_sweep] {
            for (band_rows, chunk) in [(1, 1), (2, 3), (3, 64), (1000, 5)] {
                all.push(Blocking {
                    degrees_per_sweep,
                    band_rows,
                    chunk,
                });
            }
        }
        all
    }

    /// Asserts that `apply` and every blocking give the reference's bits.
    fn assert_same_bits(stencil: &Stencil, f: &[f64], polynomials: &[Polynomial]) {
        let bound = stencil.spectral_bound().max(1.0);
        let (expected, expected_count) = reference_apply(stencil, bound, f, polynomials);
        let bits = |values: &[Vec<f64>]| -> Vec<Vec<u64>> {
            values
                .iter()
                .map(|v| v.iter().map(|x| x.to_bits()).collect())
                .collect()
        };
        let (got, count) = apply(stencil, bound, f, polynomials);
        assert_eq!(count, expected_count);
        assert!(bits(&got) == bits(&expected), "apply differs");
        for blocking in blockings() {
            let (got, count) = apply_blocked(stencil, bound, f, polynomials, blocking);
            assert_eq!(count, expected_count);
            assert!(bits(&got) == bits(&expected), "{blocking:?} differs");
        }
    }

    #[test]
    fn every_lattice_shape_gives_the_reference_bits() {
        let shapes = [(1, 1), (1, 9), (9, 1), (2, 2), (3, 7), (7, 3), (37, 53)];
        for (k, &(nu, nv)) in shapes.iter().enumerate() {
            for missing in [0.0, 0.2] {
                let (stencil, f) = random_problem(nu, nv, missing, k as u64);
                let mut rng = Random(100 + k as u64);
                let polynomials = [random_polynomial(13, &mut rng)];
                assert_same_bits(&stencil, &f, &polynomials);
            }
        }
    }

    #[test]
    fn degrees_around_a_sweep_give_the_reference_bits() {
        let t = BLOCKING.degrees_per_sweep;
        let (stencil, f) = random_problem(37, 53, 0.1, 7);
        let mut rng = Random(8);
        for degree in [1, 2, t - 1, t, t + 1, 2 * t, 3 * t + 1, 150] {
            assert_same_bits(&stencil, &f, &[random_polynomial(degree, &mut rng)]);
        }
    }

    #[test]
    fn one_to_three_polynomials_of_different_degrees_give_the_reference_bits() {
        let t = BLOCKING.degrees_per_sweep;
        let (stencil, f) = random_problem(23, 31, 0.15, 9);
        let mut rng = Random(10);
        let sets: [&[usize]; 6] = [
            &[],
            &[5],
            &[1, 2],
            &[t, 3 * t + 2],
            &[30, 95, 29],
            &[2 * t + 1, 1, 2 * t],
        ];
        for degrees in sets {
            let polynomials: Vec<Polynomial> = degrees
                .iter()
                .map(|&d| random_polynomial(d, &mut rng))
                .collect();
            assert_same_bits(&stencil, &f, &polynomials);
        }
    }

    #[test]
    fn a_lattice_with_most_nodes_missing_gives_the_reference_bits() {
        let (stencil, f) = random_problem(19, 11, 0.6, 11);
        let mut rng = Random(12);
        let polynomials = [
            random_polynomial(40, &mut rng),
            random_polynomial(9, &mut rng),
        ];
        assert_same_bits(&stencil, &f, &polynomials);
    }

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

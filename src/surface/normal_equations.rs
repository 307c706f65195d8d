//! The sparse normal equations of least squares at per-point parameters
//! (Piegl & Tiller 9.4.3): `NᵀN P = Nᵀ Q`, with `N` the tensor-product
//! basis at the parameters, assembled per knot cell into a band, compressed
//! to a lower-triangular CSC matrix and factored by Cholesky.
//!
//! The fit solves them at every parameter-correction pass; the fit's
//! transmission reuses the factor of the last one ([`NormalEquations`]) or
//! forms its own at the feet. Every sum runs over fixed chunks added in
//! chunk order, so a rerun reproduces every digit whatever the threads do.

use super::bspline::{BSplineSurface, KnotVector, MAX_DEGREE};
use super::types::{FitError, NormalEquations};
use crate::linalg::{LowerCsc, SpdFactor};
use rayon::prelude::*;
use std::sync::Arc;

/// `NᵀN` at `params`, factored: the normal equations without a right-hand
/// side (the transmission brings its own). Refused when a control point
/// has no data under its basis function or the matrix is not positive
/// definite.
pub(crate) fn factored(
    params: Vec<(f64, f64)>,
    ku: &KnotVector,
    kv: &KnotVector,
) -> Result<NormalEquations, FitError> {
    let (gram, _) = normal_system(&params, None, ku, kv)?;
    factor(&gram, params)
}

fn factor(gram: &LowerCsc, params: Vec<(f64, f64)>) -> Result<NormalEquations, FitError> {
    let factor = SpdFactor::new(gram, None).map_err(|_| not_positive_definite())?;
    Ok(NormalEquations {
        params: Arc::new(params),
        factor: Arc::new(factor),
    })
}

/// The least-squares surface through `points` at `params` with the knots
/// `ku`, `kv`, and the normal equations it was solved from.
pub(crate) fn solve(
    points: &[[f64; 3]],
    params: Vec<(f64, f64)>,
    ku: &KnotVector,
    kv: &KnotVector,
) -> Result<(BSplineSurface, NormalEquations), FitError> {
    let (gram, rhs) = normal_system(&params, Some(points), ku, kv)?;
    let equations = factor(&gram, params)?;
    let control = crate::linalg::solve_factored(&equations.factor, &rhs);
    if control.iter().any(|c| !c.iter().all(|x| x.is_finite())) {
        return Err(FitError::NonFinite("control points".into()));
    }
    Ok((
        BSplineSurface::new(ku.clone(), kv.clone(), control),
        equations,
    ))
}

fn not_positive_definite() -> FitError {
    FitError::RankDeficient(
        "the normal equations are not positive definite (the data do not determine every \
         control point); use fewer control points"
            .into(),
    )
}

/// Points per chunk of the parallel sums (at least): fixed chunks summed
/// in chunk order, so the result does not depend on thread scheduling and
/// a rerun reproduces every digit.
const CHUNK: usize = 4096;

/// The basis functions that do not vanish at `(u, v)`: the first control
/// point's `(a, b)` and the values in u and v.
pub(crate) struct LocalBasis {
    pub(crate) a0: usize,
    pub(crate) b0: usize,
    pub nu: [f64; MAX_DEGREE + 1],
    pub nv: [f64; MAX_DEGREE + 1],
}

pub(crate) fn local_basis(ku: &KnotVector, kv: &KnotVector, u: f64, v: f64) -> LocalBasis {
    let su = ku.find_span(u);
    let sv = kv.find_span(v);
    let mut b = LocalBasis {
        a0: su - ku.degree(),
        b0: sv - kv.degree(),
        nu: [0.0; MAX_DEGREE + 1],
        nv: [0.0; MAX_DEGREE + 1],
    };
    ku.basis(su, u, &mut b.nu);
    kv.basis(sv, v, &mut b.nv);
    b
}

/// The length of the fixed chunks a parallel sum over `len` points is cut
/// into: at most 32, so the partial sums stay few, and at least
/// [`CHUNK`] points each.
pub(crate) fn sum_chunk(len: usize) -> usize {
    len.div_ceil(32).max(CHUNK)
}

/// The sum of `w wᵀ` (w the products of the u and v basis values) over
/// consecutive points in one knot cell. Lattice order keeps a cell's points
/// together, and the dense outer product vectorises where scattering each
/// point into the band does not.
struct CellSums {
    cell: Option<(usize, usize)>,
    w: Vec<f64>,
    /// Row-major; only the upper triangle (j ≥ i) is summed.
    m: Vec<f64>,
    q1: usize,
}

impl CellSums {
    fn new(p: usize, q: usize) -> CellSums {
        let k = (p + 1) * (q + 1);
        CellSums {
            cell: None,
            w: vec![0.0; k],
            m: vec![0.0; k * k],
            q1: q + 1,
        }
    }

    /// Adds a point; when it lies in another cell than the last, the last
    /// cell's sums go to `flush` first.
    fn add(&mut self, b: &LocalBasis, flush: &mut impl FnMut((usize, usize), &[f64])) {
        let cell = (b.a0, b.b0);
        if let Some(done) = self.cell.filter(|&c| c != cell) {
            flush(done, &self.m);
            self.m.fill(0.0);
        }
        self.cell = Some(cell);
        // Row by row: an index division per product cost more than the
        // product.
        for (row, &nu) in self.w.chunks_exact_mut(self.q1).zip(&b.nu) {
            for (w, &nv) in row.iter_mut().zip(&b.nv) {
                *w = nu * nv;
            }
        }
        let k = self.w.len();
        for (i, row) in self.m.chunks_exact_mut(k).enumerate() {
            let wi = self.w[i];
            row[i..]
                .iter_mut()
                .zip(&self.w[i..])
                .for_each(|(m, wj)| *m += wi * wj);
        }
    }

    /// Hands the last cell's sums to `flush`.
    fn finish(self, flush: &mut impl FnMut((usize, usize), &[f64])) {
        if let Some(cell) = self.cell {
            flush(cell, &self.m);
        }
    }
}

/// `NᵀN` at the parameters, as a lower-triangular CSC matrix; refused when
/// a control point has no data under its basis function.
#[cfg(test)]
fn normal_matrix(
    params: &[(f64, f64)],
    ku: &KnotVector,
    kv: &KnotVector,
) -> Result<LowerCsc, FitError> {
    normal_system(params, None, ku, kv).map(|(gram, _)| gram)
}

/// `NᵀN` at the parameters, as a lower-triangular CSC matrix (refused when
/// a control point has no data under its basis function), and, given the
/// points, `Nᵀ Q` for their three coordinates (empty without them).
///
/// The right-hand side is summed in the same loop and chunks as the
/// matrix, from the same basis values, instead of evaluating the basis
/// again for it (every parameter-correction pass solves these equations).
///
/// Kept whole on purpose: assembling NᵀN in a band and compressing it is
/// one algorithm (Piegl & Tiller 9.4.3), read against the book.
fn normal_system(
    params: &[(f64, f64)],
    points: Option<&[[f64; 3]]>,
    ku: &KnotVector,
    kv: &KnotVector,
) -> Result<(LowerCsc, Vec<[f64; 3]>), FitError> {
    let (p, q) = (ku.degree(), kv.degree());
    let (ncu, ncv) = (ku.n_ctrl(), kv.n_ctrl());
    let n = ncu * ncv;
    // Band storage: column c = (a, b) couples with rows (a + da, b + db),
    // da in 0..=p, db in -q..=q, restricted to rows >= c.
    let width = (p + 1) * (2 * q + 1);
    let slot = |da: usize, db: isize| da * (2 * q + 1) + (db + q as isize) as usize;
    // One knot cell's sums of basis products, into the band.
    let into_band = |gram: &mut [f64], (a0, b0): (usize, usize), m: &[f64]| {
        let k = (p + 1) * (q + 1);
        for i in 0..k {
            let (r1, c1) = (i / (q + 1), i % (q + 1));
            let col = (a0 + r1) * ncv + b0 + c1;
            for j in i..k {
                let (r2, c2) = (j / (q + 1), j % (q + 1));
                gram[col * width + slot(r2 - r1, c2 as isize - c1 as isize)] += m[i * k + j];
            }
        }
    };
    let chunk = sum_chunk(params.len());
    let partials: Vec<(Vec<f64>, Vec<[f64; 3]>)> = params
        .par_chunks(chunk)
        .enumerate()
        .map(|(c, prm)| {
            let pts = points.map(|pts| &pts[c * chunk..c * chunk + prm.len()]);
            let mut gram = vec![0.0; n * width];
            let mut rhs = vec![[0.0; 3]; if pts.is_some() { n } else { 0 }];
            let mut flush = |cell, m: &[f64]| into_band(&mut gram, cell, m);
            let mut cells = CellSums::new(p, q);
            for (k, &(u, v)) in prm.iter().enumerate() {
                let b = local_basis(ku, kv, u, v);
                if let Some(pts) = pts {
                    add_rhs(&mut rhs, &b, pts[k], (p, q, ncv));
                }
                cells.add(&b, &mut flush);
            }
            cells.finish(&mut flush);
            (gram, rhs)
        })
        .collect();
    let mut gram = vec![0.0; n * width];
    let mut rhs = vec![[0.0; 3]; if points.is_some() { n } else { 0 }];
    for (g, r) in &partials {
        gram.iter_mut().zip(g).for_each(|(a, b)| *a += b);
        rhs.iter_mut().zip(r).for_each(|(a, b)| {
            for d in 0..3 {
                a[d] += b[d];
            }
        });
    }
    // A control point whose support holds no data makes the system singular.
    let max_diag = (0..n)
        .map(|c| gram[c * width + slot(0, 0)])
        .fold(0.0, f64::max);
    if let Some(c) = (0..n).find(|&c| !(gram[c * width + slot(0, 0)] > 1e-12 * max_diag)) {
        return Err(FitError::RankDeficient(format!(
            "control point ({}, {}) has no measured point under its basis function \
             (a hole is larger than a knot span); use fewer control points",
            c / ncv,
            c % ncv
        )));
    }
    // Compress the band into a lower-triangular CSC matrix.
    let mut col_ptr = Vec::with_capacity(n + 1);
    let mut row_idx = Vec::with_capacity(n * width);
    let mut values = Vec::with_capacity(n * width);
    col_ptr.push(0usize);
    for c in 0..n {
        let (a, b) = (c / ncv, c % ncv);
        for da in 0..=p {
            for db in -(q as isize)..=(q as isize) {
                let (a2, b2) = (a + da, b as isize + db);
                if a2 >= ncu || b2 < 0 || b2 >= ncv as isize || (da == 0 && db < 0) {
                    continue;
                }
                row_idx.push(a2 * ncv + b2 as usize);
                values.push(gram[c * width + slot(da, db)]);
            }
        }
        col_ptr.push(row_idx.len());
    }
    let gram = LowerCsc {
        n,
        col_ptr,
        row_idx,
        values,
    };
    Ok((gram, rhs))
}

/// Adds the point `pt`, whose non-zero basis functions are `b`, to
/// `Nᵀ Q` (degrees `p`, `q`; `ncv` control points in v).
fn add_rhs(rhs: &mut [[f64; 3]], b: &LocalBasis, pt: [f64; 3], (p, q, ncv): (usize, usize, usize)) {
    for r1 in 0..=p {
        for c1 in 0..=q {
            let w1 = b.nu[r1] * b.nv[c1];
            let col = (b.a0 + r1) * ncv + b.b0 + c1;
            for d in 0..3 {
                rhs[col][d] += w1 * pt[d];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::surface::parameterisation::{averaging_knots, basis_matrix};
    use nalgebra::DMatrix;

    #[test]
    fn the_banded_normal_matrix_equals_the_dense_product_of_the_basis_matrix() {
        // Degree (3, 2), 9 × 7 control points, parameters in an order that
        // changes knot cell at almost every point and returns to cells
        // (as projected feet do), more than one chunk's worth of them.
        let ku = averaging_knots(&(0..40).map(|i| i as f64 / 39.0).collect::<Vec<_>>(), 3, 9);
        let kv = averaging_knots(&(0..30).map(|j| j as f64 / 29.0).collect::<Vec<_>>(), 2, 7);
        let params: Vec<(f64, f64)> = (0..3 * CHUNK)
            .map(|k| {
                let t = k as f64;
                (
                    (t * 0.618_033_988_75).fract(),
                    (t * 0.414_213_562_37).fract(),
                )
            })
            .collect();
        let gram = normal_matrix(&params, &ku, &kv).unwrap();
        // Independent: the dense N (one row per point, one column per
        // control point) from the full basis, and NᵀN.
        let (ncu, ncv) = (ku.n_ctrl(), kv.n_ctrl());
        let n = DMatrix::from_fn(params.len(), ncu * ncv, |k, c| {
            let (u, v) = params[k];
            basis_matrix(&[u], &ku)[(0, c / ncv)] * basis_matrix(&[v], &kv)[(0, c % ncv)]
        });
        let dense = n.transpose() * &n;
        let mut seen = vec![false; ncu * ncv * ncu * ncv];
        for c in 0..gram.n {
            for k in gram.col_ptr[c]..gram.col_ptr[c + 1] {
                let r = gram.row_idx[k];
                let want = dense[(r, c)];
                assert!(
                    (gram.values[k] - want).abs() <= 1e-12 * dense[(c, c)],
                    "({r}, {c}): {} against {want}",
                    gram.values[k]
                );
                seen[r * gram.n + c] = true;
            }
        }
        // Every non-zero of the lower triangle is stored.
        for c in 0..gram.n {
            for r in c..gram.n {
                assert!(
                    seen[r * gram.n + c] || dense[(r, c)] == 0.0,
                    "({r}, {c}) missing"
                );
            }
        }
    }
}

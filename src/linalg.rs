//! Sparse symmetric positive definite solves (faer's supernodal Cholesky).
//!
//! Matrices come in as the lower triangle in compressed sparse column form
//! with sorted row indices. A factor is computed once and reused for every
//! right-hand side.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, LltRef, SymbolicCholesky, SymmetricOrdering,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Par, Side};
use std::fmt;

/// The matrix was not numerically positive definite (or memory ran out).
#[derive(Debug, Clone, PartialEq)]
pub struct NotPositiveDefinite(pub String);

impl fmt::Display for NotPositiveDefinite {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "matrix is not positive definite: {}", self.0)
    }
}

impl std::error::Error for NotPositiveDefinite {}

/// Lower-triangular CSC matrix (row indices sorted within each column).
#[derive(Clone, Debug)]
pub struct LowerCsc {
    pub n: usize,
    pub(crate) col_ptr: Vec<usize>,
    pub(crate) row_idx: Vec<usize>,
    pub values: Vec<f64>,
}

/// A Cholesky factor `A = L Lᵀ` (with a fill-reducing permutation).
pub struct SpdFactor {
    symbolic: SymbolicCholesky<usize>,
    values: Vec<f64>,
    n: usize,
    par: Par,
}

impl SpdFactor {
    /// Symbolic analysis with the given fill-reducing ordering (`None`:
    /// approximate minimum degree), then numeric factorisation.
    pub fn new(a: &LowerCsc, ordering: Option<&[usize]>) -> Result<Self, NotPositiveDefinite> {
        let sym = SymbolicSparseColMatRef::new_checked(a.n, a.n, &a.col_ptr, None, &a.row_idx);
        let inverse: Vec<usize>;
        let ord = match ordering {
            Some(fwd) => {
                let mut inv = vec![0usize; fwd.len()];
                for (k, &v) in fwd.iter().enumerate() {
                    inv[v] = k;
                }
                inverse = inv;
                SymmetricOrdering::Custom(faer::perm::PermRef::new_checked(fwd, &inverse, a.n))
            }
            None => SymmetricOrdering::Amd,
        };
        let symbolic = factorize_symbolic_cholesky(sym, Side::Lower, ord, Default::default())
            .map_err(|e| NotPositiveDefinite(format!("{e:?}")))?;
        let mut f = SpdFactor {
            symbolic,
            values: Vec::new(),
            n: a.n,
            par: faer::get_global_parallelism(),
        };
        f.refactor(a)?;
        Ok(f)
    }

    /// Numeric factorisation of a matrix with the pattern given to `new`.
    pub(crate) fn refactor(&mut self, a: &LowerCsc) -> Result<(), NotPositiveDefinite> {
        let sym = SymbolicSparseColMatRef::new_checked(a.n, a.n, &a.col_ptr, None, &a.row_idx);
        let mat = SparseColMatRef::new(sym, &a.values);
        self.values.clear();
        self.values.resize(self.symbolic.len_val(), 0.0);
        let mut buf = MemBuffer::try_new(
            self.symbolic
                .factorize_numeric_llt_scratch::<f64>(self.par, Default::default()),
        )
        .map_err(|_| NotPositiveDefinite("out of memory".into()))?;
        self.symbolic
            .factorize_numeric_llt::<f64>(
                &mut self.values,
                mat,
                Side::Lower,
                LltRegularization::default(),
                self.par,
                MemStack::new(&mut buf),
                Default::default(),
            )
            .map_err(|e| NotPositiveDefinite(format!("{e:?}")))?;
        Ok(())
    }

    pub fn n(&self) -> usize {
        self.n
    }

    /// Non-zeros of the factor (memory and solve cost indicator).
    pub(crate) fn factor_nnz(&self) -> usize {
        self.symbolic.len_val()
    }

    /// Solves `A X = B` in place for the columns of `b` (column-major,
    /// `b.len() = n * k`).
    pub(crate) fn solve_in_place(&self, b: &mut [f64], k: usize) {
        assert_eq!(b.len(), self.n * k);
        // A single right-hand side is memory bound: the sequential solve is
        // faster (233 ms against 300-360 ms on a 1000x1000 lattice, 2 cores).
        let par = Par::Seq;
        let mut buf = MemBuffer::new(self.symbolic.solve_in_place_scratch::<f64>(k, par));
        let rhs = MatMut::from_column_major_slice_mut(b, self.n, k);
        LltRef::<'_, usize, f64>::new(&self.symbolic, &self.values).solve_in_place_with_conj(
            Conj::No,
            rhs,
            par,
            MemStack::new(&mut buf),
        );
    }
}

/// Solves `A X = B` with `A`'s factor, for three right-hand sides given as
/// points.
pub(crate) fn solve_factored(factor: &SpdFactor, rhs: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let n = factor.n();
    let mut b = vec![0.0; 3 * n];
    for (k, r) in rhs.iter().enumerate() {
        for d in 0..3 {
            b[d * n + k] = r[d];
        }
    }
    factor.solve_in_place(&mut b, 3);
    (0..n).map(|k| [b[k], b[n + k], b[2 * n + k]]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solves_a_tridiagonal_system_and_rejects_an_indefinite_one() {
        // A = tridiag(-1, 2, -1) of size 5; x = (1..5) gives b = (0,0,0,0,6).
        let n = 5;
        let mut col_ptr = vec![0];
        let mut row_idx = vec![];
        let mut values = vec![];
        for c in 0..n {
            row_idx.push(c);
            values.push(2.0);
            if c + 1 < n {
                row_idx.push(c + 1);
                values.push(-1.0);
            }
            col_ptr.push(row_idx.len());
        }
        let a = LowerCsc {
            n,
            col_ptr: col_ptr.clone(),
            row_idx: row_idx.clone(),
            values: values.clone(),
        };
        for ord in [None, Some(&[4usize, 2, 0, 1, 3][..])] {
            let f = SpdFactor::new(&a, ord).unwrap();
            let mut b = vec![0.0, 0.0, 0.0, 0.0, 6.0];
            f.solve_in_place(&mut b, 1);
            for (k, x) in b.iter().enumerate() {
                assert!((x - (k + 1) as f64).abs() < 1e-12);
            }
        }
        let mut bad = values;
        bad[0] = -2.0;
        let a = LowerCsc {
            n,
            col_ptr,
            row_idx,
            values: bad,
        };
        assert!(SpdFactor::new(&a, None).is_err());
    }
}

//! A robust diffusion filter in the spirit of ISO 16610-71 (robust
//! Gaussian regression): spikes and pits (dust, scratches, probe glitches)
//! are down-weighted by Tukey's biweight on the rough part, so that they no
//! longer pull the smooth part over a whole λc.
//!
//! # Derivation: the weights are a weighted mass
//!
//! The diffused function at time `t` is `u = exp(−tA) f`, `A = M⁻¹K`. With
//! `S = M^{-1/2} K M^{-1/2}` symmetric, `exp(−tA) = M^{-1/2} exp(−tS) M^{1/2}`,
//! so its entries are `G_ij m_j` with `G = M^{-1/2} exp(−tS) M^{-1/2}`
//! symmetric: `u_i = Σ_j G_ij m_j f_j`, the discrete heat kernel integrated
//! against the lumped mass (the vertex areas), and `Σ_j G_ij m_j = 1`
//! (constants are kept). So `u_i` is the minimiser over `w` of the local
//! least-squares functional `Σ_j G_ij m_j (f_j − w)²`: the plain filter is
//! a zeroth-order Gaussian regression with the heat kernel as its window.
//!
//! The robust filter replaces the square by Tukey's `ρ` (ISO 16610-31):
//! minimise `Σ_j G_ij m_j ρ(f_j − w)`. Setting the derivative to zero with
//! `ψ = ρ'` and the weights `δ_j = ψ(r_j)/r_j` gives
//! `Σ_j G_ij m_j δ_j (f_j − w) = 0`, i.e.
//!
//! `w_i = Σ_j G_ij (m_j δ_j) f_j / Σ_j G_ij (m_j δ_j) = [exp(−tA)(δ f)]_i / [exp(−tA) δ]_i`:
//!
//! the weights multiply the mass `m_j` (they enter as a weighted mass, or,
//! the same thing, as a weighted data term `δ f`), and the normalisation is
//! the same kernel applied to `δ` alone. Both are ordinary diffusions on
//! the unchanged operator, so every scheme and its error bound carry over.
//! As in ISO 16610-71, `r_j = f_j − w_j` is the rough part at node `j` (the
//! local regression's residual evaluated at its own node), and the weights
//! are iterated from the plain filter (`δ = 1`):
//!
//! `δ_j = (1 − (r_j/c)²)²` for `|r_j| < c`, else 0, `c = 3 σ̂`,
//! `σ̂ = 1.4826 · median |r|` (the MAD scale of the rough part, about the
//! median zero of a rough part), so `c = 4.4478 · median |r|`.
//!
//! With all weights 1 the quotient is the plain filter exactly (the
//! denominator is the diffused constant 1), so a surface without outliers
//! keeps its plain result up to the biweight's mild down-weighting of its
//! own extremes.

use super::{diffuse_corrected, DiffusionError, Scheme};
use crate::mesh::Operators;
use serde::{Deserialize, Serialize};

/// `c / median |r|` of Tukey's biweight: `3 × 1.4826`.
pub(crate) const TUKEY_C_PER_MAD: f64 = 3.0 * 1.4826;
/// Iterations at most.
pub const MAX_ITERATIONS: usize = 30;
/// Converged when no smooth value moves by more than this fraction of the
/// rough part's scale `σ̂` in one iteration.
pub const CONVERGENCE: f64 = 1e-4;
/// A node whose weight is below this counts as down-weighted.
pub(crate) const DOWN_WEIGHTED_BELOW: f64 = 0.5;

/// What the robust filter did, for result.json.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RobustReport {
    /// Reweighting iterations (two diffusions each).
    pub iterations: usize,
    /// Whether the last iteration moved the smooth part by at most
    /// [`CONVERGENCE`] × σ̂.
    pub converged: bool,
    /// Nodes with weight below [`DOWN_WEIGHTED_BELOW`].
    pub down_weighted: usize,
    /// Nodes with weight 0 (|rough| ≥ c): outliers ignored entirely.
    pub rejected: usize,
    /// Tukey's `c` of the last iteration (mm of rough part).
    pub tukey_c_mm: f64,
}

/// The robust smooth part of `f` at `time`, starting from the plain one.
pub fn robust_smooth(
    ops: &Operators,
    f: &[f64],
    time: f64,
    scheme: Scheme,
    correction_mm2: f64,
    plain: &[f64],
) -> Result<(Vec<f64>, RobustReport), DiffusionError> {
    let active: Vec<usize> = (0..ops.n()).filter(|&v| ops.mass[v] > 0.0).collect();
    let mut w = plain.to_vec();
    let mut report = RobustReport {
        iterations: 0,
        converged: false,
        down_weighted: 0,
        rejected: 0,
        tukey_c_mm: 0.0,
    };
    while report.iterations < MAX_ITERATIONS {
        let Some((delta, c)) = weights(f, &w, &active) else {
            // No spread in the rough part: nothing is an outlier.
            report.converged = true;
            break;
        };
        let weighted: Vec<f64> = f.iter().zip(&delta).map(|(a, d)| a * d).collect();
        let num = diffuse_one(ops, &weighted, time, scheme, correction_mm2)?;
        let den = diffuse_one(ops, &delta, time, scheme, correction_mm2)?;
        let mut change: f64 = 0.0;
        for &v in &active {
            // A neighbourhood of only rejected nodes keeps its last value.
            if den[v] > 1e-9 {
                let next = num[v] / den[v];
                change = change.max((next - w[v]).abs());
                w[v] = next;
            }
        }
        report.iterations += 1;
        report.tukey_c_mm = c;
        report.rejected = active.iter().filter(|&&v| delta[v] == 0.0).count();
        report.down_weighted = active
            .iter()
            .filter(|&&v| delta[v] < DOWN_WEIGHTED_BELOW)
            .count();
        if change <= CONVERGENCE * c / 3.0 {
            report.converged = true;
            break;
        }
    }
    Ok((w, report))
}

/// Tukey's weights of the rough part `f − w` (1 on nodes without area) and
/// `c`; `None` when the median |rough| is zero.
fn weights(f: &[f64], w: &[f64], active: &[usize]) -> Option<(Vec<f64>, f64)> {
    let mut abs: Vec<f64> = active.iter().map(|&v| (f[v] - w[v]).abs()).collect();
    if abs.is_empty() {
        return None;
    }
    let mid = abs.len() / 2;
    let (_, median, _) = abs.select_nth_unstable_by(mid, f64::total_cmp);
    let c = TUKEY_C_PER_MAD * *median;
    if !(c > 0.0 && c.is_finite()) {
        return None;
    }
    let mut delta = vec![1.0; f.len()];
    for &v in active {
        let q = (f[v] - w[v]) / c;
        delta[v] = if q.abs() < 1.0 {
            (1.0 - q * q).powi(2)
        } else {
            0.0
        };
    }
    Some((delta, c))
}

fn diffuse_one(
    ops: &Operators,
    f: &[f64],
    time: f64,
    scheme: Scheme,
    correction_mm2: f64,
) -> Result<Vec<f64>, DiffusionError> {
    let mut out = diffuse_corrected(ops, f, &[time], scheme, correction_mm2)?;
    Ok(out.values.swap_remove(0))
}

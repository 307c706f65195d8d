//! Where each measured node sits on the surface to be fitted, before any
//! fit: chord-length parameters of the lattice, the knots that put data in
//! every span, the dense basis matrix at those parameters, and the lengths
//! along the lattice lines that the automatic shape and the transmission
//! probes are measured in.
//!
//! Parameters by chord length averaged over rows and columns (P&T §9.2.5)
//! and knots by averaging (P&T eq. 9.68–9.69) satisfy Schoenberg–Whitney:
//! every knot span holds data, so the least-squares problem is determined
//! wherever the lattice is complete.

use super::bspline::{KnotVector, MAX_DEGREE};
use super::types::{FitError, FootPoint};
use crate::scan::Scan;
use crate::util::vec3::{norm, sub};
use nalgebra::DMatrix;

/// Mean length along the measured points of the lattice lines in i and in
/// j (gaps bridged by their chord; lines with fewer than two points left
/// out).
pub(crate) fn mean_line_lengths(scan: &Scan) -> (f64, f64) {
    let mean_of = |n_lines: usize, n: usize, get: &dyn Fn(usize, usize) -> Option<[f64; 3]>| {
        let (mut sum, mut lines) = (0.0, 0usize);
        for line in 0..n_lines {
            let mut length = 0.0;
            let mut last: Option<[f64; 3]> = None;
            let mut points = 0;
            for k in 0..n {
                if let Some(p) = get(line, k) {
                    if let Some(q) = last {
                        length += norm(sub(p, q));
                    }
                    last = Some(p);
                    points += 1;
                }
            }
            if points >= 2 {
                sum += length;
                lines += 1;
            }
        }
        if lines == 0 {
            0.0
        } else {
            sum / lines as f64
        }
    };
    (
        mean_of(scan.nv, scan.nu, &|j, i| scan.get(i, j)),
        mean_of(scan.nu, scan.nv, &|i, j| scan.get(i, j)),
    )
}

/// Chord-length parameters averaged over the lattice rows and columns
/// (P&T §9.2.5). Rows with missing nodes contribute the chords they have.
pub(crate) fn lattice_parameters(scan: &Scan) -> Result<(Vec<f64>, Vec<f64>), FitError> {
    let u = averaged_chords(scan.nu, scan.nv, |a, b| scan.get(a, b)).ok_or_else(|| {
        FitError::Degenerate("all points coincide along the lattice direction i".into())
    })?;
    let v = averaged_chords(scan.nv, scan.nu, |a, b| scan.get(b, a)).ok_or_else(|| {
        FitError::Degenerate("all points coincide along the lattice direction j".into())
    })?;
    Ok((u, v))
}

/// Parameters along an axis of length `n` (lines indexed by `m` across it).
/// Complete lines are normalised and averaged as in P&T; lines with holes add
/// their available steps (relative to the line's mean step) so that a lattice
/// with scattered probe failures still gets chord-length parameters.
fn averaged_chords(
    n: usize,
    m: usize,
    get: impl Fn(usize, usize) -> Option<[f64; 3]>,
) -> Option<Vec<f64>> {
    if n == 1 {
        return Some(vec![0.0]);
    }
    let mut step_sum = vec![0.0; n - 1];
    let mut step_count = vec![0usize; n - 1];
    let mut steps = vec![None; n - 1];
    for line in 0..m {
        let mut total = 0.0;
        let mut count = 0usize;
        for (k, s) in steps.iter_mut().enumerate() {
            *s = match (get(k, line), get(k + 1, line)) {
                (Some(a), Some(b)) => {
                    let d = norm(sub(b, a));
                    total += d;
                    count += 1;
                    Some(d)
                }
                _ => None,
            };
        }
        if count == 0 || total <= 0.0 {
            continue;
        }
        // Normalise by the line's estimated length: exact P&T normalisation
        // for complete lines.
        let length = total * (n - 1) as f64 / count as f64;
        for (k, s) in steps.iter().enumerate() {
            if let Some(d) = s {
                step_sum[k] += d / length;
                step_count[k] += 1;
            }
        }
    }
    let known: Vec<f64> = (0..n - 1)
        .filter(|&k| step_count[k] > 0)
        .map(|k| step_sum[k] / step_count[k] as f64)
        .collect();
    if known.is_empty() {
        return None;
    }
    let fill = known.iter().sum::<f64>() / known.len() as f64;
    let mut params = Vec::with_capacity(n);
    params.push(0.0);
    let mut acc = 0.0;
    for k in 0..n - 1 {
        acc += if step_count[k] > 0 {
            step_sum[k] / step_count[k] as f64
        } else {
            fill
        };
        params.push(acc);
    }
    if !(acc > 0.0 && acc.is_finite()) {
        return None;
    }
    for t in params.iter_mut() {
        *t /= acc;
    }
    // Exact ends regardless of round-off.
    params[n - 1] = 1.0;
    Some(params)
}

/// Knots by averaging (P&T eq. 9.68–9.69) for `n_ctrl` control points.
pub(crate) fn averaging_knots(params: &[f64], degree: usize, n_ctrl: usize) -> KnotVector {
    let m1 = params.len() as f64; // m + 1 data points
    let p = degree;
    let n = n_ctrl - 1;
    let d = m1 / (n - p + 1) as f64;
    let mut knots = vec![0.0; p + 1];
    for j in 1..=(n - p) {
        let jd = j as f64 * d;
        let i = jd.floor() as usize;
        let alpha = jd - i as f64;
        let k = (1.0 - alpha) * params[i - 1] + alpha * params[i.min(params.len() - 1)];
        knots.push(k);
    }
    knots.extend(std::iter::repeat_n(1.0, p + 1));
    KnotVector::new(p, knots)
}

/// Dense basis matrix `N[r][c] = N_c(t_r)`.
pub(crate) fn basis_matrix(params: &[f64], knots: &KnotVector) -> DMatrix<f64> {
    let p = knots.degree();
    let mut m = DMatrix::zeros(params.len(), knots.n_ctrl());
    let mut n = [0.0; MAX_DEGREE + 1];
    for (r, &t) in params.iter().enumerate() {
        let s = knots.find_span(t);
        knots.basis(s, t, &mut n);
        for k in 0..=p {
            m[(r, s - p + k)] = n[k];
        }
    }
    m
}

/// Arc length of every measured node along its lattice line in i and in j,
/// on the foot points (gaps bridged by their chord), from the line's first
/// measured node.
pub(crate) fn arc_lengths(scan: &Scan, feet: &[FootPoint]) -> Vec<[f64; 2]> {
    let (nu, nv) = (scan.nu, scan.nv);
    let mut index = vec![usize::MAX; nu * nv];
    for (k, (i, j, _)) in scan.iter_measured().enumerate() {
        index[i * nv + j] = k;
    }
    let mut arc = vec![[0.0; 2]; feet.len()];
    let mut walk = |line: &mut dyn Iterator<Item = usize>, axis: usize| {
        let mut last: Option<[f64; 3]> = None;
        let mut length = 0.0;
        for node in line {
            let k = index[node];
            if k == usize::MAX {
                continue;
            }
            let p = feet[k].point;
            if let Some(q) = last {
                length += norm(sub(p, q));
            }
            arc[k][axis] = length;
            last = Some(p);
        }
    };
    for j in 0..nv {
        walk(&mut (0..nu).map(|i| i * nv + j), 0);
    }
    for i in 0..nu {
        walk(&mut (0..nv).map(|j| i * nv + j), 1);
    }
    arc
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn knots_hold_data_in_every_span() {
        let params: Vec<f64> = (0..20).map(|i| (i as f64 / 19.0).powf(1.5)).collect();
        let k = averaging_knots(&params, 3, 9);
        assert_eq!(k.n_ctrl(), 9);
        for w in k.knots()[3..k.knots().len() - 3].windows(2) {
            if w[1] > w[0] {
                assert!(params
                    .iter()
                    .any(|&t| t >= w[0] && t < w[1] || (w[1] == 1.0 && t == 1.0)));
            }
        }
    }
}

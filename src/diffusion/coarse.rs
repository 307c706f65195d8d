//! The long diffusion times (λf, the top of the waviness band) on a coarser
//! lattice, continued from a shorter time already diffused on the fine one.
//!
//! The heat flow is a semigroup, `exp(−t_f A) = exp(−(t_f − t_c) A) exp(−t_c A)`,
//! so the smooth part at λf is the smooth part at the longest cut-off λc
//! diffused for the rest of the time. That field holds no wavelength much
//! below λc (the Gaussian at λc transmits `exp(−π (α λc / λ)²)`, below
//! 2e-5 at λ = λc/4), so it can be sampled on every k-th lattice line
//! without aliasing and diffused there, where the polynomial's degree (it
//! grows like √t / h) is k times lower on k² times fewer nodes. At the
//! 1000 × 1000 benchmark's λf = 12.5 mm that is a degree of about 250 on
//! 28 000 nodes instead of about 1 500 on 10⁶ (where `auto` used to hand the
//! time to the resolvent: a 440 MB factor and ten seconds).
//!
//! Accuracy, per Fourier mode of wavelength λ (α² = ln 2 / π):
//! - the coarse spacing is `H ≤ λf / 200` and `H ≤ λc / 8`;
//! - the coarse operator's discretisation bias is corrected as the fine
//!   one's is ([`super::bias_correction`] on the coarse mesh), leaving at
//!   most `x² e⁻ˣ (H²/t)/48` with `t = t_f − t_c`, below 2e-5 at that `H`;
//! - bilinear interpolation back to the fine nodes loses at most
//!   `(1 − cos(π H/λ))` of a mode the Gaussian at λf passes with
//!   `exp(−π (α λf/λ)²)`: the product peaks at about `2.6 (H/λf)²`, below
//!   7e-5;
//! - the polynomial on the coarse lattice keeps the scheme's tolerance.
//!
//! That is within the 1e-4 per mode every scheme here is held to, and well
//! within the fine operator's own bias (6e-4 at h = λc/32). It is used only
//! on a complete lattice (a hole is a boundary of the fine operator that the
//! coarse one would not see) and where k ≥ 2; otherwise λf is diffused on
//! the fine lattice with the cut-offs, as before.

use super::{bias_correction, diffuse_corrected, time_for_cutoff, DiffusionError, Scheme};
use crate::mesh::{median, LatticeMesh, MassKind, NO_VERTEX};

/// The coarse spacing is at most λf divided by this (see the module).
pub(crate) const COARSE_WAVELENGTHS_PER_SPACING: f64 = 200.0;
/// … and at most the cut-off it continues from divided by this.
pub(crate) const COARSE_CUTOFF_PER_SPACING: f64 = 8.0;

/// Which lattice lines carry a coarse node: every `step`-th and the last.
fn coarse_lines(n: usize, step: usize) -> Vec<usize> {
    let mut lines: Vec<usize> = (0..n).step_by(step).collect();
    if lines.last() != Some(&(n - 1)) {
        lines.push(n - 1);
    }
    lines
}

/// The coarse lattice line below `i` and the fraction of the way to the
/// next one.
fn cell_of(lines: &[usize], step: usize, i: usize) -> (usize, f64) {
    let a = (i / step).min(lines.len() - 2);
    let (lo, hi) = (lines[a], lines[a + 1]);
    (a, (i - lo) as f64 / (hi - lo) as f64)
}

/// The step `k` for a fine spacing `h` (mm), continuing from the cut-off
/// `from_mm` to the wavelengths `to_mm`; `None` below 2.
pub(crate) fn coarse_step(h: f64, from_mm: f64, to_mm: &[f64]) -> Option<usize> {
    let shortest = to_mm.iter().copied().fold(f64::INFINITY, f64::min);
    let spacing =
        (shortest / COARSE_WAVELENGTHS_PER_SPACING).min(from_mm / COARSE_CUTOFF_PER_SPACING);
    // A measured spacing is a few ulp off the nominal one: 0.02 / 0.01 is a
    // step of 2, not of 1.
    let step = (spacing / h * (1.0 + 1e-9)).floor();
    (h > 0.0 && step.is_finite() && step >= 2.0).then_some(step as usize)
}

/// The larger of the median edge lengths along u and along v (mm): the
/// coarse spacing along the coarser direction is `step` times this.
pub(crate) fn coarser_spacing(mesh: &LatticeMesh) -> f64 {
    let [u, v] = mesh.axis_edge_lengths();
    median(u).max(median(v))
}

/// Whether the lattice has the coarse lattice of `step`: complete, and
/// at least two coarse lines each way.
pub(crate) fn coarse_fits(mesh: &LatticeMesh, step: usize) -> bool {
    !mesh.vertex_of_node.contains(&NO_VERTEX) && mesh.nu >= 2 * step && mesh.nv >= 2 * step
}

/// Continues `start` (one value per fine vertex, the field diffused to
/// the cut-off `from_mm`) to each of the diffusion times `to` (mm², all
/// longer than the cut-off's) on the lattice of every `step`-th line, and
/// interpolates back to every fine vertex. `None` where the lattice is not
/// complete or too small for two coarse lines each way.
pub(crate) fn continue_coarse(
    mesh: &LatticeMesh,
    mass_kind: MassKind,
    start: &[f64],
    (from_mm, to): (f64, &[f64]),
    step: usize,
    (tolerance, bias): (f64, bool),
) -> Option<Result<Vec<Vec<f64>>, DiffusionError>> {
    let (nu, nv) = (mesh.nu, mesh.nv);
    if !coarse_fits(mesh, step) {
        return None;
    }
    let (lu, lv) = (coarse_lines(nu, step), coarse_lines(nv, step));
    let vertex = |i: usize, j: usize| mesh.vertex_of_node[i * nv + j] as usize;
    let mut positions = Vec::with_capacity(lu.len() * lv.len());
    let mut coarse_start = Vec::with_capacity(lu.len() * lv.len());
    for &i in &lu {
        for &j in &lv {
            positions.push(Some(mesh.positions[vertex(i, j)]));
            coarse_start.push(start[vertex(i, j)]);
        }
    }
    let coarse = LatticeMesh::new(lu.len(), lv.len(), &positions);
    let ops = coarse.operators(mass_kind);
    let correction = if bias { bias_correction(&coarse) } else { 0.0 };
    let from = time_for_cutoff(from_mm);
    let times: Vec<f64> = to.iter().map(|&t| t - from).collect();
    let scheme = Scheme::Polynomial { tolerance };
    Some(
        diffuse_corrected(&ops, &coarse_start, &times, scheme, correction).map(|d| {
            d.values
                .iter()
                .map(|c| interpolate(mesh, (&lu, &lv), step, c))
                .collect()
        }),
    )
}

/// Bilinear in the lattice indices: the coarse values at the four corners
/// of each fine node's coarse cell.
fn interpolate(
    mesh: &LatticeMesh,
    (lu, lv): (&[usize], &[usize]),
    step: usize,
    coarse: &[f64],
) -> Vec<f64> {
    let ncv = lv.len();
    mesh.node_of_vertex
        .iter()
        .map(|&node| {
            let (i, j) = (node / mesh.nv, node % mesh.nv);
            let (a, s) = cell_of(lu, step, i);
            let (b, t) = cell_of(lv, step, j);
            let at = |a: usize, b: usize| coarse[a * ncv + b];
            (1.0 - s) * ((1.0 - t) * at(a, b) + t * at(a, b + 1))
                + s * ((1.0 - t) * at(a + 1, b) + t * at(a + 1, b + 1))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diffusion::gaussian_transmission;
    use std::f64::consts::PI;

    #[test]
    fn coarse_lines_end_on_the_last_line_and_cells_cover_every_line() {
        assert_eq!(coarse_lines(10, 3), vec![0, 3, 6, 9]);
        assert_eq!(coarse_lines(11, 3), vec![0, 3, 6, 9, 10]);
        let lines = coarse_lines(11, 3);
        assert_eq!(cell_of(&lines, 3, 0), (0, 0.0));
        assert_eq!(cell_of(&lines, 3, 9), (3, 0.0));
        assert_eq!(cell_of(&lines, 3, 10), (3, 1.0));
        assert_eq!(cell_of(&lines, 3, 4), (1, 1.0 / 3.0));
    }

    #[test]
    fn the_step_follows_the_shorter_of_the_two_bounds_and_is_at_least_two() {
        // λf 12.5 mm: H ≤ 0.0625 mm; λc 2.5 mm: H ≤ 0.3125 mm.
        assert_eq!(coarse_step(0.01, 2.5, &[12.5]), Some(6));
        assert_eq!(coarse_step(0.5, 0.8, &[4.0]), None);
        assert_eq!(coarse_step(0.01, 0.08, &[12.5]), None);
    }

    /// A flat complete lattice, `nu × nv` nodes `h` apart in the plane z = 0.
    fn flat(nu: usize, nv: usize, h: f64) -> LatticeMesh {
        let nodes: Vec<Option<[f64; 3]>> = (0..nu * nv)
            .map(|n| Some([(n / nv) as f64 * h, (n % nv) as f64 * h, 0.0]))
            .collect();
        LatticeMesh::new(nu, nv, &nodes)
    }

    #[test]
    fn a_neumann_eigenfunction_continued_on_the_coarse_lattice_has_the_gaussian_transmission() {
        // 4 × 2 mm at h = 0.01 mm, λc 0.5 → λf 5 mm: step 2 (H = λf/250).
        // The start is the mode cos(mπx/Lx) cos(nπy/Ly) already at λc's
        // exact transmission, so what is measured is the continuation alone:
        // it must end at λf's Gaussian transmission of the mode's
        // wavelength, to the module's bound (bias 2e-5, interpolation 5e-5,
        // polynomial 1e-4: 2e-4 of the unit amplitude).
        let (nu, nv, h) = (401, 201, 0.01);
        let mesh = flat(nu, nv, h);
        let (lx, ly) = ((nu - 1) as f64 * h, (nv - 1) as f64 * h);
        let (from, to) = (0.5, 5.0);
        let step = coarse_step(h, from, &[to]).unwrap();
        assert_eq!(step, 2);
        let coarse_nodes = coarse_lines(nu, step).len() * coarse_lines(nv, step).len();
        assert_eq!(coarse_nodes, 201 * 101);
        for (m, n) in [(1, 0), (2, 0), (3, 0), (0, 1), (1, 1), (2, 1)] {
            let (kx, ky) = (m as f64 * PI / lx, n as f64 * PI / ly);
            let lambda = 2.0 * PI / (kx * kx + ky * ky).sqrt();
            let mode = |p: &[f64; 3]| (kx * p[0]).cos() * (ky * p[1]).cos();
            let start: Vec<f64> = mesh
                .positions
                .iter()
                .map(|p| gaussian_transmission(from, lambda) * mode(p))
                .collect();
            let out = continue_coarse(
                &mesh,
                MassKind::Meyer,
                &start,
                (from, &[time_for_cutoff(to)]),
                step,
                (1e-4, true),
            )
            .unwrap()
            .unwrap();
            let expected = gaussian_transmission(to, lambda);
            let worst = mesh
                .positions
                .iter()
                .zip(&out[0])
                .map(|(p, x)| (x - expected * mode(p)).abs())
                .fold(0.0, f64::max);
            assert!(
                worst < 2e-4,
                "mode ({m}, {n}), λ {lambda:.3} mm: error {worst:.2e}"
            );
        }
    }
}

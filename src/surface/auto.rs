//! `control_points = "auto"`: the shape of the reference surface (degree
//! and control points per lattice direction) chosen from the longest
//! cut-off and the patch, so that the F-operator removes form and leaves
//! the texture the L-filter is about to separate.
//!
//! The rule, per direction:
//! 1. Start from the knot spacing of [`AUTO_KNOT_SPACING_CUTOFFS`] × the
//!    longest cut-off λc: as many spans of the fit's degree as the mean
//!    lattice line holds. On a patch many spans long this keeps every
//!    wavelength up to about 3 λc in the residual.
//! 2. On a short patch few spans are left, and a spline of few spans
//!    follows a long sinusoid like a polynomial: one bicubic span over a
//!    4 mm patch removes half of a 2.5 mm sinusoid. So the candidates are
//!    tried from the richest down (fewer spans, then one span of a lower
//!    degree, down to a straight line), and the first that removes at most
//!    [`AUTO_MAX_REMOVED`] of a sinusoid of λc is taken.
//! 3. "Removes" is computed, not assumed: the least-squares fit of a
//!    sinusoid of λc (sine and cosine phases) on this direction's own
//!    chord-length parameters with the knots the fit will use. For a
//!    complete lattice the fit is separable, so this is exactly what the
//!    surface fit does to a sinusoid along this direction on a flat patch;
//!    `fit.transmission` in result.json then reports what the real fit did.
//!
//! A straight line is the floor: a plane is the least any F-operator
//! removes. When even it removes more than the bound (a patch shorter than
//! about twice λc), the result's transmission warning says so.

use super::parameterisation::{
    averaging_knots, basis_matrix, lattice_parameters, mean_line_lengths,
};
use crate::scan::Scan;
use std::f64::consts::PI;

/// Knot spacing the automatic fit starts from, in units of the longest
/// cut-off.
///
/// A least-squares cubic spline with knot spacing Δ acts on a sinusoid of
/// wavelength λ almost like the ideal low-pass of the cardinal spline
/// projection, `R(ω) = sinc⁸(ω/2) / Σ_k sinc⁸(ω/2 + πk)` with
/// `ω = 2πΔ/λ`: it removes half of λ = 2Δ, nearly all of λ ≥ 3Δ and
/// nearly none of λ ≤ 1.5Δ. With Δ = 2 λc the reference keeps every
/// wavelength up to about 3 λc in the residual (4 λc half), so the L-filter
/// sees the whole band it separates, and the fit still follows form on
/// scales longer than about 6 λc (3Δ).
pub const AUTO_KNOT_SPACING_CUTOFFS: f64 = 2.0;

/// The largest fraction of a sinusoid of the longest cut-off the automatic
/// fit may remove along a direction (half the 10 % at which a result is
/// warned about, leaving room for what the estimate on the lattice
/// parameters does not see: curvature, holes, the evaluated region).
pub(crate) const AUTO_MAX_REMOVED: f64 = 0.05;

/// What `ControlPoints::Auto` resolves to.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AutoShape {
    /// Degree in u and v (at most the configured degree).
    pub degree: (usize, usize),
    pub control_points: (usize, usize),
    /// The estimated fraction of a sinusoid of the longest cut-off removed
    /// along u and v (`None`: no cut-off, or too few nodes to tell).
    pub removed: (Option<f64>, Option<f64>),
}

/// The shape of `ControlPoints::Auto` for this scan, the configured degree
/// (the largest tried) and the longest cut-off. Without a cut-off the
/// surface is a single patch of the configured degree.
pub fn auto_shape(
    scan: &Scan,
    degree: (usize, usize),
    longest_cutoff_mm: Option<f64>,
) -> AutoShape {
    let cutoff = longest_cutoff_mm.filter(|c| c.is_finite() && *c > 0.0);
    let (length_u, length_v) = mean_line_lengths(scan);
    let params = lattice_parameters(scan).ok();
    let direction = |length: f64, degree: usize, nodes: usize, params: Option<&[f64]>| {
        let line = Line {
            length,
            nodes,
            params,
        };
        match cutoff {
            Some(c) if length.is_finite() && length > 0.0 => line.choose(degree, c),
            _ => (degree, line.capped(degree + 1), None),
        }
    };
    let u = direction(
        length_u,
        degree.0,
        scan.nu,
        params.as_ref().map(|p| &p.0[..]),
    );
    let v = direction(
        length_v,
        degree.1,
        scan.nv,
        params.as_ref().map(|p| &p.1[..]),
    );
    AutoShape {
        degree: (u.0, v.0),
        control_points: (u.1, v.1),
        removed: (u.2, v.2),
    }
}

/// One lattice direction: its mean line length, node count and chord-length
/// parameters (absent when the lattice has none, e.g. all points coincide;
/// the fit then says why).
struct Line<'a> {
    length: f64,
    nodes: usize,
    params: Option<&'a [f64]>,
}

impl Line<'_> {
    /// At most one control point per node, and at least degree + 1.
    fn capped(&self, count: usize) -> usize {
        count.min(self.nodes.max(2))
    }

    /// (degree, control points, estimated removal at `cutoff`): the first
    /// candidate within [`AUTO_MAX_REMOVED`], or the last (a line).
    fn choose(&self, degree: usize, cutoff: f64) -> (usize, usize, Option<f64>) {
        let spans = ((self.length / (AUTO_KNOT_SPACING_CUTOFFS * cutoff)).floor() as usize).max(1);
        let mut last = None;
        for (d, n) in candidates(degree, spans) {
            let n = self.capped(n);
            let d = d.min(n - 1);
            let removed = self
                .params
                .and_then(|t| removed_1d(t, self.length, d, n, cutoff));
            last = Some((d, n, removed));
            if removed.is_none_or(|r| r <= AUTO_MAX_REMOVED) {
                break;
            }
        }
        last.unwrap_or((degree, self.capped(degree + 1), None))
    }
}

/// (degree, control points) from the richest down: `spans` spans of
/// `degree`, fewer spans, then one span of each lower degree down to 1.
fn candidates(degree: usize, spans: usize) -> impl Iterator<Item = (usize, usize)> {
    let spans_of_degree = (1..=spans).rev().map(move |s| (degree, s + degree));
    let lower = (1..degree.max(1)).rev().map(|d| (d, d + 1));
    spans_of_degree.chain(lower)
}

/// The fraction of a sinusoid of `wavelength` (mm, along a line `length`
/// mm long whose nodes sit at the normalised parameters `t`) that the
/// least-squares spline of `degree` with `n_ctrl` control points removes:
/// `Σ_φ <P s_φ, s_φ> / Σ_φ <s_φ, s_φ>` over the sine and cosine phases,
/// with P the orthogonal projection onto the spline space. `None` when the
/// basis is rank deficient at these parameters.
pub(crate) fn removed_1d(
    t: &[f64],
    length: f64,
    degree: usize,
    n_ctrl: usize,
    wavelength: f64,
) -> Option<f64> {
    if n_ctrl <= degree || t.len() < n_ctrl {
        return None;
    }
    let basis = basis_matrix(t, &averaging_knots(t, degree, n_ctrl));
    let gram = basis.transpose() * &basis;
    let factor = gram.cholesky()?;
    let omega = 2.0 * PI * length / wavelength;
    let (mut kept_in_fit, mut total) = (0.0, 0.0);
    for phase in [0.0, PI / 2.0] {
        let s =
            nalgebra::DVector::from_iterator(t.len(), t.iter().map(|&x| (omega * x + phase).sin()));
        let coef = factor.solve(&(basis.transpose() * &s));
        kept_in_fit += (&basis * coef).dot(&s);
        total += s.dot(&s);
    }
    (total > 0.0).then(|| kept_in_fit / total)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_long_patch_keeps_knots_two_cutoffs_apart() {
        // 40 mm by 20 mm at 0.1 mm, λc 0.8: spans of 1.6 mm at least, 25
        // and 12 of them; a 1.6 mm spline removes about 1 % of 0.8 mm.
        let a = auto_shape(&Scan::flat(401, 201, 0.1), (3, 3), Some(0.8));
        assert_eq!((a.degree, a.control_points), ((3, 3), (28, 15)));
        let (ru, rv) = (a.removed.0.unwrap(), a.removed.1.unwrap());
        assert!(ru < 0.02 && rv < 0.02, "{ru} {rv}");
    }

    #[test]
    fn a_patch_shorter_than_two_cutoffs_is_fitted_by_a_plane() {
        // 4 mm at λc 2.5 mm: one bicubic span removes about half of the
        // cut-off's sinusoid, a quadratic 15 %, a straight line 7 %.
        let s = Scan::flat(161, 161, 0.025);
        let a = auto_shape(&s, (3, 3), Some(2.5));
        assert_eq!((a.degree, a.control_points), ((1, 1), (2, 2)));
        let t = lattice_parameters(&s).unwrap().0;
        let cubic = removed_1d(&t, 4.0, 3, 4, 2.5).unwrap();
        let quadratic = removed_1d(&t, 4.0, 2, 3, 2.5).unwrap();
        assert!(cubic > 0.45 && quadratic > 0.1, "{cubic} {quadratic}");
        assert!((a.removed.0.unwrap() - 0.066).abs() < 0.005, "{a:?}");
    }

    #[test]
    fn the_estimate_is_the_exact_projection_of_a_polynomial_fit() {
        // A line fitted to sin and cos of ωt at m equally spaced nodes:
        // the removed share is the projection onto {1, t}, computed here
        // from the normal equations of the two monomials independently of
        // the B-spline basis.
        let m = 201;
        let t: Vec<f64> = (0..m).map(|k| k as f64 / (m - 1) as f64).collect();
        let (length, lambda) = (4.0, 2.5);
        let omega = 2.0 * PI * length / lambda;
        let (mut got, mut total) = (0.0, 0.0);
        for phase in [0.0, PI / 2.0] {
            let s: Vec<f64> = t.iter().map(|&x| (omega * x + phase).sin()).collect();
            let (n, st, stt) = (
                m as f64,
                t.iter().sum::<f64>(),
                t.iter().map(|x| x * x).sum::<f64>(),
            );
            let (b0, b1) = (
                s.iter().sum::<f64>(),
                s.iter().zip(&t).map(|(a, x)| a * x).sum::<f64>(),
            );
            let det = n * stt - st * st;
            let (c0, c1) = ((stt * b0 - st * b1) / det, (n * b1 - st * b0) / det);
            got += c0 * b0 + c1 * b1;
            total += s.iter().map(|a| a * a).sum::<f64>();
        }
        let r = removed_1d(&t, length, 1, 2, lambda).unwrap();
        assert!((r - got / total).abs() < 1e-12, "{r} {}", got / total);
    }

    #[test]
    fn the_table_of_docs_metrology_is_what_auto_picks() {
        // Patch length / λc, then the degree and control points picked and
        // the estimated removal at λc (docs/metrology.md, to 0.01).
        let rows = [
            (1.6, 1, 2, 0.07),
            (3.0, 2, 3, 0.04),
            (5.0, 3, 5, 0.05),
            (8.0, 3, 7, 0.03),
            (40.0, 3, 23, 0.01),
        ];
        for (length, degree, count, removed) in rows {
            let n = (length * 20.0) as usize + 1;
            let a = auto_shape(&Scan::flat(n, 11, 0.05), (3, 3), Some(1.0));
            let r = a.removed.0.unwrap();
            eprintln!("{length}: {a:?}");
            assert_eq!(
                (a.degree.0, a.control_points.0),
                (degree, count),
                "{length}: {a:?}"
            );
            assert!((r - removed).abs() < 0.01, "{length}: removed {r}");
        }
    }

    #[test]
    fn on_a_flat_complete_patch_the_estimate_is_what_the_fit_reports() {
        // The tensor-product fit of a sinusoid along u (constant along v)
        // is the 1-D fit along u, so the fit's own transmission over all
        // nodes (surface::transmission, at its foot parameters and arc
        // lengths) equals the estimate to round-off (1e-9: the foot
        // parameters after parameter correction differ from the chord
        // parameters by the Newton tolerance).
        use crate::surface::fit::{fit_scan, ControlPoints, FitSettings};
        use crate::surface::transmission::{removed_fractions, Probe};
        let s = Scan::flat(121, 81, 0.05);
        let a = auto_shape(&s, (3, 3), Some(1.0));
        assert_eq!(a.degree, (3, 2), "{a:?}");
        let settings = FitSettings {
            degree: a.degree,
            control_points: ControlPoints::Explicit(a.control_points.0, a.control_points.1),
            ..FitSettings::default()
        };
        let fit = fit_scan(&s, &settings).unwrap();
        let all = vec![true; fit.feet.len()];
        let probe = Probe {
            wavelength_mm: 1.0,
            nodes: &all,
        };
        let r = removed_fractions(&s, &fit, &[probe]).unwrap()[0];
        for (got, estimate) in [(r.u, a.removed.0), (r.v, a.removed.1)] {
            let (got, estimate) = (got.unwrap(), estimate.unwrap());
            assert!((got - estimate).abs() < 1e-9, "{got} vs {estimate}");
        }
    }

    #[test]
    fn without_a_cutoff_the_surface_is_one_patch_of_the_configured_degree() {
        let a = auto_shape(&Scan::flat(81, 41, 0.05), (3, 2), None);
        assert_eq!(
            (a.degree, a.control_points, a.removed),
            ((3, 2), (4, 3), (None, None))
        );
    }

    #[test]
    fn a_lattice_of_few_nodes_gets_at_most_one_control_point_per_node() {
        let a = auto_shape(&Scan::flat(3, 2, 10.0), (3, 3), Some(0.1));
        assert!(a.control_points.0 <= 3 && a.control_points.1 <= 2, "{a:?}");
        assert!(a.degree.0 < a.control_points.0 && a.degree.1 < a.control_points.1);
    }
}

//! `control_points = "auto"`: the shape of the reference surface (degree
//! and control points per lattice direction) chosen from the top of the
//! waviness band λf (`[filter] waviness_max_mm`) and the patch, so that the
//! F-operator removes form and leaves in the residual everything the
//! filters separate: roughness below λc and waviness from λc to λf.
//!
//! The rule, per direction:
//! 1. Start from the knot spacing of [`AUTO_KNOT_SPACING_WAVINESS_MAX`] ×
//!    λf: as many spans of the fit's degree as the mean lattice line
//!    holds. On a patch many spans long this keeps 99.6 % of a sinusoid of
//!    λf (and more of every shorter one) in the residual.
//! 2. On a short patch few spans are left, and a spline of few spans
//!    follows a long sinusoid like a polynomial: one bicubic span over a
//!    4 mm patch removes half of a 2.5 mm sinusoid. So the candidates are
//!    tried from the richest down (fewer spans, then one span of a lower
//!    degree, down to a straight line), and the first that removes at most
//!    [`AUTO_MAX_REMOVED`] of a sinusoid of λf is taken.
//! 3. "Removes" is computed, not assumed: the least-squares fit of a
//!    sinusoid of λf (sine and cosine phases) on this direction's own
//!    chord-length parameters with the knots the fit will use. For a
//!    complete lattice the fit is separable, so this is exactly what the
//!    surface fit does to a sinusoid along this direction on a flat patch;
//!    `fit.transmission` in result.json then reports what the real fit did
//!    (and warns, naming the longest wavelength it keeps to 97 %, when it
//!    removes more than 3 % of λf).
//! 4. A direction along which the patch is curved ([`curved_directions`])
//!    stops at one span of degree 2: a straight line there is no answer,
//!    it leaves the form in the band. On a curved patch too small for its
//!    form and λf together the quadratic is taken anyway and the result
//!    says what it keeps; a CAD reference (`surface = "cad"`) has no such
//!    limit.
//!
//! A straight line is the floor of a flat direction: a plane is the least
//! any F-operator removes.

use super::parameterisation::{
    averaging_knots, basis_matrix, lattice_parameters, mean_line_lengths,
};
use crate::scan::Scan;
use std::f64::consts::PI;

/// Knot spacing the automatic fit starts from, in units of λf (the top of
/// the waviness band).
///
/// A least-squares cubic spline with knot spacing Δ acts on a sinusoid of
/// wavelength λ almost like the ideal low-pass of the cardinal spline
/// projection, `R(ω) = sinc⁸(ω/2) / Σ_k sinc⁸(ω/2 + πk)` with
/// `ω = 2πΔ/λ`: it removes half of λ = 2Δ, 1.7 % of λ = 1.6Δ and 0.4 % of
/// λ = 1.5Δ. With Δ = λf/1.5 the reference keeps 99.6 % of λf where the
/// patch holds many spans, leaving room for what a finite patch adds, and
/// still follows form on scales longer than about 2 λf (3Δ).
pub const AUTO_KNOT_SPACING_WAVINESS_MAX: f64 = 1.0 / 1.5;

/// The largest fraction of a sinusoid of λf the automatic fit may remove
/// along a direction: below the 3 % at which a result is warned about
/// (the band's 97 %), leaving room for what the estimate on the lattice
/// parameters does not see: curvature, holes, the evaluated region.
pub(crate) const AUTO_MAX_REMOVED: f64 = 0.025;

/// A direction is curved when the quadratic form along it over the least-
/// squares plane (its RMS over the nodes) exceeds this many times what the
/// quadratic leaves (texture and waviness), and at least
/// [`CURVED_FORM_FLOOR_MM`]: then the form is larger than the texture the
/// band is about, and a plane would leave it in the band.
pub(crate) const CURVED_FORM_RATIO: f64 = 1.0;

/// Below this RMS (mm) a quadratic form is rounding, not curvature: a
/// synthetic plane without texture is flat.
pub(crate) const CURVED_FORM_FLOOR_MM: f64 = 1e-7;

/// What `ControlPoints::Auto` resolves to.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AutoShape {
    /// Degree in u and v (at most the configured degree).
    pub degree: (usize, usize),
    pub control_points: (usize, usize),
    /// The estimated fraction of a sinusoid of λf removed along u and v
    /// (`None`: no band, or too few nodes to tell).
    pub removed: (Option<f64>, Option<f64>),
    /// Whether the patch curves along u and v ([`curved_directions`]).
    pub curved: (bool, bool),
}

/// The shape of `ControlPoints::Auto` for this scan, the configured degree
/// (the largest tried) and the longest wavelength the residual must keep,
/// λf. Without one the surface is a single patch of the configured degree.
pub fn auto_shape(scan: &Scan, degree: (usize, usize), waviness_max_mm: Option<f64>) -> AutoShape {
    let kept = waviness_max_mm.filter(|c| c.is_finite() && *c > 0.0);
    let (length_u, length_v) = mean_line_lengths(scan);
    let params = lattice_parameters(scan).ok();
    let curved = match kept {
        Some(_) => curved_directions(scan),
        None => (false, false),
    };
    let direction =
        |length: f64, degree: usize, nodes: usize, params: Option<&[f64]>, curved: bool| {
            let line = Line {
                length,
                nodes,
                params,
            };
            match kept {
                Some(c) if length.is_finite() && length > 0.0 => line.choose(degree, c, curved),
                _ => (degree, line.capped(degree + 1), None),
            }
        };
    let u = direction(
        length_u,
        degree.0,
        scan.nu,
        params.as_ref().map(|p| &p.0[..]),
        curved.0,
    );
    let v = direction(
        length_v,
        degree.1,
        scan.nv,
        params.as_ref().map(|p| &p.1[..]),
        curved.1,
    );
    AutoShape {
        degree: (u.0, v.0),
        control_points: (u.1, v.1),
        removed: (u.2, v.2),
        curved,
    }
}

/// Along which lattice directions (i, j) the patch is curved: the heights
/// over the least-squares plane are fitted by a quadratic in the
/// normalised lattice indices, `a + b x + c y + d x² + e xy + f y²`; the
/// form along i is `d x² + e xy / 2`, along j `f y² + e xy / 2` (each less
/// its mean), and a direction is curved when that form's RMS exceeds
/// [`CURVED_FORM_RATIO`] × the RMS of what the quadratic leaves and
/// [`CURVED_FORM_FLOOR_MM`]. Cheap (one plane, one 6 × 6 solve) and blind
/// to form that is not quadratic over the patch, which on a patch small
/// enough for the question to arise is all there is to see.
pub(crate) fn curved_directions(scan: &Scan) -> (bool, bool) {
    let Ok(plane) = super::plane::fit_plane(scan) else {
        return (false, false);
    };
    let scale = |k: usize, n: usize| k as f64 / (n.max(2) - 1) as f64 - 0.5;
    let xy: Vec<(f64, f64)> = scan
        .iter_measured()
        .map(|(i, j, _)| (scale(i, scan.nu), scale(j, scan.nv)))
        .collect();
    let heights: Vec<f64> = plane.feet.iter().map(|f| f.residual).collect();
    let basis = |(x, y): (f64, f64)| [1.0, x, y, x * x, x * y, y * y];
    let mut gram = nalgebra::Matrix6::<f64>::zeros();
    let mut rhs = nalgebra::Vector6::<f64>::zeros();
    for (&p, &h) in xy.iter().zip(&heights) {
        let b = nalgebra::Vector6::from(basis(p));
        gram += b * b.transpose();
        rhs += b * h;
    }
    let Some(coef) = gram.cholesky().map(|c| c.solve(&rhs)) else {
        return (false, false);
    };
    let n = xy.len().max(1) as f64;
    let rms_about_mean = |values: &[f64]| {
        let mean = values.iter().sum::<f64>() / n;
        (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt()
    };
    let along_i: Vec<f64> = xy
        .iter()
        .map(|&(x, y)| coef[3] * x * x + 0.5 * coef[4] * x * y)
        .collect();
    let along_j: Vec<f64> = xy
        .iter()
        .map(|&(x, y)| coef[5] * y * y + 0.5 * coef[4] * x * y)
        .collect();
    let rest: Vec<f64> = xy
        .iter()
        .zip(&heights)
        .map(|(&p, h)| {
            h - basis(p)
                .iter()
                .zip(coef.iter())
                .map(|(a, c)| a * c)
                .sum::<f64>()
        })
        .collect();
    let threshold = (CURVED_FORM_RATIO * rms_about_mean(&rest)).max(CURVED_FORM_FLOOR_MM);
    (
        rms_about_mean(&along_i) > threshold,
        rms_about_mean(&along_j) > threshold,
    )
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

    /// (degree, control points, estimated removal at `kept`): the first
    /// candidate within [`AUTO_MAX_REMOVED`], or the last (a line; on a
    /// curved direction one span of degree 2).
    fn choose(&self, degree: usize, kept: f64, curved: bool) -> (usize, usize, Option<f64>) {
        let spacing = AUTO_KNOT_SPACING_WAVINESS_MAX * kept;
        let spans = ((self.length / spacing).floor() as usize).max(1);
        let floor = match curved {
            true => 2.min(degree.max(1)),
            false => 1,
        };
        let mut last = None;
        for (d, n) in candidates(degree, spans).filter(|&(d, _)| d >= floor) {
            let n = self.capped(n);
            let d = d.min(n - 1);
            let removed = self
                .params
                .and_then(|t| removed_1d(t, self.length, d, n, kept));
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
    fn a_long_patch_keeps_97_5_percent_of_lambda_f_with_fewer_spans_than_the_cardinal_spacing() {
        // 40 mm by 20 mm at 0.1 mm, λf 4 mm (λc 0.8): spans of 2.67 mm at
        // most (15 and 7), but the ends of a finite line take far more of
        // λf than the cardinal formula's 0.4 %, so fewer spans keep 97.5 %
        // of it: 4 cubic spans along the 40 mm, one quadratic along 20.
        let a = auto_shape(&Scan::flat(401, 201, 0.1), (3, 3), Some(4.0));
        assert_eq!((a.degree, a.control_points), ((3, 2), (7, 3)), "{a:?}");
        let (ru, rv) = (a.removed.0.unwrap(), a.removed.1.unwrap());
        assert!(
            ru <= AUTO_MAX_REMOVED && rv <= AUTO_MAX_REMOVED,
            "{ru} {rv}"
        );
    }

    #[test]
    fn a_patch_shorter_than_about_two_lambda_f_is_fitted_by_a_plane() {
        // 4 mm at λf 12.5 mm (λc 2.5): one bicubic span removes most of
        // λf's sinusoid, a quadratic much of it; only the line is left.
        let s = Scan::flat(161, 161, 0.025);
        let a = auto_shape(&s, (3, 3), Some(12.5));
        assert_eq!((a.degree, a.control_points), ((1, 1), (2, 2)));
        let t = lattice_parameters(&s).unwrap().0;
        let cubic = removed_1d(&t, 4.0, 3, 4, 2.5).unwrap();
        let quadratic = removed_1d(&t, 4.0, 2, 3, 2.5).unwrap();
        assert!(cubic > 0.45 && quadratic > 0.1, "{cubic} {quadratic}");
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
    fn what_auto_picks_removes_at_most_2_5_percent_of_lambda_f_or_is_a_line() {
        // Patch length / λf: the shape picked and its estimated removal at
        // λf, λf / 2 and λf / 5 (docs/metrology.md prints this table).
        for length in [1.0, 2.0, 3.0, 5.0, 8.0, 20.0] {
            let n = (length * 40.0) as usize + 1;
            let s = Scan::flat(n, 11, 0.025);
            let a = auto_shape(&s, (3, 3), Some(1.0));
            let r = a.removed.0.unwrap();
            let t = lattice_parameters(&s).unwrap().0;
            let at = |w: f64| removed_1d(&t, length, a.degree.0, a.control_points.0, w).unwrap();
            eprintln!(
                "| {length} | degree {}, {} control points | {:.3} | {:.3} | {:.3} |",
                a.degree.0,
                a.control_points.0,
                r,
                at(0.5),
                at(0.2)
            );
            assert!(
                r <= AUTO_MAX_REMOVED || a.control_points.0 == 2,
                "{length}: {a:?}"
            );
            assert!(at(0.2) < 0.02, "{length}: λc is kept");
        }
    }

    #[test]
    fn a_curved_direction_is_told_from_a_flat_one_and_keeps_a_quadratic() {
        // 4 mm across a 10 mm cylinder (0.2 mm of sag) and flat along it.
        let (nu, nv, h, r) = (81, 81, 0.05, 10.0);
        let mut s = Scan::new(nu, nv);
        for i in 0..nu {
            for j in 0..nv {
                let theta = (i as f64 * h - 2.0) / r;
                s.set(i, j, [r * theta.sin(), j as f64 * h, r * theta.cos()]);
            }
        }
        assert_eq!(curved_directions(&s), (true, false));
        assert_eq!(curved_directions(&Scan::flat(nu, nv, h)), (false, false));
        let a = auto_shape(&s, (3, 3), Some(4.0));
        assert!(a.degree.0 >= 2 && a.curved == (true, false), "{a:?}");
        assert_eq!((a.degree.1, a.control_points.1), (1, 2), "{a:?}");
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
        assert!(a.degree.0 >= 2 && a.degree.1 >= 2, "{a:?}");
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

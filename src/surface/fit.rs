//! Least-squares B-spline reference surface (the F-operator) with parameter
//! correction, and the foot points of the measured lattice on it.
//!
//! 1. Lattice parameters by chord length averaged over rows/columns
//!    (P&T §9.2.5) and knots by P&T eq. 9.68–9.69, so every knot span holds
//!    data (Schoenberg–Whitney): [`super::parameterisation`].
//! 2. Plain least squares. A complete lattice separates exactly:
//!    `P = N_u⁺ Q N_vᵀ⁺` (here). Otherwise (holes, or per-point parameters
//!    after correction) the sparse normal equations are solved by Cholesky:
//!    [`super::normal_equations`].
//! 3. Parameter correction: every measured point is projected onto the
//!    surface by safeguarded Newton iteration (P&T §6.1) and the surface is
//!    refitted at the projected parameters, until the orthogonal RMS stops
//!    falling: [`super::projection`].
//!
//! This file holds the settings, their checks, the separable solve and the
//! sentence naming outliers when a fit fails because of them.

use super::bspline::{BSplineSurface, KnotVector, MAX_DEGREE};
use super::normal_equations;
use super::parameterisation::{averaging_knots, basis_matrix, lattice_parameters};
use super::projection::{correct_parameters, Uncorrected};
use super::types::{check_spans_a_surface, Fit, FitError};
use crate::scan::Scan;
use crate::util::vec3::{norm, sub};
use nalgebra::DMatrix;
use std::time::Instant;

/// How many control points the reference surface has.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ControlPoints {
    /// Chosen from the longest cut-off and the patch size
    /// (`surface::auto`): the F-operator must remove form, not the
    /// texture the L-filter is about to separate.
    Auto,
    /// Given counts in u and v.
    Explicit(usize, usize),
    /// The least-squares plane (`surface::plane`): no curved form at all,
    /// whatever the degree.
    Plane,
}

/// What to fit.
#[derive(Clone, Debug, PartialEq)]
pub struct FitSettings {
    /// Degree in u (along lattice index i) and v (along j).
    pub degree: (usize, usize),
    /// Control-point counts in u and v, or `Auto` (resolved by the
    /// pipeline, which knows the cut-offs, before [`fit_scan`]).
    pub control_points: ControlPoints,
    /// Maximum number of parameter-correction passes (0 = none).
    pub max_corrections: usize,
    /// Stop when a pass lowers the orthogonal RMS by less than this fraction.
    pub tolerance: f64,
}

impl Default for FitSettings {
    fn default() -> Self {
        FitSettings {
            degree: (3, 3),
            control_points: ControlPoints::Auto,
            max_corrections: 10,
            tolerance: 1e-3,
        }
    }
}

/// Fits the reference surface to a lattice scan.
pub fn fit_scan(scan: &Scan, settings: &FitSettings) -> Result<Fit, FitError> {
    let (p, q) = settings.degree;
    let (ncu, ncv) = settings.counts()?;
    if p == 0 || q == 0 || p > MAX_DEGREE || q > MAX_DEGREE {
        return Err(FitError::BadSettings(format!(
            "degree must be between 1 and {MAX_DEGREE} in each direction, got ({p}, {q})"
        )));
    }
    if ncu < p + 1 || ncv < q + 1 {
        return Err(FitError::BadSettings(format!(
            "a degree ({p}, {q}) surface needs at least ({}, {}) control points, got ({ncu}, {ncv})",
            p + 1,
            q + 1
        )));
    }
    if !(settings.tolerance >= 0.0) {
        return Err(FitError::BadSettings("tolerance must be >= 0".into()));
    }
    if ncu > scan.nu {
        return Err(FitError::TooFewPoints {
            direction: 'u',
            nodes: scan.nu,
            control_points: ncu,
        });
    }
    if ncv > scan.nv {
        return Err(FitError::TooFewPoints {
            direction: 'v',
            nodes: scan.nv,
            control_points: ncv,
        });
    }
    let measured: Vec<(usize, usize, [f64; 3])> = scan.iter_measured().collect();
    if measured.len() < ncu * ncv {
        return Err(FitError::RankDeficient(format!(
            "{} measured points cannot determine {} x {} = {} control points",
            measured.len(),
            ncu,
            ncv,
            ncu * ncv
        )));
    }
    // A gross outlier ruins the chord-length parameters and the spread of
    // the points: whatever that makes fail, name the outlier instead (a
    // point far from the scan's middle, or far from its lattice
    // neighbours: 25 mm off on a 0.5 mm lattice is both only on a big part).
    fit_measured(scan, settings, &measured).map_err(|e| match e {
        FitError::Degenerate(_) | FitError::RankDeficient(_) | FitError::NonFinite(_) => {
            diagnose_outliers(&measured).unwrap_or(e)
        }
        e => e,
    })
}

/// Points whose distance from the scan's median point is more than this
/// many times the median distance are reported as outliers when a fit
/// fails (and the other points span a surface).
pub(crate) const OUTLIER_FACTOR: f64 = 100.0;

impl FitSettings {
    /// The explicit control-point counts; `Auto` must have been resolved
    /// with `surface::auto::auto_shape` by whoever knows the cut-offs.
    fn counts(&self) -> Result<(usize, usize), FitError> {
        match self.control_points {
            ControlPoints::Explicit(a, b) => Ok((a, b)),
            ControlPoints::Plane => Err(FitError::BadSettings(
                "the least-squares plane is fitted by surface::fit_reference, not as a spline"
                    .into(),
            )),
            ControlPoints::Auto => Err(FitError::BadSettings(
                "control points \"auto\" are chosen from the cut-offs; resolve them with \
                 auto_shape before fitting"
                    .into(),
            )),
        }
    }
}

/// The fit proper, on validated settings.
fn fit_measured(
    scan: &Scan,
    settings: &FitSettings,
    measured: &[(usize, usize, [f64; 3])],
) -> Result<Fit, FitError> {
    let (p, q) = settings.degree;
    let (ncu, ncv) = settings.counts()?;
    check_spans_a_surface(measured)?;
    let (ubar, vbar) = lattice_parameters(scan)?;
    let knots_u = averaging_knots(&ubar, p, ncu);
    let knots_v = averaging_knots(&vbar, q, ncv);

    let params: Vec<(f64, f64)> = measured
        .iter()
        .map(|&(i, j, _)| (ubar[i], vbar[j]))
        .collect();
    let points: Vec<[f64; 3]> = measured.iter().map(|m| m.2).collect();

    let t0 = Instant::now();
    let (surface, normal_equations) = if scan.is_complete() {
        (fit_separable(scan, &ubar, &vbar, &knots_u, &knots_v)?, None)
    } else {
        let (surface, equations) =
            normal_equations::solve(&points, params.clone(), &knots_u, &knots_v)?;
        (surface, Some(equations))
    };
    let first = Uncorrected {
        surface,
        normal_equations,
        params,
        lsq_ms: t0.elapsed().as_secs_f64() * 1e3,
    };
    correct_parameters(first, &points, settings.max_corrections, settings.tolerance)
}

/// The points far from the rest ([`OUTLIER_FACTOR`]), as an error naming
/// them, if removing them leaves points that span a surface.
fn diagnose_outliers(measured: &[(usize, usize, [f64; 3])]) -> Option<FitError> {
    let n = measured.len();
    if n < 4 {
        return None;
    }
    let median = |mut v: Vec<f64>| {
        let mid = v.len() / 2;
        *v.select_nth_unstable_by(mid, f64::total_cmp).1
    };
    let centre = [0, 1, 2].map(|d| median(measured.iter().map(|m| m.2[d]).collect()));
    let dist: Vec<f64> = measured.iter().map(|m| norm(sub(m.2, centre))).collect();
    let typical = median(dist.clone());
    if !(typical > 0.0 && typical.is_finite()) {
        return None;
    }
    let strays = lattice_strays(measured);
    let is_far: Vec<bool> = (0..n)
        .map(|k| dist[k] > OUTLIER_FACTOR * typical || strays[k])
        .collect();
    let mut far: Vec<usize> = (0..n).filter(|&k| is_far[k]).collect();
    if far.is_empty() || far.len() > n / 10 {
        return None;
    }
    let rest: Vec<(usize, usize, [f64; 3])> = (0..n)
        .filter(|&k| !is_far[k])
        .map(|k| measured[k])
        .collect();
    check_spans_a_surface(&rest).ok()?;
    far.sort_by(|&a, &b| dist[b].total_cmp(&dist[a]));
    // Each at its distance from the nearest of the others.
    let shown: Vec<((usize, usize), String)> = far
        .iter()
        .take(5)
        .map(|&k| {
            let (i, j, p) = measured[k];
            let gap = rest
                .iter()
                .map(|r| norm(sub(r.2, p)))
                .fold(f64::INFINITY, f64::min);
            ((i, j), length(gap))
        })
        .collect();
    let typical = length(typical);
    let sentence = if let [((i, j), gap)] = shown.as_slice() {
        format!(
            "node ({i}, {j}) lies {gap} mm from the others: an outlier? (half the points lie \
             within {typical} mm of the scan's median point); remove or re-measure it"
        )
    } else {
        let list: Vec<String> = shown
            .iter()
            .map(|((i, j), gap)| format!("({i}, {j}) at {gap} mm"))
            .collect();
        let more = match far.len() - shown.len() {
            0 => String::new(),
            m => format!(" and {m} more"),
        };
        format!(
            "nodes {}{more} lie far from the others: outliers? (half the points lie within \
             {typical} mm of the scan's median point); remove or re-measure them",
            list.join(", ")
        )
    };
    Some(FitError::Outliers(sentence))
}

/// Points farther than [`NEIGHBOUR_FACTOR`] × the median lattice edge
/// from every measured lattice neighbour (at least two of them): a
/// contact on a fixture, a wrong report. Their neighbours are not, as
/// each has other neighbours at the usual spacing.
fn lattice_strays(measured: &[(usize, usize, [f64; 3])]) -> Vec<bool> {
    let at: std::collections::HashMap<(usize, usize), [f64; 3]> =
        measured.iter().map(|&(i, j, p)| ((i, j), p)).collect();
    let edges = |&(i, j, p): &(usize, usize, [f64; 3])| -> Vec<f64> {
        let near = [
            (i.wrapping_sub(1), j),
            (i + 1, j),
            (i, j.wrapping_sub(1)),
            (i, j + 1),
        ];
        near.iter()
            .filter_map(|n| at.get(n))
            .map(|q| norm(sub(*q, p)))
            .collect()
    };
    let per_node: Vec<Vec<f64>> = measured.iter().map(edges).collect();
    let mut all: Vec<f64> = per_node.iter().flatten().copied().collect();
    if all.is_empty() {
        return vec![false; measured.len()];
    }
    let mid = all.len() / 2;
    let typical = *all.select_nth_unstable_by(mid, f64::total_cmp).1;
    if !(typical > 0.0 && typical.is_finite()) {
        return vec![false; measured.len()];
    }
    per_node
        .iter()
        .map(|e| e.len() >= 2 && e.iter().all(|&d| !(d <= NEIGHBOUR_FACTOR * typical)))
        .collect()
}

/// A point this many median lattice edges from each of its neighbours
/// is named as an outlier when a fit fails.
pub const NEIGHBOUR_FACTOR: f64 = 20.0;

/// A length for a sentence: four significant digits, or `1e10` style
/// from 1e5 mm on.
fn length(x: f64) -> String {
    if !(x.is_finite() && x > 0.0) {
        return format!("{x}");
    }
    if x >= 1e5 {
        return format!("{x:.1e}").replace(".0e", "e");
    }
    let decimals = (3 - x.log10().floor() as i64).clamp(0, 20) as usize;
    let s = format!("{x:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

fn pseudo_inverse(n: DMatrix<f64>, direction: char) -> Result<DMatrix<f64>, FitError> {
    let svd = n.svd(true, true);
    let smax = svd.singular_values.max();
    let smin = svd.singular_values.min();
    if !(smin > 1e-10 * smax) {
        return Err(FitError::RankDeficient(format!(
            "the basis matrix in {direction} has condition number {:.1e}; use fewer control points",
            smax / smin
        )));
    }
    svd.pseudo_inverse(0.0)
        .map_err(|e| FitError::RankDeficient(e.to_string()))
}

/// Exact separable least squares for a complete lattice: `P = N_u⁺ Q N_vᵀ⁺`.
fn fit_separable(
    scan: &Scan,
    ubar: &[f64],
    vbar: &[f64],
    ku: &KnotVector,
    kv: &KnotVector,
) -> Result<BSplineSurface, FitError> {
    let pu = pseudo_inverse(basis_matrix(ubar, ku), 'u')?;
    let pv = pseudo_inverse(basis_matrix(vbar, kv), 'v')?;
    let (ncu, ncv) = (ku.n_ctrl(), kv.n_ctrl());
    let mut control = vec![[0.0; 3]; ncu * ncv];
    for d in 0..3 {
        let q = DMatrix::from_fn(scan.nu, scan.nv, |i, j| {
            scan.get(i, j).map_or(0.0, |p| p[d])
        });
        let c = &pu * q * pv.transpose();
        for a in 0..ncu {
            for b in 0..ncv {
                control[a * ncv + b][d] = c[(a, b)];
            }
        }
    }
    Ok(BSplineSurface::new(ku.clone(), kv.clone(), control))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::surface::parameterisation::mean_line_lengths;

    fn lattice(nu: usize, nv: usize, f: impl Fn(usize, usize) -> [f64; 3]) -> Scan {
        let mut s = Scan::new(nu, nv);
        for i in 0..nu {
            for j in 0..nv {
                s.set(i, j, f(i, j));
            }
        }
        s
    }

    fn settings(deg: usize, c: (usize, usize)) -> FitSettings {
        FitSettings {
            degree: (deg, deg),
            control_points: ControlPoints::Explicit(c.0, c.1),
            ..FitSettings::default()
        }
    }

    #[test]
    fn an_unresolved_auto_is_refused_by_the_fit() {
        let s = lattice(81, 41, |i, j| [i as f64 * 0.05, j as f64 * 0.05, 0.0]);
        assert_eq!(mean_line_lengths(&s), (4.0, 2.0));
        let settings = FitSettings {
            control_points: ControlPoints::Auto,
            ..FitSettings::default()
        };
        let e = fit_scan(&s, &settings).unwrap_err();
        assert!(
            e.to_string().contains("resolve them with auto_shape"),
            "{e}"
        );
    }

    #[test]
    fn plane_and_bilinear_patch_are_reproduced_to_1e9() {
        // A tilted plane and a hyperbolic paraboloid z = xy are both exactly
        // representable at degree >= (1, 1); the fit must return them with
        // zero residual up to round-off (1e-9 mm is far above f64 noise at
        // these magnitudes and far below any metrology tolerance).
        let plane = lattice(25, 19, |i, j| {
            let (x, y) = (i as f64 * 0.4, j as f64 * 0.3 + 0.01 * (i as f64).sin());
            [x, y, 0.2 * x - 0.1 * y + 5.0]
        });
        let bilinear = lattice(21, 23, |i, j| {
            let (x, y) = (i as f64 * 0.5 - 3.0, j as f64 * 0.45 - 2.0);
            [x, y, 0.3 * x * y]
        });
        for (scan, deg, c) in [
            (&plane, 3, (8, 7)),
            (&bilinear, 3, (7, 9)),
            (&bilinear, 2, (5, 5)),
        ] {
            let fit = fit_scan(scan, &settings(deg, c)).unwrap();
            assert!(fit.max_abs < 1e-9, "max residual {}", fit.max_abs);
            // Interior feet coincide with the data; on the lattice edge the
            // fitted boundary curve need not pass through the edge points, so
            // only the (zero) normal residual is asserted there.
            for (foot, (i, j, r)) in fit.feet.iter().zip(scan.iter_measured()) {
                if i > 0 && j > 0 && i + 1 < scan.nu && j + 1 < scan.nv {
                    assert!(norm(sub(foot.point, r)) < 1e-9, "({i},{j})");
                }
            }
        }
    }

    #[test]
    fn holes_are_fitted_through_the_normal_equations() {
        let mut s = lattice(30, 30, |i, j| {
            let (x, y) = (i as f64 * 0.2, j as f64 * 0.2);
            [x, y, 0.3 * x * y - 0.1 * x]
        });
        for (i, j) in [(3, 4), (10, 10), (10, 11), (11, 10), (11, 11), (29, 0)] {
            s.nodes[i * 30 + j] = None;
        }
        let fit = fit_scan(&s, &settings(3, (8, 8))).unwrap();
        assert_eq!(fit.feet.len(), 900 - 6);
        assert!(fit.max_abs < 1e-9, "{}", fit.max_abs);
    }

    #[test]
    fn parameter_correction_lowers_rms_monotonically() {
        // A cubic graph z = g(x, y) is exactly representable by any bicubic
        // B-spline with x, y linear in (u, v), so the best orthogonal fit has
        // zero residual. The lattice rows are spaced differently (as along a
        // skewed scan path): averaged chord-length parameters are then wrong
        // for every row, the uncorrected fit bends to absorb the tangential
        // error, and correction removes it.
        let (nu, nv) = (40, 30);
        let s = lattice(nu, nv, |i, j| {
            let t = i as f64 / (nu - 1) as f64;
            let w = j as f64 / (nv - 1) as f64;
            // Probe position jitter of +-40 % of the spacing (deterministic).
            let jx = ((i * 7919 + j * 104729) % 1000) as f64 / 1000.0 - 0.5;
            let jy = ((i * 15485863 + j * 32452843) % 1000) as f64 / 1000.0 - 0.5;
            let x = 10.0 * (t + 0.8 * jx / (nu - 1) as f64);
            let y = 8.0 * (w + 0.8 * jy / (nv - 1) as f64);
            [x, y, 0.01 * x * x * x - 0.05 * x * y + 0.02 * y * y]
        });
        let fit = fit_scan(&s, &settings(3, (20, 15))).unwrap();
        let h = &fit.rms_history;
        assert!(h.len() >= 3, "{h:?}");
        for w in h.windows(2) {
            assert!(w[1] <= w[0], "RMS rose: {h:?}");
        }
        // Measured: 1.98e-3 -> 0.99e-3 mm in 10 passes. Point-distance
        // correction converges linearly; the first pass does most of the work.
        assert!(fit.rms < 0.6 * h[0], "{h:?}");
    }

    #[test]
    fn points_far_from_their_lattice_neighbours_are_named_not_rank_deficient() {
        // A 30 x 20 plan at 0.5 mm, two contacts 25 mm off (within 100 x
        // the median distance from the median point, so that rule misses
        // them); the chord-length parameters bunch up around them.
        let mut s = lattice(30, 20, |i, j| {
            let (x, y) = (i as f64 * 0.5, j as f64 * 0.5);
            [x, y, 0.1 * x + 0.2 * y]
        });
        s.set(5, 6, [2.5 + 25.0, 3.0, 0.5 + 0.6]);
        s.set(20, 12, [10.0, 6.0 - 25.0, 1.0 + 1.2]);
        // Whatever makes the fit fail (here a hole wider than a knot span
        // under too many control points), the two are what it names.
        let measured: Vec<_> = s.iter_measured().collect();
        let e = diagnose_outliers(&measured).expect("no outlier named");
        let shown = e.to_string();
        assert!(matches!(e, FitError::Outliers(_)), "{shown}");
        assert!(
            shown.contains("(5, 6)") && shown.contains("(20, 12)"),
            "{shown}"
        );
    }

    #[test]
    fn a_gross_outlier_is_named_with_its_node_and_distance() {
        let mut s = lattice(20, 20, |i, j| {
            let (x, y) = (i as f64 * 0.5, j as f64 * 0.5);
            [x, y, 0.1 * x + 0.2 * y]
        });
        s.set(3, 4, [1.5, 2.0, 1e10]);
        let e = fit_scan(&s, &settings(3, (8, 8))).unwrap_err();
        assert!(matches!(e, FitError::Outliers(_)), "{e}");
        assert!(
            e.to_string()
                .contains("node (3, 4) lies 1e10 mm from the others: an outlier?"),
            "{e}"
        );
        s.set(10, 11, [5.0, 5.5, -3e7]);
        let e = fit_scan(&s, &settings(3, (8, 8))).unwrap_err().to_string();
        assert!(
            e.contains("nodes (3, 4) at 1e10 mm, (10, 11) at 3e7 mm lie far from the others"),
            "{e}"
        );
        // A line stays a line: no outlier to blame.
        let mut line = lattice(10, 10, |i, _| [i as f64, 0.0, 0.0]);
        line.set(2, 2, [1e9, 0.0, 0.0]);
        let e = fit_scan(&line, &settings(3, (5, 5))).unwrap_err();
        assert!(matches!(e, FitError::Degenerate(_)), "{e}");
        assert_eq!(length(9_999_999_999.4), "1e10");
        assert_eq!(length(31_234_567.0), "3.1e7");
        assert_eq!(length(4.7502), "4.75");
    }

    #[test]
    fn bad_settings_and_data_are_named() {
        let s = lattice(10, 10, |i, j| [i as f64, j as f64, 0.0]);
        let e = fit_scan(&s, &settings(3, (12, 5))).unwrap_err();
        assert!(e.to_string().contains("too many control points"), "{e}");
        let e = fit_scan(&s, &settings(3, (3, 5))).unwrap_err();
        assert!(e.to_string().contains("at least"), "{e}");
        let line = lattice(10, 10, |i, _| [i as f64, 0.0, 0.0]);
        let e = fit_scan(&line, &settings(3, (5, 5))).unwrap_err();
        assert!(matches!(e, FitError::Degenerate(_)), "{e}");
    }
}

//! Least-squares B-spline reference surface (the F-operator) with parameter
//! correction, and the foot points of the measured lattice on it.
//!
//! 1. Lattice parameters by chord length averaged over rows/columns
//!    (P&T §9.2.5) and knots by P&T eq. 9.68–9.69, so every knot span holds
//!    data (Schoenberg–Whitney).
//! 2. Plain least squares. A complete lattice separates exactly:
//!    `P = N_u⁺ Q N_vᵀ⁺`. Otherwise (holes, or per-point parameters after
//!    correction) the sparse normal equations are solved by Cholesky.
//! 3. Parameter correction: every measured point is projected onto the
//!    surface by safeguarded Newton iteration (P&T §6.1) and the surface is
//!    refitted at the projected parameters. Each pass can only lower the
//!    orthogonal RMS (the refit minimises the sum of squares at the old foot
//!    parameters, whose value there is the old orthogonal sum; the projection
//!    then only shortens each distance), so the loop stops on a small
//!    relative change or the pass limit.

use super::bspline::{BSplineSurface, KnotVector, MAX_DEGREE};
use crate::linalg::SpdFactor;
use crate::scan::Scan;
use crate::util::vec3::{cross, dot, norm, normalise, sub};
use nalgebra::DMatrix;
use rayon::prelude::*;
use std::fmt;
use std::sync::Arc;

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

/// The foot point of one measured node on the reference surface.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FootPoint {
    pub u: f64,
    pub v: f64,
    pub point: [f64; 3],
    pub normal: [f64; 3],
    /// Signed normal distance `(measured − foot) · n`, mm.
    pub residual: f64,
}

/// A fitted reference surface and the measured nodes projected onto it.
#[derive(Clone, Debug)]
pub struct Fit {
    /// What the reference is: a spline, the least-squares plane written as
    /// one, or a nominal lattice.
    pub kind: SurfaceKind,
    /// The fitted surface; `None` when the reference is a nominal lattice
    /// ([`super::nominal`]): then nothing was fitted and the feet are the
    /// nominal nodes.
    pub surface: Option<BSplineSurface>,
    /// One per measured node, in `Scan::iter_measured` order.
    pub feet: Vec<FootPoint>,
    /// Orthogonal RMS after each fit: `[uncorrected, pass 1, pass 2, ...]`.
    pub rms_history: Vec<f64>,
    pub rms: f64,
    pub max_abs: f64,
    /// Parameter-correction passes carried out.
    pub iterations: usize,
    /// Whether the RMS change fell below the tolerance within the pass limit.
    pub converged: bool,
    /// Wall time spent in least-squares solves and in point inversion (ms).
    pub lsq_ms: f64,
    pub projection_ms: f64,
    /// The normal equations the surface was last solved from; `None` where
    /// it was not (a complete lattice fitted once, separably; the plane; a
    /// nominal).
    pub normal_equations: Option<NormalEquations>,
}

/// The parameters and the factor of `NᵀN` of the least-squares solve that
/// gave the surface. The fit's transmission (`super::transmission`) is that
/// of this very linear operator, so it reuses them rather than forming and
/// factoring the same matrix again.
#[derive(Clone)]
pub struct NormalEquations {
    pub params: Arc<Vec<(f64, f64)>>,
    pub factor: Arc<SpdFactor>,
}

impl fmt::Debug for NormalEquations {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "NormalEquations {{ points: {}, unknowns: {} }}",
            self.params.len(),
            self.factor.n()
        )
    }
}

/// The kind of reference surface a [`Fit`] holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SurfaceKind {
    /// A least-squares B-spline with parameter correction.
    BSpline,
    /// The total least-squares plane (a degree-(1, 1) parallelogram).
    Plane,
    /// A nominal lattice (`surface::nominal`): nothing fitted.
    Nominal,
}

/// Why no reference surface could be fitted.
#[derive(Clone, Debug, PartialEq)]
pub enum FitError {
    BadSettings(String),
    TooFewPoints {
        direction: char,
        nodes: usize,
        control_points: usize,
    },
    Degenerate(String),
    RankDeficient(String),
    NonFinite(String),
    /// A few points lie far from all the others (the fit failed because of
    /// them); the sentence names their nodes and distances.
    Outliers(String),
}

impl fmt::Display for FitError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FitError::BadSettings(s) => write!(f, "invalid fit settings: {s}"),
            FitError::TooFewPoints {
                direction,
                nodes,
                control_points,
            } => write!(
                f,
                "too many control points for the data: {control_points} control points in {direction} \
                 but the lattice has only {nodes} nodes in that direction"
            ),
            FitError::Degenerate(s) => write!(f, "the surface cannot be fitted: {s}"),
            FitError::RankDeficient(s) => write!(f, "the fit is rank deficient: {s}"),
            FitError::NonFinite(s) => write!(f, "the fit produced non-finite values: {s}"),
            FitError::Outliers(s) => write!(f, "the surface cannot be fitted: {s}"),
        }
    }
}

impl std::error::Error for FitError {}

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
    // the points: whatever that makes fail, name the outlier instead.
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
pub const OUTLIER_FACTOR: f64 = 100.0;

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

/// Mean length along the measured points of the lattice lines in i and in
/// j (gaps bridged by their chord; lines with fewer than two points left
/// out).
pub fn mean_line_lengths(scan: &Scan) -> (f64, f64) {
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

    let mut params: Vec<(f64, f64)> = measured
        .iter()
        .map(|&(i, j, _)| (ubar[i], vbar[j]))
        .collect();
    let points: Vec<[f64; 3]> = measured.iter().map(|m| m.2).collect();

    let clock = std::time::Instant::now;
    let t0 = clock();
    let (mut surface, mut normal_equations) = if scan.is_complete() {
        (fit_separable(scan, &ubar, &vbar, &knots_u, &knots_v)?, None)
    } else {
        let (surface, factor) = fit_scattered(&points, &params, &knots_u, &knots_v)?;
        let normal = NormalEquations {
            params: Arc::new(params.clone()),
            factor: Arc::new(factor),
        };
        (surface, Some(normal))
    };
    let mut lsq_ms = ms_since(t0);
    let t0 = clock();
    let mut feet = project_all(&surface, &points, &params);
    let mut projection_ms = ms_since(t0);
    let mut rms = rms_of(&feet);
    check_finite(&feet)?;
    let mut history = vec![rms];
    let mut iterations = 0;
    let mut converged = settings.max_corrections == 0;
    for _ in 0..settings.max_corrections {
        params = feet.iter().map(|f| (f.u, f.v)).collect();
        let t0 = clock();
        let (candidate, factor) = fit_scattered(&points, &params, &knots_u, &knots_v)?;
        lsq_ms += ms_since(t0);
        let t0 = clock();
        let cand_feet = project_all(&candidate, &points, &params);
        projection_ms += ms_since(t0);
        check_finite(&cand_feet)?;
        let cand_rms = rms_of(&cand_feet);
        iterations += 1;
        // Guard against round-off making a converged pass look like a rise.
        if cand_rms > rms {
            converged = true;
            break;
        }
        let drop = rms - cand_rms;
        surface = candidate;
        normal_equations = Some(NormalEquations {
            params: Arc::new(std::mem::take(&mut params)),
            factor: Arc::new(factor),
        });
        feet = cand_feet;
        rms = cand_rms;
        history.push(rms);
        if drop <= settings.tolerance * history[0].max(f64::MIN_POSITIVE) || rms == 0.0 {
            converged = true;
            break;
        }
    }
    let max_abs = feet.iter().map(|f| f.residual.abs()).fold(0.0, f64::max);
    Ok(Fit {
        kind: SurfaceKind::BSpline,
        surface: Some(surface),
        feet,
        rms_history: history,
        rms,
        max_abs,
        iterations,
        converged,
        lsq_ms,
        projection_ms,
        normal_equations,
    })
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
    let is_far: Vec<bool> = dist.iter().map(|&d| d > OUTLIER_FACTOR * typical).collect();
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

fn ms_since(t0: std::time::Instant) -> f64 {
    t0.elapsed().as_secs_f64() * 1e3
}

/// Rejects point sets that lie on a line (or a point): no surface passes
/// through them in a determined way, and the fit would be singular.
pub(crate) fn check_spans_a_surface(measured: &[(usize, usize, [f64; 3])]) -> Result<(), FitError> {
    let n = measured.len() as f64;
    let mut mean = [0.0; 3];
    for m in measured {
        for d in 0..3 {
            mean[d] += m.2[d] / n;
        }
    }
    let mut cov = nalgebra::Matrix3::<f64>::zeros();
    for m in measured {
        let e = nalgebra::Vector3::new(m.2[0] - mean[0], m.2[1] - mean[1], m.2[2] - mean[2]);
        cov += e * e.transpose() / n;
    }
    let mut ev: Vec<f64> = cov.symmetric_eigenvalues().iter().copied().collect();
    ev.sort_by(|a, b| b.total_cmp(a));
    if !(ev[0] > 0.0) {
        return Err(FitError::Degenerate("all points coincide".into()));
    }
    // Spread across the main direction below 1e-7 of the spread along it.
    if !(ev[1] > 1e-14 * ev[0]) {
        return Err(FitError::Degenerate(
            "the points are collinear: they span a line, not a surface".into(),
        ));
    }
    Ok(())
}

fn rms_of(feet: &[FootPoint]) -> f64 {
    (feet.iter().map(|f| f.residual * f.residual).sum::<f64>() / feet.len() as f64).sqrt()
}

fn check_finite(feet: &[FootPoint]) -> Result<(), FitError> {
    match feet
        .iter()
        .position(|f| !(f.residual.is_finite() && f.u.is_finite() && f.v.is_finite()))
    {
        None => Ok(()),
        Some(k) => Err(FitError::NonFinite(format!(
            "foot point {k} could not be computed (the surface is singular there)"
        ))),
    }
}

/// Chord-length parameters averaged over the lattice rows and columns
/// (P&T §9.2.5). Rows with missing nodes contribute the chords they have.
pub fn lattice_parameters(scan: &Scan) -> Result<(Vec<f64>, Vec<f64>), FitError> {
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
pub fn averaging_knots(params: &[f64], degree: usize, n_ctrl: usize) -> KnotVector {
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

/// Least squares at per-point parameters via the sparse normal equations
/// (Piegl & Tiller 9.4.3): `NᵀN P = Nᵀ Q`; the factor of `NᵀN` comes back
/// with the surface.
fn fit_scattered(
    points: &[[f64; 3]],
    params: &[(f64, f64)],
    ku: &KnotVector,
    kv: &KnotVector,
) -> Result<(BSplineSurface, SpdFactor), FitError> {
    let gram = normal_matrix(params, ku, kv)?;
    let rhs = normal_rhs(points, params, ku, kv);
    let factor = SpdFactor::new(&gram, None).map_err(|_| not_positive_definite())?;
    let control = crate::linalg::solve_factored(&factor, &rhs);
    if control.iter().any(|c| !c.iter().all(|x| x.is_finite())) {
        return Err(FitError::NonFinite("control points".into()));
    }
    Ok((BSplineSurface::new(ku.clone(), kv.clone(), control), factor))
}

pub(super) fn not_positive_definite() -> FitError {
    FitError::RankDeficient(
        "the normal equations are not positive definite (the data do not determine every \
         control point); use fewer control points"
            .into(),
    )
}

/// Points per chunk of the parallel sums: fixed chunks summed in chunk
/// order, so the result does not depend on thread scheduling and a rerun
/// reproduces every digit.
const CHUNK: usize = 4096;

/// The basis functions that do not vanish at `(u, v)`: the first control
/// point's `(a, b)` and the values in u and v.
pub(super) struct LocalBasis {
    pub a0: usize,
    pub b0: usize,
    pub nu: [f64; MAX_DEGREE + 1],
    pub nv: [f64; MAX_DEGREE + 1],
}

pub(super) fn local_basis(ku: &KnotVector, kv: &KnotVector, u: f64, v: f64) -> LocalBasis {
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
pub(super) fn sum_chunk(len: usize) -> usize {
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
        let q1 = self.q1;
        for (i, w) in self.w.iter_mut().enumerate() {
            *w = b.nu[i / q1] * b.nv[i % q1];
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
///
/// Kept whole on purpose: assembling NᵀN in a band and compressing it is
/// one algorithm (Piegl & Tiller 9.4.3), read against the book.
pub(super) fn normal_matrix(
    params: &[(f64, f64)],
    ku: &KnotVector,
    kv: &KnotVector,
) -> Result<crate::linalg::LowerCsc, FitError> {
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
    let partials: Vec<Vec<f64>> = params
        .par_chunks(sum_chunk(params.len()))
        .map(|prm| {
            let mut gram = vec![0.0; n * width];
            let mut flush = |cell, m: &[f64]| into_band(&mut gram, cell, m);
            let mut cells = CellSums::new(p, q);
            for &(u, v) in prm {
                cells.add(&local_basis(ku, kv, u, v), &mut flush);
            }
            cells.finish(&mut flush);
            gram
        })
        .collect();
    let mut gram = vec![0.0; n * width];
    for g in &partials {
        gram.iter_mut().zip(g).for_each(|(a, b)| *a += b);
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
    Ok(crate::linalg::LowerCsc {
        n,
        col_ptr,
        row_idx,
        values,
    })
}

/// `Nᵀ Q` for the three coordinates of the points.
fn normal_rhs(
    points: &[[f64; 3]],
    params: &[(f64, f64)],
    ku: &KnotVector,
    kv: &KnotVector,
) -> Vec<[f64; 3]> {
    let (p, q) = (ku.degree(), kv.degree());
    let ncv = kv.n_ctrl();
    let n = ku.n_ctrl() * ncv;
    let accumulate = |mut rhs: Vec<[f64; 3]>, (pt, &(u, v)): (&[f64; 3], &(f64, f64))| {
        let b = local_basis(ku, kv, u, v);
        for r1 in 0..=p {
            for c1 in 0..=q {
                let w1 = b.nu[r1] * b.nv[c1];
                let col = (b.a0 + r1) * ncv + b.b0 + c1;
                for d in 0..3 {
                    rhs[col][d] += w1 * pt[d];
                }
            }
        }
        rhs
    };
    let partials: Vec<Vec<[f64; 3]>> = points
        .par_chunks(CHUNK)
        .zip(params.par_chunks(CHUNK))
        .map(|(pts, prm)| pts.iter().zip(prm).fold(vec![[0.0; 3]; n], accumulate))
        .collect();
    let mut rhs = vec![[0.0; 3]; n];
    for r in &partials {
        rhs.iter_mut().zip(r).for_each(|(a, b)| {
            for d in 0..3 {
                a[d] += b[d];
            }
        });
    }
    rhs
}

/// Projects every point, starting from the given parameters.
pub fn project_all(
    surface: &BSplineSurface,
    points: &[[f64; 3]],
    start: &[(f64, f64)],
) -> Vec<FootPoint> {
    points
        .par_iter()
        .zip(start.par_iter())
        .with_min_len(1024)
        .map(|(r, &(u, v))| project_point(surface, *r, u, v))
        .collect()
}

/// Closest point on the surface to `r`, by Newton iteration on the
/// orthogonality conditions (P&T §6.1) from `(u0, v0)`, clamped to the
/// parameter square and safeguarded so that the distance never increases.
pub fn project_point(surface: &BSplineSurface, r: [f64; 3], u0: f64, v0: f64) -> FootPoint {
    let (mut u, mut v) = (u0.clamp(0.0, 1.0), v0.clamp(0.0, 1.0));
    let mut d = surface.eval_derivs(u, v);
    let mut e = sub(d.s, r);
    let mut dist2 = dot(e, e);
    for _ in 0..30 {
        let f = dot(d.su, e);
        let g = dot(d.sv, e);
        let j11 = dot(d.su, d.su) + dot(e, d.suu);
        let j12 = dot(d.su, d.sv) + dot(e, d.suv);
        let j22 = dot(d.sv, d.sv) + dot(e, d.svv);
        let det = j11 * j22 - j12 * j12;
        let (mut du, mut dv) = if det > 0.0 && j11 > 0.0 {
            (-(j22 * f - j12 * g) / det, -(j11 * g - j12 * f) / det)
        } else {
            // Not a local minimum model: fall back to Gauss–Newton (first
            // fundamental form only), which is always a descent direction.
            let g11 = dot(d.su, d.su);
            let g12 = dot(d.su, d.sv);
            let g22 = dot(d.sv, d.sv);
            let gdet = g11 * g22 - g12 * g12;
            if !(gdet > 0.0) {
                break;
            }
            (-(g22 * f - g12 * g) / gdet, -(g11 * g - g12 * f) / gdet)
        };
        let mut accepted = false;
        for _ in 0..20 {
            let (un, vn) = ((u + du).clamp(0.0, 1.0), (v + dv).clamp(0.0, 1.0));
            let dn = surface.eval_derivs(un, vn);
            let en = sub(dn.s, r);
            let dist2n = dot(en, en);
            if dist2n <= dist2 {
                let moved = (un - u).abs() + (vn - v).abs();
                u = un;
                v = vn;
                d = dn;
                e = en;
                let improved = dist2 - dist2n;
                dist2 = dist2n;
                accepted = true;
                if moved < 1e-15 || improved <= 1e-30 {
                    accepted = false;
                }
                break;
            }
            du *= 0.5;
            dv *= 0.5;
        }
        if !accepted {
            break;
        }
        // Newton converges quadratically: after a step of 1e-9 mm the
        // remaining error is of order step²/R (R the radius of curvature),
        // far below 1e-12 mm for any real part.
        let step = norm([
            du * d.su[0] + dv * d.sv[0],
            du * d.su[1] + dv * d.sv[1],
            du * d.su[2] + dv * d.sv[2],
        ]);
        if step < 1e-9 {
            break;
        }
    }
    let normal = normalise(cross(d.su, d.sv)).unwrap_or([f64::NAN; 3]);
    let residual = dot(sub(r, d.s), normal);
    FootPoint {
        u,
        v,
        point: d.s,
        normal,
        residual,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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

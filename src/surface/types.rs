//! What every reference surface yields, whichever made it (the B-spline
//! fit, the plane, a nominal lattice): the [`Fit`] with its foot points,
//! its kind and the normal equations it was solved from, the reasons a fit
//! fails, and the one check of the points every fitted reference makes
//! first.

use super::bspline::BSplineSurface;
use crate::linalg::SpdFactor;
use std::fmt;
use std::sync::Arc;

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
    pub(crate) lsq_ms: f64,
    pub(crate) projection_ms: f64,
    /// The normal equations the surface was last solved from; `None` where
    /// it was not (a complete lattice fitted once, separably; the plane; a
    /// nominal).
    pub(crate) normal_equations: Option<NormalEquations>,
}

/// The parameters and the factor of `NᵀN` of the least-squares solve that
/// gave the surface ([`super::normal_equations`] forms them). The fit's
/// transmission (`super::transmission`) is that of this very linear
/// operator, so it reuses them rather than forming and factoring the same
/// matrix again.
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

/// Rejects point sets that lie on a line (or a point): no surface passes
/// through them in a determined way, and the fit would be singular. The
/// spline fit and the plane both ask this before anything else.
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

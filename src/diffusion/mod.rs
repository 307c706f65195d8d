//! Heat diffusion `∂f/∂t = Δ_M f` of a function on the lattice mesh, at the
//! times that correspond to Gaussian cut-off wavelengths.
//!
//! Semi-discretely, `M ḟ = −K f`, so `f(t) = exp(−t A) f(0)` with
//! `A = M⁻¹K`; each generalised eigenmode `K φ = μ M φ` is damped by
//! `exp(−μ t)`, which on a plane is the ISO Gaussian transmission when
//! `t = ln 2 / (4π²) · λc²` (see [`time_for_cutoff`]).
//!
//! Two time integrators:
//!
//! * [`Scheme::BackwardEuler`]: `n` steps of `(M + δt K) f⁺ = M f`, the
//!   paper's semi-implicit scheme; mode transmission `(1 + μt/n)⁻ⁿ`. One
//!   factorisation per cut-off, `n` solves.
//! * [`Scheme::Chebyshev`] (default): `exp(−t A)` is a function of the
//!   resolvent `B = (M + τK)⁻¹ M`, whose eigenvalues are `y = 1/(1 + τμ)`
//!   in `(0, 1]`; `exp(−μt) = g(y) = exp(−(t/τ)(1/y − 1))`. `g` is replaced
//!   by its Chebyshev interpolant `p` of degree `d` on `[0, 1]` (Lobatto
//!   nodes, so `p(0) = 0` and `p(1) = 1` exactly: constants stay constant
//!   and the mass-weighted mean is preserved). Then `p(B) f` needs `d` solves
//!   with a single factor of `M + τK` **shared by all cut-offs** (one pole
//!   `τ` per group of cut-offs within a factor 100 in time), and the error of
//!   every mode, at every frequency and on any mesh, is bounded by
//!   `max_y |p(y) − g(y)|`, computed here and reported. There is no time
//!   step error to accumulate.
//! * [`Scheme::Polynomial`]: `exp(−tA)` as a Chebyshev polynomial in `A`
//!   itself on `[0, L]`, `L` a Gershgorin bound of the spectrum
//!   ([`polynomial`]): no factorisation, one stencil product per degree,
//!   degree ∝ cut-off / node spacing, the same kind of bound.
//! * [`Scheme::Auto`] (default): per time, the polynomial while its degree
//!   is at most [`AUTO_MAX_POLYNOMIAL_DEGREE`], otherwise the resolvent (the
//!   short polynomials share one recurrence, the long times their factors).
//!
//! Sign convention: `K` is positive semi-definite (`K = −Δ` discretised, the
//! cotangent stiffness), so `A = M⁻¹K` has eigenvalues `μ ≥ 0` and diffusion
//! damps every mode by `exp(−μt)`.

pub(crate) mod coarse;
pub mod polynomial;
pub mod robust;

use crate::linalg::{LowerCsc, NotPositiveDefinite, SpdFactor};
use crate::mesh::{LatticeMesh, Operators, NO_VERTEX};
use std::f64::consts::PI;

/// `t = σ²/2` with `λc = πσ√(2/ln 2)`: `t = ln 2 / (4π²) · λc²` (mm²).
pub fn time_for_cutoff(cutoff_mm: f64) -> f64 {
    std::f64::consts::LN_2 / (4.0 * PI * PI) * cutoff_mm * cutoff_mm
}

/// ISO 16610-61 areal Gaussian amplitude transmission at wavelength λ.
pub fn gaussian_transmission(cutoff_mm: f64, wavelength_mm: f64) -> f64 {
    let alpha2 = std::f64::consts::LN_2 / PI;
    (-PI * alpha2 * (cutoff_mm / wavelength_mm).powi(2)).exp()
}

/// The divisor of [`bias_correction`]: `s = h²/16`.
///
/// On a regular lattice (the split squares' cotangent stiffness with either
/// lumped mass is the five-point stencil) a mode of wave vector `k` has
/// `μ = (4/h²)(sin²(k_u h/2) + sin²(k_v h/2)) = |k|² − (h²/12)(k_u⁴ + k_v⁴) + O(h⁴k⁶)`:
/// the leading error is `|k|⁴h²/12` along a lattice direction and
/// `|k|⁴h²/24` along the diagonal. `g(μ) = μ + sμ²` adds `s|k|⁴`; `s =
/// h²/16` is the minimax over directions, leaving `±|k|⁴h²/48` (a quarter
/// of the axis error), so the transmission `exp(−t g(μ))` is within
/// `x² e⁻ˣ (h²/t)/48` of the Gaussian, `x = |k|²t`: 6.3e-4 at h = λc/32
/// and 1.2e-3 at λ = λc for h = λc/16 (measured in tests/filter_exact.rs).
pub(crate) const BIAS_CORRECTION_DIVISOR: f64 = 16.0;

/// `s` (mm²) of the discretisation-bias correction `exp(−t(A + sA²))` for
/// this mesh: `h²/16` with `h²` the median area of the lattice quads whose
/// four corners were measured (`h_u h_v` on a regular lattice; quads, not
/// vertex areas, so the boundary's half and quarter areas do not count).
/// A function of the operator, so zero-flux eigenvectors stay
/// eigenvectors, constants and the mean are kept, and the schemes' error
/// bounds hold for the corrected function.
pub fn bias_correction(mesh: &LatticeMesh) -> f64 {
    let (nu, nv) = (mesh.nu, mesh.nv);
    let at = |i: usize, j: usize| {
        let v = mesh.vertex_of_node[i * nv + j];
        (v != NO_VERTEX).then(|| mesh.positions[v as usize])
    };
    let mut areas = Vec::with_capacity(nu.saturating_sub(1) * nv.saturating_sub(1));
    for i in 0..nu.saturating_sub(1) {
        for j in 0..nv.saturating_sub(1) {
            if let (Some(a), Some(b), Some(c), Some(d)) =
                (at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1))
            {
                // Half the cross product of the diagonals.
                let p = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
                let q = [d[0] - b[0], d[1] - b[1], d[2] - b[2]];
                let x = [
                    p[1] * q[2] - p[2] * q[1],
                    p[2] * q[0] - p[0] * q[2],
                    p[0] * q[1] - p[1] * q[0],
                ];
                areas.push(0.5 * (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt());
            }
        }
    }
    crate::mesh::median(areas) / BIAS_CORRECTION_DIVISOR
}

/// Time integrator.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Scheme {
    /// `steps` equal backward-Euler steps per cut-off.
    BackwardEuler { steps: usize },
    /// Chebyshev expansion in the shifted resolvent. `degree = None` picks
    /// the smallest degree whose uniform error bound is below `tolerance`.
    Chebyshev {
        tolerance: f64,
        degree: Option<usize>,
    },
    /// Chebyshev polynomial in `M⁻¹K`, degree per time from `tolerance`.
    Polynomial { tolerance: f64 },
    /// Per time, [`Scheme::Polynomial`] if its degree is at most
    /// [`AUTO_MAX_POLYNOMIAL_DEGREE`], else [`Scheme::Chebyshev`].
    Auto { tolerance: f64 },
}

impl Default for Scheme {
    fn default() -> Self {
        Scheme::Auto { tolerance: 1e-4 }
    }
}

impl Scheme {
    /// Refuses, with a sentence, a degree or step count above its bound
    /// ([`MAX_CHEBYSHEV_DEGREE`], [`MAX_BACKWARD_EULER_STEPS`]).
    pub fn check(&self) -> Result<(), String> {
        match *self {
            Scheme::Chebyshev {
                degree: Some(d), ..
            } if d > MAX_CHEBYSHEV_DEGREE => Err(format!(
                "steps = {d} is more than the Chebyshev resolvent takes: its degree is at most \
                 {MAX_CHEBYSHEV_DEGREE} (steps = 0 picks the degree the tolerance needs, about 20 \
                 at 1e-4)"
            )),
            Scheme::BackwardEuler { steps } if steps > MAX_BACKWARD_EULER_STEPS => Err(format!(
                "steps = {steps} is more than backward Euler takes: at most \
                 {MAX_BACKWARD_EULER_STEPS} steps per cut-off (the default is 50; each step is \
                 one solve)"
            )),
            _ => Ok(()),
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Scheme::BackwardEuler { .. } => "backward-euler",
            Scheme::Chebyshev { .. } => "chebyshev-resolvent",
            Scheme::Polynomial { .. } => "chebyshev-polynomial",
            Scheme::Auto { .. } => "auto",
        }
    }
}

/// Largest Chebyshev-resolvent degree ([`Scheme::Chebyshev`] `degree`) a
/// setting may ask for. The automatic degree is at most 256 (about 20 at
/// tolerance 1e-4); the coefficients cost `O(degree²)` and every degree one
/// solve, so `steps = 100000` would run for hours.
pub(crate) const MAX_CHEBYSHEV_DEGREE: usize = 1000;

/// Most backward-Euler steps per cut-off ([`Scheme::BackwardEuler`]): one
/// solve each; the default is 50, and the time error bound at 10 000 steps is
/// about 3e-5 already.
pub(crate) const MAX_BACKWARD_EULER_STEPS: usize = 10_000;

/// Above this degree `Auto` factorises instead. Measured on 10⁶ nodes
/// (docs/benchmarks.md): one degree costs about 1/20 of a resolvent solve,
/// and the factorisation about 20 solves, so 600 stencil products cost
/// about what the resolvent's one factorisation and 20 solves cost. The
/// resolvent's share grows with the lattice (fill-in ∝ n log n), the
/// polynomial's does not.
pub const AUTO_MAX_POLYNOMIAL_DEGREE: usize = 600;

/// How one diffusion time was computed.
#[derive(Clone, Debug, PartialEq)]
pub struct TimeReport {
    pub time: f64,
    /// The scheme that computed it ([`Scheme::name`]; never "auto").
    pub scheme: &'static str,
    /// Solves attributable to this time (shared solves are counted for
    /// every time that uses them).
    pub steps: usize,
    /// Pole `τ` (mm²) of the factorised matrix `M + τK`; `None` for the
    /// polynomial scheme.
    pub pole: Option<f64>,
    /// Gershgorin bound `L` (1/mm²) on the spectrum of `M⁻¹K`, for the
    /// polynomial scheme.
    pub(crate) spectral_bound: Option<f64>,
    /// Bound on `|transmission − exp(−μt)|` over all modes for the
    /// Chebyshev scheme; for backward Euler the maximum of
    /// `|(1 + x/n)⁻ⁿ − e⁻ˣ|` over x ≥ 0.
    pub time_error_bound: f64,
    /// `s` (mm²) of the bias correction applied, `exp(−t(μ + sμ²))`; 0 for
    /// none (and always for backward Euler).
    pub(crate) correction_mm2: f64,
}

/// Result of diffusing one function to several times.
#[derive(Clone, Debug)]
pub struct Diffused {
    /// `values[k][v]`: the function at `times[k]` on vertex `v`; vertices
    /// with no area (no triangle) keep their initial value.
    pub values: Vec<Vec<f64>>,
    pub reports: Vec<TimeReport>,
    pub factorizations: usize,
    pub solves: usize,
    /// Non-zeros of the largest Cholesky factor.
    pub(crate) factor_nnz: usize,
    pub(crate) factor_ms: f64,
    pub(crate) solve_ms: f64,
    /// Stencil products of the polynomial scheme and their time.
    pub matvecs: usize,
    pub(crate) matvec_ms: f64,
}

/// The system matrix could not be factorised.
#[derive(Debug, Clone)]
pub struct DiffusionError(pub String);

impl std::fmt::Display for DiffusionError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "diffusion failed: {}", self.0)
    }
}

impl std::error::Error for DiffusionError {}

impl From<NotPositiveDefinite> for DiffusionError {
    fn from(e: NotPositiveDefinite) -> Self {
        DiffusionError(e.to_string())
    }
}

/// Diffuses `f` (one value per mesh vertex) to each of `times` (mm²):
/// `exp(−tA) f`, the operator's own symbol.
pub fn diffuse(
    ops: &Operators,
    f: &[f64],
    times: &[f64],
    scheme: Scheme,
) -> Result<Diffused, DiffusionError> {
    diffuse_corrected(ops, f, times, scheme, 0.0)
}

/// Like [`diffuse`], with the discretisation-bias correction `s` (mm²):
/// `exp(−t(A + sA²)) f` ([`bias_correction`] gives `s` for a mesh; 0 is
/// [`diffuse`]). Backward Euler ignores it and reports 0.
pub fn diffuse_corrected(
    ops: &Operators,
    f: &[f64],
    times: &[f64],
    scheme: Scheme,
    correction_mm2: f64,
) -> Result<Diffused, DiffusionError> {
    assert_eq!(f.len(), ops.n());
    if !(correction_mm2.is_finite() && correction_mm2 >= 0.0) {
        return Err(DiffusionError(format!(
            "bias correction {correction_mm2} mm² is not a non-negative number"
        )));
    }
    let s = correction_mm2;
    scheme.check().map_err(DiffusionError)?;
    if let Some(t) = times.iter().find(|t| !(t.is_finite() && **t > 0.0)) {
        return Err(DiffusionError(format!(
            "diffusion time {t} is not positive"
        )));
    }
    match scheme {
        Scheme::Polynomial { tolerance } => routed(ops, f, times, tolerance, true, s),
        Scheme::Auto { tolerance } => routed(ops, f, times, tolerance, false, s),
        other => factorised(ops, f, times, other, s),
    }
}

fn empty_output(times: usize) -> Diffused {
    Diffused {
        values: Vec::with_capacity(times),
        reports: Vec::with_capacity(times),
        factorizations: 0,
        solves: 0,
        factor_nnz: 0,
        factor_ms: 0.0,
        solve_ms: 0.0,
        matvecs: 0,
        matvec_ms: 0.0,
    }
}

/// The polynomial for every time it does cheaply (all of them if
/// `forced`), the resolvent for the rest.
fn routed(
    ops: &Operators,
    f: &[f64],
    times: &[f64],
    tolerance: f64,
    forced: bool,
    correction: f64,
) -> Result<Diffused, DiffusionError> {
    let resolvent = Scheme::Chebyshev {
        tolerance,
        degree: None,
    };
    if ops.mass.iter().all(|&m| !(m > 0.0)) {
        return factorised(ops, f, times, resolvent, correction);
    }
    let stencil = polynomial::Stencil::new(ops);
    let bound = stencil.spectral_bound();
    // Per time: its polynomial, if affordable at all.
    let polys: Vec<Option<polynomial::Polynomial>> = times
        .iter()
        .map(|&t| {
            let beta = 0.5 * t * bound;
            (beta.is_finite() && beta <= polynomial::MAX_BETA)
                .then(|| polynomial::Polynomial::new(t, bound, tolerance))
        })
        .collect();
    if forced {
        if let Some(k) = polys.iter().position(Option::is_none) {
            return Err(DiffusionError(format!(
                "the polynomial scheme would need a degree in the tens of thousands \
                 (spectral bound {bound:.3e} /mm² from the smallest vertex areas, \
                 time {:.3e} mm²); use scheme = \"auto\" or \"chebyshev\"",
                times[k]
            )));
        }
    }
    // The polynomials share one recurrence; the other times get the
    // resolvent's factors (one per group).
    let (short, long): (Vec<usize>, Vec<usize>) = (0..times.len()).partition(|&k| {
        polys[k]
            .as_ref()
            .is_some_and(|p| forced || p.degree() <= AUTO_MAX_POLYNOMIAL_DEGREE)
    });
    if short.is_empty() {
        return factorised(ops, f, times, resolvent, correction);
    }
    let mut out = empty_output(times.len());
    let t0 = std::time::Instant::now();
    let chosen: Vec<polynomial::Polynomial> = short
        .iter()
        .filter_map(|&k| polys[k].clone())
        .zip(&short)
        .map(|(p, &k)| p.corrected(times[k], correction, bound, tolerance))
        .collect();
    let (values, matvecs) = polynomial::apply(&stencil, bound, f, &chosen);
    out.matvecs = matvecs;
    out.matvec_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut slots: Vec<Option<(Vec<f64>, TimeReport)>> = vec![None; times.len()];
    for ((&k, x), p) in short.iter().zip(values).zip(&chosen) {
        let report = TimeReport {
            time: times[k],
            scheme: "chebyshev-polynomial",
            steps: p.degree(),
            pole: None,
            spectral_bound: Some(bound),
            time_error_bound: p.error_bound,
            correction_mm2: p.correction_mm2,
        };
        slots[k] = Some((x, report));
    }
    if !long.is_empty() {
        let long_times: Vec<f64> = long.iter().map(|&k| times[k]).collect();
        let rest = factorised(ops, f, &long_times, resolvent, correction)?;
        out.factorizations = rest.factorizations;
        out.solves = rest.solves;
        out.factor_nnz = rest.factor_nnz;
        out.factor_ms = rest.factor_ms;
        out.solve_ms = rest.solve_ms;
        for ((&k, x), r) in long.iter().zip(rest.values).zip(rest.reports) {
            slots[k] = Some((x, r));
        }
    }
    for slot in slots {
        let (x, r) = slot.ok_or_else(|| DiffusionError("a time was not computed".into()))?;
        out.values.push(x);
        out.reports.push(r);
    }
    Ok(out)
}

/// Backward Euler or the Chebyshev resolvent: factorisations and solves.
fn factorised(
    ops: &Operators,
    f: &[f64],
    times: &[f64],
    scheme: Scheme,
    correction: f64,
) -> Result<Diffused, DiffusionError> {
    let sys = ActiveSystem::of(ops, f);
    let mut run = Factored {
        ops,
        sys: &sys,
        factor: None,
        out: empty_output(times.len()),
        correction,
    };
    let results = if sys.active.is_empty() {
        times
            .iter()
            .map(|&t| (Vec::new(), report(t, scheme, 0, None, 0.0)))
            .collect()
    } else {
        match scheme {
            Scheme::BackwardEuler { steps } => run.backward_euler(times, steps, scheme)?,
            Scheme::Chebyshev { tolerance, degree } => {
                run.resolvent(times, tolerance, degree, scheme)?
            }
            Scheme::Polynomial { .. } | Scheme::Auto { .. } => {
                return Err(DiffusionError(
                    "factorised() is only for backward Euler and the resolvent".into(),
                ))
            }
        }
    };
    let mut out = run.out;
    for (x, report) in results {
        let mut full = f.to_vec();
        for (&v, xv) in sys.active.iter().zip(x) {
            full[v] = xv;
        }
        out.values.push(full);
        out.reports.push(report);
    }
    Ok(out)
}

fn report(
    time: f64,
    scheme: Scheme,
    steps: usize,
    pole: Option<f64>,
    time_error_bound: f64,
) -> TimeReport {
    TimeReport {
        time,
        scheme: scheme.name(),
        steps,
        pole,
        spectral_bound: None,
        time_error_bound,
        correction_mm2: 0.0,
    }
}

/// The vertices that carry area (a vertex without area belongs to no
/// triangle: it has no neighbours in K either, so it is left out of the
/// system), their masses and initial values.
struct ActiveSystem {
    active: Vec<usize>,
    index: Vec<u32>,
    m: Vec<f64>,
    f0: Vec<f64>,
}

impl ActiveSystem {
    fn of(ops: &Operators, f: &[f64]) -> ActiveSystem {
        let active: Vec<usize> = (0..ops.n()).filter(|&v| ops.mass[v] > 0.0).collect();
        let mut index = vec![NO_VERTEX; ops.n()];
        for (k, &v) in active.iter().enumerate() {
            index[v] = k as u32;
        }
        ActiveSystem {
            m: active.iter().map(|&v| ops.mass[v]).collect(),
            f0: active.iter().map(|&v| f[v]).collect(),
            active,
            index,
        }
    }
}

/// The integrators that solve with a factorisation of M + tau K; one
/// symbolic analysis serves every refactorisation.
struct Factored<'a> {
    ops: &'a Operators,
    sys: &'a ActiveSystem,
    factor: Option<SpdFactor>,
    out: Diffused,
    /// `s` of the bias correction (the resolvent only; backward Euler
    /// cannot apply a function of the operator).
    correction: f64,
}

impl Factored<'_> {
    /// Factorises M + tau K, reusing the symbolic analysis.
    fn factorize(&mut self, tau: f64) -> Result<&SpdFactor, DiffusionError> {
        let a: LowerCsc = self
            .ops
            .shifted_matrix(tau, &self.sys.active, &self.sys.index);
        let t0 = std::time::Instant::now();
        match self.factor.as_mut() {
            Some(fac) => fac.refactor(&a)?,
            // Approximate minimum degree: on a 1000x1000 lattice it gives
            // 55 M non-zeros against 76 M for plain nested dissection.
            None => self.factor = Some(SpdFactor::new(&a, None)?),
        }
        self.out.factor_ms += t0.elapsed().as_secs_f64() * 1e3;
        self.out.factorizations += 1;
        let fac = self
            .factor
            .as_ref()
            .ok_or_else(|| DiffusionError("no factor".into()))?;
        self.out.factor_nnz = self.out.factor_nnz.max(fac.factor_nnz());
        Ok(fac)
    }

    /// `steps` steps of (M + dt K) f+ = M f per time.
    fn backward_euler(
        &mut self,
        times: &[f64],
        steps: usize,
        scheme: Scheme,
    ) -> Result<Vec<(Vec<f64>, TimeReport)>, DiffusionError> {
        let steps = steps.max(1);
        let mut results = Vec::with_capacity(times.len());
        for &t in times {
            let dt = t / steps as f64;
            let (m, f0) = (&self.sys.m, &self.sys.f0);
            let fac = self.factorize(dt)?;
            let t0 = std::time::Instant::now();
            let mut x = f0.clone();
            for _ in 0..steps {
                for (xi, mi) in x.iter_mut().zip(m) {
                    *xi *= mi;
                }
                fac.solve_in_place(&mut x, 1);
            }
            self.out.solve_ms += t0.elapsed().as_secs_f64() * 1e3;
            self.out.solves += steps;
            results.push((
                x,
                report(t, scheme, steps, Some(dt), euler_error_bound(steps)),
            ));
        }
        Ok(results)
    }

    /// The Chebyshev resolvent: one factorisation per group of times
    /// within `MAX_GROUP_RATIO`, the degree from `tolerance` or as given.
    fn resolvent(
        &mut self,
        times: &[f64],
        tolerance: f64,
        degree: Option<usize>,
        scheme: Scheme,
    ) -> Result<Vec<(Vec<f64>, TimeReport)>, DiffusionError> {
        let mut results: Vec<Option<(Vec<f64>, TimeReport)>> = vec![None; times.len()];
        for group in group_times(times, MAX_GROUP_RATIO) {
            let tmin = group
                .iter()
                .map(|&k| times[k])
                .fold(f64::INFINITY, f64::min);
            let tmax = group.iter().map(|&k| times[k]).fold(0.0, f64::max);
            let tau = (tmin * tmax).sqrt() / POLE_RATIO;
            let ratios: Vec<f64> = group.iter().map(|&k| times[k] / tau).collect();
            let q = self.correction / tau;
            let (deg, coeffs, bounds) = resolvent_coefficients(&ratios, q, tolerance, degree);
            let (m, f0) = (&self.sys.m, &self.sys.f0);
            let fac = self.factorize(tau)?;
            let t0 = std::time::Instant::now();
            let sums = chebyshev_apply(fac, m, f0, &coeffs);
            self.out.solve_ms += t0.elapsed().as_secs_f64() * 1e3;
            self.out.solves += deg;
            for ((&k, x), b) in group.iter().zip(sums).zip(bounds) {
                let mut r = report(times[k], scheme, deg, Some(tau), b);
                r.correction_mm2 = self.correction;
                results[k] = Some((x, r));
            }
        }
        results
            .into_iter()
            .map(|r| r.ok_or_else(|| DiffusionError("a time was not computed".into())))
            .collect()
    }
}

/// (degree, coefficients per time, error bound per time) of the resolvent
/// for times `ratios` (in units of the pole), at a given degree or the
/// least that meets `tolerance`.
fn resolvent_coefficients(
    ratios: &[f64],
    q: f64,
    tolerance: f64,
    degree: Option<usize>,
) -> (usize, Vec<Vec<f64>>, Vec<f64>) {
    match degree {
        Some(d) => {
            let d = d.max(2);
            let (c, b) = resolvent_at(ratios, q, d);
            (d, c, b)
        }
        None => choose_degree(ratios, q, tolerance),
    }
}

/// Times in one Chebyshev group span at most this ratio (a decade of cut-off
/// wavelength, 0.25 → 2.5 mm, is exactly 100 in time).
const MAX_GROUP_RATIO: f64 = 110.0;
/// The pole sits this factor below the geometric mean time of a group, so
/// that `t/τ` spans about [0.5, 50] for a group spanning 100: the range
/// where the interpolant converges fastest (see the module tests).
const POLE_RATIO: f64 = 5.0;

/// Groups time indices (ascending) so each group spans at most `ratio`.
fn group_times(times: &[f64], ratio: f64) -> Vec<Vec<usize>> {
    let mut idx: Vec<usize> = (0..times.len()).collect();
    idx.sort_by(|&a, &b| times[a].total_cmp(&times[b]));
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for k in idx {
        match groups.last_mut() {
            Some(g) if times[k] <= times[g[0]] * ratio => g.push(k),
            _ => groups.push(vec![k]),
        }
    }
    groups
}

/// `g(y) = exp(−r (u + q u²))`, `u = 1/y − 1`, the transmission of a mode
/// with resolvent eigenvalue `y`, for `r = t/τ` and the bias correction
/// `q = s/τ` (`u = τμ`, so this is `exp(−t(μ + sμ²))`).
fn transfer(r: f64, q: f64, y: f64) -> f64 {
    if y <= 0.0 {
        0.0
    } else {
        let u = 1.0 / y - 1.0;
        (-r * (u + q * u * u)).exp()
    }
}

#[cfg(test)]
/// Chebyshev coefficients (in `x = 2y − 1`) of the degree-`d` interpolant
/// of `g` (uncorrected) at the Lobatto points.
pub(crate) fn chebyshev_coefficients(r: f64, d: usize) -> Vec<f64> {
    lobatto_coefficients(|x| transfer(r, 0.0, 0.5 * (x + 1.0)), d)
}

/// Chebyshev coefficients on `[−1, 1]` of the degree-`d` interpolant of `g`
/// at the Lobatto points `cos(πk/d)`: exact at both ends.
pub(crate) fn lobatto_coefficients(g: impl Fn(f64) -> f64, d: usize) -> Vec<f64> {
    let d = d.max(1);
    let n = d as f64;
    // cos(π m/d) for m = 0..2d: every cos(π jk/d) is one of them.
    let table: Vec<f64> = (0..2 * d).map(|m| (PI * m as f64 / n).cos()).collect();
    let vals: Vec<f64> = (0..=d).map(|k| g(table[k])).collect();
    (0..=d)
        .map(|j| {
            let mut s = 0.0;
            for (k, &v) in vals.iter().enumerate() {
                let w = if k == 0 || k == d { 0.5 } else { 1.0 };
                s += w * v * table[(j * k) % (2 * d)];
            }
            let c = 2.0 * s / n;
            if j == 0 || j == d {
                0.5 * c
            } else {
                c
            }
        })
        .collect()
}

/// Evaluates `Σ c_j T_j(x)` by Clenshaw.
fn chebyshev_eval(c: &[f64], x: f64) -> f64 {
    let (mut b1, mut b2) = (0.0, 0.0);
    for &cj in c.iter().skip(1).rev() {
        let b0 = 2.0 * x * b1 - b2 + cj;
        b2 = b1;
        b1 = b0;
    }
    x * b1 - b2 + c[0]
}

#[cfg(test)]
/// `max_y |p(y) − g(y)|` over a dense grid clustered at both ends.
pub(crate) fn uniform_error(r: f64, c: &[f64]) -> f64 {
    dense_error(c, |x| transfer(r, 0.0, 0.5 * (x + 1.0)))
}

/// `max_x |p(x) − g(x)|` over `[−1, 1]` on `max(4000, 16 d)` points
/// clustered like the Chebyshev points at both ends (16 per extremum of a
/// degree-`d` error curve).
pub(crate) fn dense_error(c: &[f64], g: impl Fn(f64) -> f64) -> f64 {
    let n = (16 * c.len()).max(4000);
    (0..=n)
        .map(|k| {
            let x = -(PI * k as f64 / n as f64).cos();
            (chebyshev_eval(c, x) - g(x)).abs()
        })
        .fold(0.0, f64::max)
}

/// The resolvent's coefficients of every time ratio at degree `d`, for the
/// bias correction `q` (in units of the pole), and their errors.
fn resolvent_at(ratios: &[f64], q: f64, d: usize) -> (Vec<Vec<f64>>, Vec<f64>) {
    let g = |r: f64| move |x: f64| transfer(r, q, 0.5 * (x + 1.0));
    let c: Vec<Vec<f64>> = ratios
        .iter()
        .map(|&r| lobatto_coefficients(g(r), d))
        .collect();
    let b = ratios
        .iter()
        .zip(&c)
        .map(|(&r, c)| dense_error(c, g(r)))
        .collect();
    (c, b)
}

fn choose_degree(ratios: &[f64], q: f64, tolerance: f64) -> (usize, Vec<Vec<f64>>, Vec<f64>) {
    let mut last = None;
    for d in (4..=256).step_by(2) {
        let (c, b) = resolvent_at(ratios, q, d);
        let worst = b.iter().cloned().fold(0.0, f64::max);
        if worst <= tolerance {
            return (d, c, b);
        }
        last = Some((d, c, b));
    }
    last.unwrap_or_default()
}

/// Max over x ≥ 0 of `|(1 + x/n)⁻ⁿ − e⁻ˣ|`.
fn euler_error_bound(n: usize) -> f64 {
    let n = n as f64;
    (0..=20000)
        .map(|k| {
            let x = k as f64 * 1e-3;
            ((1.0 + x / n).powf(-n) - (-x).exp()).abs()
        })
        .fold(0.0, f64::max)
}

/// `Σ_j c_j T_j(2B − I) f` for every coefficient set, `B = (M + τK)⁻¹ M`.
fn chebyshev_apply(fac: &SpdFactor, m: &[f64], f: &[f64], coeffs: &[Vec<f64>]) -> Vec<Vec<f64>> {
    let n = f.len();
    let d = coeffs.iter().map(|c| c.len()).max().unwrap_or(1) - 1;
    let mut sums: Vec<Vec<f64>> = coeffs
        .iter()
        .map(|c| f.iter().map(|x| c[0] * x).collect())
        .collect();
    // w_prev = T_0 f, w = T_1 f.
    let mut w_prev = f.to_vec();
    let mut w = vec![0.0; n];
    let mut z = vec![0.0; n];
    let apply_t = |x: &[f64], z: &mut Vec<f64>| {
        // z = (2B − I) x
        for k in 0..n {
            z[k] = m[k] * x[k];
        }
        fac.solve_in_place(z, 1);
        for k in 0..n {
            z[k] = 2.0 * z[k] - x[k];
        }
    };
    if d >= 1 {
        apply_t(&w_prev, &mut w);
        for (s, c) in sums.iter_mut().zip(coeffs) {
            if c.len() > 1 {
                s.iter_mut().zip(&w).for_each(|(a, b)| *a += c[1] * b);
            }
        }
    }
    for j in 2..=d {
        apply_t(&w, &mut z);
        // w_next = 2 T w − w_prev, stored into w_prev.
        for k in 0..n {
            w_prev[k] = 2.0 * z[k] - w_prev[k];
        }
        std::mem::swap(&mut w, &mut w_prev);
        for (s, c) in sums.iter_mut().zip(coeffs) {
            if c.len() > j {
                s.iter_mut().zip(&w).for_each(|(a, b)| *a += c[j] * b);
            }
        }
    }
    sums
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_constant_is_exact() {
        // ln 2 / (4π²) = 0.017557...; the paper rounds it to 0.0176.
        assert!((time_for_cutoff(1.0) - 0.017_557_6).abs() < 1e-7);
        // The Gaussian transmits 50 % at the cut-off and exp(-μt) reproduces
        // it for μ = (2π/λ)².
        assert!((gaussian_transmission(0.8, 0.8) - 0.5).abs() < 1e-15);
        for &(lc, l) in &[(0.8, 0.4), (2.5, 5.0), (0.25, 1.0)] {
            let mu = (2.0 * PI / l).powi(2);
            let t = time_for_cutoff(lc);
            assert!(((-mu * t).exp() - gaussian_transmission(lc, l)).abs() < 1e-14);
        }
    }

    #[test]
    fn chebyshev_interpolant_is_exact_at_both_ends_and_converges() {
        for &r in &[0.5, 5.0, 50.0] {
            let c = chebyshev_coefficients(r, 32);
            assert!((chebyshev_eval(&c, 1.0) - 1.0).abs() < 1e-13);
            assert!(chebyshev_eval(&c, -1.0).abs() < 1e-13);
            assert!(uniform_error(r, &c) < 1e-4, "r = {r}");
        }
        let (d, _, b) = choose_degree(&[0.5, 5.0, 50.0], 0.0, 1e-5);
        assert!(d <= 40 && b.iter().all(|&e| e <= 1e-5), "degree {d}");
    }

    #[test]
    fn degrees_and_steps_above_their_bounds_are_refused() {
        let cheb = |d| Scheme::Chebyshev {
            tolerance: 1e-4,
            degree: Some(d),
        };
        assert!(cheb(MAX_CHEBYSHEV_DEGREE).check().is_ok());
        let e = cheb(100_000).check().unwrap_err();
        assert!(e.contains("100000") && e.contains("1000"), "{e}");
        let euler = |steps| Scheme::BackwardEuler { steps };
        assert!(euler(MAX_BACKWARD_EULER_STEPS).check().is_ok());
        let e = euler(MAX_BACKWARD_EULER_STEPS + 1).check().unwrap_err();
        assert!(e.contains("10001") && e.contains("10000"), "{e}");
        assert!(Scheme::default().check().is_ok());
        // The bound the doc comment promises at the largest step count.
        assert!(euler_error_bound(MAX_BACKWARD_EULER_STEPS) < 3e-5);
    }

    #[test]
    fn groups_respect_the_ratio() {
        let g = group_times(&[1.0, 500.0, 2.0, 90.0, 300.0], 100.0);
        assert_eq!(g, vec![vec![0, 2, 3], vec![4, 1]]);
    }
}

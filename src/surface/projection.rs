//! Point inversion on a B-spline surface and the parameter correction built
//! on it.
//!
//! [`project_point`] is the closest point of a surface to a point, from a
//! start parameter, with the surface's unit normal there and the signed
//! distance along it: safeguarded Newton iteration on the orthogonality
//! conditions (P&T §6.1). Any reference given as a B-spline (the fit's own,
//! a CAD surface) finds its feet with it.
//!
//! Parameter correction ([`correct_parameters`]): every measured point is
//! projected onto the surface and the surface is refitted at the projected
//! parameters. Each pass can only lower the orthogonal RMS (the refit
//! minimises the sum of squares at the old foot parameters, whose value
//! there is the old orthogonal sum; the projection then only shortens each
//! distance), so the loop stops on a small relative change or the pass
//! limit.

use super::bspline::{BSplineSurface, KnotVector, SurfaceDerivs};
use super::normal_equations;
use super::types::{Fit, FitError, FootPoint, NormalEquations, SurfaceKind};
use crate::util::vec3::{cross, dot, norm, normalise, sub};
use rayon::prelude::*;
use std::time::Instant;

/// Projects every point, starting from the given parameters.
pub(crate) fn project_all(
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
///
/// The foot carries its parameters, the point, the unit normal
/// `S_u × S_v / |S_u × S_v|` there (NaN where the tangents are parallel)
/// and the signed distance `(r − S) · n`. The start decides which local
/// minimum is found: it should be near the answer (a lattice parameter, the
/// last foot).
pub fn project_point(surface: &BSplineSurface, r: [f64; 3], u0: f64, v0: f64) -> FootPoint {
    let mut at = Iterate::at(surface, r, u0.clamp(0.0, 1.0), v0.clamp(0.0, 1.0));
    for _ in 0..30 {
        let Some((du, dv)) = newton_step(&at.d, at.e) else {
            break;
        };
        if step_mm(&at.d, du, dv) < LAST_STEP_MM {
            at.last_step(surface, r, du, dv);
            break;
        }
        if !at.line_search(surface, r, du, dv) {
            break;
        }
    }
    let d = at.d;
    let normal = normalise(cross(d.su, d.sv)).unwrap_or([f64::NAN; 3]);
    let residual = dot(sub(r, d.s), normal);
    FootPoint {
        u: at.u,
        v: at.v,
        point: d.s,
        normal,
        residual,
    }
}

/// A Newton step shorter than this (mm) is the last one: 1 nm.
///
/// Newton converges quadratically: after a step s the foot is within
/// about s²/R of the exact one (R the radius of curvature), below 1e-13 mm
/// here for R ≥ 10 mm, where until issue 27 the iteration went on until a
/// step taken was below 1e-9 mm. That cost one more evaluation of the
/// surface and, more often than not, a few line-search halvings, which
/// round-off in the distance comparison decides at that size: a
/// parameter-correction pass, whose starts are the last feet a few µm
/// away, needed 5.8 evaluations a point on the 60 × 35 knee.
const LAST_STEP_MM: f64 = 1e-6;

/// The length on the surface of the parameter step `(du, dv)`, to first
/// order.
fn step_mm(d: &SurfaceDerivs, du: f64, dv: f64) -> f64 {
    norm([
        du * d.su[0] + dv * d.sv[0],
        du * d.su[1] + dv * d.sv[1],
        du * d.su[2] + dv * d.sv[2],
    ])
}

/// Where the inversion stands: the parameters, the surface's derivatives
/// there, the offset `S − r` and its squared length.
struct Iterate {
    u: f64,
    v: f64,
    d: SurfaceDerivs,
    e: [f64; 3],
    dist2: f64,
}

impl Iterate {
    fn at(surface: &BSplineSurface, r: [f64; 3], u: f64, v: f64) -> Iterate {
        let d = surface.eval_derivs(u, v);
        let e = sub(d.s, r);
        Iterate {
            u,
            v,
            d,
            e,
            dist2: dot(e, e),
        }
    }

    /// Takes the last step `(du, dv)` ([`LAST_STEP_MM`]) unless the
    /// distance grows, which at that size only round-off makes it do.
    fn last_step(&mut self, surface: &BSplineSurface, r: [f64; 3], du: f64, dv: f64) {
        let (un, vn) = ((self.u + du).clamp(0.0, 1.0), (self.v + dv).clamp(0.0, 1.0));
        let next = Iterate::at(surface, r, un, vn);
        if next.dist2 <= self.dist2 {
            *self = next;
        }
    }

    /// Takes the step `(du, dv)`, halved up to 20 times until the distance
    /// does not grow; false when none was taken, or the one taken moved or
    /// gained nothing (the iterate still moves).
    fn line_search(
        &mut self,
        surface: &BSplineSurface,
        r: [f64; 3],
        mut du: f64,
        mut dv: f64,
    ) -> bool {
        for _ in 0..20 {
            let (un, vn) = ((self.u + du).clamp(0.0, 1.0), (self.v + dv).clamp(0.0, 1.0));
            let next = Iterate::at(surface, r, un, vn);
            if next.dist2 <= self.dist2 {
                let moved = (un - self.u).abs() + (vn - self.v).abs();
                let improved = self.dist2 - next.dist2;
                *self = next;
                return !(moved < 1e-15 || improved <= 1e-30);
            }
            du *= 0.5;
            dv *= 0.5;
        }
        false
    }
}

/// The Newton step on the orthogonality conditions `S_u · e = S_v · e = 0`
/// where its model has a minimum, otherwise the Gauss–Newton step (first
/// fundamental form only, always a descent direction); `None` where the
/// tangents are parallel.
fn newton_step(d: &SurfaceDerivs, e: [f64; 3]) -> Option<(f64, f64)> {
    let f = dot(d.su, e);
    let g = dot(d.sv, e);
    let j11 = dot(d.su, d.su) + dot(e, d.suu);
    let j12 = dot(d.su, d.sv) + dot(e, d.suv);
    let j22 = dot(d.sv, d.sv) + dot(e, d.svv);
    let det = j11 * j22 - j12 * j12;
    if det > 0.0 && j11 > 0.0 {
        return Some((-(j22 * f - j12 * g) / det, -(j11 * g - j12 * f) / det));
    }
    let g11 = dot(d.su, d.su);
    let g12 = dot(d.su, d.sv);
    let g22 = dot(d.sv, d.sv);
    let gdet = g11 * g22 - g12 * g12;
    (gdet > 0.0).then(|| (-(g22 * f - g12 * g) / gdet, -(g11 * g - g12 * f) / gdet))
}

/// A least-squares surface solved at the lattice parameters, before its
/// feet are known: where parameter correction starts.
pub(crate) struct Uncorrected {
    pub surface: BSplineSurface,
    /// The normal equations it was solved from (`None`: the separable fit
    /// of a complete lattice).
    pub(crate) normal_equations: Option<NormalEquations>,
    /// One `(u, v)` per point: where its projection starts.
    pub params: Vec<(f64, f64)>,
    /// Wall time of the solve (ms).
    pub(crate) lsq_ms: f64,
}

/// The fit of `points` from `first`: its feet, then up to `passes`
/// corrections (refit at the feet, project again), stopped when a pass
/// lowers the RMS by at most `tolerance` × the uncorrected RMS or raises
/// it (round-off at convergence: that pass is not taken).
pub(crate) fn correct_parameters(
    first: Uncorrected,
    points: &[[f64; 3]],
    passes: usize,
    tolerance: f64,
) -> Result<Fit, FitError> {
    let t0 = Instant::now();
    let feet = project_all(&first.surface, points, &first.params);
    let projection_ms = ms_since(t0);
    let rms = rms_of(&feet);
    check_finite(&feet)?;
    let (ku, kv) = (first.surface.knots_u.clone(), first.surface.knots_v.clone());
    let mut fit = Fit {
        kind: SurfaceKind::BSpline,
        surface: Some(first.surface),
        feet,
        rms_history: vec![rms],
        rms,
        max_abs: 0.0,
        iterations: 0,
        converged: passes == 0,
        lsq_ms: first.lsq_ms,
        projection_ms,
        normal_equations: first.normal_equations,
    };
    for _ in 0..passes {
        if correct_once(&mut fit, points, (&ku, &kv), tolerance)? {
            fit.converged = true;
            break;
        }
    }
    fit.max_abs = fit
        .feet
        .iter()
        .map(|f| f.residual.abs())
        .fold(0.0, f64::max);
    Ok(fit)
}

/// One correction pass: refit at the feet, project again, and keep the
/// result unless the RMS rose. True when the loop is done: the RMS rose,
/// barely fell or is zero.
fn correct_once(
    fit: &mut Fit,
    points: &[[f64; 3]],
    (ku, kv): (&KnotVector, &KnotVector),
    tolerance: f64,
) -> Result<bool, FitError> {
    let params = fit.feet.iter().map(|f| (f.u, f.v)).collect();
    let t0 = Instant::now();
    let (candidate, equations) = normal_equations::solve(points, params, ku, kv)?;
    fit.lsq_ms += ms_since(t0);
    let t0 = Instant::now();
    let feet = project_all(&candidate, points, &equations.params);
    fit.projection_ms += ms_since(t0);
    check_finite(&feet)?;
    let rms = rms_of(&feet);
    fit.iterations += 1;
    // Guard against round-off making a converged pass look like a rise.
    if rms > fit.rms {
        return Ok(true);
    }
    let drop = fit.rms - rms;
    fit.surface = Some(candidate);
    fit.normal_equations = Some(equations);
    fit.feet = feet;
    fit.rms = rms;
    fit.rms_history.push(rms);
    Ok(drop <= tolerance * fit.rms_history[0].max(f64::MIN_POSITIVE) || rms == 0.0)
}

fn ms_since(t0: Instant) -> f64 {
    t0.elapsed().as_secs_f64() * 1e3
}

/// The orthogonal RMS of the feet's residuals.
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::util::vec3::{add, scale};

    /// A bicubic saddle over 10 × 8 mm, curved both ways (radii of
    /// curvature above 10 mm), control points on a uniform grid.
    fn saddle() -> BSplineSurface {
        let (ncu, ncv) = (6, 5);
        let mut control = Vec::new();
        for a in 0..ncu {
            for b in 0..ncv {
                let (x, y) = (10.0 * a as f64 / 5.0, 8.0 * b as f64 / 4.0);
                control.push([x, y, 0.02 * (x - 5.0).powi(2) - 0.03 * (y - 4.0).powi(2)]);
            }
        }
        BSplineSurface::new(
            KnotVector::uniform(3, ncu),
            KnotVector::uniform(3, ncv),
            control,
        )
    }

    #[test]
    fn a_point_off_the_surface_projects_back_to_its_foot_along_the_normal() {
        let s = saddle();
        for (u, v, h) in [(0.3, 0.6, 0.25), (0.7, 0.2, -0.4), (0.5, 0.5, 0.0)] {
            let foot = s.eval(u, v);
            let n = s.normal(u, v).unwrap();
            let r = add(foot, scale(n, h));
            // From a start a tenth of the square away.
            let f = project_point(&s, r, u + 0.1, v - 0.1);
            // The distance is stationary at the foot: to round-off, while
            // the foot itself is found to a few nm (the last step is below
            // 1e-9 mm).
            assert!((f.residual - h).abs() < 1e-12, "{f:?}");
            assert!((f.u - u).abs() < 1e-8 && (f.v - v).abs() < 1e-8, "{f:?}");
            assert!(norm(sub(f.point, foot)) < 1e-7, "{f:?}");
            assert!(norm(sub(f.normal, n)) < 1e-8, "{f:?}");
        }
    }

    #[test]
    fn a_start_a_few_micrometres_off_finds_the_foot_to_a_picometre() {
        // As in a parameter-correction pass: the last foot on a surface
        // that moved by micrometres. The iteration ends with a step below
        // 1 nm, so the foot is within about (1e-6)²/R mm of the exact one
        // and the distance, stationary there, is exact to round-off.
        let s = saddle();
        for (u, v, h) in [(0.3, 0.6, 0.003), (0.7, 0.2, -0.004), (0.45, 0.55, 0.0)] {
            let foot = s.eval(u, v);
            let r = add(foot, scale(s.normal(u, v).unwrap(), h));
            let f = project_point(&s, r, u + 4e-7, v - 3e-7);
            assert!(norm(sub(f.point, foot)) < 1e-9, "{f:?}");
            assert!((f.residual - h).abs() < 1e-15, "{f:?}");
        }
    }

    #[test]
    fn a_point_beyond_the_edge_stops_on_the_edge() {
        // Clamped to the parameter square: the foot of a point past u = 1 is
        // on the boundary curve u = 1, not beyond it.
        let s = saddle();
        let r = add(s.eval(1.0, 0.4), [3.0, 0.0, 0.0]);
        let f = project_point(&s, r, 0.8, 0.4);
        assert_eq!(f.u, 1.0);
        assert!((f.v - 0.4).abs() < 1e-3, "{f:?}");
    }
}

//! The least-squares plane as the reference surface: ISO's F-operator for a
//! nominally flat patch, and what `control_points = "auto"` falls back to
//! on a patch too short for any curved fit to tell form from waviness.
//!
//! The plane is the total (orthogonal) least-squares plane, the association
//! of ISO 12781's LS reference plane: through the centroid, normal to the
//! eigenvector of the smallest eigenvalue of the points' scatter matrix. A
//! bilinear B-spline of 2 × 2 control points is not a plane (its twist
//! term `uv` takes the part of a diagonal sinusoid that correlates with
//! `xy`), so the plane is written as a degree-(1, 1) surface whose four
//! control points form a parallelogram: an affine map of the unit square
//! onto the plane, which every consumer of a [`Fit`] can evaluate.
//!
//! The foot points are exact orthogonal projections, so no parameter
//! correction is needed: the residual of a point is its signed distance.

use super::bspline::{BSplineSurface, KnotVector};
use super::types::{check_spans_a_surface, Fit, FitError, FootPoint, SurfaceKind};
use crate::scan::Scan;
use crate::util::vec3::{add, cross, dot, norm, normalise, scale, sub};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// Fits the least-squares plane to the measured nodes of `scan`.
pub(crate) fn fit_plane(scan: &Scan) -> Result<Fit, FitError> {
    let t0 = std::time::Instant::now();
    check_spans_a_surface(&scan.iter_measured().collect::<Vec<_>>())?;
    let points: Vec<[f64; 3]> = scan.iter_measured().map(|(_, _, p)| p).collect();
    let centre = centroid(&points).ok_or_else(|| no_plane("no point is measured"))?;
    let normal = smallest_axis(&points, centre)?;
    let (e1, e2, normal) = in_plane_axes(scan, normal)?;
    let coords: Vec<(f64, f64)> = points
        .iter()
        .map(|&p| (dot(sub(p, centre), e1), dot(sub(p, centre), e2)))
        .collect();
    let (a0, a1) = range(coords.iter().map(|c| c.0));
    let (b0, b1) = range(coords.iter().map(|c| c.1));
    if !(a1 > a0 && b1 > b0) {
        return Err(no_plane("the points lie on a line"));
    }
    let at = |a: f64, b: f64| add(centre, add(scale(e1, a), scale(e2, b)));
    let control = vec![at(a0, b0), at(a0, b1), at(a1, b0), at(a1, b1)];
    let line = || KnotVector::new(1, vec![0.0, 0.0, 1.0, 1.0]);
    let surface = BSplineSurface::new(line(), line(), control);
    let feet: Vec<FootPoint> = points
        .iter()
        .zip(&coords)
        .map(|(&p, &(a, b))| FootPoint {
            u: (a - a0) / (a1 - a0),
            v: (b - b0) / (b1 - b0),
            point: at(a, b),
            normal,
            residual: dot(sub(p, centre), normal),
        })
        .collect();
    let rms =
        (feet.iter().map(|f| f.residual * f.residual).sum::<f64>() / feet.len() as f64).sqrt();
    let max_abs = feet.iter().map(|f| f.residual.abs()).fold(0.0, f64::max);
    if !rms.is_finite() {
        return Err(FitError::NonFinite("a plane residual is not finite".into()));
    }
    Ok(Fit {
        kind: SurfaceKind::Plane,
        surface: Some(surface),
        feet,
        rms_history: vec![rms],
        rms,
        max_abs,
        iterations: 0,
        converged: true,
        lsq_ms: t0.elapsed().as_secs_f64() * 1e3,
        projection_ms: 0.0,
        normal_equations: None,
    })
}

fn no_plane(why: &str) -> FitError {
    FitError::Degenerate(format!("no least-squares plane: {why}"))
}

fn centroid(points: &[[f64; 3]]) -> Option<[f64; 3]> {
    let n = points.len() as f64;
    (!points.is_empty()).then(|| {
        let s = points.iter().fold([0.0; 3], |a, &p| add(a, p));
        scale(s, 1.0 / n)
    })
}

/// The unit eigenvector of the smallest eigenvalue of the scatter matrix
/// about `centre`.
fn smallest_axis(points: &[[f64; 3]], centre: [f64; 3]) -> Result<[f64; 3], FitError> {
    let mut m = Matrix3::<f64>::zeros();
    for &p in points {
        let d = Vector3::from(sub(p, centre));
        m += d * d.transpose();
    }
    let eigen = SymmetricEigen::new(m);
    let k = eigen.eigenvalues.imin();
    let axis = eigen.eigenvectors.column(k);
    normalise([axis[0], axis[1], axis[2]]).ok_or_else(|| no_plane("the scatter matrix has no axis"))
}

/// (e1, e2, n): two in-plane axes and the normal.
type Frame = ([f64; 3], [f64; 3], [f64; 3]);

/// In-plane axes e1 along the lattice's i direction and e2 completing a
/// right-handed frame, with the normal oriented as the B-spline fit's
/// (`S_u × S_v`, u along i and v along j), so residual signs agree.
fn in_plane_axes(scan: &Scan, normal: [f64; 3]) -> Result<Frame, FitError> {
    let (di, dj) = lattice_steps(scan);
    let n = match dot(cross(di, dj), normal) < 0.0 {
        true => scale(normal, -1.0),
        false => normal,
    };
    let along = |d: [f64; 3]| normalise(sub(d, scale(n, dot(d, n))));
    let e1 = along(di)
        .or_else(|| along(cross(dj, n)))
        .ok_or_else(|| no_plane("the lattice has no direction in the plane"))?;
    Ok((e1, cross(n, e1), n))
}

/// Sums of the steps between measured neighbours along i and along j.
fn lattice_steps(scan: &Scan) -> ([f64; 3], [f64; 3]) {
    let (mut di, mut dj) = ([0.0; 3], [0.0; 3]);
    for (i, j, p) in scan.iter_measured() {
        if let Some(q) = (i + 1 < scan.nu).then(|| scan.get(i + 1, j)).flatten() {
            di = add(di, sub(q, p));
        }
        if let Some(q) = (j + 1 < scan.nv).then(|| scan.get(i, j + 1)).flatten() {
            dj = add(dj, sub(q, p));
        }
    }
    if norm(dj) == 0.0 {
        dj = cross([0.0, 0.0, 1.0], di);
    }
    (di, dj)
}

fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
        (lo.min(x), hi.max(x))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tilted plane lattice with heights `extra` along its normal.
    fn tilted(extra: impl Fn(usize, usize) -> f64) -> (Scan, [f64; 3]) {
        let n = normalise([0.1, -0.2, 1.0]).unwrap();
        let e1 = normalise([1.0, 0.0, -0.1]).unwrap();
        let e2 = cross(n, e1);
        let mut s = Scan::new(20, 10);
        for i in 0..20 {
            for j in 0..10 {
                let p = add(
                    [1.0, 2.0, 3.0],
                    add(scale(e1, 0.1 * i as f64), scale(e2, 0.1 * j as f64)),
                );
                s.set(i, j, add(p, scale(n, extra(i, j))));
            }
        }
        (s, n)
    }

    #[test]
    fn the_plane_is_reproduced_and_a_zero_mean_field_normal_to_it_is_the_residual() {
        // ±e in a checkerboard on 20 × 10 nodes sums to zero along every
        // lattice line, so it has zero mean and no correlation with either
        // in-plane coordinate: its scatter adds e² along n only, the plane
        // is the lattice's own and each residual is its height, to
        // round-off (1e-12 mm on coordinates of a few mm).
        let e = 1e-3;
        let sign = |i: usize, j: usize| if (i + j).is_multiple_of(2) { 1.0 } else { -1.0 };
        let (scan, n) = tilted(|i, j| e * sign(i, j));
        let fit = fit_plane(&scan).unwrap();
        for (f, (i, j, _)) in fit.feet.iter().zip(scan.iter_measured()) {
            assert!(
                (f.residual - e * sign(i, j)).abs() < 1e-12,
                "{}",
                f.residual
            );
            assert!((dot(f.normal, n) - 1.0).abs() < 1e-12);
            let on = fit.surface.as_ref().unwrap().eval(f.u, f.v);
            assert!(norm(sub(on, f.point)) < 1e-12);
        }
    }

    #[test]
    fn a_line_of_points_is_refused_with_a_reason() {
        let mut s = Scan::new(5, 1);
        for i in 0..5 {
            s.set(i, 0, [i as f64, 0.0, 0.0]);
        }
        let e = fit_plane(&s).unwrap_err().to_string();
        assert!(e.contains("collinear"), "{e}");
    }
}

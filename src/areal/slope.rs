//! Sdq and Sdr from the mesh: the gradient of the piecewise-linear height
//! field on each triangle of the reference surface.
//!
//! On a triangle with edges `e₁ = p₁ − p₀`, `e₂ = p₂ − p₀` and height
//! differences `a = z₁ − z₀`, `b = z₂ − z₀`, the gradient in the triangle's
//! plane has `|∇z|² = (a² G₂₂ − 2ab G₁₂ + b² G₁₁) / det G` with the Gram
//! matrix `Gᵢⱼ = eᵢ · eⱼ`: intrinsic, so a tilted or moved part gives the
//! same numbers. Sums are weighted by the triangles' areas on the reference
//! surface (`√det G / 2`), the surface the heights are measured along:
//! `Sdq = √(Σ A |∇z|² / Σ A)` and
//! `Sdr = Σ A (√(1 + |∇z|²) − 1) / Σ A` (as a fraction; ×100 for %), ISO
//! 25178-2's developed area over the definition area with the reference
//! surface in the place of the plane. A triangle counts when its three
//! vertices are evaluated.

use crate::util::vec3::{dot, sub};

/// The triangles the slopes are taken on: vertex positions (mm) and the
/// vertex indices of each triangle.
#[derive(Clone, Copy, Debug)]
pub struct Facets<'a> {
    pub positions: &'a [[f64; 3]],
    pub triangles: &'a [[u32; 3]],
}

impl Facets<'_> {
    /// No triangles: the slope parameters come out 0.
    pub const NONE: Facets<'static> = Facets {
        positions: &[],
        triangles: &[],
    };
}

/// `Sdq` (dimensionless) and `Sdr` (a fraction).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Slopes {
    pub(crate) sdq: f64,
    pub sdr: f64,
}

/// The slopes of `heights` over the triangles whose vertices all satisfy
/// `select`; both 0 when there is none (no gradient to average).
pub fn slopes(heights: &[f64], facets: &Facets, select: impl Fn(usize) -> bool) -> Slopes {
    let (mut area, mut squared, mut developed) = (0.0, 0.0, 0.0);
    for t in facets.triangles {
        let [i, j, k] = t.map(|v| v as usize);
        if !(select(i) && select(j) && select(k)) {
            continue;
        }
        let Some((a, g2)) = gradient(facets.positions, [i, j, k], heights) else {
            continue;
        };
        area += a;
        squared += a * g2;
        // √(1 + g²) − 1 without the cancellation of two nearly equal terms.
        developed += a * g2 / ((1.0 + g2).sqrt() + 1.0);
    }
    if !(area > 0.0) {
        return Slopes::default();
    }
    Slopes {
        sdq: (squared / area).sqrt(),
        sdr: developed / area,
    }
}

/// Area and squared gradient of the linear interpolant on one triangle;
/// `None` for a degenerate one (the mesh's own rule: twice the area at most
/// 1e-12 of the longer edge squared).
fn gradient(p: &[[f64; 3]], t: [usize; 3], z: &[f64]) -> Option<(f64, f64)> {
    let e1 = sub(p[t[1]], p[t[0]]);
    let e2 = sub(p[t[2]], p[t[0]]);
    let (g11, g12, g22) = (dot(e1, e1), dot(e1, e2), dot(e2, e2));
    let det = g11 * g22 - g12 * g12;
    let area2 = det.max(0.0).sqrt();
    if !(area2 > 1e-12 * g11.max(g22)) {
        return None;
    }
    let (a, b) = (z[t[1]] - z[t[0]], z[t[2]] - z[t[0]]);
    let g2 = (a * a * g22 - 2.0 * a * b * g12 + b * b * g11) / det;
    Some((0.5 * area2, g2.max(0.0)))
}

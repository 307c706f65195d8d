//! The I++ plan of a lattice on a CAD face (`freeformd plan`): nominal
//! points and outward normals, `i,j,x,y,z,nx,ny,nz`, rows in serpentine
//! order (the order the I++ client measures them in).
//!
//! The lattice is laid out on the tangent plane at the face's centre (the
//! foot of its edge loops' centroid; of its vertices' for an STL), `nu`
//! nodes along the surface's u direction there (S_u; an STL's direction
//! nearest x) and `nv` along `N × S_u`, `spacing` apart and centred, then
//! each node is taken to its closest point on the face. A node whose
//! closest point lies off the face is refused: the lattice does not fit.

use super::{CadError, Face, Geometry};
use crate::util::vec3::{cross, dot, normalise as unit, sub};
use std::fmt::Write;

/// The plan CSV of an `nu × nv` lattice `spacing` mm apart on `face`.
pub fn plan_csv(face: &Face, nu: usize, nv: usize, spacing: f64) -> Result<String, CadError> {
    if nu < 2 || nv < 2 || !(spacing > 0.0 && spacing.is_finite()) {
        return Err(CadError::new(
            "a plan needs at least 2 x 2 nodes and a positive spacing",
        ));
    }
    let (centre, t1, t2) = frame(face)?;
    let mut s = String::from("i,j,x,y,z,nx,ny,nz\n");
    let mut off = 0usize;
    let mut start = None;
    for i in 0..nu {
        for jj in 0..nv {
            let j = if i % 2 == 0 { jj } else { nv - 1 - jj };
            let (a, b) = (
                (i as f64 - (nu - 1) as f64 / 2.0) * spacing,
                (j as f64 - (nv - 1) as f64 / 2.0) * spacing,
            );
            let p = [0, 1, 2].map(|k| centre[k] + a * t1[k] + b * t2[k]);
            let f = face.foot(p, start).ok_or_else(|| singular(face))?;
            start = Some((f.u, f.v));
            if f.outside_mm > spacing {
                off += 1;
            }
            let (q, n) = (f.point, f.normal);
            let _ = writeln!(
                s,
                "{i},{j},{},{},{},{},{},{}",
                q[0], q[1], q[2], n[0], n[1], n[2]
            );
        }
    }
    if off > 0 {
        return Err(CadError::new(format!(
            "{off} of the {} nodes of a {nu} x {nv} lattice {spacing} mm apart lie off face {} \
             (more than one spacing outside its edges): the lattice does not fit the face",
            nu * nv,
            face.number
        )));
    }
    Ok(s)
}

/// A point and two directions.
type Centre = ([f64; 3], [f64; 3], [f64; 3]);

/// The face's centre foot and the lattice directions there.
fn frame(face: &Face) -> Result<Centre, CadError> {
    let c = match &face.geometry {
        Geometry::Mesh(m) => m.centroid(),
        Geometry::Surface(_) => face
            .trim
            .as_ref()
            .and_then(|t| t.centroid())
            .ok_or_else(|| {
                CadError::new(format!(
                    "face {} has no edge loop to centre a plan on",
                    face.number
                ))
            })?,
    };
    let f = face.foot(c, None).ok_or_else(|| singular(face))?;
    let su = match &face.geometry {
        Geometry::Surface(s) => s.derivs(f.u, f.v).su,
        Geometry::Mesh(_) => [1.0, 0.0, 0.0],
    };
    let n = f.normal;
    let along = |d: [f64; 3]| {
        let k = dot(d, n);
        unit(sub(d, [k * n[0], k * n[1], k * n[2]]))
    };
    let t1 = along(su)
        .or_else(|| along([1.0, 0.0, 0.0]))
        .or_else(|| along([0.0, 1.0, 0.0]))
        .ok_or_else(|| singular(face))?;
    Ok((f.point, t1, cross(n, t1)))
}

fn singular(face: &Face) -> CadError {
    CadError::new(format!(
        "face {} is singular at the plan's centre",
        face.number
    ))
}

//! A CAD face as the reference of a scan: which face, the foot of every
//! measured point on it, the rigid alignment onto it, and which points lie
//! off the face.
//!
//! - **The face**: the one asked for, or the nearest: the usable face with
//!   the smallest median distance from the scan's points (over at most
//!   [`NEAREST_SAMPLE`] of them, evenly strided in scan order), a point's
//!   distance to a face being that to its foot, combined with the foot's
//!   distance outside the face's edges.
//! - **The feet**: the closest point on the untrimmed surface, Newton
//!   started from the lattice neighbour's foot (each lattice row from a
//!   sample-grid search), rows in parallel. The residual is `(p − q)·N`,
//!   the signed distance along the face's normal at the foot.
//! - **The alignment** (`align = "rigid"`): `surface::nominal`'s rigid
//!   motion (well-determined modes only, the 1e-6 rule) with the feet held
//!   fixed, then the feet of the moved points again (closest points change
//!   as the points move: ICP, point-to-plane), until the motion changes by
//!   less than [`ALIGN_STEP_MM`] (at most [`MAX_ICP_ROUNDS`] rounds). Points
//!   off the face do not pull on the alignment.
//! - **Off the face**: a point whose foot lies outside the face's edge
//!   loops by more than one lattice spacing (the scan's median spacing) is
//!   left out of the result, and counted.

use super::{CadError, CadModel, Face, Foot};
use crate::scan::Scan;
use crate::surface::nominal::align_rigid;
use crate::surface::{FootPoint, RigidAlignment};
use crate::util::vec3::{dot, sub};
use rayon::prelude::*;

/// The nearest face is judged on at most this many of the scan's points.
pub(crate) const NEAREST_SAMPLE: usize = 1024;

/// A scan whose points lie a median distance above this from the face
/// (mm) is refused: it is the wrong face or file, or not in the CAD's
/// coordinates (a part coordinate system first: `[ipp] part_csy`).
pub(crate) const MAX_MEDIAN_DISTANCE_MM: f64 = 1.0;

/// The alignment's rounds of new feet stop when the motion changes by less
/// than this (mm where the points are), or after [`MAX_ICP_ROUNDS`] (an
/// STL's feet jump between facets, so its rounds settle at about this).
pub(crate) const ALIGN_STEP_MM: f64 = 1e-7;
pub(crate) const MAX_ICP_ROUNDS: usize = 30;

/// How the face was chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Chosen {
    /// `face = N`, `--face N`.
    Given,
    /// The nearest usable face.
    Nearest,
}

/// The face of a scan and how it was chosen.
#[derive(Clone, Copy, Debug)]
pub(crate) struct FaceChoice<'a> {
    pub face: &'a Face,
    pub(crate) chosen: Chosen,
    /// Median distance of the sampled points to the face (mm).
    pub(crate) median_distance_mm: f64,
}

/// The face `number`, or the nearest to `points`.
pub(crate) fn choose_face<'a>(
    model: &'a CadModel,
    number: Option<usize>,
    points: &[[f64; 3]],
) -> Result<FaceChoice<'a>, CadError> {
    let step = points.len().div_ceil(NEAREST_SAMPLE).max(1);
    let sample: Vec<[f64; 3]> = points.iter().step_by(step).copied().collect();
    if let Some(n) = number {
        let face = model.face(n)?;
        return Ok(FaceChoice {
            face,
            chosen: Chosen::Given,
            median_distance_mm: median_distance(face, &sample),
        });
    }
    let faces: Vec<&Face> = model.usable().collect();
    let distances: Vec<f64> = faces
        .par_iter()
        .map(|f| median_distance(f, &sample))
        .collect();
    let best = (0..faces.len()).min_by(|&a, &b| distances[a].total_cmp(&distances[b]));
    match best {
        Some(k) => Ok(FaceChoice {
            face: faces[k],
            chosen: Chosen::Nearest,
            median_distance_mm: distances[k],
        }),
        None => Err(no_usable_face(model)),
    }
}

fn no_usable_face(model: &CadModel) -> CadError {
    let first = model.faces.iter().find_map(|f| match f {
        super::FaceEntry::Unusable(u) => Some(u),
        super::FaceEntry::Usable(_) => None,
    });
    let why = first.map_or(String::new(), |u| format!("; face 1: {}", u.why));
    CadError::new(format!(
        "none of the file's {} faces is one freeformd can use{why}",
        model.face_count()
    ))
}

/// The median of the points' distances to the face (a point off the face
/// by `o` beyond its foot at distance `d`: √(d² + o²)).
fn median_distance(face: &Face, points: &[[f64; 3]]) -> f64 {
    let mut d: Vec<f64> = points
        .iter()
        .map(|p| match face.foot(*p, None) {
            Some(f) => {
                let e = sub(*p, f.point);
                (dot(e, e) + f.outside_mm * f.outside_mm).sqrt()
            }
            None => f64::INFINITY,
        })
        .collect();
    if d.is_empty() {
        return f64::INFINITY;
    }
    let mid = d.len() / 2;
    *d.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// The feet of a scan's measured points on a face.
#[derive(Clone, Debug)]
pub(crate) struct CadFeet {
    /// One per measured node (in `Scan::iter_measured` order).
    pub feet: Vec<Foot>,
    /// The alignment, if one was asked for.
    pub alignment: Option<RigidAlignment>,
    /// The scan's median lattice spacing (mm): the tolerance outside the
    /// face.
    pub(crate) spacing_mm: f64,
    /// Rounds of new feet the alignment took.
    pub rounds: usize,
    /// Whether the rounds settled within [`ALIGN_STEP_MM`].
    pub converged: bool,
}

impl CadFeet {
    /// Whether measured node `k` is on the face (within one spacing).
    pub fn kept(&self, k: usize) -> bool {
        self.feet[k].outside_mm <= self.spacing_mm
    }
}

/// The feet of `scan` on `face`, after the rigid alignment if `rigid`.
pub(crate) fn cad_feet(scan: &Scan, face: &Face, rigid: bool) -> Result<CadFeet, CadError> {
    let points: Vec<[f64; 3]> = scan.iter_measured().map(|(_, _, p)| p).collect();
    let spacing_mm = median_spacing(scan);
    let mut feet = lattice_feet(scan, face, &points)?;
    let mut out = CadFeet {
        feet: Vec::new(),
        alignment: None,
        spacing_mm,
        rounds: 0,
        converged: true,
    };
    if rigid {
        let mut last: Option<RigidAlignment> = None;
        out.converged = false;
        while out.rounds < MAX_ICP_ROUNDS {
            out.rounds += 1;
            let a = align_kept(&points, &feet, spacing_mm)?;
            let moved = moved_points(&a, &points);
            let starts: Vec<(f64, f64)> = feet.iter().map(|f| (f.u, f.v)).collect();
            feet = project(face, &moved, Some(&starts))?;
            let change = last
                .as_ref()
                .map_or(f64::INFINITY, |l| motion_change(l, &a));
            last = Some(a);
            if change <= ALIGN_STEP_MM {
                out.converged = true;
                break;
            }
        }
        // The reported motion and its modes from the final feet.
        let a = align_kept(&points, &feet, spacing_mm)?;
        let moved = moved_points(&a, &points);
        for (f, m) in feet.iter_mut().zip(&moved) {
            f.residual = dot(sub(*m, f.point), f.normal);
        }
        out.alignment = Some(a);
    }
    out.feet = feet;
    Ok(out)
}

/// The rigid alignment of the points whose feet are on the face, the
/// others left out.
fn align_kept(
    points: &[[f64; 3]],
    feet: &[Foot],
    spacing_mm: f64,
) -> Result<RigidAlignment, CadError> {
    let (mut kept_points, mut kept_feet) = (Vec::new(), Vec::new());
    for (p, f) in points.iter().zip(feet) {
        if f.outside_mm <= spacing_mm {
            kept_points.push(*p);
            kept_feet.push(FootPoint {
                u: f.u,
                v: f.v,
                point: f.point,
                normal: f.normal,
                residual: dot(sub(*p, f.point), f.normal),
            });
        }
    }
    if kept_feet.len() < 6 {
        return Err(CadError::new(
            "fewer than 6 points lie on the face, too few for a rigid alignment",
        ));
    }
    Ok(align_rigid(&kept_points, &mut kept_feet))
}

fn moved_points(a: &RigidAlignment, points: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let (r, t) = (&a.rotation, a.translation_mm);
    points
        .iter()
        .map(|p| [0, 1, 2].map(|k| r[k][0] * p[0] + r[k][1] * p[1] + r[k][2] * p[2] + t[k]))
        .collect()
}

/// How far two motions move a point at the RMS radius about the centre
/// apart (mm): the translation difference plus the rotation difference
/// times that radius (at most).
fn motion_change(a: &RigidAlignment, b: &RigidAlignment) -> f64 {
    let dt = sub(a.translation_mm, b.translation_mm);
    let dw = sub(a.rotation_rad, b.rotation_rad);
    dot(dt, dt).sqrt() + dot(dw, dw).sqrt() * lever(a)
}

/// A length for rotations: the distance of the centre from the origin plus
/// a patch size, so a rotation difference is weighed where the points are.
fn lever(a: &RigidAlignment) -> f64 {
    dot(a.centre_mm, a.centre_mm).sqrt() + 100.0
}

/// The feet of the measured points, each lattice row in parallel, every
/// node started from the foot of the node before it in its row.
fn lattice_feet(scan: &Scan, face: &Face, points: &[[f64; 3]]) -> Result<Vec<Foot>, CadError> {
    let mut rows: Vec<(usize, usize)> = Vec::new();
    let mut k = 0;
    for i in 0..scan.nu {
        let n = (0..scan.nv).filter(|&j| scan.get(i, j).is_some()).count();
        rows.push((k, n));
        k += n;
    }
    let per_row: Vec<Result<Vec<Foot>, CadError>> = rows
        .par_iter()
        .map(|&(start, n)| {
            let mut feet: Vec<Foot> = Vec::with_capacity(n);
            for p in &points[start..start + n] {
                let from = feet.last().map(|f| (f.u, f.v));
                feet.push(foot(face, *p, from)?);
            }
            Ok(feet)
        })
        .collect();
    let mut feet = Vec::with_capacity(points.len());
    for row in per_row {
        feet.extend(row?);
    }
    Ok(feet)
}

/// The feet of `points`, started from `starts`.
fn project(
    face: &Face,
    points: &[[f64; 3]],
    starts: Option<&[(f64, f64)]>,
) -> Result<Vec<Foot>, CadError> {
    points
        .par_iter()
        .enumerate()
        .with_min_len(256)
        .map(|(k, p)| foot(face, *p, starts.map(|s| s[k])))
        .collect()
}

fn foot(face: &Face, p: [f64; 3], start: Option<(f64, f64)>) -> Result<Foot, CadError> {
    face.foot(p, start).ok_or_else(|| {
        CadError::new(format!(
            "the point ({}, {}, {}) has no normal on face {}: its foot is a singular point of the \
             surface",
            p[0], p[1], p[2], face.number
        ))
    })
}

/// The median length of the lattice edges between measured neighbours.
pub(crate) fn median_spacing(scan: &Scan) -> f64 {
    let mut lengths = Vec::new();
    for i in 0..scan.nu {
        for j in 0..scan.nv {
            let Some(a) = scan.get(i, j) else { continue };
            for b in [
                (i + 1 < scan.nu).then(|| scan.get(i + 1, j)).flatten(),
                (j + 1 < scan.nv).then(|| scan.get(i, j + 1)).flatten(),
            ]
            .into_iter()
            .flatten()
            {
                let d = sub(b, a);
                lengths.push(dot(d, d).sqrt());
            }
        }
    }
    if lengths.is_empty() {
        return 0.0;
    }
    let mid = lengths.len() / 2;
    *lengths.select_nth_unstable_by(mid, f64::total_cmp).1
}

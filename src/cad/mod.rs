//! The part's CAD model as the reference surface: the faces of a STEP file
//! (AP203 / AP214 / AP242) or the triangles of an STL file, the closest
//! point of a measured point on one face, and which face a scan lies on.
//!
//! Pure (layer 1): [`parse_cad`] reads bytes; [`file::read_cad_file`]
//! reads them from the disk under a size bound, as `scan::file` does.
//!
//! Conventions (docs/metrology.md, "A CAD model as the reference"):
//! - faces are numbered from 1 in the order of their `ADVANCED_FACE`
//!   entities in the DATA section; an STL file is one face;
//! - a face's normal is its surface's `S_u × S_v` ([`surfaces`]: a
//!   B-spline's u the outer index of its control points, a plane's axis,
//!   cylinders, cones and spheres radially outward), flipped when the
//!   face's `same_sense` is false; an STL facet's normal follows its vertex
//!   winding (right hand);
//! - a point is projected onto the untrimmed surface; its foot's distance
//!   outside the face's edge loops ([`trim`]) decides whether the point is
//!   kept (the caller's rule: at most one lattice spacing);
//! - lengths are in mm: STEP's from the file's length unit, STL's as they
//!   are.

pub mod file;
pub mod plan;
pub mod reference;
pub mod step;
pub mod stl;
pub mod surfaces;
pub mod trim;

use crate::util::vec3::{dot, sub};
use std::fmt;
use std::sync::Arc;
use stl::Mesh;
use surfaces::Surface;
use trim::Trim;

/// Why a CAD file cannot serve as the reference: a sentence, with the
/// file's line where there is one (the caller adds the path).
#[derive(Clone, Debug, PartialEq)]
pub struct CadError {
    pub line: Option<usize>,
    pub message: String,
}

impl CadError {
    pub fn at(line: usize, message: impl Into<String>) -> CadError {
        CadError {
            line: Some(line),
            message: message.into(),
        }
    }

    pub fn new(message: impl Into<String>) -> CadError {
        CadError {
            line: None,
            message: message.into(),
        }
    }
}

impl fmt::Display for CadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.line {
            Some(line) => write!(f, "line {line}: {}", self.message),
            None => write!(f, "{}", self.message),
        }
    }
}

impl std::error::Error for CadError {}

/// What kind of file the model came from.
#[derive(Clone, Debug, PartialEq)]
pub enum CadFormat {
    /// ISO 10303-21, with its FILE_SCHEMA names and length unit.
    Step { schemas: Vec<String>, unit: String },
    /// STL, binary or ASCII, in mm.
    Stl { binary: bool },
}

/// The geometry of one face.
#[derive(Clone, Debug)]
pub enum Geometry {
    Surface(Surface),
    /// An STL's triangles.
    Mesh(Arc<Mesh>),
}

/// One usable face: its number, where it is in the file, its geometry,
/// its sense and its edge loops.
#[derive(Clone, Debug)]
pub struct Face {
    /// 1-based among the file's faces.
    pub number: usize,
    /// The ADVANCED_FACE instance and its line (0 for STL).
    pub id: u64,
    pub line: usize,
    pub geometry: Geometry,
    /// `false`: the face's normal is opposite its surface's.
    pub same_sense: bool,
    /// The edge loops in the surface's parameters (`None`: untrimmed, as
    /// an STL is).
    pub trim: Option<Trim>,
}

/// A face freeformd cannot use, and why (the entity and its line).
#[derive(Clone, Debug, PartialEq)]
pub struct Unusable {
    pub number: usize,
    pub id: u64,
    pub line: usize,
    pub why: CadError,
}

/// One of the file's faces. (A face is a few hundred bytes and a model a
/// few hundred faces: boxing the usable ones would buy nothing.)
#[derive(Clone, Debug)]
#[allow(clippy::large_enum_variant)]
pub enum FaceEntry {
    Usable(Face),
    Unusable(Unusable),
}

/// A parsed CAD file.
#[derive(Clone, Debug)]
pub struct CadModel {
    pub format: CadFormat,
    pub faces: Vec<FaceEntry>,
}

/// A measured point's foot on a face.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Foot {
    pub u: f64,
    pub v: f64,
    pub point: [f64; 3],
    /// The face's unit normal there (the sense applied).
    pub normal: [f64; 3],
    /// `(p − q) · N`.
    pub residual: f64,
    /// How far the foot lies outside the face's edge loops (mm; 0 inside).
    pub outside_mm: f64,
}

impl Face {
    /// The foot of `p`, Newton started from `start` (a neighbour's
    /// parameters) if given; `None` only where the surface is singular.
    pub fn foot(&self, p: [f64; 3], start: Option<(f64, f64)>) -> Option<Foot> {
        let sign = if self.same_sense { 1.0 } else { -1.0 };
        match &self.geometry {
            Geometry::Surface(s) => {
                let sp = s.closest(p, start)?;
                let normal = sp.normal.map(|x| sign * x);
                let d = sub(p, sp.point);
                let residual = dot(d, normal);
                // A foot held at the edge of a bounded parameter domain (a
                // B-spline's) is not orthogonal: the point lies beyond the
                // surface by its offset in the tangent plane.
                let tangential = (dot(d, d) - residual * residual).max(0.0).sqrt();
                let trimmed = self
                    .trim
                    .as_ref()
                    .map_or(0.0, |t| t.outside_mm(sp.point, (sp.u, sp.v), normal));
                Some(Foot {
                    u: sp.u,
                    v: sp.v,
                    point: sp.point,
                    normal,
                    residual,
                    outside_mm: trimmed.max(tangential),
                })
            }
            Geometry::Mesh(m) => m.foot(p),
        }
    }

    /// The entity of the face's surface, for the log and result.json.
    pub fn surface_name(&self) -> &'static str {
        match &self.geometry {
            Geometry::Surface(s) => s.entity(),
            Geometry::Mesh(_) => "STL triangles",
        }
    }
}

impl CadModel {
    /// How many faces the file has (usable or not).
    pub fn face_count(&self) -> usize {
        self.faces.len()
    }

    /// Face `number` (1-based), or why it cannot be had.
    pub fn face(&self, number: usize) -> Result<&Face, CadError> {
        let n = self.faces.len();
        if number == 0 || number > n {
            let range = match n {
                1 => "it has 1 face, so the face is 1".to_string(),
                _ => format!("it has {n} faces, numbered 1 to {n} in file order"),
            };
            return Err(CadError::new(format!("there is no face {number}: {range}")));
        }
        match &self.faces[number - 1] {
            FaceEntry::Usable(f) => Ok(f),
            FaceEntry::Unusable(u) => Err(CadError {
                line: u.why.line,
                message: format!(
                    "face {number} (#{}) cannot be used: {}",
                    u.id, u.why.message
                ),
            }),
        }
    }

    /// The usable faces.
    pub fn usable(&self) -> impl Iterator<Item = &Face> {
        self.faces.iter().filter_map(|f| match f {
            FaceEntry::Usable(f) => Some(f),
            FaceEntry::Unusable(_) => None,
        })
    }
}

/// The model of a CAD file's bytes: STEP when it starts with
/// `ISO-10303-21`, else STL (binary or ASCII).
pub fn parse_cad(bytes: &[u8]) -> Result<CadModel, CadError> {
    if is_step(bytes) {
        step::parse_step(bytes)
    } else {
        stl::parse_stl(bytes)
    }
}

/// Whether the bytes start (after blanks and comments) with ISO-10303-21.
fn is_step(bytes: &[u8]) -> bool {
    let mut rest = bytes;
    loop {
        let trimmed = rest.trim_ascii_start();
        match trimmed.strip_prefix(b"/*") {
            Some(after) => match after.windows(2).position(|w| w == b"*/") {
                Some(k) => rest = &after[k + 2..],
                None => return false,
            },
            None => return trimmed.starts_with(b"ISO-10303-21"),
        }
    }
}

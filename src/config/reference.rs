//! `[reference]`: the surface the residual is measured from (the
//! F-operator): the B-spline fit of `[fit]` (default), or a nominal lattice
//! of the scan's nodes, optionally with a rigid alignment onto it; and the
//! reader of the nominal file.
//!
//! A nominal file is the plan format (`i,j,x,y,z,nx,ny,nz`, read by
//! [`Plan::parse`] with its line errors) or a scan-like `i,j,x,y,z` CSV
//! (read by the scan reader: any of its dialects), whose normals are then
//! derived from the lattice. It is read when the settings are made, so
//! `check-config` and every processed scan see the same file.

use super::{ConfigError, Plan, TransportKind};
use crate::pipeline::{NominalReference, Reference};
use crate::scan::Scan;
use crate::surface::{Align, Nominal, NominalNode};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// `surface`: which reference.
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum SurfaceChoice {
    /// The least-squares B-spline of `[fit]`.
    #[default]
    Fit,
    /// The nominal of `nominal`, or with `transport = "ipp"` the `[ipp]
    /// plan`.
    Nominal,
}

/// `[reference]`.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ReferenceConfig {
    #[serde(default)]
    pub surface: SurfaceChoice,
    /// The nominal lattice file (relative to the configuration file).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub nominal: Option<PathBuf>,
    /// What is fitted on top of the nominal: `none` or `rigid`.
    #[serde(default)]
    pub align: Align,
}

impl ReferenceConfig {
    /// The default table (the fit): not echoed, so results and the printed
    /// configuration are as before `[reference]` existed.
    pub fn is_default(&self) -> bool {
        *self == ReferenceConfig::default()
    }

    /// Keys that contradict each other or the transport.
    pub(super) fn problem(&self, transport: TransportKind) -> super::Problem {
        let fit = self.surface == SurfaceChoice::Fit;
        if fit && self.nominal.is_some() {
            let m =
                "names a nominal file but surface = \"fit\"; set surface = \"nominal\" to use it";
            return Some(("reference", "nominal", m.into()));
        }
        if fit && self.align != Align::None {
            let m = "aligns the scan to a nominal surface, so it needs surface = \"nominal\"";
            return Some(("reference", "align", m.into()));
        }
        if !fit && self.nominal.is_none() && transport != TransportKind::Ipp {
            let m = "surface = \"nominal\" needs nominal = \"path.csv\" (or transport = \"ipp\", \
                     whose [ipp] plan is then the nominal)";
            return Some(("reference", "surface", m.into()));
        }
        None
    }
}

/// The nominal settings of a nominal file.
pub fn nominal_reference(path: &Path, align: Align) -> Result<Reference, ConfigError> {
    Ok(Reference::Nominal(NominalReference {
        lattice: Arc::new(read_nominal(path)?),
        file: path.display().to_string(),
        align,
    }))
}

/// Reads a nominal file: the plan format with normals, or `i,j,x,y,z`
/// without; errors name the file (and the line where there is one).
pub fn read_nominal(path: &Path) -> Result<Nominal, ConfigError> {
    let at = |line: Option<usize>, message: String| ConfigError::in_file(path, line, message);
    let text = std::fs::read_to_string(path)
        .map_err(|e| at(None, format!("cannot read the nominal: {e}")))?;
    let nodes = match has_normals(&text) {
        true => plan_nodes(&text).map_err(|(line, m)| at(line, m))?,
        false => Scan::from_csv(&text)
            .map(|scan| lattice_nodes(&scan))
            .map_err(|e| at(None, format!("the nominal cannot be read: {e}")))?,
    };
    Nominal::new(&nodes).map_err(|e| at(None, e.to_string()))
}

/// Whether the header (the first line that is not blank or a comment)
/// names a column `nx`.
fn has_normals(text: &str) -> bool {
    text.lines()
        .map(str::trim)
        .find(|l| !l.is_empty() && !l.starts_with('#'))
        .is_some_and(|h| {
            h.trim_start_matches('\u{feff}')
                .split([',', ';', '\t'])
                .any(|c| c.trim().eq_ignore_ascii_case("nx"))
        })
}

fn plan_nodes(text: &str) -> Result<Vec<NominalNode>, (Option<usize>, String)> {
    let plan = Plan::parse(text)?;
    Ok(plan
        .points
        .iter()
        .map(|p| NominalNode {
            i: p.i as usize,
            j: p.j as usize,
            point: p.p,
            normal: Some(p.n),
        })
        .collect())
}

fn lattice_nodes(scan: &Scan) -> Vec<NominalNode> {
    scan.iter_measured()
        .map(|(i, j, point)| NominalNode {
            i,
            j,
            point,
            normal: None,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn contradicting_keys_are_refused_at_the_key() {
        let mut r = ReferenceConfig {
            nominal: Some("n.csv".into()),
            ..ReferenceConfig::default()
        };
        assert_eq!(r.problem(TransportKind::Serial).unwrap().1, "nominal");
        r.nominal = None;
        r.align = Align::Rigid;
        assert_eq!(r.problem(TransportKind::Serial).unwrap().1, "align");
        r.surface = SurfaceChoice::Nominal;
        assert_eq!(r.problem(TransportKind::Serial).unwrap().1, "surface");
        assert_eq!(r.problem(TransportKind::Ipp), None);
    }

    #[test]
    fn the_header_says_whether_the_file_has_normals() {
        assert!(has_normals("# c\n\u{feff}i,j,x,y,z,NX,ny,nz\n"));
        assert!(!has_normals("i;j;x;y;z\n0;0;1;2;3\n"));
    }
}

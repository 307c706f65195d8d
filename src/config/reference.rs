//! `[reference]`: the surface the residual is measured from (the
//! F-operator): the B-spline fit of `[fit]` (default), a nominal lattice
//! of the scan's nodes, or a face of the part's CAD model (STEP or STL),
//! optionally with a rigid alignment onto it; and the readers of the
//! nominal and CAD files (each parsed once per version of the file).
//!
//! A nominal file is the plan format (`i,j,x,y,z,nx,ny,nz`, read by
//! [`Plan::parse`] with its line errors) or a scan-like `i,j,x,y,z` CSV
//! (read by the scan reader: any of its dialects), whose normals are then
//! derived from the lattice. It is read when the settings are made, so
//! `check-config` and every processed scan see the same file; an unchanged
//! file (same inode, size and modification time) is not parsed again.

use super::{ConfigError, Plan, TransportKind};
use crate::cad::file::read_cad_file;
use crate::cad::CadModel;
use crate::pipeline::{CadReference, NominalReference, Reference};
use crate::scan::Scan;
use crate::surface::{Align, Nominal, NominalNode};
use serde::{Deserialize, Serialize};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::SystemTime;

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
    /// A face of the CAD model `cad`.
    Cad,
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
    /// The CAD file, STEP or STL (relative to the configuration file).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cad: Option<PathBuf>,
    /// The CAD face, 1-based among the file's ADVANCED_FACEs in file
    /// order; absent: the face nearest the scan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub face: Option<usize>,
    /// What is fitted on top of the nominal: `none` or `rigid`.
    #[serde(default)]
    pub align: Align,
}

impl ReferenceConfig {
    /// The default table (the fit): not echoed, so results and the printed
    /// configuration are as before `[reference]` existed.
    pub(crate) fn is_default(&self) -> bool {
        *self == ReferenceConfig::default()
    }

    /// Keys that contradict each other or the transport.
    pub(super) fn problem(&self, transport: TransportKind) -> super::Problem {
        let fit = self.surface == SurfaceChoice::Fit;
        let cad = self.surface == SurfaceChoice::Cad;
        if !cad && self.cad.is_some() {
            let m = "names a CAD file but surface is not \"cad\"; set surface = \"cad\" to use it";
            return Some(("reference", "cad", m.into()));
        }
        if !cad && self.face.is_some() {
            let m = "names a CAD face, so it needs surface = \"cad\" and cad = \"part.stp\"";
            return Some(("reference", "face", m.into()));
        }
        if self.face == Some(0) {
            let m = "faces are numbered from 1 (in the file's order of ADVANCED_FACEs)";
            return Some(("reference", "face", m.into()));
        }
        if cad && self.nominal.is_some() {
            let m = "names a nominal file but surface = \"cad\"; use one or the other";
            return Some(("reference", "nominal", m.into()));
        }
        if cad && self.cad.is_none() {
            let m = "surface = \"cad\" needs cad = \"part.stp\" (a STEP or STL file)";
            return Some(("reference", "surface", m.into()));
        }
        if cad {
            return None;
        }
        if fit && self.nominal.is_some() {
            let m =
                "names a nominal file but surface = \"fit\"; set surface = \"nominal\" to use it";
            return Some(("reference", "nominal", m.into()));
        }
        if fit && self.align != Align::None {
            let m = "aligns the scan to a nominal surface, so it needs surface = \"nominal\" or \
                     \"cad\"";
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
        lattice: cached_nominal(path)?,
        file: path.display().to_string(),
        align,
    }))
}

/// The CAD settings of a CAD file.
pub fn cad_reference(
    path: &Path,
    face: Option<usize>,
    align: Align,
) -> Result<Reference, ConfigError> {
    Ok(Reference::Cad(CadReference {
        model: cached_cad(path)?,
        file: path.display().to_string(),
        face,
        align,
    }))
}

/// The CAD models read so far, as [`READ`] for nominals: a STEP file of a
/// large part takes a while to parse and the daemon makes its settings
/// for every grid.
static CAD_READ: Mutex<Vec<(Stamp, Arc<CadModel>)>> = Mutex::new(Vec::new());

/// [`read_cad_file`], unless the file is unchanged since it was last read.
fn cached_cad(path: &Path) -> Result<Arc<CadModel>, ConfigError> {
    let stamp = stamp(path);
    let mut read = CAD_READ
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some(s) = &stamp {
        if let Some((_, model)) = read.iter().find(|(seen, _)| seen == s) {
            return Ok(model.clone());
        }
    }
    let model = read_cad_file(path)
        .map(Arc::new)
        .map_err(|e| ConfigError::in_file(path, e.line, e.message))?;
    if let Some(s) = stamp {
        read.retain(|(seen, _)| seen.path != s.path);
        if read.len() >= READ_ENTRIES {
            read.remove(0);
        }
        read.push((s, model.clone()));
    }
    Ok(model)
}

/// The nominals read so far, each with its file's stamp when it was. The
/// daemon makes its settings for every grid, and a nominal of 10⁶ nodes
/// takes about a second to parse, so an unchanged file is not read again.
/// A few entries: a daemon uses one nominal, `check-config` and the tests
/// a handful.
static READ: Mutex<Vec<(Stamp, Arc<Nominal>)>> = Mutex::new(Vec::new());
const READ_ENTRIES: usize = 4;

/// One version of a file: its path, inode, size and modification time.
#[derive(Clone, Debug, PartialEq, Eq)]
struct Stamp {
    path: PathBuf,
    inode: u64,
    len: u64,
    modified: Option<SystemTime>,
}

fn stamp(path: &Path) -> Option<Stamp> {
    let m = std::fs::metadata(path).ok()?;
    Some(Stamp {
        path: path.to_path_buf(),
        inode: m.ino(),
        len: m.len(),
        modified: m.modified().ok(),
    })
}

/// [`read_nominal`], unless the file is unchanged since it was last read.
/// The stamp is taken before the read, so a file rewritten during the read
/// has a new stamp by the next call and is read again.
fn cached_nominal(path: &Path) -> Result<Arc<Nominal>, ConfigError> {
    let stamp = stamp(path);
    let mut read = READ.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some(s) = &stamp {
        if let Some((_, nominal)) = read.iter().find(|(seen, _)| seen == s) {
            return Ok(nominal.clone());
        }
    }
    let nominal = Arc::new(read_nominal(path)?);
    if let Some(s) = stamp {
        read.retain(|(seen, _)| seen.path != s.path);
        if read.len() >= READ_ENTRIES {
            read.remove(0);
        }
        read.push((s, nominal.clone()));
    }
    Ok(nominal)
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

    #[test]
    fn an_unchanged_nominal_is_read_once_and_a_rewritten_one_again() {
        let dir =
            std::env::temp_dir().join(format!("freeformd-nominal-cache-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("nominal.csv");
        let lattice = |z: f64| {
            let mut text = String::from("i,j,x,y,z\n");
            for i in 0..3 {
                for j in 0..3 {
                    text += &format!("{i},{j},{i},{j},{z}\n");
                }
            }
            text
        };
        std::fs::write(&path, lattice(0.0)).unwrap();
        let first = cached_nominal(&path).unwrap();
        let again = cached_nominal(&path).unwrap();
        assert!(
            Arc::ptr_eq(&first, &again),
            "an unchanged file was parsed again"
        );
        // A new file in its place (as an editor or `cp` over it leaves it):
        // another inode, another size.
        let other = dir.join("other.csv");
        std::fs::write(&other, lattice(0.125)).unwrap();
        std::fs::rename(&other, &path).unwrap();
        let rewritten = cached_nominal(&path).unwrap();
        assert!(
            !Arc::ptr_eq(&first, &rewritten),
            "a rewritten file was not read again"
        );
        assert!(Arc::ptr_eq(&rewritten, &cached_nominal(&path).unwrap()));
        // A file that went away is an error, not the last version.
        std::fs::remove_file(&path).unwrap();
        assert!(cached_nominal(&path).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

//! `[ipp]`: what freeformd measures on an I++ DME server
//! (`transport = "ipp"`), and the plan file it reads.
//!
//! The plan is read and checked when the configuration is (`check-config`,
//! `run`), so a plan with a missing column, a normal that is not a unit
//! vector or a node twice is refused with its file and line before any
//! motion; the source reads the same file again with the same function.

use super::ConfigError;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What starts a measurement of the plan.
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Trigger {
    /// The plan is measured again as soon as the last measurement is done
    /// (`run --scans N` stops after N results).
    #[default]
    Continuous,
    /// Once per `freeformd trigger` or `POST /api/measure`; no motion
    /// before it.
    Command,
    /// Once per write of 1 to the `[plc]` server's register 100.
    Plc,
}

impl Trigger {
    /// The channels a trigger is taken from (none: continuous).
    pub fn sources(self) -> &'static [crate::protocol::part::PartSource] {
        use crate::protocol::part::PartSource;
        match self {
            Trigger::Continuous => &[],
            Trigger::Command => &[PartSource::Command, PartSource::Http],
            Trigger::Plc => &[PartSource::Plc],
        }
    }
}

/// `[ipp]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct IppConfig {
    /// The server's host:port (port 1294 when left out). Required.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub address: Option<String>,
    /// The longest wait for a command's `&` and, after it, for its `%`
    /// (default 1000).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timeout_ms: Option<u64>,
    /// CSV `i,j,x,y,z,nx,ny,nz`: the nominal lattice in part coordinates
    /// (mm) with outward unit normals, measured in row order.
    pub plan: PathBuf,
    /// Passes over the plan this run makes before it waits (`run --scans
    /// N`); not a configuration key.
    #[serde(skip)]
    pub(crate) max_passes: Option<usize>,
    /// `ChangeTool` name; none keeps the server's active tool.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tool: Option<String>,
    /// Safe distance along the normal for the moves between points.
    #[serde(default = "default_clearance")]
    pub(crate) clearance_mm: f64,
    /// `Tool.PtMeasPar.Approach`, `.Search`, `.Retract` (set after the
    /// tool change); none keeps the tool's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) approach_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) search_mm: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) retract_mm: Option<f64>,
    /// `[x0, y0, z0, theta, psi, phi]` (mm, degrees) of
    /// `SetCsyTransformation(PartCsy, ...)`; none measures in the server's
    /// active coordinate system.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub part_csy: Option<[f64; 6]>,
    #[serde(default)]
    pub(crate) trigger: Trigger,
    /// How often one node is tried again after an error that is not a
    /// miss before it is recorded as missing.
    #[serde(default = "default_retries")]
    pub retries: u32,
}

fn default_clearance() -> f64 {
    3.0
}
fn default_retries() -> u32 {
    3
}

impl IppConfig {
    pub(super) fn problem(&self) -> super::Problem {
        let positive = |v: f64| v > 0.0 && v.is_finite();
        if !positive(self.clearance_mm) {
            return Some((
                "ipp",
                "clearance_mm",
                "must be a positive length in mm".into(),
            ));
        }
        for (key, v) in [
            ("approach_mm", self.approach_mm),
            ("search_mm", self.search_mm),
        ] {
            if v.is_some_and(|v| !positive(v)) {
                return Some(("ipp", key, "must be a positive length in mm".into()));
            }
        }
        if self.retract_mm.is_some_and(|v| !v.is_finite()) {
            return Some(("ipp", "retract_mm", "must be a length in mm".into()));
        }
        if let Some(c) = self.part_csy {
            if c.iter().any(|v| !v.is_finite()) {
                return Some(("ipp", "part_csy", "must be six finite numbers".into()));
            }
            if !(0.0..=180.0).contains(&c[3]) {
                return Some((
                    "ipp",
                    "part_csy",
                    format!("theta {} is outside 0..180 degrees", c[3]),
                ));
            }
        }
        if let Some(t) = &self.tool {
            if t.is_empty() || t.contains('"') || !t.bytes().all(|b| (32..=126).contains(&b)) {
                return Some((
                    "ipp",
                    "tool",
                    format!("{t:?} must be printable ASCII without '\"'"),
                ));
            }
        }
        None
    }
}

/// One node of the plan.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlanPoint {
    pub i: u32,
    pub j: u32,
    pub p: [f64; 3],
    /// Outward unit normal.
    pub n: [f64; 3],
}

/// The nominal lattice, in measuring order.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    pub points: Vec<PlanPoint>,
    pub nu: u32,
    pub nv: u32,
}

/// Largest plan accepted (the scan's `max_points` applies again to the grid).
const MAX_PLAN_ROWS: usize = 4_000_000;

impl Plan {
    /// Reads and checks a plan file; errors name the file and line.
    pub fn read(path: &Path) -> Result<Plan, ConfigError> {
        let at = |line: Option<usize>, message: String| ConfigError::in_file(path, line, message);
        let text = std::fs::read_to_string(path)
            .map_err(|e| at(None, format!("cannot read the plan: {e}")))?;
        Plan::parse(&text).map_err(|(line, m)| at(line, m))
    }

    /// Parses plan text: (line, message) on error.
    pub fn parse(text: &str) -> Result<Plan, (Option<usize>, String)> {
        let mut rows = text
            .lines()
            .enumerate()
            .map(|(n, l)| (n + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
        let (hline, header) = rows.next().ok_or((None, "the plan is empty".to_string()))?;
        let names: Vec<String> = header
            .trim_start_matches('\u{feff}')
            .split(',')
            .map(|h| h.trim().to_ascii_lowercase())
            .collect();
        let want = ["i", "j", "x", "y", "z", "nx", "ny", "nz"];
        let mut col = [0usize; 8];
        for (k, w) in want.iter().enumerate() {
            col[k] = names.iter().position(|n| n == w).ok_or((
                Some(hline),
                format!("the header has no column {w:?} (it needs i,j,x,y,z,nx,ny,nz)"),
            ))?;
        }
        let mut points = Vec::new();
        let mut seen = std::collections::HashMap::new();
        for (line, row) in rows {
            let f: Vec<&str> = row.split(',').map(str::trim).collect();
            let p = parse_row(&f, &col).map_err(|m| (Some(line), m))?;
            if let Some(first) = seen.insert((p.i, p.j), line) {
                return Err((
                    Some(line),
                    format!(
                        "node ({}, {}) is in the plan twice (first on line {first})",
                        p.i, p.j
                    ),
                ));
            }
            points.push(p);
            if points.len() > MAX_PLAN_ROWS {
                return Err((Some(line), format!("over {MAX_PLAN_ROWS} nodes")));
            }
        }
        if points.is_empty() {
            return Err((None, "the plan has no node".into()));
        }
        let nu = points.iter().map(|p| p.i).max().unwrap_or(0) + 1;
        let nv = points.iter().map(|p| p.j).max().unwrap_or(0) + 1;
        Ok(Plan { points, nu, nv })
    }
}

fn parse_row(f: &[&str], col: &[usize; 8]) -> Result<PlanPoint, String> {
    let get = |k: usize| f.get(col[k]).copied().unwrap_or("");
    let int = |k: usize| {
        get(k)
            .parse::<u32>()
            .map_err(|_| format!("{:?} is not a node index", get(k)))
    };
    let num = |k: usize| match get(k).parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        _ => Err(format!("{:?} is not a finite number", get(k))),
    };
    let (i, j) = (int(0)?, int(1)?);
    let p = [num(2)?, num(3)?, num(4)?];
    let n = [num(5)?, num(6)?, num(7)?];
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    if (len - 1.0).abs() > 1e-6 {
        return Err(format!(
            "the normal ({}, {}, {}) of node ({i}, {j}) has length {len}, not 1",
            n[0], n[1], n[2]
        ));
    }
    Ok(PlanPoint { i, j, p, n })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plan_with_its_columns_in_any_order_reads() {
        let p = Plan::parse("nz,ny,nx,z,y,x,j,i\n1,0,0,5,2,1,0,0\n0.6,0.8,0,5,2,2,1,0\n").unwrap();
        assert_eq!((p.nu, p.nv), (1, 2));
        assert_eq!(p.points[1].p, [2.0, 2.0, 5.0]);
        assert_eq!(p.points[1].n, [0.0, 0.8, 0.6]);
    }

    #[test]
    fn bad_plans_are_refused_with_the_line() {
        let e = Plan::parse("i,j,x,y,z\n0,0,1,2,3\n").unwrap_err();
        assert_eq!(e.0, Some(1));
        assert!(e.1.contains("\"nx\""), "{}", e.1);
        let e = Plan::parse("i,j,x,y,z,nx,ny,nz\n0,0,1,2,3,0,0,1\n0,1,1,2,3,0,0,2\n").unwrap_err();
        assert_eq!(e.0, Some(3));
        assert!(e.1.contains("length 2"), "{}", e.1);
        let e = Plan::parse("i,j,x,y,z,nx,ny,nz\n0,0,1,2,3,0,0,1\n0,0,1,2,3,0,0,1\n").unwrap_err();
        assert_eq!(e.0, Some(3));
        assert!(e.1.contains("twice (first on line 2)"), "{}", e.1);
        let e = Plan::parse("i,j,x,y,z,nx,ny,nz\n0,0,1,nan,3,0,0,1\n").unwrap_err();
        assert_eq!(e.0, Some(2));
    }
}

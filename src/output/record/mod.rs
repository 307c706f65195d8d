//! The typed records every consumer reads: `result.json`
//! ([`ResultRecord`], `result.rs`), `failure.json` ([`FailureRecord`],
//! `failure.rs`) and the summary every sink sends ([`Summary`] with its
//! [`Files`], `summary.rs`); here what a result and a failure share, the
//! grid they are of, and [`Record`], whichever of the two a result
//! directory holds.
//!
//! Field order is the order in the files. The records are built once, by
//! [`ResultRecord::new`] and [`FailureRecord::new`], and read back by
//! [`Record::load`]; a sink, the PLC image and the QIF document read fields,
//! never JSON keys, so a misspelt field is a compile error.

mod failure;
mod result;
mod summary;

pub use failure::{FailureRecord, InputDigest, FAILURE_FILE_SCHEMA};
pub use result::{
    AlignmentRecord, CadRecord, ControlPointsRule, DeviationRecord, FilterRecord, FitRecord,
    HeightReference, HeldFixedRecord, HeldRotationRecord, NominalRecord, NormalsFrom,
    ParameterUnits, ParametersRecord, ReferenceRecord, RemovedRecord, ResultRecord, RigidRecord,
    Software, SurfaceRecord, Timings, TransmissionRecord, RESULT_FILE_SCHEMA,
};
pub use summary::{Files, FilterSummary, FitSummary, Summary, SUMMARY_SCHEMA};

use crate::config::{FAILURE_JSON, RESULT_JSON};
use crate::verdict::Verdict;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// `input`: where the scan came from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InputInfo {
    pub path: String,
    pub bytes: usize,
    pub sha256: String,
}

impl InputInfo {
    pub fn of(path: &Path, content: &[u8]) -> InputInfo {
        use sha2::{Digest, Sha256};
        use std::fmt::Write as _;
        let digest = Sha256::digest(content);
        let mut hex = String::with_capacity(64);
        for b in digest {
            let _ = write!(hex, "{b:02x}");
        }
        InputInfo {
            path: path.display().to_string(),
            bytes: content.len(),
            sha256: hex,
        }
    }
}

/// Acquisition counters of one grid.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counters {
    pub rejected_lines: u64,
    pub duplicates: u64,
    pub conflicts: u64,
    pub(crate) out_of_range: u64,
    pub gaps: u64,
    /// Nodes the probe found no surface at, or reported as bad (I++: a
    /// miss, a node that failed every try, a scan point of Q ≥ 100); 0 in
    /// a file written before it was counted.
    #[serde(default)]
    pub misses: u64,
}

/// What the daemon knows of a grid beyond its points (absent for
/// `freeformd process`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GridInfo {
    pub instrument: String,
    pub grid_id: u32,
    pub device_id: String,
    pub started: String,
    pub ended: String,
    pub coverage: f64,
    pub complete: bool,
    pub reason: Option<String>,
    pub counters: Counters,
    /// The file the grid was read from (`transport = "folder"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_file: Option<String>,
}

/// A result directory's record: its result or its failure.
#[derive(Clone, Debug, PartialEq)]
pub enum Record {
    Result(Box<ResultRecord>),
    Failure(Box<FailureRecord>),
}

impl Record {
    /// Reads `result.json` or else `failure.json` from `dir`.
    pub fn load(dir: &Path) -> Result<Record, String> {
        let read = |name: &str| match std::fs::read(dir.join(name)) {
            Ok(b) => Ok(Some(b)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(format!("{}: {e}", dir.join(name).display())),
        };
        let bad = |name: &str, e: serde_json::Error| {
            format!("{}: not a result file: {e}", dir.join(name).display())
        };
        if let Some(b) = read(RESULT_JSON)? {
            return serde_json::from_slice(&b)
                .map(|r| Record::Result(Box::new(r)))
                .map_err(|e| bad(RESULT_JSON, e));
        }
        if let Some(b) = read(FAILURE_JSON)? {
            return serde_json::from_slice(&b)
                .map(|f| Record::Failure(Box::new(f)))
                .map_err(|e| bad(FAILURE_JSON, e));
        }
        Err(format!(
            "{}: no result.json or failure.json here (expected <output>/<instrument>/<grid>)",
            dir.display()
        ))
    }

    pub fn grid(&self) -> Option<&GridInfo> {
        match self {
            Record::Result(r) => r.grid.as_ref(),
            Record::Failure(f) => Some(&f.grid),
        }
    }

    /// The part the record is of, if known.
    pub fn part(&self) -> Option<&crate::protocol::part::PartId> {
        match self {
            Record::Result(r) => r.part.as_ref(),
            Record::Failure(f) => f.part.as_ref(),
        }
    }

    pub fn verdict(&self) -> &Verdict {
        match self {
            Record::Result(r) => &r.verdict,
            Record::Failure(f) => &f.verdict,
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    /// A small summary of a passed grid, for the sinks' tests.
    pub(crate) use super::summary::tests::summary;
}

//! What a closed grid is: [`GridOutcome`] (complete? processed or failed?
//! why?), decided by one rule for every way a grid closes, and
//! [`GridMeta`], the record the pending queue stores for the worker.

use crate::daemon::journal::Counters;
use crate::protocol::part::PartId;
use serde::{Deserialize, Serialize};

/// How a grid ended, stored with it in the pending queue.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct GridMeta {
    pub instrument: String,
    pub grid_id: u32,
    pub device_id: String,
    pub nu: u32,
    pub nv: u32,
    pub started_ms: u64,
    pub ended_ms: u64,
    pub points: usize,
    pub coverage: f64,
    /// All announced points arrived (END count matched / Modbus done).
    pub complete: bool,
    /// Whether the numerical pipeline should run (complete, or coverage
    /// at least `min_coverage`).
    pub process: bool,
    /// Why the grid is incomplete or failed.
    pub reason: Option<String>,
    pub counters: Counters,
    /// The grid was begun by an earlier run of the daemon (replayed from
    /// its journal).
    #[serde(default)]
    pub recovered: bool,
    /// This record stands for several short-lived grids.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub merged: Option<Merged>,
    /// The file the grid was read from (`transport = "folder"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_file: Option<String>,
    /// The part the grid measured (absent from an entry queued before
    /// parts were recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub part: Option<PartId>,
}

/// The short-lived grids one record stands for.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Merged {
    /// How many grids (this record's own included).
    pub grids: u64,
    pub first_grid_id: u32,
    pub last_grid_id: u32,
    /// Points they held between them (not kept).
    pub points: u64,
}

/// What a closed grid is: whether every announced point arrived, whether
/// the numerical pipeline runs or the grid gets a failure record, and why.
/// [`GridOutcome::judge`] is the one rule, for a grid assembled from
/// events and for a grid read whole from a file alike.
#[derive(Clone, Debug, PartialEq)]
pub struct GridOutcome {
    /// All announced points arrived.
    pub complete: bool,
    /// The pipeline runs (complete, or coverage at least `min_coverage`,
    /// and at least one point); otherwise the grid gets a failure record.
    pub process: bool,
    /// Measured nodes over lattice nodes.
    pub coverage: f64,
    /// Why the grid is incomplete or failed.
    pub reason: Option<String>,
}

impl GridOutcome {
    /// `points` of `lattice_points` nodes measured; `complete` when every
    /// announced point arrived (never without a point); `reasons` what went wrong on the way (the
    /// closing event's, the journal's damage), in order.
    pub fn judge(
        points: usize,
        lattice_points: usize,
        complete: bool,
        mut reasons: Vec<String>,
        min_coverage: f64,
    ) -> GridOutcome {
        let coverage = points as f64 / lattice_points.max(1) as f64;
        // A grid without a single point is not complete, whatever was
        // announced, and there is nothing to process.
        let complete = complete && points > 0;
        let process = (complete || coverage >= min_coverage) && points > 0;
        if reasons.is_empty() && points == 0 {
            reasons.push("no point arrived".into());
        }
        if !process {
            reasons.push(format!(
                "coverage {:.1} % is below min_coverage {:.1} %",
                coverage * 100.0,
                min_coverage * 100.0
            ));
        }
        GridOutcome {
            complete,
            process,
            coverage,
            reason: (!reasons.is_empty()).then(|| reasons.join("; ")),
        }
    }

    /// A grid refused before any point was taken (a GRID over
    /// `max_points`, a journal whose header cannot be read).
    pub fn refused(reason: String) -> GridOutcome {
        GridOutcome {
            complete: false,
            process: false,
            coverage: 0.0,
            reason: Some(reason),
        }
    }
}

//! `failure.json`: [`FailureRecord`], a grid that has no result, and why.

use super::{GridInfo, InputInfo};
use crate::verdict::Verdict;
use serde::{Deserialize, Serialize};

/// failure.json's schema and version (`schemas/failure-file.schema.json`).
pub const FAILURE_FILE_SCHEMA: &str = "freeformd.failure-file/1";

/// `failure.json`: a grid that has no result, and why.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FailureRecord {
    /// [`FAILURE_FILE_SCHEMA`]; empty in a file written before it existed.
    #[serde(default)]
    pub schema: String,
    #[serde(flatten)]
    pub grid: GridInfo,
    /// Which part it was (as result.json's `part`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub part: Option<crate::protocol::part::PartId>,
    pub verdict: Verdict,
    pub failure: String,
    pub input: InputDigest,
}

/// `input` of a failure record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InputDigest {
    pub sha256: String,
    pub bytes: usize,
}

impl FailureRecord {
    pub fn new(grid: GridInfo, reason: String, input: &InputInfo) -> FailureRecord {
        FailureRecord {
            schema: FAILURE_FILE_SCHEMA.into(),
            grid,
            part: None,
            verdict: Verdict::not_evaluated(reason.clone()),
            failure: reason,
            input: InputDigest {
                sha256: input.sha256.clone(),
                bytes: input.bytes,
            },
        }
    }
}

//! What a result directory holds: the closed set of its file formats
//! ([`OutputFormat`]), how their files are named, and the tables of the
//! configurable formats, `[qif]` and `[aqdef]` (whose `dir`, the import
//! folder the DFQ files are copied into, is the aqdef sink's key: see
//! `sinks.rs`).
//!
//! A format is named here once. Whatever must handle every format (the
//! writers in `output`, `is_own_file`, the summary's `Files`, replay, the
//! HTTP API's file list) matches on it exhaustively or walks
//! [`OutputFormat::ALL`], which the build checks against the variants: a
//! new format is one variant here and its writer, and the compiler names
//! every match to extend.

use super::sinks::AqdefSinkConfig;
use super::{Config, Problem};
use crate::verdict::{CheckKey, Tolerance};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// The kinds of file in a result directory, in the order they are
/// written: the worker's record of the grid, then `write_result_dir`'s
/// sequence, then the failure record a grid without a result gets instead.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputFormat {
    /// `grid.json`: the daemon's record of the grid (identity, times,
    /// counters), read by replay and the history.
    GridJson,
    /// `scan.csv`: the grid's points as measured, which a result can be
    /// reproduced from.
    ScanCsv,
    /// `points.csv`: per node the residual and its filtered parts.
    PointsCsv,
    /// The figures (`[plots]`): `residual`, `smooth_<λc>`, `rough_<λc>` and
    /// `surface_3d`, as PNG and, with `[plots] svg`, SVG.
    Figures,
    /// `result.json`: the result record.
    ResultJson,
    /// The QIF 3.0 Results document, `[qif] file`.
    Qif,
    /// The Q-DAS AQDEF (DFQ) file, `[aqdef] file`.
    Dfq,
    /// `failure.json`: a grid without a result, and why.
    FailureJson,
}

/// `result.json`.
pub const RESULT_JSON: &str = "result.json";
/// `failure.json`.
pub const FAILURE_JSON: &str = "failure.json";
/// `points.csv`.
pub const POINTS_CSV: &str = "points.csv";
/// `scan.csv`.
pub const SCAN_CSV: &str = "scan.csv";
/// `grid.json`.
pub const GRID_JSON: &str = "grid.json";

/// Who writes a format's files.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Writer {
    /// `output::write_result_dir`, for `freeformd process` and the daemon
    /// alike.
    ResultDir,
    /// The daemon's worker, around it: the grid's own files, and the
    /// failure record.
    Worker,
}

/// How a format's files are named.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FileName<'a> {
    /// One file of this name.
    One(&'a str),
    /// The figures, every name [`is_figure_name`] takes.
    Figures,
}

impl OutputFormat {
    /// Every format, in the order they are written (checked against the
    /// variants when the crate is compiled: `every_format_is_in_all`).
    pub const ALL: [OutputFormat; 8] = [
        OutputFormat::GridJson,
        OutputFormat::ScanCsv,
        OutputFormat::PointsCsv,
        OutputFormat::Figures,
        OutputFormat::ResultJson,
        OutputFormat::Qif,
        OutputFormat::Dfq,
        OutputFormat::FailureJson,
    ];

    /// The name of a format named alike in every configuration.
    pub(crate) const fn fixed_name(self) -> Option<&'static str> {
        match self {
            OutputFormat::GridJson => Some(GRID_JSON),
            OutputFormat::ScanCsv => Some(SCAN_CSV),
            OutputFormat::PointsCsv => Some(POINTS_CSV),
            OutputFormat::ResultJson => Some(RESULT_JSON),
            OutputFormat::FailureJson => Some(FAILURE_JSON),
            OutputFormat::Figures | OutputFormat::Qif | OutputFormat::Dfq => None,
        }
    }

    /// Its files' names with `cfg`; `None` when `cfg` lacks its table (no
    /// `[qif]`: no QIF document, and no name for one).
    pub fn file_name(self, cfg: &Config) -> Option<FileName<'_>> {
        match self {
            OutputFormat::Figures => Some(FileName::Figures),
            OutputFormat::Qif => cfg.qif.as_ref().map(|q| FileName::One(q.file.as_str())),
            OutputFormat::Dfq => cfg.aqdef.as_ref().map(|a| FileName::One(a.file.as_str())),
            OutputFormat::GridJson
            | OutputFormat::ScanCsv
            | OutputFormat::PointsCsv
            | OutputFormat::ResultJson
            | OutputFormat::FailureJson => self.fixed_name().map(FileName::One),
        }
    }

    /// Its one file's name with `cfg` (`None` for the figures, and for a
    /// format `cfg` has no table for).
    pub(crate) fn one_name(self, cfg: &Config) -> Option<&str> {
        match self.file_name(cfg)? {
            FileName::One(name) => Some(name),
            FileName::Figures => None,
        }
    }

    /// Whether `name` is one of its files with `cfg`.
    pub fn names(self, name: &str, cfg: &Config) -> bool {
        match self.file_name(cfg) {
            Some(FileName::One(n)) => n == name,
            Some(FileName::Figures) => is_figure_name(name),
            None => false,
        }
    }

    pub const fn writer(self) -> Writer {
        match self {
            OutputFormat::PointsCsv
            | OutputFormat::Figures
            | OutputFormat::ResultJson
            | OutputFormat::Qif
            | OutputFormat::Dfq => Writer::ResultDir,
            OutputFormat::GridJson | OutputFormat::ScanCsv | OutputFormat::FailureJson => {
                Writer::Worker
            }
        }
    }

    /// What messages call it ("QIF regenerated").
    pub const fn title(self) -> &'static str {
        match self {
            OutputFormat::GridJson => "grid.json",
            OutputFormat::ScanCsv => "scan.csv",
            OutputFormat::PointsCsv => "points.csv",
            OutputFormat::Figures => "figures",
            OutputFormat::ResultJson => "result.json",
            OutputFormat::Qif => "QIF",
            OutputFormat::Dfq => "AQDEF file",
            OutputFormat::FailureJson => "failure.json",
        }
    }
}

/// Whether [`OutputFormat::ALL`] holds `f` (`==` is not const).
const fn in_all(f: OutputFormat) -> bool {
    let mut i = 0;
    while i < OutputFormat::ALL.len() {
        if OutputFormat::ALL[i] as u8 == f as u8 {
            return true;
        }
        i += 1;
    }
    false
}

/// The match is exhaustive, so a new format needs an arm here, and each
/// arm's `const` block fails the build unless [`OutputFormat::ALL`] holds
/// its variant. The blocks are evaluated whichever arm runs: the constant
/// below makes `cargo check` (and clippy) evaluate them too.
const fn every_format_is_in_all(f: OutputFormat) {
    use OutputFormat as F;
    match f {
        F::GridJson => const { assert!(in_all(F::GridJson), "ALL lacks GridJson") },
        F::ScanCsv => const { assert!(in_all(F::ScanCsv), "ALL lacks ScanCsv") },
        F::PointsCsv => const { assert!(in_all(F::PointsCsv), "ALL lacks PointsCsv") },
        F::Figures => const { assert!(in_all(F::Figures), "ALL lacks Figures") },
        F::ResultJson => const { assert!(in_all(F::ResultJson), "ALL lacks ResultJson") },
        F::Qif => const { assert!(in_all(F::Qif), "ALL lacks Qif") },
        F::Dfq => const { assert!(in_all(F::Dfq), "ALL lacks Dfq") },
        F::FailureJson => const { assert!(in_all(F::FailureJson), "ALL lacks FailureJson") },
    }
}

const _: () = every_format_is_in_all(OutputFormat::GridJson);

/// Whether `name` is one of the figures written with every result
/// (`residual`, `smooth_<λc>`, `rough_<λc>`, `surface_3d` as PNG and SVG).
pub fn is_figure_name(name: &str) -> bool {
    [".png", ".svg"].iter().any(|x| name.ends_with(x))
        && ["residual", "smooth_", "rough_", "surface_3d"]
            .iter()
            .any(|p| name.starts_with(p))
}

/// Not a format's name but taken all the same: the instance lock's.
const LOCK: &str = "lock";

/// Why `name` cannot be a file inside a result directory, if it cannot: it
/// must be a plain name (no separator, not `.` or `..`, no NUL), at most
/// 255 bytes, and not one of the files freeformd writes (the figures
/// included).
pub(crate) fn plain_file_name_problem(name: &str) -> Option<String> {
    if name.is_empty() || name == "." || name == ".." {
        return Some(format!("{name:?} is not a file name"));
    }
    if name.contains(['/', '\\', '\0']) {
        return Some(format!(
            "{name:?} must be a plain file name inside the result directory (no path separators)"
        ));
    }
    if name.len() > 255 {
        return Some("a file name is at most 255 bytes".into());
    }
    let reserved = name == LOCK
        || OutputFormat::ALL
            .iter()
            .any(|f| f.fixed_name() == Some(name));
    if reserved || is_figure_name(name) || name.starts_with('.') {
        return Some(format!(
            "{name:?} is a file freeformd writes itself (or a hidden temporary); choose another name"
        ));
    }
    None
}

/// `[qif]`: present = a QIF document is written with every result.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct QifConfig {
    /// File name inside the result directory.
    #[serde(default = "default_file")]
    pub file: String,
}

fn default_file() -> String {
    "result.qif".into()
}

impl QifConfig {
    pub(super) fn problem(&self) -> Problem {
        plain_file_name_problem(&self.file).map(|m| ("qif", "file", m))
    }
}

/// `[aqdef]`: present = a Q-DAS AQDEF file (DFQ) is written with every
/// result. The table's keys are the DFQ's, but for `dir`, the aqdef sink's
/// ([`AqdefSinkConfig`]): users write one table, the code reads the two
/// parts apart ([`AqdefTable`] is the table as written).
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(from = "AqdefTable", into = "AqdefTable")]
pub struct AqdefConfig {
    /// File name inside the result directory.
    pub file: String,
    /// K1001, the part number.
    pub part_number: String,
    /// K1002, the part description.
    pub(crate) part_description: String,
    /// Put before every default characteristic number (K2001).
    pub(crate) number_prefix: String,
    /// Every reported parameter is a characteristic, not only the limited
    /// ones.
    pub all_parameters: bool,
    /// Number (K2001) and description (K2002) per characteristic, keyed by
    /// its name as result.json's checks spell it ("fit RMS",
    /// "roughness Sa at 0.8 mm").
    pub characteristics: BTreeMap<String, AqdefCharacteristic>,
    /// `dir`: the import folder each DFQ is copied into (absent: no sink).
    pub sink: Option<AqdefSinkConfig>,
}

/// `[aqdef]` as users write it (and as result.json echoes it).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
struct AqdefTable {
    #[serde(default = "default_dfq_file")]
    file: String,
    #[serde(default = "default_part_number")]
    part_number: String,
    #[serde(default = "default_part_description")]
    part_description: String,
    #[serde(default)]
    number_prefix: String,
    #[serde(default)]
    all_parameters: bool,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    characteristics: BTreeMap<String, AqdefCharacteristic>,
    /// A folder each result's DFQ is copied into (atomically, at least
    /// once): the queued `aqdef` sink.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    dir: Option<PathBuf>,
}

impl From<AqdefTable> for AqdefConfig {
    fn from(t: AqdefTable) -> AqdefConfig {
        AqdefConfig {
            file: t.file,
            part_number: t.part_number,
            part_description: t.part_description,
            number_prefix: t.number_prefix,
            all_parameters: t.all_parameters,
            characteristics: t.characteristics,
            sink: t.dir.map(|dir| AqdefSinkConfig { dir }),
        }
    }
}

impl From<AqdefConfig> for AqdefTable {
    fn from(a: AqdefConfig) -> AqdefTable {
        AqdefTable {
            file: a.file,
            part_number: a.part_number,
            part_description: a.part_description,
            number_prefix: a.number_prefix,
            all_parameters: a.all_parameters,
            characteristics: a.characteristics,
            dir: a.sink.map(|s| s.dir),
        }
    }
}

/// `[aqdef.characteristics."<name>"]`.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AqdefCharacteristic {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub number: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
}

fn default_dfq_file() -> String {
    "result.dfq".into()
}
fn default_part_number() -> String {
    "FREEFORM".into()
}
fn default_part_description() -> String {
    "freeform surface".into()
}

/// Longest K1001 (part number).
pub(crate) const AQDEF_PART_NUMBER_MAX: usize = 30;
/// Longest K1002 (part description) and K2002 (characteristic description).
pub(crate) const AQDEF_DESCRIPTION_MAX: usize = 80;
/// Longest K2001 (characteristic number).
pub(crate) const AQDEF_NUMBER_MAX: usize = 20;

/// Why `text` cannot be an AQDEF text field of at most `max` characters:
/// the file is ISO 8859-1 and one field per line, so only printable Latin-1
/// characters (no control characters, which include the value separators
/// 0x0F and 0x14).
pub fn aqdef_text_problem(text: &str, max: usize) -> Option<String> {
    if let Some(c) = text.chars().find(|&c| c as u32 > 0xFF) {
        return Some(format!(
            "{text:?}: {c:?} is not in ISO 8859-1, the character set of AQDEF files"
        ));
    }
    if text.chars().any(|c| c.is_control()) {
        return Some(format!("{text:?} holds a control character"));
    }
    if text.chars().count() > max {
        return Some(format!("{text:?} is longer than {max} characters"));
    }
    None
}

impl AqdefConfig {
    /// The characteristics of every DFQ, in file order: each check
    /// `tolerance` can make (a limit), or with `all_parameters` every
    /// reported number, over the cut-offs `cutoffs`. The set depends on the
    /// configuration only, so a characteristic keeps its number (K2001)
    /// from part to part.
    pub fn keys(&self, tolerance: &Tolerance, cutoffs: &[f64]) -> Vec<CheckKey> {
        CheckKey::all(cutoffs)
            .into_iter()
            .filter(|k| self.all_parameters || tolerance.limit(*k).is_some())
            .collect()
    }

    /// K2001 of `key`: the configured number, or the prefix and the key's
    /// code (`FIT-RMS`, `R-Sa-0.8`).
    pub fn number(&self, key: CheckKey) -> String {
        self.characteristics
            .get(&key.display())
            .and_then(|c| c.number.clone())
            .unwrap_or_else(|| format!("{}{}", self.number_prefix, key.code()))
    }

    /// K2002 of `key`: the configured description, or the check's name.
    pub fn description(&self, key: CheckKey) -> String {
        self.characteristics
            .get(&key.display())
            .and_then(|c| c.description.clone())
            .unwrap_or_else(|| key.display())
    }

    /// Problems that need the cut-offs and limits: names that are no
    /// characteristic, numbers too long or given twice.
    pub(super) fn characteristics_problem(
        &self,
        tolerance: &Tolerance,
        cutoffs: &[f64],
    ) -> Problem {
        let possible: Vec<String> = CheckKey::all(cutoffs).iter().map(|k| k.display()).collect();
        if let Some(name) = self.characteristics.keys().find(|n| !possible.contains(n)) {
            return Some((
                "aqdef",
                "characteristics",
                format!(
                    "{name:?} is not a characteristic: the names are those of result.json's checks, \"form max |residual|\", \"fit RMS\", \"roughness Sa at {} mm\", ... over [filter] cutoffs_mm",
                    cutoffs.first().copied().unwrap_or(0.8)
                ),
            ));
        }
        let mut seen = BTreeMap::new();
        for k in self.keys(tolerance, cutoffs) {
            let n = self.number(k);
            if let Some(m) = aqdef_text_problem(&n, AQDEF_NUMBER_MAX) {
                return Some(("aqdef", "number_prefix", m));
            }
            if let Some(other) = seen.insert(n.clone(), k.display()) {
                return Some((
                    "aqdef",
                    "characteristics",
                    format!("{:?} and {other:?} have the same number {n:?}", k.display()),
                ));
            }
        }
        None
    }

    /// Problems of the table on its own (the characteristic names are
    /// checked with the cut-offs, in `Config`).
    pub(super) fn problem(&self) -> Problem {
        if let Some(m) = plain_file_name_problem(&self.file) {
            return Some(("aqdef", "file", m));
        }
        if self.part_number.is_empty() {
            return Some(("aqdef", "part_number", "must not be empty".into()));
        }
        if let Some(m) = aqdef_text_problem(&self.part_number, AQDEF_PART_NUMBER_MAX) {
            return Some(("aqdef", "part_number", m));
        }
        if let Some(m) = aqdef_text_problem(&self.part_description, AQDEF_DESCRIPTION_MAX) {
            return Some(("aqdef", "part_description", m));
        }
        if let Some(m) = aqdef_text_problem(&self.number_prefix, AQDEF_NUMBER_MAX) {
            return Some(("aqdef", "number_prefix", m));
        }
        self.characteristics
            .values()
            .find_map(AqdefCharacteristic::problem)
            .map(|m| ("aqdef", "characteristics", m))
            .or_else(|| self.sink.as_ref().and_then(AqdefSinkConfig::problem))
    }
}

impl AqdefCharacteristic {
    fn problem(&self) -> Option<String> {
        if let Some(n) = &self.number {
            if n.is_empty() {
                return Some("a characteristic number must not be empty".into());
            }
            if let Some(m) = aqdef_text_problem(n, AQDEF_NUMBER_MAX) {
                return Some(m);
            }
        }
        let d = self.description.as_deref()?;
        aqdef_text_problem(d, AQDEF_DESCRIPTION_MAX)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_format_has_its_place_in_the_writing_order() {
        for (i, f) in OutputFormat::ALL.iter().enumerate() {
            assert_eq!(
                OutputFormat::ALL.iter().position(|g| g == f),
                Some(i),
                "{f:?} twice"
            );
        }
        let order = |f| OutputFormat::ALL.iter().position(|g| *g == f);
        // points.csv before result.json (its write time is in it), the
        // record before the documents made from it.
        assert!(order(OutputFormat::PointsCsv) < order(OutputFormat::ResultJson));
        assert!(order(OutputFormat::ResultJson) < order(OutputFormat::Qif));
        assert!(order(OutputFormat::ResultJson) < order(OutputFormat::Dfq));
    }

    #[test]
    fn a_format_names_its_files_only_when_configured() {
        let mut cfg = Config::default();
        assert_eq!(OutputFormat::Qif.file_name(&cfg), None);
        assert!(!OutputFormat::Dfq.names("result.dfq", &cfg));
        cfg.qif = Some(QifConfig {
            file: "part.qif".into(),
        });
        assert_eq!(OutputFormat::Qif.one_name(&cfg), Some("part.qif"));
        assert!(OutputFormat::Figures.names("rough_0.8.svg", &cfg));
        assert_eq!(OutputFormat::Figures.one_name(&cfg), None);
        assert!(OutputFormat::ResultJson.names("result.json", &cfg));
    }

    #[test]
    fn the_aqdef_table_reads_and_echoes_as_users_write_it() {
        let text = "file = \"p.dfq\"\npart_number = \"P-1\"\ndir = \"/srv/qdas\"\n";
        let a: AqdefConfig = toml::from_str(text).unwrap();
        assert_eq!(
            a.sink.as_ref().map(|s| s.dir.as_path()),
            Some("/srv/qdas".as_ref())
        );
        let echo = serde_json::to_value(&a).unwrap();
        let keys: Vec<&str> = echo
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        assert_eq!(
            keys,
            [
                "file",
                "part_number",
                "part_description",
                "number_prefix",
                "all_parameters",
                "dir"
            ]
        );
        assert!(toml::from_str::<AqdefConfig>("sink = 1\n").is_err());
    }
}

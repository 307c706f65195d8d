//! `[folder]`: the watched export folder (`transport = "folder"`), where a
//! measuring program (Calypso, PC-DMIS, ...) writes one result file per
//! program run.
//!
//! The keys say which files are taken (`pattern`), how they are read
//! (`format` and the CSV keys), when a file is complete (`settle_ms`), and
//! where it goes afterwards (`archive`, `rejected`). `format` is a closed
//! enum: a format this build cannot read is refused at load with the key's
//! line, not discovered at the first file.

use super::instrument::{Decimal, Separator};
use super::Problem;
use crate::protocol::cmml::ScanOrder;
use crate::protocol::part::{PartId, PartSource, Serial};
use crate::scan::CsvOptions;
use serde::{Deserialize, Deserializer, Serialize};
use std::path::{Path, PathBuf};

/// `format = "csv" | "qif"`: what the files in the folder hold. A new format is a
/// variant here and one arm where the folder source reads a file.
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum FolderFormat {
    /// A CSV as `freeformd process` reads it (`i,j,x,y,z`, or `x,y,z` with
    /// `lattice`).
    #[default]
    Csv,
    /// A QIF 3.0 Results document as `freeformd process` reads it (its
    /// point sets or point features, on `lattice` when it does not say its
    /// own).
    Qif,
}

impl FolderFormat {
    /// The pattern's default: the file names this format has.
    fn default_pattern(self) -> &'static str {
        match self {
            FolderFormat::Csv => "*.csv",
            FolderFormat::Qif => "*.qif",
        }
    }
}

/// `[folder]`.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FolderConfig {
    /// The folder the measuring program writes into.
    pub path: PathBuf,
    /// Glob of the file names taken (others are left alone); default by
    /// format (`*.csv`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pattern: Option<String>,
    #[serde(default, deserialize_with = "known_format")]
    pub format: FolderFormat,
    /// A file is taken once its writer closed it and it then stayed still
    /// this long; where no close can be heard (NFS, SMB), once its size
    /// and mtime have not changed for this long. A file renamed into the
    /// folder is taken at once; an empty file never.
    #[serde(default = "default_settle")]
    pub settle_ms: u64,
    /// How often the folder is listed again, for file systems whose
    /// changes inotify does not see (NFS, SMB/CIFS mounts).
    #[serde(default = "default_rescan")]
    pub(crate) rescan_ms: u64,
    /// Where processed files go (`<grid id>-<name>`); default
    /// `<path>/archive`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub archive: Option<PathBuf>,
    /// Where unreadable files go, each with `<name>.reason.txt`; default
    /// `<path>/rejected`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rejected: Option<PathBuf>,
    /// CSV: "auto" (`,` `;` or tab, from the header) or one of them.
    #[serde(default)]
    pub separator: Separator,
    /// CSV: "." or ","; detected from the file when not set.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decimal: Option<Decimal>,
    /// `[nu, nv]` of files without i, j columns (x, y, z in scan order).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lattice: Option<[u32; 2]>,
    /// "raster" or "serpentine": how those rows fill the lattice.
    #[serde(default = "default_order")]
    pub order: ScanOrder,
    /// A regular expression on the file name whose group `serial` is the
    /// part's serial (`^(?P<serial>[A-Z0-9-]+)_`); none: no serial.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub part_pattern: Option<String>,
}

fn default_settle() -> u64 {
    2000
}
fn default_rescan() -> u64 {
    2000
}
fn default_order() -> ScanOrder {
    ScanOrder::Raster
}

/// `format`, with a sentence naming the value for one this build does
/// not read.
fn known_format<'de, D: Deserializer<'de>>(d: D) -> Result<FolderFormat, D::Error> {
    use serde::de::value::{Error, StrDeserializer};
    let s = String::deserialize(d)?;
    FolderFormat::deserialize(StrDeserializer::<Error>::new(&s)).map_err(|e| {
        serde::de::Error::custom(format!(
            "format {s:?} is not one this build of freeformd reads ({e})"
        ))
    })
}

/// Shortest settle and rescan interval: below it a file being copied over
/// a network share is likely taken between two writes.
pub(crate) const MIN_SETTLE_MS: u64 = 100;

impl FolderConfig {
    /// The glob of the files taken.
    pub fn pattern(&self) -> &str {
        self.pattern
            .as_deref()
            .unwrap_or(self.format.default_pattern())
    }

    pub(crate) fn archive_dir(&self) -> PathBuf {
        self.archive
            .clone()
            .unwrap_or_else(|| self.path.join("archive"))
    }

    pub(crate) fn rejected_dir(&self) -> PathBuf {
        self.rejected
            .clone()
            .unwrap_or_else(|| self.path.join("rejected"))
    }

    /// How a CSV file is read.
    pub fn csv_options(&self) -> CsvOptions {
        CsvOptions {
            separator: self.separator.char(),
            decimal: self.decimal.map(Decimal::char),
            lattice: self.lattice.map(|[nu, nv]| (nu as usize, nv as usize)),
            order: self.order,
        }
    }

    /// Relative paths against the configuration file's directory.
    pub(super) fn resolve_paths(&mut self, abs: impl Fn(&mut PathBuf)) {
        abs(&mut self.path);
        for p in [&mut self.archive, &mut self.rejected]
            .into_iter()
            .flatten()
        {
            abs(p);
        }
    }

    /// The part a file of this name is: its serial from `part_pattern`
    /// (none when there is no pattern or the name does not match), or a
    /// sentence naming the file when the group holds no valid serial.
    pub fn part_of(&self, file_name: &str) -> Result<PartId, String> {
        let none = PartId::new(None, PartSource::File);
        let Some(re) = self.part_regex() else {
            return Ok(none);
        };
        let Some(m) = re.captures(file_name).and_then(|c| c.name("serial")) else {
            return Ok(none);
        };
        let from = format!("the file name {:?}", file_name);
        Serial::parse(m.as_str(), &from).map(|s| PartId::new(Some(s), PartSource::File))
    }

    fn part_regex(&self) -> Option<regex::Regex> {
        regex::Regex::new(self.part_pattern.as_deref()?).ok()
    }

    fn part_pattern_problem(&self) -> Problem {
        let p = self.part_pattern.as_deref()?;
        match regex::Regex::new(p) {
            Err(e) => Some((
                "folder",
                "part_pattern",
                format!("{p:?} is not a regular expression: {e}"),
            )),
            Ok(re) if !re.capture_names().any(|n| n == Some("serial")) => Some((
                "folder",
                "part_pattern",
                format!("{p:?} has no group named serial: write (?P<serial>...)"),
            )),
            Ok(_) => None,
        }
    }

    pub(super) fn problem(&self) -> Problem {
        if let Some(p) = self.part_pattern_problem() {
            return Some(p);
        }
        if let Err(e) = glob::Pattern::new(self.pattern()) {
            return Some((
                "folder",
                "pattern",
                format!("{:?} is not a file-name pattern: {e}", self.pattern()),
            ));
        }
        if self.pattern().contains('/') {
            return Some((
                "folder",
                "pattern",
                "matches file names in the folder and cannot contain \"/\"".into(),
            ));
        }
        for (key, v) in [("settle_ms", self.settle_ms), ("rescan_ms", self.rescan_ms)] {
            if v < MIN_SETTLE_MS {
                return Some((
                    "folder",
                    key,
                    format!("{v} ms is shorter than the {MIN_SETTLE_MS} ms a file needs to settle"),
                ));
            }
        }
        self.place_problem().or_else(|| self.csv_problem())
    }

    /// Archive and rejected files must leave the watched folder itself, or
    /// they would be taken again.
    fn place_problem(&self) -> Problem {
        for (key, dir) in [
            ("archive", self.archive_dir()),
            ("rejected", self.rejected_dir()),
        ] {
            if same_dir(&dir, &self.path) {
                return Some((
                    "folder",
                    key,
                    format!(
                        "{} is the watched folder itself; files moved there would be taken again",
                        dir.display()
                    ),
                ));
            }
        }
        None
    }

    fn csv_problem(&self) -> Problem {
        if let Separator::Char(c) = self.separator {
            if ![',', ';', '\t'].contains(&c) {
                return Some((
                    "folder",
                    "separator",
                    format!("{c:?} is not a CSV separator: use \"auto\", \",\", \";\" or \"\\t\""),
                ));
            }
            if c == ',' && self.decimal == Some(Decimal::Comma) {
                return Some((
                    "folder",
                    "separator",
                    "\",\" cannot be both the separator and the decimal mark (decimal = \",\")"
                        .into(),
                ));
            }
        }
        match self.lattice {
            Some([nu, nv]) if nu < 2 || nv < 2 => Some((
                "folder",
                "lattice",
                format!("lattice [{nu}, {nv}] needs at least 2 nodes per direction"),
            )),
            Some([nu, nv]) if nu as u64 * nv as u64 > crate::scan::MAX_NODES as u64 => Some((
                "folder",
                "lattice",
                format!(
                    "lattice [{nu}, {nv}] has more than the {} nodes a scan may have",
                    crate::scan::MAX_NODES
                ),
            )),
            _ => None,
        }
    }
}

/// Whether `a` and `b` name one directory (lexically, trailing `/` and
/// `.` aside).
fn same_dir(a: &Path, b: &Path) -> bool {
    super::lexically_normal(a) == super::lexically_normal(b)
}

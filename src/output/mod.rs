//! Layer 3: what a processed scan leaves behind. [`write_result_dir`] is
//! the one sequence that fills a result directory (points.csv → verdict →
//! result.json → figures → QIF → DFQ), shared by `freeformd process`, the
//! daemon's worker and `freeformd replay`; [`record`] holds the typed
//! records every consumer reads.

pub mod aqdef;
pub mod plots;
pub mod qif;
pub mod record;
pub mod report;

use crate::config::Config;
use crate::pipeline::Processed;
use crate::util::fs::{write_atomic, write_atomic_parts, write_json_atomic};
use record::{GridInfo, InputInfo, ResultRecord};
use std::fmt;
use std::path::Path;
use std::time::Instant;

/// One processed scan to write.
pub struct Job<'a> {
    pub processed: &'a Processed,
    pub cfg: &'a Config,
    pub input: InputInfo,
    /// Measured fraction of the lattice (for the verdict's min_coverage).
    pub coverage: f64,
    /// The daemon's identity of the grid; `None` for `freeformd process`.
    pub grid: Option<GridInfo>,
    /// Time spent reading the input (ms).
    pub read_ms: f64,
    /// When the job began: `timings_ms.total` is measured from here.
    pub started: Instant,
    /// Record points.csv's write time in `timings_ms.write`.
    pub time_the_write: bool,
    /// The figures' title: instrument and grid (the verdict is added).
    pub title: (String, String),
}

/// What was written.
pub struct Written {
    /// The record as written; its verdict, judged here, has checks that
    /// carry their keys.
    pub record: ResultRecord,
    /// Why there are no figures (figures are for people: a missing font
    /// never costs a result).
    pub plots_error: Option<String>,
}

/// A file that could not be written.
#[derive(Debug)]
pub struct WriteError {
    pub file: String,
    pub error: std::io::Error,
}

impl fmt::Display for WriteError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "cannot write {}: {}", self.file, self.error)
    }
}

impl std::error::Error for WriteError {}

fn io(file: &str) -> impl FnOnce(std::io::Error) -> WriteError + '_ {
    move |error| WriteError {
        file: file.to_string(),
        error,
    }
}

/// Writes points.csv, result.json, the figures (if enabled), the QIF
/// document and the AQDEF file (if configured) into `dir`, which must exist.
pub fn write_result_dir(dir: &Path, job: Job<'_>) -> Result<Written, WriteError> {
    let p = job.processed;
    let cfg = job.cfg;
    let t0 = Instant::now();
    write_atomic_parts(&dir.join("points.csv"), &report::points_csv(p))
        .map_err(io("points.csv"))?;
    let write_ms = t0.elapsed().as_secs_f64() * 1e3;
    let verdict = crate::verdict::judge(p, job.coverage, &cfg.tolerance);
    let total_ms = job.started.elapsed().as_secs_f64() * 1e3;
    let mut record = ResultRecord::new(p, cfg, &job.input, &verdict, job.read_ms, total_ms);
    if job.time_the_write {
        record.timings_ms.write = Some(write_ms);
    }
    record.grid = job.grid;
    let plots_error = if cfg.plots.enabled {
        let labels = plots::Labels {
            instrument: job.title.0,
            grid: job.title.1,
            verdict: record.verdict.status.as_str().to_string(),
            svg: cfg.plots.svg_for(p.nodes.len()),
        };
        plots::write_plots(dir, p, &labels, &cfg.plots.font).err()
    } else {
        None
    };
    write_json_atomic(&dir.join("result.json"), &record).map_err(io("result.json"))?;
    if let Some(q) = &cfg.qif {
        write_qif(dir, &q.file, &record, &record.verdict, p, &cfg.tolerance)?;
    }
    if cfg.aqdef.is_some() {
        write_dfq(dir, &record, cfg)?;
    }
    Ok(Written {
        record,
        plots_error,
    })
}

/// Whether `name` is a file [`write_result_dir`] writes with `cfg` (the
/// configured QIF and AQDEF names included).
pub fn is_own_file(name: &str, cfg: &Config) -> bool {
    crate::config::is_figure_name(name)
        || matches!(name, "result.json" | "points.csv")
        || cfg.qif.as_ref().is_some_and(|q| q.file == name)
        || cfg.aqdef.as_ref().is_some_and(|a| a.file == name)
}

/// [`write_result_dir`] for `freeformd process --out DIR`: everything is
/// written into a temporary sibling of `out` and renamed into place, so a
/// failed run leaves nothing behind and a rerun leaves only its own files.
/// An existing `out` is replaced only if it holds nothing but files of an
/// earlier run; anything else is refused, never deleted.
pub fn replace_result_dir(out: &Path, job: Job<'_>) -> Result<Written, String> {
    let cfg = job.cfg;
    let foreign: Vec<String> = crate::util::fs::visible_entries(out)
        .map_err(|e| format!("cannot read the output directory: {e}"))?
        .iter()
        .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .filter(|n| !is_own_file(n, cfg))
        .collect();
    if !foreign.is_empty() {
        return Err(format!(
            "the output directory holds files freeformd did not write ({}); give --out a new or empty directory",
            foreign.join(", ")
        ));
    }
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = out
        .file_name()
        .map_or("out".into(), |n| n.to_string_lossy().into_owned());
    let pid = std::process::id();
    let tmp = parent.join(format!(".{name}.tmp-{pid}"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| format!("cannot create {}: {e}", tmp.display()))?;
    let written = match write_result_dir(&tmp, job) {
        Ok(w) => w,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e.to_string());
        }
    };
    swap_into_place(&tmp, out, &parent.join(format!(".{name}.old-{pid}"))).map_err(|e| {
        let _ = std::fs::remove_dir_all(&tmp);
        format!("cannot move the results into place: {e}")
    })?;
    Ok(written)
}

/// Renames `tmp` to `out`, moving an existing `out` to `old` first and
/// removing it after.
fn swap_into_place(tmp: &Path, out: &Path, old: &Path) -> std::io::Result<()> {
    let had_old = out.exists();
    if had_old {
        std::fs::rename(out, old)?;
    }
    if let Err(e) = std::fs::rename(tmp, out) {
        if had_old {
            let _ = std::fs::rename(old, out);
        }
        return Err(e);
    }
    if had_old {
        std::fs::remove_dir_all(old)?;
    }
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty());
    crate::util::fs::sync_dir(parent.unwrap_or(Path::new(".")))
}

/// Writes the QIF document of `record` as `dir/file`.
pub fn write_qif(
    dir: &Path,
    file: &str,
    record: &ResultRecord,
    verdict: &crate::verdict::Verdict,
    p: &Processed,
    tolerance: &crate::verdict::Tolerance,
) -> Result<(), WriteError> {
    let doc = qif::document(record, verdict, p, tolerance);
    write_atomic(&dir.join(file), doc.as_bytes()).map_err(io(file))
}

/// Writes the AQDEF file of `record` into `dir` (its name is the result's
/// key), as `[aqdef] file`; nothing without `[aqdef]`.
pub fn write_dfq(dir: &Path, record: &ResultRecord, cfg: &Config) -> Result<(), WriteError> {
    let Some(a) = &cfg.aqdef else {
        return Ok(());
    };
    let chars = aqdef::characteristics(record, a, &cfg.tolerance, &cfg.filter.cutoffs_mm);
    let key = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let g = record.grid.as_ref();
    let now = crate::util::time::iso8601(crate::util::time::now_ms());
    let when = aqdef::date_time(g.map_or(now.as_str(), |g| g.ended.as_str()))
        .or_else(|| aqdef::date_time(&now))
        .unwrap_or_default();
    let part = aqdef::Part {
        when,
        part_id: g.map(|_| key.as_str()),
        instrument: g.map(|g| (g.instrument.as_str(), g.device_id.as_str())),
    };
    let bytes = aqdef::dfq(a, &chars, &part);
    write_atomic(&dir.join(&a.file), &bytes).map_err(io(&a.file))
}

//! Layer 3: what a processed scan leaves behind. [`write_result_dir`] is
//! the one sequence that fills a result directory, format by format in the
//! order of `config::OutputFormat::ALL` (points.csv → figures → result.json
//! → QIF → DFQ, the record judged first), shared by `freeformd process`,
//! the daemon's worker and `freeformd replay`; [`record`] holds the typed
//! records every consumer reads.

pub mod aqdef;
pub mod plots;
pub mod qif;
pub mod record;
pub mod report;

use crate::config::{Config, OutputFormat, Writer, POINTS_CSV, RESULT_JSON};
use crate::pipeline::Processed;
use crate::util::fs::{write_atomic, write_atomic_with, write_json_atomic};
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
    /// The part measured (a trigger's, a device's or a file name's serial;
    /// `process --part`); `None`: result.json has no `part`.
    pub part: Option<crate::protocol::part::PartId>,
    /// What the acquisition says about how the scan was measured:
    /// result.json's first `warnings`, before the processing's.
    pub warnings: Vec<String>,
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
pub(crate) struct WriteError {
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

/// Writes the result's files into `dir`, which must exist: every format
/// [`Writer::ResultDir`] writes that `cfg` asks for, in the order of
/// [`OutputFormat::ALL`] (points.csv, the figures if enabled, result.json,
/// the QIF document and the AQDEF file if configured).
pub(crate) fn write_result_dir(dir: &Path, job: Job<'_>) -> Result<Written, WriteError> {
    let p = job.processed;
    let cfg = job.cfg;
    let verdict = crate::verdict::judge(p, job.coverage, &cfg.tolerance);
    let mut record = ResultRecord::new(p, cfg, &job.input, &verdict, job.read_ms, 0.0);
    record.grid = job.grid;
    record.part = job.part;
    record.warnings.splice(0..0, job.warnings);
    let mut writing = Writing {
        dir,
        p,
        cfg,
        record,
        started: job.started,
        time_the_write: job.time_the_write,
        title: job.title,
        plots_error: None,
    };
    for format in OutputFormat::ALL {
        writing.write(format)?;
    }
    Ok(Written {
        record: writing.record,
        plots_error: writing.plots_error,
    })
}

/// [`write_result_dir`] under way: the record, judged, and what its
/// formats are made from.
struct Writing<'a> {
    dir: &'a Path,
    p: &'a Processed,
    cfg: &'a Config,
    record: ResultRecord,
    started: Instant,
    time_the_write: bool,
    title: (String, String),
    plots_error: Option<String>,
}

impl Writing<'_> {
    /// Writes `format`'s files if `cfg` asks for them (the worker's own
    /// formats are not written here).
    fn write(&mut self, format: OutputFormat) -> Result<(), WriteError> {
        let (dir, cfg) = (self.dir, self.cfg);
        match format {
            OutputFormat::PointsCsv => self.points_csv_and_figures(),
            // Drawn beside points.csv.
            OutputFormat::Figures => Ok(()),
            OutputFormat::ResultJson => {
                write_json_atomic(&dir.join(RESULT_JSON), &self.record).map_err(io(RESULT_JSON))
            }
            OutputFormat::Qif => match &cfg.qif {
                Some(q) => {
                    let r = &self.record;
                    write_qif(dir, &q.file, r, &r.verdict, self.p, &cfg.tolerance)
                }
                None => Ok(()),
            },
            OutputFormat::Dfq => write_dfq(dir, &self.record, cfg),
            OutputFormat::GridJson | OutputFormat::ScanCsv | OutputFormat::FailureJson => Ok(()),
        }
    }

    /// points.csv and, beside it, the figures if enabled: the figures are
    /// drawn while points.csv is formatted and synced (both only read the
    /// result; at 10⁶ nodes each takes about half a second), and
    /// result.json still comes after both. `timings_ms.total` runs to the
    /// end of points.csv, and with `time_the_write` its write time is
    /// `timings_ms.write`.
    fn points_csv_and_figures(&mut self) -> Result<(), WriteError> {
        let enabled = self.cfg.plots.enabled;
        let (csv, figures) = rayon::join(|| self.points_csv(), || enabled.then(|| self.figures()));
        let (write_ms, total_ms) = csv?;
        let timings = &mut self.record.timings_ms;
        if self.time_the_write {
            timings.write = Some(write_ms);
        }
        timings.total = total_ms;
        self.plots_error = figures.and_then(Result::err);
        Ok(())
    }

    /// points.csv; how long writing it took and the time since the job
    /// began at its end (ms).
    fn points_csv(&self) -> Result<(f64, f64), WriteError> {
        let t0 = Instant::now();
        write_atomic_with(&self.dir.join(POINTS_CSV), |f| {
            report::write_points_csv(self.p, f)
        })
        .map_err(io(POINTS_CSV))?;
        let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
        Ok((ms(t0), ms(self.started)))
    }

    /// The figures; an error is returned for the caller to report (figures
    /// are for people: a missing font never costs a result).
    fn figures(&self) -> Result<(), String> {
        let labels = plots::Labels {
            instrument: self.title.0.clone(),
            grid: self.title.1.clone(),
            verdict: self.record.verdict.status.as_str().to_string(),
            svg: self.cfg.plots.svg_for(self.p.nodes.len()),
        };
        plots::write_plots(self.dir, self.p, &labels, &self.cfg.plots.font).map(|_| ())
    }
}

/// Whether `name` is a file [`write_result_dir`] writes with `cfg` (the
/// configured QIF and AQDEF names included, the figures whether enabled or
/// not): what an earlier run of `freeformd process --out` left.
pub(crate) fn is_own_file(name: &str, cfg: &Config) -> bool {
    OutputFormat::ALL
        .into_iter()
        .any(|f| f.writer() == Writer::ResultDir && f.names(name, cfg))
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
pub(crate) fn write_qif(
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
pub(crate) fn write_dfq(dir: &Path, record: &ResultRecord, cfg: &Config) -> Result<(), WriteError> {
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
        // The part's serial when one is known, the result's key otherwise.
        part_id: record
            .part
            .as_ref()
            .and_then(|p| p.serial_str())
            .or(g.map(|_| key.as_str())),
        instrument: g.map(|g| (g.instrument.as_str(), g.device_id.as_str())),
    };
    let bytes = aqdef::dfq(a, &chars, &part);
    write_atomic(&dir.join(&a.file), &bytes).map_err(io(&a.file))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn own_files_are_those_write_result_dir_writes_with_the_configuration() {
        let mut cfg = Config::parse("[aqdef]\n", Path::new("t.toml")).unwrap();
        for own in [
            "result.json",
            "points.csv",
            "residual.png",
            "rough_2.5.svg",
            "result.dfq",
        ] {
            assert!(is_own_file(own, &cfg), "{own}");
        }
        // The worker's files and the configured names of absent tables are
        // not a `process --out` run's.
        for foreign in [
            "scan.csv",
            "grid.json",
            "failure.json",
            "result.qif",
            "notes.txt",
        ] {
            assert!(!is_own_file(foreign, &cfg), "{foreign}");
        }
        cfg.qif = Some(crate::config::QifConfig {
            file: "result.qif".into(),
        });
        assert!(is_own_file("result.qif", &cfg));
    }
}

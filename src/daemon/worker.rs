//! The processing worker: takes finished grids from the persisted pending
//! queue (oldest first), runs the numerical pipeline and writes the results
//! atomically to `<output>/<instrument>/<grid>/`. A grid leaves the queue
//! only after its result (or its recorded failure) is on disk, so a crash at
//! any point reprocesses it instead of losing it.
//!
//! An entry that cannot be read (`meta.json` truncated or missing,
//! `scan.csv` missing) would never get better: it is moved to
//! `<state>/<instrument>/pending-bad/<name>` with a `reason.txt`, logged
//! once, gets a failure record when its grid id can be known, and the queue
//! goes on. Writing results that fails (the output file system) is retried
//! with backoff and logged once per episode.
//!
//! Retention sweeps run here, at start and after every result
//! (`retention.rs`), so a sweep never meets a result being written; the
//! disk-use check runs with them and once a minute while idle.

use super::accumulator::GridMeta;
use super::retention::Retention;
use crate::config::{Config, OutputFormat, FAILURE_JSON, GRID_JSON, RESULT_JSON, SCAN_CSV};
use crate::history::History;
use crate::output::record::{FailureRecord, GridInfo, InputInfo, Record};
use crate::output::{write_result_dir, Job};
use crate::pipeline::{process, Processed};
use crate::runtime::{LastResult, Shared};
use crate::scan::Scan;
use crate::util::backoff::Backoff;
use crate::util::fs::{sync_dir, visible_entries, write_atomic, write_json_atomic};
use crate::util::num::sig;
use crate::util::time::{iso8601, now_ms};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub(crate) struct Worker {
    shared: Arc<Shared>,
    state_dir: PathBuf,
    pending: PathBuf,
    output: PathBuf,
    /// The result index; a failing index is a warning, never a lost result.
    history: Option<Mutex<History>>,
    retention: Mutex<Retention>,
}

impl Worker {
    pub fn new(shared: Arc<Shared>, state_dir: &Path, output_dir: &Path) -> Worker {
        Worker {
            shared: shared.clone(),
            state_dir: state_dir.to_path_buf(),
            pending: state_dir.join("pending"),
            output: output_dir.to_path_buf(),
            history: None,
            retention: Mutex::new(Retention::new(
                &output_dir.join(&shared.instrument),
                state_dir,
            )),
        }
    }

    /// Indexes every result and failure written into `history`.
    pub(crate) fn with_history(mut self, history: Option<History>) -> Worker {
        self.history = history.map(Mutex::new);
        self
    }

    /// Adds the record just written in `dir` to the history (after its
    /// files are on disk: a crash before this is caught up at the next
    /// start).
    fn index(&self, dir: &Path) {
        let Some(h) = &self.history else { return };
        let indexed = match h.lock() {
            Ok(mut h) => h.index_dir(dir),
            Err(_) => Err("the result history is unavailable".into()),
        };
        if let Err(e) = indexed {
            tracing::warn!(dir = %dir.display(), error = %e, "result not in the history (reindex rebuilds it)");
        }
    }

    /// The oldest pending entry.
    fn next(&self) -> Option<PathBuf> {
        visible_entries(&self.pending).ok()?.into_iter().next()
    }

    /// Brings the history up to date with the result directories (what a
    /// crash left unindexed), before the first job.
    fn catch_up(&self) {
        let Some(Ok(mut h)) = self.history.as_ref().map(|h| h.lock()) else {
            return;
        };
        let dir = self.output.join(&self.shared.instrument);
        match h.catch_up(&dir) {
            Ok(done) => {
                if done.added + done.removed > 0 {
                    tracing::info!(
                        added = done.added,
                        removed = done.removed,
                        "result history caught up with the result directories"
                    );
                }
                for e in done.unreadable {
                    tracing::warn!(error = %e, "result not in the history");
                }
            }
            Err(e) => tracing::warn!(error = %e, "result history not caught up"),
        }
    }

    /// A retention sweep (under the current `[retention]`) and the disk
    /// check.
    fn retain(&self, at_start: bool) {
        let Ok(mut r) = self.retention.lock() else {
            return;
        };
        let cfg = self.shared.config();
        let mut history = self.history.as_ref().and_then(|h| h.lock().ok());
        r.sweep(cfg.retention.as_ref(), history.as_deref_mut(), at_start);
        r.check_disks(&self.shared);
    }

    fn check_disks(&self) {
        if let Ok(mut r) = self.retention.lock() {
            r.check_disks(&self.shared);
        }
    }

    pub fn run(self) {
        self.catch_up();
        self.retain(true);
        let mut backoff = Backoff::new(Duration::from_secs(1), Duration::from_secs(30));
        let mut failing: Option<Instant> = None;
        let mut disks_checked = Instant::now();
        while !self.shared.shutdown.load(Ordering::SeqCst) {
            let Some(dir) = self.next() else {
                if disks_checked.elapsed() >= DISK_CHECK {
                    self.check_disks();
                    disks_checked = Instant::now();
                }
                self.shared.wait_for_work(Duration::from_millis(500));
                continue;
            };
            match self.handle(&dir) {
                Ok(()) => {
                    self.retain(false);
                    disks_checked = Instant::now();
                    if let Some(since) = failing.take() {
                        tracing::info!(
                            after_s = format!("{:.1}", since.elapsed().as_secs_f64()),
                            "results can be written again"
                        );
                    }
                    backoff.reset();
                }
                Err(e) => {
                    if failing.is_none() {
                        tracing::error!(pending = %dir.display(), error = %e, "cannot write the result; retrying until it can be (the grid stays queued)");
                        failing = Some(Instant::now());
                    }
                    self.shared.wait_for_work(backoff.next_delay());
                }
            }
        }
    }

    fn handle(&self, dir: &Path) -> std::io::Result<()> {
        let t0 = Instant::now();
        let (meta, scan_bytes) = match load(dir) {
            Ok(entry) => entry,
            Err(Unreadable::Io(e)) => return Err(e),
            Err(Unreadable::Corrupt { reason, meta, scan }) => {
                return self.set_aside(dir, &reason, meta.map(|m| *m), scan)
            }
        };
        let out = self.result_dir(&meta)?;
        let input = write_grid_files(&out, &meta, Some(&scan_bytes))?;
        let cfg = self.shared.config();
        let produced_result = match evaluate(&meta, &scan_bytes, &cfg) {
            Ok(p) => {
                self.write_result(&out, &meta, &p, &cfg, input, t0)?;
                true
            }
            Err(reason) => {
                self.write_failure(&out, &meta, reason, &cfg, &input)?;
                false
            }
        };
        sync_dir(&out)?;
        std::fs::remove_dir_all(dir)?;
        sync_dir(&self.pending)?;
        // `--scans` counts this run's outcomes; a leftover grid of an earlier
        // run that fails now (say, the device restarted without resuming it)
        // is recorded but not counted.
        if !meta.recovered || produced_result {
            self.shared.results.fetch_add(1, Ordering::SeqCst);
        }
        let m = &self.shared.metrics;
        crate::runtime::Metrics::observe(&m.processing, t0.elapsed().as_secs_f64());
        Ok(())
    }

    fn write_result(
        &self,
        out: &Path,
        meta: &GridMeta,
        p: &Processed,
        cfg: &Config,
        input: InputInfo,
        t0: Instant,
    ) -> std::io::Result<()> {
        let job = Job {
            processed: p,
            cfg,
            input,
            coverage: meta.coverage,
            grid: Some(grid_info(meta)),
            part: meta.part.clone(),
            warnings: meta.warnings.clone(),
            read_ms: 0.0,
            started: t0,
            time_the_write: false,
            title: (meta.instrument.clone(), meta.grid_id.to_string()),
        };
        let written = write_result_dir(out, job).map_err(|e| e.error)?;
        if let Some(e) = &written.plots_error {
            tracing::warn!(grid = meta.grid_id, error = %e, "no plots");
        }
        let status = written.record.verdict.status.as_str();
        // Once per grid, each warning of the verdict: a result the filter
        // cannot be trusted on is never only a line in result.json.
        for w in &written.record.verdict.warnings {
            tracing::warn!(
                grid = meta.grid_id,
                kind = w.kind.as_str(),
                cutoff_mm = %w.cutoff_mm.map_or("-".to_string(), |c| c.to_string()),
                verdict = %status,
                warning = %w.message,
                "result warning"
            );
        }
        self.publish(
            cfg,
            out,
            &Record::Result(Box::new(written.record)),
            meta.ended_ms,
        )?;
        self.remember(meta, out, status, None);
        tracing::info!(
            grid = meta.grid_id,
            verdict = %status,
            coverage_pct = %sig(meta.coverage * 100.0, 3),
            parameters_um = %parameters_line(p),
            fit_rms_um = %sig(p.fit.rms * 1e3, 3),
            dir = %out.display(),
            ms = t0.elapsed().as_millis() as u64,
            "result written"
        );
        Ok(())
    }

    fn write_failure(
        &self,
        out: &Path,
        meta: &GridMeta,
        reason: String,
        cfg: &Config,
        input: &InputInfo,
    ) -> std::io::Result<()> {
        let mut record = FailureRecord::new(grid_info(meta), reason.clone(), input);
        record.part = meta.part.clone();
        write_json_atomic(&out.join(FAILURE_JSON), &record)?;
        self.publish(cfg, out, &Record::Failure(Box::new(record)), meta.ended_ms)?;
        self.remember(meta, out, "NOT_EVALUATED", Some(reason.clone()));
        tracing::error!(grid = meta.grid_id, dir = %out.display(), %reason, "grid failed");
        Ok(())
    }

    /// Moves an unreadable entry to `pending-bad/` with its reason, after a
    /// failure record for its grid when the grid id is known (from its
    /// meta.json or from its name, `<seq>-grid-<id>`).
    fn set_aside(
        &self,
        dir: &Path,
        reason: &str,
        meta: Option<GridMeta>,
        scan: Option<Vec<u8>>,
    ) -> std::io::Result<()> {
        let name = dir
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .into_owned();
        let bad = self.state_dir.join("pending-bad");
        std::fs::create_dir_all(&bad)?;
        let mut target = bad.join(&name);
        for n in 1.. {
            if !target.exists() {
                break;
            }
            target = bad.join(format!("{name}.{n}"));
        }
        let why = format!(
            "the pending queue entry {name} cannot be read ({reason}); it was set aside in {}",
            target.display()
        );
        let meta = meta.or_else(|| {
            let id = name.split_once("-grid-")?.1.parse().ok()?;
            let now = now_ms();
            Some(GridMeta {
                instrument: self.shared.instrument.clone(),
                grid_id: id,
                started_ms: now,
                ended_ms: now,
                ..GridMeta::default()
            })
        });
        if let Some(meta) = meta {
            let cfg = self.shared.config();
            let out = self.result_dir(&meta)?;
            let scan = scan.filter(|s| !s.is_empty());
            let input = write_grid_files(&out, &meta, scan.as_deref())?;
            self.write_failure(&out, &meta, why.clone(), &cfg, &input)?;
            sync_dir(&out)?;
        }
        if dir.is_dir() {
            std::fs::rename(dir, &target)?;
            write_atomic(&target.join("reason.txt"), format!("{why}\n").as_bytes())?;
        } else {
            std::fs::create_dir_all(&target)?;
            std::fs::rename(dir, target.join(&name))?;
            write_atomic(&target.join("reason.txt"), format!("{why}\n").as_bytes())?;
        }
        sync_dir(&bad)?;
        sync_dir(&self.pending)?;
        tracing::error!(entry = %name, moved_to = %target.display(), %reason, "unreadable pending queue entry set aside");
        Ok(())
    }

    /// Queues the result for every enabled sink (durably, before the
    /// pending grid is removed: a crash in between re-queues the same key).
    fn publish(&self, cfg: &Config, dir: &Path, r: &Record, order: u64) -> std::io::Result<()> {
        let sinks = crate::sinks::enabled(cfg);
        if sinks.is_empty() {
            return Ok(());
        }
        let p = crate::sinks::publication(dir, r, cfg);
        crate::sinks::enqueue(&self.state_dir, &sinks, order, &p)
    }

    fn remember(&self, meta: &GridMeta, dir: &Path, verdict: &str, failure: Option<String>) {
        self.index(dir);
        let m = &self.shared.metrics;
        let counter = match (verdict, &failure) {
            (_, Some(_)) => &m.failures,
            ("PASS", None) => &m.passed,
            ("FAIL", None) => &m.failed_verdict,
            _ => &m.not_evaluated,
        };
        counter.fetch_add(1, Ordering::Relaxed);
        self.shared.set_last_result(LastResult {
            grid_id: meta.grid_id,
            dir: dir.display().to_string(),
            ended: iso8601(meta.ended_ms),
            points: meta.points,
            coverage: meta.coverage,
            verdict: verdict.to_string(),
            failure,
        });
    }

    /// `<output>/<instrument>/<grid>`, or `<grid>.<n>` when that directory
    /// already holds a different scan (grid ids can repeat across device
    /// reboots). The same scan again (a retried job) reuses its directory.
    fn result_dir(&self, meta: &GridMeta) -> std::io::Result<PathBuf> {
        let base = self.output.join(&meta.instrument);
        std::fs::create_dir_all(&base)?;
        for n in 0..=10_000 {
            let name = if n == 0 {
                meta.grid_id.to_string()
            } else {
                format!("{}.{n}", meta.grid_id)
            };
            let dir = base.join(name);
            let done = dir.join(RESULT_JSON).exists() || dir.join(FAILURE_JSON).exists();
            if !dir.exists() || !done || same_grid(&dir, meta) {
                return Ok(dir);
            }
        }
        Err(std::io::Error::other("no free result directory"))
    }
}

/// How often the disk use is checked while no result comes.
const DISK_CHECK: Duration = Duration::from_secs(60);

/// Sa and Sq per cut-off in µm, 3 significant digits, as one log field:
/// `0.8 mm: rough Sa 0.64 Sq 0.8, wavy Sa 1.91 Sq 2.12; 2.5 mm: ...`.
fn parameters_line(p: &Processed) -> String {
    let pair = |a: &Option<crate::areal::ArealParameters>| match a {
        Some(a) => format!("Sa {} Sq {}", sig(a.Sa * 1e3, 3), sig(a.Sq * 1e3, 3)),
        None => "not evaluated".into(),
    };
    let parts: Vec<String> = p
        .filters
        .iter()
        .map(|f| {
            format!(
                "{} mm: rough {}, wavy {}",
                sig(f.cutoff_mm, 3),
                pair(&f.roughness),
                pair(&f.waviness)
            )
        })
        .collect();
    if parts.is_empty() {
        "no cut-offs".into()
    } else {
        parts.join("; ")
    }
}

/// Why a pending entry cannot be processed.
enum Unreadable {
    /// Reading it failed; it may work later.
    Io(std::io::Error),
    /// Its content is missing or damaged: it never will.
    Corrupt {
        reason: String,
        meta: Option<Box<GridMeta>>,
        scan: Option<Vec<u8>>,
    },
}

/// A pending entry's record and scan bytes.
fn load(dir: &Path) -> Result<(GridMeta, Vec<u8>), Unreadable> {
    let corrupt =
        |reason: String, meta: Option<GridMeta>, scan: Option<Vec<u8>>| Unreadable::Corrupt {
            reason,
            meta: meta.map(Box::new),
            scan,
        };
    if !dir.is_dir() {
        return Err(corrupt("not a pending grid directory".into(), None, None));
    }
    let read = |name: &str| match std::fs::read(dir.join(name)) {
        Ok(b) => Ok(Some(b)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Unreadable::Io(e)),
    };
    let scan = read("scan.csv")?;
    let Some(meta_bytes) = read("meta.json")? else {
        return Err(corrupt("meta.json is missing".into(), None, scan));
    };
    let meta = match serde_json::from_slice::<GridMeta>(&meta_bytes) {
        Ok(m) => m,
        Err(e) => return Err(corrupt(format!("meta.json is damaged: {e}"), None, scan)),
    };
    match scan {
        Some(scan) => Ok((meta, scan)),
        None => Err(corrupt("scan.csv is missing".into(), Some(meta), None)),
    }
}

/// Creates the result directory `out` with the worker's own formats of a
/// grid, grid.json and scan.csv (`None`: a pending entry set aside without
/// a scan); the input as result.json and failure.json name it.
fn write_grid_files(
    out: &Path,
    meta: &GridMeta,
    scan: Option<&[u8]>,
) -> std::io::Result<InputInfo> {
    std::fs::create_dir_all(out)?;
    for format in OutputFormat::ALL {
        match (format, scan) {
            (OutputFormat::GridJson, _) => write_json_atomic(&out.join(GRID_JSON), meta)?,
            (OutputFormat::ScanCsv, Some(scan)) => write_atomic(&out.join(SCAN_CSV), scan)?,
            // failure.json is written once the grid has failed
            // (`write_failure`), the rest by write_result_dir.
            (OutputFormat::ScanCsv, None)
            | (OutputFormat::FailureJson, _)
            | (OutputFormat::PointsCsv, _)
            | (OutputFormat::Figures, _)
            | (OutputFormat::ResultJson, _)
            | (OutputFormat::Qif, _)
            | (OutputFormat::Dfq, _) => {}
        }
    }
    Ok(InputInfo::of(&out.join(SCAN_CSV), scan.unwrap_or_default()))
}

/// Whether `dir` holds the result of the grid `meta` (a retried job).
fn same_grid(dir: &Path, meta: &GridMeta) -> bool {
    std::fs::read(dir.join(GRID_JSON))
        .ok()
        .and_then(|b| serde_json::from_slice::<GridMeta>(&b).ok())
        .is_some_and(|m| m.started_ms == meta.started_ms && m.grid_id == meta.grid_id)
}

/// The processed grid, or why there is none.
fn evaluate(meta: &GridMeta, scan_bytes: &[u8], cfg: &Config) -> Result<Processed, String> {
    if !meta.process {
        return Err(meta
            .reason
            .clone()
            .unwrap_or_else(|| "not processed".into()));
    }
    let text = String::from_utf8_lossy(scan_bytes);
    let scan = Scan::from_csv(&text)
        .map_err(|e| format!("the collected scan cannot be read back: {e}"))?;
    let settings = cfg.process_settings().map_err(|e| e.to_string())?;
    process(&scan, &settings).map_err(|e| e.to_string())
}

/// What result.json says of the grid beyond its points.
fn grid_info(meta: &GridMeta) -> GridInfo {
    GridInfo {
        instrument: meta.instrument.clone(),
        grid_id: meta.grid_id,
        device_id: meta.device_id.clone(),
        started: iso8601(meta.started_ms),
        ended: iso8601(meta.ended_ms),
        coverage: meta.coverage,
        complete: meta.complete,
        reason: meta.reason.clone(),
        counters: meta.counters,
        source_file: meta.source_file.clone(),
    }
}

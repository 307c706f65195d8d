//! The processing worker: takes finished grids from the persisted pending
//! queue (oldest first), runs the numerical pipeline and writes the results
//! atomically to `<output>/<instrument>/<grid>/`. A grid leaves the queue
//! only after its result (or its recorded failure) is on disk, so a crash at
//! any point reprocesses it instead of losing it.

use super::accumulator::{sync_dir, GridMeta};
use super::{iso8601, write_json_atomic, Shared};
use crate::pipeline::process;
use crate::report::{points_csv, result_json, write_atomic, write_atomic_parts, InputInfo};
use crate::scan::Scan;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

pub struct Worker {
    shared: Arc<Shared>,
    state_dir: PathBuf,
    pending: PathBuf,
    output: PathBuf,
}

impl Worker {
    pub fn new(shared: Arc<Shared>, state_dir: &Path, output_dir: &Path) -> Worker {
        Worker {
            shared,
            state_dir: state_dir.to_path_buf(),
            pending: state_dir.join("pending"),
            output: output_dir.to_path_buf(),
        }
    }

    fn next(&self) -> Option<PathBuf> {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(&self.pending)
            .ok()?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.is_dir()
                    && !p
                        .file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with('.'))
            })
            .collect();
        entries.sort();
        entries.into_iter().next()
    }

    pub fn run(self) {
        while !self.shared.shutdown.load(Ordering::SeqCst) {
            match self.next() {
                Some(dir) => {
                    if let Err(e) = self.handle(&dir) {
                        tracing::error!(pending = %dir.display(), error = %e, "cannot write the result; will retry");
                        self.shared.wait_for_work(std::time::Duration::from_secs(5));
                    }
                }
                None => self
                    .shared
                    .wait_for_work(std::time::Duration::from_millis(500)),
            }
        }
    }

    fn handle(&self, dir: &Path) -> std::io::Result<()> {
        let t0 = Instant::now();
        let scan_bytes = std::fs::read(dir.join("scan.csv"))?;
        let meta: GridMeta = serde_json::from_slice(&std::fs::read(dir.join("meta.json"))?)
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidData, e))?;
        let out = self.result_dir(&meta)?;
        std::fs::create_dir_all(&out)?;
        write_json_atomic(&out.join("grid.json"), &meta)?;
        write_atomic(&out.join("scan.csv"), &scan_bytes)?;
        let cfg = self.shared.config();
        let input = InputInfo::of(&out.join("scan.csv"), &scan_bytes);
        let daemon = json!({
            "instrument": meta.instrument,
            "grid_id": meta.grid_id,
            "device_id": meta.device_id,
            "started": iso8601(meta.started_ms),
            "ended": iso8601(meta.ended_ms),
            "coverage": meta.coverage,
            "complete": meta.complete,
            "reason": meta.reason,
            "counters": meta.counters,
        });
        let text = String::from_utf8_lossy(&scan_bytes);
        let outcome = if !meta.process {
            Err(meta
                .reason
                .clone()
                .unwrap_or_else(|| "not processed".into()))
        } else {
            match Scan::from_csv(&text) {
                Err(e) => Err(format!("the collected scan cannot be read back: {e}")),
                Ok(scan) => process(&scan, &cfg.process_settings()).map_err(|e| e.to_string()),
            }
        };
        let produced_result = outcome.is_ok();
        match outcome {
            Ok(p) => {
                write_atomic_parts(&out.join("points.csv"), &points_csv(&p))?;
                let verdict = crate::verdict::judge(&p, meta.coverage, &cfg.tolerance);
                let mut r = result_json(
                    &p,
                    &cfg,
                    &input,
                    &verdict,
                    0.0,
                    t0.elapsed().as_secs_f64() * 1e3,
                );
                if let (Some(obj), Some(d)) = (r.as_object_mut(), daemon.as_object()) {
                    for (k, v) in d {
                        obj.insert(k.clone(), v.clone());
                    }
                }
                if cfg.plots.enabled {
                    let labels = crate::plots::Labels {
                        instrument: meta.instrument.clone(),
                        grid: meta.grid_id.to_string(),
                        verdict: verdict.status.as_str().to_string(),
                    };
                    // Plots are for people: a missing font never costs a result.
                    if let Err(e) = crate::plots::write_plots(&out, &p, &labels, &cfg.plots.font) {
                        tracing::warn!(grid = meta.grid_id, error = %e, "no plots");
                    }
                }
                write_json_atomic(&out.join("result.json"), &r)?;
                if let Some(q) = &cfg.qif {
                    let doc = crate::sinks::qif::document(&r, &p);
                    write_atomic(&out.join(&q.file), doc.as_bytes())?;
                }
                self.publish(&cfg, &out, &r, meta.ended_ms)?;
                self.remember(&meta, &out, json!(verdict.status.as_str()), None);
                tracing::info!(
                    grid = meta.grid_id,
                    dir = %out.display(),
                    rms_um = p.fit.rms * 1e3,
                    ms = t0.elapsed().as_millis() as u64,
                    "result written"
                );
            }
            Err(reason) => {
                let mut f = daemon.clone();
                f["verdict"] = json!(crate::verdict::Verdict::not_evaluated(reason.clone()));
                f["failure"] = json!(reason);
                f["input"] = json!({ "sha256": input.sha256, "bytes": input.bytes });
                write_json_atomic(&out.join("failure.json"), &f)?;
                self.publish(&cfg, &out, &f, meta.ended_ms)?;
                self.remember(&meta, &out, json!("NOT_EVALUATED"), Some(reason.clone()));
                tracing::error!(grid = meta.grid_id, dir = %out.display(), %reason, "grid failed");
            }
        }
        sync_dir(&out)?;
        std::fs::remove_dir_all(dir)?;
        sync_dir(&self.pending)?;
        // `--scans` counts this run's outcomes; a leftover grid of an earlier
        // run that fails now (say, the device restarted without resuming it)
        // is recorded but not counted.
        if !meta.recovered || produced_result {
            self.shared.results.fetch_add(1, Ordering::SeqCst);
        }
        Ok(())
    }

    /// Queues the result for every configured sink (durably, before the
    /// pending grid is removed: a crash in between re-queues the same key).
    fn publish(
        &self,
        cfg: &crate::config::Config,
        dir: &Path,
        r: &serde_json::Value,
        order: u64,
    ) -> std::io::Result<()> {
        let sinks = crate::sinks::enabled(cfg);
        if sinks.is_empty() {
            return Ok(());
        }
        let p = crate::sinks::publication(dir, r);
        crate::sinks::enqueue(&self.state_dir, &sinks, order, &p)
    }

    fn remember(
        &self,
        meta: &GridMeta,
        dir: &Path,
        verdict: serde_json::Value,
        failure: Option<String>,
    ) {
        if let Ok(mut l) = self.shared.last_result.lock() {
            *l = Some(json!({
                "grid_id": meta.grid_id,
                "dir": dir.display().to_string(),
                "ended": iso8601(meta.ended_ms),
                "points": meta.points,
                "coverage": meta.coverage,
                "verdict": verdict,
                "failure": failure,
            }));
        }
    }

    /// `<output>/<instrument>/<grid>`, or `<grid>.<n>` when that directory
    /// already holds a different scan (grid ids can repeat across device
    /// reboots). The same scan again (a retried job) reuses its directory.
    fn result_dir(&self, meta: &GridMeta) -> std::io::Result<PathBuf> {
        let base = self.output.join(&meta.instrument);
        std::fs::create_dir_all(&base)?;
        for n in 0.. {
            let name = if n == 0 {
                meta.grid_id.to_string()
            } else {
                format!("{}.{n}", meta.grid_id)
            };
            let dir = base.join(name);
            let done = dir.join("result.json").exists() || dir.join("failure.json").exists();
            if !dir.exists() || !done {
                return Ok(dir);
            }
            let same = std::fs::read(dir.join("grid.json"))
                .ok()
                .and_then(|b| serde_json::from_slice::<GridMeta>(&b).ok())
                .is_some_and(|m| m.started_ms == meta.started_ms && m.grid_id == meta.grid_id);
            if same {
                return Ok(dir);
            }
            if n > 10_000 {
                break;
            }
        }
        Err(std::io::Error::other("no free result directory"))
    }
}

//! `status.json`, the snapshot a running daemon rewrites twice a second,
//! and `freeformd status`, which reads it with the state directory (no
//! connection to the daemon).

use crate::config::Config;
use crate::runtime::{DiskWarning, LastResult, Shared, SinkState};
use crate::sinks::SinkKind;
use crate::util::fs::{visible_entries, write_snapshot};
use crate::util::time::{iso8601, now_ms};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use std::process::ExitCode;
use std::sync::atomic::Ordering;

/// status.json's schema and version (`schemas/status-file.schema.json`).
pub const STATUS_FILE_SCHEMA: &str = "freeformd.status-file/1";

/// `status.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StatusFile {
    /// [`STATUS_FILE_SCHEMA`]; empty in a file written before it existed.
    #[serde(default)]
    pub schema: String,
    pub pid: u32,
    pub instrument: String,
    pub started: String,
    pub updated: String,
    pub updated_ms: u64,
    pub status: String,
    pub grids_closed: usize,
    pub results: usize,
    pub last_result: Option<LastResult>,
    pub sinks: BTreeMap<String, SinkState>,
    /// The state and output file systems over 90 % full (absent in a file
    /// written before retention existed).
    #[serde(default)]
    pub disk_warnings: Vec<DiskWarning>,
}

/// Rewrites `status.json` in the instrument's state directory. Not
/// fsynced: it is a snapshot.
pub(crate) fn write_status_file(shared: &Shared, state_dir: &Path, started_ms: u64) {
    let now = now_ms();
    let v = StatusFile {
        schema: STATUS_FILE_SCHEMA.into(),
        pid: std::process::id(),
        instrument: shared.instrument.clone(),
        started: iso8601(started_ms),
        updated: iso8601(now),
        updated_ms: now,
        status: shared.status(),
        grids_closed: shared.grids_closed.load(Ordering::SeqCst),
        results: shared.results.load(Ordering::SeqCst),
        last_result: shared.last_result(),
        sinks: shared.sink_states(),
        disk_warnings: shared.disk_warnings(),
    };
    let path = state_dir.join("status.json");
    let text = serde_json::to_string_pretty(&v).unwrap_or_default();
    if write_snapshot(&path, text.as_bytes()).is_err() {
        tracing::debug!(path = %path.display(), "cannot write the status file");
    }
}

/// What the state directory's status file says, if it can be read.
pub enum Snapshot {
    Missing,
    Unreadable(String),
    Read(Box<StatusFile>),
}

pub fn snapshot(state_dir: &Path) -> Snapshot {
    let path = state_dir.join("status.json");
    match std::fs::read(&path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Snapshot::Missing,
        Err(e) => Snapshot::Unreadable(e.to_string()),
        Ok(b) => match serde_json::from_slice(&b) {
            Ok(s) => Snapshot::Read(Box::new(s)),
            Err(e) => Snapshot::Unreadable(e.to_string()),
        },
    }
}

/// The pid of the daemon running on `state_dir`, judged by its status file
/// (rewritten twice a second) and `/proc`.
pub(crate) fn running_pid(state_dir: &Path) -> Option<u32> {
    let Snapshot::Read(s) = snapshot(state_dir) else {
        return None;
    };
    let fresh = now_ms().saturating_sub(s.updated_ms) < 5_000;
    (fresh && s.status != "stopped" && Path::new(&format!("/proc/{}", s.pid)).exists())
        .then_some(s.pid)
}

/// `freeformd status`: what the instance configured by `config_path` is
/// doing, read from its state directory (no connection to the daemon).
/// Exit code 0 when it is running, 3 when it is not (as `systemctl status`).
pub fn status(config_path: &Path) -> ExitCode {
    let cfg = match Config::load_daemon(config_path) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("freeformd: {e}");
            return ExitCode::from(2);
        }
    };
    let name = &cfg.instrument.name;
    let state_dir = cfg.state.dir.join(name);
    let snap = snapshot(&state_dir);
    let running = running_pid(&state_dir).is_some();
    crate::outln!(
        "instrument {name}: {}",
        if running { "running" } else { "not running" }
    );
    let sinks = match &snap {
        Snapshot::Read(s) => {
            print_snapshot(s);
            Some(&s.sinks)
        }
        Snapshot::Missing => {
            crate::outln!(
                "  no status file in {} (never started here?)",
                state_dir.display()
            );
            None
        }
        Snapshot::Unreadable(e) => {
            crate::outln!(
                "  the status file {} cannot be read ({e}); the daemon rewrites it twice a second while it runs",
                state_dir.join("status.json").display()
            );
            None
        }
    };
    print_queues(&state_dir, sinks.filter(|_| running));
    if running {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(3)
    }
}

fn print_snapshot(s: &StatusFile) {
    crate::outln!("  status:   {}", s.status);
    crate::outln!("  since:    {} (pid {})", s.started, s.pid);
    crate::outln!("  updated:  {}", s.updated);
    crate::outln!(
        "  grids:    {} closed, {} with a result or failure",
        s.grids_closed,
        s.results
    );
    if let Some(l) = &s.last_result {
        crate::outln!(
            "  last:     grid {} at {}: {} ({})",
            l.grid_id,
            l.ended,
            l.verdict,
            l.failure.as_deref().unwrap_or("result written"),
        );
    }
    for w in &s.disk_warnings {
        crate::outln!(
            "  disk:     the {} file system of {} is {:.0} % full",
            w.role,
            w.path,
            w.used_pct
        );
    }
}

/// File names and sizes in `dir` with extension `ext` (any if `None`).
fn list(dir: &Path, ext: Option<&str>) -> Vec<(String, u64)> {
    visible_entries(dir)
        .unwrap_or_default()
        .into_iter()
        .filter(|p| ext.is_none_or(|x| p.extension().is_some_and(|y| y == x)))
        .map(|p| {
            let bytes = p.metadata().map(|m| m.len()).unwrap_or(0);
            let name = p.file_name().unwrap_or_default().to_string_lossy();
            (name.into_owned(), bytes)
        })
        .collect()
}

/// Open journals, the pending queue, quarantined files and each sink's
/// outbox (with its connection state while the daemon runs).
fn print_queues(state_dir: &Path, sinks: Option<&BTreeMap<String, SinkState>>) {
    for (j, bytes) in list(state_dir, Some("journal")) {
        // Each point record is 49 bytes: an estimate, without replaying.
        crate::outln!("  open grid journal {j}: about {} points", bytes / 49);
    }
    let pending = list(&state_dir.join("pending"), None);
    crate::outln!("  pending processing: {}", pending.len());
    for (p, _) in pending.iter().take(5) {
        crate::outln!("    {p}");
    }
    for (c, _) in list(state_dir, Some("corrupt")) {
        crate::outln!("  quarantined journal: {c}");
    }
    let bad = state_dir.join("pending-bad");
    for (b, _) in list(&bad, None) {
        let why = std::fs::read_to_string(bad.join(&b).join("reason.txt")).unwrap_or_default();
        let why = why.lines().next().unwrap_or("no reason recorded");
        crate::outln!("  unreadable pending grid set aside: {b} ({why})");
    }
    if state_dir.join("short-grids.json").exists() {
        crate::outln!("  short-lived failed grids are being merged (short-grids.json)");
    }
    for sink in SinkKind::ALL {
        let dir = crate::sinks::outbox_dir(state_dir, sink);
        if !dir.exists() {
            continue;
        }
        let queued = list(&dir, Some("json")).len();
        let how = match sinks.and_then(|m| m.get(sink.name())) {
            Some(st) => format!(
                ", {}{}",
                st.state,
                st.detail
                    .as_ref()
                    .map(|d| format!(" ({d})"))
                    .unwrap_or_default()
            ),
            None => String::new(),
        };
        crate::outln!("  sink {}: {queued} queued{how}", sink.name());
        for (bad, _) in list(&dir, Some("bad")) {
            crate::outln!("    unreadable entry set aside: {bad}");
        }
    }
}

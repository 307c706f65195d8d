//! The persisted pending queue between the accumulator and the worker:
//! one directory per closed grid (`<seq>-grid-<id>/` with scan.csv and
//! meta.json), written atomically; a bounded queue pauses acquisition
//! (back-pressure: the channel fills, the source stops reading, the device
//! keeps its data).
//!
//! A grid that had a journal takes it along into its entry (`journal`),
//! moved in as the last step before the entry becomes visible: the journal
//! leaves the state directory in the same step in which the entry becomes
//! the grid's record, so a crash leaves the grid either still open in its
//! journal or queued once, never both (closed twice at the next start,
//! with a second result and a second publication) nor neither.

use super::{Accumulator, GridMeta};
use crate::scan::Scan;
use crate::util::fs::{sync_dir, visible_entries, write_atomic, write_json_atomic};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::Duration;

impl Accumulator {
    /// Queues a closed grid; `journal` (the grid's, if it had one) moves
    /// into the entry.
    pub(super) fn enqueue(
        &mut self,
        scan: &Scan,
        meta: &GridMeta,
        journal: Option<&Path>,
    ) -> std::io::Result<()> {
        let pending = self.state_dir.join("pending");
        self.pending_seq += 1;
        let name = format!("{:08}-grid-{}", self.pending_seq, meta.grid_id);
        self.durably("queue a finished grid", |_| {
            write_pending(&pending, &name, scan, meta, journal)
        })?;
        self.shared.wake_worker();
        // Backpressure: a bounded queue pauses acquisition (the channel
        // fills, the source stops reading, the device keeps its data).
        let max = self.shared.config().state.max_pending;
        let mut warned = false;
        while pending_count(&pending) >= max && !self.shared.shutdown.load(Ordering::SeqCst) {
            if !warned {
                tracing::warn!(
                    pending = max,
                    "processing backlog: acquisition paused until the worker catches up"
                );
                warned = true;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        Ok(())
    }
}

/// The state file an entry was made from (the grid's journal, or the
/// burst's short-grids.json), moved into the entry.
pub(super) const ENTRY_JOURNAL: &str = "journal";

/// Writes `<pending>/<name>` (scan.csv, meta.json and the state file it
/// was made from moved in as `journal`) atomically: staged as
/// `.<name>.tmp`, then renamed into place. Done already if it is there (a
/// retry after a failed directory sync); a retry after the journal moved
/// in keeps the staged entry.
fn write_pending(
    pending: &Path,
    name: &str,
    scan: &Scan,
    meta: &GridMeta,
    journal: Option<&Path>,
) -> std::io::Result<()> {
    let entry = pending.join(name);
    if entry.is_dir() {
        return sync_dir(pending);
    }
    let tmp = pending.join(format!(".{name}.tmp"));
    let moved = tmp.join(ENTRY_JOURNAL);
    if !moved.exists() {
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp)?;
        write_atomic(&tmp.join("scan.csv"), scan.to_csv().as_bytes())?;
        write_json_atomic(&tmp.join("meta.json"), meta)?;
        if let Some(j) = journal {
            std::fs::rename(j, &moved)?;
            sync_dir(&tmp)?;
            if let Some(dir) = j.parent() {
                sync_dir(dir)?;
            }
        }
    }
    std::fs::rename(&tmp, &entry)?;
    sync_dir(pending)
}

/// Entries a crash left staged: one holding its grid's journal is the
/// grid's record and is put in place; any other is incomplete and goes
/// (its grid is still in its journal, or its source delivers it again).
/// Returns the entries put in place.
pub(super) fn complete_staged(pending: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut placed = Vec::new();
    for e in std::fs::read_dir(pending)?.flatten() {
        let file_name = e.file_name();
        let name = file_name.to_string_lossy();
        let Some(visible) = name.strip_prefix('.').and_then(|n| n.strip_suffix(".tmp")) else {
            continue;
        };
        let staged = e.path();
        if staged.join(ENTRY_JOURNAL).is_file() {
            let to = pending.join(visible);
            std::fs::rename(&staged, &to)?;
            placed.push(to);
        } else {
            std::fs::remove_dir_all(&staged)?;
        }
    }
    sync_dir(pending)?;
    Ok(placed)
}

fn pending_count(dir: &Path) -> usize {
    visible_entries(dir).map_or(0, |v| v.len())
}

pub(super) fn next_pending_seq(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .filter_map(|e| {
                    e.file_name()
                        .to_str()
                        .and_then(|n| n.split('-').next())
                        .and_then(|n| n.parse::<u64>().ok())
                })
                .max()
                .unwrap_or(0)
        })
        .unwrap_or(0)
}

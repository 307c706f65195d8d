//! The persisted pending queue between the accumulator and the worker:
//! one directory per closed grid (`<seq>-grid-<id>/` with scan.csv and
//! meta.json), written atomically; a bounded queue pauses acquisition
//! (back-pressure: the channel fills, the source stops reading, the device
//! keeps its data).

use super::{Accumulator, GridMeta};
use crate::scan::Scan;
use crate::util::fs::{sync_dir, visible_entries, write_atomic, write_json_atomic};
use std::path::Path;
use std::sync::atomic::Ordering;
use std::time::Duration;

impl Accumulator {
    pub(super) fn enqueue(&mut self, scan: &Scan, meta: &GridMeta) -> std::io::Result<()> {
        let pending = self.state_dir.join("pending");
        self.pending_seq += 1;
        let name = format!("{:08}-grid-{}", self.pending_seq, meta.grid_id);
        self.durably("queue a finished grid", |_| {
            write_pending(&pending, &name, scan, meta)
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

/// Writes `<pending>/<name>` (scan.csv and meta.json) atomically; done
/// already if it is there (a retry after a failed directory sync).
fn write_pending(pending: &Path, name: &str, scan: &Scan, meta: &GridMeta) -> std::io::Result<()> {
    if pending.join(name).is_dir() {
        return sync_dir(pending);
    }
    let tmp = pending.join(format!(".{name}.tmp"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp)?;
    write_atomic(&tmp.join("scan.csv"), scan.to_csv().as_bytes())?;
    write_json_atomic(&tmp.join("meta.json"), meta)?;
    std::fs::rename(&tmp, pending.join(name))?;
    sync_dir(pending)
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

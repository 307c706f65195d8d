//! The short-grid burst merge: failed grids of fewer than
//! [`SHORT_GRID_POINTS`] points that end within [`SHORT_GRID_MS`] of their
//! start (a device renumbering every poll) and follow each other are merged
//! into one record, kept on disk (`short-grids.json`) until it is queued,
//! instead of one directory each.

use super::progress::log_closed;
use super::{Accumulator, GridMeta, Merged, SHORT_GRID_MS, SHORT_GRID_POINTS};
use crate::daemon::journal::GridRecord;
use crate::scan::Scan;
use crate::util::fs::{sync_dir, write_json_atomic};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::time::{Duration, Instant};

/// A short-lived grid this soon after the previous one joins its burst...
const BURST_GAP: Duration = Duration::from_millis(SHORT_GRID_MS);
/// ...and a burst gets its record at least this often (one directory per
/// this long from a device that never settles).
const BURST_MAX: Duration = Duration::from_secs(10);
/// The burst being merged, kept on disk so a crash loses none of it.
pub(super) const BURST_FILE: &str = "short-grids.json";

/// What `short-grids.json` holds: the merged record, and the grid merged
/// last while its journal is being removed.
#[derive(Serialize, Deserialize)]
struct BurstFile {
    #[serde(flatten)]
    meta: GridMeta,
    /// A journal of this grid found at the next start is in the burst
    /// already (a crash came before its removal): it is removed, not
    /// closed a second time.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    closing: Option<GridKey>,
}

/// Which grid a journal or a record is: the device's grid id alone can
/// repeat (a device reboot), with its start time it does not.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct GridKey {
    grid_id: u32,
    device_id: String,
    started_ms: u64,
}

impl GridKey {
    fn of_meta(m: &GridMeta) -> GridKey {
        GridKey {
            grid_id: m.grid_id,
            device_id: m.device_id.clone(),
            started_ms: m.started_ms,
        }
    }

    pub(super) fn is_of(&self, r: &GridRecord) -> bool {
        (self.grid_id, self.device_id.as_str(), self.started_ms)
            == (r.grid_id, r.device_id.as_str(), r.started_ms)
    }
}

/// Short-lived grids being merged into one record.
pub(super) struct Burst {
    meta: GridMeta,
    started: Instant,
}

impl Accumulator {
    /// Whether the burst being merged gets its record now: the device
    /// settled (no short grid for a while) or the burst is long.
    pub(super) fn burst_due(&self) -> bool {
        self.burst.as_ref().is_some_and(|b| {
            b.started.elapsed() >= BURST_MAX
                || self.last_short.is_some_and(|t| t.elapsed() >= BURST_GAP)
        })
    }

    /// Queues the record of a closed grid, or merges a short-lived one
    /// into the burst it belongs to; the grid's `journal` goes with its
    /// record (into the pending entry, or removed once the burst keeps it).
    pub(super) fn record(
        &mut self,
        scan: &Scan,
        meta: GridMeta,
        journal: Option<&Path>,
    ) -> std::io::Result<()> {
        if !is_short(&meta) {
            return self.queue_alone(scan, &meta, journal);
        }
        let closing = journal.map(|_| GridKey::of_meta(&meta));
        let now = Instant::now();
        let follows = self.last_short.is_some_and(|t| now - t < BURST_GAP);
        self.last_short = Some(now);
        match self.burst.as_mut() {
            Some(b) => {
                tracing::debug!(
                    grid = meta.grid_id,
                    reason = meta.reason.as_deref().unwrap_or("complete"),
                    "short-lived grid merged"
                );
                merge(&mut b.meta, &meta);
            }
            None if follows => {
                tracing::warn!(grid = meta.grid_id, reason = meta.reason.as_deref().unwrap_or("complete"), "short-lived grids follow each other: they are merged into one record until the device settles");
                self.burst = Some(Burst {
                    meta: merged_record(meta),
                    started: now,
                });
            }
            None => return self.queue_alone(scan, &meta, journal),
        }
        let file = self.state_dir.join(BURST_FILE);
        let Some(meta) = self.burst.as_ref().map(|b| b.meta.clone()) else {
            return Ok(());
        };
        let b = BurstFile { meta, closing };
        self.durably("keep the short-lived grids", |_| {
            write_json_atomic(&file, &b)
        })?;
        self.remove_journal(journal)
    }

    /// Queues a record of its own (never merged), after the burst's.
    pub(super) fn queue_alone(
        &mut self,
        scan: &Scan,
        meta: &GridMeta,
        journal: Option<&Path>,
    ) -> std::io::Result<()> {
        log_closed(meta);
        self.flush_burst()?;
        self.enqueue(scan, meta, journal)
    }

    /// Removes the journal of a grid the burst now keeps.
    fn remove_journal(&mut self, journal: Option<&Path>) -> std::io::Result<()> {
        let Some(journal) = journal else {
            return Ok(());
        };
        self.durably("remove a closed journal", |acc| {
            match std::fs::remove_file(journal) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(e),
                _ => {}
            }
            sync_dir(&acc.state_dir)
        })
    }

    /// Queues the merged record of the burst, if there is one.
    pub(super) fn flush_burst(&mut self) -> std::io::Result<()> {
        let Some(b) = self.burst.as_ref().map(|b| b.meta.clone()) else {
            return Ok(());
        };
        if let Some(m) = &b.merged {
            tracing::warn!(
                grids = m.grids,
                first = m.first_grid_id,
                last = m.last_grid_id,
                "short-lived grids merged into one record"
            );
        }
        // The burst's file moves into its entry: a crash never queues
        // the burst twice.
        let file = self.state_dir.join(BURST_FILE);
        let moved = file.exists().then_some(file.as_path());
        self.enqueue(&Scan::new(0, 0), &b, moved)?;
        self.burst = None;
        Ok(())
    }

    /// A burst a crash interrupted gets its record now (its file moves
    /// into the entry, as a journal does); returns the grid merged last
    /// whose journal may have outlived the merge.
    pub(super) fn recover_burst(&mut self) -> std::io::Result<Option<GridKey>> {
        let file = self.state_dir.join(BURST_FILE);
        let bytes = match std::fs::read(&file) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            r => r?,
        };
        let closing = match serde_json::from_slice::<BurstFile>(&bytes) {
            Ok(b) => {
                self.enqueue(&Scan::new(0, 0), &b.meta, Some(&file))?;
                b.closing
            }
            Err(e) => {
                let to = file.with_extension("json.bad");
                tracing::error!(file = %file.display(), moved_to = %to.display(), error = %e, "the record of merged short-lived grids cannot be read; set aside");
                std::fs::rename(&file, &to)?;
                None
            }
        };
        sync_dir(&self.state_dir)?;
        Ok(closing)
    }
}

/// A failed grid that had almost nothing and ended at once.
fn is_short(meta: &GridMeta) -> bool {
    !meta.process
        && meta.merged.is_none()
        && meta.points < SHORT_GRID_POINTS
        && meta.ended_ms.saturating_sub(meta.started_ms) < SHORT_GRID_MS
}

/// The record a burst of short-lived grids starts from: its first grid.
fn merged_record(mut first: GridMeta) -> GridMeta {
    let merged = Merged {
        grids: 1,
        first_grid_id: first.grid_id,
        last_grid_id: first.grid_id,
        points: first.points as u64,
    };
    let last = first.reason.take().unwrap_or_default();
    first.reason = Some(merged_reason(&merged, &last));
    first.nu = 0;
    first.nv = 0;
    first.coverage = 0.0;
    first.merged = Some(merged);
    first
}

/// Adds the short-lived grid `next` to the merged record `m`.
fn merge(m: &mut GridMeta, next: &GridMeta) {
    let Some(merged) = m.merged.as_mut() else {
        return;
    };
    merged.grids += 1;
    merged.last_grid_id = next.grid_id;
    merged.points += next.points as u64;
    let reason = merged_reason(merged, next.reason.as_deref().unwrap_or(""));
    m.reason = Some(reason);
    m.ended_ms = next.ended_ms;
    m.points += next.points;
    m.recovered &= next.recovered;
    let (a, b) = (&mut m.counters, &next.counters);
    a.rejected_lines += b.rejected_lines;
    a.duplicates += b.duplicates;
    a.conflicts += b.conflicts;
    a.out_of_range += b.out_of_range;
    a.gaps += b.gaps;
}

fn merged_reason(m: &Merged, last: &str) -> String {
    format!(
        "{} grids ({} to {}) each ended with fewer than {SHORT_GRID_POINTS} points within {SHORT_GRID_MS} ms of its start and were merged into this record (a device changing GRID_ID without scanning?); the last one: {last}",
        m.grids, m.first_grid_id, m.last_grid_id
    )
}

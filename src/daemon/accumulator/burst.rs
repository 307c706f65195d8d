//! The short-grid burst merge: failed grids of fewer than
//! [`SHORT_GRID_POINTS`] points that end within [`SHORT_GRID_MS`] of their
//! start (a device renumbering every poll) and follow each other are merged
//! into one record, kept on disk (`short-grids.json`) until it is queued,
//! instead of one directory each.

use super::progress::log_closed;
use super::{Accumulator, GridMeta, Merged, SHORT_GRID_MS, SHORT_GRID_POINTS};
use crate::scan::Scan;
use crate::util::fs::{sync_dir, write_json_atomic};
use std::time::{Duration, Instant};

/// A short-lived grid this soon after the previous one joins its burst...
const BURST_GAP: Duration = Duration::from_millis(SHORT_GRID_MS);
/// ...and a burst gets its record at least this often (one directory per
/// this long from a device that never settles).
const BURST_MAX: Duration = Duration::from_secs(10);
/// The burst being merged, kept on disk so a crash loses none of it.
pub(super) const BURST_FILE: &str = "short-grids.json";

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
    /// into the burst it belongs to.
    pub(super) fn record(&mut self, scan: &Scan, meta: GridMeta) -> std::io::Result<()> {
        if !is_short(&meta) {
            log_closed(&meta);
            self.flush_burst()?;
            return self.enqueue(scan, &meta);
        }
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
            None => {
                log_closed(&meta);
                return self.enqueue(scan, &meta);
            }
        }
        let file = self.state_dir.join(BURST_FILE);
        let Some(b) = self.burst.as_ref().map(|b| b.meta.clone()) else {
            return Ok(());
        };
        self.durably("keep the short-lived grids", |_| {
            write_json_atomic(&file, &b)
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
        self.enqueue(&Scan::new(0, 0), &b)?;
        self.burst = None;
        let file = self.state_dir.join(BURST_FILE);
        self.durably("remove the merged short-lived grids", |acc| {
            match std::fs::remove_file(&file) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(e),
                _ => {}
            }
            sync_dir(&acc.state_dir)
        })
    }

    /// A burst a crash interrupted gets its record now.
    pub(super) fn recover_burst(&mut self) -> std::io::Result<()> {
        let file = self.state_dir.join(BURST_FILE);
        let bytes = match std::fs::read(&file) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
            r => r?,
        };
        match serde_json::from_slice::<GridMeta>(&bytes) {
            Ok(meta) => {
                self.enqueue(&Scan::new(0, 0), &meta)?;
                std::fs::remove_file(&file)?;
            }
            Err(e) => {
                let to = file.with_extension("json.bad");
                tracing::error!(file = %file.display(), moved_to = %to.display(), error = %e, "the record of merged short-lived grids cannot be read; set aside");
                std::fs::rename(&file, &to)?;
            }
        }
        sync_dir(&self.state_dir)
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

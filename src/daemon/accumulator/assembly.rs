//! Grid assembly: a lattice from the source's events. One handler per
//! event (HELLO, a refused session, GRID, a point, a rejected point, END,
//! ABORT, a whole grid read from a file); duplicates, conflicts and
//! deliveries again told apart; closing a grid hands its record on.

use super::progress::{count_closed, log_closed};
use super::{Accumulator, Counters, GridMeta, GridOutcome};
use crate::daemon::journal::JournalWriter;
use crate::protocol::part::PartId;
use crate::runtime::{DaemonState, Progress};
use crate::scan::Scan;
use crate::sources::WholeGrid;
use crate::util::text::escaped;
use crate::util::time::now_ms;
use std::sync::atomic::Ordering;
use std::time::Instant;

/// The grid being acquired: its lattice, what arrived, and its journal.
pub(super) struct OpenGrid {
    pub(super) grid_id: u32,
    pub(super) nu: u32,
    pub(super) nv: u32,
    pub(super) device_id: String,
    pub(super) started_ms: u64,
    pub(super) part: PartId,
    pub(super) nodes: Vec<Option<[f64; 3]>>,
    pub(super) received: usize,
    pub(super) counters: Counters,
    /// Points rejected on arrival (their nodes stay empty).
    pub(super) rejected: u64,
    /// The highest token of a stored point: a point at or below it with
    /// the value already stored is delivered again, not sent again.
    pub(super) high_token: u64,
    /// What replaying the journal had to skip.
    pub(super) damage: Vec<String>,
    pub(super) journal: JournalWriter,
    pub(super) last_point: Instant,
    pub(super) progress_at: Instant,
    pub(super) progress_count: usize,
    pub(super) recovered: bool,
}

impl Accumulator {
    /// The counters of the open grid, or of events outside any grid.
    pub(super) fn counters(&mut self) -> &mut Counters {
        match self.grid.as_mut() {
            Some(g) => &mut g.counters,
            None => &mut self.loose,
        }
    }

    /// A grid that arrived whole (a file) goes straight to the pending
    /// queue; its token is durable once the entry is. It has no journal:
    /// until its source sees the token durable, the file itself is what a
    /// restart reads again.
    pub(super) fn on_whole_grid(&mut self, g: WholeGrid) -> std::io::Result<()> {
        let points = g.scan.measured();
        let total = g.scan.nodes.len();
        let min = self.shared.config().scan.min_coverage;
        let outcome = GridOutcome::judge(points, total, points == total, Vec::new(), min);
        let meta = GridMeta {
            instrument: self.shared.instrument.clone(),
            grid_id: g.grid_id,
            device_id: g.device_id,
            nu: g.scan.nu as u32,
            nv: g.scan.nv as u32,
            started_ms: g.started_ms,
            ended_ms: g.ended_ms,
            points,
            coverage: outcome.coverage,
            complete: outcome.complete,
            process: outcome.process,
            reason: outcome.reason,
            source_file: Some(g.source_file),
            part: Some(g.part),
            ..GridMeta::default()
        };
        log_closed(&meta);
        self.flush_burst()?;
        self.enqueue(&g.scan, &meta, None)?;
        self.shared.grids_closed.fetch_add(1, Ordering::SeqCst);
        count_closed(&self.shared.metrics, &meta);
        self.note_token(g.token);
        self.shared.set_status(
            DaemonState::Idle,
            format!(
                "idle: grid {} queued, waiting for the next file",
                meta.grid_id
            ),
        );
        self.shared.set_progress(Progress::Idle {
            last_grid_id: meta.grid_id,
            coverage: meta.coverage,
        });
        Ok(())
    }

    /// A device session began: an open grid it does not resume is over.
    pub(super) fn on_hello(
        &mut self,
        device_id: String,
        resume_grid: Option<u32>,
        token: u64,
    ) -> std::io::Result<()> {
        tracing::info!(device = %escaped(&device_id), resume_grid = %resume_grid.map_or("none".into(), |g| g.to_string()), "device session started");
        if std::mem::take(&mut self.refused_session) && self.grid.is_none() {
            self.shared.set_status(
                DaemonState::Idle,
                format!("idle: device {device_id} connected"),
            );
        }
        self.device_id = device_id;
        if let Some(g) = &self.grid {
            if resume_grid != Some(g.grid_id) {
                let id = g.grid_id;
                self.finish(
                    false,
                    Some(format!("the device restarted without resuming grid {id}")),
                )?;
            }
        }
        self.note_token(token);
        Ok(())
    }

    /// A session the source refused: the open grid is over, the refusal is
    /// counted, logged and shown in the status line.
    pub(super) fn on_session_refused(
        &mut self,
        device_id: &str,
        reason: &str,
    ) -> std::io::Result<()> {
        tracing::error!(device = %escaped(device_id), reason = %escaped(reason), "device session refused: nothing of it is taken in");
        if let Some(g) = &self.grid {
            let id = g.grid_id;
            self.finish(
                false,
                Some(format!(
                    "the device started a new session, which was refused ({reason}), without resuming grid {id}"
                )),
            )?;
        }
        self.loose.rejected_lines += 1;
        self.refused_session = true;
        self.shared.set_status(
            DaemonState::WaitingForDevice,
            format!("device {device_id}: session refused: {reason}"),
        );
        Ok(())
    }

    /// A new grid: the open one (if another) ends incomplete; an oversized
    /// one is refused with a failure record.
    pub(super) fn on_grid_started(
        &mut self,
        grid_id: u32,
        (nu, nv): (u32, u32),
        part: PartId,
        token: u64,
    ) -> std::io::Result<()> {
        if self.grid.as_ref().is_some_and(|g| g.grid_id == grid_id) {
            // The same grid announced again (reconnect, resend).
            self.note_token(token);
            return Ok(());
        }
        if let Some(g) = &self.grid {
            let old = g.grid_id;
            self.finish(
                false,
                Some(format!("grid {grid_id} began before grid {old} ended")),
            )?;
        }
        let cells = nu as u64 * nv as u64;
        let max = self.shared.config().scan.max_points as u64;
        if cells == 0 || cells > max {
            let reason = format!(
                "GRID {grid_id} of {nu} x {nv} = {cells} nodes refused (max_points = {max})"
            );
            tracing::error!(grid = grid_id, "{reason}");
            self.refused_grid = Some(grid_id);
            self.record_failure(grid_id, nu, nv, &Scan::new(0, 0), &reason)?;
            self.note_token(token);
            return Ok(());
        }
        let path = self.state_dir.join(format!("grid-{grid_id}.journal"));
        let started_ms = now_ms();
        let device = self.device_id.clone();
        let journal = self.durably(&format!("create the journal of grid {grid_id}"), |_| {
            JournalWriter::create(&path, grid_id, nu, nv, &device, started_ms, &part)
        })?;
        tracing::info!(grid = grid_id, nu, nv, part = %escaped(part.serial_str().unwrap_or("-")), source = part.source.as_str(), "grid started");
        self.grid = Some(OpenGrid {
            grid_id,
            nu,
            nv,
            device_id: device,
            started_ms,
            part,
            nodes: vec![None; cells as usize],
            received: 0,
            counters: std::mem::take(&mut self.loose),
            rejected: 0,
            high_token: 0,
            damage: Vec::new(),
            journal,
            last_point: Instant::now(),
            progress_at: Instant::now(),
            progress_count: 0,
            recovered: false,
        });
        self.note_token(token);
        Ok(())
    }

    /// A point: journaled if new; a repeat under a new token is a duplicate
    /// (same value) or a conflict (the first value is kept); the same value
    /// under a token already stored is the same message delivered again.
    pub(super) fn on_point(
        &mut self,
        grid_id: u32,
        i: u32,
        j: u32,
        xyz: [f64; 3],
        token: u64,
    ) -> std::io::Result<()> {
        let Some(g) = self.grid.as_mut().filter(|g| g.grid_id == grid_id) else {
            if self.refused_grid != Some(grid_id) {
                self.loose.rejected_lines += 1;
                tracing::debug!(grid = grid_id, "point for a grid that is not open");
            }
            self.note_token(token);
            return Ok(());
        };
        g.last_point = Instant::now();
        if i >= g.nu || j >= g.nv {
            g.counters.out_of_range += 1;
            self.note_token(token);
            return Ok(());
        }
        let k = i as usize * g.nv as usize + j as usize;
        match g.nodes[k] {
            None => {
                g.nodes[k] = Some(xyz);
                g.received += 1;
                g.high_token = g.high_token.max(token);
                g.journal.point(token, i, j, xyz);
                self.last_token = self.last_token.max(token);
                return self.stored();
            }
            Some(p) if p == xyz && token <= g.high_token => {}
            Some(p) if p == xyz => g.counters.duplicates += 1,
            Some(_) => {
                g.counters.conflicts += 1;
                tracing::warn!(
                    grid = grid_id,
                    i,
                    j,
                    "conflicting duplicate point: first value kept"
                );
            }
        }
        self.note_token(token);
        Ok(())
    }

    /// A point that arrived unusable: counted, its node left empty, logged
    /// (the first of each grid; the grid's reason gives the number).
    pub(super) fn on_point_rejected(
        &mut self,
        grid_id: u32,
        node: (u32, u32),
        reason: &str,
        token: u64,
    ) {
        match self.grid.as_mut().filter(|g| g.grid_id == grid_id) {
            Some(g) => {
                g.last_point = Instant::now();
                g.counters.rejected_lines += 1;
                g.rejected += 1;
                if g.rejected == 1 {
                    tracing::warn!(grid = grid_id, node = %format_args!("({}, {})", node.0, node.1), %reason, "point rejected (counted; its node stays empty)");
                } else {
                    tracing::debug!(grid = grid_id, node = %format_args!("({}, {})", node.0, node.1), %reason, "point rejected");
                }
            }
            None => {
                self.loose.rejected_lines += 1;
                tracing::warn!(grid = grid_id, node = %format_args!("({}, {})", node.0, node.1), %reason, "point rejected (for a grid that is not open)");
            }
        }
        self.note_token(token);
    }

    /// A node the probe found no surface at: counted, its node left empty.
    pub(super) fn on_missed(&mut self, grid_id: u32, node: (u32, u32), token: u64) {
        match self.grid.as_mut().filter(|g| g.grid_id == grid_id) {
            Some(g) => {
                g.last_point = Instant::now();
                g.counters.misses += 1;
            }
            None => {
                tracing::debug!(grid = grid_id, node = %format_args!("({}, {})", node.0, node.1), "miss for a grid that is not open");
            }
        }
        self.note_token(token);
    }

    /// END: complete when the announced count arrived (Modbus, which
    /// announces none: when no point was rejected).
    pub(super) fn on_grid_ended(
        &mut self,
        grid_id: u32,
        n_points: Option<u32>,
        token: u64,
    ) -> std::io::Result<()> {
        self.last_token = self.last_token.max(token);
        let Some(g) = self.grid.as_mut().filter(|g| g.grid_id == grid_id) else {
            self.note_token(token);
            return Ok(());
        };
        let received = g.received;
        let rejected = g.rejected;
        let n = n_points.unwrap_or((received as u64 + rejected) as u32);
        g.journal.end(n);
        // A skipped SEQ with every point present is still complete; the gap
        // stays in the counters. A grid without a single point is not.
        let complete = received == n as usize && received > 0;
        let reason = (!complete).then(|| match n_points {
            _ if received == 0 && rejected == 0 => "no point arrived".to_string(),
            Some(_) => format!(
                "END announced {n} points, {received} arrived ({} sequence numbers missing{})",
                g.counters.gaps,
                if rejected > 0 {
                    format!(", {rejected} rejected")
                } else {
                    String::new()
                }
            ),
            None => format!("{rejected} of {n} points rejected"),
        });
        self.finish(complete, reason)
    }

    pub(super) fn on_aborted(
        &mut self,
        grid_id: u32,
        code: &str,
        token: u64,
    ) -> std::io::Result<()> {
        self.last_token = self.last_token.max(token);
        match self.grid.as_mut().filter(|g| g.grid_id == grid_id) {
            Some(g) => {
                g.journal.abort(code);
                self.finish(false, Some(format!("aborted by the device ({code})")))
            }
            None => {
                self.note_token(token);
                Ok(())
            }
        }
    }

    /// Closes the open grid: hands it to the worker (processing or a
    /// recorded failure) through the persisted pending queue, its journal
    /// moved into the entry in the same step (`pending`).
    pub(super) fn finish(&mut self, complete: bool, reason: Option<String>) -> std::io::Result<()> {
        self.sync()?;
        let Some(g) = self.grid.take() else {
            return Ok(());
        };
        let journal = g.journal.path().to_path_buf();
        let (scan, meta) = self.closed(g, complete, reason);
        self.record(&scan, meta.clone(), Some(&journal))?;
        super::crash_point("grid-queued");
        self.shared.grids_closed.fetch_add(1, Ordering::SeqCst);
        count_closed(&self.shared.metrics, &meta);
        self.shared.set_status(
            DaemonState::Idle,
            format!("idle: grid {} closed, waiting for the next", meta.grid_id),
        );
        self.shared.set_progress(Progress::Idle {
            last_grid_id: meta.grid_id,
            coverage: meta.coverage,
        });
        Ok(())
    }

    /// The scan and record of a grid that ends now.
    pub(super) fn closed(
        &self,
        g: OpenGrid,
        complete: bool,
        reason: Option<String>,
    ) -> (Scan, GridMeta) {
        let min = self.shared.config().scan.min_coverage;
        let reasons = reason.into_iter().chain(g.damage).collect();
        let outcome = GridOutcome::judge(g.received, g.nodes.len(), complete, reasons, min);
        let meta = GridMeta {
            instrument: self.shared.instrument.clone(),
            grid_id: g.grid_id,
            device_id: g.device_id,
            nu: g.nu,
            nv: g.nv,
            started_ms: g.started_ms,
            ended_ms: now_ms(),
            points: g.received,
            coverage: outcome.coverage,
            complete: outcome.complete,
            process: outcome.process,
            reason: outcome.reason,
            counters: g.counters,
            recovered: g.recovered,
            merged: None,
            source_file: None,
            part: Some(g.part),
        };
        let scan = Scan {
            nu: g.nu as usize,
            nv: g.nv as usize,
            nodes: g.nodes,
        };
        (scan, meta)
    }

    pub(super) fn record_failure(
        &mut self,
        grid_id: u32,
        nu: u32,
        nv: u32,
        scan: &Scan,
        reason: &str,
    ) -> std::io::Result<()> {
        let outcome = GridOutcome::refused(reason.to_string());
        let meta = GridMeta {
            instrument: self.shared.instrument.clone(),
            grid_id,
            device_id: self.device_id.clone(),
            nu,
            nv,
            started_ms: now_ms(),
            ended_ms: now_ms(),
            coverage: outcome.coverage,
            complete: outcome.complete,
            process: outcome.process,
            reason: outcome.reason,
            ..GridMeta::default()
        };
        // A refusal is never merged into a burst of short-lived grids,
        // however few points and little time it had.
        self.queue_alone(scan, &meta, None)
    }
}

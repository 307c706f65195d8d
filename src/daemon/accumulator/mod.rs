//! The grid accumulator: turns source events into lattices, journals every
//! accepted point, decides when a grid is complete, incomplete or failed,
//! and hands finished grids to the worker through the persisted pending
//! queue. Runs on its own thread; all disk writes of acquisition happen here.
//!
//! Nothing is lost silently:
//!
//! - A write to the state directory that fails (full, read only) is retried
//!   with backoff until it succeeds, logged once per episode; meanwhile no
//!   event is taken from the channel and the durable watermark stands
//!   still, so nothing more is acknowledged and the instrument keeps its
//!   data. The daemon never exits for it. A state directory that cannot be
//!   written at all is refused at start ([`Accumulator::recover`]).
//! - A damaged journal loses only its damaged records; the grid's reason
//!   says so. A journal with an unreadable header gets a failure record.
//! - A point with a non-finite coordinate is counted as rejected and its
//!   node stays empty; the grid goes on.
//! - Short-lived failed grids (fewer than [`SHORT_GRID_POINTS`] points,
//!   ended within [`SHORT_GRID_MS`] of their start) that follow each other
//!   are merged into one record instead of one directory each.
//! - A point delivered again under a token already stored (a re-read after
//!   a reconnect, a resend after a restart) is not a duplicate: only a new
//!   message for a node already measured is.

//!
//! One job a file: `recovery` (the journals at start), `assembly` (a grid
//! from its events, the handlers, closing it), `outcome` (what a closed
//! grid is: [`GridOutcome`], [`GridMeta`]), `burst` (the short-grid
//! merge), `pending` (the queue to the worker, with back-pressure),
//! `watermark` (journal sync and the durable token), `outage` (storage
//! that cannot be written), `progress` (status, progress and stall). This
//! file holds the state and the event loop.

mod assembly;
mod burst;
mod outage;
mod outcome;
mod pending;
mod progress;
mod recovery;
mod watermark;

#[cfg(test)]
mod tests;

pub use outcome::{GridMeta, GridOutcome, Merged};
pub use recovery::Resume;

use crate::daemon::journal::Counters;
use crate::runtime::Shared;
use crate::sources::{Durable, Event};
use assembly::OpenGrid;
use burst::Burst;
use outage::Outage;
use std::path::PathBuf;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A failed grid with fewer points than this...
pub const SHORT_GRID_POINTS: usize = 10;
/// ...that ended within this many ms of its start is short-lived.
pub const SHORT_GRID_MS: u64 = 2_000;

/// Fault injection for the crash tests (`tests/accumulator_crash.rs`):
/// with `FREEFORMD_CRASH_AT=<point>` in its environment the daemon aborts
/// at that point, as `kill -9` would stop it, so a test can crash it at an
/// exact step. Points: `grid-queued` (a closed grid's pending entry is
/// written). Read once per closed grid, so it costs nothing measurable.
/// Compiled into builds with debug assertions only (the tests' binary): a
/// release build, the one the package installs, has no such switch.
#[cfg(debug_assertions)]
fn crash_point(point: &str) {
    if std::env::var_os("FREEFORMD_CRASH_AT").is_some_and(|p| p == point) {
        tracing::error!(point, "FREEFORMD_CRASH_AT: aborting here");
        std::process::abort();
    }
}

#[cfg(not(debug_assertions))]
fn crash_point(_point: &str) {}

/// The acquisition state of one instrument: the open grid, the durable
/// watermark, the burst being merged and the storage outage, if any.
pub struct Accumulator {
    shared: Arc<Shared>,
    durable: Arc<Durable>,
    state_dir: PathBuf,
    grid: Option<OpenGrid>,
    device_id: String,
    /// Counters for events outside any grid.
    loose: Counters,
    last_token: u64,
    unsynced: usize,
    first_unsynced: Option<Instant>,
    refused_grid: Option<u32>,
    pending_seq: u64,
    /// When the last short-lived grid closed.
    last_short: Option<Instant>,
    burst: Option<Burst>,
    outage: Option<Outage>,
    /// The device session was refused (the status line says why).
    refused_session: bool,
}

impl Accumulator {
    /// Runs until the channel closes (the source has stopped), then syncs.
    pub fn run(mut self, rx: Receiver<Event>) {
        loop {
            match rx.recv_timeout(Duration::from_millis(20)) {
                Ok(ev) => {
                    if let Err(e) = self.handle(ev) {
                        self.stopped_with(&e);
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
            if let Err(e) = self.tick() {
                self.stopped_with(&e);
            }
        }
        if let Err(e) = self.flush_burst().and_then(|_| self.sync()) {
            tracing::error!(error = %e, "final journal sync failed");
        }
        tracing::info!("accumulator stopped, journal synced");
    }

    /// What is due without an event: the batched sync, the burst's record,
    /// progress and the stall check.
    fn tick(&mut self) -> std::io::Result<()> {
        let sync_ms = self.shared.config().state.sync_ms;
        if self
            .first_unsynced
            .is_some_and(|t| t.elapsed() >= Duration::from_millis(sync_ms))
        {
            self.sync()?;
        }
        if self.burst_due() {
            self.flush_burst()?;
        }
        if self.grid.is_some() {
            self.report_progress();
            self.check_stall()?;
        }
        Ok(())
    }

    /// One event, to its handler (`assembly`).
    fn handle(&mut self, ev: Event) -> std::io::Result<()> {
        match ev {
            Event::Hello {
                device_id,
                resume_grid,
                token,
            } => self.on_hello(device_id, resume_grid, token),
            Event::SessionRefused { device_id, reason } => {
                self.on_session_refused(&device_id, &reason)
            }
            Event::GridStarted {
                grid_id,
                nu,
                nv,
                part,
                token,
            } => self.on_grid_started(grid_id, (nu, nv), part, token),
            Event::Point {
                grid_id,
                i,
                j,
                xyz,
                token,
            } => self.on_point(grid_id, i, j, xyz, token),
            Event::PointRejected {
                grid_id,
                i,
                j,
                reason,
                token,
            } => {
                self.on_point_rejected(grid_id, (i, j), &reason, token);
                Ok(())
            }
            Event::GridEnded {
                grid_id,
                n_points,
                token,
            } => self.on_grid_ended(grid_id, n_points, token),
            Event::Aborted {
                grid_id,
                code,
                token,
            } => self.on_aborted(grid_id, &code, token),
            Event::Missed {
                grid_id,
                i,
                j,
                token,
            } => {
                self.on_missed(grid_id, (i, j), token);
                Ok(())
            }
            Event::Device { token, .. } => {
                self.note_token(token);
                Ok(())
            }
            Event::Rejected { reason } => {
                self.counters().rejected_lines += 1;
                tracing::debug!(%reason, "line rejected");
                Ok(())
            }
            Event::Gap { missing } => {
                self.counters().gaps += missing;
                tracing::warn!(missing, "sequence gap: messages lost (acks are off)");
                Ok(())
            }
            Event::Sync => self.sync(),
            Event::WholeGrid(g) => self.on_whole_grid(*g),
        }
    }
}

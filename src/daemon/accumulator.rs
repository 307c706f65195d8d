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

use super::journal::{replay, Counters, GridRecord, JournalWriter, Replay};
use crate::runtime::{DaemonState, Progress, Shared};
use crate::scan::Scan;
use crate::sources::{Durable, Event, WholeGrid};
use crate::util::backoff::Backoff;
use crate::util::fs::{sync_dir, visible_entries, write_atomic, write_json_atomic};
use crate::util::text::escaped;
use crate::util::time::now_ms;
use serde::{Deserialize, Serialize};
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A failed grid with fewer points than this...
pub const SHORT_GRID_POINTS: usize = 10;
/// ...that ended within this many ms of its start is short-lived.
pub const SHORT_GRID_MS: u64 = 2_000;
/// A short-lived grid this soon after the previous one joins its burst...
const BURST_GAP: Duration = Duration::from_millis(SHORT_GRID_MS);
/// ...and a burst gets its record at least this often (one directory per
/// this long from a device that never settles).
const BURST_MAX: Duration = Duration::from_secs(10);
/// The burst being merged, kept on disk so a crash loses none of it.
const BURST_FILE: &str = "short-grids.json";

/// How a grid ended, stored with it in the pending queue.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct GridMeta {
    pub instrument: String,
    pub grid_id: u32,
    pub device_id: String,
    pub nu: u32,
    pub nv: u32,
    pub started_ms: u64,
    pub ended_ms: u64,
    pub points: usize,
    pub coverage: f64,
    /// All announced points arrived (END count matched / Modbus done).
    pub complete: bool,
    /// Whether the numerical pipeline should run (complete, or coverage
    /// at least `min_coverage`).
    pub process: bool,
    /// Why the grid is incomplete or failed.
    pub reason: Option<String>,
    pub counters: Counters,
    /// The grid was begun by an earlier run of the daemon (replayed from
    /// its journal).
    #[serde(default)]
    pub recovered: bool,
    /// This record stands for several short-lived grids.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub merged: Option<Merged>,
    /// The file the grid was read from (`transport = "folder"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_file: Option<String>,
}

/// The short-lived grids one record stands for.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Merged {
    /// How many grids (this record's own included).
    pub grids: u64,
    pub first_grid_id: u32,
    pub last_grid_id: u32,
    /// Points they held between them (not kept).
    pub points: u64,
}

struct OpenGrid {
    grid_id: u32,
    nu: u32,
    nv: u32,
    device_id: String,
    started_ms: u64,
    nodes: Vec<Option<[f64; 3]>>,
    received: usize,
    counters: Counters,
    /// Points rejected on arrival (their nodes stay empty).
    rejected: u64,
    /// The highest token of a stored point: a point at or below it with
    /// the value already stored is delivered again, not sent again.
    high_token: u64,
    /// What replaying the journal had to skip.
    damage: Vec<String>,
    journal: JournalWriter,
    last_point: Instant,
    progress_at: Instant,
    progress_count: usize,
    recovered: bool,
}

/// What the source needs to resume after a restart.
#[derive(Clone, Debug, Default)]
pub struct Resume {
    /// Highest journaled token of the open grid, if any.
    pub token: Option<u64>,
    pub grid_id: Option<u32>,
}

/// Short-lived grids being merged into one record.
struct Burst {
    meta: GridMeta,
    started: Instant,
}

/// The state directory cannot be written (since, retries).
struct Outage {
    since: Instant,
    retries: u64,
}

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
    /// Checks that the state directory can be written, replays its
    /// journals and returns the accumulator with the open grid restored,
    /// plus what the source needs to resume.
    pub fn recover(
        shared: Arc<Shared>,
        durable: Arc<Durable>,
        state_dir: PathBuf,
    ) -> std::io::Result<(Accumulator, Resume)> {
        std::fs::create_dir_all(state_dir.join("pending"))?;
        std::fs::create_dir_all(state_dir.join("failed"))?;
        probe_writable(&state_dir)?;
        let mut acc = Accumulator {
            shared,
            durable,
            state_dir: state_dir.clone(),
            grid: None,
            device_id: String::new(),
            loose: Counters::default(),
            last_token: 0,
            unsynced: 0,
            first_unsynced: None,
            refused_grid: None,
            pending_seq: next_pending_seq(&state_dir.join("pending")),
            last_short: None,
            burst: None,
            outage: None,
            refused_session: false,
        };
        acc.recover_burst()?;
        let mut records = acc.replay_journals()?;
        records.sort_by_key(|(_, r)| r.started_ms);
        let mut resume = Resume::default();
        let last = records.pop();
        for (path, r) in records {
            // Only one grid is open at a time; an older open journal was
            // left by a run that crashed before closing it.
            acc.grid = Some(acc.open_from(&path, r)?);
            acc.finish(
                false,
                Some("left open by an earlier run that stopped before the grid ended".into()),
            )?;
        }
        if let Some((path, r)) = last {
            resume.token = Some(r.mark.max(high_token(&r)));
            resume.grid_id = Some(r.grid_id);
            acc.device_id = r.device_id.clone();
            acc.resume_grid(&path, r)?;
        }
        Ok((acc, resume))
    }

    /// Every journal in the state directory, replayed; an unreadable one is
    /// set aside and its grid gets a failure record.
    fn replay_journals(&mut self) -> std::io::Result<Vec<(PathBuf, GridRecord)>> {
        let mut journals: Vec<PathBuf> = std::fs::read_dir(&self.state_dir)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "journal"))
            .collect();
        journals.sort();
        let mut records = Vec::new();
        for path in journals {
            match replay(&path)? {
                Replay::Grid { record, truncated } => {
                    if truncated > 0 {
                        tracing::warn!(journal = %path.display(), truncated, "torn journal tail truncated");
                    }
                    for d in &record.damage {
                        tracing::error!(journal = %path.display(), damage = %d, "damaged journal records skipped");
                    }
                    tracing::info!(
                        grid = record.grid_id,
                        points = record.points.len(),
                        "journal replayed"
                    );
                    records.push((path, record));
                }
                Replay::Quarantined { to, reason } => {
                    tracing::error!(journal = %path.display(), quarantined = %to.display(), %reason, "unreadable journal set aside");
                    self.unreadable_journal(&path, &to, &reason)?;
                }
            }
        }
        Ok(records)
    }

    /// The failure record of a grid whose journal header is unreadable,
    /// when the file name says which grid it was.
    fn unreadable_journal(&mut self, path: &Path, to: &Path, reason: &str) -> std::io::Result<()> {
        let name = path.file_name().unwrap_or_default().to_string_lossy();
        let Some(id) = name
            .strip_prefix("grid-")
            .and_then(|n| n.strip_suffix(".journal"))
            .and_then(|n| n.parse::<u32>().ok())
        else {
            return Ok(());
        };
        let why = format!(
            "the journal {name} cannot be read ({reason}); it was set aside as {}",
            to.display()
        );
        self.record_failure(id, 0, 0, &Scan::new(0, 0), &why)
    }

    /// Restores the newest open grid; closes it if its journal says it ended.
    fn resume_grid(&mut self, path: &Path, r: GridRecord) -> std::io::Result<()> {
        let ended = r.end;
        let aborted = r.abort.clone();
        self.grid = Some(self.open_from(path, r)?);
        if let Some(n) = ended {
            let complete = self
                .grid
                .as_ref()
                .is_some_and(|g| g.received == n as usize && g.received > 0);
            self.finish(
                complete,
                (!complete).then(|| format!("END announced {n} points")),
            )?;
        } else if let Some(code) = aborted {
            self.finish(false, Some(format!("aborted by the device ({code})")))?;
        }
        Ok(())
    }

    fn open_from(&mut self, path: &Path, r: GridRecord) -> std::io::Result<OpenGrid> {
        let mut nodes = vec![None; (r.nu as usize) * (r.nv as usize)];
        let mut received = 0;
        for (_, i, j, xyz) in &r.points {
            let k = *i as usize * r.nv as usize + *j as usize;
            if k < nodes.len() && nodes[k].is_none() {
                nodes[k] = Some(*xyz);
                received += 1;
            }
        }
        let high = high_token(&r);
        self.last_token = self.last_token.max(r.mark).max(high);
        Ok(OpenGrid {
            grid_id: r.grid_id,
            nu: r.nu,
            nv: r.nv,
            device_id: r.device_id,
            started_ms: r.started_ms,
            nodes,
            received,
            counters: r.counters,
            rejected: r.rejected,
            high_token: high,
            damage: r.damage,
            journal: JournalWriter::append_to(path)?,
            last_point: Instant::now(),
            progress_at: Instant::now(),
            progress_count: received,
            recovered: true,
        })
    }

    fn counters(&mut self) -> &mut Counters {
        match self.grid.as_mut() {
            Some(g) => &mut g.counters,
            None => &mut self.loose,
        }
    }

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

    /// Storage errors are retried until they heal; one only comes back here
    /// when the daemon stops during the retries.
    fn stopped_with(&self, e: &std::io::Error) {
        tracing::error!(error = %e, "stopping before the state directory could be written: what was not acknowledged stays with the instrument");
    }

    /// Runs `op` until it succeeds: a failure starts (or continues) a
    /// storage outage, logged once, with acknowledgements stopped and
    /// retries at growing intervals. Only a stop ends the retries.
    fn durably<T>(
        &mut self,
        what: &str,
        mut op: impl FnMut(&mut Self) -> std::io::Result<T>,
    ) -> std::io::Result<T> {
        let mut backoff = Backoff::new(Duration::from_millis(100), Duration::from_secs(5));
        loop {
            match op(self) {
                Ok(v) => {
                    self.storage_back();
                    return Ok(v);
                }
                Err(e) => {
                    if self.shared.shutdown.load(Ordering::SeqCst) {
                        return Err(e);
                    }
                    self.storage_down(what, &e);
                    self.shared.sleep(backoff.next_delay());
                }
            }
        }
    }

    fn storage_down(&mut self, what: &str, e: &std::io::Error) {
        if let Some(o) = self.outage.as_mut() {
            o.retries += 1;
            return;
        }
        // Out of descriptors is not a state directory fault: say which.
        let cause = match e.raw_os_error() {
            Some(libc::EMFILE | libc::ENFILE) => "no file descriptor left",
            _ => "state directory not writable",
        };
        tracing::error!(state = %self.state_dir.display(), error = %e, "{cause} (cannot {what}): acknowledgements stopped, the instrument keeps its data; retrying until it can");
        self.durable.set_storage_down(true);
        self.shared.set_status(
            DaemonState::StorageNotWritable,
            format!("{cause} ({e}): acquisition paused, retrying"),
        );
        self.outage = Some(Outage {
            since: Instant::now(),
            retries: 0,
        });
    }

    fn storage_back(&mut self) {
        let Some(o) = self.outage.take() else {
            return;
        };
        tracing::info!(
            after_s = format!("{:.1}", o.since.elapsed().as_secs_f64()),
            retries = o.retries,
            "state directory writable again: acquisition resumes"
        );
        self.durable.set_storage_down(false);
        match self.grid.as_mut() {
            // The stall clock stood still with the grid; the next tick
            // says "grid N: ..." (acquiring) again.
            Some(g) => {
                g.last_point = Instant::now();
                self.shared.set_status(
                    DaemonState::Acquiring,
                    format!("grid {}: resuming", g.grid_id),
                );
            }
            None => self.shared.set_status(
                DaemonState::Idle,
                "idle: state directory writable again".into(),
            ),
        }
    }

    fn tick(&mut self) -> std::io::Result<()> {
        let sync_ms = self.shared.config().state.sync_ms;
        if self
            .first_unsynced
            .is_some_and(|t| t.elapsed() >= Duration::from_millis(sync_ms))
        {
            self.sync()?;
        }
        let burst_due = self.burst.as_ref().is_some_and(|b| {
            b.started.elapsed() >= BURST_MAX
                || self.last_short.is_some_and(|t| t.elapsed() >= BURST_GAP)
        });
        if burst_due {
            self.flush_burst()?;
        }
        if self.grid.is_some() {
            self.report_progress();
            self.check_stall()?;
        }
        Ok(())
    }

    /// The status line, the progress topic and a log line every 2 s.
    fn report_progress(&mut self) {
        let Some(g) = self.grid.as_mut() else {
            return;
        };
        let total = g.nodes.len();
        if g.progress_at.elapsed() >= Duration::from_secs(2) && g.received != g.progress_count {
            let rate =
                (g.received - g.progress_count) as f64 / g.progress_at.elapsed().as_secs_f64();
            tracing::info!(
                grid = g.grid_id,
                points = g.received,
                of = total,
                rate = format!("{rate:.0}/s"),
                coverage = format!("{:.1}%", 100.0 * g.received as f64 / total as f64),
                "acquiring"
            );
            g.progress_at = Instant::now();
            g.progress_count = g.received;
        }
        self.shared.set_status(
            DaemonState::Acquiring,
            format!("grid {}: {}/{} points", g.grid_id, g.received, total),
        );
        self.shared.set_progress(Progress::Acquiring {
            grid_id: g.grid_id,
            points: g.received,
            lattice_points: total,
            coverage: g.received as f64 / total.max(1) as f64,
        });
    }

    fn check_stall(&mut self) -> std::io::Result<()> {
        let stall = Duration::from_secs_f64(self.shared.config().scan.stall_timeout_s);
        let Some(g) = self.grid.as_ref() else {
            return Ok(());
        };
        if g.last_point.elapsed() < stall {
            return Ok(());
        }
        let secs = stall.as_secs_f64();
        tracing::warn!(grid = g.grid_id, "no point for {secs} s: grid stalled");
        self.finish(false, Some(format!("stalled: no point for {secs} s")))
    }

    fn sync(&mut self) -> std::io::Result<()> {
        let token = self.last_token;
        if let Some(g) = self.grid.as_mut() {
            g.journal.mark(token, &g.counters, g.rejected);
        }
        let t0 = std::time::Instant::now();
        self.durably("sync the journal", |acc| match acc.grid.as_mut() {
            Some(g) => g.journal.sync(),
            None => Ok(()),
        })?;
        let m = &self.shared.metrics;
        crate::runtime::Metrics::observe(&m.journal_sync, t0.elapsed().as_secs_f64());
        self.unsynced = 0;
        self.first_unsynced = None;
        self.durable.advance(token);
        Ok(())
    }

    fn stored(&mut self) -> std::io::Result<()> {
        self.unsynced += 1;
        if self.first_unsynced.is_none() {
            self.first_unsynced = Some(Instant::now());
        }
        if self.unsynced >= self.shared.config().state.sync_points {
            self.sync()?;
        }
        Ok(())
    }

    fn note_token(&mut self, token: u64) {
        self.last_token = self.last_token.max(token);
        // Nothing pending on disk: the token is durable as it stands.
        if self.unsynced == 0 {
            self.durable.advance(self.last_token);
        }
    }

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
                token,
            } => self.on_grid_started(grid_id, nu, nv, token),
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

    /// A grid that arrived whole (a file) goes straight to the pending
    /// queue; its token is durable once the entry is. It has no journal:
    /// until its source sees the token durable, the file itself is what a
    /// restart reads again.
    fn on_whole_grid(&mut self, g: WholeGrid) -> std::io::Result<()> {
        let total = g.scan.nodes.len();
        let points = g.scan.measured();
        let coverage = points as f64 / total.max(1) as f64;
        let min = self.shared.config().scan.min_coverage;
        let complete = points == total && points > 0;
        let process = (complete || coverage >= min) && points > 0;
        let reason = (!process).then(|| {
            format!(
                "coverage {:.1} % is below min_coverage {:.1} %",
                coverage * 100.0,
                min * 100.0
            )
        });
        let meta = GridMeta {
            instrument: self.shared.instrument.clone(),
            grid_id: g.grid_id,
            device_id: g.device_id,
            nu: g.scan.nu as u32,
            nv: g.scan.nv as u32,
            started_ms: g.started_ms,
            ended_ms: g.ended_ms,
            points,
            coverage,
            complete,
            process,
            reason,
            source_file: Some(g.source_file),
            ..GridMeta::default()
        };
        log_closed(&meta);
        self.flush_burst()?;
        self.enqueue(&g.scan, &meta)?;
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
    fn on_hello(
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
    fn on_session_refused(&mut self, device_id: &str, reason: &str) -> std::io::Result<()> {
        tracing::error!(device = %escaped(&device_id), reason = %escaped(&reason), "device session refused: nothing of it is taken in");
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
    fn on_grid_started(
        &mut self,
        grid_id: u32,
        nu: u32,
        nv: u32,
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
            JournalWriter::create(&path, grid_id, nu, nv, &device, started_ms)
        })?;
        tracing::info!(grid = grid_id, nu, nv, "grid started");
        self.grid = Some(OpenGrid {
            grid_id,
            nu,
            nv,
            device_id: device,
            started_ms,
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
    fn on_point(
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
    fn on_point_rejected(&mut self, grid_id: u32, node: (u32, u32), reason: &str, token: u64) {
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

    /// END: complete when the announced count arrived (Modbus, which
    /// announces none: when no point was rejected).
    fn on_grid_ended(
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

    fn on_aborted(&mut self, grid_id: u32, code: &str, token: u64) -> std::io::Result<()> {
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
    /// recorded failure) through the persisted pending queue, then removes
    /// its journal.
    fn finish(&mut self, complete: bool, reason: Option<String>) -> std::io::Result<()> {
        self.sync()?;
        let Some(g) = self.grid.take() else {
            return Ok(());
        };
        let journal = g.journal.path().to_path_buf();
        let (scan, meta) = self.closed(g, complete, reason);
        self.record(&scan, meta.clone())?;
        self.durably("remove a closed journal", |acc| {
            match std::fs::remove_file(&journal) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(e),
                _ => {}
            }
            sync_dir(&acc.state_dir)
        })?;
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
    fn closed(&self, g: OpenGrid, complete: bool, reason: Option<String>) -> (Scan, GridMeta) {
        let total = g.nodes.len();
        let coverage = g.received as f64 / total.max(1) as f64;
        let min = self.shared.config().scan.min_coverage;
        // Nothing to process without a point, whatever was announced.
        let process = (complete || coverage >= min) && g.received > 0;
        let mut reason = reason.into_iter().chain(g.damage).collect::<Vec<_>>();
        if reason.is_empty() && g.received == 0 {
            reason.push("no point arrived".into());
        }
        let reason = (!reason.is_empty()).then(|| reason.join("; "));
        let reason = match (&reason, process) {
            (Some(r), false) => Some(format!(
                "{r}; coverage {:.1} % is below min_coverage {:.1} %",
                coverage * 100.0,
                min * 100.0
            )),
            _ => reason,
        };
        let meta = GridMeta {
            instrument: self.shared.instrument.clone(),
            grid_id: g.grid_id,
            device_id: g.device_id,
            nu: g.nu,
            nv: g.nv,
            started_ms: g.started_ms,
            ended_ms: now_ms(),
            points: g.received,
            coverage,
            complete,
            process,
            reason,
            counters: g.counters,
            recovered: g.recovered,
            merged: None,
            source_file: None,
        };
        let scan = Scan {
            nu: g.nu as usize,
            nv: g.nv as usize,
            nodes: g.nodes,
        };
        (scan, meta)
    }

    /// Queues the record of a closed grid, or merges a short-lived one
    /// into the burst it belongs to.
    fn record(&mut self, scan: &Scan, meta: GridMeta) -> std::io::Result<()> {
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
    fn flush_burst(&mut self) -> std::io::Result<()> {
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
    fn recover_burst(&mut self) -> std::io::Result<()> {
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

    fn enqueue(&mut self, scan: &Scan, meta: &GridMeta) -> std::io::Result<()> {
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

    fn record_failure(
        &mut self,
        grid_id: u32,
        nu: u32,
        nv: u32,
        scan: &Scan,
        reason: &str,
    ) -> std::io::Result<()> {
        let meta = GridMeta {
            instrument: self.shared.instrument.clone(),
            grid_id,
            device_id: self.device_id.clone(),
            nu,
            nv,
            started_ms: now_ms(),
            ended_ms: now_ms(),
            reason: Some(reason.to_string()),
            ..GridMeta::default()
        };
        self.record(scan, meta)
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

/// Fails unless a file can be created, written, synced and removed in
/// `dir`: a state directory that cannot keep a journal is refused before
/// any data is taken in.
fn probe_writable(dir: &Path) -> std::io::Result<()> {
    let probe = dir.join(".write-probe");
    let attempt = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&probe)?;
        f.write_all(b"freeformd\n")?;
        f.sync_all()?;
        std::fs::remove_file(&probe)?;
        sync_dir(dir)
    };
    attempt().map_err(|e| {
        std::io::Error::new(
            e.kind(),
            format!(
                "the state directory {} is not writable ({e}): no journal can be kept, so no data is taken in",
                dir.display()
            ),
        )
    })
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

fn log_closed(meta: &GridMeta) {
    warn_rejected_rate(meta);
    if meta.complete {
        tracing::info!(grid = meta.grid_id, points = meta.points, "grid complete");
    } else {
        tracing::warn!(
            grid = meta.grid_id,
            points = meta.points,
            reason = meta.reason.as_deref().unwrap_or(""),
            process = meta.process,
            "grid incomplete"
        );
    }
}

/// Above this fraction of rejected lines per point a grid's link is
/// suspect (noise, wrong baud, a wrong format) and says so, even when the
/// grid completes.
const REJECTED_RATE_WARNING: f64 = 0.01;

fn warn_rejected_rate(meta: &GridMeta) {
    let rejected = meta.counters.rejected_lines;
    let rate = rejected as f64 / (meta.points as f64).max(1.0);
    if rate > REJECTED_RATE_WARNING {
        tracing::warn!(
            grid = meta.grid_id,
            rejected,
            points = meta.points,
            rate_pct = %crate::util::num::sig(rate * 100.0, 3),
            "many lines of this grid were rejected (more than 1 % of its points): check the link and the device's format"
        );
    }
}

/// The highest token of a point in a journal.
fn high_token(r: &GridRecord) -> u64 {
    r.points.iter().map(|p| p.0).max().unwrap_or(0)
}

fn pending_count(dir: &Path) -> usize {
    visible_entries(dir).map_or(0, |v| v.len())
}

fn next_pending_seq(dir: &Path) -> u64 {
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

/// Adds a closed grid's points and rejections to the `/metrics` counters.
fn count_closed(m: &crate::runtime::Metrics, meta: &GridMeta) {
    let c = &meta.counters;
    m.points_accepted
        .fetch_add(meta.points as u64, Ordering::Relaxed);
    for (counter, n) in [
        (&m.rejected_lines, c.rejected_lines),
        (&m.duplicates, c.duplicates),
        (&m.conflicts, c.conflicts),
        (&m.out_of_range, c.out_of_range),
        (&m.gaps, c.gaps),
    ] {
        counter.fetch_add(n, Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    struct Fixture {
        acc: Accumulator,
        dir: PathBuf,
        durable: Arc<Durable>,
    }

    fn fixture(name: &str, setup: impl FnOnce(&Path)) -> Fixture {
        let dir = std::env::temp_dir().join(format!("freeformd-acc-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        setup(&dir);
        let mut cfg = Config::default();
        cfg.instrument.name = "t".into();
        let shared = Arc::new(Shared::new(cfg));
        let durable = Arc::new(Durable::default());
        let (acc, _) = Accumulator::recover(shared, durable.clone(), dir.clone()).unwrap();
        Fixture { acc, dir, durable }
    }

    impl Fixture {
        fn feed(&mut self, events: impl IntoIterator<Item = Event>) {
            for ev in events {
                self.acc.handle(ev).unwrap();
            }
        }

        /// The pending queue, oldest first.
        fn pending(&self) -> Vec<(GridMeta, Scan)> {
            visible_entries(&self.dir.join("pending"))
                .unwrap()
                .iter()
                .map(|d| {
                    let m = serde_json::from_slice(&std::fs::read(d.join("meta.json")).unwrap());
                    let s = Scan::from_csv(&std::fs::read_to_string(d.join("scan.csv")).unwrap());
                    (m.unwrap(), s.unwrap_or(Scan::new(0, 0)))
                })
                .collect()
        }
    }

    impl Drop for Fixture {
        fn drop(&mut self) {
            if !std::thread::panicking() {
                let _ = std::fs::remove_dir_all(&self.dir);
            }
        }
    }

    fn start(grid_id: u32, token: u64) -> Event {
        Event::GridStarted {
            grid_id,
            nu: 2,
            nv: 3,
            token,
        }
    }

    fn pt(grid_id: u32, k: u32, z: f64, token: u64) -> Event {
        Event::Point {
            grid_id,
            i: k / 3,
            j: k % 3,
            xyz: [k as f64, 1.0, z],
            token,
        }
    }

    fn end(grid_id: u32, n: Option<u32>, token: u64) -> Event {
        Event::GridEnded {
            grid_id,
            n_points: n,
            token,
        }
    }

    /// Grid 7 with the points `ks` (z = 0) and END announcing `n`.
    fn grid(grid_id: u32, ks: &[u32], n: Option<u32>) -> Vec<Event> {
        let mut v = vec![start(grid_id, 1)];
        v.extend(ks.iter().map(|&k| pt(grid_id, k, 0.0, 10 + k as u64)));
        v.push(end(grid_id, n, 20));
        v
    }

    #[test]
    fn a_grid_whose_announced_points_all_arrived_is_queued_complete() {
        let mut f = fixture("complete", |_| {});
        f.feed(grid(7, &[5, 0, 1, 2, 3, 4], Some(6)));
        let q = f.pending();
        assert_eq!(q.len(), 1);
        let (m, s) = &q[0];
        assert_eq!(
            (m.grid_id, m.points, m.complete, m.process),
            (7, 6, true, true)
        );
        assert_eq!((m.coverage, m.reason.as_deref()), (1.0, None));
        assert_eq!(s.get(1, 2), Some([5.0, 1.0, 0.0]));
        assert!(!f.dir.join("grid-7.journal").exists());
        assert_eq!(f.durable.get(), 20, "everything up to END is durable");
    }

    #[test]
    fn a_missing_point_makes_the_grid_incomplete_and_below_min_coverage_failed() {
        let mut f = fixture("incomplete", |_| {});
        f.feed(grid(7, &[0, 1, 2, 3, 4], Some(6)));
        let (m, s) = &f.pending()[0];
        assert!(!m.complete && !m.process);
        let why = m.reason.as_deref().unwrap();
        assert!(
            why.contains("END announced 6 points, 5 arrived") && why.contains("below min_coverage"),
            "{why}"
        );
        assert_eq!(s.measured(), 5, "the points are kept with the failure");
    }

    #[test]
    fn duplicates_conflicts_and_deliveries_again_are_told_apart() {
        let mut f = fixture("dups", |_| {});
        f.feed([start(7, 1), pt(7, 0, 0.0, 10)]);
        // The same message again (a re-read, a resend): nothing happened.
        f.feed([pt(7, 0, 0.0, 10)]);
        // The same value under a new SEQ: the device sent it twice.
        f.feed([pt(7, 0, 0.0, 11)]);
        // Another value: a conflict, the first is kept.
        f.feed([pt(7, 0, 0.5, 12)]);
        // Out of the lattice.
        f.feed([Event::Point {
            grid_id: 7,
            i: 2,
            j: 0,
            xyz: [0.0; 3],
            token: 13,
        }]);
        f.feed((1..6).map(|k| pt(7, k, 0.0, 20 + k as u64)));
        f.feed([end(7, Some(6), 30)]);
        let (m, s) = &f.pending()[0];
        assert!(m.complete);
        let c = m.counters;
        assert_eq!((c.duplicates, c.conflicts, c.out_of_range), (1, 1, 1));
        assert_eq!(s.get(0, 0), Some([0.0, 1.0, 0.0]));
    }

    #[test]
    fn a_rejected_point_is_counted_and_leaves_its_node_empty() {
        let mut f = fixture("rejected", |_| {});
        f.feed([start(7, 1)]);
        f.feed((0..5).map(|k| pt(7, k, 0.0, 10 + k as u64)));
        f.feed([
            Event::PointRejected {
                grid_id: 7,
                i: 1,
                j: 2,
                reason: "non-finite coordinate".into(),
                token: 15,
            },
            // Modbus: no count announced.
            end(7, None, 16),
        ]);
        let (m, s) = &f.pending()[0];
        assert!(!m.complete);
        assert_eq!(
            m.reason.as_deref().unwrap(),
            "1 of 6 points rejected; coverage 83.3 % is below min_coverage 100.0 %"
        );
        assert_eq!(m.counters.rejected_lines, 1);
        assert_eq!(s.get(1, 2), None);
        assert_eq!(f.durable.get(), 16, "the rejected point is acknowledged");
    }

    /// GRID of 4 x 3 and its first ten points (not a short-lived grid).
    fn ten_points(grid_id: u32, token: u64) -> Vec<Event> {
        let mut v = vec![Event::GridStarted {
            grid_id,
            nu: 4,
            nv: 3,
            token,
        }];
        v.extend((0..10).map(|k| pt(grid_id, k, 0.0, token + 1 + k as u64)));
        v
    }

    #[test]
    fn a_new_grid_or_a_new_session_ends_the_open_grid() {
        let mut f = fixture("superseded", |_| {});
        f.feed(ten_points(7, 1));
        f.feed(ten_points(8, 20));
        f.feed([Event::Hello {
            device_id: "CMM01".into(),
            resume_grid: None,
            token: 40,
        }]);
        let q = f.pending();
        assert_eq!(q.len(), 2);
        assert!(q[0]
            .0
            .reason
            .as_deref()
            .unwrap()
            .contains("grid 8 began before grid 7 ended"));
        assert!(q[1]
            .0
            .reason
            .as_deref()
            .unwrap()
            .contains("restarted without resuming grid 8"));
        // A session that resumes the grid keeps it open.
        f.feed(ten_points(9, 50));
        f.feed([Event::Hello {
            device_id: "CMM01".into(),
            resume_grid: Some(9),
            token: 70,
        }]);
        assert_eq!(f.pending().len(), 2);
    }

    #[test]
    fn an_oversized_grid_is_refused_with_a_failure_record() {
        let mut f = fixture("oversized", |_| {});
        f.feed([
            Event::GridStarted {
                grid_id: 3,
                nu: 100_000,
                nv: 100_000,
                token: 1,
            },
            pt(3, 0, 0.0, 2),
        ]);
        let (m, _) = &f.pending()[0];
        assert_eq!((m.grid_id, m.process), (3, false));
        assert!(m.reason.as_deref().unwrap().contains("max_points"));
        assert_eq!(
            m.counters.rejected_lines, 0,
            "its points are not counted as strays"
        );
    }

    #[test]
    fn short_lived_failed_grids_in_a_row_are_merged_into_one_record() {
        let mut f = fixture("burst", |_| {});
        // Grids 1..=5 each superseded at once, with a point or none.
        for g in 1..=5 {
            f.feed([start(g, g as u64 * 10), pt(g, 0, 0.0, g as u64 * 10 + 1)]);
        }
        assert!(f.dir.join(BURST_FILE).exists(), "the burst is kept on disk");
        // A real grid: the burst gets its record first.
        f.feed(grid(6, &[0, 1, 2, 3, 4, 5], Some(6)));
        let q = f.pending();
        let ids: Vec<u32> = q.iter().map(|(m, _)| m.grid_id).collect();
        assert_eq!(
            ids,
            [1, 2, 6],
            "grid 1 has its own record, 2..=5 one together"
        );
        assert_eq!(q[0].0.merged, None);
        let merged = q[1].0.merged.clone().unwrap();
        assert_eq!(
            merged,
            Merged {
                grids: 4,
                first_grid_id: 2,
                last_grid_id: 5,
                points: 4
            }
        );
        let why = q[1].0.reason.as_deref().unwrap();
        assert!(why.starts_with("4 grids (2 to 5)"), "{why}");
        assert!(why.contains("grid 6 began before grid 5 ended"), "{why}");
        assert!(q[2].0.complete);
        assert!(!f.dir.join(BURST_FILE).exists());
    }

    #[test]
    fn a_burst_left_by_a_crash_gets_its_record_at_the_next_start() {
        let meta = GridMeta {
            grid_id: 2,
            merged: Some(Merged {
                grids: 3,
                first_grid_id: 2,
                last_grid_id: 4,
                points: 0,
            }),
            ..GridMeta::default()
        };
        let f = fixture("burst-crash", |d| {
            write_json_atomic(&d.join(BURST_FILE), &meta).unwrap();
        });
        let q = f.pending();
        assert_eq!(q.len(), 1);
        assert_eq!(q[0].0, meta);
        assert!(!f.dir.join(BURST_FILE).exists());
    }

    fn journal(dir: &Path, grid_id: u32, points: &[(u64, u32)], end: Option<u32>) -> PathBuf {
        let p = dir.join(format!("grid-{grid_id}.journal"));
        let mut w = JournalWriter::create(&p, grid_id, 2, 3, "CMM01", 1).unwrap();
        for &(token, k) in points {
            w.point(token, k / 3, k % 3, [k as f64, 1.0, 0.0]);
        }
        if let Some(n) = end {
            w.end(n);
        }
        w.sync().unwrap();
        p
    }

    #[test]
    fn a_resumed_grid_does_not_count_points_it_is_sent_again_as_duplicates() {
        let mut f = fixture("resume", |d| {
            journal(d, 7, &[(11, 0), (12, 1), (13, 2)], None);
        });
        // The device resends what was not yet acknowledged, then the rest.
        f.feed((1..6).map(|k| pt(7, k, 0.0, 11 + k as u64)));
        f.feed([end(7, Some(6), 20)]);
        let (m, _) = &f.pending()[0];
        assert!(m.complete && m.recovered);
        assert_eq!(m.counters.duplicates, 0);
    }

    #[test]
    fn a_damaged_journal_record_costs_that_point_and_is_named_in_the_reason() {
        let f = fixture("damaged", |d| {
            let p = journal(d, 7, &[(11, 0), (12, 1), (13, 2), (14, 3)], Some(4));
            let mut b = std::fs::read(&p).unwrap();
            b[34 + 49 + 30] ^= 0xFF; // inside point 1
            std::fs::write(&p, b).unwrap();
        });
        let (m, s) = &f.pending()[0];
        assert_eq!(m.points, 3);
        assert_eq!(s.get(0, 1), None);
        let why = m.reason.as_deref().unwrap();
        assert!(
            why.contains("grid-7.journal") && why.contains("checksum"),
            "{why}"
        );
    }

    #[test]
    fn a_journal_with_a_damaged_header_gets_a_failure_record() {
        let f = fixture("header", |d| {
            let p = journal(d, 9, &[(11, 0)], None);
            let mut b = std::fs::read(&p).unwrap();
            b[6] ^= 0xFF;
            std::fs::write(&p, b).unwrap();
        });
        let (m, _) = &f.pending()[0];
        assert_eq!((m.grid_id, m.process), (9, false));
        let why = m.reason.as_deref().unwrap();
        assert!(
            why.contains("header") && why.contains("grid-9.corrupt"),
            "{why}"
        );
    }
}

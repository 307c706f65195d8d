//! Journal recovery at start: the state directory is probed, every
//! journal replayed (an unreadable one quarantined with a failure record),
//! journals older than the newest closed as left open, and the newest
//! restored as the open grid (or closed, when its journal says it ended).

use super::assembly::OpenGrid;
use super::pending::{complete_staged, next_pending_seq};
use super::{Accumulator, Counters};
use crate::daemon::journal::{replay, GridRecord, JournalWriter, Replay};
use crate::protocol::part::PartId;
use crate::runtime::Shared;
use crate::scan::Scan;
use crate::sources::Durable;
use crate::util::fs::sync_dir;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// What the source needs to resume after a restart.
#[derive(Clone, Debug, Default)]
pub struct Resume {
    /// Highest journaled token of the newest journal, if any: where the
    /// source's stream goes on (its grid may have closed at recovery).
    pub token: Option<u64>,
    /// The grid still open after recovery (its journal had no END or
    /// ABORT), which the source resumes.
    pub grid_id: Option<u32>,
    /// The newest grid a journal held, open or closed at recovery (the
    /// built-in instrument numbers its grids after it).
    pub last_grid_id: Option<u32>,
    /// The open grid's journal lost records after this token (damaged on
    /// disk): a source whose device resends (CMML/1 with acks) asks for
    /// everything after it, so the grid can complete.
    pub resend_after: Option<u64>,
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
        for entry in complete_staged(&state_dir.join("pending"))? {
            tracing::info!(entry = %entry.display(), "a grid queued as the daemon stopped was put in place");
        }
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
        let merged_last = acc.recover_burst()?;
        let mut records = acc.replay_journals()?;
        // A journal of the grid the burst merged last is in the burst
        // already (the crash came before its removal).
        if let Some(key) = merged_last {
            records.retain(|(path, r)| !(key.is_of(r) && removed_as_merged(path)));
        }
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
            resume.last_grid_id = Some(r.grid_id);
            let damaged_after = r.damaged_after;
            acc.device_id = r.device_id.clone();
            acc.resume_grid(&path, r)?;
            // Resumed only if its journal did not say it ended.
            resume.grid_id = acc.grid.as_ref().map(|g| g.grid_id);
            resume.resend_after = damaged_after.filter(|_| resume.grid_id.is_some());
            if let (Some(t), Some(grid)) = (resume.resend_after, resume.grid_id) {
                tracing::warn!(
                    grid,
                    after_seq = t & 0xFFFF_FFFF,
                    "the open grid's journal lost records after this SEQ: asked again where the device can resend"
                );
            }
        }
        Ok((acc, resume))
    }

    /// Every journal in the state directory, replayed; an unreadable one is
    /// set aside and its grid gets a failure record.
    pub(super) fn replay_journals(&mut self) -> std::io::Result<Vec<(PathBuf, GridRecord)>> {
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
    pub(super) fn unreadable_journal(
        &mut self,
        path: &Path,
        to: &Path,
        reason: &str,
    ) -> std::io::Result<()> {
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
    pub(super) fn resume_grid(&mut self, path: &Path, r: GridRecord) -> std::io::Result<()> {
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

    pub(super) fn open_from(&mut self, path: &Path, r: GridRecord) -> std::io::Result<OpenGrid> {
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
            part: r.part.unwrap_or_else(PartId::device),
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
}

/// Removes the journal of a grid the burst had merged before a crash;
/// `false` (the grid is closed again) if it cannot be removed.
fn removed_as_merged(journal: &Path) -> bool {
    tracing::info!(journal = %journal.display(), "journal of a grid already merged into a burst removed");
    std::fs::remove_file(journal).is_ok()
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

/// The highest token of a point in a journal.
fn high_token(r: &GridRecord) -> u64 {
    r.points.iter().map(|p| p.0).max().unwrap_or(0)
}

//! The watched export folder: a measuring program writes one result file
//! per part into a folder, freeformd takes each file once, as one grid.
//!
//! When a file is complete ([`settle`], a pure state machine): once its
//! writer closed it (`IN_CLOSE_WRITE`) and it then stayed still for
//! `settle_ms` (a program writing in several chunks, pausing with the file
//! open), at once when it is renamed into the folder (a program that
//! writes elsewhere and renames, which is atomic), and, where no event can
//! come (NFS and SMB/CIFS mounts report nothing of writes made by other
//! machines; files there before the start, found by the listing every
//! `rescan_ms`), once its size and mtime have not changed for `settle_ms`.
//! An empty file is never complete. A file that changes while it is read,
//! or after its claim, is read again as a new version.
//!
//! Nothing is followed ([`files`]): a candidate is opened with
//! `O_NOFOLLOW` and the descriptor checked (a regular file with one name,
//! on the folder's file system) before a byte is read. A symbolic link or
//! a hard link in the folder is moved to `rejected` unread, with a reason
//! that names only what it is; what is set aside there is group-readable,
//! not world-readable. A file that cannot be set aside or archived
//! because the disk is full stays a candidate and is tried again.
//!
//! Once, ever: before a grid is queued, the SHA-256 of the file's bytes is
//! claimed in `<state>/folder/seen/<sha>.json` (with its grid id and
//! times, fsynced). Then the grid goes to the accumulator, which writes it
//! to the pending queue; when that is durable the file is moved to
//! `archive` as `<grid id>-<name>` and the claim marked archived. A file
//! whose hash is claimed and archived is a duplicate (a second copy, an
//! identical re-save, the original after a restart): logged, archived as
//! `<grid id>-duplicate-<name>`, no second result. A claim that is not
//! archived was left by a crash between the claim and the archive move:
//! the grid is queued again with the same grid id and times, which the
//! worker writes into the same result directory (a redone job, as after
//! any crash), so there is still one result.
//!
//! A file that cannot be read as its format is moved to `rejected` with
//! `<name>.reason.txt` (the reason written first, so a rejected file never
//! lacks it). The file being read is marked in `<state>/folder/reading`
//! first: a run that dies reading it (killed for memory, a crash) leaves
//! the mark, and the next start rejects that file before reading anything,
//! so no file in the folder can stop the daemon at every start. A folder the daemon may only read (archive and rejected
//! elsewhere) keeps its files: they are copied, remembered by size and
//! mtime, and not taken again in this run (after a restart their claims
//! make them duplicates).

use super::events::{Durable, Event, WholeGrid};
use crate::config::{FolderConfig, FolderFormat};
use crate::runtime::{DaemonState, Shared};
use crate::scan::{
    qif_scan_of_bytes, read_csv_stream_of, read_scan_bytes_of, FileDigest, Scan, ScanFileError,
};
use crate::util::episode::Episode;
use crate::util::fs::{sync_dir, write_atomic, write_json_atomic};
use crate::util::text::escaped;
use crate::util::time::now_ms;
use files::Opened;
use serde::{Deserialize, Serialize};
use settle::{Candidate, Heard, Kind, Look, Next};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, SyncSender};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

pub mod files;
pub mod settle;

/// How often the source looks at its candidates (and the shutdown flag).
const TICK: Duration = Duration::from_millis(25);

pub(crate) struct FolderSource {
    pub cfg: FolderConfig,
    pub shared: Arc<Shared>,
    pub(crate) durable: Arc<Durable>,
    pub(crate) tx: SyncSender<Event>,
    /// `<state>/<instrument>/folder`: the grid counter and the claims.
    pub state: PathBuf,
}

/// A file's claim: the grid its bytes became.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
struct Claim {
    grid_id: u32,
    file: String,
    bytes: u64,
    started_ms: u64,
    ended_ms: u64,
    /// The file was moved to the archive (the grid is queued for good).
    archived: bool,
}

/// Size and mtime, as the reading mark records them.
type Signature = (u64, Option<SystemTime>);

/// `<state>/folder/reading`: the [`Reading`] in progress.
const READING: &str = "reading";

/// The file being read, marked before its bytes are read and unmarked
/// after: a mark found at start names a file the last run died reading.
#[derive(Debug, Serialize, Deserialize)]
struct Reading {
    file: String,
    signature: Signature,
}

fn signature_of(look: &Look) -> Signature {
    (look.bytes, look.mtime)
}

/// What became of a file the source took.
enum Taken {
    /// Done with it (queued, duplicate, rejected, vanished).
    Done,
    /// Queued or set aside, but the file could not leave the folder (or
    /// it is not a file to take): not taken again while it stays as is.
    LeftInPlace,
    /// Reading or moving failed for a reason that may pass (a full disk).
    Retry(std::io::Error),
    /// It changed while it was read or after its claim: its next version
    /// is read once finished.
    Changed,
}

/// What notify tells the loop.
enum Seen {
    Heard(PathBuf, Heard),
    Removed(PathBuf),
    /// The event queue overflowed.
    Lost,
}

/// The loop's memory of the folder.
struct Watch {
    candidates: HashMap<PathBuf, Candidate>,
    /// Files left in place, by their look: not taken again while it holds.
    kept: HashMap<PathBuf, Look>,
    /// The clock of the state machine.
    epoch: Instant,
    /// Failures that may pass (a full disk), logged once an episode.
    retries: Episode,
}

impl Watch {
    fn now_ms(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64
    }
}

impl FolderSource {
    /// Watches the folder until the daemon stops.
    pub fn run(mut self) {
        let (ntx, nrx) = std::sync::mpsc::channel();
        let mut watcher = None;
        let mut w = Watch {
            candidates: HashMap::new(),
            kept: HashMap::new(),
            epoch: Instant::now(),
            retries: Episode::new(Duration::from_secs(60)),
        };
        let mut next_rescan = Instant::now();
        let mut token = self.durable.get();
        let mut missing = true;
        self.set_aside_what_stopped_a_read(&mut w.kept);
        tracing::info!(folder = %self.cfg.path.display(), pattern = %self.cfg.pattern(), settle_ms = self.cfg.settle_ms, rescan_ms = self.cfg.rescan_ms, "watching the folder");
        while !self.shared.shutdown.load(Ordering::SeqCst) {
            if watcher.is_none() && Instant::now() >= next_rescan {
                watcher = self.watch(ntx.clone());
            }
            for seen in drain(&nrx, TICK) {
                self.note(seen, &mut w);
            }
            if Instant::now() >= next_rescan {
                let listed = self.rescan(&mut w);
                if listed && missing {
                    self.shared.set_status(
                        DaemonState::Idle,
                        format!("idle: watching {}", self.cfg.path.display()),
                    );
                }
                missing = !listed;
                next_rescan = Instant::now() + Duration::from_millis(self.cfg.rescan_ms);
            }
            self.take_settled(&mut w, &mut token);
        }
        drop(watcher);
        tracing::info!("folder source stopped");
    }

    /// An inotify watch on the folder; none (rescans only) when the folder
    /// is missing or the kernel has no watch left.
    fn watch(
        &mut self,
        tx: std::sync::mpsc::Sender<notify::Result<notify::Event>>,
    ) -> Option<notify::RecommendedWatcher> {
        use notify::Watcher;
        let mut w = match notify::recommended_watcher(tx) {
            Ok(w) => w,
            Err(e) => {
                tracing::warn!(error = %e, "no inotify watch: the folder is only listed every rescan_ms");
                return None;
            }
        };
        match w.watch(&self.cfg.path, notify::RecursiveMode::NonRecursive) {
            Ok(()) => Some(w),
            Err(e) => {
                tracing::warn!(folder = %self.cfg.path.display(), error = %e, "cannot watch the folder yet; listing it every rescan_ms");
                None
            }
        }
    }

    /// Whether `path` is a file this source takes: directly in the folder,
    /// not hidden, its name matching the pattern (without regard to case:
    /// Windows programs write `PART.CSV`).
    fn wanted(&self, path: &Path) -> bool {
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            return false;
        };
        let options = glob::MatchOptions {
            case_sensitive: false,
            require_literal_separator: true,
            require_literal_leading_dot: true,
        };
        path.parent() == Some(self.cfg.path.as_path())
            && glob::Pattern::new(self.cfg.pattern()).is_ok_and(|p| p.matches_with(name, options))
    }

    fn note(&self, seen: Seen, w: &mut Watch) {
        let now = w.now_ms();
        let (path, heard) = match seen {
            Seen::Removed(p) => {
                w.candidates.remove(&p);
                w.kept.remove(&p);
                return;
            }
            Seen::Lost => {
                for c in w.candidates.values_mut() {
                    c.heard(Heard::Lost, now);
                }
                return;
            }
            Seen::Heard(p, heard) => (p, heard),
        };
        if !self.wanted(&path) {
            return;
        }
        if heard != Heard::Listed {
            w.kept.remove(&path);
        }
        match w.candidates.get_mut(&path) {
            Some(c) => c.heard(heard, now),
            None => {
                w.candidates.insert(path, Candidate::new(heard, now));
            }
        }
    }

    /// Lists the folder: files (and links, to be set aside) inotify did
    /// not report become candidates. False when the folder cannot be
    /// listed (a share not mounted yet).
    fn rescan(&self, w: &mut Watch) -> bool {
        let entries = match std::fs::read_dir(&self.cfg.path) {
            Ok(rd) => rd,
            Err(e) => {
                self.shared.set_status(
                    DaemonState::WaitingForDevice,
                    format!("waiting for the folder {} ({e})", self.cfg.path.display()),
                );
                return false;
            }
        };
        let dev = files::device_of(&self.cfg.path);
        let now = w.now_ms();
        for entry in entries.flatten() {
            let path = entry.path();
            let listed = entry
                .file_type()
                .is_ok_and(|t| t.is_file() || t.is_symlink());
            if !listed || !self.wanted(&path) || w.candidates.contains_key(&path) {
                continue;
            }
            if let Some(k) = w.kept.get(&path) {
                if files::look_at(&path, dev).as_ref() == Some(k) {
                    continue;
                }
                w.kept.remove(&path);
            }
            w.candidates
                .insert(path, Candidate::new(Heard::Listed, now));
        }
        true
    }

    /// Takes every candidate that is finished, sets aside the links.
    fn take_settled(&mut self, w: &mut Watch, token: &mut u64) {
        let now = w.now_ms();
        let dev = files::device_of(&self.cfg.path);
        let mut ready: Vec<(PathBuf, Next)> = Vec::new();
        let mut ignored: Vec<(PathBuf, Look)> = Vec::new();
        w.candidates.retain(|path, c| {
            let look = files::look_at(path, dev);
            match c.looked(look, now, self.cfg.settle_ms) {
                Next::Wait => true,
                Next::Forget => false,
                Next::Ignore => {
                    ignored.extend(look.map(|l| (path.clone(), l)));
                    false
                }
                next => {
                    ready.push((path.clone(), next));
                    true
                }
            }
        });
        for (path, look) in ignored {
            tracing::warn!(file = %escaped(&path.display()), "not a regular file of the folder's file system (a directory, a FIFO, a device, a mount): left alone, unread");
            w.kept.insert(path, look);
        }
        ready.sort_by(|a, b| a.0.cmp(&b.0));
        for (path, next) in ready {
            if self.shared.shutdown.load(Ordering::SeqCst) {
                return;
            }
            let taken = match next {
                Next::SetAside(kind) => self.set_aside(&path, kind),
                Next::TakeUnclosed => {
                    tracing::warn!(file = %escaped(&file_name(&path)), still_ms = settle::WRITER_SILENT_MS, "the file was written and its close never heard; still for long, it is taken");
                    self.take(&path, token)
                }
                _ => self.take(&path, token),
            };
            self.after(w, path, taken, dev);
        }
        if let Some(n) = w.retries.ends() {
            tracing::info!(
                failures = n,
                "files could be taken again (the condition passed)"
            );
        }
    }

    /// The candidate's state after an attempt to take it.
    fn after(&self, w: &mut Watch, path: PathBuf, taken: Taken, dev: Option<u64>) {
        let now = w.now_ms();
        match taken {
            Taken::Done => {
                w.candidates.remove(&path);
            }
            Taken::LeftInPlace => {
                w.candidates.remove(&path);
                if let Some(look) = files::look_at(&path, dev) {
                    w.kept.insert(path, look);
                }
            }
            Taken::Retry(e) => {
                if w.retries.begins() {
                    tracing::warn!(file = %escaped(&path.display()), error = %e, "cannot take the file yet; trying again after settle_ms");
                }
                if let Some(c) = w.candidates.get_mut(&path) {
                    c.retry(now);
                }
            }
            Taken::Changed => {
                if let Some(c) = w.candidates.get_mut(&path) {
                    c.changed(now);
                }
            }
        }
    }

    /// A file whose reading the last run did not live through (killed for
    /// memory, a crash): rejected before anything else is read, so that
    /// no file can stop the daemon at every start. One that cannot leave
    /// the folder is kept out of this run, and its mark stays for the next.
    fn set_aside_what_stopped_a_read(&self, kept: &mut HashMap<PathBuf, Look>) {
        let mark = self.state.join(READING);
        let Ok(bytes) = std::fs::read(&mark) else {
            return;
        };
        if let Ok(r) = serde_json::from_slice::<Reading>(&bytes) {
            let plain = Path::new(&r.file).file_name() == Some(r.file.as_ref());
            let path = self.cfg.path.join(&r.file);
            let look = files::look_at(&path, files::device_of(&self.cfg.path));
            if let Some(look) = look.filter(|l| plain && signature_of(l) == r.signature) {
                let why = "freeformd stopped while reading this file (killed, out of memory, or a crash); it is set aside so that it cannot stop the daemon at every start: move it back into the folder to read it again";
                if !matches!(self.reject(&path, why), Taken::Done) {
                    kept.insert(path, look);
                    return;
                }
            }
        }
        let _ = std::fs::remove_file(&mark);
    }

    /// Reads, claims, queues and archives one file (or rejects it).
    fn take(&mut self, path: &Path, token: &mut u64) -> Taken {
        let name = file_name(path);
        let dev = files::device_of(&self.cfg.path);
        let opened = match files::open_candidate(path, dev) {
            Ok(Ok(o)) => o,
            Ok(Err(Kind::Other)) => return Taken::LeftInPlace,
            Ok(Err(kind)) => return self.set_aside(path, kind),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Taken::Done,
            Err(e) => return Taken::Retry(e),
        };
        let before = opened.look;
        let mark = self.state.join(READING);
        let reading = Reading {
            file: name.clone(),
            signature: signature_of(&before),
        };
        if let Err(e) =
            std::fs::create_dir_all(&self.state).and_then(|_| write_json_atomic(&mark, &reading))
        {
            return Taken::Retry(e);
        }
        let read = self.read(&opened);
        let _ = std::fs::remove_file(&mark);
        if !self.unchanged(path, &opened, &before, dev) {
            tracing::info!(file = %escaped(&name), "the file changed while it was read; it is read again once finished");
            return Taken::Changed;
        }
        drop(opened);
        let (scan, digest) = match read {
            Ok(read) => read,
            Err(ScanFileError::Io(e)) if e.kind() == std::io::ErrorKind::NotFound => {
                return Taken::Done
            }
            Err(ScanFileError::Io(e)) => return Taken::Retry(e),
            Err(e) => return self.reject(path, &e.to_string()),
        };
        self.take_read(path, &name, scan, digest, &before, token)
    }

    /// Whether the file read is still the version opened: the descriptor's
    /// size and mtime, and the name still naming it.
    fn unchanged(&self, path: &Path, opened: &Opened, before: &Look, dev: Option<u64>) -> bool {
        let now = files::look_again(opened, dev).ok();
        now.as_ref()
            .is_some_and(|l| settle::same_version(before, l))
            && files::look_at(path, dev).is_some_and(|l| settle::same_version(before, &l))
    }

    /// Claims, queues and archives a file read whole.
    fn take_read(
        &mut self,
        path: &Path,
        name: &str,
        scan: Scan,
        digest: FileDigest,
        before: &Look,
        token: &mut u64,
    ) -> Taken {
        let sha = digest.hex();
        let claim_path = self.state.join("seen").join(format!("{sha}.json"));
        let claim = match read_claim(&claim_path) {
            Ok(c) => c,
            Err(e) => return Taken::Retry(e),
        };
        if let Some(c) = claim.as_ref().filter(|c| c.archived) {
            tracing::warn!(file = %escaped(&name), grid = c.grid_id, first_file = %escaped(&c.file), sha256 = %sha, "duplicate of a file already processed (same bytes): no second result");
            let to = format!("{}-duplicate-{name}", c.grid_id);
            return self.archive(path, &to);
        }
        if let Err(reason) = self.within_max_points(&scan) {
            return self.reject(path, &reason);
        }
        let claim = match claim {
            Some(c) => {
                tracing::info!(file = %escaped(&name), grid = c.grid_id, "queued again: an earlier run stopped between claiming the file and archiving it");
                c
            }
            None => match self.claim(&claim_path, name, digest.bytes as usize) {
                Ok(c) => c,
                Err(e) => return Taken::Retry(e),
            },
        };
        *token += 1;
        tracing::info!(file = %escaped(&name), grid = claim.grid_id, nu = scan.nu, nv = scan.nv, sha256 = %sha, "file taken");
        if !self.queue(&claim, scan, *token) {
            return Taken::Done;
        }
        let done = Claim {
            archived: true,
            ..claim
        };
        let dev = files::device_of(&self.cfg.path);
        let changed = !files::look_at(path, dev).is_some_and(|l| settle::same_version(before, &l));
        let archived = if changed {
            tracing::warn!(file = %escaped(&name), grid = done.grid_id, "the file changed after it was claimed: the version read is queued, the new one is read as a new file");
            Taken::Changed
        } else {
            self.archive(path, &format!("{}-{name}", done.grid_id))
        };
        if let Err(e) = write_json_atomic(&claim_path, &done) {
            tracing::error!(file = %escaped(&name), error = %e, "the claim could not be marked archived; the grid is queued once all the same");
        }
        archived
    }

    /// The scan in an opened file, by `format`, and the file's digest. A
    /// CSV is read as a stream (memory follows its rows, not its bytes); a
    /// QIF document whole.
    fn read(&self, opened: &Opened) -> Result<(Scan, FileDigest), ScanFileError> {
        let opts = self.cfg.csv_options();
        let file = opened.file.try_clone().map_err(ScanFileError::Io)?;
        match self.cfg.format {
            FolderFormat::Csv => read_csv_stream_of(file, &opts),
            FolderFormat::Qif => {
                let bytes = read_scan_bytes_of(file)?;
                Ok((qif_scan_of_bytes(&bytes, &opts)?, FileDigest::of(&bytes)))
            }
        }
    }

    /// Why a scan is too large for the daemon, if it is: a lattice over
    /// `[scan] max_points`, the daemon's memory bound.
    fn within_max_points(&self, scan: &Scan) -> Result<(), String> {
        let max = self.shared.config().scan.max_points;
        if scan.nodes.len() > max {
            return Err(format!(
                "the lattice {} x {} has {} nodes, more than [scan] max_points = {max}",
                scan.nu,
                scan.nv,
                scan.nodes.len()
            ));
        }
        Ok(())
    }

    /// A new grid id and the file's claim, durable before anything is queued.
    fn claim(&self, at: &Path, name: &str, bytes: usize) -> std::io::Result<Claim> {
        std::fs::create_dir_all(self.state.join("seen"))?;
        let grid_id = super::grid_counter::take(&self.state.join("next-grid"))?;
        let now = now_ms();
        let claim = Claim {
            grid_id,
            file: name.to_string(),
            bytes: bytes as u64,
            started_ms: now,
            ended_ms: now,
            archived: false,
        };
        write_json_atomic(at, &claim)?;
        Ok(claim)
    }

    /// Hands the grid to the accumulator and waits until its pending entry
    /// is durable; false when the daemon stops first (the claim stays
    /// unarchived: the next start queues it again).
    fn queue(&self, claim: &Claim, scan: Scan, token: u64) -> bool {
        let grid = WholeGrid {
            grid_id: claim.grid_id,
            scan,
            source_file: claim.file.clone(),
            device_id: format!("folder:{}", self.cfg.path.display()),
            part: self.cfg.part_of(&claim.file).unwrap_or_else(|e| {
                tracing::warn!(error = %crate::util::text::escaped(&e), "no part serial: the result has none");
                crate::protocol::part::PartId::new(None, crate::protocol::part::PartSource::File)
            }),
            started_ms: claim.started_ms,
            ended_ms: claim.ended_ms,
            token,
        };
        if self.tx.send(Event::WholeGrid(Box::new(grid))).is_err() {
            return false;
        }
        while !self.durable.wait_for(token, Duration::from_millis(200)) {
            if self.shared.shutdown.load(Ordering::SeqCst) {
                return false;
            }
        }
        true
    }

    /// Moves a processed (or duplicate) file into the archive as `to`.
    fn archive(&self, path: &Path, to: &str) -> Taken {
        let dir = self.cfg.archive_dir();
        match move_file(path, &dir, to) {
            Ok((target, moved)) => {
                tracing::info!(file = %escaped(&file_name(path)), to = %escaped(&target.display()), "archived");
                if moved {
                    Taken::Done
                } else {
                    tracing::info!(file = %escaped(&path.display()), "the folder cannot be written: the file stays, copied to the archive");
                    Taken::LeftInPlace
                }
            }
            Err(e) if files::is_full(&e) => Taken::Retry(e),
            Err(e) => {
                tracing::error!(file = %escaped(&path.display()), archive = %dir.display(), error = %e, "cannot archive the file; its grid is queued, the file stays");
                Taken::LeftInPlace
            }
        }
    }

    /// Moves a link, or a file with other names, into `rejected` unread
    /// (renamed, never copied: a copy would read what it names), with a
    /// reason that says only what it is.
    fn set_aside(&self, path: &Path, kind: Kind) -> Taken {
        let what = match kind {
            Kind::Link => "is a symbolic link: the folder takes only files written into it, and follows no link",
            Kind::ManyNames => "has other names (a hard link to a file elsewhere): the folder takes only files written into it",
            Kind::Regular | Kind::Other => return Taken::LeftInPlace,
        };
        let name = file_name(path);
        let dir = self.cfg.rejected_dir();
        tracing::error!(file = %escaped(&name), reason = what, rejected = %dir.display(), "file set aside unread");
        let moved = std::fs::create_dir_all(&dir).and_then(|_| {
            let target = free_name(&dir, &name);
            let why = format!("{name} was not read: it {what}\n");
            files::write_set_aside(&reason_path(&target), why.as_bytes())?;
            if let Err(e) = std::fs::rename(path, &target) {
                let _ = std::fs::remove_file(reason_path(&target));
                return Err(e);
            }
            sync_dir(&dir)
        });
        match moved {
            Ok(()) => Taken::Done,
            Err(e) if files::is_full(&e) => Taken::Retry(e),
            Err(e) => {
                tracing::error!(file = %escaped(&path.display()), error = %e, "cannot move it aside (rejected is on another file system, or the folder is read-only); it stays, unread");
                Taken::LeftInPlace
            }
        }
    }

    /// Moves an unreadable file into `rejected`, its reason beside it.
    fn reject(&self, path: &Path, reason: &str) -> Taken {
        let name = file_name(path);
        let dir = self.cfg.rejected_dir();
        tracing::error!(file = %escaped(&name), reason = %escaped(reason), rejected = %dir.display(), "file rejected");
        let written = std::fs::create_dir_all(&dir).and_then(|_| {
            let target = free_name(&dir, &name);
            let why = format!("{name} was not read: {reason}\n");
            files::write_set_aside(&reason_path(&target), why.as_bytes())?;
            let moved = move_aside(path, &target);
            if moved.is_err() {
                let _ = std::fs::remove_file(reason_path(&target));
            }
            moved
        });
        match written {
            Ok(true) => Taken::Done,
            Ok(false) => Taken::LeftInPlace,
            Err(e) if files::is_full(&e) => Taken::Retry(e),
            Err(e) => {
                tracing::error!(file = %escaped(&path.display()), error = %e, "cannot move the rejected file; it stays");
                Taken::LeftInPlace
            }
        }
    }
}

/// The events that arrive within `wait`, as what the loop needs of them.
fn drain(rx: &Receiver<notify::Result<notify::Event>>, wait: Duration) -> Vec<Seen> {
    let mut out = Vec::new();
    let mut next = rx.recv_timeout(wait).ok();
    while let Some(ev) = next {
        match ev {
            Ok(ev) if ev.need_rescan() => out.push(Seen::Lost),
            Ok(ev) => out.extend(seen_of(ev)),
            Err(_) => out.push(Seen::Lost),
        }
        next = rx.try_recv().ok();
    }
    out
}

/// What one inotify event says of its file.
fn seen_of(ev: notify::Event) -> Option<Seen> {
    use notify::event::{AccessKind, AccessMode, ModifyKind, RenameMode};
    use notify::EventKind;
    let p = ev.paths.last().cloned()?;
    let heard = match ev.kind {
        EventKind::Modify(ModifyKind::Name(RenameMode::To | RenameMode::Both)) => Heard::RenamedIn,
        EventKind::Modify(ModifyKind::Name(RenameMode::From)) | EventKind::Remove(_) => {
            return Some(Seen::Removed(p))
        }
        EventKind::Access(AccessKind::Close(AccessMode::Write)) => Heard::Closed,
        // A change of metadata (chmod, touch), or a rename of unknown
        // direction, says nothing of a writer.
        EventKind::Modify(ModifyKind::Metadata(_) | ModifyKind::Name(_)) => Heard::Listed,
        EventKind::Create(_) | EventKind::Modify(_) => Heard::Written,
        // Reads (the source's own among them) change nothing.
        _ => return None,
    };
    Some(Seen::Heard(p, heard))
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// The claim at `path`; `None` when there is none. A damaged claim (it is
/// written atomically, so only a damaged disk makes one) counts as none.
fn read_claim(path: &Path) -> std::io::Result<Option<Claim>> {
    match std::fs::read(path) {
        Ok(b) => Ok(serde_json::from_slice(&b).ok()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e),
    }
}

/// `<target>.reason.txt`.
fn reason_path(target: &Path) -> PathBuf {
    let mut s = target.as_os_str().to_os_string();
    s.push(".reason.txt");
    PathBuf::from(s)
}

/// `dir/name`, or `dir/name.1`, `.2`, ... when that is taken.
fn free_name(dir: &Path, name: &str) -> PathBuf {
    let mut target = dir.join(name);
    for n in 1.. {
        if std::fs::symlink_metadata(&target).is_err() {
            break;
        }
        target = dir.join(format!("{name}.{n}"));
    }
    target
}

/// Moves `path` to a free name `to` in `dir`; `(target, false)` when it
/// could only be copied (the folder is read-only).
fn move_file(path: &Path, dir: &Path, to: &str) -> std::io::Result<(PathBuf, bool)> {
    std::fs::create_dir_all(dir)?;
    let target = free_name(dir, to);
    let moved = move_to(path, &target, write_atomic)?;
    Ok((target, moved))
}

/// [`move_to`] into `rejected`: what is set aside gets the set-aside mode.
fn move_aside(path: &Path, target: &Path) -> std::io::Result<bool> {
    let moved = move_to(path, target, files::write_set_aside)?;
    files::restrict(target)?;
    Ok(moved)
}

/// Renames `path` to `target`, or (another file system, a folder that
/// cannot be written) copies it durably with `write` and removes it;
/// false when the original could not be removed. The copy reads the file
/// without following a link.
fn move_to(
    path: &Path,
    target: &Path,
    write: fn(&Path, &[u8]) -> std::io::Result<()>,
) -> std::io::Result<bool> {
    let dir = target.parent().unwrap_or(Path::new("."));
    if std::fs::rename(path, target).is_ok() {
        sync_dir(dir)?;
        if let Some(from) = path.parent() {
            let _ = sync_dir(from);
        }
        return Ok(true);
    }
    let mut opened = match files::open_candidate(path, None)? {
        Ok(o) => o,
        Err(kind) => {
            return Err(std::io::Error::other(format!(
                "{} is no longer a regular file ({kind:?}); not copied",
                path.display()
            )))
        }
    };
    let mut bytes = Vec::new();
    std::io::Read::read_to_end(&mut opened.file, &mut bytes)?;
    write(target, &bytes)?;
    Ok(std::fs::remove_file(path).is_ok())
}

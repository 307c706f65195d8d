//! The watched export folder: a measuring program writes one result file
//! per part into a folder, freeformd takes each file once, as one grid.
//!
//! When a file is complete: once its size and mtime have not changed for
//! `settle_ms` (a program writing in several chunks, a copy over a share),
//! or at once when it is renamed into the folder (a program that writes
//! elsewhere and renames, which is atomic). inotify (through `notify`)
//! says when to look; a listing every `rescan_ms` finds what inotify
//! cannot see (NFS and SMB/CIFS mounts report nothing of writes made by
//! other machines) and what was there before the start.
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
    qif_scan_of_bytes, read_csv_stream, read_scan_bytes, FileDigest, Scan, ScanFileError,
};
use crate::util::fs::{sync_dir, write_atomic, write_json_atomic};
use crate::util::text::escaped;
use crate::util::time::now_ms;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::mpsc::{Receiver, SyncSender};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

/// How often the source looks at its candidates (and the shutdown flag).
const TICK: Duration = Duration::from_millis(25);

pub struct FolderSource {
    pub cfg: FolderConfig,
    pub shared: Arc<Shared>,
    pub durable: Arc<Durable>,
    pub tx: SyncSender<Event>,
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

/// Size and mtime: a file whose signature stands still has settled.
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

/// A file seen in the folder, not yet taken.
struct Candidate {
    signature: Option<Signature>,
    since: Instant,
    /// Renamed into the folder: complete at once.
    renamed: bool,
}

/// What became of a file the source took.
enum Taken {
    /// Done with it (queued, duplicate, rejected, vanished).
    Done,
    /// Queued or set aside, but the file could not leave the folder.
    LeftInPlace,
    /// Reading or moving failed for a reason that may pass.
    Retry(std::io::Error),
}

/// What notify tells the loop.
enum Seen {
    Changed(PathBuf),
    RenamedIn(PathBuf),
    Removed(PathBuf),
}

impl FolderSource {
    /// Watches the folder until the daemon stops.
    pub fn run(mut self) {
        let (ntx, nrx) = std::sync::mpsc::channel();
        let mut watcher = None;
        let mut candidates: HashMap<PathBuf, Candidate> = HashMap::new();
        let mut kept: HashMap<PathBuf, Signature> = HashMap::new();
        let mut next_rescan = Instant::now();
        let mut token = self.durable.get();
        let mut missing = true;
        self.set_aside_what_stopped_a_read(&mut kept);
        tracing::info!(folder = %self.cfg.path.display(), pattern = %self.cfg.pattern(), settle_ms = self.cfg.settle_ms, rescan_ms = self.cfg.rescan_ms, "watching the folder");
        while !self.shared.shutdown.load(Ordering::SeqCst) {
            if watcher.is_none() && Instant::now() >= next_rescan {
                watcher = self.watch(ntx.clone());
            }
            for seen in drain(&nrx, TICK) {
                self.note(seen, &mut candidates);
            }
            if Instant::now() >= next_rescan {
                let listed = self.rescan(&mut candidates, &kept);
                if listed && missing {
                    self.shared.set_status(
                        DaemonState::Idle,
                        format!("idle: watching {}", self.cfg.path.display()),
                    );
                }
                missing = !listed;
                next_rescan = Instant::now() + Duration::from_millis(self.cfg.rescan_ms);
            }
            self.take_settled(&mut candidates, &mut kept, &mut token);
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

    fn note(&self, seen: Seen, candidates: &mut HashMap<PathBuf, Candidate>) {
        let (path, renamed) = match seen {
            Seen::Removed(p) => {
                candidates.remove(&p);
                return;
            }
            Seen::Changed(p) => (p, false),
            Seen::RenamedIn(p) => (p, true),
        };
        if !self.wanted(&path) {
            return;
        }
        let c = candidates.entry(path).or_insert_with(|| Candidate {
            signature: None,
            since: Instant::now(),
            renamed: false,
        });
        c.renamed |= renamed;
    }

    /// Lists the folder: files inotify did not report become candidates.
    /// False when the folder cannot be listed (a share not mounted yet).
    fn rescan(
        &self,
        candidates: &mut HashMap<PathBuf, Candidate>,
        kept: &HashMap<PathBuf, Signature>,
    ) -> bool {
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
        for entry in entries.flatten() {
            let path = entry.path();
            let is_file = entry.file_type().is_ok_and(|t| t.is_file());
            if !is_file || !self.wanted(&path) || candidates.contains_key(&path) {
                continue;
            }
            if kept
                .get(&path)
                .is_some_and(|s| signature(&path).as_ref() == Some(s))
            {
                continue;
            }
            candidates.insert(
                path,
                Candidate {
                    signature: None,
                    since: Instant::now(),
                    renamed: false,
                },
            );
        }
        true
    }

    /// Takes every candidate that has settled (or was renamed in).
    fn take_settled(
        &mut self,
        candidates: &mut HashMap<PathBuf, Candidate>,
        kept: &mut HashMap<PathBuf, Signature>,
        token: &mut u64,
    ) {
        let settle = Duration::from_millis(self.cfg.settle_ms);
        let mut ready: Vec<PathBuf> = Vec::new();
        candidates.retain(|path, c| {
            let Some(now) = signature(path) else {
                return false;
            };
            if c.signature != Some(now) {
                c.signature = Some(now);
                c.since = Instant::now();
            }
            if c.renamed || c.since.elapsed() >= settle {
                ready.push(path.clone());
            }
            true
        });
        ready.sort();
        for path in ready {
            if self.shared.shutdown.load(Ordering::SeqCst) {
                return;
            }
            match self.take(&path, token) {
                Taken::Done => {
                    candidates.remove(&path);
                }
                Taken::LeftInPlace => {
                    candidates.remove(&path);
                    if let Some(s) = signature(&path) {
                        kept.insert(path, s);
                    }
                }
                Taken::Retry(e) => {
                    tracing::warn!(file = %escaped(&path.display()), error = %e, "cannot take the file yet; trying again after settle_ms");
                    if let Some(c) = candidates.get_mut(&path) {
                        c.since = Instant::now();
                        c.renamed = false;
                    }
                }
            }
        }
    }

    /// A file whose reading the last run did not live through (killed for
    /// memory, a crash): rejected before anything else is read, so that
    /// no file can stop the daemon at every start. One that cannot leave
    /// the folder is kept out of this run, and its mark stays for the next.
    fn set_aside_what_stopped_a_read(&self, kept: &mut HashMap<PathBuf, Signature>) {
        let mark = self.state.join(READING);
        let Ok(bytes) = std::fs::read(&mark) else {
            return;
        };
        if let Ok(r) = serde_json::from_slice::<Reading>(&bytes) {
            let plain = Path::new(&r.file).file_name() == Some(r.file.as_ref());
            let path = self.cfg.path.join(&r.file);
            if plain && signature(&path) == Some(r.signature) {
                let why = "freeformd stopped while reading this file (killed, out of memory, or a crash); it is set aside so that it cannot stop the daemon at every start: move it back into the folder to read it again";
                if matches!(self.reject(&path, why), Taken::LeftInPlace) {
                    kept.insert(path, r.signature);
                    return;
                }
            }
        }
        let _ = std::fs::remove_file(&mark);
    }

    /// Reads, claims, queues and archives one file (or rejects it).
    fn take(&mut self, path: &Path, token: &mut u64) -> Taken {
        let name = file_name(path);
        let mark = self.state.join(READING);
        let reading = Reading {
            file: name.clone(),
            signature: signature(path).unwrap_or((0, None)),
        };
        if let Err(e) =
            std::fs::create_dir_all(&self.state).and_then(|_| write_json_atomic(&mark, &reading))
        {
            return Taken::Retry(e);
        }
        let read = self.read(path);
        let _ = std::fs::remove_file(&mark);
        let (scan, digest) = match read {
            Ok(read) => read,
            Err(ScanFileError::Io(e)) if e.kind() == std::io::ErrorKind::NotFound => {
                return Taken::Done
            }
            Err(ScanFileError::Io(e)) => return Taken::Retry(e),
            Err(e) => return self.reject(path, &e.to_string()),
        };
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
            None => match self.claim(&claim_path, &name, digest.bytes as usize) {
                Ok(c) => c,
                Err(e) => return Taken::Retry(e),
            },
        };
        *token += 1;
        tracing::info!(file = %escaped(&name), grid = claim.grid_id, nu = scan.nu, nv = scan.nv, sha256 = %sha, "file taken");
        if !self.queue(&claim, scan, *token) {
            return Taken::Done;
        }
        let archived = self.archive(path, &format!("{}-{name}", claim.grid_id));
        let done = Claim {
            archived: true,
            ..claim
        };
        if let Err(e) = write_json_atomic(&claim_path, &done) {
            tracing::error!(file = %escaped(&name), error = %e, "the claim could not be marked archived; the grid is queued once all the same");
        }
        archived
    }

    /// The scan in a file, by `format`, and the file's digest. A CSV is
    /// read as a stream (memory follows its rows, not its bytes); a QIF
    /// document whole.
    fn read(&self, path: &Path) -> Result<(Scan, FileDigest), ScanFileError> {
        let opts = self.cfg.csv_options();
        match self.cfg.format {
            FolderFormat::Csv => read_csv_stream(path, &opts),
            FolderFormat::Qif => {
                let bytes = read_scan_bytes(path)?;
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
            Err(e) => {
                tracing::error!(file = %escaped(&path.display()), archive = %dir.display(), error = %e, "cannot archive the file; its grid is queued, the file stays");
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
            write_atomic(&reason_path(&target), why.as_bytes())?;
            move_to(path, &target)
        });
        match written {
            Ok(true) => Taken::Done,
            Ok(false) => Taken::LeftInPlace,
            Err(e) => {
                tracing::error!(file = %escaped(&path.display()), error = %e, "cannot move the rejected file; it stays");
                Taken::LeftInPlace
            }
        }
    }
}

/// The events that arrive within `wait`, as what the loop needs of them.
fn drain(rx: &Receiver<notify::Result<notify::Event>>, wait: Duration) -> Vec<Seen> {
    use notify::event::{AccessKind, AccessMode, ModifyKind, RenameMode};
    use notify::EventKind;
    let mut out = Vec::new();
    let mut next = rx.recv_timeout(wait).ok();
    while let Some(ev) = next {
        if let Ok(ev) = ev {
            let last = ev.paths.last().cloned();
            match (ev.kind, last) {
                (
                    EventKind::Modify(ModifyKind::Name(RenameMode::To | RenameMode::Both)),
                    Some(p),
                ) => out.push(Seen::RenamedIn(p)),
                (
                    EventKind::Modify(ModifyKind::Name(RenameMode::From)) | EventKind::Remove(_),
                    Some(p),
                ) => out.push(Seen::Removed(p)),
                // Reads (the source's own among them) change nothing.
                (
                    EventKind::Create(_)
                    | EventKind::Modify(_)
                    | EventKind::Access(AccessKind::Close(AccessMode::Write)),
                    Some(p),
                ) => out.push(Seen::Changed(p)),
                _ => {}
            }
        }
        next = rx.try_recv().ok();
    }
    out
}

fn signature(path: &Path) -> Option<Signature> {
    let m = std::fs::metadata(path).ok()?;
    m.is_file().then(|| (m.len(), m.modified().ok()))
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
        if !target.exists() {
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
    let moved = move_to(path, &target)?;
    Ok((target, moved))
}

/// Renames `path` to `target`, or (another file system, a folder that
/// cannot be written) copies it durably and removes it; false when the
/// original could not be removed.
fn move_to(path: &Path, target: &Path) -> std::io::Result<bool> {
    let dir = target.parent().unwrap_or(Path::new("."));
    if std::fs::rename(path, target).is_ok() {
        sync_dir(dir)?;
        if let Some(from) = path.parent() {
            let _ = sync_dir(from);
        }
        return Ok(true);
    }
    let bytes = std::fs::read(path)?;
    write_atomic(target, &bytes)?;
    Ok(std::fs::remove_file(path).is_ok())
}

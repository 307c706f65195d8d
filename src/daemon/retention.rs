//! Retention: keeps the instrument's result directories within
//! `[retention]` `keep_days` and `max_bytes`, and warns when the state or
//! output file system passes [`FULL_PCT`] use. The worker sweeps at start
//! and after every result, on its own thread, so no result is being
//! written while a sweep runs.
//!
//! What a sweep may delete, oldest first by record (the grid's end time,
//! then its grid id, as `result.json` or `failure.json` says them: a
//! modification time is no order, a file's date can be anything), and
//! why the rest stays:
//! - a result still queued in any sink's outbox stays: the sink has not
//!   delivered it, and the aqdef sink copies its files at delivery;
//! - a result the history has not indexed stays: its parameters would be
//!   lost from the trends and Cp/Cpk. Before its directory goes its key is
//!   marked retired, so the history keeps the entry (`history/mod.rs`);
//! - the [`KEEP_NEWEST`] newest results by record stay whatever their age
//!   or size: the page, the PLC and an operator at the machine always have
//!   the last part to look at. A record whose modification time is in the
//!   future is a clock problem (warned about), never "the newest";
//! - a directory without a record (being written, or a crash's half) is
//!   never a candidate.
//!
//! A directory is first renamed to a hidden `.retired-<key>` (the history,
//! the page and the API skip hidden names) and then removed, so a crash in
//! between leaves a hidden directory the next start removes, never half a
//! result that looks whole. `keep_days` also applies to what the daemon set
//! aside for people (quarantined journals `*.corrupt`, `pending-bad/`):
//! their grids' failure records say what happened.
//!
//! Finished grids' journals need no sweep: the accumulator removes a
//! journal as soon as its grid is in the persisted pending queue, and the
//! worker removes the queue entry as soon as its result is on disk.

use crate::config::{RetentionConfig, FAILURE_JSON, RESULT_JSON};
use crate::history::History;
use crate::runtime::{DiskRole, DiskWarning, Shared};
use crate::sinks::Outbox;
use crate::util::fs::{sync_dir, visible_entries};
use crate::util::time::iso8601;
use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// Use of a file system (percent of its blocks, as `df` counts them)
/// above which the daemon warns.
pub(crate) const FULL_PCT: f64 = 90.0;

/// How many of the newest results (by record) no limit deletes.
pub const KEEP_NEWEST: usize = 1;

/// Prefix of a directory being deleted.
const RETIRING: &str = ".retired-";

/// One finished result directory.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct ResultDir {
    /// The directory's name (the result's key everywhere).
    pub key: String,
    pub path: PathBuf,
    /// When its record was written (its modification time: the age
    /// `keep_days` counts, unless it is in the future).
    pub modified: SystemTime,
    /// Its place in time by record: the grid's end time and grid id.
    pub order: RecordOrder,
    /// The bytes of its files.
    pub bytes: u64,
}

/// A result's place in time by its record: the grid's end time (as the
/// record writes it, `YYYY-MM-DDTHH:MM:SS.mmmZ`, which sorts as time) and
/// grid id. Without a grid (a record `freeformd process` wrote) the
/// modification time stands in, as no later than now.
#[derive(Clone, Debug, Default, PartialEq, Eq, PartialOrd, Ord)]
pub struct RecordOrder {
    pub ended: String,
    pub grid_id: u32,
}

impl RecordOrder {
    /// The end time in Unix milliseconds, when it reads as one.
    fn ended_ms(&self) -> Option<u64> {
        crate::util::time::parse_iso8601(&self.ended)
    }
}

/// Why a result is deleted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Why {
    /// Older than `keep_days`.
    Expired,
    /// The results together are over `max_bytes`.
    OverSize,
}

/// Why a result that a limit would delete is kept.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Hold {
    Newest,
    Queued,
    NotIndexed,
}

/// Which of `dirs` (oldest first) to delete under `cfg` at `now`, with
/// why; `hold` says which must stay. Pure: the rules, without the files.
pub(crate) fn choose(
    dirs: &[ResultDir],
    cfg: &RetentionConfig,
    now: SystemTime,
    hold: impl Fn(usize, &ResultDir) -> Option<Hold>,
) -> Vec<(usize, Why)> {
    let keep = cfg.keep();
    let mut total: u64 = dirs.iter().map(|d| d.bytes).sum();
    let mut out = Vec::new();
    for (i, d) in dirs.iter().enumerate() {
        let why = if keep.is_some_and(|k| age_of(d, now) > k) {
            Why::Expired
        } else if cfg.max_bytes.is_some_and(|m| total > m) {
            Why::OverSize
        } else {
            // The ages by modification time need not follow the order.
            continue;
        };
        if hold(i, d).is_none() {
            out.push((i, why));
            total -= d.bytes;
        }
    }
    out
}

/// How old a result is: since its record's modification time or its
/// grid's end, whichever is earlier (a date in the future makes nothing
/// younger than its record says).
fn age_of(d: &ResultDir, now: SystemTime) -> Duration {
    let ended = d
        .order
        .ended_ms()
        .map(|ms| UNIX_EPOCH + Duration::from_millis(ms));
    let when = ended.map_or(d.modified, |e| e.min(d.modified));
    now.duration_since(when).unwrap_or(Duration::ZERO)
}

/// Whether a record's modification time is in the future by more than
/// the slack of two clocks (a clock problem, or a forged date).
fn is_future(d: &ResultDir, now: SystemTime) -> bool {
    d.modified > now + FUTURE_SLACK
}

/// How far in the future a record's modification time may be before it
/// is a clock problem.
const FUTURE_SLACK: Duration = Duration::from_secs(60);

/// What one sweep did, for its log line.
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct Swept {
    pub deleted: usize,
    pub(crate) deleted_bytes: u64,
    pub(crate) expired: usize,
    pub(crate) over_size: usize,
    /// Quarantined journals and set-aside pending entries past keep_days.
    pub set_aside_deleted: usize,
    pub kept: usize,
    pub(crate) kept_bytes: u64,
    /// Key and record time of the oldest result kept.
    pub oldest_kept: Option<(String, SystemTime)>,
    /// Results a limit would have deleted, kept because queued or not indexed.
    pub held_queued: usize,
    pub held_unindexed: usize,
    /// Still over max_bytes after the sweep.
    pub(crate) over_limit: bool,
    /// The first deletion that failed (the sweep stops there).
    pub error: Option<String>,
    /// Records whose modification time is in the future (a clock problem).
    pub future_dated: usize,
}

/// The sweeper of one instrument: its directories and what it remembers
/// between sweeps (directory sizes, which warnings are standing).
pub(crate) struct Retention {
    /// `<output>/<instrument>`.
    results: PathBuf,
    /// `<state>/<instrument>`.
    state: PathBuf,
    /// Sizes and record orders by directory, valid while its record's
    /// time is the same.
    sizes: HashMap<PathBuf, (SystemTime, u64, RecordOrder)>,
    /// Over max_bytes with nothing deletable: warned once per episode.
    over_limit_warned: bool,
    /// Records dated in the future: warned once per episode.
    future_warned: bool,
    /// The file systems warned about, by role.
    full: BTreeSet<&'static str>,
}

impl Retention {
    pub fn new(results: &Path, state: &Path) -> Retention {
        Retention {
            results: results.to_path_buf(),
            state: state.to_path_buf(),
            sizes: HashMap::new(),
            over_limit_warned: false,
            future_warned: false,
            full: BTreeSet::new(),
        }
    }

    /// One sweep under `cfg` (none: only the leftovers of an interrupted
    /// deletion go), logged in one line. `history`: the worker's index;
    /// without one nothing is deleted (nothing is known to be indexed).
    pub fn sweep(
        &mut self,
        cfg: Option<&RetentionConfig>,
        history: Option<&mut History>,
        at_start: bool,
    ) -> Swept {
        if at_start {
            self.remove_interrupted();
        }
        let Some(cfg) = cfg else {
            return Swept::default();
        };
        let now = SystemTime::now();
        let dirs = self.list();
        let swept = self.apply(&dirs, cfg, history, now);
        self.log(&swept, cfg, at_start);
        swept
    }

    fn apply(
        &mut self,
        dirs: &[ResultDir],
        cfg: &RetentionConfig,
        mut history: Option<&mut History>,
        now: SystemTime,
    ) -> Swept {
        let queued = crate::sinks::queued_keys(&self.state);
        let indexed = history
            .as_deref()
            .and_then(|h| h.keys().ok())
            .unwrap_or_default();
        let held = |i: usize, d: &ResultDir| {
            if i + KEEP_NEWEST >= dirs.len() {
                Some(Hold::Newest)
            } else if queued.contains(&Outbox::file_key(&d.key)) {
                Some(Hold::Queued)
            } else if !indexed.contains(&d.key) {
                Some(Hold::NotIndexed)
            } else {
                None
            }
        };
        let mut s = Swept {
            future_dated: dirs.iter().filter(|d| is_future(d, now)).count(),
            ..Swept::default()
        };
        let all_held: Vec<Option<Hold>> =
            dirs.iter().enumerate().map(|(i, d)| held(i, d)).collect();
        let chosen = choose(dirs, cfg, now, |i, _| all_held[i]);
        let mut gone = BTreeSet::new();
        for (i, why) in chosen {
            let d = &dirs[i];
            let Some(h) = history.as_deref_mut() else {
                break;
            };
            if let Err(e) = self.delete(d, h) {
                s.error = Some(e);
                break;
            }
            gone.insert(i);
            s.deleted += 1;
            s.deleted_bytes += d.bytes;
            match why {
                Why::Expired => s.expired += 1,
                Why::OverSize => s.over_size += 1,
            }
        }
        self.count_kept(&mut s, dirs, &gone, &all_held, cfg, now);
        if let Some(keep) = cfg.keep() {
            s.set_aside_deleted = self.remove_set_aside(keep, now);
        }
        s
    }

    /// The kept results, and why those over a limit were held.
    fn count_kept(
        &self,
        s: &mut Swept,
        dirs: &[ResultDir],
        gone: &BTreeSet<usize>,
        held: &[Option<Hold>],
        cfg: &RetentionConfig,
        now: SystemTime,
    ) {
        let kept: Vec<usize> = (0..dirs.len()).filter(|i| !gone.contains(i)).collect();
        s.kept = kept.len();
        s.kept_bytes = kept.iter().map(|&i| dirs[i].bytes).sum();
        s.oldest_kept = kept
            .first()
            .map(|&i| (dirs[i].key.clone(), dirs[i].modified));
        s.over_limit = cfg.max_bytes.is_some_and(|m| s.kept_bytes > m);
        let expired = |d: &ResultDir| cfg.keep().is_some_and(|k| age_of(d, now) > k);
        for &i in &kept {
            if !(s.over_limit || expired(&dirs[i])) {
                continue;
            }
            match held[i] {
                Some(Hold::Queued) => s.held_queued += 1,
                Some(Hold::NotIndexed) => s.held_unindexed += 1,
                _ => {}
            }
        }
    }

    /// Retires `d` in the history, then removes it (hidden first).
    fn delete(&mut self, d: &ResultDir, history: &mut History) -> Result<(), String> {
        history.retire(&d.key)?;
        let hidden = self.results.join(format!("{RETIRING}{}", d.key));
        let cannot = |e: std::io::Error| {
            format!(
                "cannot delete the result directory {}: {e}",
                d.path.display()
            )
        };
        std::fs::rename(&d.path, &hidden).map_err(cannot)?;
        sync_dir(&self.results).map_err(cannot)?;
        self.sizes.remove(&d.path);
        std::fs::remove_dir_all(&hidden).map_err(cannot)
    }

    /// The finished result directories, oldest first by record.
    fn list(&mut self) -> Vec<ResultDir> {
        let mut dirs: Vec<ResultDir> = visible_entries(&self.results)
            .unwrap_or_default()
            .into_iter()
            .filter_map(|p| self.result_dir(p))
            .collect();
        dirs.sort_by(|a, b| (&a.order, &a.key).cmp(&(&b.order, &b.key)));
        dirs
    }

    fn result_dir(&mut self, path: PathBuf) -> Option<ResultDir> {
        let key = path.file_name()?.to_str()?.to_string();
        if !std::fs::symlink_metadata(&path).is_ok_and(|m| m.is_dir()) {
            return None;
        }
        let (record, modified) = [RESULT_JSON, FAILURE_JSON].iter().find_map(|f| {
            let m = std::fs::symlink_metadata(path.join(f)).ok()?;
            Some((path.join(f), m.is_file().then(|| m.modified().ok())??))
        })?;
        let (bytes, order) = match self.sizes.get(&path) {
            Some((t, b, o)) if *t == modified => (*b, o.clone()),
            _ => {
                let b = tree_bytes(&path);
                let o = order_of(&record, modified);
                self.sizes.insert(path.clone(), (modified, b, o.clone()));
                (b, o)
            }
        };
        Some(ResultDir {
            key,
            path,
            modified,
            order,
            bytes,
        })
    }

    /// Hidden directories a deletion left when the daemon stopped in it.
    fn remove_interrupted(&self) {
        let Ok(rd) = std::fs::read_dir(&self.results) else {
            return;
        };
        for e in rd.flatten() {
            if e.file_name().to_string_lossy().starts_with(RETIRING) {
                if let Err(err) = std::fs::remove_dir_all(e.path()) {
                    tracing::warn!(dir = %e.path().display(), error = %err, "cannot remove a result directory retention had begun to delete");
                }
            }
        }
    }

    /// Quarantined journals and set-aside pending entries older than `keep`.
    fn remove_set_aside(&self, keep: Duration, now: SystemTime) -> usize {
        let old = |p: &Path| {
            p.symlink_metadata()
                .and_then(|m| m.modified())
                .is_ok_and(|t| now.duration_since(t).unwrap_or_default() > keep)
        };
        let corrupt = visible_entries(&self.state)
            .unwrap_or_default()
            .into_iter()
            .filter(|p| p.extension().is_some_and(|x| x == "corrupt"));
        let bad = visible_entries(&self.state.join("pending-bad")).unwrap_or_default();
        let mut n = 0;
        for p in corrupt.chain(bad).filter(|p| old(p)) {
            let removed = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
            match removed {
                Ok(()) => n += 1,
                Err(e) => {
                    tracing::warn!(path = %p.display(), error = %e, "cannot delete a set-aside file past keep_days")
                }
            }
        }
        n
    }

    fn log(&mut self, s: &Swept, cfg: &RetentionConfig, at_start: bool) {
        let oldest = s
            .oldest_kept
            .as_ref()
            .map(|(k, t)| format!("{k} ({})", iso8601(ms_of(*t))))
            .unwrap_or_else(|| "none".into());
        let why = format!(
            "{} older than keep_days, {} over max_bytes",
            s.expired, s.over_size
        );
        if s.deleted + s.set_aside_deleted > 0 || at_start {
            tracing::info!(
                deleted = s.deleted,
                deleted_bytes = s.deleted_bytes,
                why = %why,
                set_aside_deleted = s.set_aside_deleted,
                kept = s.kept,
                kept_bytes = s.kept_bytes,
                oldest_kept = %oldest,
                held_queued = s.held_queued,
                held_unindexed = s.held_unindexed,
                "retention sweep"
            );
        } else {
            tracing::debug!(kept = s.kept, kept_bytes = s.kept_bytes, oldest_kept = %oldest, "retention sweep: nothing to delete");
        }
        if let Some(e) = &s.error {
            tracing::error!(error = %e, "retention stopped deleting; the results stay");
        }
        if s.future_dated > 0 && !self.future_warned {
            tracing::warn!(
                records = s.future_dated,
                "result records are dated in the future (the clock was wrong, or a date was set): retention orders them by their grids' end times, and none counts as the newest for its date"
            );
        }
        self.future_warned = s.future_dated > 0;
        if s.over_limit && !self.over_limit_warned {
            tracing::warn!(
                kept_bytes = s.kept_bytes,
                max_bytes = cfg.max_bytes.unwrap_or_default(),
                held_queued = s.held_queued,
                held_unindexed = s.held_unindexed,
                "the results are over [retention] max_bytes, and what is left is still queued for a sink, not yet in the history, or the newest result"
            );
        } else if !s.over_limit && self.over_limit_warned {
            tracing::info!("the results are within [retention] max_bytes again");
        }
        self.over_limit_warned = s.over_limit;
    }

    /// Checks the state and output file systems; warns (once per episode)
    /// and records in `shared` those over [`FULL_PCT`].
    pub(crate) fn check_disks(&mut self, shared: &Shared) {
        let warnings = full_file_systems(&self.state, &self.results);
        let now_full: BTreeSet<&'static str> = warnings.iter().map(|w| w.role.as_str()).collect();
        for w in &warnings {
            if !self.full.contains(w.role.as_str()) {
                tracing::warn!(
                    role = %w.role,
                    path = %w.path,
                    used_pct = format!("{:.1}", w.used_pct),
                    "the {} file system is over {FULL_PCT} % full: set [retention] max_bytes or keep_days, or make room, before journals and results cannot be written",
                    w.role
                );
            }
        }
        for gone in self.full.difference(&now_full) {
            tracing::info!(role = %gone, "the {gone} file system is below {FULL_PCT} % full again");
        }
        self.full = now_full;
        shared.set_disk_warnings(warnings);
    }
}

/// The file systems of `state` and `results` over [`FULL_PCT`] (one entry
/// when both are on one file system).
pub(crate) fn full_file_systems(state: &Path, results: &Path) -> Vec<DiskWarning> {
    let (s, r) = (disk_use(state), disk_use(results));
    let mut out = Vec::new();
    let same = matches!((&s, &r), (Some(a), Some(b)) if a.0 == b.0);
    let entries = if same {
        vec![(DiskRole::Both, state, s)]
    } else {
        vec![(DiskRole::State, state, s), (DiskRole::Output, results, r)]
    };
    for (role, path, used) in entries {
        if let Some((_, pct)) = used.filter(|(_, pct)| *pct > FULL_PCT) {
            out.push(DiskWarning {
                role,
                path: path.display().to_string(),
                used_pct: (pct * 10.0).round() / 10.0,
            });
        }
    }
    out
}

/// (file system id, percent used) of the file system holding `path`, as
/// `df` computes Use%: used / (used + available to unprivileged users).
pub(crate) fn disk_use(path: &Path) -> Option<(u64, f64)> {
    let st = rustix::fs::statvfs(path).ok()?;
    let used = st.f_blocks.saturating_sub(st.f_bfree);
    let room = used + st.f_bavail;
    (room > 0).then(|| (st.f_fsid, used as f64 * 100.0 / room as f64))
}

/// The bytes of the files below `dir` (links not followed).
fn tree_bytes(dir: &Path) -> u64 {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return 0;
    };
    rd.flatten()
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => tree_bytes(&e.path()),
            Ok(_) => e.metadata().map(|m| m.len()).unwrap_or(0),
            Err(_) => 0,
        })
        .sum()
}

/// The grid's end time and id in the record at `path`; the modification
/// time (no later than now) for a record without a grid.
fn order_of(path: &Path, modified: SystemTime) -> RecordOrder {
    /// The grid's fields, flattened into the record.
    #[derive(serde::Deserialize)]
    struct Grid {
        grid_id: u32,
        ended: String,
    }
    let grid = std::fs::read(path)
        .ok()
        .and_then(|b| serde_json::from_slice::<Grid>(&b).ok())
        .filter(|g| crate::util::time::parse_iso8601(&g.ended).is_some());
    match grid {
        Some(g) => RecordOrder {
            ended: g.ended,
            grid_id: g.grid_id,
        },
        None => RecordOrder {
            ended: iso8601(ms_of(modified.min(SystemTime::now()))),
            grid_id: 0,
        },
    }
}

fn ms_of(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    const DAY: Duration = Duration::from_secs(86_400);

    /// Results of 100 bytes each, `ages` in days, oldest first.
    fn dirs(ages: &[u64]) -> (Vec<ResultDir>, SystemTime) {
        let now = UNIX_EPOCH + DAY * 1000;
        let v = ages
            .iter()
            .enumerate()
            .map(|(i, &a)| ResultDir {
                key: (i + 1).to_string(),
                path: PathBuf::from(format!("/r/{}", i + 1)),
                modified: now - DAY * a as u32,
                order: RecordOrder {
                    ended: iso8601(ms_of(now - DAY * a as u32)),
                    grid_id: i as u32 + 1,
                },
                bytes: 100,
            })
            .collect();
        (v, now)
    }

    fn limits(keep_days: Option<f64>, max_bytes: Option<u64>) -> RetentionConfig {
        RetentionConfig {
            keep_days,
            max_bytes,
        }
    }

    fn newest_only(n: usize) -> impl Fn(usize, &ResultDir) -> Option<Hold> {
        move |i, _| (i + 1 == n).then_some(Hold::Newest)
    }

    #[test]
    fn max_bytes_deletes_the_oldest_until_the_rest_fits() {
        let (d, now) = dirs(&[5, 4, 3, 2, 1]);
        let out = choose(&d, &limits(None, Some(250)), now, newest_only(5));
        assert_eq!(
            out,
            [(0, Why::OverSize), (1, Why::OverSize), (2, Why::OverSize)]
        );
        assert!(choose(&d, &limits(None, Some(500)), now, newest_only(5)).is_empty());
    }

    #[test]
    fn keep_days_deletes_what_is_older_and_never_the_newest() {
        let (d, now) = dirs(&[10, 9, 8]);
        let out = choose(&d, &limits(Some(7.0), None), now, newest_only(3));
        assert_eq!(out, [(0, Why::Expired), (1, Why::Expired)]);
        let (d, now) = dirs(&[10, 6, 1]);
        let out = choose(&d, &limits(Some(7.0), Some(1000)), now, newest_only(3));
        assert_eq!(out, [(0, Why::Expired)]);
    }

    #[test]
    fn held_results_are_skipped_and_the_next_oldest_goes_instead() {
        let (d, now) = dirs(&[5, 4, 3, 2, 1]);
        let hold = |i: usize, _: &ResultDir| match i {
            0 => Some(Hold::Queued),
            2 => Some(Hold::NotIndexed),
            4 => Some(Hold::Newest),
            _ => None,
        };
        // 500 bytes over a 250 limit: 1 and 3 go; 0, 2 and 4 are held,
        // so the rest stays over the limit.
        let out = choose(&d, &limits(None, Some(250)), now, hold);
        assert_eq!(out, [(1, Why::OverSize), (3, Why::OverSize)]);
    }

    #[test]
    fn a_record_dated_in_the_future_ages_by_its_grid_and_is_no_newer() {
        let (mut d, now) = dirs(&[10, 1]);
        d[0].modified = now + DAY;
        assert!(is_future(&d[0], now));
        assert_eq!(
            choose(&d, &limits(Some(7.0), None), now, newest_only(2)),
            [(0, Why::Expired)]
        );
    }

    #[test]
    fn a_future_dated_result_does_not_cost_the_newest_real_results() {
        // Ordered by record, the future-dated one (an old grid) is first
        // to go when over max_bytes; the newest real ones stay.
        let (mut d, now) = dirs(&[5, 4, 3, 2, 1]);
        d[0].modified = now + DAY * 365;
        let out = choose(&d, &limits(None, Some(300)), now, newest_only(5));
        assert_eq!(out, [(0, Why::OverSize), (1, Why::OverSize)]);
    }

    #[test]
    fn record_order_sorts_by_end_time_then_grid_id() {
        let o = |ended: &str, grid_id| RecordOrder {
            ended: ended.into(),
            grid_id,
        };
        let mut v = [
            o("2026-01-02T00:00:00.000Z", 1),
            o("2025-12-31T23:59:59.999Z", 9),
            o("2026-01-02T00:00:00.000Z", 0),
        ];
        v.sort();
        assert_eq!(v[0].grid_id, 9);
        assert_eq!((v[1].grid_id, v[2].grid_id), (0, 1));
        assert_eq!(v[0].ended_ms(), Some(1_767_225_599_999));
    }

    #[test]
    fn disk_use_reads_the_file_system_of_a_directory() {
        let (_, pct) = disk_use(&std::env::temp_dir()).unwrap();
        assert!((0.0..=100.0).contains(&pct), "{pct}");
        assert!(disk_use(Path::new("/no/such/dir")).is_none());
    }
}

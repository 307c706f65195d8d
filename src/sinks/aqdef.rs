//! The AQDEF sink (`[aqdef] dir`): copies each result's DFQ file into a
//! folder, typically the import folder a Q-DAS program (qs-STAT, procella,
//! O-QIS) watches.
//!
//! Fed from its outbox like the other sinks: an entry leaves the outbox only
//! after the copy is in place, so delivery is at least once (a crash
//! between the rename and the removal copies the part again; K0014, the
//! result's key, tells the two apart). The copy is written under a hidden
//! temporary name in the target folder, fsynced and renamed to
//! `<instrument>-<key>-<file>` (say `cmm-01-57-result.dfq`), so an import
//! never reads half a file. A folder that cannot be written (an unmounted
//! share) keeps the entries queued and is retried with backoff, one warning
//! per outage. A failure record has no DFQ and is dropped; an entry whose
//! result directory holds no DFQ is set aside as `*.bad`.

use super::outbox::{Entry, Outbox};
use crate::config::AqdefConfig;
use crate::runtime::{Shared, SinkState};
use crate::util::backoff::Backoff;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

/// What became of one entry.
#[derive(Debug, PartialEq)]
pub enum Outcome {
    /// Copied to this path.
    Copied(PathBuf),
    /// Nothing to deliver (a failure record).
    Nothing,
}

/// Why an entry was not delivered.
#[derive(Debug, PartialEq)]
pub enum Problem {
    /// Try again later (the folder is not writable now).
    Retry(String),
    /// It can never be delivered (no DFQ in the result directory).
    Undeliverable(String),
}

/// The name of `e`'s copy in the import folder.
pub(crate) fn target_name(cfg: &AqdefConfig, e: &Entry) -> String {
    let s = &e.publication.summary;
    let instrument = s.instrument.as_deref().unwrap_or("process");
    format!("{instrument}-{}-{}", e.publication.key, cfg.file)
}

/// Copies the DFQ of `e` into `dir`.
pub fn deliver(cfg: &AqdefConfig, dir: &Path, e: &Entry) -> Result<Outcome, Problem> {
    let s = &e.publication.summary;
    if s.failure.is_some() {
        return Ok(Outcome::Nothing);
    }
    let name = s.files.aqdef.as_deref().unwrap_or(cfg.file.as_str());
    let source = Path::new(&e.publication.result_dir).join(name);
    let bytes = std::fs::read(&source).map_err(|err| {
        Problem::Undeliverable(format!("cannot read {}: {err}", source.display()))
    })?;
    let target = dir.join(target_name(cfg, e));
    crate::util::fs::write_atomic(&target, &bytes)
        .map_err(|err| Problem::Retry(format!("cannot write {}: {err}", target.display())))?;
    Ok(Outcome::Copied(target))
}

/// Delivers what is queued in `outbox` now, oldest first, until it is empty
/// or the folder refuses a copy (`freeformd replay` without a daemon).
/// Returns the number copied, or why the rest stays queued.
pub(crate) fn deliver_queued(cfg: &AqdefConfig, outbox: &Outbox) -> Result<usize, String> {
    let Some(dir) = cfg.sink.as_ref().map(|s| &s.dir) else {
        return Ok(0);
    };
    let mut copied = 0;
    while let Some(e) = outbox.oldest() {
        match deliver(cfg, dir, &e) {
            Ok(outcome) => {
                copied += usize::from(matches!(outcome, Outcome::Copied(_)));
                outbox.remove(&e).map_err(|err| err.to_string())?;
            }
            Err(Problem::Undeliverable(why)) => {
                tracing::error!(entry = %e.path.display(), %why, "AQDEF: set aside");
                outbox.set_aside(&e);
            }
            Err(Problem::Retry(why)) => return Err(why),
        }
    }
    Ok(copied)
}

/// Delivers from `outbox` until `shared.sinks_stop`.
pub fn feed(cfg: AqdefConfig, outbox: Outbox, shared: Arc<Shared>) {
    let Some(dir) = cfg.sink.as_ref().map(|s| s.dir.clone()) else {
        return;
    };
    let state = |state: &str, detail: Option<String>| {
        shared.set_sink_state(
            super::SinkKind::Aqdef.name(),
            SinkState {
                broker: dir.display().to_string(),
                state: state.to_string(),
                detail,
                queued: outbox.len(),
            },
        );
    };
    let mut backoff = Backoff::new(Duration::from_millis(500), Duration::from_secs(30));
    let mut failing = false;
    state("ready", None);
    while !shared.sinks_stop.load(Ordering::SeqCst) {
        let Some(e) = outbox.oldest() else {
            std::thread::sleep(Duration::from_millis(100));
            continue;
        };
        match deliver(&cfg, &dir, &e) {
            Ok(outcome) => {
                if let Err(err) = outbox.remove(&e) {
                    tracing::error!(entry = %e.path.display(), error = %err, "AQDEF: delivered but cannot remove the outbox entry; it will be copied again");
                }
                if let Outcome::Copied(path) = outcome {
                    tracing::info!(grid = e.publication.grid_id, key = %e.publication.key, file = %path.display(), "AQDEF: DFQ delivered");
                }
                if failing {
                    tracing::info!(dir = %dir.display(), "AQDEF: the folder takes files again");
                }
                failing = false;
                backoff.reset();
                state("ready", None);
            }
            Err(Problem::Undeliverable(why)) => {
                tracing::error!(entry = %e.path.display(), %why, "AQDEF: set aside");
                outbox.set_aside(&e);
            }
            Err(Problem::Retry(why)) => {
                if !failing {
                    tracing::warn!(dir = %dir.display(), %why, queued = outbox.len(), "AQDEF: cannot copy; results stay queued");
                }
                failing = true;
                state("failing", Some(why));
                let delay = backoff.next_delay();
                let end = std::time::Instant::now() + delay;
                while std::time::Instant::now() < end && !shared.sinks_stop.load(Ordering::SeqCst) {
                    std::thread::sleep(Duration::from_millis(50));
                }
            }
        }
    }
    state("stopped", None);
}

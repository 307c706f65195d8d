//! A persisted queue of messages for one sink.
//!
//! One file per message in `<state>/<instrument>/outbox/<sink>/`, named
//! `<order:013>-<key>.json`: `order` is the grid's end time in ms (so the
//! directory lists oldest first) and `key` the result directory's name (the
//! grid id, or `<grid>.<n>` after a device reboot reused it). Writing the
//! same message again (a reprocessed grid, a replay) replaces the file
//! instead of adding a second one, so a crash between "result written" and
//! "pending grid removed" costs at most one extra delivery, never a loss.
//!
//! Entries are written to a temporary name, fsynced and renamed; the
//! directory is fsynced after every rename and removal. The daemon clears
//! stale temporaries when its sinks start. An entry that cannot
//! be parsed is renamed `*.bad` and skipped, so one damaged file never stops
//! delivery of the rest.

use crate::output::record::Summary;
use crate::util::fs::{sync_dir, visible_entries, write_atomic};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What every sink publishes about one grid.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct Publication {
    /// Unique per result: the result directory's name.
    pub key: String,
    pub grid_id: u32,
    /// Where the files of the result are.
    pub result_dir: String,
    /// What the sinks send.
    pub summary: Summary,
}

/// One queued message.
#[derive(Clone, Debug)]
pub struct Entry {
    pub path: PathBuf,
    pub(crate) publication: Publication,
}

#[derive(Clone, Debug)]
pub struct Outbox {
    dir: PathBuf,
}

impl Outbox {
    /// Opens (creating) the outbox in `dir`.
    pub fn open(dir: &Path) -> std::io::Result<Outbox> {
        std::fs::create_dir_all(dir)?;
        Ok(Outbox {
            dir: dir.to_path_buf(),
        })
    }

    /// Removes temporaries a crash left behind: only ones older than a
    /// minute, so a `replay` writing into the same outbox from another
    /// process at that moment keeps its file.
    pub(crate) fn remove_stale_temporaries(&self) {
        let Ok(rd) = std::fs::read_dir(&self.dir) else {
            return;
        };
        for e in rd.flatten() {
            let stale = e
                .metadata()
                .and_then(|m| m.modified())
                .ok()
                .and_then(|t| t.elapsed().ok())
                .is_some_and(|age| age >= std::time::Duration::from_secs(60));
            if e.file_name().to_string_lossy().starts_with('.') && stale {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// `key` as it appears in an entry's file name.
    pub(crate) fn file_key(key: &str) -> String {
        key.chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '.' || c == '-' || c == '_' {
                    c
                } else {
                    '_'
                }
            })
            .collect()
    }

    fn file_name(order: u64, key: &str) -> String {
        format!("{order:013}-{}.json", Self::file_key(key))
    }

    /// The keys of the queued messages in their file-name form
    /// ([`Outbox::file_key`]), read from the names alone: retention asks
    /// this after every result, with thousands queued while a broker is down.
    pub fn keys(&self) -> Vec<String> {
        self.names()
            .iter()
            .filter_map(|p| p.file_stem()?.to_str()?.split_once('-'))
            .map(|(_, key)| key.to_string())
            .collect()
    }

    /// Queues `p` durably (returns after the fsyncs).
    pub fn push(&self, order: u64, p: &Publication) -> std::io::Result<PathBuf> {
        let name = Self::file_name(order, &p.key);
        let path = self.dir.join(&name);
        // The temporary is per process: a replay and the daemon may queue
        // the same key at once.
        let text = serde_json::to_vec_pretty(p).map_err(std::io::Error::other)?;
        write_atomic(&path, &text)?;
        Ok(path)
    }

    fn names(&self) -> Vec<PathBuf> {
        let mut v = visible_entries(&self.dir).unwrap_or_default();
        v.retain(|p| p.extension().is_some_and(|x| x == "json"));
        v
    }

    /// Number of queued messages.
    pub fn len(&self) -> usize {
        self.names().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The oldest readable entry. Unreadable ones are set aside as `*.bad`.
    pub fn oldest(&self) -> Option<Entry> {
        for path in self.names() {
            let parsed = std::fs::read(&path)
                .map_err(|e| e.to_string())
                .and_then(|b| serde_json::from_slice::<Publication>(&b).map_err(|e| e.to_string()));
            match parsed {
                Ok(publication) => return Some(Entry { path, publication }),
                Err(e) => {
                    // Gone meanwhile (delivered by another process): not damage.
                    if !path.exists() {
                        continue;
                    }
                    let bad = path.with_extension("bad");
                    tracing::error!(entry = %path.display(), error = %e, "unreadable outbox entry set aside");
                    let _ = std::fs::rename(&path, &bad);
                }
            }
        }
        None
    }

    /// Sets an entry that can never be delivered aside as `*.bad` (kept
    /// for people, never delivered, shown by `freeformd status`).
    pub(crate) fn set_aside(&self, e: &Entry) {
        let _ = std::fs::rename(&e.path, e.path.with_extension("bad"));
        let _ = sync_dir(&self.dir);
    }

    /// Removes a delivered entry (durably).
    pub fn remove(&self, e: &Entry) -> std::io::Result<()> {
        match std::fs::remove_file(&e.path) {
            Ok(()) => {}
            Err(err) if err.kind() == std::io::ErrorKind::NotFound => {}
            Err(err) => return Err(err),
        }
        sync_dir(&self.dir)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn publication(key: &str, grid: u32) -> Publication {
        Publication {
            key: key.into(),
            grid_id: grid,
            result_dir: format!("/r/{key}"),
            summary: crate::output::record::tests::summary(key, grid),
        }
    }

    #[test]
    fn oldest_first_and_same_key_replaces() {
        let dir = std::env::temp_dir().join(format!("freeformd-outbox-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let ob = Outbox::open(&dir).unwrap();
        ob.push(2000, &publication("7", 7)).unwrap();
        ob.push(1000, &publication("6", 6)).unwrap();
        ob.push(2000, &publication("7", 7)).unwrap();
        assert_eq!(ob.len(), 2);
        assert_eq!(ob.keys(), ["6", "7"]);
        assert_eq!(Outbox::file_key("7.1"), "7.1");
        let e = ob.oldest().unwrap();
        assert_eq!(e.publication, publication("6", 6));
        ob.remove(&e).unwrap();
        // A damaged entry is set aside, not delivered and not blocking.
        std::fs::write(dir.join("0000000000500-x.json"), b"{ not json").unwrap();
        let e = ob.oldest().unwrap();
        assert_eq!(e.publication.grid_id, 7);
        assert!(dir.join("0000000000500-x.bad").exists());
        ob.remove(&e).unwrap();
        assert!(ob.is_empty() && ob.oldest().is_none());
        // Temporaries are never delivered; stale ones (a crash's) are
        // cleaned, fresh ones (a concurrent writer's) kept.
        let (fresh, stale) = (dir.join(".2-2.json.tmp"), dir.join(".1-1.json.tmp"));
        std::fs::write(&fresh, b"half").unwrap();
        std::fs::write(&stale, b"half").unwrap();
        let old = std::time::SystemTime::now() - std::time::Duration::from_secs(120);
        std::fs::File::options()
            .write(true)
            .open(&stale)
            .unwrap()
            .set_modified(old)
            .unwrap();
        assert!(ob.is_empty());
        ob.remove_stale_temporaries();
        assert!(fresh.exists() && !stale.exists());
        let _ = std::fs::remove_dir_all(&dir);
    }
}

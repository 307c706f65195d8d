//! The grid-id counter of the sources that number grids themselves (xyz
//! lists, I++ plans, the watched folder): a file in the state directory
//! holds the next id. An id is handed out only once the counter past it is
//! on disk, so ids never repeat across restarts, also not while the state
//! directory cannot be written: the xyz and I++ sources then retry with
//! backoff (0.1 s to 5 s), logged once per episode, and begin no grid
//! meanwhile, as every state write is retried; the folder source retries
//! the file it is taking.

use crate::runtime::{DaemonState, Shared};
use crate::util::backoff::Backoff;
use crate::util::fs::write_atomic;
use std::path::Path;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// The next grid id from the counter at `path` (1 if there is none yet),
/// with the counter past it written durably first.
pub fn take(path: &Path) -> std::io::Result<u32> {
    let id = std::fs::read_to_string(path)
        .ok()
        .and_then(|s| s.trim().parse::<u32>().ok())
        .unwrap_or(1);
    write_atomic(path, format!("{}\n", id.saturating_add(1)).as_bytes())?;
    Ok(id)
}

/// [`take`], retried until the counter can be written; `None` when the
/// daemon stops first (no grid is begun then).
pub(crate) fn take_retrying(path: &Path, shared: &Shared) -> Option<u32> {
    let mut backoff = Backoff::new(Duration::from_millis(100), Duration::from_secs(5));
    let mut since: Option<Instant> = None;
    loop {
        let e = match take(path) {
            Ok(id) => {
                if let Some(t) = since {
                    tracing::info!(
                        after_s = format!("{:.1}", t.elapsed().as_secs_f64()),
                        "grid counter writable again: acquisition resumes"
                    );
                }
                return Some(id);
            }
            Err(e) => e,
        };
        if shared.shutdown.load(Ordering::SeqCst) {
            return None;
        }
        if since.is_none() {
            tracing::error!(counter = %path.display(), error = %e, "the grid counter cannot be written: no grid is begun until it can be; retrying");
            shared.set_status(
                DaemonState::StorageNotWritable,
                format!("state directory not writable ({e}): no new grid, retrying"),
            );
            since = Some(Instant::now());
        }
        shared.sleep(backoff.next_delay());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    #[test]
    fn a_stop_ends_the_retries_without_handing_out_an_id() {
        let dir = std::env::temp_dir().join(format!("freeformd-counter-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        // The counter's directory is a file: no write there can succeed.
        std::fs::write(dir.join("state"), b"not a directory").unwrap();
        let counter = dir.join("state").join("next-grid");
        let shared = std::sync::Arc::new(Shared::new(Config::default()));
        let stopper = shared.clone();
        let t = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(300));
            stopper.shutdown.store(true, Ordering::SeqCst);
        });
        assert_eq!(take_retrying(&counter, &shared), None);
        assert_eq!(shared.state(), DaemonState::StorageNotWritable);
        t.join().unwrap();
        // Once it can be written, ids follow each other.
        let counter = dir.join("next-grid");
        assert_eq!((take(&counter).unwrap(), take(&counter).unwrap()), (1, 2));
        let _ = std::fs::remove_dir_all(&dir);
    }
}

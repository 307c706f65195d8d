//! Storage that cannot be written (a full or read-only state file
//! system): every state write is retried with backoff until it succeeds,
//! logged once per episode; meanwhile no event is taken from the channel
//! and the durable watermark stands still, so nothing more is acknowledged
//! and the instrument keeps its data. The daemon never exits for it.

use super::Accumulator;
use crate::runtime::DaemonState;
use crate::util::backoff::Backoff;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// The state directory cannot be written (since, retries).
pub(super) struct Outage {
    since: Instant,
    retries: u64,
}

impl Accumulator {
    /// Storage errors are retried until they heal; one only comes back here
    /// when the daemon stops during the retries.
    pub(super) fn stopped_with(&self, e: &std::io::Error) {
        tracing::error!(error = %e, "stopping before the state directory could be written: what was not acknowledged stays with the instrument");
    }

    /// Runs `op` until it succeeds: a failure starts (or continues) a
    /// storage outage, logged once, with acknowledgements stopped and
    /// retries at growing intervals. Only a stop ends the retries.
    pub(super) fn durably<T>(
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

    pub(super) fn storage_down(&mut self, what: &str, e: &std::io::Error) {
        if let Some(o) = self.outage.as_mut() {
            o.retries += 1;
            return;
        }
        let cause = outage_cause(e);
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

    pub(super) fn storage_back(&mut self) {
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
}

/// Out of descriptors is not a state directory fault: the status says which,
/// so an operator does not go looking at a directory that is fine.
fn outage_cause(e: &std::io::Error) -> &'static str {
    use rustix::io::Errno;
    match e.raw_os_error() {
        Some(n) if n == Errno::MFILE.raw_os_error() || n == Errno::NFILE.raw_os_error() => {
            "no file descriptor left"
        }
        _ => "state directory not writable",
    }
}

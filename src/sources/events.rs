//! The typed messages between acquisition sources, the accumulator and the
//! processing worker.

use crate::protocol::part::PartId;
use crate::scan::Scan;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::Duration;

/// What a source saw on the wire. `token` orders events of one source
/// monotonically (serial: session << 32 | SEQ; Modbus: point SEQ), so the
/// accumulator can say up to which token everything is durable.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    /// Session start (device boot or reconnect); `resume_grid` continues a grid.
    Hello {
        device_id: String,
        resume_grid: Option<u32>,
        token: u64,
    },
    /// A grid begins; `part` is the part it measures (journaled with the
    /// header, so a restart keeps it).
    GridStarted {
        grid_id: u32,
        nu: u32,
        nv: u32,
        part: PartId,
        token: u64,
    },
    Point {
        grid_id: u32,
        i: u32,
        j: u32,
        xyz: [f64; 3],
        token: u64,
    },
    /// `n_points`: as announced by the device (serial END); `None` when the
    /// transport has no count (Modbus: done and all acknowledged).
    GridEnded {
        grid_id: u32,
        n_points: Option<u32>,
        token: u64,
    },
    Aborted {
        grid_id: u32,
        code: String,
        token: u64,
    },
    /// The probe found no surface at a node of `grid_id` (or reported it
    /// bad): counted in `counters.misses`, the node stays empty.
    Missed {
        grid_id: u32,
        i: u32,
        j: u32,
        token: u64,
    },
    /// Heartbeat or device error: nothing to store, but covered by acks.
    Device { state: String, token: u64 },
    /// A line or frame was rejected (bad CRC, truncated, over-long, ...).
    Rejected { reason: String },
    /// A point of `grid_id` that arrived but cannot be used (a non-finite
    /// coordinate): counted as rejected, its node stays empty, and its
    /// token is covered by acknowledgements like a stored point's.
    PointRejected {
        grid_id: u32,
        i: u32,
        j: u32,
        reason: String,
        token: u64,
    },
    /// A HELLO the source refuses (units it cannot convert): nothing of the
    /// session is taken in.
    SessionRefused { device_id: String, reason: String },
    /// `missing` sequence numbers never arrived (acks off).
    Gap { missing: u64 },
    /// Make everything received so far durable now (Modbus, before ACK).
    Sync,
    /// A whole grid read at once (a file from the watched folder): queued
    /// as it is, without a journal (the file is the journal until it is
    /// archived), and durable at `token` once its pending entry is.
    WholeGrid(Box<WholeGrid>),
}

/// A grid that arrives whole: its scan and what its record says of where
/// it came from. `started_ms` and `ended_ms` are kept with the file's
/// claim, so a grid queued again after a crash is the same grid (the
/// worker reuses its result directory and outbox names).
#[derive(Clone, Debug, PartialEq)]
pub struct WholeGrid {
    pub grid_id: u32,
    pub scan: Scan,
    /// The file's name as it was in the folder.
    pub source_file: String,
    /// Who delivered it (`folder:<path>`).
    pub device_id: String,
    /// The part: a serial from the file name (`[folder] part_pattern`).
    pub part: PartId,
    pub started_ms: u64,
    pub ended_ms: u64,
    pub token: u64,
}

/// The durable watermark: the highest token whose event (and every earlier
/// one) is on disk. Sources wait on it before acknowledging.
#[derive(Default)]
pub struct Durable {
    token: Mutex<u64>,
    changed: Condvar,
    /// The state directory cannot be written at the moment (full, read
    /// only): the watermark stands still until it can, which is not a
    /// reason to drop the device.
    storage_down: AtomicBool,
}

impl Event {
    /// A measured point, or its rejection when a coordinate is not finite
    /// (the reason names the coordinates, then `context()`, made only then).
    pub fn point(
        grid_id: u32,
        i: u32,
        j: u32,
        xyz: [f64; 3],
        token: u64,
        context: impl FnOnce() -> String,
    ) -> Event {
        if xyz.iter().all(|x| x.is_finite()) {
            Event::Point {
                grid_id,
                i,
                j,
                xyz,
                token,
            }
        } else {
            Event::PointRejected {
                grid_id,
                i,
                j,
                reason: format!("non-finite coordinate {xyz:?}{}", context()),
                token,
            }
        }
    }
}

impl Durable {
    pub(crate) fn storage_down(&self) -> bool {
        self.storage_down.load(Ordering::SeqCst)
    }

    pub(crate) fn set_storage_down(&self, down: bool) {
        self.storage_down.store(down, Ordering::SeqCst);
    }

    pub fn get(&self) -> u64 {
        self.token.lock().map(|t| *t).unwrap_or(0)
    }

    pub(crate) fn advance(&self, token: u64) {
        if let Ok(mut t) = self.token.lock() {
            if token > *t {
                *t = token;
                self.changed.notify_all();
            }
        }
    }

    /// Waits until the watermark reaches `token` or `timeout` passes.
    pub fn wait_for(&self, token: u64, timeout: Duration) -> bool {
        let Ok(guard) = self.token.lock() else {
            return false;
        };
        match self
            .changed
            .wait_timeout_while(guard, timeout, |t| *t < token)
        {
            Ok((t, _)) => *t >= token,
            Err(_) => false,
        }
    }
}

//! Layer 3: the state a running daemon's threads share, and systemd's
//! notification socket.
//!
//! Sources, sinks and the daemon all read and write [`Shared`]; it holds
//! typed values only. The machine-readable state ([`DaemonState`]) is kept
//! apart from the status line people read, so rewording a status line never
//! changes what a PLC sees.

use crate::config::Config;
use crate::protocol::part::{PartId, PartSource};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, RwLock};
use std::time::{Duration, Instant};

/// What the daemon is doing, as a closed set (the PLC's state register).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DaemonState {
    Stopped,
    Idle,
    Acquiring,
    /// Waiting for the device, or the device reported an error.
    WaitingForDevice,
    Starting,
    /// The state directory cannot be written: acknowledgements stopped,
    /// retrying (the instrument keeps its data).
    StorageNotWritable,
}

impl DaemonState {
    /// The PLC register value (docs/plc-map.md).
    pub fn code(self) -> u16 {
        match self {
            DaemonState::Stopped => 0,
            DaemonState::Idle => 1,
            DaemonState::Acquiring => 2,
            DaemonState::WaitingForDevice => 3,
            DaemonState::Starting => 4,
            DaemonState::StorageNotWritable => 5,
        }
    }
}

/// The grid being acquired, for the MQTT progress topic.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "state", rename_all = "lowercase")]
pub enum Progress {
    Starting,
    Acquiring {
        grid_id: u32,
        points: usize,
        lattice_points: usize,
        coverage: f64,
    },
    Idle {
        last_grid_id: u32,
        coverage: f64,
    },
}

/// One sink's connection state and queue, for `freeformd status`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SinkState {
    pub broker: String,
    pub state: String,
    pub detail: Option<String>,
    pub queued: usize,
}

/// What a file system the daemon watches holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum DiskRole {
    #[serde(rename = "state")]
    State,
    #[serde(rename = "output")]
    Output,
    /// One file system holds both directories.
    #[serde(rename = "state and output")]
    Both,
}

impl DiskRole {
    pub fn as_str(self) -> &'static str {
        match self {
            DiskRole::State => "state",
            DiskRole::Output => "output",
            DiskRole::Both => "state and output",
        }
    }
}

impl std::fmt::Display for DiskRole {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A file system the daemon writes to that is nearly full (over
/// `daemon::retention::FULL_PCT`), for `freeformd status` and `/api/status`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DiskWarning {
    pub role: DiskRole,
    /// The directory whose file system it is.
    pub path: String,
    /// Share of the blocks in use, as `df` counts it (percent).
    pub used_pct: f64,
}

/// How many of a run's results `Shared::run_results` keeps.
pub(crate) const RUN_RESULTS_KEPT: usize = 1000;

/// The newest result or failure written, for `freeformd status`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LastResult {
    pub grid_id: u32,
    pub dir: String,
    pub ended: String,
    pub points: usize,
    pub coverage: f64,
    pub verdict: String,
    pub failure: Option<String>,
}

/// A Prometheus histogram: cumulative counts per upper bound, sum, count.
#[derive(Clone, Debug, PartialEq)]
pub struct Histogram {
    /// Upper bounds (seconds), ascending; `+Inf` is implied.
    pub bounds: &'static [f64],
    /// Observations at or below each bound (not yet cumulative).
    pub counts: Vec<u64>,
    pub sum: f64,
    pub count: u64,
}

impl Histogram {
    pub fn new(bounds: &'static [f64]) -> Histogram {
        Histogram {
            bounds,
            counts: vec![0; bounds.len()],
            sum: 0.0,
            count: 0,
        }
    }

    pub(crate) fn observe(&mut self, v: f64) {
        if let Some(i) = self.bounds.iter().position(|b| v <= *b) {
            self.counts[i] += 1;
        }
        self.sum += v;
        self.count += 1;
    }
}

/// Seconds a grid takes from the queue to its result files.
pub(crate) const PROCESSING_BUCKETS: &[f64] =
    &[0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0];
/// Seconds of one journal fsync.
pub(crate) const SYNC_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0,
];

/// What `/metrics` exports beyond the status: counters since the start.
pub struct Metrics {
    /// Points stored in closed grids.
    pub(crate) points_accepted: AtomicU64,
    /// Rejections of closed grids, by reason (the grid counters' names).
    pub rejected_lines: AtomicU64,
    pub duplicates: AtomicU64,
    pub conflicts: AtomicU64,
    pub(crate) out_of_range: AtomicU64,
    pub gaps: AtomicU64,
    /// Results by verdict, and grids with a failure record.
    pub passed: AtomicU64,
    pub(crate) failed_verdict: AtomicU64,
    pub(crate) not_evaluated: AtomicU64,
    pub(crate) failures: AtomicU64,
    pub processing: Mutex<Histogram>,
    pub(crate) journal_sync: Mutex<Histogram>,
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics {
            points_accepted: AtomicU64::new(0),
            rejected_lines: AtomicU64::new(0),
            duplicates: AtomicU64::new(0),
            conflicts: AtomicU64::new(0),
            out_of_range: AtomicU64::new(0),
            gaps: AtomicU64::new(0),
            passed: AtomicU64::new(0),
            failed_verdict: AtomicU64::new(0),
            not_evaluated: AtomicU64::new(0),
            failures: AtomicU64::new(0),
            processing: Mutex::new(Histogram::new(PROCESSING_BUCKETS)),
            journal_sync: Mutex::new(Histogram::new(SYNC_BUCKETS)),
        }
    }
}

impl Metrics {
    pub(crate) fn observe(h: &Mutex<Histogram>, seconds: f64) {
        if let Ok(mut h) = h.lock() {
            h.observe(seconds);
        }
    }

    pub fn snapshot(h: &Mutex<Histogram>) -> Option<Histogram> {
        h.lock().ok().map(|h| h.clone())
    }
}

/// State shared by the daemon's threads.
pub struct Shared {
    pub instrument: String,
    /// The configuration as one shared snapshot: a reader takes the `Arc`
    /// (a reference count, not a copy of every table), a reload swaps it.
    config: RwLock<Arc<Config>>,
    pub shutdown: AtomicBool,
    /// An unrecoverable error (the journal cannot be written): exit non-zero
    /// so systemd restarts us.
    pub fatal: AtomicBool,
    /// Set after the worker has stopped, so the sinks can still deliver the
    /// last results of an orderly shutdown.
    pub sinks_stop: AtomicBool,
    pub grids_closed: AtomicUsize,
    /// Grids with a result or a recorded failure on disk.
    pub results: AtomicUsize,
    /// Counters and histograms for `/metrics`.
    pub metrics: Metrics,
    status: Mutex<(DaemonState, String)>,
    /// The newest result or failure written.
    last_result: Mutex<Option<LastResult>>,
    /// The results of this run, oldest first (at most `RUN_RESULTS_KEPT`),
    /// for the table `run --scans N` ends with.
    run_results: Mutex<Vec<LastResult>>,
    progress: Mutex<Progress>,
    sinks: Mutex<BTreeMap<String, SinkState>>,
    /// The nearly full file systems, as of the last check.
    disk: Mutex<Vec<DiskWarning>>,
    work: (Mutex<bool>, Condvar),
    /// Where a measurement trigger waits for the source (`[ipp] trigger`).
    pub triggers: Triggers,
}

impl Shared {
    pub fn new(cfg: Config) -> Shared {
        Shared {
            instrument: cfg.instrument.name.clone(),
            config: RwLock::new(Arc::new(cfg)),
            shutdown: AtomicBool::new(false),
            fatal: AtomicBool::new(false),
            sinks_stop: AtomicBool::new(false),
            grids_closed: AtomicUsize::new(0),
            results: AtomicUsize::new(0),
            metrics: Metrics::default(),
            status: Mutex::new((DaemonState::Starting, "starting".into())),
            last_result: Mutex::new(None),
            run_results: Mutex::new(Vec::new()),
            progress: Mutex::new(Progress::Starting),
            sinks: Mutex::new(BTreeMap::new()),
            disk: Mutex::new(Vec::new()),
            work: (Mutex::new(false), Condvar::new()),
            triggers: Triggers::default(),
        }
    }

    /// A snapshot of the current configuration, cheap enough for every
    /// point (it is shared, not copied); it stays as it is across a reload.
    pub fn config(&self) -> Arc<Config> {
        match self.config.read() {
            Ok(c) => Arc::clone(&c),
            Err(p) => Arc::clone(&p.into_inner()),
        }
    }

    /// Swaps in a reloaded configuration for every later snapshot.
    pub(crate) fn set_config(&self, cfg: Config) {
        if let Ok(mut c) = self.config.write() {
            *c = Arc::new(cfg);
        }
    }

    /// The state and the status line people read (systemd, `status`, MQTT).
    pub(crate) fn set_status(&self, state: DaemonState, line: String) {
        if let Ok(mut st) = self.status.lock() {
            *st = (state, line);
        }
    }

    pub fn status(&self) -> String {
        self.status.lock().map(|s| s.1.clone()).unwrap_or_default()
    }

    pub fn state(&self) -> DaemonState {
        self.status
            .lock()
            .map(|s| s.0)
            .unwrap_or(DaemonState::WaitingForDevice)
    }

    pub(crate) fn set_progress(&self, p: Progress) {
        if let Ok(mut cur) = self.progress.lock() {
            *cur = p;
        }
    }

    pub fn progress(&self) -> Progress {
        self.progress
            .lock()
            .map(|p| p.clone())
            .unwrap_or(Progress::Starting)
    }

    pub(crate) fn set_sink_state(&self, sink: &str, s: SinkState) {
        if let Ok(mut m) = self.sinks.lock() {
            m.insert(sink.to_string(), s);
        }
    }

    pub(crate) fn sink_states(&self) -> BTreeMap<String, SinkState> {
        self.sinks.lock().map(|m| m.clone()).unwrap_or_default()
    }

    /// The nearly full file systems (empty when none is).
    pub fn disk_warnings(&self) -> Vec<DiskWarning> {
        self.disk.lock().map(|d| d.clone()).unwrap_or_default()
    }

    pub(crate) fn set_disk_warnings(&self, w: Vec<DiskWarning>) {
        if let Ok(mut d) = self.disk.lock() {
            *d = w;
        }
    }

    pub fn last_result(&self) -> Option<LastResult> {
        self.last_result.lock().ok().and_then(|l| l.clone())
    }

    /// The results of this run, oldest first.
    pub(crate) fn run_results(&self) -> Vec<LastResult> {
        self.run_results
            .lock()
            .map(|l| l.clone())
            .unwrap_or_default()
    }

    pub(crate) fn set_last_result(&self, r: LastResult) {
        if let Ok(mut l) = self.run_results.lock() {
            if l.len() == RUN_RESULTS_KEPT {
                l.remove(0);
            }
            l.push(r.clone());
        }
        if let Ok(mut l) = self.last_result.lock() {
            *l = Some(r);
        }
    }

    pub(crate) fn wake_worker(&self) {
        if let Ok(mut w) = self.work.0.lock() {
            *w = true;
            self.work.1.notify_all();
        }
    }

    pub(crate) fn wait_for_work(&self, timeout: Duration) {
        if let Ok(w) = self.work.0.lock() {
            if let Ok((mut w, _)) = self
                .work
                .1
                .wait_timeout_while(w, timeout, |w| !*w && !self.shutdown.load(Ordering::SeqCst))
            {
                *w = false;
            }
        }
    }

    /// Sleeps, waking early on shutdown.
    pub fn sleep(&self, d: Duration) {
        let end = Instant::now() + d;
        while Instant::now() < end && !self.shutdown.load(Ordering::SeqCst) {
            std::thread::sleep((end - Instant::now()).min(Duration::from_millis(50)));
        }
    }
}

/// Why a trigger was not taken (each with the sentence to show).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TriggerRefusal {
    /// This daemon is not started by that kind of trigger.
    NotAccepted(String),
    /// A measurement is under way (or the last trigger is not taken yet):
    /// refused, never queued.
    Busy(String),
}

impl TriggerRefusal {
    pub fn message(&self) -> &str {
        match self {
            TriggerRefusal::NotAccepted(m) | TriggerRefusal::Busy(m) => m,
        }
    }
}

#[derive(Default)]
struct TriggerSlot {
    /// The channels the source takes triggers from (empty: none, it
    /// measures continuously).
    accepts: Vec<PartSource>,
    /// The source waits for a trigger now.
    waiting: bool,
    /// A trigger taken and not yet picked up by the source.
    pending: Option<PartId>,
    /// What the source does while it does not wait (for `Busy`).
    busy: String,
}

/// The one measurement trigger between the channels that deliver it (the
/// state directory's socket, `POST /api/measure`, the PLC registers) and
/// the source that waits for it: at most one is held, and only while the
/// source waits, so a trigger while measuring is refused, not queued.
#[derive(Default)]
pub struct Triggers {
    slot: Mutex<TriggerSlot>,
    taken: Condvar,
}

impl Triggers {
    /// The source takes triggers from `accepts` (called once at its start).
    pub fn accept_from(&self, accepts: &[PartSource]) {
        if let Ok(mut s) = self.slot.lock() {
            s.accepts = accepts.to_vec();
            s.busy = "it is starting".into();
        }
    }

    /// Whether a trigger of `source` would be looked at (the PLC's
    /// registers 100–116 are writable only then).
    pub fn accepts(&self, source: PartSource) -> bool {
        self.slot
            .lock()
            .map(|s| s.accepts.contains(&source))
            .unwrap_or(false)
    }

    /// Offers a trigger: taken only while the source waits for one.
    pub fn offer(&self, part: PartId) -> Result<(), TriggerRefusal> {
        let Ok(mut s) = self.slot.lock() else {
            return Err(TriggerRefusal::Busy("the trigger slot is poisoned".into()));
        };
        if !s.accepts.contains(&part.source) {
            let how = match s.accepts.first() {
                None => "it measures continuously (trigger = \"continuous\")".to_string(),
                Some(PartSource::Plc) => "it takes triggers from the PLC only (trigger = \"plc\")".into(),
                Some(_) => "it takes triggers from freeformd trigger and POST /api/measure only (trigger = \"command\")".into(),
            };
            return Err(TriggerRefusal::NotAccepted(format!(
                "the daemon takes no {} trigger: {how}",
                part.source.as_str()
            )));
        }
        if !s.waiting || s.pending.is_some() {
            return Err(TriggerRefusal::Busy(format!(
                "the daemon is busy: {}; the trigger is refused, not queued",
                s.busy
            )));
        }
        s.pending = Some(part);
        s.waiting = false;
        s.busy = "the trigger is being taken".into();
        self.taken.notify_all();
        Ok(())
    }

    /// The source waits for a trigger from now on.
    pub fn arm(&self) {
        if let Ok(mut s) = self.slot.lock() {
            s.waiting = true;
        }
    }

    /// The source stops waiting (it measures `busy`, or resumes a grid).
    pub fn disarm(&self, busy: String) {
        if let Ok(mut s) = self.slot.lock() {
            s.waiting = false;
            s.busy = busy;
        }
    }

    /// Takes the trigger offered, waiting up to `timeout` for one.
    pub fn take(&self, timeout: Duration) -> Option<PartId> {
        let s = self.slot.lock().ok()?;
        let (mut s, _) = self
            .taken
            .wait_timeout_while(s, timeout, |s| s.pending.is_none())
            .ok()?;
        s.pending.take()
    }
}

/// systemd notification (`sd_notify`) over `$NOTIFY_SOCKET`; a no-op when
/// not run by systemd.
pub fn sd_notify(msg: &str) {
    use std::os::unix::net::UnixDatagram;
    let Some(path) = std::env::var_os("NOTIFY_SOCKET") else {
        return;
    };
    let Ok(sock) = UnixDatagram::unbound() else {
        return;
    };
    let bytes = path.as_encoded_bytes();
    let _ = if let Some(name) = bytes.strip_prefix(b"@") {
        use std::os::linux::net::SocketAddrExt;
        std::os::unix::net::SocketAddr::from_abstract_name(name)
            .and_then(|a| sock.send_to_addr(msg.as_bytes(), &a))
    } else {
        sock.send_to(msg.as_bytes(), PathBuf::from(path))
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn progress_serialises_with_its_state_first() {
        let p = Progress::Acquiring {
            grid_id: 7,
            points: 1234,
            lattice_points: 2100,
            coverage: 0.5,
        };
        assert_eq!(
            serde_json::to_string(&p).unwrap(),
            r#"{"state":"acquiring","grid_id":7,"points":1234,"lattice_points":2100,"coverage":0.5}"#
        );
        assert_eq!(
            serde_json::to_string(&Progress::Idle {
                last_grid_id: 7,
                coverage: 1.0
            })
            .unwrap(),
            r#"{"state":"idle","last_grid_id":7,"coverage":1.0}"#
        );
    }

    #[test]
    fn a_histogram_counts_each_value_in_its_first_bucket() {
        let mut h = Histogram::new(&[1.0, 2.0]);
        for v in [0.5, 1.0, 1.5, 7.0] {
            h.observe(v);
        }
        assert_eq!((h.counts.clone(), h.count, h.sum), (vec![2, 1], 4, 10.0));
    }

    #[test]
    fn a_configuration_snapshot_is_shared_not_copied() {
        let mut cfg = Config::default();
        cfg.instrument.name = "cmm-a".into();
        let s = Shared::new(cfg);
        // The accumulator asks for the configuration at every point and
        // every 20 ms tick: two asks must be one Config, not two copies.
        let (a, b) = (s.config(), s.config());
        assert_eq!(
            a.instrument.name.as_ptr(),
            b.instrument.name.as_ptr(),
            "each call copied the whole Config"
        );
        let mut next = Config::default();
        next.instrument.name = "cmm-b".into();
        s.set_config(next);
        assert_eq!(s.config().instrument.name, "cmm-b");
        assert_eq!(a.instrument.name, "cmm-a", "a snapshot outlives a reload");
    }

    #[test]
    fn a_trigger_is_taken_only_while_the_source_waits_and_never_queued() {
        let t = Triggers::default();
        let http = PartId::new(None, PartSource::Http);
        let refused = t.offer(http.clone()).unwrap_err();
        assert!(
            matches!(refused, TriggerRefusal::NotAccepted(_)),
            "{refused:?}"
        );
        assert!(refused.message().contains("continuously"));
        t.accept_from(&[PartSource::Command, PartSource::Http]);
        assert!(matches!(
            t.offer(http.clone()),
            Err(TriggerRefusal::Busy(_))
        ));
        t.arm();
        t.offer(http.clone()).unwrap();
        let busy = t.offer(PartId::new(None, PartSource::Command)).unwrap_err();
        assert!(busy.message().contains("busy"), "{busy:?}");
        assert_eq!(t.take(Duration::from_millis(10)), Some(http));
        t.disarm("measuring grid 3".into());
        let busy = t.offer(PartId::new(None, PartSource::Command)).unwrap_err();
        assert!(busy.message().contains("measuring grid 3"), "{busy:?}");
        assert_eq!(t.take(Duration::from_millis(10)), None);
        assert!(matches!(
            t.offer(PartId::new(None, PartSource::Plc)),
            Err(TriggerRefusal::NotAccepted(_))
        ));
    }

    #[test]
    fn the_state_is_kept_apart_from_the_status_line() {
        let s = Shared::new(Config::default());
        assert_eq!(s.state(), DaemonState::Starting);
        s.set_status(DaemonState::Acquiring, "reworded: grid 3 going".into());
        assert_eq!(
            (s.state().code(), s.status().as_str()),
            (2, "reworded: grid 3 going")
        );
    }
}

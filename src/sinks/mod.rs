//! Layer 4: publishing, besides the files.
//!
//! Files stay the source of truth. After the worker has written a grid's
//! `result.json` (or `failure.json`) it queues one [`Publication`] per
//! enabled sink in that sink's [`Outbox`]; each sink delivers from its
//! outbox on its own thread and deletes an entry only once it is delivered
//! (for MQTT: once the broker has acknowledged it, QoS 1). A sink that is
//! down delays delivery and never blocks acquisition or processing;
//! delivery is at least once, and consumers dedupe by `key`.
//!
//! - [`mqtt`]: result, retained status with a last will, and progress topics.
//! - [`plc`]: the Modbus registers a PLC polls.
//! - [`aqdef`]: each result's DFQ copied into a Q-DAS import folder.
//!
//! Adding a sink: a file here, a variant of [`SinkKind`] (the compiler then
//! lists the matches to extend: its name, whether a config enables it, and
//! [`spawn`]).

pub mod aqdef;
pub mod mqtt;
pub mod outbox;
pub mod plc;

use crate::config::Config;
use crate::output::record::{Files, Record, Summary};
use crate::runtime::Shared;
pub use outbox::{Entry, Outbox, Publication};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;

crate::closed_set! {
    /// The sinks fed from an outbox. `SinkKind::ALL` is generated with the
    /// enum, so a new sink cannot be left out of `enabled` or `queued_keys`.
    #[derive(Clone, Copy, Debug, PartialEq, Eq)]
    pub enum SinkKind {
        Mqtt,
        Plc,
        Aqdef,
    }
}

impl SinkKind {
    /// The outbox directory's name, and the sink's name in `status`.
    pub fn name(self) -> &'static str {
        match self {
            SinkKind::Mqtt => "mqtt",
            SinkKind::Plc => "plc",
            SinkKind::Aqdef => "aqdef",
        }
    }

    fn enabled_in(self, cfg: &Config) -> bool {
        match self {
            SinkKind::Mqtt => cfg.mqtt.is_some(),
            SinkKind::Plc => cfg.plc.is_some(),
            SinkKind::Aqdef => cfg.aqdef.as_ref().is_some_and(|a| a.sink.is_some()),
        }
    }
}

/// The sinks `cfg` enables.
pub fn enabled(cfg: &Config) -> Vec<SinkKind> {
    SinkKind::ALL
        .iter()
        .copied()
        .filter(|s| s.enabled_in(cfg))
        .collect()
}

/// `<state>/<instrument>/outbox/<sink>`.
pub(crate) fn outbox_dir(state_dir: &Path, sink: SinkKind) -> PathBuf {
    state_dir.join("outbox").join(sink.name())
}

/// The keys (in [`Outbox::file_key`] form) queued in the outbox of any
/// sink below `state_dir`, enabled or not: a sink switched off keeps its
/// queue for when it is back, and an aqdef entry still needs its files.
pub(crate) fn queued_keys(state_dir: &Path) -> BTreeSet<String> {
    SinkKind::ALL
        .iter()
        .map(|&s| outbox_dir(state_dir, s))
        .filter(|d| d.is_dir())
        .filter_map(|d| Outbox::open(&d).ok())
        .flat_map(|ob| ob.keys())
        .collect()
}

/// The publication of `record`, stored in `dir` (its name is the key).
pub(crate) fn publication(dir: &Path, record: &Record, cfg: &Config) -> Publication {
    let grid_id = record.grid().map_or(0, |g| g.grid_id);
    let key = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| grid_id.to_string());
    let files = Files::of(dir, cfg);
    Publication {
        key: key.clone(),
        grid_id,
        result_dir: dir.display().to_string(),
        summary: Summary::new(record, &key, files),
    }
}

/// Queues `p` in the outbox of every sink in `sinks` below `state_dir`.
/// `order` sorts deliveries (the grid's end time, ms).
pub(crate) fn enqueue(
    state_dir: &Path,
    sinks: &[SinkKind],
    order: u64,
    p: &Publication,
) -> std::io::Result<()> {
    for s in sinks {
        Outbox::open(&outbox_dir(state_dir, *s))?.push(order, p)?;
    }
    Ok(())
}

/// Starts the delivery thread of `sink` on its outbox. `plc` is the
/// register image the PLC server shows.
pub fn spawn(
    sink: SinkKind,
    cfg: &Config,
    outbox: Outbox,
    shared: Arc<Shared>,
    plc: &Arc<std::sync::Mutex<plc::PlcState>>,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    let span = tracing::Span::current();
    let builder = std::thread::Builder::new().name(format!("sink-{}", sink.name()));
    match sink {
        SinkKind::Mqtt => {
            let Some(mc) = cfg.mqtt.clone() else {
                return Err(std::io::Error::other("[mqtt] is not configured"));
            };
            let s = mqtt::MqttSink::new(mc, &cfg.instrument.name, outbox, true);
            builder.spawn(move || span.in_scope(|| s.run(shared)))
        }
        SinkKind::Plc => {
            let state = plc.clone();
            builder.spawn(move || span.in_scope(|| plc::feed(outbox, shared, state)))
        }
        SinkKind::Aqdef => {
            let Some(ac) = cfg.aqdef.clone().filter(|a| a.sink.is_some()) else {
                return Err(std::io::Error::other("[aqdef] dir is not configured"));
            };
            builder.spawn(move || span.in_scope(|| aqdef::feed(ac, outbox, shared)))
        }
    }
}

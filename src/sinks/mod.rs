//! Publishing sinks: where results go besides the files.
//!
//! Files stay the source of truth. After the worker has written a grid's
//! `result.json` (or `failure.json`) it queues one [`Publication`] per
//! configured sink in that sink's [`Outbox`]; each sink delivers from its
//! outbox on its own thread and deletes an entry only once it is delivered
//! (for MQTT: once the broker has acknowledged it, QoS 1). A sink that is
//! down delays delivery and never blocks acquisition or processing;
//! delivery is at least once, and consumers dedupe by `key`.
//!
//! - [`mqtt`]: result, retained status with a last will, and progress topics.
//! - `plc` (in `daemon::plc`): the Modbus registers a PLC polls.
//! - [`qif`]: a QIF 3.0 Results document beside the result (a file, written
//!   by the worker, not queued).

pub mod mqtt;
pub mod outbox;
pub mod qif;

pub use outbox::{Entry, Outbox, Publication};
use serde_json::{json, Value};
use std::path::Path;

/// Sinks fed from an outbox, by name (the outbox directory's name).
pub const QUEUED_SINKS: [&str; 2] = ["mqtt", "plc"];

/// The queued sinks `cfg` enables.
pub fn enabled(cfg: &crate::config::Config) -> Vec<&'static str> {
    let mut v = Vec::new();
    if cfg.mqtt.is_some() {
        v.push("mqtt");
    }
    if cfg.plc.is_some() {
        v.push("plc");
    }
    v
}

/// `<state>/<instrument>/outbox/<sink>`.
pub fn outbox_dir(state_dir: &Path, sink: &str) -> std::path::PathBuf {
    state_dir.join("outbox").join(sink)
}

/// The publication of the result (or failure record) `r` stored in `dir`.
pub fn publication(dir: &Path, r: &Value) -> Publication {
    let key = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| r["grid_id"].to_string());
    Publication {
        key: key.clone(),
        grid_id: r["grid_id"].as_u64().unwrap_or(0) as u32,
        result_dir: dir.display().to_string(),
        summary: summary(r, &key, dir),
    }
}

/// The JSON summary every sink sends: identity, verdict, fit and the areal
/// parameters per cut-off (lengths in mm), and where the files are. Small
/// enough for one MQTT message (no per-point data). A failure record gives
/// the same shape with `failure` set and no `fit`/`filters`.
pub fn summary(r: &Value, key: &str, dir: &Path) -> Value {
    let filters: Vec<Value> = r["filters"]
        .as_array()
        .map(|fs| {
            fs.iter()
                .map(|f| {
                    json!({
                        "cutoff_mm": f["cutoff_mm"],
                        "evaluated_points": f["evaluated_points"],
                        "roughness": f["roughness"],
                        "waviness": f["waviness"],
                    })
                })
                .collect()
        })
        .unwrap_or_default();
    let mut s = json!({
        "schema": "freeformd.result/1",
        "key": key,
        "instrument": r["instrument"],
        "grid_id": r["grid_id"],
        "device_id": r["device_id"],
        "started": r["started"],
        "ended": r["ended"],
        "coverage": r["coverage"],
        "points": r["points"],
        "verdict": r["verdict"],
    });
    if r["fit"].is_object() {
        s["fit"] = json!({
            "rms": r["fit"]["rms"],
            "max_abs": r["fit"]["max_abs"],
            "degree": r["fit"]["degree"],
            "control_points": r["fit"]["control_points"],
            "converged": r["fit"]["converged"],
        });
        s["filters"] = Value::Array(filters);
    }
    if let Some(f) = r["failure"].as_str() {
        s["failure"] = json!(f);
    }
    let mut files = json!({ "dir": dir.display().to_string() });
    for (k, name) in [
        ("result", "result.json"),
        ("failure", "failure.json"),
        ("points", "points.csv"),
        ("scan", "scan.csv"),
        ("qif", "result.qif"),
    ] {
        if dir.join(name).exists() {
            files[k] = json!(name);
        }
    }
    s["files"] = files;
    s["input_sha256"] = r["input"]["sha256"].clone();
    s
}

/// Queues `p` in the outbox of every sink in `sinks` below `state_dir`.
/// `order` sorts deliveries (the grid's end time, ms).
pub fn enqueue(
    state_dir: &Path,
    sinks: &[&str],
    order: u64,
    p: &Publication,
) -> std::io::Result<()> {
    for s in sinks {
        Outbox::open(&outbox_dir(state_dir, s))?.push(order, p)?;
    }
    Ok(())
}

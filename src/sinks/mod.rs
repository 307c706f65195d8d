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
    let mut plots: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.ends_with(".png"))
                .collect()
        })
        .unwrap_or_default();
    if !plots.is_empty() {
        plots.sort();
        files["plots"] = json!(plots);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failures_and_results_share_one_shape() {
        let dir = Path::new("/results/cmm-01/12.1");
        let failure = json!({
            "instrument": "cmm-01", "grid_id": 12, "coverage": 0.4,
            "verdict": { "status": "NOT_EVALUATED", "reason": "coverage 40 % < 95 %" },
            "failure": "coverage 40 % < 95 %",
            "input": { "sha256": "ab" },
        });
        let p = publication(dir, &failure);
        assert_eq!((p.key.as_str(), p.grid_id), ("12.1", 12));
        let s = &p.summary;
        assert_eq!(s["key"], "12.1");
        assert_eq!(s["verdict"]["status"], "NOT_EVALUATED");
        assert_eq!(s["failure"], "coverage 40 % < 95 %");
        assert!(s.get("fit").is_none() && s.get("filters").is_none());
        assert_eq!(s["input_sha256"], "ab");

        let result = json!({
            "instrument": "cmm-01", "grid_id": 13, "coverage": 1.0, "points": 4,
            "verdict": { "status": "PASS", "violated": [], "checks": [] },
            "fit": { "rms": 0.001, "max_abs": 0.003, "degree": [3, 3],
                     "control_points": [8, 8], "converged": true, "knots_u": [0.0] },
            "filters": [{ "cutoff_mm": 0.8, "time": 0.01, "evaluated_points": 3,
                          "roughness": { "Sq": 0.0002 }, "waviness": { "Sq": 0.001 } }],
        });
        let s = summary(&result, "13", Path::new("/results/cmm-01/13"));
        assert_eq!(s["fit"]["rms"], 0.001);
        // Per-point and solver detail stay in result.json.
        assert!(s["fit"].get("knots_u").is_none());
        assert!(s["filters"][0].get("time").is_none());
        assert_eq!(s["filters"][0]["roughness"]["Sq"], 0.0002);
        assert!(s.get("failure").is_none());
        // The PLC reads the same fields from the summary as from result.json.
        let plc = crate::daemon::plc::PlcResult::from_json(&s);
        assert_eq!((plc.grid_id, plc.verdict, plc.fit_rms_mm), (13, 1, 0.001));
    }
}

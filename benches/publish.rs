//! Publishing costs: the QIF document per lattice size, and MQTT delivery
//! from the outbox to a real broker.
//!
//!     cargo bench --bench publish
//!
//! QIF: `output::qif::document` on processed synthetic lattices (the
//! processing itself is not timed). MQTT: a mosquitto on loopback (Debian's
//! `mosquitto`; skipped with a note when absent), an outbox pre-filled with
//! result summaries of the demo's size, the sink started and timed until
//! the outbox is empty. Each delivery is one PUBACK round trip plus an
//! fsynced removal: results go one at a time by design (the order of the
//! outbox is the order on the topic).

mod common;

use common::processed_record;
use freeformd::config::{Config, MqttConfig};
use freeformd::output::record::Summary;
use freeformd::runtime::Shared;
use freeformd::sinks::mqtt::MqttSink;
use freeformd::sinks::{Outbox, Publication};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

fn qif_rows() -> Vec<String> {
    let mut rows = Vec::new();
    for (n, spacing) in [(60usize, 0.5), (300, 0.033), (1000, 0.01)] {
        let cfg = Config::default();
        let (p, verdict, r) = match processed_record(n, spacing, 20, &cfg) {
            Ok(done) => done,
            Err(e) => {
                rows.push(format!("| {n}x{n} | failed: {e} | | |"));
                continue;
            }
        };
        let t0 = Instant::now();
        let doc = freeformd::output::qif::document(&r, &verdict, &p, &cfg.tolerance);
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        rows.push(format!(
            "| {n}x{n} | {} | {:.1} | {:.1} |",
            p.points.len(),
            doc.len() as f64 / 1e6,
            ms
        ));
    }
    rows
}

fn mosquitto() -> Option<PathBuf> {
    ["/usr/sbin/mosquitto", "/usr/bin/mosquitto"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
}

fn mqtt_row(dir: &Path, n: usize) -> String {
    let Some(bin) = mosquitto() else {
        return "| MQTT delivery | skipped: mosquitto not installed | |".into();
    };
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap_or(18_883);
    let user = Command::new("id")
        .arg("-un")
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default();
    let conf = dir.join("mosquitto.conf");
    let _ = std::fs::write(
        &conf,
        format!("user {user}\nlistener {port} 127.0.0.1\nallow_anonymous true\n"),
    );
    let Ok(mut broker) = Command::new(bin)
        .arg("-c")
        .arg(&conf)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
    else {
        return "| MQTT delivery | mosquitto did not start | |".into();
    };
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err()
        && t0.elapsed() < Duration::from_secs(5)
    {
        std::thread::sleep(Duration::from_millis(20));
    }
    let outbox = Outbox::open(&dir.join("outbox")).expect("outbox");
    let filters: Vec<serde_json::Value> = [0.25, 0.8, 2.5]
        .iter()
        .map(|c| {
            serde_json::json!({
                "cutoff_mm": c,
                "evaluated_points": 1914,
                "roughness": { "Sa": 1e-4, "Sq": 1.2e-4, "Sp": 3.9e-4, "Sv": 4.6e-4, "Sz": 8.5e-4, "Ssk": 0.0, "Sku": 3.1 },
                "waviness": { "Sa": 6.7e-4, "Sq": 8.4e-4, "Sp": 2.7e-3, "Sv": 2.8e-3, "Sz": 5.5e-3, "Ssk": 0.09, "Sku": 3.0 },
            })
        })
        .collect();
    let summary: Summary = serde_json::from_value(serde_json::json!({
        "schema": "freeformd.result/2", "key": "0", "instrument": "bench", "grid_id": 0,
        "verdict": { "status": "PASS", "violated": [], "checks": [] },
        "fit": { "rms": 0.00096, "max_abs": 0.0033, "degree": [3, 3], "control_points": [14, 17], "converged": true },
        "filters": filters,
        "files": { "dir": "/r/0" },
        "input_sha256": "27d225bedb183d2d6606ff3b8aa033eb49c43f5511514bc5e61b9568ccf46c89",
    }))
    .expect("summary");
    let bytes = serde_json::to_vec(&summary).map(|v| v.len()).unwrap_or(0);
    for k in 0..n {
        let p = Publication {
            key: k.to_string(),
            grid_id: k as u32,
            result_dir: format!("/r/{k}"),
            summary: summary.clone(),
        };
        outbox.push(k as u64, &p).expect("push");
    }
    let cfg: MqttConfig = toml::from_str(&format!("port = {port}")).expect("config");
    let sink = MqttSink::new(cfg, "bench", outbox.clone(), true);
    let shared = Arc::new(Shared::new(Config::default()));
    let s2 = shared.clone();
    let t0 = Instant::now();
    let thread = std::thread::spawn(move || sink.run(s2));
    while !outbox.is_empty() && t0.elapsed() < Duration::from_secs(120) {
        std::thread::sleep(Duration::from_millis(1));
    }
    let secs = t0.elapsed().as_secs_f64();
    shared.sinks_stop.store(true, Ordering::SeqCst);
    let _ = thread.join();
    let _ = broker.kill();
    let _ = broker.wait();
    format!(
        "| MQTT delivery, {n} queued results of {bytes} B | {:.0} results/s | {:.2} ms each (PUBACK + fsynced removal) |",
        n as f64 / secs,
        secs * 1e3 / n as f64
    )
}

fn main() {
    let dir = std::env::temp_dir().join(format!("freeformd-bench-publish-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    println!("| lattice | points | QIF MB | QIF ms |\n|---|---|---|---|");
    for r in qif_rows() {
        println!("{r}");
    }
    println!("\n| what | throughput | per result |\n|---|---|---|");
    println!("{}", mqtt_row(&dir, 500));
    let _ = std::fs::remove_dir_all(&dir);
}

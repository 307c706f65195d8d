//! Acquisition throughput: the CMML/1 line parser alone, and points/s
//! sustained by the real daemon from the simulated CMM over a pty (acks on,
//! journal synced before every ack) and over Modbus TCP on loopback.
//!
//!     cargo bench --bench acquisition

use cmm_sim::modbus::{ModbusOptions, ModbusSim};
use cmm_sim::serial::{SerialOptions, SerialSim};
use freeformd::protocol::cmml::{parse_line, Chunk, LineSplitter, Message};
use freeformd::sim::{generate, ScanSpec, Surface};
use std::process::Command;
use std::time::{Duration, Instant};

fn parser() {
    let lines: Vec<String> = (0..1_000_000u32)
        .map(|k| {
            Message::Point {
                seq: k + 1,
                grid_id: 7,
                i: k / 1000,
                j: k % 1000,
                xyz: [
                    k as f64 * 0.0137,
                    -(k as f64) * 0.0021,
                    40.0 + (k % 97) as f64 * 1e-4,
                ],
                probe_dir: None,
            }
            .encode()
        })
        .collect();
    let stream: Vec<u8> = lines.concat().into_bytes();
    let t0 = Instant::now();
    let mut ok = 0usize;
    for l in &lines {
        if parse_line(l.as_bytes()).is_ok() {
            ok += 1;
        }
    }
    let parse = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let mut s = LineSplitter::new();
    let mut ok2 = 0usize;
    for chunk in stream.chunks(4096) {
        s.feed(chunk, |c| {
            if let Chunk::Line(l) = c {
                if parse_line(l).is_ok() {
                    ok2 += 1;
                }
            }
        });
    }
    let split = t0.elapsed().as_secs_f64();
    assert_eq!((ok, ok2), (1_000_000, 1_000_000));
    println!(
        "| line parser (parse_line) | 1 000 000 lines | {:.2} M lines/s |",
        1.0 / parse
    );
    println!(
        "| splitter + parser, 4 KiB chunks | {} MB | {:.2} M lines/s |",
        stream.len() / 1_000_000,
        1.0 / split
    );
}

fn daemon_run(instrument: &str, dir: &std::path::Path) -> serde_json::Value {
    let cfg = dir.join("bench.toml");
    std::fs::write(
        &cfg,
        format!(
            "[instrument]\nname = \"bench\"\n{instrument}\n[fit]\ncontrol_points = [10, 10]\n[filter]\ncutoffs_mm = [2.5]\n[output]\ndir = \"{}\"\n[state]\ndir = \"{}\"\n",
            dir.join("results").display(),
            dir.join("state").display()
        ),
    )
    .expect("config");
    let o = Command::new(env!("CARGO_BIN_EXE_freeformd"))
        .args([
            "run",
            "--config",
            cfg.to_str().unwrap_or_default(),
            "--scans",
            "1",
        ])
        .env("RUST_LOG", "warn")
        .output()
        .expect("run daemon");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let grid = dir.join("results/bench/1/grid.json");
    serde_json::from_str(&std::fs::read_to_string(grid).expect("grid.json")).expect("json")
}

fn rate(meta: &serde_json::Value) -> (u64, f64) {
    let n = meta["points"].as_u64().unwrap_or(0);
    let ms = meta["ended_ms"].as_u64().unwrap_or(0) - meta["started_ms"].as_u64().unwrap_or(0);
    (n, n as f64 / (ms as f64 / 1e3))
}

fn transports() {
    let mut spec = ScanSpec::for_surface(Surface::Plane);
    spec.nu = 200;
    spec.nv = 200;
    let scan = generate(&spec).scan;
    // Serial over a pty, acks on.
    let dir = std::env::temp_dir().join(format!("freeformd-bench-acq-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let sim = SerialSim::start(
        vec![scan.clone()],
        SerialOptions {
            acks: true,
            linger: true,
            idle: Duration::from_millis(100),
            ..SerialOptions::default()
        },
    )
    .expect("sim");
    let meta = daemon_run(
        &format!(
            "transport = \"serial\"\npath = \"{}\"\nack = \"cumulative\"",
            sim.path().display()
        ),
        &dir,
    );
    let (n, r) = rate(&meta);
    println!(
        "| serial CMML/1 over a pty, acks after journal sync | {n} points | {r:.0} points/s |"
    );
    drop(sim);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let sim = ModbusSim::start_tcp(
        vec![scan],
        ModbusOptions::default(),
        "127.0.0.1:0".parse().expect("addr"),
    )
    .expect("sim");
    let addr = sim.addr.map(|a| a.to_string()).unwrap_or_default();
    let meta = daemon_run(
        &format!("transport = \"modbus-tcp\"\naddress = \"{addr}\"\npoll_interval_ms = 1"),
        &dir,
    );
    let (n, r) = rate(&meta);
    println!("| Modbus TCP on loopback, 7-point windows, ack after sync | {n} points | {r:.0} points/s |");
    sim.stop();
    let _ = std::fs::remove_dir_all(&dir);
}

fn main() {
    println!("| what | size | throughput |");
    println!("|---|---|---|");
    parser();
    transports();
}

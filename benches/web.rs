//! The result history and the web page with 10 000 results.
//!
//!     cargo bench --bench web
//!
//! Writes 10 000 result directories (a real processed result, copied with
//! new grid ids and end times), indexes them (`History::catch_up`, what the
//! daemon does at start and `freeformd reindex` does), serves them with
//! `http::start` on loopback and times over real sockets: the page load
//! (the HTML, the script, the style sheet and the three API calls the page
//! makes at once: status, the last 20 results, the trends over 100 parts)
//! and `/api/results?last=1000`. Median and worst of 20 runs each.

mod common;

use common::processed_record;
use freeformd::config::{Config, HttpConfig};
use freeformd::history::History;
use freeformd::output::record::{Counters, GridInfo};
use freeformd::runtime::Shared;
use freeformd::util::time::iso8601;
use freeformd::verdict::{ArealLimits, FilterLimits, Tolerance};
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

const RESULTS: usize = 10_000;

fn config() -> Config {
    let mut cfg = Config::default();
    cfg.instrument.name = "bench".into();
    cfg.tolerance = Tolerance {
        filters: vec![FilterLimits {
            cutoff_mm: 0.8,
            roughness: ArealLimits {
                Sq_max_mm: Some(0.01),
                ..ArealLimits::default()
            },
            waviness: ArealLimits::default(),
        }],
        ..Tolerance::default()
    };
    cfg
}

/// 10 000 result directories below `dir`, from one processed result.
fn write_results(dir: &Path, cfg: &Config) {
    let (_, _, mut r) =
        processed_record(60, 0.5, 10, cfg).expect("the synthetic lattice processes");
    let t0 = 1_797_000_000_000u64;
    for k in 0..RESULTS {
        let g = k as u32 + 1;
        r.grid = Some(GridInfo {
            instrument: "bench".into(),
            grid_id: g,
            device_id: "CMM01".into(),
            started: iso8601(t0 + k as u64 * 60_000),
            ended: iso8601(t0 + k as u64 * 60_000 + 30_000),
            coverage: 1.0,
            complete: true,
            reason: None,
            counters: Counters::default(),
            source_file: None,
        });
        // A little spread, so the trends have a σ.
        if let Some(rough) = r.filters[1].roughness.as_mut() {
            rough.Sq *= 1.0 + 0.01 * ((k % 17) as f64 - 8.0) / 8.0;
        }
        let d = dir.join(g.to_string());
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("result.json"), serde_json::to_vec(&r).unwrap()).unwrap();
    }
}

/// GET over a fresh connection; the body's length.
fn get(port: u16, path: &str) -> usize {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).unwrap();
    assert!(raw.starts_with(b"HTTP/1.1 200"), "{path}");
    raw.len()
}

/// Median and worst of `n` runs of `f`, in ms, and what one run read.
fn time(n: usize, mut f: impl FnMut() -> usize) -> (f64, f64, usize) {
    let mut ms = Vec::new();
    let mut bytes = 0;
    for _ in 0..n {
        let t = Instant::now();
        bytes = f();
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(f64::total_cmp);
    (ms[n / 2], ms[n - 1], bytes)
}

fn main() {
    let root = std::env::temp_dir().join(format!("freeformd-bench-web-{}", std::process::id()));
    let results = root.join("results").join("bench");
    let state = root.join("state").join("bench");
    std::fs::create_dir_all(&results).unwrap();
    std::fs::create_dir_all(&state).unwrap();
    let cfg = config();
    let t = Instant::now();
    write_results(&results, &cfg);
    let write_s = t.elapsed().as_secs_f64();

    let db = freeformd::history::path(&state);
    let t = Instant::now();
    let mut h = History::open(&db).unwrap();
    let done = h.catch_up(&results).unwrap();
    let index_s = t.elapsed().as_secs_f64();
    assert_eq!(done.added, RESULTS);
    let db_mb = std::fs::metadata(&db).map(|m| m.len()).unwrap_or(0) as f64 / 1e6;
    let t = Instant::now();
    assert_eq!(h.catch_up(&results).unwrap().added, 0);
    let recheck_ms = t.elapsed().as_secs_f64() * 1e3;

    let shared = Arc::new(Shared::new(cfg));
    let http = HttpConfig {
        listen: "127.0.0.1:0".into(),
        ..HttpConfig::default()
    };
    let addr = freeformd::http::start(&http, shared.clone(), &db, results.clone()).unwrap();
    let port = addr.port();
    std::thread::sleep(Duration::from_millis(100));
    let page = time(20, || {
        ["/", "/app.js", "/style.css"]
            .iter()
            .map(|p| get(port, p))
            .sum::<usize>()
            + std::thread::scope(|s| {
                let calls = [
                    "/api/status",
                    "/api/results?last=20",
                    "/api/trends?last=100",
                ]
                .map(|p| s.spawn(move || get(port, p)));
                calls.into_iter().map(|c| c.join().unwrap()).sum::<usize>()
            })
    });
    let last1000 = time(20, || get(port, "/api/results?last=1000"));
    let trends = time(20, || get(port, "/api/trends?last=1000"));

    println!("{RESULTS} results written in {write_s:.1} s; indexed in {index_s:.1} s ({db_mb:.1} MB); catch-up with nothing new {recheck_ms:.0} ms\n");
    println!("| request | median ms | worst ms | bytes |\n|---|---|---|---|");
    for (what, (med, worst, bytes)) in [
        (
            "page load (HTML, JS, CSS, status, last 20, trends over 100)",
            page,
        ),
        ("`/api/results?last=1000`", last1000),
        ("`/api/trends?last=1000`", trends),
    ] {
        println!("| {what} | {med:.1} | {worst:.1} | {bytes} |");
    }
    shared
        .sinks_stop
        .store(true, std::sync::atomic::Ordering::SeqCst);
    let _ = std::fs::remove_dir_all(&root);
}

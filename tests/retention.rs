//! `[retention]` and the disk-use warning, through `freeformd run` on the
//! simulated instrument with the result directories on a small tmpfs:
//! max_bytes deletes the oldest results first and keeps those still queued
//! for a sink (an MQTT broker that is down) and the newest; keep_days goes
//! by the records' modification times (set in the past, not waited for);
//! the history keeps what retention deleted; a file system over 90 % full
//! is warned about in the log, `/api/status`, status.json and `freeformd
//! status`, with the share `df` reports. Mounting a tmpfs needs root (CI runs as root);
//! elsewhere the tests say "skipped".

mod common;
use common::*;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, SystemTime};

const LIMIT: Duration = Duration::from_secs(120);

/// The simulated instrument playing small grids quickly; `extra` is added.
fn config(env: &Env, extra: &str) -> PathBuf {
    env.config(
        "transport = \"simulated\"",
        &format!(
            "[simulated]\nlattice = [20, 15]\nrate = 100000\nidle_ms = 50\n\
             [fit]\ncontrol_points = [8, 8]\n[filter]\ncutoffs_mm = [0.8]\n{extra}\n"
        ),
    )
}

fn results_dir(env: &Env) -> PathBuf {
    env.dir.join("results/cmm-t")
}

fn record_of(dir: &Path) -> PathBuf {
    let r = dir.join("result.json");
    if r.exists() {
        r
    } else {
        dir.join("failure.json")
    }
}

/// The result directories' names, oldest record first.
fn keys(env: &Env) -> Vec<String> {
    let mut v: Vec<(SystemTime, String)> = std::fs::read_dir(results_dir(env))
        .unwrap()
        .flatten()
        .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
        .map(|e| {
            let t = record_of(&e.path()).metadata().unwrap().modified().unwrap();
            (t, e.file_name().to_string_lossy().into_owned())
        })
        .collect();
    v.sort();
    v.into_iter().map(|(_, k)| k).collect()
}

/// Sets the record of result `key` to `ago` before now.
fn age(env: &Env, key: &str, ago: Duration) {
    set_mtime(&record_of(&results_dir(env).join(key)), ago);
}

fn set_mtime(path: &Path, ago: Duration) {
    std::fs::File::options()
        .write(true)
        .open(path)
        .or_else(|_| std::fs::File::open(path))
        .unwrap()
        .set_modified(SystemTime::now() - ago)
        .unwrap();
}

/// The bytes of the files in a result directory.
fn bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.metadata().unwrap().len())
        .sum()
}

/// The log lines that contain `needle`, in order.
fn lines(log: &str, needle: &str) -> Vec<String> {
    log.lines()
        .filter(|l| l.contains(needle))
        .map(String::from)
        .collect()
}

fn history_text(cfg: &Path) -> String {
    let o = Command::new(bin())
        .args(["history", "--last", "50", "--config", cfg.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

const HOUR: Duration = Duration::from_secs(3600);
const DAY: Duration = Duration::from_secs(86_400);

#[test]
fn max_bytes_deletes_the_oldest_results_and_keeps_queued_ones_and_the_newest() {
    let env = Env::new("ret-size");
    let Some(_fs) = Tmpfs::mount(&env.dir.join("results"), "64m") else {
        eprintln!("skipped: mounting a tmpfs needs root");
        return;
    };
    env.run(&config(&env, ""), 3, LIMIT);
    let old = keys(&env);
    assert_eq!(old.len(), 3, "{old:?}");
    for (k, h) in old.iter().zip([3, 2, 1]) {
        age(&env, k, HOUR * h);
    }
    let size = bytes(&results_dir(&env).join(&old[0]));
    // Room for one and a half results; the broker is down, so what this
    // run produces stays queued in the MQTT outbox.
    let max = size * 3 / 2;
    let cfg = config(
        &env,
        &format!(
            "[mqtt]\nhost = \"127.0.0.1\"\nport = {}\n[retention]\nmax_bytes = {max}\n",
            free_port()
        ),
    );
    env.run(&cfg, 2, LIMIT);
    let log = env.log();
    let sweeps = lines(&log, "retention sweep");
    // At start: the two oldest go, the third stays as the newest.
    assert!(
        sweeps[0].contains("deleted=2")
            && sweeps[0].contains("2 over max_bytes")
            && sweeps[0].contains(&format!("oldest_kept={} (", old[2])),
        "{sweeps:#?}"
    );
    // After the first new result the third is no longer the newest.
    assert!(sweeps[1].contains("deleted=1"), "{sweeps:#?}");
    let now = keys(&env);
    assert_eq!(now.len(), 2, "{now:?}\n{log}");
    assert!(old.iter().all(|k| !now.contains(k)), "{old:?} {now:?}");
    // Both new results are over the limit together and both stay: one is
    // queued, the other the newest.
    let kept: u64 = now.iter().map(|k| bytes(&results_dir(&env).join(k))).sum();
    assert!(kept > max, "{kept} <= {max}");
    let over = lines(&log, "over [retention] max_bytes");
    assert_eq!(over.len(), 1, "{log}");
    assert!(over[0].contains("held_queued=1"), "{over:?}");
    let outbox = env.dir.join("state/cmm-t/outbox/mqtt");
    let queued = files_ending(&outbox, ".json");
    assert_eq!(queued.len(), 2, "{queued:?}");
    for k in &now {
        assert!(
            queued
                .iter()
                .any(|q| q.to_string_lossy().ends_with(&format!("-{k}.json"))),
            "{k} not queued: {queued:?}"
        );
    }
    // The history keeps what retention deleted (catch-up does not drop it).
    let h = history_text(&cfg);
    assert!(h.contains("5 of 5 results"), "{h}");
    for k in old.iter().chain(&now) {
        assert!(
            h.lines().any(|l| l.starts_with(&format!("{k} "))),
            "{k}: {h}"
        );
    }
    // Nothing half-deleted is left, and no grid is left in the state.
    let hidden: Vec<_> = std::fs::read_dir(results_dir(&env))
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
        .collect();
    assert!(hidden.is_empty(), "{hidden:?}");
    assert!(files_ending(&env.dir.join("state/cmm-t"), ".journal").is_empty());
    assert!(files_ending(&env.dir.join("state/cmm-t/pending"), "").is_empty());
}

#[test]
fn keep_days_deletes_results_and_set_aside_files_older_than_that_but_never_the_newest() {
    let env = Env::new("ret-days");
    let Some(_fs) = Tmpfs::mount(&env.dir.join("results"), "64m") else {
        eprintln!("skipped: mounting a tmpfs needs root");
        return;
    };
    env.run(&config(&env, ""), 3, LIMIT);
    let old = keys(&env);
    for (k, d) in old.iter().zip([10, 9, 8]) {
        age(&env, k, DAY * d);
    }
    // What the daemon set aside for people, ten days ago and just now.
    let state = env.dir.join("state/cmm-t");
    let corrupt = state.join("grid-41.corrupt");
    let bad = state.join("pending-bad/0000000001-grid-42");
    let fresh = state.join("grid-43.corrupt");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::write(bad.join("reason.txt"), b"damaged\n").unwrap();
    std::fs::write(&corrupt, b"x").unwrap();
    std::fs::write(&fresh, b"x").unwrap();
    set_mtime(&corrupt, DAY * 10);
    set_mtime(&bad, DAY * 10);

    let cfg = config(&env, "[retention]\nkeep_days = 7\n");
    env.run(&cfg, 1, LIMIT);
    let log = env.log();
    let sweeps = lines(&log, "retention sweep");
    assert!(
        sweeps[0].contains("deleted=2")
            && sweeps[0].contains("2 older than keep_days")
            && sweeps[0].contains("set_aside_deleted=2")
            && sweeps[0].contains(&format!("oldest_kept={} (", old[2])),
        "{sweeps:#?}"
    );
    assert!(sweeps[1].contains("deleted=1"), "{sweeps:#?}");
    let now = keys(&env);
    assert_eq!(now.len(), 1, "{now:?}");
    assert!(!old.contains(&now[0]));
    assert!(!corrupt.exists() && !bad.exists() && fresh.exists());
}

#[test]
fn results_the_history_has_not_indexed_are_never_deleted() {
    let env = Env::new("ret-unindexed");
    let Some(_fs) = Tmpfs::mount(&env.dir.join("results"), "64m") else {
        eprintln!("skipped: mounting a tmpfs needs root");
        return;
    };
    env.run(&config(&env, ""), 3, LIMIT);
    let old = keys(&env);
    // A history that cannot be opened: the daemon writes results without
    // it, so none is known to be indexed.
    let db = env.dir.join("state/cmm-t/history.sqlite");
    for side in ["", "-wal", "-shm"] {
        let _ = std::fs::remove_file(format!("{}{side}", db.display()));
    }
    std::fs::create_dir_all(&db).unwrap();
    let cfg = config(&env, "[retention]\nmax_bytes = 1\nkeep_days = 0.0001\n");
    env.run(&cfg, 1, LIMIT);
    let log = env.log();
    assert!(
        log.contains("results are written without the history"),
        "{log}"
    );
    let now = keys(&env);
    assert_eq!(now.len(), 4, "{now:?}\n{log}");
    assert!(old.iter().all(|k| now.contains(k)), "{old:?} {now:?}");
    // Warned once, at the start sweep: two held as unindexed, the third
    // as the newest.
    let over = lines(&log, "over [retention] max_bytes");
    assert_eq!(over.len(), 1, "{log}");
    assert!(over[0].contains("held_unindexed=2"), "{over:?}");
}

/// `df`'s Use% of the file system holding `dir`.
fn df_pct(dir: &Path) -> f64 {
    let o = Command::new("df")
        .args(["--output=pcent"])
        .arg(dir)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    let pct = text.lines().nth(1).unwrap().trim().trim_end_matches('%');
    pct.parse().unwrap()
}

/// `df`'s size and available bytes of the file system holding `dir`.
fn df_bytes(dir: &Path) -> (u64, u64) {
    let o = Command::new("df")
        .args(["-B1", "--output=size,avail"])
        .arg(dir)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    let v: Vec<u64> = text
        .lines()
        .nth(1)
        .unwrap()
        .split_whitespace()
        .map(|n| n.parse().unwrap())
        .collect();
    (v[0], v[1])
}

#[test]
fn an_output_file_system_over_90_percent_full_is_warned_about_in_the_log_status_and_api() {
    let env = Env::new("ret-full");
    let results = env.dir.join("results");
    let Some(_fs) = Tmpfs::mount(&results, "32m") else {
        eprintln!("skipped: mounting a tmpfs needs root");
        return;
    };
    // 94 % full before the daemon starts; a small result still fits.
    let (size, avail) = df_bytes(&results);
    let filler = size * 94 / 100 - (size - avail);
    std::fs::write(results.join("filler"), vec![7u8; filler as usize]).unwrap();
    let port = free_port();
    // One scan from the instrument and two asked for: the daemon stays up
    // after its result until it is stopped.
    let cfg = env.config(
        "transport = \"simulated\"",
        &format!(
            "[simulated]\nlattice = [20, 15]\nrate = 100000\nidle_ms = 50\nscans = 1\n\
             [fit]\ncontrol_points = [8, 8]\n[filter]\ncutoffs_mm = [0.8]\n\
             [http]\nlisten = \"127.0.0.1:{port}\"\n"
        ),
    );
    let mut d = env.spawn(&cfg, 2);
    env.wait_until(LIMIT, "no result", || {
        env.grid_dir(1).join("result.json").exists()
    });
    env.wait_until(LIMIT, "no disk warning", || {
        env.log()
            .contains("the output file system is over 90 % full")
    });
    env.wait_until(LIMIT, "no web page", || {
        env.log().contains("web page served")
    });
    let df = df_pct(&results);
    assert!(df > 90.0, "df says {df} %");
    let api = get_json(port, "/api/status");
    assert_schema("http-status", &api);
    // The output's warning; the state directory is on the machine's own
    // disk, which may be over 90 % too (a build machine often is): it is
    // not this test's to count.
    let warnings = api["disk_warnings"].as_array().cloned().unwrap_or_default();
    let output: Vec<&Value> = warnings.iter().filter(|w| w["role"] == "output").collect();
    assert_eq!(output.len(), 1, "{api}");
    // The share df reports (df rounds up to a whole percent).
    let pct = output[0]["used_pct"].as_f64().unwrap();
    assert!(
        pct > 90.0 && df - pct >= 0.0 && df - pct < 1.05,
        "{pct} vs df {df}"
    );
    env.stop(&mut d);
    let log = env.log();
    let warned = lines(&log, "the output file system is over 90 % full");
    assert_eq!(warned.len(), 1, "once per episode\n{log}");
    assert!(warned[0].contains("cmm-t"), "{warned:?}");
    // status.json (the file `freeformd status` reads) carries it too.
    let st: Value =
        serde_json::from_slice(&std::fs::read(env.dir.join("state/cmm-t/status.json")).unwrap())
            .unwrap();
    assert_schema("status-file", &st);
    assert_eq!(st["disk_warnings"], api["disk_warnings"], "{st}");
    let o = Command::new(bin())
        .args(["status", "--config", cfg.to_str().unwrap()])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("disk:     the output file system of") && text.contains("% full"),
        "{text}"
    );
    // The state directory is on the ordinary disk: no warning for it
    // unless that disk is itself nearly full.
    if df_pct(&env.dir) < 90.0 {
        assert!(lines(&log, "the state file system").is_empty(), "{log}");
    }
}

/// GET `path` from 127.0.0.1:`port` (HTTP/1.1, `Connection: close`): the body.
fn get_json(port: u16, path: &str) -> Value {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut reply = Vec::new();
    s.read_to_end(&mut reply).unwrap();
    let text = String::from_utf8_lossy(&reply);
    let (head, body) = text.split_once("\r\n\r\n").unwrap();
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    serde_json::from_str(body).unwrap()
}

#[test]
fn a_result_dated_in_the_future_does_not_cost_the_newest_real_results() {
    let env = Env::new("ret-future");
    let Some(_fs) = Tmpfs::mount(&env.dir.join("results"), "64m") else {
        eprintln!("skipped: mounting a tmpfs needs root");
        return;
    };
    env.run(&config(&env, ""), 4, LIMIT);
    let old = keys(&env);
    assert_eq!(old.len(), 4, "{old:?}");
    // The oldest result's record says it was written a year from now.
    let forged = &old[0];
    std::fs::File::options()
        .write(true)
        .open(record_of(&results_dir(&env).join(forged)))
        .unwrap()
        .set_modified(SystemTime::now() + DAY * 365)
        .unwrap();
    let size = bytes(&results_dir(&env).join(&old[1]));
    let max = size * 5 / 2;
    let cfg = config(&env, &format!("[retention]\nmax_bytes = {max}\n"));
    env.run(&cfg, 1, LIMIT);
    let log = env.log();
    let now = keys(&env);
    assert!(
        !now.contains(forged),
        "the future-dated one stayed: {now:?}\n{log}"
    );
    assert!(
        now.contains(&old[3]),
        "the newest real result went: {now:?}\n{log}"
    );
    assert_eq!(now.len(), 2, "{now:?}");
    assert_eq!(lines(&log, "dated in the future").len(), 1, "{log}");
}

//! Hostile input and faults (issue 16): every input path ends in a result, a
//! `failure.json` with the reason, or a counted and logged rejection.
//!
//! `freeformd run` against the simulated CMM over real pty pairs and
//! loopback TCP, with journals and pending-queue entries damaged on disk,
//! and with the state file system full or unwritable (a small tmpfs and
//! `chattr +i` when run as root, `chmod` otherwise; a test that cannot make
//! its fault happen here says so and passes without checking).

use cmm_sim::modbus::{ModbusDeviceFaults, ModbusFaults, ModbusOptions, ModbusSim};
use cmm_sim::serial::{Hold, SerialDeviceFaults, SerialOptions, SerialSim};
use freeformd::daemon::accumulator::GridMeta;
use freeformd::daemon::journal::JournalWriter;
use freeformd::output::record::Counters;
use freeformd::scan::Scan;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

mod common;
use common::*;

fn serial_sim(scans: Vec<Scan>, opts: SerialOptions) -> SerialSim {
    SerialSim::start(
        scans,
        SerialOptions {
            idle: Duration::from_millis(300),
            linger: true,
            ..opts
        },
    )
    .unwrap()
}

fn modbus_tcp(scans: Vec<Scan>, opts: ModbusOptions) -> (ModbusSim, String) {
    let sim = ModbusSim::start_tcp(scans, opts, "127.0.0.1:0".parse().unwrap()).unwrap();
    let instrument = format!(
        "transport = \"modbus-tcp\"\naddress = \"{}\"\ntimeout_ms = 200\npoll_interval_ms = 5",
        sim.addr.unwrap()
    );
    (sim, instrument)
}

/// A serial instrument on a pty pair whose device side says nothing (for
/// tests about what is already on disk). Keep the pair alive.
fn silent_serial() -> (serialport::TTYPort, serialport::TTYPort, String) {
    let (master, slave) = serialport::TTYPort::pair().unwrap();
    let path = serialport::SerialPort::name(&slave).unwrap();
    let instrument = format!("transport = \"serial\"\npath = \"{path}\"");
    (master, slave, instrument)
}

fn lines_with(log: &str, needle: &str) -> usize {
    log.lines().filter(|l| l.contains(needle)).count()
}

// ---------------------------------------------------------------- item 1

/// Acks off: a single CRC-valid frame with a wild SEQ is a rejected frame
/// (counted, logged) and the stream goes on; a device that starts its
/// numbering again without a HELLO is followed (a new numbering), not
/// taken for a resend of everything before it.
#[test]
fn without_acks_a_wild_seq_is_rejected_and_a_renumbering_is_followed() {
    let env = Env::new("h-wild-noack");
    let scans = vec![small(12, 10, 31), small(12, 10, 32)];
    let sim = serial_sim(
        scans.clone(),
        SerialOptions {
            acks: false,
            device_faults: SerialDeviceFaults {
                wild_seq: Some((30, 4_000_000_000)),
                // Grid 2's points are 120..240: numbering restarts at 1.
                renumber: Some((160, 1)),
            },
            ..SerialOptions::default()
        },
    );
    let cfg = env.config(
        &serial_instrument(&sim, false),
        &format!("{FAST}\n[scan]\nstall_timeout_s = 3\n"),
    );
    env.run(&cfg, 2, Duration::from_secs(40));
    env.assert_matches_process(1, &cfg, &scans[0]);
    env.assert_matches_process(2, &cfg, &scans[1]);
    let (r1, r2) = (env.result(1), env.result(2));
    assert_eq!(r1["complete"], true);
    assert_eq!(r1["counters"]["rejected_lines"], 1, "{}", r1["counters"]);
    assert_eq!(r1["counters"]["gaps"], 0);
    assert_eq!(r2["complete"], true);
    assert_eq!(r2["counters"]["gaps"], 0, "{}", r2["counters"]);
    assert_eq!(r2["counters"]["rejected_lines"], 0, "{}", r2["counters"]);
    let log = env.log();
    assert!(
        log.contains("4000000000") && log.contains("rejected"),
        "{log}"
    );
    assert!(log.contains("renumbered"), "{log}");
    sim.stop().unwrap();
}

/// Acks on: go-back-N, but a wild frame is rejected and counted (no
/// resend can fill it) and a forward renumbering is followed instead of
/// being counted as three billion lost messages.
#[test]
fn with_acks_a_wild_seq_is_rejected_and_a_renumbering_is_followed() {
    let env = Env::new("h-wild-ack");
    let scan = small(12, 10, 33);
    let sim = serial_sim(
        vec![scan.clone()],
        SerialOptions {
            acks: true,
            device_faults: SerialDeviceFaults {
                wild_seq: Some((30, 4_000_000_000)),
                renumber: Some((80, 3_000_000_000)),
            },
            ..SerialOptions::default()
        },
    );
    let cfg = env.config(
        &serial_instrument(&sim, true),
        &format!("{FAST}\n[scan]\nstall_timeout_s = 5\n"),
    );
    env.run(&cfg, 1, Duration::from_secs(40));
    env.assert_matches_process(1, &cfg, &scan);
    let r = env.result(1);
    assert_eq!(r["complete"], true);
    assert_eq!(r["counters"]["gaps"], 0, "{}", r["counters"]);
    assert_eq!(r["counters"]["rejected_lines"], 1, "{}", r["counters"]);
    assert!(env.log().contains("renumbered"), "{}", env.log());
    sim.stop().unwrap();
}

// ---------------------------------------------------------------- item 2

/// A NaN or an infinity from a Modbus device is rejected where it arrives,
/// counted and logged; the grid goes on with that node empty.
#[test]
fn a_non_finite_modbus_coordinate_is_rejected_counted_and_the_grid_goes_on() {
    let env = Env::new("h-nan-modbus");
    let scans = vec![small(10, 10, 34), small(10, 10, 35)];
    let opts = ModbusOptions {
        idle: Duration::from_millis(200),
        device_faults: ModbusDeviceFaults {
            // The 50th point of each grid (raster order: node (4, 9)).
            non_finite: vec![(50, f64::NAN), (150, f64::INFINITY)],
            ..ModbusDeviceFaults::default()
        },
        ..ModbusOptions::default()
    };
    let (sim, instrument) = modbus_tcp(scans.clone(), opts);
    let cfg = env.config(
        &instrument,
        &format!("{FAST}\n[scan]\nmin_coverage = 0.9\n"),
    );
    env.run(&cfg, 2, Duration::from_secs(60));
    for (g, scan) in [(1, &scans[0]), (2, &scans[1])] {
        let mut expected = scan.clone();
        expected.nodes[4 * 10 + 9] = None;
        env.assert_matches_process(g, &cfg, &expected);
        let r = env.result(g);
        assert_eq!(r["counters"]["rejected_lines"], 1, "grid {g}");
        assert_eq!(r["points"], 99, "grid {g}");
        assert_eq!(r["complete"], false, "grid {g}");
        assert!(
            r["reason"].as_str().unwrap_or("").contains("rejected"),
            "grid {g}: {}",
            r["reason"]
        );
    }
    assert_eq!(lines_with(&env.log(), "non-finite"), 2, "{}", env.log());
    sim.stop();
}

/// A plain point list line with three numbers one of which is NaN is a
/// point that cannot be used: its node stays empty (the rest stay on their
/// nodes) and the line is counted and logged.
#[test]
fn a_non_finite_xyz_point_leaves_its_node_empty_and_is_counted() {
    use std::io::Write;
    let env = Env::new("h-nan-xyz");
    let (nu, nv) = (6usize, 5usize);
    let scan = small(nu, nv, 36);
    let (mut master, slave) = serialport::TTYPort::pair().unwrap();
    let path = serialport::SerialPort::name(&slave).unwrap();
    let cfg = env.config(
        &format!(
            "transport = \"serial\"\npath = \"{path}\"\nprotocol = \"xyz\"\nlattice = [{nu}, {nv}]\nidle_gap_ms = 2000"
        ),
        "[fit]\ncontrol_points = [5, 5]\n\n[scan]\nmin_coverage = 0.9\n",
    );
    let mut d = env.spawn(&cfg, 1);
    env.wait_until(Duration::from_secs(20), "the port was never opened", || {
        env.log().contains("serial port open")
    });
    let mut text = String::new();
    for k in 0..nu * nv {
        let (i, j) = freeformd::protocol::cmml::ScanOrder::Raster.node(k, nv);
        let p = scan.get(i, j).unwrap();
        if k == 12 {
            text.push_str(&format!("{} {} nan\n", p[0], p[1]));
        } else {
            text.push_str(&format!("{} {} {}\n", p[0], p[1], p[2]));
        }
    }
    master.write_all(text.as_bytes()).unwrap();
    env.exits_cleanly(&mut d, Duration::from_secs(30));
    let mut expected = scan.clone();
    expected.nodes[12] = None;
    env.assert_matches_process(1, &cfg, &expected);
    let r = env.result(1);
    assert_eq!(r["counters"]["rejected_lines"], 1);
    assert!(env.log().contains("non-finite"), "{}", env.log());
    drop(slave);
}

// ---------------------------------------------------------------- item 3

// The header (device id "CMM01") and the PART record (no serial).
const JOURNAL_HEADER: usize = 4 + 1 + 20 + 5 + 4 + (4 + 1 + 1 + 4);
const JOURNAL_POINT: usize = 4 + 1 + 40 + 4;

/// Writes the journal of grid `grid_id` holding every point of `scan`,
/// closed by END.
fn write_journal(path: &Path, grid_id: u32, scan: &Scan, started_ms: u64) {
    let mut w = JournalWriter::create(
        path,
        grid_id,
        scan.nu as u32,
        scan.nv as u32,
        "CMM01",
        started_ms,
        &freeformd::protocol::part::PartId::device(),
    )
    .unwrap();
    let mut token = (1u64 << 32) | 2;
    for (i, j, p) in scan.iter_measured() {
        token += 1;
        w.point(token, i as u32, j as u32, p);
    }
    w.mark(token, &Counters::default(), 0);
    w.end(scan.measured() as u32);
    w.sync().unwrap();
}

/// A damaged record in the middle of a journal loses that record only: the
/// valid prefix and the intact records after it are kept and the grid gets
/// its result, whose reason names the damage. A journal whose header is
/// unreadable is set aside, and its grid (named by the file) gets a
/// failure.json saying why.
#[test]
fn a_corrupt_journal_record_loses_only_that_record_and_the_grid_ends_with_a_reason() {
    let env = Env::new("h-journal");
    let (_m, _s, instrument) = silent_serial();
    let cfg = env.config(
        &instrument,
        &format!("{FAST}\n[scan]\nmin_coverage = 0.9\n"),
    );
    let state = env.dir.join("state/cmm-t");
    std::fs::create_dir_all(&state).unwrap();
    let scan = small(10, 10, 37);
    let now = freeformd::util::time::now_ms();
    // Grid 7: point 40's coordinates damaged.
    let j7 = state.join("grid-7.journal");
    write_journal(&j7, 7, &scan, now - 2000);
    let mut b = std::fs::read(&j7).unwrap();
    b[JOURNAL_HEADER + 40 * JOURNAL_POINT + 4 + 1 + 20] ^= 0x5A;
    std::fs::write(&j7, &b).unwrap();
    // Grid 8: the header damaged.
    let j8 = state.join("grid-8.journal");
    write_journal(&j8, 8, &small(10, 10, 38), now - 1000);
    let mut b = std::fs::read(&j8).unwrap();
    b[10] ^= 0x5A;
    std::fs::write(&j8, &b).unwrap();

    let mut d = env.spawn(&cfg, 99);
    env.wait_until(
        Duration::from_secs(30),
        "grid 7 got no result and grid 8 no failure record",
        || {
            env.grid_dir(7).join("result.json").exists()
                && env.grid_dir(8).join("failure.json").exists()
        },
    );
    env.stop(&mut d);
    let mut expected = scan.clone();
    let (i, j, _) = scan.iter_measured().nth(40).unwrap();
    expected.nodes[i * 10 + j] = None;
    env.assert_matches_process(7, &cfg, &expected);
    let r = env.result(7);
    assert_eq!(r["points"], 99);
    assert_eq!(r["complete"], false);
    let why = r["reason"].as_str().unwrap_or("");
    assert!(why.contains("journal") && why.contains("checksum"), "{why}");
    let f = env.failure(8);
    let why = f["failure"].as_str().unwrap();
    assert!(why.contains("journal") && why.contains("header"), "{why}");
    assert!(state.join("grid-8.corrupt").exists());
    assert!(!j7.exists() && !j8.exists());
}

/// A CMML/1 device written in the test on the master side of a pty: it
/// holds grid 7 of `scan` (GRID at SEQ 2, point k at SEQ 3 + k, END after)
/// from SEQ `holds_from` on, sends nothing until asked, and answers each
/// `$NAK,n` with everything it holds from n. Returns the NAKs it got.
fn resending_device(
    master: serialport::TTYPort,
    scan: Scan,
    holds_from: u32,
) -> Arc<std::sync::Mutex<Vec<u32>>> {
    use freeformd::protocol::cmml::{parse_host_line, HostMessage, Message};
    use std::io::{Read, Write};
    let naks = Arc::new(std::sync::Mutex::new(Vec::new()));
    let got = naks.clone();
    std::thread::spawn(move || {
        let mut port = master;
        let mut frames: Vec<(u32, String)> = scan
            .iter_measured()
            .enumerate()
            .map(|(k, (i, j, xyz))| {
                let seq = 3 + k as u32;
                let m = Message::Point {
                    seq,
                    grid_id: 7,
                    i: i as u32,
                    j: j as u32,
                    xyz,
                    probe_dir: None,
                };
                (seq, m.encode())
            })
            .collect();
        let end = 3 + frames.len() as u32;
        frames.push((
            end,
            Message::End {
                seq: end,
                grid_id: 7,
                n_points: scan.measured() as u32,
            }
            .encode(),
        ));
        let mut line = Vec::new();
        let mut buf = [0u8; 256];
        loop {
            let n = match port.read(&mut buf) {
                Ok(0) => return,
                Ok(n) => n,
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
                Err(_) => return,
            };
            for &b in &buf[..n] {
                line.push(b);
                if b != b'\n' {
                    continue;
                }
                let text = std::mem::take(&mut line);
                let trimmed = text.strip_suffix(b"\r\n").unwrap_or(&text);
                if let Ok(HostMessage::Nak(from)) = parse_host_line(trimmed) {
                    got.lock().unwrap().push(from);
                    for (seq, f) in &frames {
                        if *seq >= from.max(holds_from) && port.write_all(f.as_bytes()).is_err() {
                            return;
                        }
                    }
                }
            }
        }
    });
    naks
}

/// Grid 7's journal as a crash left it: the GRID and points 0..60 of `scan`
/// (SEQ 3..63, never acknowledged: the last sync did not complete), the
/// record of point 30 damaged on disk, no END.
fn damaged_open_journal(state: &Path, scan: &Scan) {
    let j7 = state.join("grid-7.journal");
    let now = freeformd::util::time::now_ms();
    let part = freeformd::protocol::part::PartId::device();
    let mut w = JournalWriter::create(
        &j7,
        7,
        scan.nu as u32,
        scan.nv as u32,
        "CMM01",
        now - 500,
        &part,
    )
    .unwrap();
    for (k, (i, j, p)) in scan.iter_measured().enumerate().take(60) {
        w.point((1u64 << 32) | (3 + k as u64), i as u32, j as u32, p);
    }
    w.sync().unwrap();
    drop(w);
    let mut b = std::fs::read(&j7).unwrap();
    b[JOURNAL_HEADER + 30 * JOURNAL_POINT + 4 + 1 + 20] ^= 0x5A;
    std::fs::write(&j7, &b).unwrap();
}

/// A journal record damaged on disk is asked for again at start: the NAK
/// names the first SEQ after the last intact record before the damage, so
/// a device that still holds it resends it and the grid completes.
#[test]
fn a_journal_record_lost_on_disk_is_asked_again_and_the_grid_completes() {
    let env = Env::new("h-journal-resend");
    let (master, _slave, instrument) = silent_serial();
    let cfg = env.config(&format!("{instrument}\nack = \"cumulative\""), FAST);
    let state = env.dir.join("state/cmm-t");
    std::fs::create_dir_all(&state).unwrap();
    let scan = small(10, 10, 41);
    damaged_open_journal(&state, &scan);
    let naks = resending_device(master, scan.clone(), 0);
    let mut d = env.spawn(&cfg, 99);
    env.wait_until(Duration::from_secs(30), "grid 7 got no result", || {
        env.grid_dir(7).join("result.json").exists()
            || env.grid_dir(7).join("failure.json").exists()
    });
    env.stop(&mut d);
    assert_eq!(naks.lock().unwrap().first(), Some(&33), "{}", env.log());
    let r = env.result(7);
    assert_eq!(
        (r["points"].as_u64(), r["complete"].as_bool()),
        (Some(100), Some(true)),
        "{r}"
    );
    env.assert_matches_process(7, &cfg, &scan);
}

/// What the device can no longer send is lost, and named: one that holds
/// only from SEQ 40 on gives up SEQ 33 after its NAKs, and the grid ends
/// incomplete with the damage in its reason.
#[test]
fn a_journal_record_the_device_no_longer_holds_is_lost_and_named() {
    let env = Env::new("h-journal-gone");
    let (master, _slave, instrument) = silent_serial();
    let cfg = env.config(
        &format!("{instrument}\nack = \"cumulative\""),
        &format!("{FAST}\n[scan]\nmin_coverage = 0.9\n"),
    );
    let state = env.dir.join("state/cmm-t");
    std::fs::create_dir_all(&state).unwrap();
    let scan = small(10, 10, 42);
    damaged_open_journal(&state, &scan);
    let _naks = resending_device(master, scan.clone(), 40);
    let mut d = env.spawn(&cfg, 99);
    env.wait_until(Duration::from_secs(30), "grid 7 got no result", || {
        env.grid_dir(7).join("result.json").exists()
    });
    env.stop(&mut d);
    let r = env.result(7);
    // Point 30 (SEQ 33) and the ones the device no longer had (SEQ 34..39)
    // but the journal kept: only point 30 is missing.
    assert_eq!(
        (r["points"].as_u64(), r["complete"].as_bool()),
        (Some(99), Some(false)),
        "{r}"
    );
    let why = r["reason"].as_str().unwrap_or("");
    assert!(why.contains("journal") && why.contains("checksum"), "{why}");
    let log = env.log();
    assert!(
        log.lines()
            .any(|l| l.contains("does not resend this SEQ") && l.contains("seq=33")),
        "{log}"
    );
}

// ---------------------------------------------------------------- item 4

/// A pending entry's `meta.json` as the accumulator writes it.
fn meta(grid_id: u32, scan: &Scan) -> Vec<u8> {
    let now = freeformd::util::time::now_ms();
    let m = serde_json::json!({
        "instrument": "cmm-t",
        "grid_id": grid_id,
        "device_id": "CMM01",
        "nu": scan.nu,
        "nv": scan.nv,
        "started_ms": now - 1000,
        "ended_ms": now,
        "points": scan.measured(),
        "coverage": 1.0,
        "complete": true,
        "process": true,
        "reason": null,
        "counters": Counters::default(),
        "recovered": false,
    });
    // What the accumulator writes must read back as its type.
    let bytes = serde_json::to_vec_pretty(&m).unwrap();
    serde_json::from_slice::<GridMeta>(&bytes).unwrap();
    bytes
}

fn pending_entry(pending: &Path, name: &str, meta: Option<&[u8]>, scan: Option<&Scan>) -> PathBuf {
    let dir = pending.join(name);
    std::fs::create_dir_all(&dir).unwrap();
    if let Some(m) = meta {
        std::fs::write(dir.join("meta.json"), m).unwrap();
    }
    if let Some(s) = scan {
        std::fs::write(dir.join("scan.csv"), s.to_csv()).unwrap();
    }
    dir
}

/// Unreadable pending-queue entries are moved aside with a reason, get a
/// failure.json when their grid id can be known, are logged once, and the
/// grids queued behind them are processed.
#[test]
fn a_corrupt_pending_entry_is_set_aside_and_the_queue_goes_on() {
    let env = Env::new("h-pending");
    let (_m, _s, instrument) = silent_serial();
    let cfg = env.config(&instrument, FAST);
    let pending = env.dir.join("state/cmm-t/pending");
    let good = small(10, 10, 39);
    let whole = meta(5, &good);
    pending_entry(
        &pending,
        "00000001-grid-5",
        Some(&whole[..whole.len() / 2]),
        Some(&good),
    );
    pending_entry(&pending, "00000002-grid-9", Some(&meta(9, &good)), None);
    pending_entry(
        &pending,
        "00000003-grid-6",
        Some(&meta(6, &good)),
        Some(&good),
    );

    let mut d = env.spawn(&cfg, 99);
    env.wait_until(
        Duration::from_secs(30),
        "the queue behind the bad entries was not processed",
        || {
            env.grid_dir(6).join("result.json").exists()
                && env.grid_dir(5).join("failure.json").exists()
                && env.grid_dir(9).join("failure.json").exists()
        },
    );
    env.stop(&mut d);
    env.assert_matches_process(6, &cfg, &good);
    let why5 = env.failure(5)["failure"].as_str().unwrap().to_string();
    assert!(why5.contains("meta.json"), "{why5}");
    let why9 = env.failure(9)["failure"].as_str().unwrap().to_string();
    assert!(why9.contains("scan.csv"), "{why9}");
    let bad = env.dir.join("state/cmm-t/pending-bad");
    for name in ["00000001-grid-5", "00000002-grid-9"] {
        let reason = std::fs::read_to_string(bad.join(name).join("reason.txt")).unwrap();
        assert!(!reason.trim().is_empty());
    }
    assert!(freeformd::util::fs::visible_entries(&pending)
        .unwrap()
        .is_empty());
    assert_eq!(
        lines_with(&env.log(), "unreadable pending queue entry"),
        2,
        "{}",
        env.log()
    );
}

// ---------------------------------------------------------------- item 5

/// Inches are converted where HELLO declares them.
#[test]
fn inch_coordinates_are_converted_to_millimetres() {
    let env = Env::new("h-inch");
    let scan = small(10, 10, 40);
    let sim = serial_sim(
        vec![scan.clone()],
        SerialOptions {
            acks: true,
            units: "inch".into(),
            ..SerialOptions::default()
        },
    );
    let cfg = env.config(&serial_instrument(&sim, true), FAST);
    env.run(&cfg, 1, Duration::from_secs(40));
    // What the line carried (inches, shortest round-trip decimals) times 25.4.
    let mut expected = scan.clone();
    for p in expected.nodes.iter_mut().flatten() {
        *p = p.map(|x| (x / 25.4) * 25.4);
    }
    env.assert_matches_process(1, &cfg, &expected);
    sim.stop().unwrap();
}

/// Units the host does not know refuse the session: logged, the status line
/// says why, nothing is taken in.
#[test]
fn unknown_units_refuse_the_session_with_the_reason_in_the_status() {
    let env = Env::new("h-units");
    let sim = serial_sim(
        vec![small(10, 10, 41)],
        SerialOptions {
            acks: true,
            units: "cm".into(),
            ..SerialOptions::default()
        },
    );
    let cfg = env.config(&serial_instrument(&sim, true), FAST);
    let mut d = env.spawn(&cfg, 1);
    let status = env.dir.join("state/cmm-t/status.json");
    env.wait_until(
        Duration::from_secs(20),
        "the status never said why the session was refused",
        || {
            std::fs::read_to_string(&status)
                .is_ok_and(|s| s.contains("refused") && s.contains("\\\"cm\\\""))
        },
    );
    env.stop(&mut d);
    assert!(
        env.log().contains("session refused") && env.log().contains("units"),
        "{}",
        env.log()
    );
    assert!(!env.grid_dir(1).exists(), "data in unknown units was taken");
    sim.stop().unwrap();
}

// ---------------------------------------------------------------- item 6

/// Makes `dir` refuse new entries: `chattr +i` as root (root ignores
/// permissions), `chmod 555` otherwise. `false` when that does not work
/// here.
fn make_unwritable(dir: &Path) -> bool {
    let ok = if is_root() {
        Command::new("chattr")
            .arg("+i")
            .arg(dir)
            .status()
            .is_ok_and(|s| s.success())
    } else {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o555)).is_ok()
    };
    ok && std::fs::write(dir.join(".probe"), b"x").is_err()
}

fn make_writable(dir: &Path) {
    if is_root() {
        let _ = Command::new("chattr").arg("-i").arg(dir).status();
    } else {
        use std::os::unix::fs::PermissionsExt;
        let _ = std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o755));
    }
}

/// A state directory that cannot be written is noticed at start, before
/// the instrument is connected: exit 1 with the reason.
#[test]
fn an_unwritable_state_directory_is_refused_at_start() {
    let env = Env::new("h-ro-start");
    let (_m, _s, instrument) = silent_serial();
    let cfg = env.config(&instrument, FAST);
    let state = env.dir.join("state/cmm-t");
    // As an earlier run left it.
    for d in ["pending", "failed"] {
        std::fs::create_dir_all(state.join(d)).unwrap();
    }
    std::fs::write(state.join("lock"), b"").unwrap();
    if !make_unwritable(&state) {
        eprintln!("skipped: cannot make a directory unwritable here");
        return;
    }
    let mut d = env.spawn(&cfg, 1);
    let code = wait(&mut d, Duration::from_secs(20));
    make_writable(&state);
    assert_eq!(code, Some(1), "{}", env.log());
    assert!(env.log().contains("not writable"), "{}", env.log());
    assert!(!env.log().contains("serial port open"), "{}", env.log());
}

/// Holds the device before point 100 of a 300-point grid until all 100
/// points are acknowledged; returns the release flag.
fn held_sim(scan: &Scan) -> (SerialSim, Arc<AtomicBool>) {
    let release = Arc::new(AtomicBool::new(false));
    let sim = serial_sim(
        vec![scan.clone()],
        SerialOptions {
            acks: true,
            hold: Some(Hold {
                before_point: 100,
                release: release.clone(),
            }),
            ..SerialOptions::default()
        },
    );
    (sim, release)
}

/// HELLO is SEQ 1, GRID 2, the points 3..302, END 303.
const SEQ_OF_POINT_99: u32 = 102;
const SEQ_OF_END: u32 = 303;

/// The state storage fails mid-grid: acknowledgements stop (the device keeps
/// what it has), one error is logged for the episode, and when the storage
/// is back the daemon resumes by itself and loses nothing. `exact`: nothing
/// at all can be written once it is broken, so no acknowledgement goes
/// beyond the first 100 points (a full tmpfs still takes a few records into
/// the slack of the journal's last page).
fn storage_outage_mid_grid(
    env: &Env,
    break_it: impl FnOnce() -> Box<dyn FnOnce()>,
    what: &str,
    exact: bool,
) {
    let scan = small(20, 15, 42);
    let (sim, release) = held_sim(&scan);
    let cfg = env.config(&serial_instrument(&sim, true), FAST);
    let mut d = env.spawn(&cfg, 1);
    env.wait_until(
        Duration::from_secs(20),
        "the first 100 points were never acknowledged",
        || sim.acked() >= SEQ_OF_POINT_99,
    );
    let mend = break_it();
    release.store(true, Ordering::SeqCst);
    env.wait_until(
        Duration::from_secs(20),
        &format!("no error for {what}"),
        || env.log().contains("state directory not writable"),
    );
    env.wait_until(
        Duration::from_secs(20),
        "the device never sent its END",
        || sim.sent() >= SEQ_OF_END,
    );
    // Everything is sent, and not everything is acknowledged: the device
    // still holds what the journal could not take.
    let acked = sim.acked();
    assert!(
        acked < SEQ_OF_END,
        "acknowledged up to {acked} while the journal could not be written"
    );
    if exact {
        assert_eq!(
            acked, SEQ_OF_POINT_99,
            "acknowledged while the journal could not be written"
        );
    }
    mend();
    env.exits_cleanly(&mut d, Duration::from_secs(60));
    env.assert_matches_process(1, &cfg, &scan);
    let log = env.log();
    assert_eq!(lines_with(&log, "state directory not writable"), 1, "{log}");
    assert!(log.contains("state directory writable again"), "{log}");
    sim.stop().unwrap();
}

#[test]
fn a_full_state_file_system_stops_acks_and_acquisition_resumes_by_itself() {
    let env = Env::new("h-enospc");
    let Some(fs) = Tmpfs::mount(&env.dir.join("state"), "1m") else {
        eprintln!("skipped: mounting a tmpfs needs root");
        return;
    };
    storage_outage_mid_grid(
        &env,
        || {
            let filler = fs.fill();
            Box::new(move || std::fs::remove_file(filler).unwrap())
        },
        "a full file system",
        false,
    );
}

#[test]
fn an_unwritable_journal_stops_acks_and_acquisition_resumes_by_itself() {
    let env = Env::new("h-eperm");
    if !is_root() {
        // Without CAP_LINUX_IMMUTABLE an open file cannot be made
        // unwritable; the full file system test covers the same path.
        eprintln!("skipped: chattr +i needs root");
        return;
    }
    let state = env.dir.join("state/cmm-t");
    let journal = state.join("grid-1.journal");
    storage_outage_mid_grid(
        &env,
        || {
            for p in [&journal, &state] {
                let st = Command::new("chattr").arg("+i").arg(p).status().unwrap();
                assert!(st.success());
            }
            let (journal, state) = (journal.clone(), state.clone());
            Box::new(move || {
                for p in [&journal, &state] {
                    Command::new("chattr").arg("-i").arg(p).status().unwrap();
                }
            })
        },
        "an immutable journal",
        true,
    );
}

// ---------------------------------------------------------------- item 7

/// Points read again after a reconnect (their ACK was lost) are not
/// duplicates: the device sent each once.
#[test]
fn modbus_reconnect_re_reads_are_not_counted_as_duplicates() {
    let env = Env::new("h-reread");
    let scan = small(20, 15, 43);
    let opts = ModbusOptions {
        idle: Duration::from_millis(200),
        faults: ModbusFaults {
            hangup_after: Some(200),
            ..ModbusFaults::default()
        },
        device_faults: ModbusDeviceFaults {
            lost_ack_at: Some(100),
            ..ModbusDeviceFaults::default()
        },
        ..ModbusOptions::default()
    };
    let (sim, instrument) = modbus_tcp(vec![scan.clone()], opts);
    let (_, r) = env.one_scan(&instrument, &scan);
    assert_eq!(r["complete"], true);
    assert_eq!(r["counters"]["duplicates"], 0, "{}", r["counters"]);
    assert_eq!(r["counters"]["conflicts"], 0, "{}", r["counters"]);
    assert!(env.log().contains("Modbus session ended"), "{}", env.log());
    sim.stop();
}

// ---------------------------------------------------------------- item 8

/// GRID_ID changing with every poll: the short-lived grids are merged into
/// one record instead of one failure directory each, and every one of them
/// is accounted for.
#[test]
fn a_device_changing_grid_id_every_poll_gets_merged_failure_records() {
    let env = Env::new("h-churn");
    let opts = ModbusOptions {
        idle: Duration::from_millis(100),
        device_faults: ModbusDeviceFaults {
            grid_id_every_poll: true,
            ..ModbusDeviceFaults::default()
        },
        ..ModbusOptions::default()
    };
    let (sim, instrument) = modbus_tcp(vec![small(10, 10, 44)], opts);
    let cfg = env.config(&instrument, FAST);
    let mut d = env.spawn(&cfg, 9999);
    env.wait_until(Duration::from_secs(30), "the device did not churn", || {
        sim.grid_ids_shown() >= 300
    });
    env.stop(&mut d);
    let started = lines_with(&env.log(), "grid started");
    assert!(started >= 100, "{started} grids started");
    // Every grid has its own record or is counted in a merged one.
    let mut dirs = 0;
    let mut accounted = 0u64;
    let results = env.dir.join("results/cmm-t");
    let pending = env.dir.join("state/cmm-t/pending");
    let entries = freeformd::util::fs::visible_entries(&results)
        .unwrap()
        .into_iter()
        .map(|d| (d.join("grid.json"), true))
        .chain(
            freeformd::util::fs::visible_entries(&pending)
                .unwrap()
                .into_iter()
                .map(|d| (d.join("meta.json"), false)),
        );
    for (file, is_dir) in entries {
        let m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
        dirs += is_dir as usize;
        accounted += m["merged"]["grids"].as_u64().unwrap_or(1);
    }
    assert!(
        dirs <= 3,
        "{dirs} result directories for one misbehaving device"
    );
    assert_eq!(accounted, started as u64, "grids lost from the records");
    sim.stop();
}

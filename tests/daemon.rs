//! `freeformd run` end to end against the simulated CMM over real pty pairs
//! and loopback TCP: whole scans, faults, crash recovery, bad configs.

use cmm_sim::modbus::{ModbusFaults, ModbusOptions, ModbusSim};
use cmm_sim::serial::{SerialFaults, SerialOptions, SerialSim};
use freeformd::protocol::modbus_map::WordOrder;
use freeformd::scan::Scan;
use freeformd::sim::Surface;
use std::process::Command;
use std::time::{Duration, Instant};

mod common;
use common::*;

fn serial(scans: Vec<Scan>, acks: bool, faults: SerialFaults) -> SerialSim {
    let opts = SerialOptions {
        acks,
        faults,
        idle: Duration::from_millis(300),
        linger: true,
        ..SerialOptions::default()
    };
    SerialSim::start(scans, opts).unwrap()
}

#[test]
fn serial_paper_and_knee_scans_arrive_whole_and_equal_process() {
    let env = Env::new("serial-whole");
    let scans = vec![part(Surface::Paper, 1), part(Surface::Knee, 2)];
    let sim = serial(scans.clone(), true, SerialFaults::default());
    let cfg = env.config(&serial_instrument(&sim, true), "");
    env.run(&cfg, 2, Duration::from_secs(60));
    env.assert_matches_process(1, &cfg, &scans[0]);
    env.assert_matches_process(2, &cfg, &scans[1]);
    let r = env.result(2);
    assert_eq!(r["verdict"]["status"], "NOT_EVALUATED");
    assert_eq!(r["instrument"], "cmm-t");
    assert_eq!(r["complete"], true);
    assert_eq!(r["coverage"], 1.0);
    sim.stop().unwrap();
}

fn modbus_run(name: &str, rtu: bool, order: WordOrder) {
    let env = Env::new(name);
    let scans = vec![part(Surface::Knee, 3), part(Surface::Paper, 4)];
    let opts = ModbusOptions {
        word_order: order,
        idle: Duration::from_millis(200),
        unit_id: 3,
        ..ModbusOptions::default()
    };
    let (sim, instrument) = if rtu {
        let sim = ModbusSim::start_rtu(scans.clone(), opts, None).unwrap();
        let p = sim.path.clone().unwrap();
        (sim, format!("transport = \"modbus-rtu\"\npath = \"{}\"\nunit_id = 3\nword_order = \"{order:?}\"\nbaud = 115200", p.display()))
    } else {
        let sim =
            ModbusSim::start_tcp(scans.clone(), opts, "127.0.0.1:0".parse().unwrap()).unwrap();
        let a = sim.addr.unwrap();
        (sim, format!("transport = \"modbus-tcp\"\naddress = \"{a}\"\nunit_id = 3\nword_order = \"{order:?}\"\npoll_interval_ms = 5"))
    };
    let cfg = env.config(&instrument, "");
    env.run(&cfg, 2, Duration::from_secs(120));
    env.assert_matches_process(1, &cfg, &scans[0]);
    env.assert_matches_process(2, &cfg, &scans[1]);
    sim.stop();
}

#[test]
fn modbus_tcp_scans_arrive_whole_and_equal_process() {
    modbus_run("modbus-tcp", false, WordOrder::CDAB);
}

#[test]
fn modbus_rtu_over_a_pty_scans_arrive_whole_and_equal_process() {
    modbus_run("modbus-rtu", true, WordOrder::ABCD);
}

/// Runs one serial fault with acks on: every point must arrive and the
/// result equal `process`; returns the result and what was injected.
fn serial_fault(
    name: &str,
    faults: SerialFaults,
) -> (serde_json::Value, Vec<cmm_sim::serial::Injected>) {
    let env = Env::new(name);
    let scan = small(24, 20, 5);
    let sim = serial(vec![scan.clone()], true, SerialFaults { ..faults });
    let (_, r) = env.one_scan(&serial_instrument(&sim, true), &scan);
    // Faults drawn on the heartbeats after END reach no grid's counters
    // (and may still be happening while this reads the list).
    let injected: Vec<_> = sim
        .injected()
        .into_iter()
        .filter(|i| !i.on_heartbeat)
        .collect();
    assert!(!injected.is_empty(), "{name}: nothing injected");
    assert_eq!(r["complete"], true, "{name}");
    sim.stop().unwrap();
    (r, injected)
}

fn count(injected: &[cmm_sim::serial::Injected], kind: &str) -> u64 {
    injected.iter().filter(|i| i.kind == kind).count() as u64
}

#[test]
fn fault_garbage_bytes_are_skipped_and_counted() {
    let (r, inj) = serial_fault(
        "f-garbage",
        SerialFaults {
            garbage: 0.05,
            ..SerialFaults::default()
        },
    );
    assert_eq!(
        r["counters"]["rejected_lines"].as_u64().unwrap(),
        count(&inj, "garbage")
    );
}

#[test]
fn fault_bad_crc_lines_are_rejected_and_resent() {
    let (r, inj) = serial_fault(
        "f-crc",
        SerialFaults {
            bad_crc: 0.05,
            ..SerialFaults::default()
        },
    );
    assert!(r["counters"]["rejected_lines"].as_u64().unwrap() >= count(&inj, "bad_crc"));
}

#[test]
fn fault_truncated_lines_are_rejected_and_resent() {
    let (r, _) = serial_fault(
        "f-trunc",
        SerialFaults {
            truncated: 0.05,
            ..SerialFaults::default()
        },
    );
    assert!(r["counters"]["rejected_lines"].as_u64().unwrap() > 0);
}

#[test]
fn fault_overlong_lines_are_rejected_and_resent() {
    let (r, inj) = serial_fault(
        "f-long",
        SerialFaults {
            overlong: 0.03,
            ..SerialFaults::default()
        },
    );
    assert!(r["counters"]["rejected_lines"].as_u64().unwrap() >= count(&inj, "overlong"));
}

#[test]
fn fault_dropped_points_are_asked_for_again() {
    serial_fault(
        "f-drop",
        SerialFaults {
            drop: 0.05,
            ..SerialFaults::default()
        },
    );
}

#[test]
fn fault_resent_duplicates_are_ignored() {
    let (r, _) = serial_fault(
        "f-dup",
        SerialFaults {
            duplicate_same: 0.05,
            ..SerialFaults::default()
        },
    );
    assert_eq!(r["counters"]["conflicts"], 0);
}

#[test]
fn fault_conflicting_duplicates_keep_the_first_value_and_are_counted() {
    let (r, inj) = serial_fault(
        "f-conflict",
        SerialFaults {
            duplicate_different: 0.05,
            ..SerialFaults::default()
        },
    );
    assert_eq!(
        r["counters"]["conflicts"].as_u64().unwrap(),
        count(&inj, "duplicate_different")
    );
}

#[test]
fn fault_out_of_order_points_land_on_their_nodes() {
    serial_fault(
        "f-order",
        SerialFaults {
            out_of_order: true,
            ..SerialFaults::default()
        },
    );
}

#[test]
fn fault_a_seq_the_device_skipped_is_given_up_and_counted() {
    let (r, inj) = serial_fault(
        "f-seqgap",
        SerialFaults {
            seq_gap: 0.01,
            ..SerialFaults::default()
        },
    );
    // A gap drawn on HELLO or GRID can fall outside the grid.
    let gaps = r["counters"]["gaps"].as_u64().unwrap();
    assert!(
        gaps >= 1 && gaps <= count(&inj, "seq_gap"),
        "{gaps} of {}",
        count(&inj, "seq_gap")
    );
}

#[test]
fn without_acks_a_lost_point_makes_the_grid_incomplete_with_the_reason() {
    let env = Env::new("serial-drop-noack");
    let scan = small(20, 20, 6);
    let faults = SerialFaults {
        drop: 0.05,
        ..SerialFaults::default()
    };
    let sim = serial(vec![scan.clone()], false, faults);
    // Processed anyway at 90 % coverage, marked incomplete.
    let cfg = env.config(
        &serial_instrument(&sim, false),
        &format!("{FAST}\n[scan]\nmin_coverage = 0.9\n"),
    );
    env.run(&cfg, 1, Duration::from_secs(60));
    let dropped = sim.injected().iter().filter(|i| i.kind == "drop").count();
    assert!(dropped > 0);
    let r = env.result(1);
    assert_eq!(r["complete"], false);
    assert_eq!(r["points"].as_u64().unwrap() as usize, 400 - dropped);
    assert_eq!(r["counters"]["gaps"].as_u64().unwrap() as usize, dropped);
    assert!(
        r["reason"].as_str().unwrap().contains("END announced"),
        "{}",
        r["reason"]
    );
    sim.stop().unwrap();
}

#[test]
fn a_grid_below_min_coverage_is_kept_as_failed_with_its_reason() {
    let env = Env::new("serial-abort");
    let scan = small(12, 10, 7);
    let faults = SerialFaults {
        drop: 0.2,
        ..SerialFaults::default()
    };
    let sim = serial(vec![scan], false, faults);
    let cfg = env.config(&serial_instrument(&sim, false), FAST);
    env.run(&cfg, 1, Duration::from_secs(60));
    let f = env.failure(1);
    let why = f["failure"].as_str().unwrap();
    assert!(why.contains("below min_coverage"), "{why}");
    assert!(
        env.grid_dir(1).join("scan.csv").exists(),
        "the collected points are kept"
    );
    sim.stop().unwrap();
}

#[test]
fn a_hang_up_is_survived_by_reopening_the_port() {
    let env = Env::new("serial-hangup");
    let scan = small(20, 15, 8);
    let link = env.dir.join("cmm.pty");
    // The daemon is reading when the line drops at point 120, as on a shop
    // floor: with a ring of 64 the device cannot get there before the
    // daemon has acknowledged what came first. (A daemon that was never
    // connected cannot ask for what was streamed into a closed port.)
    let opts = SerialOptions {
        acks: true,
        ring: 64,
        link: Some(link.clone()),
        linger: true,
        rate: 400.0,
        faults: SerialFaults {
            hangup_at: Some(120),
            ..SerialFaults::default()
        },
        ..SerialOptions::default()
    };
    let sim = SerialSim::start(vec![scan.clone()], opts).unwrap();
    let cfg = env.config(
        &format!(
            "transport = \"serial\"\npath = \"{}\"\nack = \"cumulative\"",
            link.display()
        ),
        FAST,
    );
    env.run(&cfg, 1, Duration::from_secs(60));
    env.assert_matches_process(1, &cfg, &scan);
    assert!(
        env.log()
            .contains("serial port closed; the open grid is kept"),
        "{}",
        env.log()
    );
    sim.stop().unwrap();
}

#[test]
fn a_device_reboot_resuming_the_grid_completes_it() {
    let env = Env::new("serial-reboot");
    let scan = small(20, 15, 9);
    let sim = serial(
        vec![scan.clone()],
        true,
        SerialFaults {
            reboot_at: Some(150),
            ..SerialFaults::default()
        },
    );
    env.one_scan(&serial_instrument(&sim, true), &scan);
    sim.stop().unwrap();
}

#[test]
fn a_stalled_grid_is_recorded_as_failed() {
    let env = Env::new("serial-stall");
    let scan = small(10, 10, 10);
    let faults = SerialFaults {
        stall: Some((50, Duration::from_secs(30))),
        ..SerialFaults::default()
    };
    let sim = serial(vec![scan], true, faults);
    let cfg = env.config(
        &serial_instrument(&sim, true),
        &format!("{FAST}\n[scan]\nstall_timeout_s = 1\n"),
    );
    env.run(&cfg, 1, Duration::from_secs(30));
    assert!(env.failure(1)["failure"]
        .as_str()
        .unwrap()
        .contains("stalled"));
    drop(sim);
}

#[test]
fn kill_9_mid_scan_with_acks_loses_no_point() {
    let env = Env::new("kill9");
    let scan = part(Surface::Paper, 11);
    let opts = SerialOptions {
        acks: true,
        rate: 1500.0,
        linger: true,
        ..SerialOptions::default()
    };
    let sim = SerialSim::start(vec![scan.clone()], opts).unwrap();
    let cfg = env.config(&serial_instrument(&sim, true), "");
    let mut d = env.spawn(&cfg, 1);
    // Wait until a good part of the grid is journaled, then kill -9.
    let journal = env.dir.join("state/cmm-t/grid-1.journal");
    let t0 = Instant::now();
    while std::fs::metadata(&journal).map_or(0, |m| m.len()) < 40_000 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "journal never grew\n{}",
            env.log()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    d.kill().unwrap(); // SIGKILL
    let _ = d.wait();
    std::thread::sleep(Duration::from_millis(300));
    env.run(&cfg, 1, Duration::from_secs(60));
    assert!(
        env.log().contains("resuming the open grid"),
        "{}",
        env.log()
    );
    env.assert_matches_process(1, &cfg, &scan);
    sim.stop().unwrap();
}

#[test]
fn modbus_faults_are_survived_by_reconnecting() {
    let env = Env::new("modbus-faults");
    let scan = small(25, 20, 12);
    let faults = ModbusFaults {
        slow: 0.05,
        slow_ms: 50,
        missing: 0.02,
        exception: 0.02,
        hangup_after: Some(200),
        ..ModbusFaults::default()
    };
    let opts = ModbusOptions {
        faults,
        idle: Duration::from_millis(200),
        ..ModbusOptions::default()
    };
    let sim =
        ModbusSim::start_tcp(vec![scan.clone()], opts, "127.0.0.1:0".parse().unwrap()).unwrap();
    let instrument = format!(
        "transport = \"modbus-tcp\"\naddress = \"{}\"\ntimeout_ms = 200\npoll_interval_ms = 5",
        sim.addr.unwrap()
    );
    let cfg = env.config(&instrument, FAST);
    env.run(&cfg, 1, Duration::from_secs(90));
    env.assert_matches_process(1, &cfg, &scan);
    let log = env.log();
    assert!(
        log.contains("Modbus session ended"),
        "no reconnect logged:\n{log}"
    );
    sim.stop();
}

#[test]
fn a_wrong_word_order_is_refused_with_a_clear_error() {
    let env = Env::new("modbus-order");
    let opts = ModbusOptions {
        word_order: WordOrder::DCBA,
        ..ModbusOptions::default()
    };
    let sim =
        ModbusSim::start_tcp(vec![small(5, 5, 13)], opts, "127.0.0.1:0".parse().unwrap()).unwrap();
    let cfg = env.config(
        &format!(
            "transport = \"modbus-tcp\"\naddress = \"{}\"\nword_order = \"ABCD\"",
            sim.addr.unwrap()
        ),
        FAST,
    );
    let mut d = env.spawn(&cfg, 1);
    env.wait_until(Duration::from_secs(20), "no word order check", || {
        env.log().contains("word order mismatch")
    });
    let _ = terminate(d.id());
    env.exits_cleanly(&mut d, Duration::from_secs(10));
    let log = env.log();
    assert!(
        log.contains("word order mismatch: the device sends floats as DCBA"),
        "{log}"
    );
    assert!(
        !env.grid_dir(1).exists(),
        "data in the wrong word order was accepted"
    );
    sim.stop();
}

#[test]
fn sigterm_stops_the_daemon_cleanly_within_seconds() {
    let env = Env::new("sigterm");
    let sim = serial(
        vec![part(Surface::Paper, 14)],
        true,
        SerialFaults::default(),
    );
    let cfg = env.config(&serial_instrument(&sim, true), "");
    let mut d = env.spawn(&cfg, 5);
    // Acquiring (the device streams as fast as the pty takes it, so a
    // grid's journal may come and go between two polls: wait for the log).
    env.wait_until(Duration::from_secs(20), "no grid started", || {
        env.log().contains("grid started")
    });
    terminate(d.id()).unwrap();
    let t0 = Instant::now();
    env.exits_cleanly(&mut d, Duration::from_secs(10));
    assert!(t0.elapsed() < Duration::from_secs(5));
    assert!(env.log().contains("journal synced"), "{}", env.log());
    sim.stop().unwrap();
}

#[test]
fn bad_config_files_exit_2_naming_the_key_and_line_and_start_nothing() {
    let env = Env::new("badcfg");
    let cases = [
        ("[instrument\nname = \"x\"\n", "cmm.toml:1:"),
        (
            "[instrument]\ntransport = \"serial\"\npath = \"/dev/null\"\nspeed = 9600\n",
            "instrument.speed",
        ),
        (
            "[instrument]\ntransport = \"serial\"\npath = \"/dev/null\"\nbaud = \"fast\"\n",
            "instrument.baud",
        ),
        (
            "[instrument]\ntransport = \"modbus-tcp\"\n",
            "modbus.address",
        ),
        ("[instrument]\ntransport = \"serial\"\n", "serial.path"),
    ];
    for (text, needle) in cases {
        let p = env.dir.join("cmm.toml");
        std::fs::write(
            &p,
            format!(
                "{text}\n[state]\ndir = \"{}\"\n",
                env.dir.join("state").display()
            ),
        )
        .unwrap();
        let o = Command::new(bin())
            .args(["run", "--config", p.to_str().unwrap()])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{text}: {err}");
        assert!(err.contains(needle), "{text}: {err:?} lacks {needle}");
        assert!(!env.dir.join("state").exists(), "something was started");
    }
}

#[test]
fn plain_xyz_point_lists_fill_the_lattice_in_serpentine_order() {
    use std::io::Write;
    let env = Env::new("xyz");
    let (nu, nv) = (12usize, 10usize);
    let scan = small(nu, nv, 15);
    let (mut master, slave) = serialport::TTYPort::pair().unwrap();
    let path = serialport::SerialPort::name(&slave).unwrap();
    let cfg = env.config(
        &format!(
            "transport = \"serial\"\npath = \"{path}\"\nprotocol = \"xyz\"\nlattice = [{nu}, {nv}]\norder = \"serpentine\"\nskip_header = 2\nidle_gap_ms = 500"
        ),
        FAST,
    );
    let mut d = env.spawn(&cfg, 2);
    env.wait_until(Duration::from_secs(20), "the port was never opened", || {
        env.log().contains("serial port open")
    });
    // Grid 1: complete, with a controller header and one garbage line.
    let mut text = String::from("PROGRAM KNEE-7\nX Y Z\n");
    for k in 0..nu * nv {
        let (i, j) = freeformd::protocol::cmml::ScanOrder::Serpentine.node(k, nv);
        let p = scan.get(i, j).unwrap();
        text.push_str(&format!("{} {} {}\n", p[0], p[1], p[2]));
        if k == 40 {
            text.push_str("probe retract\n");
        }
    }
    master.write_all(text.as_bytes()).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    // Grid 2: cut short by an idle gap.
    master.write_all(b"H1\nH2\n1 2 3\n4 5 6\n").unwrap();
    env.exits_cleanly(&mut d, Duration::from_secs(30));
    env.assert_matches_process(1, &cfg, &scan);
    assert_eq!(env.result(1)["counters"]["rejected_lines"], 1);
    assert!(env.failure(2)["failure"]
        .as_str()
        .unwrap()
        .contains("below min_coverage"));
    drop(slave);
}

#[test]
fn sighup_reloads_a_valid_config_and_keeps_the_old_one_otherwise() {
    let env = Env::new("sighup");
    let opts = SerialOptions {
        acks: true,
        rate: 200.0,
        linger: true,
        ..SerialOptions::default()
    };
    let sim = SerialSim::start(vec![part(Surface::Knee, 16)], opts).unwrap();
    let instrument = serial_instrument(&sim, true);
    let cfg = env.config(&instrument, FAST);
    let mut d = env.spawn(&cfg, 1);
    let signal = |sig: &str| {
        assert!(Command::new("kill")
            .args([sig, &d.id().to_string()])
            .status()
            .unwrap()
            .success());
    };
    // The signal handlers are installed before the port is opened.
    env.wait_until(Duration::from_secs(20), "the port was never opened", || {
        env.log().contains("serial port open")
    });
    let good = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, good.replace("[fit]", "[fit]\ndegre = 3")).unwrap();
    signal("-HUP");
    let t0 = Instant::now();
    while !env.log().contains("configuration not reloaded") {
        assert!(t0.elapsed() < Duration::from_secs(5), "{}", env.log());
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(env.log().contains("fit.degre"), "{}", env.log());
    std::fs::write(
        &cfg,
        good.replace("[fit]", "[filter]\ncutoffs_mm = [2.5]\n\n[fit]"),
    )
    .unwrap();
    signal("-HUP");
    let t0 = Instant::now();
    while !env.log().contains("configuration reloaded") {
        assert!(t0.elapsed() < Duration::from_secs(5), "{}", env.log());
        std::thread::sleep(Duration::from_millis(20));
    }
    // `freeformd status` sees the running instance from its state directory.
    let status = || {
        let o = Command::new(bin())
            .args(["status", "--config", cfg.to_str().unwrap()])
            .output()
            .unwrap();
        (
            o.status.code(),
            String::from_utf8_lossy(&o.stdout).into_owned(),
        )
    };
    let t0 = Instant::now();
    let (code, text) = loop {
        let (code, text) = status();
        if text.contains("grid 1") || t0.elapsed() > Duration::from_secs(10) {
            break (code, text);
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(code, Some(0), "{text}");
    assert!(
        text.contains("instrument cmm-t: running") && text.contains("grid 1"),
        "{text}"
    );
    // Still acquiring, and the grid is processed with the reloaded filter.
    env.exits_cleanly(&mut d, Duration::from_secs(60));
    let r = env.result(1);
    assert_eq!(r["filters"].as_array().unwrap().len(), 1);
    assert_eq!(r["filters"][0]["cutoff_mm"], 2.5);
    let (code, text) = status();
    assert_eq!(code, Some(3), "{text}");
    assert!(
        text.contains("not running") && text.contains("last:     grid 1"),
        "{text}"
    );
    sim.stop().unwrap();
}

/// Reads input registers with a hand-built Modbus TCP request (an
/// implementation independent of the tokio-modbus server under test).
fn raw_read_input(addr: &str, start: u16, count: u16) -> Vec<u16> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut req = vec![0x12, 0x34, 0, 0, 0, 6, 1, 4];
    req.extend_from_slice(&start.to_be_bytes());
    req.extend_from_slice(&count.to_be_bytes());
    s.write_all(&req).unwrap();
    let mut hdr = [0u8; 9];
    s.read_exact(&mut hdr).unwrap();
    assert_eq!(&hdr[..2], &[0x12, 0x34]);
    assert_eq!(hdr[7], 4, "exception {:?}", hdr);
    let mut body = vec![0u8; hdr[8] as usize];
    s.read_exact(&mut body).unwrap();
    body.chunks(2)
        .map(|c| u16::from_be_bytes([c[0], c[1]]))
        .collect()
}

#[test]
fn plc_registers_show_the_latest_result() {
    let env = Env::new("plc");
    let plc = format!("127.0.0.1:{}", free_port());
    let opts = SerialOptions {
        acks: true,
        rate: 100.0,
        linger: true,
        ..SerialOptions::default()
    };
    let sim = SerialSim::start(vec![small(10, 10, 17), small(15, 15, 18)], opts).unwrap();
    let extra = format!(
        "{FAST}\n[filter]\ncutoffs_mm = [0.8, 2.5]\n[tolerance]\nfit_rms_max_mm = 1.0\n[plc]\nlisten = \"{plc}\"\nword_order = \"CDAB\"\n"
    );
    let cfg = env.config(&serial_instrument(&sim, true), &extra);
    let mut d = env.spawn(&cfg, 2);
    let t0 = Instant::now();
    while !env.grid_dir(1).join("result.json").exists() {
        assert!(t0.elapsed() < Duration::from_secs(30), "{}", env.log());
        std::thread::sleep(Duration::from_millis(20));
    }
    // The registers follow the PLC outbox, a moment after the file.
    let mut r = raw_read_input(&plc, 0, 42);
    while r[5] == 0 {
        assert!(t0.elapsed() < Duration::from_secs(30), "{}", env.log());
        std::thread::sleep(Duration::from_millis(20));
        r = raw_read_input(&plc, 0, 42);
    }
    let res = env.result(1);
    let f64_cdab = |w: &[u16]| {
        let be = [w[2], w[3], w[0], w[1]];
        let mut b = [0u8; 8];
        for k in 0..4 {
            b[2 * k..2 * k + 2].copy_from_slice(&be[k].to_be_bytes());
        }
        f64::from_be_bytes(b)
    };
    assert_eq!(r[0], 0x4646, "MAGIC");
    assert_eq!(r[5], 1, "result counter");
    assert_eq!(((r[6] as u32) << 16) | r[7] as u32, 1, "grid id");
    assert_eq!(r[8], 1, "verdict PASS");
    assert_eq!(r[9], 2, "cut-offs");
    assert_eq!(f64_cdab(&r[10..14]), 1.0);
    assert_eq!(f64_cdab(&r[14..18]), res["fit"]["rms"].as_f64().unwrap());
    assert_eq!(f64_cdab(&r[18..22]), 0.8);
    assert_eq!(
        f64_cdab(&r[22..26]),
        res["filters"][0]["roughness"]["Sq"].as_f64().unwrap()
    );
    assert_eq!(
        f64_cdab(&r[26..30]),
        res["filters"][0]["roughness"]["Sa"].as_f64().unwrap()
    );
    assert_eq!(f64_cdab(&r[30..34]), 2.5);
    assert!(
        r[4] == 1 || r[4] == 2,
        "state {}: idle or acquiring the second grid",
        r[4]
    );
    env.exits_cleanly(&mut d, Duration::from_secs(60));
    sim.stop().unwrap();
}

#[test]
fn replay_next_to_a_running_daemon_shows_a_stored_result_to_the_plc_again() {
    let env = Env::new("plc-replay");
    let plc = format!("127.0.0.1:{}", free_port());
    let opts = SerialOptions {
        acks: true,
        linger: true,
        ..SerialOptions::default()
    };
    let sim = SerialSim::start(vec![small(10, 10, 21)], opts).unwrap();
    let extra = format!("{FAST}\n[plc]\nlisten = \"{plc}\"\n");
    let cfg = env.config(&serial_instrument(&sim, true), &extra);
    let mut d = env.spawn(&cfg, 99);
    let counter = || {
        std::net::TcpStream::connect(&plc)
            .ok()
            .map(|_| raw_read_input(&plc, 0, 8))
    };
    env.wait_until(
        Duration::from_secs(30),
        "no result in the registers",
        || counter().is_some_and(|r| r[5] == 1),
    );
    env.replay_through_the_daemon(&cfg, 1);
    // The PLC sees a new result event for the same grid.
    env.wait_until(
        Duration::from_secs(10),
        "the replay never reached the registers",
        || counter().is_some_and(|r| r[5] == 2 && ((r[6] as u32) << 16 | r[7] as u32) == 1),
    );
    env.stop(&mut d);
    sim.stop().unwrap();
}

//! Modbus serial-line settings and the word order, through the real
//! daemon: `freeformd run` against the simulated register device on a pty
//! pair (RTU) and on loopback TCP.
//!
//! - `parity`/`stop_bits`: the pty's termios (tcgetattr on the slave side,
//!   nix's safe wrapper) shows what the daemon set when it opened the
//!   port: odd parity (PARODD) with 2 stop bits (CSTOPB), none with 1. The
//!   Linux pty driver clears PARENB on every tcsetattr (drivers/tty/pty.c,
//!   `pty_set_termios`), so "even" is not visible in a pty's termios; the
//!   default 8E1 (the MODBUS serial line specification V1.02, section
//!   2.5.1) is seen in what the daemon asked for (its log) and in its
//!   warning that the driver reports no parity.
//! - `word_order = "auto"`: against a device sending each of the four word
//!   orders, every scan arrives equal to `process` of the simulator's scan,
//!   and the detected order is logged once.
//! - A bad `parity` or `stop_bits` is a configuration error naming the file,
//!   line and key (exit 2).

mod common;

use cmm_sim::modbus::{ModbusOptions, ModbusSim};
use common::*;
use freeformd::protocol::modbus_map::WordOrder;
use std::process::Command;
use std::time::Duration;

fn options(order: WordOrder) -> ModbusOptions {
    ModbusOptions {
        word_order: order,
        idle: Duration::from_millis(200),
        unit_id: 3,
        ..ModbusOptions::default()
    }
}

/// The framing bits of the pty's termios that the Linux pty driver keeps.
#[derive(Debug, PartialEq)]
struct Kept {
    parodd: bool,
    cstopb: bool,
}

fn kept(sim: &ModbusSim) -> Kept {
    use nix::sys::termios::{tcgetattr, ControlFlags};
    use std::os::fd::AsRawFd;
    let t = tcgetattr(sim.line().unwrap().as_raw_fd()).unwrap();
    Kept {
        parodd: t.control_flags.contains(ControlFlags::PARODD),
        cstopb: t.control_flags.contains(ControlFlags::CSTOPB),
    }
}

/// One RTU scan with `keys` in `[instrument]`: it must arrive equal to
/// `process`, and the daemon must say it opened the line as `code` (8E1,
/// 8O2, ...). Returns the framing bits left on the pty and the log.
fn rtu_run(name: &str, keys: &str, order: WordOrder, code: &str) -> (Kept, String) {
    let env = Env::new(name);
    let scan = small(24, 20, 7);
    let sim = ModbusSim::start_rtu(vec![scan.clone()], options(order), None).unwrap();
    // A fresh pty has neither bit: what is set is the daemon's doing.
    assert_eq!(
        kept(&sim),
        Kept {
            parodd: false,
            cstopb: false
        }
    );
    let path = sim.path.clone().unwrap();
    let instrument = format!(
        "transport = \"modbus-rtu\"\npath = \"{}\"\nunit_id = 3\nbaud = 115200\n{keys}",
        path.display()
    );
    let cfg = env.config(&instrument, FAST);
    env.run(&cfg, 1, Duration::from_secs(90));
    env.assert_matches_process(1, &cfg, &scan);
    let bits = kept(&sim);
    sim.stop();
    let log = env.log();
    assert!(log.contains(&format!("baud, {code}")), "{code}: {log}");
    (bits, log)
}

#[test]
fn rtu_asks_for_8e1_by_default_as_the_serial_line_specification_says() {
    let (bits, log) = rtu_run("rtu-default", "", WordOrder::ABCD, "8E1");
    assert_eq!(
        bits,
        Kept {
            parodd: false,
            cstopb: false
        }
    );
    assert!(
        log.contains("asked for parity Even and One stop bits, it reports None and One"),
        "{log}"
    );
}

#[test]
fn rtu_opens_the_line_with_the_configured_parity_and_stop_bits() {
    let keys = "parity = \"odd\"\nstop_bits = 2\nword_order = \"auto\"";
    let (bits, log) = rtu_run("rtu-odd-2", keys, WordOrder::DCBA, "8O2");
    assert_eq!(
        bits,
        Kept {
            parodd: true,
            cstopb: true
        }
    );
    assert_eq!(log.matches("word order detected: DCBA").count(), 1, "{log}");
    let keys = "parity = \"none\"\nstop_bits = 1";
    let (bits, log) = rtu_run("rtu-none-1", keys, WordOrder::ABCD, "8N1");
    assert_eq!(
        bits,
        Kept {
            parodd: false,
            cstopb: false
        }
    );
    // What was asked is what the pty keeps: no warning.
    assert!(!log.contains("did not take the framing"), "{log}");
}

#[test]
fn auto_word_order_reads_every_order_the_device_sends_and_logs_it_once() {
    for order in WordOrder::ALL {
        let env = Env::new(&format!("auto-{order:?}"));
        let scans = vec![small(24, 20, 11), small(20, 16, 12)];
        let sim = ModbusSim::start_tcp(
            scans.clone(),
            options(order),
            "127.0.0.1:0".parse().unwrap(),
        )
        .unwrap();
        let instrument = format!(
            "transport = \"modbus-tcp\"\naddress = \"{}\"\nunit_id = 3\nword_order = \"auto\"\npoll_interval_ms = 5",
            sim.addr.unwrap()
        );
        let cfg = env.config(&instrument, FAST);
        env.run(&cfg, 2, Duration::from_secs(90));
        env.assert_matches_process(1, &cfg, &scans[0]);
        env.assert_matches_process(2, &cfg, &scans[1]);
        let log = env.log();
        let line = format!("word order detected: {order:?}");
        assert_eq!(log.matches(&line).count(), 1, "{order:?}: {log}");
        assert!(!log.contains("word order mismatch"), "{log}");
        sim.stop();
    }
}

#[test]
fn a_fixed_word_order_still_refuses_a_device_that_sends_another() {
    let env = Env::new("fixed-mismatch");
    let sim = ModbusSim::start_tcp(
        vec![small(24, 20, 13)],
        options(WordOrder::BADC),
        "127.0.0.1:0".parse().unwrap(),
    )
    .unwrap();
    let instrument = format!(
        "transport = \"modbus-tcp\"\naddress = \"{}\"\nunit_id = 3\nword_order = \"CDAB\"\npoll_interval_ms = 5",
        sim.addr.unwrap()
    );
    let cfg = env.config(&instrument, FAST);
    let mut d = env.spawn(&cfg, 1);
    env.wait_until(Duration::from_secs(30), "no mismatch logged", || {
        env.log()
            .contains("the device sends floats as BADC but the configured word_order is CDAB")
    });
    env.stop(&mut d);
    assert!(!env.grid_dir(1).join("result.json").exists());
    sim.stop();
}

#[test]
fn a_bad_parity_or_stop_bits_is_located_at_its_key() {
    let env = Env::new("bad-line");
    for (keys, needle) in [
        ("parity = \"mark\"", "instrument.parity"),
        ("stop_bits = 3", "it must be a whole number from 1 to 2"),
        ("stop_bits = \"two\"", "instrument.stop_bits"),
        ("word_order = \"AUTO\"", "instrument.word_order"),
    ] {
        let p = env.dir.join("cmm.toml");
        std::fs::write(
            &p,
            format!("[instrument]\ntransport = \"modbus-rtu\"\npath = \"/dev/null\"\n{keys}\n"),
        )
        .unwrap();
        let o = Command::new(bin())
            .arg("check-config")
            .arg(&p)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{keys}: {err}");
        assert!(err.contains("cmm.toml:4:"), "{keys}: {err}");
        assert!(err.contains(needle), "{keys}: {err}");
        assert!(
            err.contains("stop_bits") || !keys.starts_with("stop"),
            "{keys}: {err}"
        );
    }
}

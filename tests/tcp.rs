//! The line protocols over TCP (`transport = "tcp"` and `"tcp-listen"`),
//! end to end through real sockets on 127.0.0.1: the simulated CMM plays a
//! serial device server, the daemon runs as its own process. A scan must
//! arrive whole and equal `freeformd process` of what the device measured,
//! through a dropped connection and a half-open one as well.

use cmm_sim::serial::{SerialFaults, SerialOptions, SerialSim, TcpRole};
use freeformd::scan::Scan;
use freeformd::sim::Surface;
use std::io::Read;
use std::net::TcpStream;
use std::process::Command;
use std::time::Duration;

mod common;
use common::*;

/// A device with acks on, listening on a free loopback port.
fn device_server(scans: Vec<Scan>, faults: SerialFaults, rate: f64) -> SerialSim {
    let opts = SerialOptions {
        acks: true,
        // The daemon is reading before the faults: with a ring of 64 the
        // device cannot run ahead of what it acknowledged.
        ring: 64,
        rate,
        faults,
        idle: Duration::from_millis(300),
        linger: true,
        ..SerialOptions::default()
    };
    let listen = TcpRole::Listen("127.0.0.1:0".parse().unwrap());
    SerialSim::start_tcp(scans, opts, listen).unwrap()
}

fn tcp_instrument(sim: &SerialSim, extra: &str) -> String {
    format!(
        "transport = \"tcp\"\naddress = \"{}\"\nack = \"cumulative\"\n{extra}",
        sim.addr.unwrap()
    )
}

#[test]
fn cmml_with_acks_over_tcp_arrives_whole_and_equals_process() {
    let env = Env::new("tcp-whole");
    let scans = vec![part(Surface::Paper, 1), small(24, 20, 2)];
    let sim = device_server(scans.clone(), SerialFaults::default(), 0.0);
    let cfg = env.config(&tcp_instrument(&sim, ""), "");
    env.run(&cfg, 2, Duration::from_secs(90));
    env.assert_matches_process(1, &cfg, &scans[0]);
    env.assert_matches_process(2, &cfg, &scans[1]);
    assert_eq!(env.result(2)["complete"], true);
    assert!(env.log().contains("TCP connection open"), "{}", env.log());
    sim.stop().unwrap();
}

#[test]
fn line_faults_over_tcp_are_rejected_and_resent_without_losing_a_point() {
    let env = Env::new("tcp-faults");
    let scan = small(24, 20, 3);
    let faults = SerialFaults {
        bad_crc: 0.03,
        drop: 0.03,
        garbage: 0.03,
        ..SerialFaults::default()
    };
    let sim = device_server(vec![scan.clone()], faults, 0.0);
    let (_, r) = env.one_scan(&tcp_instrument(&sim, ""), &scan);
    assert_eq!(r["complete"], true);
    assert!(r["counters"]["rejected_lines"].as_u64().unwrap() > 0, "{r}");
    sim.stop().unwrap();
}

#[test]
fn a_connection_the_device_server_drops_is_reopened_and_no_point_is_lost() {
    let env = Env::new("tcp-drop");
    let scan = small(20, 15, 4);
    let faults = SerialFaults {
        hangup_at: Some(120),
        ..SerialFaults::default()
    };
    let sim = device_server(vec![scan.clone()], faults, 400.0);
    env.one_scan(&tcp_instrument(&sim, ""), &scan);
    assert!(
        env.log()
            .contains("TCP connection closed; the open grid is kept"),
        "{}",
        env.log()
    );
    assert_eq!(env.log().matches("TCP connection open").count(), 2);
    sim.stop().unwrap();
}

#[test]
fn a_half_open_connection_is_dropped_after_the_idle_timeout_and_no_point_is_lost() {
    let env = Env::new("tcp-half-open");
    let scan = small(20, 15, 5);
    let faults = SerialFaults {
        half_open_at: Some(150),
        ..SerialFaults::default()
    };
    let sim = device_server(vec![scan.clone()], faults, 400.0);
    let (_, r) = env.one_scan(&tcp_instrument(&sim, "timeout_ms = 400"), &scan);
    assert!(
        sim.injected().iter().any(|i| i.kind == "half_open"),
        "the fault was not injected"
    );
    assert!(
        env.log()
            .contains("while a grid is open (the device side fell silent)"),
        "{}",
        env.log()
    );
    assert_eq!(r["complete"], true);
    sim.stop().unwrap();
}

#[test]
fn tcp_listen_takes_one_device_server_and_refuses_a_second_client() {
    let env = Env::new("tcp-listen");
    let port = free_port();
    let scan = small(24, 20, 6);
    let cfg = env.config(
        &format!("transport = \"tcp-listen\"\nlisten = \"127.0.0.1:{port}\"\nack = \"cumulative\"\n# The device is held mid-grid on purpose.\ntimeout_ms = 60000"),
        FAST,
    );
    let mut d = env.spawn(&cfg, 1);
    env.wait_until(Duration::from_secs(20), "the daemon never listened", || {
        env.log().contains("listening for the device server")
    });
    // The device waits at point 100 until the second client was refused.
    let release = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let opts = SerialOptions {
        acks: true,
        linger: true,
        hold: Some(cmm_sim::serial::Hold {
            before_point: 100,
            release: release.clone(),
        }),
        ..SerialOptions::default()
    };
    let role = TcpRole::Connect(format!("127.0.0.1:{port}"));
    let sim = SerialSim::start_tcp(vec![scan.clone()], opts, role).unwrap();
    env.wait_until(
        Duration::from_secs(20),
        "the device never connected",
        || env.log().contains("device server connected"),
    );
    let mut second = TcpStream::connect(("127.0.0.1", port)).unwrap();
    second
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let mut buf = [0u8; 16];
    // Closed by the daemon: end of file (or a reset), never a timeout.
    match second.read(&mut buf) {
        Ok(0) => {}
        Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => {}
        other => panic!("the second client was not refused: {other:?}"),
    }
    env.wait_until(Duration::from_secs(5), "no refusal logged", || {
        env.log().contains("second TCP client refused")
    });
    release.store(true, std::sync::atomic::Ordering::SeqCst);
    env.exits_cleanly(&mut d, Duration::from_secs(60));
    env.assert_matches_process(1, &cfg, &scan);
    sim.stop().unwrap();
}

#[test]
fn tcp_listen_survives_a_half_open_device_server_that_connects_again() {
    let env = Env::new("tcp-listen-half-open");
    let port = free_port();
    let scan = small(20, 15, 7);
    let cfg = env.config(
        &format!("transport = \"tcp-listen\"\nlisten = \"127.0.0.1:{port}\"\nack = \"cumulative\"\ntimeout_ms = 400"),
        FAST,
    );
    let mut d = env.spawn(&cfg, 1);
    env.wait_until(Duration::from_secs(20), "the daemon never listened", || {
        env.log().contains("listening for the device server")
    });
    let opts = SerialOptions {
        acks: true,
        ring: 64,
        rate: 400.0,
        linger: true,
        faults: SerialFaults {
            half_open_at: Some(150),
            ..SerialFaults::default()
        },
        ..SerialOptions::default()
    };
    let role = TcpRole::Connect(format!("127.0.0.1:{port}"));
    let sim = SerialSim::start_tcp(vec![scan.clone()], opts, role).unwrap();
    env.exits_cleanly(&mut d, Duration::from_secs(60));
    env.assert_matches_process(1, &cfg, &scan);
    assert_eq!(env.log().matches("device server connected").count(), 2);
    sim.stop().unwrap();
}

#[test]
fn tcp_transports_without_their_address_are_config_errors_naming_the_key() {
    let env = Env::new("tcp-badcfg");
    let cases = [
        ("transport = \"tcp\"\n", "tcp.address"),
        (
            "transport = \"tcp\"\naddress = \"cmm-gw\"\n",
            "instrument.address",
        ),
        ("transport = \"tcp-listen\"\n", "tcp.listen"),
        (
            "transport = \"tcp-listen\"\nlisten = \"0.0.0.0:99999\"\n",
            "instrument.listen",
        ),
    ];
    for (body, needle) in cases {
        let p = env.dir.join("cmm.toml");
        std::fs::write(&p, format!("[instrument]\n{body}")).unwrap();
        let o = Command::new(bin())
            .args(["check-config", p.to_str().unwrap()])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{body}: {err}");
        assert!(err.contains(needle), "{body}: {err:?} lacks {needle}");
        assert!(err.contains("cmm.toml:"), "{body}: {err:?} names no line");
    }
}

/// `scan` with every coordinate rounded to whole micrometres (in mm).
fn micrometres(scan: &Scan) -> Scan {
    let mut s = scan.clone();
    for p in s.nodes.iter_mut().flatten() {
        *p = p.map(|x| (x * 1000.0).round() / 1000.0);
    }
    s
}

#[test]
fn xyz_lists_over_tcp_in_integer_micrometres_with_a_template_give_the_same_scan() {
    use std::io::Write;
    let env = Env::new("tcp-xyz");
    let (nu, nv) = (12usize, 10usize);
    let scan = micrometres(&small(nu, nv, 8));
    let server = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let cfg = env.config(
        &format!(
            "transport = \"tcp\"\naddress = \"{}\"\nprotocol = \"xyz\"\nlattice = [{nu}, {nv}]\nformat = \"PT X{{x}};Y{{y}};Z{{z}};D{{w}}\"\nscale = 0.001\ndecimal = \",\"\nidle_gap_ms = 5000",
            server.local_addr().unwrap()
        ),
        FAST,
    );
    let mut d = env.spawn(&cfg, 1);
    let (mut conn, _) = server.accept().unwrap();
    let mut text = String::new();
    for k in 0..nu * nv {
        let (i, j) = freeformd::protocol::cmml::ScanOrder::Raster.node(k, nv);
        let um = scan.get(i, j).unwrap().map(|x| (x * 1000.0).round() as i64);
        // Every other line carries the optional fourth value.
        let w = if k % 2 == 0 { ";D0,5" } else { "" };
        text.push_str(&format!("PT X{};Y{};Z{}{w}\r\n", um[0], um[1], um[2]));
        if k == 30 {
            text.push_str("PT X1.5;Y2;Z3\r\n");
        }
    }
    conn.write_all(text.as_bytes()).unwrap();
    env.exits_cleanly(&mut d, Duration::from_secs(30));
    env.assert_matches_process(1, &cfg, &scan);
    assert_eq!(env.result(1)["counters"]["rejected_lines"], 1);
}

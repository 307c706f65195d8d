//! The serial wire format through a real pty, read with plain file I/O (an
//! implementation independent of the simulator's port code).

use cmm_sim::serial::{SerialFaults, SerialOptions, SerialSim};
use freeformd::protocol::cmml::{parse_line, Chunk, HostMessage, LineSplitter, Message};
use freeformd::scan::Scan;
use std::io::{Read, Write};
use std::time::{Duration, Instant};

fn small_scan(nu: usize, nv: usize) -> Scan {
    let mut s = Scan::new(nu, nv);
    for i in 0..nu {
        for j in 0..nv {
            s.set(
                i,
                j,
                [i as f64 * 0.5, j as f64 / 3.0, -((i * j) as f64) * 1e-3],
            );
        }
    }
    s
}

/// Reads raw chunks until `done` says stop or the deadline passes.
fn read_until(
    f: &mut std::fs::File,
    mut done: impl FnMut(&[Chunk<'_>], &[Message]) -> bool,
) -> (Vec<Message>, usize, usize) {
    let mut splitter = LineSplitter::new();
    let mut msgs = Vec::new();
    let (mut bad, mut other) = (0usize, 0usize);
    let mut buf = [0u8; 4096];
    let deadline = Instant::now() + Duration::from_secs(20);
    while Instant::now() < deadline {
        let n = match f.read(&mut buf) {
            Ok(n) => n,
            Err(_) => break,
        };
        let mut chunks_seen = Vec::new();
        splitter.feed(&buf[..n], |c| match c {
            Chunk::Line(l) => match parse_line(l) {
                Ok(m) => msgs.push(m),
                Err(_) => bad += 1,
            },
            _ => {
                other += 1;
                chunks_seen.push(());
            }
        });
        if done(&[], &msgs) {
            break;
        }
    }
    (msgs, bad, other)
}

fn open(path: &std::path::Path) -> std::fs::File {
    std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(path)
        .expect("open pty slave")
}

#[test]
fn a_clean_scan_arrives_whole_in_order_and_bit_exact() {
    let scan = small_scan(6, 5);
    let sim = SerialSim::start(vec![scan.clone()], SerialOptions::default()).unwrap();
    let mut f = open(&sim.path());
    let (msgs, bad, _) = read_until(&mut f, |_, m| {
        m.iter().any(|m| matches!(m, Message::End { .. }))
    });
    assert_eq!(bad, 0);
    assert!(matches!(
        msgs[0],
        Message::Hello {
            seq: 1,
            resume_grid: None,
            ..
        }
    ));
    assert!(matches!(
        msgs[1],
        Message::Grid {
            seq: 2,
            grid_id: 1,
            nu: 6,
            nv: 5,
            ..
        }
    ));
    for (k, m) in msgs.iter().enumerate() {
        assert_eq!(m.seq(), k as u32 + 1, "sequence numbers are contiguous");
    }
    let mut got = Scan::new(6, 5);
    for m in &msgs {
        if let Message::Point { i, j, xyz, .. } = m {
            got.set(*i as usize, *j as usize, *xyz);
        }
    }
    assert_eq!(got, scan);
    assert!(msgs
        .iter()
        .any(|m| matches!(m, Message::End { n_points: 30, .. })));
    drop(f);
    sim.stop().unwrap();
}

#[test]
fn with_acks_the_device_resends_on_nak_and_finishes_once_everything_is_acked() {
    let scan = small_scan(4, 4);
    let opts = SerialOptions {
        acks: true,
        ..SerialOptions::default()
    };
    let sim = SerialSim::start(vec![scan], opts).unwrap();
    let mut f = open(&sim.path());
    let (msgs, _, _) = read_until(&mut f, |_, m| {
        m.iter().any(|m| matches!(m, Message::End { .. }))
    });
    let end_seq = msgs
        .iter()
        .find(|m| matches!(m, Message::End { .. }))
        .unwrap()
        .seq();
    // Ask for everything from seq 5 again.
    f.write_all(HostMessage::Nak(5).encode().as_bytes())
        .unwrap();
    let (again, _, _) = read_until(&mut f, |_, m| {
        m.iter().filter(|m| m.seq() == end_seq).count() >= 1
    });
    // Heartbeats after END carry new seqs; the resend is 5..=END in order.
    let resent: Vec<u32> = again
        .iter()
        .map(|m| m.seq())
        .filter(|&s| (5..=end_seq).contains(&s))
        .collect();
    assert_eq!(resent, (5..=end_seq).collect::<Vec<_>>());
    assert!(!sim.is_finished());
    f.write_all(HostMessage::Ack(end_seq).encode().as_bytes())
        .unwrap();
    let t0 = Instant::now();
    while !sim.is_finished() && t0.elapsed() < Duration::from_secs(10) {
        // Keep draining heartbeats.
        let mut buf = [0u8; 256];
        let _ = f.read(&mut buf);
    }
    assert!(sim.is_finished());
    sim.join().unwrap();
}

#[test]
fn injected_line_faults_are_logged_and_every_good_line_still_parses() {
    let scan = small_scan(20, 20);
    let faults = SerialFaults {
        garbage: 0.05,
        bad_crc: 0.05,
        truncated: 0.05,
        overlong: 0.02,
        drop: 0.03,
        duplicate_same: 0.03,
        duplicate_different: 0.03,
        seq_gap: 0.02,
        ..SerialFaults::default()
    };
    let opts = SerialOptions {
        faults,
        seed: 7,
        ..SerialOptions::default()
    };
    let sim = SerialSim::start(vec![scan.clone()], opts).unwrap();
    let mut f = open(&sim.path());
    let (msgs, bad, _) = read_until(&mut f, |_, m| {
        m.iter().any(|m| matches!(m, Message::End { .. }))
    });
    let log = sim.injected();
    let count = |k: &str| log.iter().filter(|i| i.kind == k).count();
    assert!(
        count("bad_crc") > 0 && count("truncated") > 0 && count("drop") > 0,
        "{log:?}"
    );
    // Every bad-CRC line is rejected; truncated lines merge into the next
    // '$' and are reported as truncated, not parsed.
    assert!(bad >= count("bad_crc"), "bad {bad} vs {}", count("bad_crc"));
    // Dropped points' seqs are missing from the stream; everything that
    // parsed carries the right coordinates.
    let seqs: std::collections::HashSet<u32> = msgs.iter().map(|m| m.seq()).collect();
    for d in log.iter().filter(|i| i.kind == "drop") {
        assert!(!seqs.contains(&d.seq));
    }
    for m in &msgs {
        if let Message::Point { seq, i, j, xyz, .. } = m {
            let moved = log
                .iter()
                .any(|x| x.kind == "duplicate_different" && x.seq == *seq);
            if !moved {
                assert_eq!(Some(*xyz), scan.get(*i as usize, *j as usize));
            }
        }
    }
    sim.stop().unwrap();
}

#[test]
fn reboot_says_hello_with_resume_grid_and_restarts_seq() {
    let faults = SerialFaults {
        reboot_at: Some(5),
        ..SerialFaults::default()
    };
    let sim = SerialSim::start(
        vec![small_scan(3, 4)],
        SerialOptions {
            faults,
            ..SerialOptions::default()
        },
    )
    .unwrap();
    let mut f = open(&sim.path());
    let (msgs, _, _) = read_until(&mut f, |_, m| {
        m.iter().any(|m| matches!(m, Message::End { .. }))
    });
    let hellos: Vec<&Message> = msgs
        .iter()
        .filter(|m| matches!(m, Message::Hello { .. }))
        .collect();
    assert_eq!(hellos.len(), 2);
    assert!(matches!(
        hellos[1],
        Message::Hello {
            seq: 1,
            resume_grid: Some(1),
            ..
        }
    ));
    let points = msgs
        .iter()
        .filter(|m| matches!(m, Message::Point { .. }))
        .count();
    assert_eq!(
        points, 12,
        "no point lost or repeated across the reboot without acks"
    );
    assert_eq!(
        sim.injected().iter().filter(|i| i.kind == "reboot").count(),
        1
    );
    sim.stop().unwrap();
}

#[test]
fn hang_up_closes_the_port_and_a_new_one_appears_behind_the_link() {
    let dir = std::env::temp_dir().join(format!("cmm-sim-hangup-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let link = dir.join("cmm");
    let faults = SerialFaults {
        hangup_at: Some(4),
        ..SerialFaults::default()
    };
    // With acks and a ring of two the device stops after HELLO and GRID
    // until the host acknowledges: the hang-up at point 4 cannot happen
    // before this test has the first port open (without this the device
    // could hang up before the test opened the link, and the test would
    // read the second port as if it were the first).
    let opts = SerialOptions {
        faults,
        acks: true,
        ring: 2,
        link: Some(link.clone()),
        ..SerialOptions::default()
    };
    let sim = SerialSim::start(vec![small_scan(3, 3)], opts).unwrap();
    assert_eq!(sim.path(), link);
    let first_target = std::fs::read_link(&link).unwrap();
    let mut f = open(&link);
    let mut buf = [0u8; 1024];
    let mut before = Vec::new();
    let t0 = Instant::now();
    while !String::from_utf8_lossy(&before).contains("$GRID") {
        match f.read(&mut buf) {
            Ok(n) if n > 0 => before.extend_from_slice(&buf[..n]),
            other => panic!("the first port ended before GRID: {other:?}"),
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "no GRID");
    }
    assert!(
        sim.injected().iter().all(|i| i.kind != "hangup"),
        "flow control held the device before the hang-up"
    );
    // Acknowledging far ahead lifts flow control for the rest of the test.
    f.write_all(HostMessage::Ack(1_000_000).encode().as_bytes())
        .unwrap();
    // Read until the old port dies (EIO or end of file).
    loop {
        match f.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => before.extend_from_slice(&buf[..n]),
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "port never closed");
    }
    // The link now points at a new pty carrying the rest of the scan.
    let t0 = Instant::now();
    while std::fs::read_link(&link).unwrap() == first_target {
        assert!(t0.elapsed() < Duration::from_secs(10));
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut g = open(&link);
    let (after, _, _) = read_until(&mut g, |_, m| {
        m.iter().any(|m| matches!(m, Message::End { .. }))
    });
    assert!(after.iter().any(|m| matches!(m, Message::Point { .. })));
    assert!(after.iter().any(|m| matches!(m, Message::End { .. })));
    assert_eq!(
        sim.injected().iter().filter(|i| i.kind == "hangup").count(),
        1
    );
    sim.stop().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn stall_pauses_the_stream() {
    let faults = SerialFaults {
        stall: Some((3, Duration::from_millis(800))),
        ..SerialFaults::default()
    };
    let sim = SerialSim::start(
        vec![small_scan(2, 4)],
        SerialOptions {
            faults,
            ..SerialOptions::default()
        },
    )
    .unwrap();
    let mut f = open(&sim.path());
    let t0 = Instant::now();
    let (msgs, _, _) = read_until(&mut f, |_, m| {
        m.iter().any(|m| matches!(m, Message::End { .. }))
    });
    assert!(t0.elapsed() >= Duration::from_millis(800));
    assert_eq!(
        msgs.iter()
            .filter(|m| matches!(m, Message::Point { .. }))
            .count(),
        8
    );
    sim.stop().unwrap();
}

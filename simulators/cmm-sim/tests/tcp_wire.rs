//! `cmm-sim serve --transport tcp` through real loopback sockets, read by a
//! plain `TcpStream` client (no code of the simulator's own): the CMML/1
//! lines a serial device server would carry, in both connection
//! directions, and the half-open fault.

use freeformd::protocol::cmml::{parse_line, Chunk, HostMessage, LineSplitter, Message};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The simulator with `args`; its first stdout line (the address).
fn serve(args: &[&str]) -> (Child, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_cmm-sim"))
        .args([
            "serve",
            "--transport",
            "tcp",
            "--surface",
            "plane",
            "--lattice",
            "6,5",
            "--sq",
            "0",
            "--rate",
            "0",
        ])
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    (child, line.trim().to_string())
}

/// Messages read from `conn` until `done`, the peer closes, or 20 s.
fn read_messages(conn: &mut TcpStream, mut done: impl FnMut(&[Message]) -> bool) -> Vec<Message> {
    conn.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let mut splitter = LineSplitter::new();
    let mut msgs = Vec::new();
    let mut buf = [0u8; 4096];
    let deadline = Instant::now() + Duration::from_secs(20);
    while Instant::now() < deadline && !done(&msgs) {
        match conn.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => splitter.feed(&buf[..n], |c| {
                if let Chunk::Line(l) = c {
                    msgs.push(parse_line(l).expect("a clean line"));
                }
            }),
            Err(_) => {}
        }
    }
    msgs
}

fn has_end(m: &[Message]) -> bool {
    m.iter().any(|m| matches!(m, Message::End { .. }))
}

fn points(m: &[Message]) -> usize {
    m.iter()
        .filter(|m| matches!(m, Message::Point { .. }))
        .count()
}

#[test]
fn listening_it_streams_a_whole_scan_to_the_client() {
    let (mut sim, addr) = serve(&["--listen", "127.0.0.1:0"]);
    let mut conn = TcpStream::connect(&addr).unwrap();
    let msgs = read_messages(&mut conn, has_end);
    assert!(matches!(msgs[0], Message::Hello { seq: 1, .. }), "{msgs:?}");
    assert!(matches!(msgs[1], Message::Grid { nu: 6, nv: 5, .. }));
    assert_eq!(points(&msgs), 30);
    let _ = sim.kill();
    let _ = sim.wait();
}

#[test]
fn connecting_it_streams_to_a_host_that_listens() {
    let host = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = host.local_addr().unwrap().to_string();
    let (mut sim, printed) = serve(&["--connect", &addr]);
    assert_eq!(printed, addr);
    let (mut conn, _) = host.accept().unwrap();
    let msgs = read_messages(&mut conn, has_end);
    assert!(matches!(msgs[0], Message::Hello { .. }));
    assert_eq!(points(&msgs), 30);
    let _ = sim.kill();
    let _ = sim.wait();
}

#[test]
fn half_open_it_falls_silent_without_closing_and_resends_on_the_next_connection() {
    let (mut sim, addr) = serve(&["--listen", "127.0.0.1:0", "--acks", "--half-open-at", "10"]);
    let mut conn = TcpStream::connect(&addr).unwrap();
    // HELLO, GRID and points 0..9, then nothing: not even an end of file.
    let msgs = read_messages(&mut conn, |m| points(m) >= 10);
    assert_eq!(points(&msgs), 10, "{msgs:?}");
    conn.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
    let mut buf = [0u8; 64];
    match conn.read(&mut buf) {
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
            ) => {}
        other => panic!("a half-open peer neither sends nor closes: {other:?}"),
    }
    // The host gives the connection up and asks again on a new one.
    let next = msgs.last().unwrap().seq() + 1;
    drop(conn);
    let mut conn = TcpStream::connect(&addr).unwrap();
    conn.write_all(HostMessage::Nak(next).encode().as_bytes())
        .unwrap();
    let more = read_messages(&mut conn, has_end);
    assert!(
        more.iter().any(|m| m.seq() == next),
        "SEQ {next} was not resent: {more:?}"
    );
    let mut got: Vec<(u32, u32)> = msgs
        .iter()
        .chain(&more)
        .filter_map(|m| match m {
            Message::Point { i, j, .. } => Some((*i, *j)),
            _ => None,
        })
        .collect();
    got.sort();
    got.dedup();
    assert_eq!(got.len(), 30, "every node once the resend arrived");
    let _ = sim.kill();
    let _ = sim.wait();
}

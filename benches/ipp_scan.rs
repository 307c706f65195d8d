//! The protocol cost of one scanned lattice row, without motion delay: the
//! I++ scan codec alone, and a `ScanOnCurve` round trip over loopback to
//! `cmm-sim`'s server (which also solves each contact), against the same
//! row as one `PtMeas` round trip a node.
//!
//!     cargo bench --bench ipp_scan

use cmm_sim::ipp::{plan_csv, IppOptions, IppSim};
use freeformd::protocol::ipp::scan::{
    density_at_nominals, scan_on_curve, Curve, ScanCollector, ScanFormat, ScanPoint,
};
use freeformd::protocol::ipp::{parse_command, parse_response, pt_meas, LineSplitter, Reply};
use freeformd::sim::Surface;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Instant;

type Row = Vec<([f64; 3], [f64; 3])>;

/// The rows (nodes of one `i`) of a knee lattice of `nu` × `nv` nodes.
fn rows(nu: usize, nv: usize) -> Vec<Row> {
    let mut rows: Vec<Row> = vec![Vec::new(); nu];
    for line in plan_csv(&Surface::Knee, nu, nv, 0.5).lines().skip(1) {
        let v: Vec<f64> = line.split(',').filter_map(|x| x.parse().ok()).collect();
        if let [i, _, x, y, z, a, b, c] = v[..] {
            rows[i as usize].push(([x, y, z], [a, b, c]));
        }
    }
    rows
}

struct Client {
    sock: TcpStream,
    split: LineSplitter,
    lines: std::collections::VecDeque<String>,
    tag: u32,
}

impl Client {
    fn call(&mut self, cmd: &str) -> Vec<Reply> {
        self.tag = self.tag % 99_999 + 1;
        let line = format!("{:05} {cmd}\r\n", self.tag);
        self.sock.write_all(line.as_bytes()).expect("write");
        let mut out = Vec::new();
        let mut buf = vec![0u8; 65536];
        loop {
            while let Some(l) = self.lines.pop_front() {
                match parse_response(&l).expect("reply").reply {
                    Reply::Done => return out,
                    Reply::Ack => {}
                    r => out.push(r),
                }
            }
            let n = self.sock.read(&mut buf).expect("read");
            assert!(n > 0, "server closed");
            for l in self.split.push(&buf[..n]) {
                self.lines.push_back(l.expect("line"));
            }
        }
    }
}

/// Client formatting, server reading, server formatting (4 points a `#`
/// line) and client reading of one row, in µs.
fn codec(row: &Row, reps: usize) -> f64 {
    let format = ScanFormat::full();
    let pts: Vec<ScanPoint> = row
        .iter()
        .map(|(p, n)| ScanPoint {
            xyz: [p[0] + n[0], p[1] + n[1], p[2] + n[2]],
            ijk: Some(*n),
            er: Some(1.0),
            q: Some(0.0),
        })
        .collect();
    let t0 = Instant::now();
    for _ in 0..reps {
        let cmd = parse_command(&format!("00017 {}", scan_on_curve(row))).expect("command");
        let curve = Curve::from_args(&cmd.args).expect("curve");
        let mut col = ScanCollector::new(format.clone());
        for l in format.data_lines(&pts, 4) {
            col.push_line(&l).expect("line");
        }
        assert_eq!(
            col.finish(curve.points.len()).expect("count").len(),
            row.len()
        );
    }
    t0.elapsed().as_secs_f64() / reps as f64 * 1e6
}

/// Mean ms a row over loopback: by one `ScanOnCurve`, and by `PtMeas`.
fn loopback(rows: &[Row]) -> (f64, f64) {
    let sim =
        IppSim::start(IppOptions::default(), "127.0.0.1:0".parse().expect("addr")).expect("server");
    let sock = TcpStream::connect(sim.addr).expect("connect");
    sock.set_nodelay(true).expect("nodelay");
    let mut c = Client {
        sock,
        split: LineSplitter::default(),
        lines: Default::default(),
        tag: 0,
    };
    for cmd in [
        "StartSession()".to_string(),
        "Home()".into(),
        ScanFormat::full().command(),
        density_at_nominals(),
    ] {
        assert!(c.call(&cmd).is_empty(), "{cmd}");
    }
    let t0 = Instant::now();
    for row in rows {
        let mut col = ScanCollector::new(ScanFormat::full());
        for r in c.call(&scan_on_curve(row)) {
            let Reply::Data(d) = r else {
                panic!("scan failed: {r:?}");
            };
            col.push_line(&d).expect("scan line");
        }
        col.finish(row.len()).expect("one point a nominal");
    }
    let scan = t0.elapsed().as_secs_f64() / rows.len() as f64 * 1e3;
    // Back above the first row (the scans ended at the last one).
    assert!(c.call("Home()").is_empty());
    let t0 = Instant::now();
    for row in rows {
        for (p, n) in row {
            let r = c.call(&pt_meas(*p, *n));
            assert!(matches!(r[..], [Reply::Data(_)]), "{r:?}");
        }
    }
    let touch = t0.elapsed().as_secs_f64() / rows.len() as f64 * 1e3;
    (scan, touch)
}

fn main() {
    println!("| lattice | nodes a row | codec a row | ScanOnCurve a row, loopback | PtMeas a row, loopback |");
    println!("|---|---|---|---|---|");
    for (nu, nv) in [(60, 35), (250, 150)] {
        let rows = rows(nu, nv);
        let n = rows[0].len();
        let us = codec(&rows[0], 2000);
        let (scan, touch) = loopback(&rows[..nu.min(60)]);
        println!(
            "| {nu} × {nv} | {n} | {us:.1} µs | {scan:.2} ms | {touch:.2} ms ({:.0}×) |",
            touch / scan
        );
    }
}

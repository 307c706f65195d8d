//! `[ipp] method = "scan" | "auto"` against the simulated I++ DME server
//! (`cmm_sim::ipp`) over loopback TCP: a 30 × 20 plan (600 nodes) on the
//! textured knee in a rotated part frame, one `ScanOnCurve` a lattice row
//! and no `PtMeas`; every stored point on the server's true surface within
//! 1e-6 mm (the server's contacts are exact to its Newton tolerance, far
//! below that); the machine time against the same plan by touch; then the
//! scanning faults, and malformed replies from a server written here.

mod common;

use cmm_sim::ipp::{plan_csv, IppFaults, IppOptions, IppSim, ScanOptions, SimStats};
use common::ipp::{assert_on_surface, configure, start, stored, NU, NV, POSE, SPACING};
use common::{Env, FAST};
use freeformd::protocol::ipp::Csy;
use freeformd::scan::Scan;
use freeformd::sim::Surface;
use std::time::Duration;

fn options(faults: IppFaults, scan: ScanOptions) -> IppOptions {
    IppOptions {
        surface: Surface::Knee,
        sine: Some((0.003, 2.0)),
        tip_radius: 1.0,
        pose: Csy::new(POSE),
        faults,
        scan,
        ..IppOptions::default()
    }
}

/// The `[ipp]` lines of a scanning test: the method, a scan speed.
fn scan_lines(method: &str) -> String {
    format!("method = \"{method}\"\nscan_speed_mm_s = 10")
}

fn count(stats: &SimStats, name: &str) -> usize {
    stats.commands.iter().filter(|c| *c == name).count()
}

/// One complete result with every node once: no duplicate, no conflict.
fn assert_complete(env: &Env, scan: &Scan) {
    assert_eq!(scan.measured(), NU * NV, "{}", env.log());
    let r = env.result(1);
    assert_eq!(r["points"], serde_json::json!(NU * NV), "{}", env.log());
    assert_eq!(r["counters"]["duplicates"], 0);
    assert_eq!(r["counters"]["conflicts"], 0);
}

fn run_plan(name: &str, opts: &IppOptions, method: &str) -> (Env, IppSim, Scan) {
    let env = Env::new(name);
    let sim = start(opts);
    let cfg = configure(&env, &sim, &scan_lines(method));
    env.run(&cfg, 1, Duration::from_secs(240));
    let scan = stored(&env, 1);
    (env, sim, scan)
}

#[test]
fn a_600_node_plan_is_scanned_a_row_a_scan_on_the_true_surface_in_a_fifth_of_the_touch_time() {
    let opts = options(IppFaults::default(), ScanOptions::default());
    let (env, sim, scan) = run_plan("scan-whole", &opts, "scan");
    assert_complete(&env, &scan);
    assert_on_surface(&scan, &opts);
    let stats = sim.stats();
    assert!(stats.violations.is_empty(), "{:?}", stats.violations);
    assert_eq!(count(&stats, "PtMeas"), 0);
    assert_eq!(count(&stats, "ScanOnCurve"), NU, "one scan a row");
    assert_eq!(stats.scans as usize, NU);
    assert_eq!(stats.touched[0].len(), NU * NV, "each node scanned once");
    for name in ["OnScanReport", "ScanOnCurveDensity"] {
        assert_eq!(count(&stats, name), 1, "{name} once, after StartSession");
    }
    let scan_s = stats.machine_s[0];

    let (touch_env, touch_sim, touch_scan) = run_plan("scan-vs-touch", &opts, "touch");
    assert_eq!(touch_scan.measured(), NU * NV, "{}", touch_env.log());
    let touch_stats = touch_sim.stats();
    assert_eq!(count(&touch_stats, "ScanOnCurve"), 0);
    assert_eq!(count(&touch_stats, "PtMeas"), NU * NV);
    let touch_s = touch_stats.machine_s[0];
    assert!(
        touch_s >= 5.0 * scan_s,
        "touch {touch_s:.1} s is not 5 x scan {scan_s:.1} s"
    );
}

#[test]
fn bad_points_over_a_hole_are_missing_and_counted_in_misses() {
    let hole = [7.0, 5.0, 1.1];
    let faults = IppFaults {
        hole: Some(hole),
        ..IppFaults::default()
    };
    let opts = options(faults, ScanOptions::default());
    let (env, sim, scan) = run_plan("scan-hole", &opts, "scan");
    let over = |i: usize, j: usize| {
        let (x, y) = (i as f64 * SPACING, j as f64 * SPACING);
        (x - hole[0]).hypot(y - hole[1]) < hole[2]
    };
    let expected: usize = (0..NU)
        .flat_map(|i| (0..NV).map(move |j| (i, j)))
        .filter(|&(i, j)| over(i, j))
        .count();
    assert!(expected > 5);
    for i in 0..NU {
        for j in 0..NV {
            assert_eq!(scan.nodes[i * NV + j].is_none(), over(i, j), "({i}, {j})");
        }
    }
    assert_on_surface(&scan, &opts);
    let stats = sim.stats();
    assert_eq!(stats.misses as usize, expected);
    assert_eq!(count(&stats, "PtMeas"), 0);
    let r = env.result(1);
    assert_eq!(r["counters"]["misses"], serde_json::json!(expected));
}

#[test]
fn a_server_that_cannot_scan_is_measured_by_touch_with_a_warning_under_auto() {
    for code in [501u16, 2002] {
        let scan_opts = ScanOptions {
            refuse: Some(code),
            ..ScanOptions::default()
        };
        let opts = options(IppFaults::default(), scan_opts);
        let (env, sim, scan) = run_plan(&format!("scan-refused-{code}"), &opts, "auto");
        assert_complete(&env, &scan);
        assert_on_surface(&scan, &opts);
        let stats = sim.stats();
        assert_eq!(count(&stats, "ScanOnCurve"), 0);
        assert_eq!(count(&stats, "PtMeas"), NU * NV);
        let warnings = env.result(1)["warnings"].to_string();
        assert!(
            warnings.contains("measured point by point")
                && warnings.contains(&format!("{code:04}")),
            "{warnings}"
        );
        assert_eq!(
            env.log().matches("the server cannot scan").count(),
            1,
            "{}",
            env.log()
        );
    }
}

#[test]
fn a_server_that_cannot_scan_fails_the_grid_naming_the_error_under_scan() {
    for (code, text) in [
        (501u16, "Unsupported command"),
        (2002, "Type of probe does not allow this operation"),
    ] {
        let scan_opts = ScanOptions {
            refuse: Some(code),
            ..ScanOptions::default()
        };
        let opts = options(IppFaults::default(), scan_opts);
        let env = Env::new(&format!("scan-refused-strict-{code}"));
        let sim = start(&opts);
        let cfg = configure(&env, &sim, &scan_lines("scan"));
        env.run(&cfg, 1, Duration::from_secs(120));
        let reason = env.failure(1).to_string();
        assert!(reason.contains(&format!("{code:04}")), "{reason}");
        assert!(reason.contains(text), "{reason}");
        assert_eq!(count(&sim.stats(), "PtMeas"), 0);
    }
}

#[test]
fn a_head_error_mid_row_is_cleared_and_the_row_scanned_again() {
    let scan_opts = ScanOptions {
        error_at: Some(7),
        ..ScanOptions::default()
    };
    let opts = options(IppFaults::default(), scan_opts);
    let (env, sim, scan) = run_plan("scan-head-error", &opts, "scan");
    assert_complete(&env, &scan);
    assert_on_surface(&scan, &opts);
    let stats = sim.stats();
    assert_eq!(count(&stats, "ScanOnCurve"), NU + 1, "the failed row again");
    assert!(count(&stats, "ClearAllErrors") >= 2);
    assert!(
        env.log().contains("the row is scanned again"),
        "{}",
        env.log()
    );
}

#[test]
fn a_dropped_connection_mid_scan_is_reconnected_and_the_plan_resumes() {
    let scan_opts = ScanOptions {
        drop_at: Some(12),
        ..ScanOptions::default()
    };
    let opts = options(IppFaults::default(), scan_opts);
    let (env, sim, scan) = run_plan("scan-drop", &opts, "scan");
    assert_complete(&env, &scan);
    assert_on_surface(&scan, &opts);
    let stats = sim.stats();
    assert!(stats.sessions >= 2);
    // The row in flight is scanned again, no other.
    assert_eq!(count(&stats, "ScanOnCurve"), NU + 1);
    assert_eq!(
        count(&stats, "OnScanReport"),
        2,
        "set up after each StartSession"
    );
}

#[test]
fn kill_9_mid_scan_then_a_restart_scans_only_the_rows_not_journaled() {
    let env = Env::new("scan-kill9");
    // Every `&` 100 ms late: the 30 rows take seconds, so the kill after
    // the 10th scan lands mid-plan (at full speed on a quiet machine the
    // whole plan could be scanned before the test saw the 10th).
    let slow = IppFaults {
        slow_ack: Duration::from_millis(100),
        ..IppFaults::default()
    };
    let opts = options(slow, ScanOptions::default());
    let sim = start(&opts);
    let cfg = configure(&env, &sim, &scan_lines("scan"));
    let mut d = env.spawn(&cfg, 1);
    env.wait_until(Duration::from_secs(120), "10 rows scanned", || {
        sim.stats().scans >= 10
    });
    d.kill().unwrap(); // SIGKILL
    let _ = d.wait();
    let before = sim.stats().scans as usize;
    env.run(&cfg, 1, Duration::from_secs(240));
    let scan = stored(&env, 1);
    assert_complete(&env, &scan);
    assert_on_surface(&scan, &opts);
    let stats = sim.stats();
    // Each row once, but the row in flight at the kill (its points were
    // not all journaled) partly or wholly again.
    let scans = count(&stats, "ScanOnCurve");
    assert!(
        (NU..=NU + 1).contains(&scans),
        "{scans} scans for {NU} rows ({before} before the kill)"
    );
    assert!(stats.touched[0].len() <= NU * NV + NV);
}

/// How the server below spoils the replies of the scans `from..from + 2`
/// (a row's first try and its retry).
#[derive(Clone, Copy, Debug)]
enum Spoil {
    /// The last value of the reply left off.
    TooFew,
    /// One value more.
    TooMany,
    /// A whole point more than nominals.
    ExtraPoint,
    /// A coordinate `NaN`.
    NaN,
}

const SPOILS: [Spoil; 4] = [Spoil::TooFew, Spoil::TooMany, Spoil::ExtraPoint, Spoil::NaN];

/// An I++ server written in the test from the specification (1.4.3: `&`
/// acknowledges, `#` data, `%` completes): every command answered, the
/// position far above the part, each `ScanOnCurve` a reply at its
/// nominals (X, Y, Z, IJK the nominal normal, ER 0, Q 0, all in one `#`
/// line), except scans 2–3, 4–5, 6–7 and 8–9 (rows 1 to 4, each tried
/// twice), spoiled as `SPOILS` says.
fn spoiling_server() -> std::net::SocketAddr {
    use freeformd::protocol::ipp::scan::Curve;
    use freeformd::protocol::ipp::{format_response, parse_command, LineSplitter, Reply};
    use std::io::{Read, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        let mut scans = 0usize;
        for sock in listener.incoming() {
            let Ok(mut sock) = sock else { return };
            let mut split = LineSplitter::default();
            let mut buf = [0u8; 65536];
            loop {
                let n = match sock.read(&mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => n,
                };
                let mut out = String::new();
                for line in split.push(&buf[..n]).into_iter().flatten() {
                    let Ok(cmd) = parse_command(&line) else {
                        continue;
                    };
                    out += &format_response(cmd.tag, &Reply::Ack);
                    let data = match cmd.name.as_str() {
                        "IsHomed" => Some("IsHomed(1)".to_string()),
                        "Get" => Some("X(0), Y(0), Z(1000)".into()),
                        "ScanOnCurve" => {
                            scans += 1;
                            let curve = Curve::from_args(&cmd.args).unwrap();
                            let spoil = (2..10).contains(&scans).then(|| SPOILS[(scans - 2) / 2]);
                            Some(reply(&curve, spoil))
                        }
                        _ => None,
                    };
                    if let Some(d) = data {
                        out += &format_response(cmd.tag, &Reply::Data(d));
                    }
                    out += &format_response(cmd.tag, &Reply::Done);
                }
                if sock.write_all(out.as_bytes()).is_err() {
                    break;
                }
            }
        }
    });
    addr
}

/// A scan reply at the curve's nominals, spoiled as asked.
fn reply(curve: &freeformd::protocol::ipp::scan::Curve, spoil: Option<Spoil>) -> String {
    let mut values: Vec<String> = curve
        .points
        .iter()
        .flat_map(|c| {
            c.p.iter()
                .chain(c.n.iter())
                .chain([0.0, 0.0].iter())
                .map(|v| format!("{v}"))
                .collect::<Vec<_>>()
        })
        .collect();
    match spoil {
        Some(Spoil::TooFew) => {
            values.pop();
        }
        Some(Spoil::TooMany) => values.push("0".into()),
        Some(Spoil::ExtraPoint) => {
            let first: Vec<String> = values[..8].to_vec();
            values.extend(first);
        }
        Some(Spoil::NaN) => values[2] = "NaN".into(),
        None => {}
    }
    values.join(", ")
}

#[test]
fn malformed_scan_replies_are_refused_with_a_sentence_and_nothing_of_them_is_stored() {
    let env = Env::new("scan-malformed");
    let addr = spoiling_server();
    let (nu, nv) = (12, 10);
    std::fs::write(
        env.dir.join("plan.csv"),
        plan_csv(&Surface::Knee, nu, nv, SPACING),
    )
    .unwrap();
    let cfg = env.config(
        &format!("transport = \"ipp\"\naddress = \"{addr}\"\ntimeout_ms = 2000"),
        &format!("{FAST}\n[ipp]\nplan = \"plan.csv\"\nmethod = \"scan\"\nclearance_mm = 3\napproach_mm = 2\nsearch_mm = 4\n"),
    );
    // Two passes asked: the daemon must still be running after the first.
    let mut daemon = env.spawn(&cfg, 2);
    env.wait_until(Duration::from_secs(60), "grid 1's record", || {
        let dir = env.grid_dir(1);
        dir.join("result.json").exists() || dir.join("failure.json").exists()
    });
    assert!(
        daemon.try_wait().unwrap().is_none(),
        "the daemon stopped\n{}",
        env.log()
    );
    let scan = stored(&env, 1);
    let plan = freeformd::config::Plan::parse(&plan_csv(&Surface::Knee, nu, nv, SPACING)).unwrap();
    for p in &plan.points {
        let got = scan.nodes[p.i as usize * nv + p.j as usize];
        if (1..=4).contains(&p.i) {
            assert_eq!(
                got, None,
                "node ({}, {}) of a spoiled row was stored",
                p.i, p.j
            );
        } else {
            // ER 0 at the nominal: the stored point is the nominal, to the
            // digits the command and scan.csv carry.
            let q = got.unwrap_or_else(|| panic!("node ({}, {}) missing\n{}", p.i, p.j, env.log()));
            let d = (0..3).map(|a| (q[a] - p.p[a]).abs()).fold(0.0, f64::max);
            assert!(d < 1e-9, "node ({}, {}) {d} mm off its nominal", p.i, p.j);
        }
    }
    let log = env.log();
    for sentence in [
        "a scan line of 79 values is not a whole number of points of 8 values each",
        "a scan line of 81 values is not a whole number of points of 8 values each",
        "the scan of 10 nominal points returned 11 points",
        "is not a finite number",
        "its nodes are left missing",
    ] {
        assert!(log.contains(sentence), "no {sentence:?} in\n{log}");
    }
    let dir = env.grid_dir(1);
    let record = std::fs::read_to_string(dir.join("result.json"))
        .or_else(|_| std::fs::read_to_string(dir.join("failure.json")))
        .unwrap();
    let record: serde_json::Value = serde_json::from_str(&record).unwrap();
    assert_eq!(
        record["counters"]["misses"],
        serde_json::json!(4 * nv),
        "{record}"
    );
    env.stop(&mut daemon);
}

/// A bare client of the simulated server: each command to its `%`.
struct Wire {
    sock: std::net::TcpStream,
    split: freeformd::protocol::ipp::LineSplitter,
    lines: std::collections::VecDeque<String>,
    tag: u32,
}

impl Wire {
    fn connect(sim: &IppSim) -> Wire {
        Wire {
            sock: std::net::TcpStream::connect(sim.addr).unwrap(),
            split: Default::default(),
            lines: Default::default(),
            tag: 0,
        }
    }

    fn call(&mut self, cmd: &str) {
        use freeformd::protocol::ipp::{parse_response, Reply};
        use std::io::{Read, Write};
        self.tag = self.tag % 99_999 + 1;
        let line = format!("{:05} {cmd}\r\n", self.tag);
        self.sock.write_all(line.as_bytes()).unwrap();
        let mut buf = vec![0u8; 65536];
        loop {
            while let Some(l) = self.lines.pop_front() {
                match parse_response(&l).unwrap().reply {
                    Reply::Done => return,
                    Reply::Error(e) => panic!("{cmd}: {e}"),
                    _ => {}
                }
            }
            let n = self.sock.read(&mut buf).unwrap();
            assert!(n > 0, "closed during {cmd}");
            for l in self.split.push(&buf[..n]) {
                self.lines.push_back(l.unwrap());
            }
        }
    }
}

/// The simulated machine time (s) of a `nu` × `nv` knee plan by touch and
/// by scan, as the daemon sends them (per node a `GoTo` to its clearance
/// point and a `PtMeas`; per row a `GoTo` to its first clearance point and
/// one `ScanOnCurve`), each pass from the same set-up.
fn machine_times(nu: usize, nv: usize) -> (f64, f64) {
    use freeformd::protocol::ipp::scan::{
        density_at_nominals, scan_on_curve, scan_speed, ScanFormat,
    };
    use freeformd::protocol::ipp::{go_to, pt_meas};
    let sim = start(&options(IppFaults::default(), ScanOptions::default()));
    let plan = freeformd::config::Plan::parse(&plan_csv(&Surface::Knee, nu, nv, SPACING)).unwrap();
    let clear = |p: &freeformd::config::PlanPoint| go_to([0, 1, 2].map(|a| p.p[a] + 3.0 * p.n[a]));
    let mut w = Wire::connect(&sim);
    for scan in [false, true] {
        for cmd in [
            "StartSession()".to_string(),
            "Home()".into(),
            Csy::new(POSE).command(),
            "SetCoordSystem(PartCsy)".into(),
            ScanFormat::full().command(),
            density_at_nominals(),
            scan_speed(10.0),
        ] {
            w.call(&cmd);
        }
        let mut k = 0;
        while k < plan.points.len() {
            let i = plan.points[k].i;
            let row: Vec<_> = plan.points[k..].iter().take_while(|p| p.i == i).collect();
            if scan {
                w.call(&clear(row[0]));
                w.call(&scan_on_curve(
                    &row.iter().map(|p| (p.p, p.n)).collect::<Vec<_>>(),
                ));
            } else {
                for p in &row {
                    w.call(&clear(p));
                    w.call(&pt_meas(p.p, p.n));
                }
            }
            k += row.len();
        }
        w.call("EndSession()");
    }
    let t = sim.stats().machine_s;
    (t[0], t[1])
}

/// The numbers of docs/benchmarks.md's machine-time table (`cargo test
/// --test ipp_scan -- --ignored --nocapture`): the demo lattice and 60 × 35.
#[test]
#[ignore]
fn the_machine_time_of_touch_and_scan_for_the_benchmark_lattices() {
    for (nu, nv) in [(60, 35), (250, 150)] {
        let (touch, scan) = machine_times(nu, nv);
        println!(
            "{nu} x {nv}: touch {touch:.0} s, scan {scan:.0} s, {:.1}x",
            touch / scan
        );
        assert!(touch >= 5.0 * scan);
    }
}

//! `freeformd run` with `transport = "ipp"` against the simulated I++ DME
//! server (`cmm_sim::ipp`) over loopback TCP: the daemon drives the
//! probe over a 30 × 20 plan on the textured knee, placed in the machine at
//! a non-trivial pose, and every stored point must lie on the server's true
//! surface within 1e-6 mm, each node measured once, with no protocol rule
//! broken; then each fault a real cell produces. These are the touch
//! tests (`method = "touch"`); tests/ipp_scan.rs scans.

mod common;

use cmm_sim::ipp::{plan_csv, IppFaults, IppOptions, IppSim, SimStats};
use common::ipp::{assert_on_surface, configure, start, stored, NU, NV, POSE, SPACING};
use common::{bin, Env, FAST};
use freeformd::protocol::ipp::Csy;
use freeformd::scan::Scan;
use freeformd::sim::Surface;
use std::process::Command;
use std::time::Duration;

fn options(tip_radius: f64, faults: IppFaults) -> IppOptions {
    IppOptions {
        surface: Surface::Knee,
        sine: Some((0.003, 2.0)),
        tip_radius,
        pose: Csy::new(POSE),
        faults,
        ..IppOptions::default()
    }
}

/// The nodes touched in the first pass over the plan (the daemon may begin
/// the next before it stops).
fn first_pass(stats: &SimStats) -> &[[f64; 3]] {
    stats.touched.first().map(Vec::as_slice).unwrap_or(&[])
}

/// No node touched more than `max` times in the first pass; no rule broken.
fn assert_clean(stats: &SimStats, max: usize) {
    assert!(stats.violations.is_empty(), "{:?}", stats.violations);
    let mut counts = std::collections::HashMap::new();
    for t in first_pass(stats) {
        *counts.entry(t.map(f64::to_bits)).or_insert(0usize) += 1;
    }
    let worst = counts.values().max().copied().unwrap_or(0);
    assert!(worst <= max, "a node was measured {worst} times");
}

fn run_plan(name: &str, opts: &IppOptions, ipp_extra: &str) -> (Env, IppSim, Scan) {
    let env = Env::new(name);
    let sim = start(opts);
    let cfg = configure(&env, &sim, &format!("method = \"touch\"\n{ipp_extra}"));
    env.run(&cfg, 1, Duration::from_secs(240));
    let scan = stored(&env, 1);
    (env, sim, scan)
}

#[test]
fn a_whole_plan_lands_on_the_true_surface_with_each_node_measured_once() {
    let opts = options(1.0, IppFaults::default());
    let (env, sim, scan) = run_plan("ipp-whole", &opts, "");
    assert_eq!((scan.nu, scan.nv), (NU, NV));
    assert_eq!(scan.measured(), NU * NV, "{}", env.log());
    assert_on_surface(&scan, &opts);
    let stats = sim.stats();
    assert_eq!(first_pass(&stats).len(), NU * NV);
    assert_clean(&stats, 1);
    // The set-up the specification asks for, in order.
    let first: Vec<&str> = stats.commands.iter().map(String::as_str).take(12).collect();
    assert_eq!(
        first,
        [
            "EndSession",
            "StartSession",
            "ClearAllErrors",
            "GetDMEVersion",
            "IsHomed",
            "Home",
            "ChangeTool",
            "SetProp",
            "OnPtMeasReport",
            "SetCsyTransformation",
            "SetCoordSystem",
            "Get"
        ]
    );
    let result = env.result(1);
    assert_eq!(result["points"], serde_json::json!(NU * NV));
    // `process` of the stored scan reproduces the result to the digit.
    let cfg = env.dir.join("cmm.toml");
    env.assert_matches_process(1, &cfg, &scan);
}

#[test]
fn a_second_tip_radius_gives_points_on_the_same_surface() {
    let opts = options(2.5, IppFaults::default());
    let (env, sim, scan) = run_plan("ipp-tip", &opts, "");
    assert_eq!(scan.measured(), NU * NV, "{}", env.log());
    assert_on_surface(&scan, &opts);
    assert_clean(&sim.stats(), 1);
}

#[test]
fn misses_over_a_hole_are_left_out_and_the_grid_goes_on() {
    let hole = [7.0, 5.0, 1.1];
    let opts = options(
        1.0,
        IppFaults {
            hole: Some(hole),
            ..IppFaults::default()
        },
    );
    let (env, sim, scan) = run_plan("ipp-hole", &opts, "");
    let over = |i: usize, j: usize| {
        let (x, y) = (i as f64 * SPACING, j as f64 * SPACING);
        (x - hole[0]).hypot(y - hole[1]) < hole[2]
    };
    let expected_missing = (0..NU)
        .flat_map(|i| (0..NV).map(move |j| (i, j)))
        .filter(|&(i, j)| over(i, j))
        .count();
    assert!(expected_missing > 5);
    for i in 0..NU {
        for j in 0..NV {
            assert_eq!(
                scan.nodes[i * NV + j].is_none(),
                over(i, j),
                "node ({i}, {j})"
            );
        }
    }
    assert_on_surface(&scan, &opts);
    let stats = sim.stats();
    assert_eq!(stats.misses as usize, expected_missing);
    assert_clean(&stats, 1);
    assert_eq!(
        env.log().matches("no surface at the node").count(),
        expected_missing
    );
    assert!(env.log().contains("Surface not found"));
}

#[test]
fn an_emergency_stop_mid_plan_waits_for_the_operator_and_resumes() {
    let opts = options(
        1.0,
        IppFaults {
            estop_at: Some(150),
            estop_release: Duration::from_millis(1500),
            ..IppFaults::default()
        },
    );
    let (env, sim, scan) = run_plan("ipp-estop", &opts, "");
    assert_eq!(scan.measured(), NU * NV, "{}", env.log());
    assert_on_surface(&scan, &opts);
    assert_clean(&sim.stats(), 2);
    let log = env.log();
    assert!(log.contains("Emergency stop"), "{log}");
    assert!(log.contains("waiting"), "{log}");
    assert!(log.contains("measuring resumes"), "{log}");
}

#[test]
fn a_dropped_connection_is_reconnected_and_the_plan_resumes() {
    let opts = options(
        1.0,
        IppFaults {
            drop_at: Some(200),
            ..IppFaults::default()
        },
    );
    let (env, sim, scan) = run_plan("ipp-drop", &opts, "");
    assert_eq!(scan.measured(), NU * NV, "{}", env.log());
    assert_on_surface(&scan, &opts);
    let stats = sim.stats();
    assert!(stats.sessions >= 2);
    assert_clean(&stats, 2);
}

#[test]
fn a_terse_slow_server_is_understood_and_never_sent_two_commands_ahead() {
    let opts = options(
        1.0,
        IppFaults {
            terse: true,
            slow_ack: Duration::from_millis(1),
            hole: Some([2.0, 2.0, 0.6]),
            ..IppFaults::default()
        },
    );
    let (env, sim, scan) = run_plan("ipp-terse", &opts, "");
    assert!(scan.measured() > NU * NV - 10, "{}", env.log());
    assert_on_surface(&scan, &opts);
    assert_clean(&sim.stats(), 1);
}

#[test]
fn kill_9_mid_plan_then_a_restart_measures_only_what_is_not_journaled() {
    let env = Env::new("ipp-kill9");
    let opts = options(1.0, IppFaults::default());
    let sim = start(&opts);
    let cfg = configure(&env, &sim, "method = \"touch\"");
    let mut d = env.spawn(&cfg, 1);
    env.wait_until(Duration::from_secs(120), "250 nodes measured", || {
        first_pass(&sim.stats()).len() >= 250
    });
    d.kill().unwrap(); // SIGKILL
    let _ = d.wait();
    let before = first_pass(&sim.stats()).len();
    env.run(&cfg, 1, Duration::from_secs(240));
    let scan = stored(&env, 1);
    assert_eq!(scan.measured(), NU * NV, "{}", env.log());
    assert_on_surface(&scan, &opts);
    let stats = sim.stats();
    assert_clean(&stats, 2);
    // At most the node in flight at the kill is measured again.
    assert!(
        first_pass(&stats).len() <= NU * NV + 1,
        "{} touches for {} nodes ({before} before the kill)",
        first_pass(&stats).len(),
        NU * NV
    );
}

#[test]
fn a_plan_with_a_missing_column_is_refused_with_its_file_and_line() {
    let env = Env::new("ipp-bad-plan");
    let sim = start(&options(1.0, IppFaults::default()));
    let cfg = configure(&env, &sim, "method = \"touch\"");
    std::fs::write(env.dir.join("plan.csv"), "i,j,x,y,z\n0,0,1,2,3\n").unwrap();
    let o = Command::new(bin())
        .args(["check-config", cfg.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("plan.csv:1:"), "{err}");
    assert!(err.contains("\"nx\""), "{err}");
}

#[test]
fn a_server_that_never_acknowledges_is_a_timeout_naming_the_command() {
    let env = Env::new("ipp-mute");
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    std::fs::write(
        env.dir.join("plan.csv"),
        plan_csv(&Surface::Knee, 4, 4, SPACING),
    )
    .unwrap();
    let cfg = env.config(
        &format!("transport = \"ipp\"\naddress = \"{addr}\"\ntimeout_ms = 300"),
        "[ipp]\nplan = \"plan.csv\"\nmethod = \"touch\"\n",
    );
    let mut d = env.spawn(&cfg, 1);
    // Accept and read, never answer.
    let (mut sock, _) = listener.accept().unwrap();
    let mut got = Vec::new();
    sock.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    env.wait_until(Duration::from_secs(20), "a timeout in the log", || {
        let mut b = [0u8; 256];
        if let Ok(n) = std::io::Read::read(&mut sock, &mut b) {
            got.extend_from_slice(&b[..n]);
        }
        env.log().contains("no & for")
    });
    assert!(
        env.log().contains("EndSession() within 300 ms"),
        "{}",
        env.log()
    );
    assert!(String::from_utf8_lossy(&got).starts_with("00001 EndSession()\r\n"));
    env.stop(&mut d);
}

/// How the scripted server below departs from the simulator.
#[derive(Clone, Copy)]
enum Script {
    /// Each `PtMeas` is acknowledged at once but its data and `%` follow
    /// only the `%` of the next command (the `GoTo` the client pipelines
    /// behind it), or 300 ms of silence: completions out of order, as the
    /// specification's tags allow.
    CompleteGoToFirst,
    /// Node `row` of the plan is reported `off` mm out along its normal.
    FarContact { row: usize, off: f64 },
}

/// An I++ server written in the test from the specification (1.4.3: `&`
/// acknowledges, `#` data, `%` completes, per tag): every set-up command
/// answered, `IsHomed` yes, the position far above the part, each `PtMeas`
/// a contact at its nominal point (`IJK` the nominal normal, `ER(0)`),
/// then `script`'s departure. Counts the PtMeas it answered.
fn scripted_server(
    script: Script,
) -> (
    std::net::SocketAddr,
    std::sync::Arc<std::sync::atomic::AtomicUsize>,
) {
    use freeformd::protocol::ipp::{
        calls, format_response, parse_command, LineSplitter, PtReport, Reply,
    };
    use std::io::{Read, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let measured = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let count = measured.clone();
    std::thread::spawn(move || {
        // One connection at a time, as a controller takes them.
        for sock in listener.incoming() {
            let Ok(mut sock) = sock else { return };
            sock.set_read_timeout(Some(Duration::from_millis(300)))
                .unwrap();
            let mut split = LineSplitter::default();
            let mut held = String::new();
            let mut rows = 0usize;
            let mut buf = [0u8; 4096];
            loop {
                let n = match sock.read(&mut buf) {
                    Ok(0) => break,
                    Ok(n) => n,
                    Err(_) => {
                        // Silence: what was held goes out now.
                        if !held.is_empty() && sock.write_all(held.as_bytes()).is_err() {
                            break;
                        }
                        held.clear();
                        continue;
                    }
                };
                let mut out = String::new();
                for line in split.push(&buf[..n]).into_iter().flatten() {
                    let Ok(cmd) = parse_command(&line) else {
                        continue;
                    };
                    out += &format_response(cmd.tag, &Reply::Ack);
                    let mut done = format_response(cmd.tag, &Reply::Done);
                    match cmd.name.as_str() {
                        "IsHomed" => {
                            out += &format_response(cmd.tag, &Reply::Data("IsHomed(1)".into()))
                        }
                        "Get" => {
                            out += &format_response(
                                cmd.tag,
                                &Reply::Data("X(0), Y(0), Z(1000)".into()),
                            )
                        }
                        "PtMeas" => {
                            let args = calls(&cmd.args);
                            let get = |name: &str| {
                                args.iter()
                                    .find(|(n, _)| *n == name)
                                    .map(|(_, v)| v.clone())
                                    .unwrap_or_default()
                            };
                            let p = [get("X")[0], get("Y")[0], get("Z")[0]];
                            let ijk = get("IJK");
                            let n = [ijk[0], ijk[1], ijk[2]];
                            let off = match script {
                                Script::FarContact { row, off } if row == rows => off,
                                _ => 0.0,
                            };
                            rows += 1;
                            count.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                            let report = PtReport {
                                x: Some(p[0] + off * n[0]),
                                y: Some(p[1] + off * n[1]),
                                z: Some(p[2] + off * n[2]),
                                ijk: Some(n),
                                er: Some(0.0),
                            };
                            let reply =
                                format_response(cmd.tag, &Reply::Data(report.format())) + &done;
                            if matches!(script, Script::CompleteGoToFirst) {
                                held += &reply;
                                done.clear();
                            } else {
                                out += &reply;
                                done.clear();
                            }
                        }
                        _ => {}
                    }
                    out += &done;
                    if !done.is_empty() {
                        out += &held;
                        held.clear();
                    }
                }
                if sock.write_all(out.as_bytes()).is_err() {
                    break;
                }
            }
        }
    });
    (addr, measured)
}

/// Grid 1 measured and its record written (a stop before the worker has
/// written it would leave it queued for the next start; the 6 x 5 plan is
/// too small for the fit, so the record is a failure.json).
fn wait_for_result(env: &Env) {
    env.wait_until(Duration::from_secs(60), "grid 1's record", || {
        let dir = env.grid_dir(1);
        dir.join("result.json").exists() || dir.join("failure.json").exists()
    });
}

fn scripted_run(name: &str, script: Script) -> (Env, std::process::Child) {
    let env = Env::new(name);
    let (addr, _) = scripted_server(script);
    std::fs::write(
        env.dir.join("plan.csv"),
        plan_csv(&Surface::Knee, 6, 5, SPACING),
    )
    .unwrap();
    let cfg = env.config(
        &format!("transport = \"ipp\"\naddress = \"{addr}\"\ntimeout_ms = 2000"),
        &format!("{FAST}\n[ipp]\nplan = \"plan.csv\"\nmethod = \"touch\"\nclearance_mm = 3\napproach_mm = 2\nsearch_mm = 4\n"),
    );
    let daemon = env.spawn(&cfg, 1);
    (env, daemon)
}

#[test]
fn a_server_that_completes_the_goto_before_the_ptmeas_gives_every_point_and_no_hang() {
    let (env, mut daemon) = scripted_run("ipp-reorder", Script::CompleteGoToFirst);
    wait_for_result(&env);
    env.stop(&mut daemon);
    let scan = stored(&env, 1);
    assert_eq!(scan.nodes.iter().flatten().count(), 30, "{}", env.log());
}

#[test]
fn a_contact_far_from_its_node_is_a_miss_named_with_its_distance_not_a_point() {
    let (env, mut daemon) = scripted_run("ipp-far", Script::FarContact { row: 7, off: 50.0 });
    wait_for_result(&env);
    env.stop(&mut daemon);
    let log = env.log();
    let warning = log
        .lines()
        .find(|l| l.contains("farther from its node than the probe can reach"))
        .unwrap_or_else(|| panic!("no warning for the far contact:\n{log}"));
    // Row 7 of a 6 x 5 plan in row order is node (1, 2).
    assert!(
        warning.contains("i=1") && warning.contains("j=2") && warning.contains("distance_mm=50"),
        "{warning}"
    );
    let scan = Scan::from_csv(&std::fs::read_to_string(env.grid_dir(1).join("scan.csv")).unwrap())
        .unwrap();
    assert_eq!(scan.nodes.iter().flatten().count(), 29, "{log}");
    assert!(
        scan.nodes[scan.nv + 2].is_none(),
        "the far contact was stored"
    );
}

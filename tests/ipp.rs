//! `freeformd run` with `transport = "ipp"` against the simulated I++ DME
//! server (`cmm_sim::ipp`) over loopback TCP: the daemon drives the
//! probe over a 30 × 20 plan on the textured knee, placed in the machine at
//! a non-trivial pose, and every stored point must lie on the server's true
//! surface within 1e-6 mm, each node measured once, with no protocol rule
//! broken; then each fault a real cell produces.

mod common;

use cmm_sim::ipp::{height, plan_csv, IppFaults, IppOptions, IppSim, SimStats};
use common::{bin, Env, FAST};
use freeformd::protocol::ipp::Csy;
use freeformd::scan::Scan;
use freeformd::sim::Surface;
use std::process::Command;
use std::time::Duration;

/// The part's pose in the machine (mm, degrees), also the client's part_csy.
const POSE: [f64; 6] = [120.0, 80.0, -40.0, 12.0, 30.0, -20.0];
const NU: usize = 30;
const NV: usize = 20;
const SPACING: f64 = 0.5;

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

fn start(opts: &IppOptions) -> IppSim {
    IppSim::start(opts.clone(), "127.0.0.1:0".parse().unwrap()).unwrap()
}

/// The plan beside the config, and the config.
fn configure(env: &Env, sim: &IppSim, ipp_extra: &str) -> std::path::PathBuf {
    std::fs::write(
        env.dir.join("plan.csv"),
        plan_csv(&Surface::Knee, NU, NV, SPACING),
    )
    .unwrap();
    let instrument = format!(
        "transport = \"ipp\"\naddress = \"{}\"\ntimeout_ms = 3000",
        sim.addr
    );
    let extra = format!(
        "{FAST}\n[ipp]\nplan = \"plan.csv\"\ntool = \"Probe1\"\nclearance_mm = 3\napproach_mm = 2\nsearch_mm = 4\nretract_mm = 1\npart_csy = {POSE:?}\n{ipp_extra}\n"
    );
    env.config(&instrument, &extra)
}

fn stored(env: &Env, grid: u32) -> Scan {
    let path = env.grid_dir(grid).join("scan.csv");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e}\n{}", path.display(), env.log()));
    Scan::from_csv(&text).unwrap()
}

/// Every stored point on the true surface (part frame) within 1e-6 mm.
fn assert_on_surface(scan: &Scan, opts: &IppOptions) {
    for p in scan.nodes.iter().flatten() {
        let h = height(opts, p[0], p[1]).unwrap();
        assert!(
            (p[2] - h).abs() < 1e-6,
            "point {p:?} is {} mm off the true surface",
            p[2] - h
        );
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
    let cfg = configure(&env, &sim, ipp_extra);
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
    let cfg = configure(&env, &sim, "");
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
    let cfg = configure(&env, &sim, "");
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
        "[ipp]\nplan = \"plan.csv\"\n",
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

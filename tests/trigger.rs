//! `[ipp] trigger = "command" | "plc"` against the simulated I++ server on
//! loopback: nothing moves before a trigger; `freeformd trigger --part`,
//! `POST /api/measure` and the PLC handshake (pymodbus as the PLC) each
//! give exactly one result carrying its serial and source, and the serial
//! reaches the DFQ's K0014 (read by aqdefreader), the QIF (validated by
//! xmllint), `/api/results?part=` and `history --part`; bad serials,
//! triggers while busy and writes to read-only registers are refused with
//! a sentence, nothing stored, the daemon running.

mod common;

use cmm_sim::ipp::{plan_csv, IppFaults, IppOptions, IppSim};
use common::{bin, free_port, Env, FAST};
use freeformd::protocol::ipp::Csy;
use freeformd::sim::Surface;
use serde_json::Value;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

const POSE: [f64; 6] = [120.0, 80.0, -40.0, 12.0, 30.0, -20.0];
const TOKEN: &str = "cell-token-1";

fn sim() -> (IppSim, IppOptions) {
    let opts = IppOptions {
        surface: Surface::Knee,
        sine: Some((0.003, 2.0)),
        pose: Csy::new(POSE),
        // Every `&` 200 ms late: a pass (about 35 commands, scanned) takes
        // seconds, so the trigger sent right after an accepted one finds
        // the daemon measuring (scanning the 12 × 10 plan at full speed
        // could end before the second trigger is sent).
        faults: IppFaults {
            slow_ack: Duration::from_millis(200),
            ..IppFaults::default()
        },
        ..IppOptions::default()
    };
    let sim = IppSim::start(opts.clone(), "127.0.0.1:0".parse().unwrap()).unwrap();
    (sim, opts)
}

/// A 12 × 10 plan measured on `trigger`, with the QIF and DFQ outputs and
/// `extra` tables.
fn configure(env: &Env, sim: &IppSim, trigger: &str, extra: &str) -> std::path::PathBuf {
    std::fs::write(
        env.dir.join("plan.csv"),
        plan_csv(&Surface::Knee, 12, 10, 0.5),
    )
    .unwrap();
    let instrument = format!(
        "transport = \"ipp\"\naddress = \"{}\"\ntimeout_ms = 3000",
        sim.addr
    );
    let tables = format!(
        "{FAST}\n[ipp]\nplan = \"plan.csv\"\nclearance_mm = 3\npart_csy = {POSE:?}\ntrigger = \"{trigger}\"\n\n[qif]\n\n[aqdef]\npart_number = \"CELL-1\"\n\n[tolerance]\nfit_rms_max_mm = 1.0\n\n{extra}\n"
    );
    env.config(&instrument, &tables)
}

fn trigger(cfg: &Path, part: Option<&str>) -> Output {
    let mut c = Command::new(bin());
    c.args(["trigger", "--config", cfg.to_str().unwrap()]);
    if let Some(p) = part {
        c.args(["--part", p]);
    }
    c.output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The motion commands the server received (`Home` is no motion here).
fn motions(sim: &IppSim) -> Vec<String> {
    sim.stats()
        .commands
        .into_iter()
        .filter(|c| c == "GoTo" || c == "PtMeas" || c.starts_with("ScanOn"))
        .collect()
}

/// An HTTP request to 127.0.0.1:`port`: status and body.
fn http(port: u16, method: &str, path: &str, headers: &str, body: &str) -> (u16, String) {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\nContent-Length: {}\r\n{headers}\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).unwrap();
    let text = String::from_utf8_lossy(&raw).into_owned();
    let status = text.split(' ').nth(1).unwrap().parse().unwrap();
    let body = text.split_once("\r\n\r\n").map_or("", |(_, b)| b);
    (status, body.to_string())
}

/// The grids with a result directory so far.
fn results(env: &Env) -> usize {
    std::fs::read_dir(env.dir.join("results").join("cmm-t"))
        .map(|d| d.count())
        .unwrap_or(0)
}

/// result.json of `grid` carries `serial` from `source`; the DFQ's K0014
/// is the serial and aqdefreader reads the file; the QIF (validated by
/// `Env::result`) has it as ActualComponent/SerialNumber.
fn assert_part(env: &Env, grid: u32, serial: &str, source: &str) {
    // result.json is written before the QIF and the DFQ (OutputFormat::ALL's
    // order): wait for all three.
    env.wait_until(Duration::from_secs(120), "the result", || {
        let dir = env.grid_dir(grid);
        dir.join("result.json").exists()
            && dir.join("result.dfq").exists()
            && !common::files_ending(&dir, ".qif").is_empty()
    });
    let r = env.result(grid);
    assert_eq!(
        r["part"],
        serde_json::json!({"serial": serial, "source": source})
    );
    assert_eq!(r["counters"]["misses"], 0);
    let dir = env.grid_dir(grid);
    let dfq = std::fs::read(dir.join("result.dfq")).unwrap();
    let dfq = String::from_utf8_lossy(&dfq);
    let k0014: Vec<&str> = dfq
        .lines()
        .map(str::trim_end)
        .filter(|l| l.starts_with("K0014/"))
        .collect();
    assert!(!k0014.is_empty());
    assert!(
        k0014.iter().all(|l| l.ends_with(&format!(" {serial}"))),
        "{k0014:?}"
    );
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/aqdef_reader.py");
    let o = Command::new("python3")
        .arg(script)
        .arg(dir.join("result.dfq"))
        .output()
        .unwrap();
    assert!(o.status.success(), "aqdefreader: {}", stderr(&o));
    let read: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(read["parts"][0]["part_number"], "CELL-1");
    let qif = std::fs::read_to_string(common::files_ending(&dir, ".qif")[0].clone()).unwrap();
    assert!(
        qif.contains(&format!("<SerialNumber>{serial}</SerialNumber>")),
        "no SerialNumber in the QIF"
    );
}

#[test]
fn a_command_trigger_measures_once_per_trigger_with_its_serial_and_nothing_moves_before() {
    let env = Env::new("trigger-command");
    let (sim, _) = sim();
    let port = free_port();
    let token = env.dir.join("token");
    std::fs::write(&token, format!("{TOKEN}\n")).unwrap();
    let cfg = configure(
        &env,
        &sim,
        "command",
        &format!(
            "[http]\nlisten = \"127.0.0.1:{port}\"\ntoken_file = \"{}\"\n",
            token.display()
        ),
    );
    // No daemon yet: exit 3 with a sentence.
    let none = trigger(&cfg, Some("SN-1"));
    assert_eq!(none.status.code(), Some(3), "{}", stderr(&none));
    assert!(
        stderr(&none).contains("no daemon runs"),
        "{}",
        stderr(&none)
    );

    let mut daemon = env.spawn(&cfg, 2);
    env.wait_until(Duration::from_secs(20), "the trigger socket", || {
        env.dir.join("state/cmm-t/trigger.sock").exists()
    });
    std::thread::sleep(Duration::from_secs(3));
    assert_eq!(
        motions(&sim),
        Vec::<String>::new(),
        "motion before a trigger"
    );
    assert_eq!(results(&env), 0);

    // Bad serials: refused with a sentence naming where they came from.
    let long = "S".repeat(33);
    for (bad, says) in [(long.as_str(), "33 characters"), ("SN 1", "printable")] {
        let o = trigger(&cfg, Some(bad));
        assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
        assert!(stderr(&o).contains(says), "{}", stderr(&o));
    }
    let (code, text) = http(
        port,
        "POST",
        "/api/measure",
        &format!("Authorization: Bearer {TOKEN}\r\n"),
        "{\"part\": \"SN\\u0007\"}",
    );
    assert_eq!(code, 400, "{text}");
    assert!(text.contains("POST /api/measure"), "{text}");
    std::thread::sleep(Duration::from_millis(500));
    assert!(
        motions(&sim).is_empty(),
        "a refused trigger moved the probe"
    );

    // The command trigger: accepted; a second one while busy is refused.
    let o = trigger(&cfg, Some("SN-1"));
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("SN-1"));
    let busy = trigger(&cfg, Some("SN-X"));
    assert_eq!(busy.status.code(), Some(1), "{}", stderr(&busy));
    assert!(stderr(&busy).contains("busy"), "{}", stderr(&busy));
    let (code, text) = http(
        port,
        "POST",
        "/api/measure",
        &format!("Authorization: Bearer {TOKEN}\r\n"),
        "{\"part\": \"SN-Y\"}",
    );
    assert_eq!(code, 409, "{text}");
    assert_part(&env, 1, "SN-1", "command");
    assert_eq!(results(&env), 1, "one trigger, one result");

    // HTTP: 401 without the token, 202 with it.
    std::thread::sleep(Duration::from_millis(500));
    let (code, _) = http(port, "POST", "/api/measure", "", "{\"part\": \"SN-2\"}");
    assert_eq!(code, 401);
    let (code, text) = http(
        port,
        "POST",
        "/api/measure",
        &format!("Authorization: Bearer {TOKEN}\r\n"),
        "{\"part\": \"SN-2\"}",
    );
    assert_eq!(code, 202, "{text}");
    assert_part(&env, 2, "SN-2", "http");
    env.exits_cleanly(&mut daemon, Duration::from_secs(60));
    assert_eq!(results(&env), 2, "two triggers, two results");

    // The serial in the history and the API (a daemon serving the page).
    let h = Command::new(bin())
        .args([
            "history",
            "--config",
            cfg.to_str().unwrap(),
            "--part",
            "SN-2",
        ])
        .output()
        .unwrap();
    let table = String::from_utf8_lossy(&h.stdout);
    assert!(h.status.success(), "{}", stderr(&h));
    let rows: Vec<&str> = table
        .lines()
        .filter(|l| l.contains("SN-2 (http)"))
        .collect();
    assert_eq!(rows.len(), 1, "{table}");
    assert!(!table.contains("SN-1"), "{table}");
    let mut daemon = env.spawn(&cfg, 0);
    env.wait_until(Duration::from_secs(20), "the web server", || {
        TcpStream::connect(("127.0.0.1", port)).is_ok()
    });
    let (code, body) = http(
        port,
        "GET",
        "/api/results?part=SN-1",
        &format!("Authorization: Bearer {TOKEN}\r\n"),
        "",
    );
    assert_eq!(code, 200, "{body}");
    let v: Value = serde_json::from_str(&body).unwrap();
    common::assert_schema("http-results", &v);
    let list = v["results"].as_array().unwrap();
    assert_eq!(list.len(), 1, "{body}");
    assert_eq!(
        list[0]["part"],
        serde_json::json!({"serial": "SN-1", "source": "command"})
    );
    env.stop(&mut daemon);
    assert!(!motions(&sim).is_empty(), "the triggers measured");
}

#[test]
fn the_plc_handshake_measures_once_with_the_serial_and_refuses_read_only_writes() {
    let env = Env::new("trigger-plc");
    let (sim, _) = sim();
    let plc = free_port();
    let cfg = configure(
        &env,
        &sim,
        "plc",
        &format!("[plc]\nlisten = \"127.0.0.1:{plc}\"\n"),
    );
    let mut daemon = env.spawn(&cfg, 1);
    env.wait_until(Duration::from_secs(20), "the PLC server", || {
        TcpStream::connect(("127.0.0.1", plc)).is_ok()
    });
    std::thread::sleep(Duration::from_secs(2));
    assert!(motions(&sim).is_empty(), "motion before a trigger");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/plc_trigger.py");
    let o = Command::new("python3")
        .arg(script)
        .args(["127.0.0.1", &plc.to_string(), "SN-PLC-7"])
        .output()
        .unwrap();
    assert!(
        o.status.code() != Some(3),
        "pymodbus is missing ({}): python3 -m pip install pymodbus (.ci/run does)",
        stderr(&o)
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    // ILLEGAL DATA ADDRESS for read-only registers, ILLEGAL DATA VALUE for
    // a serial that is none, SERVER DEVICE BUSY while measuring.
    assert_eq!(v["read_only"]["exception"], 2, "{v}");
    assert_eq!(v["straddling"]["exception"], 2, "{v}");
    assert_eq!(v["bad_serial"]["exception"], 3, "{v}");
    assert_eq!(v["serial"]["ok"], true, "{v}");
    assert_eq!(v["trigger"]["ok"], true, "{v}");
    assert_eq!(
        v["after"][0], 0,
        "register 100 is cleared on acceptance: {v}"
    );
    assert_eq!(v["busy"]["exception"], 6, "{v}");
    assert_part(&env, 1, "SN-PLC-7", "plc");
    env.exits_cleanly(&mut daemon, Duration::from_secs(60));
    assert_eq!(results(&env), 1);
    assert!(env.log().contains("read-only"), "the refusal is logged");
}

//! The part serial from every transport that carries one, end to end into
//! result.json `part`: the CMML/1 GRID field (from the simulator over a
//! real pty), a watched folder's file name (`[folder] part_pattern`) and
//! `freeformd process --part`; a serial that is none is refused with a
//! sentence naming where it came from, and nothing of it is stored.

mod common;

use cmm_sim::serial::{SerialOptions, SerialSim};
use common::{bin, small, Env, FAST};
use freeformd::sim::Surface;
use std::process::Command;
use std::time::Duration;

#[test]
fn a_cmml_grid_field_gives_each_result_its_serial_and_a_bad_one_none() {
    let env = Env::new("part-cmml");
    let scans = vec![
        common::part(Surface::Knee, 1),
        common::part(Surface::Paper, 2),
    ];
    let opts = SerialOptions {
        idle: Duration::from_millis(300),
        linger: true,
        serials: vec!["SN-CMML-1".into(), "S".repeat(33)],
        ..SerialOptions::default()
    };
    let sim = SerialSim::start(scans, opts).unwrap();
    let cfg = env.config(&common::serial_instrument(&sim, false), FAST);
    env.run(&cfg, 2, Duration::from_secs(90));
    let r = env.result(1);
    assert_eq!(
        r["part"],
        serde_json::json!({"serial": "SN-CMML-1", "source": "device"})
    );
    // The second serial is too long: refused with where it came from, the
    // grid measured without it.
    let r = env.result(2);
    assert_eq!(
        r["part"],
        serde_json::json!({"serial": null, "source": "device"})
    );
    let log = env.log();
    assert!(
        log.contains("GRID message of grid 2") && log.contains("33 characters"),
        "{log}"
    );
    sim.stop().unwrap();
}

#[test]
fn a_folder_file_name_gives_the_serial_through_part_pattern() {
    let env = Env::new("part-folder");
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let cfg = env.config(
        "transport = \"folder\"",
        &format!(
            "{FAST}\n[plots]\nenabled = false\n\n[folder]\npath = \"{}\"\nsettle_ms = 300\nrescan_ms = 200\npart_pattern = \"^(?P<serial>[A-Z0-9-]+)_\"\n",
            inbox.display()
        ),
    );
    let scan = small(12, 10, 5);
    let tmp = env.dir.join("SN-F-42_run.csv");
    std::fs::write(&tmp, scan.to_csv()).unwrap();
    std::fs::rename(&tmp, inbox.join("SN-F-42_run.csv")).unwrap();
    env.run(&cfg, 1, Duration::from_secs(60));
    let r = env.result(1);
    assert_eq!(
        r["part"],
        serde_json::json!({"serial": "SN-F-42", "source": "file"})
    );
    // A pattern without the group is refused at its key.
    let bad = env.config(
        "transport = \"folder\"",
        &format!(
            "[folder]\npath = \"{}\"\npart_pattern = \"^([A-Z]+)_\"\n",
            inbox.display()
        ),
    );
    let o = Command::new(bin())
        .args(["check-config", "--no-environment"])
        .arg(&bad)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("part_pattern") && e.contains("serial"), "{e}");
}

#[test]
fn process_part_puts_the_serial_in_result_json_and_refuses_a_bad_one() {
    let env = Env::new("part-process");
    let scan = small(12, 10, 6);
    let input = env.dir.join("scan.csv");
    std::fs::write(&input, scan.to_csv()).unwrap();
    let cfg = env.dir.join("p.toml");
    std::fs::write(&cfg, FAST).unwrap();
    let out = env.dir.join("out");
    let o = Command::new(bin())
        .arg("process")
        .arg(&input)
        .arg("--out")
        .arg(&out)
        .arg("--config")
        .arg(&cfg)
        .args(["--part", "SN-P-1"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("result.json")).unwrap()).unwrap();
    common::assert_schema("result-file", &r);
    assert_eq!(
        r["part"],
        serde_json::json!({"serial": "SN-P-1", "source": "file"})
    );
    let bad = env.dir.join("bad");
    let o = Command::new(bin())
        .arg("process")
        .arg(&input)
        .arg("--out")
        .arg(&bad)
        .args(["--part", "SN\tTAB"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("--part") && e.contains("printable"), "{e}");
    assert!(!bad.exists(), "nothing written for a bad serial");
}

#[test]
fn the_modbus_serial_block_gives_each_result_its_serial_and_a_bad_one_none() {
    use cmm_sim::modbus::{ModbusOptions, ModbusSim};
    let env = Env::new("part-modbus");
    let scans = vec![
        common::part(Surface::Knee, 3),
        common::part(Surface::Paper, 4),
    ];
    let opts = ModbusOptions {
        idle: Duration::from_millis(200),
        serials: vec!["SN-MB-5".into(), "SN\u{7}BEL".into()],
        ..ModbusOptions::default()
    };
    let sim = ModbusSim::start_tcp(scans, opts, "127.0.0.1:0".parse().unwrap()).unwrap();
    let instrument = format!(
        "transport = \"modbus-tcp\"\naddress = \"{}\"\npoll_interval_ms = 5",
        sim.addr.unwrap()
    );
    let cfg = env.config(&instrument, FAST);
    env.run(&cfg, 2, Duration::from_secs(120));
    assert_eq!(
        env.result(1)["part"],
        serde_json::json!({"serial": "SN-MB-5", "source": "device"})
    );
    assert_eq!(
        env.result(2)["part"],
        serde_json::json!({"serial": null, "source": "device"})
    );
    let log = env.log();
    assert!(
        log.contains("serial block (input 24-39) of grid 2") && log.contains("printable"),
        "{log}"
    );
    sim.stop();
}

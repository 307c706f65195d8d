//! Pins every published output of one scan, byte for byte, against files in
//! `tests/golden/`: result.json, points.csv, scan.csv, grid.json, the QIF
//! document and the AQDEF file of the daemon and of `freeformd process`, the
//! MQTT summary the daemon queues, and the PLC register image. Written before the service
//! side was reorganised into layers, so the reorganisation is checked to
//! change no output.
//!
//! What legitimately varies between runs is masked before comparing: wall
//! clock times (ISO timestamps, `*_ms` epoch fields, `timings_ms`), the
//! temporary directory, the pseudo-terminal path and the loopback ports.
//! Everything else must match exactly. Floating-point digits are the same
//! on the same machine (fixed-order parallel sums); on a machine whose SIMD
//! kernels differ the last digits may not be, so unless
//! `FREEFORMD_GOLDEN_EXACT=1` a numeric token may differ by 1e-9 relative
//! (the skeleton of every file must still be identical).
//!
//! `FREEFORMD_GOLDEN_BLESS=1 cargo test --test golden` rewrites the files.

mod common;

use cmm_sim::serial::{SerialOptions, SerialSim};
use common::{assert_schema, assert_summary, bin, free_port, small, validate_qif, Env};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden")
}

/// Replaces every run of `s` shaped like `shape` (`d` a digit, any other
/// byte itself) by `mask`.
fn mask_shape(s: &str, shape: &[u8], mask: &str) -> String {
    let b = s.as_bytes();
    let mut out = String::with_capacity(s.len());
    let mut k = 0;
    while k < b.len() {
        let fits = k + shape.len() <= b.len()
            && shape.iter().enumerate().all(|(n, &c)| {
                let x = b[k + n];
                if c == b'd' {
                    x.is_ascii_digit()
                } else {
                    x == c
                }
            });
        if fits {
            out.push_str(mask);
            k += shape.len();
        } else {
            let ch = s[k..].chars().next().unwrap();
            out.push(ch);
            k += ch.len_utf8();
        }
    }
    out
}

/// Replaces each ISO-8601 millisecond timestamp by `<TIME>`.
fn mask_timestamps(s: &str) -> String {
    mask_shape(s, b"dddd-dd-ddTdd:dd:dd.dddZ", "<TIME>")
}

/// Replaces each AQDEF date and time (`DD.MM.YYYY/HH:MM:SS`) by
/// `<DFQ-TIME>`.
fn mask_dfq_times(s: &str) -> String {
    mask_shape(s, b"dd.dd.dddd/dd:dd:dd", "<DFQ-TIME>")
}

/// The text of a file freeformd writes: UTF-8, or ISO 8859-1 for the
/// AQDEF file.
fn read_text(path: &Path) -> String {
    let bytes = std::fs::read(path).unwrap();
    if path.extension().is_some_and(|x| x == "dfq") {
        bytes.iter().map(|&b| b as char).collect()
    } else {
        String::from_utf8(bytes).unwrap()
    }
}

/// Masks the number on lines that carry run-dependent values: inside a
/// `"timings_ms": {` block, and `"…_ms": <epoch>` fields.
fn mask_lines(s: &str) -> String {
    let mut out = String::new();
    let mut in_timings = false;
    for line in s.split_inclusive('\n') {
        let t = line.trim_start();
        let masked = if in_timings {
            if t.starts_with('}') {
                in_timings = false;
                None
            } else {
                Some(mask_value(line))
            }
        } else if t.starts_with("\"timings_ms\": {") {
            in_timings = true;
            None
        } else if t.starts_with("\"started_ms\"") || t.starts_with("\"ended_ms\"") {
            Some(mask_value(line))
        } else {
            None
        };
        out.push_str(masked.as_deref().unwrap_or(line));
    }
    out
}

fn mask_value(line: &str) -> String {
    let (key, rest) = line.split_once(':').unwrap();
    let comma = if rest.trim_end().ends_with(',') {
        ","
    } else {
        ""
    };
    let nl = if line.ends_with('\n') { "\n" } else { "" };
    format!("{key}: 0{comma}{nl}")
}

struct Masks {
    replace: Vec<(String, String)>,
}

impl Masks {
    fn apply(&self, s: &str) -> String {
        let mut s = s.to_string();
        for (from, to) in &self.replace {
            s = s.replace(from.as_str(), to);
        }
        mask_lines(&mask_dfq_times(&mask_timestamps(&s)))
    }
}

/// Splits text into (skeleton, numbers): every numeric token replaced by `#`.
fn numeric_skeleton(s: &str) -> (String, Vec<f64>) {
    let mut skel = String::new();
    let mut nums = Vec::new();
    let b = s.as_bytes();
    let mut k = 0;
    while k < b.len() {
        let starts_number =
            b[k].is_ascii_digit() || (b[k] == b'-' && k + 1 < b.len() && b[k + 1].is_ascii_digit());
        let after_word = k > 0 && (b[k - 1].is_ascii_alphanumeric() || b[k - 1] == b'_');
        if starts_number && !after_word {
            let start = k;
            k += 1;
            while k < b.len()
                && (b[k].is_ascii_digit()
                    || b[k] == b'.'
                    || b[k] == b'e'
                    || b[k] == b'E'
                    || ((b[k] == b'-' || b[k] == b'+') && matches!(b[k - 1], b'e' | b'E')))
            {
                k += 1;
            }
            match s[start..k].parse::<f64>() {
                Ok(x) => {
                    skel.push('#');
                    nums.push(x);
                }
                Err(_) => skel.push_str(&s[start..k]),
            }
        } else {
            let ch = s[k..].chars().next().unwrap();
            skel.push(ch);
            k += ch.len_utf8();
        }
    }
    (skel, nums)
}

fn check(name: &str, actual: &str) {
    let path = golden_dir().join(name);
    if std::env::var_os("FREEFORMD_GOLDEN_BLESS").is_some() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, actual).unwrap();
        return;
    }
    let expected = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e} (bless with FREEFORMD_GOLDEN_BLESS=1)",
            path.display()
        )
    });
    if expected == actual {
        return;
    }
    let exact = std::env::var_os("FREEFORMD_GOLDEN_EXACT").is_some();
    let (se, ne) = numeric_skeleton(&expected);
    let (sa, na) = numeric_skeleton(actual);
    let first_diff = expected
        .lines()
        .zip(actual.lines())
        .enumerate()
        .find(|(_, (e, a))| e != a)
        .map(|(n, (e, a))| format!("line {}:\n  golden: {e}\n  now:    {a}", n + 1))
        .unwrap_or_else(|| "the files differ in length".into());
    assert!(
        !exact && se == sa,
        "{name} differs from its golden copy at {first_diff}"
    );
    for (k, (e, a)) in ne.iter().zip(&na).enumerate() {
        let tol = 1e-9 * e.abs().max(a.abs()).max(1e-300);
        assert!(
            (e - a).abs() <= tol,
            "{name}: number {k} is {a}, golden {e} ({first_diff})"
        );
    }
}

/// Reads input registers 0..66 with a hand-built Modbus TCP request.
fn read_registers(addr: &str) -> Option<Vec<u16>> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    let mut req = vec![0x00, 0x07, 0, 0, 0, 6, 1, 4];
    req.extend_from_slice(&0u16.to_be_bytes());
    req.extend_from_slice(&66u16.to_be_bytes());
    s.write_all(&req).ok()?;
    let mut hdr = [0u8; 9];
    s.read_exact(&mut hdr).ok()?;
    let mut body = vec![0u8; hdr[8] as usize];
    s.read_exact(&mut body).ok()?;
    Some(
        body.chunks(2)
            .map(|c| u16::from_be_bytes([c[0], c[1]]))
            .collect(),
    )
}

/// `on_warning = "pass"`: the 0.8 mm cut-off spans 1.3 node spacings of
/// this small scan, a warning that the filter is invalid there, which by
/// default makes the verdict NOT_EVALUATED; the files pin the FAIL path.
const EXTRA: &str = "[fit]\ncontrol_points = [8, 8]\n\n[filter]\ncutoffs_mm = [0.8, 2.5]\n\n\
[tolerance]\nfit_rms_max_mm = 1.0\nform_max_abs_mm = 0.004\non_warning = \"pass\"\n\n[[tolerance.filter]]\ncutoff_mm = 0.8\n\
roughness = { Sq_max_mm = 0.01, Sa_max_mm = 0.00001 }\n\n[qif]\n\n[aqdef]\npart_number = \"GOLDEN-1\"\n";

#[test]
fn one_scan_gives_the_pinned_files_messages_and_registers() {
    let env = Env::new("golden");
    let scan = small(12, 11, 41);
    let plc = format!("127.0.0.1:{}", free_port());
    // No broker listens here: the MQTT summary stays in the outbox.
    let mqtt_port = free_port();
    let opts = SerialOptions {
        acks: true,
        linger: true,
        ..SerialOptions::default()
    };
    let sim = SerialSim::start(vec![scan.clone()], opts).unwrap();
    let extra = format!(
        "{EXTRA}\n[plc]\nlisten = \"{plc}\"\nword_order = \"CDAB\"\n\n[mqtt]\nhost = \"127.0.0.1\"\nport = {mqtt_port}\n"
    );
    let instrument = format!(
        "transport = \"serial\"\npath = \"{}\"\nack = \"cumulative\"",
        sim.path().display()
    );
    let cfg = env.config(&instrument, &extra);
    let mut d = env.spawn(&cfg, 99);
    let mut regs = None;
    env.wait_until(
        Duration::from_secs(60),
        "no result in the registers",
        || {
            regs = read_registers(&plc).filter(|r| r[5] == 1);
            regs.is_some()
        },
    );
    env.stop(&mut d);
    let pty = sim.path();
    sim.stop().unwrap();

    let masks = Masks {
        replace: vec![
            (env.dir.display().to_string(), "$DIR".into()),
            (pty.display().to_string(), "$PTY".into()),
            (plc.clone(), "$PLC".into()),
            (format!(": {mqtt_port}"), ": $MQTT_PORT".into()),
            (format!(" = {mqtt_port}"), " = $MQTT_PORT".into()),
        ],
    };
    let dir = env.grid_dir(1);
    for f in [
        "result.json",
        "points.csv",
        "scan.csv",
        "grid.json",
        "result.qif",
        "result.dfq",
    ] {
        let text = read_text(&dir.join(f));
        check(&format!("daemon/{f}"), &masks.apply(&text));
    }
    validate_qif(&dir.join("result.qif"));
    assert_schema("result-file", &env.result(1));
    let status: serde_json::Value =
        serde_json::from_slice(&std::fs::read(env.dir.join("state/cmm-t/status.json")).unwrap())
            .unwrap();
    assert_schema("status-file", &status);
    let outbox = env.dir.join("state/cmm-t/outbox/mqtt");
    let entries: Vec<_> = std::fs::read_dir(&outbox)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".json"))
        .collect();
    assert_eq!(entries.len(), 1, "one queued MQTT message");
    let entry: serde_json::Value =
        serde_json::from_slice(&std::fs::read(entries[0].path()).unwrap()).unwrap();
    // The MQTT payload is the summary as serialised by the sink.
    assert_summary(&entry["summary"]);
    let payload = serde_json::to_string(&entry["summary"]).unwrap();
    check("daemon/mqtt-result.json", &(masks.apply(&payload) + "\n"));
    // Registers 2..4 are the uptime and 4 the state: run-dependent.
    let mut r = regs.unwrap();
    r[2] = 0;
    r[3] = 0;
    r[4] = 0;
    let text: String = r
        .chunks(6)
        .map(|c| {
            c.iter()
                .map(|w| format!("{w:04x}"))
                .collect::<Vec<_>>()
                .join(" ")
                + "\n"
        })
        .collect();
    check("daemon/plc-registers.txt", &text);

    // `freeformd process` of the stored scan, with the same config.
    let out = env.dir.join("process-out");
    let o = Command::new(bin())
        .args(["process"])
        .arg(dir.join("scan.csv"))
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in ["result.json", "points.csv", "result.qif", "result.dfq"] {
        let text = read_text(&out.join(f));
        check(&format!("process/{f}"), &masks.apply(&text));
    }
    validate_qif(&out.join("result.qif"));
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("result.json")).unwrap()).unwrap();
    assert_schema("result-file", &r);
    let stdout = String::from_utf8_lossy(&o.stdout);
    check("process/summary.txt", &masks.apply(&stdout));
}

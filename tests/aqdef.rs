//! The Q-DAS AQDEF file (DFQ) written with `[aqdef]`: its structure and
//! every value against result.json (read here byte by byte), the same file
//! read by the independent Python reader `aqdefreader` (PyPI; .ci/run
//! installs it), and its queued delivery by the daemon into an import
//! folder.

mod common;

use cmm_sim::serial::{SerialOptions, SerialSim};
use common::{serial_instrument, small, Env};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

const BASE: &str = "[fit]\ncontrol_points = [7, 7]\n[filter]\ncutoffs_mm = [0.5, 1.0]\n[plots]\nenabled = false\n[tolerance]\nfit_rms_max_mm = 0.1\nform_max_abs_mm = 1e-6\n[[tolerance.filter]]\ncutoff_mm = 0.5\nroughness = { Sq_max_mm = 0.01, Sa_max_mm = 1e-7 }\n[[tolerance.filter]]\ncutoff_mm = 1.0\nwaviness.Sz_max_mm = 0.05\n";

/// `freeformd process` with `BASE` and the `[aqdef]` table `aqdef`:
/// the output directory and result.json.
fn run_process(name: &str, aqdef: &str) -> (PathBuf, serde_json::Value) {
    let (dir, r) = common::process_in(
        &format!("aqdef-{name}"),
        &common::textured_rows(&[]),
        &format!("{BASE}{aqdef}"),
    );
    (dir.join("out"), r)
}

/// A DFQ file as lines: `(field, index, value)` for K lines, and the value
/// lines as characteristics × fields.
struct Dfq {
    fields: Vec<(String, Option<usize>, String)>,
    values: Vec<Vec<Vec<String>>>,
}

impl Dfq {
    /// Parses ISO 8859-1 bytes; every line must end with CR LF.
    fn parse(bytes: &[u8]) -> Dfq {
        let text: String = bytes.iter().map(|&b| b as char).collect();
        assert!(text.ends_with("\r\n"), "the last line ends with CR LF");
        let mut fields = Vec::new();
        let mut values = Vec::new();
        for line in text.strip_suffix("\r\n").unwrap().split("\r\n") {
            assert!(!line.contains('\n') && !line.contains('\r'), "{line:?}");
            if line.starts_with('K') {
                let (code, value) = line.split_once(' ').unwrap_or((line, ""));
                let (field, index) = match code.split_once('/') {
                    Some((f, i)) => (f.to_string(), Some(i.parse().unwrap())),
                    None => (code.to_string(), None),
                };
                assert!(
                    field.len() == 5 && field[1..].bytes().all(|c| c.is_ascii_digit()),
                    "{field}"
                );
                fields.push((field, index, value.to_string()));
            } else {
                values.push(
                    line.split('\u{0f}')
                        .map(|v| v.split('\u{14}').map(str::to_string).collect())
                        .collect(),
                );
            }
        }
        Dfq { fields, values }
    }

    fn get(&self, field: &str, index: Option<usize>) -> Option<&str> {
        self.fields
            .iter()
            .find(|(f, i, _)| f == field && *i == index)
            .map(|(_, _, v)| v.as_str())
    }
}

/// One expected characteristic: (K2001, K2002, upper limit, unit mm, value
/// in result.json).
type Expected = (
    String,
    String,
    Option<f64>,
    Option<&'static str>,
    Option<f64>,
);

/// What the test configuration makes a characteristic of.
fn expected(r: &serde_json::Value, all: bool) -> Vec<Expected> {
    let f = |v: &serde_json::Value| v.as_f64();
    let mut out = vec![
        (
            "FORM".to_string(),
            "form max |residual|".to_string(),
            Some(1e-6),
            Some("mm"),
            f(&r["fit"]["max_abs"]),
        ),
        (
            "100".into(),
            "Passungs-RMS (Fläche)".into(),
            Some(0.1),
            Some("mm"),
            f(&r["fit"]["rms"]),
        ),
    ];
    let limit = |c: &str, comp: &str, p: &str| match (c, comp, p) {
        ("0.5", "roughness", "Sa") => Some(1e-7),
        ("0.5", "roughness", "Sq") => Some(0.01),
        ("1", "waviness", "Sz") => Some(0.05),
        _ => None,
    };
    for (k, c) in ["0.5", "1"].iter().enumerate() {
        for comp in ["roughness", "waviness"] {
            for p in [
                "Sa", "Sq", "Sp", "Sv", "Sz", "Ssk", "Sku", "Sdq", "Sdr", "Sk", "Spk", "Svk",
                "Smr1", "Smr2", "Sxp", "Vmp", "Vmc", "Vvc", "Vvv",
            ] {
                let l = limit(c, comp, p);
                if l.is_none() && !all {
                    continue;
                }
                let code = format!("{}-{p}-{c}", &comp[..1].to_uppercase());
                out.push((
                    code,
                    format!("{comp} {p} at {c} mm"),
                    l,
                    // ISO 25178-2's units, in the parameters' own words.
                    match p {
                        "Ssk" | "Sku" | "Sdq" => None,
                        "Sdr" | "Smr1" | "Smr2" => Some("%"),
                        "Vmp" | "Vmc" | "Vvc" | "Vvv" => Some("mm³/mm²"),
                        _ => Some("mm"),
                    },
                    f(&r["filters"][k][comp][p]),
                ));
            }
        }
    }
    out
}

const AQDEF: &str = "[aqdef]\npart_number = \"4711-A\"\npart_description = \"Gehäuse, Freiformfläche\"\n[aqdef.characteristics.\"fit RMS\"]\nnumber = \"100\"\ndescription = \"Passungs-RMS (Fläche)\"\n";

/// Checks `dfq` against result.json `r`; `all`: `all_parameters`.
fn check_against_result(dfq: &Dfq, r: &serde_json::Value, all: bool) {
    let want = expected(r, all);
    assert_eq!(
        dfq.get("K0100", None),
        Some(want.len().to_string().as_str())
    );
    assert_eq!(dfq.get("K1001", None), Some("4711-A"));
    assert_eq!(dfq.get("K1002", None), Some("Gehäuse, Freiformfläche"));
    for (k, (number, description, limit, unit, _)) in want.iter().enumerate() {
        let i = Some(k + 1);
        assert_eq!(dfq.get("K2001", i), Some(number.as_str()));
        assert_eq!(dfq.get("K2002", i), Some(description.as_str()));
        assert_eq!(dfq.get("K2004", i), Some("0"), "a variable characteristic");
        assert_eq!(dfq.get("K2022", i), Some("6"));
        let upper = dfq.get("K2111", i).map(|v| v.parse::<f64>().unwrap());
        assert_eq!(upper, *limit, "{number}");
        assert_eq!(dfq.get("K2101", i), limit.map(|_| "0"), "{number}");
        assert_eq!(dfq.get("K2110", i), None, "only upper limits");
        assert_eq!(dfq.get("K2142", i), *unit, "{number}");
    }
    assert_eq!(dfq.get("K2001", Some(want.len() + 1)), None);
    // One value line: one value per characteristic, equal to result.json,
    // attribute 0, date and time as DD.MM.YYYY/HH:MM:SS.
    assert_eq!(dfq.values.len(), 1);
    let line = &dfq.values[0];
    assert_eq!(line.len(), want.len());
    for (fields, (number, _, _, _, value)) in line.iter().zip(&want) {
        assert_eq!(fields.len(), 3, "{number}: value, attribute, date/time");
        let v: f64 = fields[0].parse().unwrap();
        assert_eq!(Some(v), *value, "{number}");
        assert_eq!(fields[1], "0");
        let d = fields[2].as_bytes();
        assert!(
            d.len() == 19 && d[2] == b'.' && d[5] == b'.' && d[10] == b'/' && d[13] == b':',
            "{}",
            fields[2]
        );
    }
}

#[test]
fn a_dfq_has_one_characteristic_per_limit_with_the_values_of_result_json() {
    let (out, r) = run_process("limits", AQDEF);
    let bytes = std::fs::read(out.join("result.dfq")).unwrap();
    // ISO 8859-1: ä is one byte.
    assert!(bytes.windows(4).any(|w| w == b"Geh\xe4"));
    let dfq = Dfq::parse(&bytes);
    check_against_result(&dfq, &r, false);
    // `process` has no grid: no part ident and no instrument.
    assert_eq!(dfq.get("K0014", Some(1)), None);
    assert_eq!(dfq.get("K2401", Some(1)), None);
    let _ = std::fs::remove_dir_all(out.parent().unwrap());
}

#[test]
fn all_parameters_makes_every_reported_number_a_characteristic() {
    let table = AQDEF.replace("[aqdef]\n", "[aqdef]\nall_parameters = true\n");
    let (out, r) = run_process("all", &table);
    let dfq = Dfq::parse(&std::fs::read(out.join("result.dfq")).unwrap());
    check_against_result(&dfq, &r, true);
    // Form, fit RMS, and 19 areal parameters of two components at two cut-offs.
    assert_eq!(dfq.get("K0100", None), Some("78"));
    let _ = std::fs::remove_dir_all(out.parent().unwrap());
}

/// What `aqdefreader` read from `path` (tests/aqdef_reader.py).
fn read_with_aqdefreader(path: &Path) -> serde_json::Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/aqdef_reader.py");
    let o = Command::new("python3")
        .arg(&script)
        .arg(path)
        .output()
        .unwrap_or_else(|e| panic!("cannot run python3 ({e}); the AQDEF reader test needs it"));
    assert!(
        o.status.code() != Some(3),
        "the independent AQDEF reader is missing ({}): install it with `python3 -m pip install aqdefreader pandas python-dateutil 'chardet<6'` (.ci/run does)",
        String::from_utf8_lossy(&o.stderr).trim()
    );
    assert!(
        o.status.success(),
        "aqdefreader failed on {}: {}",
        path.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn the_aqdefreader_package_reads_the_numbers_of_result_json() {
    for (name, all) in [("reader", false), ("reader-all", true)] {
        let table = if all {
            AQDEF.replace("[aqdef]\n", "[aqdef]\nall_parameters = true\n")
        } else {
            AQDEF.to_string()
        };
        let (out, r) = run_process(name, &table);
        let dfq = Dfq::parse(&std::fs::read(out.join("result.dfq")).unwrap());
        let read = read_with_aqdefreader(&out.join("result.dfq"));
        let parts = read["parts"].as_array().unwrap();
        assert_eq!(parts.len(), 1);
        assert_eq!(parts[0]["part_number"], "4711-A");
        assert_eq!(parts[0]["K1002"], "Gehäuse, Freiformfläche");
        let chars = parts[0]["characteristics"].as_array().unwrap();
        let want = expected(&r, all);
        assert_eq!(chars.len(), want.len());
        // The time the file states, as the reader should see it.
        let stamp = &dfq.values[0][0][2];
        let (d, m, y, time) = (&stamp[0..2], &stamp[3..5], &stamp[6..10], &stamp[11..]);
        let iso = format!("{y}-{m}-{d}T{time}");
        // aqdefreader parses dates with dateutil's month-first default, so
        // a day up to 12 comes back as the month: accept that swap only.
        let swapped = format!("{y}-{d}-{m}T{time}");
        for (c, (number, description, limit, unit, value)) in chars.iter().zip(&want) {
            let f = &c["fields"];
            assert_eq!(f["K2001"], number.as_str());
            assert_eq!(f["K2002"], description.as_str());
            assert_eq!(f["K2004"], "0");
            let upper = f["K2111"].as_str().map(|v| v.parse::<f64>().unwrap());
            assert_eq!(upper, *limit, "{number}");
            assert_eq!(f["K2142"].as_str(), *unit, "{number}");
            let m = c["measurements"].as_array().unwrap();
            assert_eq!(m.len(), 1, "{number}: one measured value");
            assert_eq!(m[0]["value"].as_f64(), *value, "{number}");
            assert_eq!(m[0]["attribute"], 0);
            let t = m[0]["datetime"].as_str().unwrap();
            assert!(t == iso || (t == swapped && d <= "12"), "{t} for {stamp}");
        }
        let _ = std::fs::remove_dir_all(out.parent().unwrap());
    }
}

#[test]
fn the_daemon_copies_each_dfq_into_the_import_folder_once_the_folder_is_there() {
    let env = Env::new("aqdef-sink");
    // The import folder does not exist yet (an unmounted share): the DFQ
    // stays queued until it does.
    let import = env.dir.join("qdas-import");
    let opts = SerialOptions {
        acks: true,
        linger: true,
        ..SerialOptions::default()
    };
    let sim = SerialSim::start(vec![small(12, 11, 41)], opts).unwrap();
    let extra = format!(
        "[fit]\ncontrol_points = [8, 8]\n[filter]\ncutoffs_mm = [0.8]\n[tolerance]\nfit_rms_max_mm = 1.0\n[aqdef]\npart_number = \"P-1\"\ndir = \"{}\"\n",
        import.display()
    );
    let cfg = env.config(&serial_instrument(&sim, true), &extra);
    let mut d = env.spawn(&cfg, 99);
    let outbox = env.dir.join("state/cmm-t/outbox/aqdef");
    let queued = || common::files_ending(&outbox, ".json").len();
    env.wait_until(Duration::from_secs(60), "no result for grid 1", || {
        env.grid_dir(1).join("result.json").exists()
    });
    env.wait_until(Duration::from_secs(20), "the DFQ is not queued", || {
        queued() == 1
    });
    // status.json says why it waits.
    let status = env.dir.join("state/cmm-t/status.json");
    env.wait_until(
        Duration::from_secs(20),
        "status.json never names the failing folder",
        || {
            std::fs::read_to_string(&status)
                .is_ok_and(|s| s.contains("\"failing\"") && s.contains("qdas-import"))
        },
    );
    std::fs::create_dir_all(&import).unwrap();
    let target = import.join("cmm-t-1-result.dfq");
    env.wait_until(
        Duration::from_secs(60),
        "the DFQ never reached the import folder",
        || target.exists() && queued() == 0,
    );
    env.stop(&mut d);
    sim.stop().unwrap();
    // The copy is the result directory's file, whole; no temporary is left.
    let copy = std::fs::read(&target).unwrap();
    assert_eq!(
        copy,
        std::fs::read(env.grid_dir(1).join("result.dfq")).unwrap()
    );
    let names: Vec<String> = std::fs::read_dir(&import)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["cmm-t-1-result.dfq"]);
    let dfq = Dfq::parse(&copy);
    assert_eq!(dfq.get("K1001", None), Some("P-1"));
    assert_eq!(
        dfq.get("K0014", Some(1)),
        Some("1"),
        "the part ident is the grid"
    );
    assert_eq!(dfq.get("K2401", Some(1)), Some("cmm-t"), "the instrument");
    assert_eq!(dfq.get("K2402", Some(1)), Some("CMM CMM01"));
    let r = env.result(1);
    let rms: f64 = dfq.values[0][0][0].parse().unwrap();
    assert_eq!(Some(rms), r["fit"]["rms"].as_f64());
    // The date and time are the grid's end, in UTC.
    let ended = r["ended"].as_str().unwrap();
    let want = format!(
        "{}.{}.{}/{}",
        &ended[8..10],
        &ended[5..7],
        &ended[0..4],
        &ended[11..19]
    );
    assert_eq!(dfq.values[0][0][2], want);

    // `replay` without a daemon: a result directory without its DFQ gets
    // it again from result.json (the same bytes), and the copy goes into
    // the folder at once.
    std::fs::remove_file(&target).unwrap();
    std::fs::remove_file(env.grid_dir(1).join("result.dfq")).unwrap();
    let o = Command::new(common::bin())
        .args(["replay", "--config", cfg.to_str().unwrap()])
        .arg(env.grid_dir(1))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("AQDEF file regenerated"), "{stdout}");
    assert!(stdout.contains("copied 1 AQDEF file(s)"), "{stdout}");
    assert_eq!(std::fs::read(&target).unwrap(), copy);
    assert_eq!(queued(), 0);
}

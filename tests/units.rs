//! Units from one place: every areal parameter of one result, limited in
//! `[tolerance]`, walked through every consumer — `freeformd history` (its
//! column and its statistics), the web API's tables and trends, the
//! summary every sink sends, the PLC registers (the parameters they hold,
//! read over Modbus TCP), the DFQ and the QIF (validated by xmllint) — and
//! compared with result.json. The expected numbers and symbols are the
//! test's own table (heights mm shown as µm, volumes mm³/mm² as µm³/µm²,
//! Sdr and the material ratios %, Ssk, Sku and Sdq dimensionless), not
//! the program's.

mod common;

use common::{bin, free_port, textured_rows, wait};
use freeformd::areal::Parameter;
use serde_json::Value;
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const CUTOFF: f64 = 0.8;
const COMPONENTS: [&str; 2] = ["roughness", "waviness"];

/// The symbol people read and the factor from result.json's value, by the
/// test's own table.
fn shown(p: Parameter) -> (Option<&'static str>, f64) {
    use Parameter::*;
    match p {
        Sa | Sq | Sp | Sv | Sz | Sk | Spk | Svk | Sxp => (Some("µm"), 1e3),
        Ssk | Sku | Sdq => (None, 1.0),
        Sdr | Smr1 | Smr2 => (Some("%"), 1.0),
        Vmp | Vmc | Vvc | Vvv => (Some("µm³/µm²"), 1e3),
    }
}

/// The limit key of `p` in `[tolerance]` (Ssk and Sku have none).
fn limit_key(p: Parameter) -> Option<String> {
    use Parameter::*;
    let suffix = match p {
        Ssk | Sku => return None,
        Sdq => "",
        Sdr | Smr1 | Smr2 => "_percent",
        Vmp | Vmc | Vvc | Vvv => "_mm3_per_mm2",
        _ => "_mm",
    };
    Some(format!("{}_max{suffix}", p.as_str()))
}

/// A daemon-shaped configuration whose `[tolerance]` limits every
/// parameter that has a limit, of both components, at twice `values`
/// (so the result passes), with the QIF and DFQ written.
fn config_text(dir: &Path, limits: &str) -> String {
    format!(
        "[instrument]\nname = \"cmm-t\"\ntransport = \"folder\"\n\
         [folder]\npath = \"{}\"\n\
         [output]\ndir = \"{}\"\n[state]\ndir = \"{}\"\n[plots]\nenabled = false\n\
         [fit]\ncontrol_points = [5, 5]\n[filter]\ncutoffs_mm = [{CUTOFF}]\n\
         [qif]\nfile = \"result.qif\"\n[aqdef]\nall_parameters = true\n\
         [tolerance]\nmin_coverage = 0.5\non_warning = \"pass\"\n{limits}",
        dir.join("inbox").display(),
        dir.join("results").display(),
        dir.join("state").display()
    )
}

fn limits_of(result: &Value) -> String {
    let mut t = format!("[[tolerance.filter]]\ncutoff_mm = {CUTOFF}\n");
    for c in COMPONENTS {
        let params = &result["filters"][0][c];
        let keys: Vec<String> = Parameter::ALL
            .into_iter()
            .filter_map(|p| {
                let v = params[p.as_str()].as_f64().unwrap();
                limit_key(p).map(|k| format!("{k} = {}", 2.0 * v.abs().max(1e-9)))
            })
            .collect();
        t.push_str(&format!("{c} = {{ {} }}\n", keys.join(", ")));
    }
    t
}

/// `freeformd process` of the textured scan into `<results>/cmm-t/1`,
/// with every parameter limited: the directory, the configuration and
/// result.json.
fn one_result(name: &str) -> (PathBuf, PathBuf, Value) {
    let dir = std::env::temp_dir().join(format!("freeformd-units-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("results").join("cmm-t")).unwrap();
    std::fs::create_dir_all(dir.join("inbox")).unwrap();
    std::fs::write(dir.join("scan.csv"), textured_rows(&[])).unwrap();
    let cfg = dir.join("cmm.toml");
    let process = |cfg: &Path| {
        let out = dir.join("results").join("cmm-t").join("1");
        let o = Command::new(bin())
            .arg("process")
            .arg(dir.join("scan.csv"))
            .arg("--out")
            .arg(&out)
            .arg("--config")
            .arg(cfg)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let text = std::fs::read_to_string(out.join("result.json")).unwrap();
        serde_json::from_str::<Value>(&text).unwrap()
    };
    // A first pass finds the values, the second limits each at twice it.
    std::fs::write(&cfg, config_text(&dir, "form_max_abs_mm = 1.0\n")).unwrap();
    let first = process(&cfg);
    std::fs::write(&cfg, config_text(&dir, &limits_of(&first))).unwrap();
    let r = process(&cfg);
    assert_eq!(r["verdict"]["status"], "PASS", "{}", r["verdict"]);
    assert_eq!(r["verdict"]["checks"].as_array().unwrap().len(), 2 * 17);
    (dir, cfg, r)
}

/// result.json's value of `p` of component `c` at the cut-off.
fn stored(r: &Value, c: &str, p: Parameter) -> f64 {
    r["filters"][0][c][p.as_str()].as_f64().unwrap()
}

/// `v` as the test expects people to read it: four decimals of the shown
/// value and the symbol.
fn expected(p: Parameter, v: f64) -> String {
    let (sym, scale) = shown(p);
    let n = format!("{:.4}", v * scale);
    sym.map_or(n.clone(), |s| format!("{n} {s}"))
}

#[test]
fn history_shows_every_parameter_in_its_unit_with_its_statistics() {
    let (_dir, cfg, r) = one_result("history");
    for c in COMPONENTS {
        for p in Parameter::ALL {
            let o = Command::new(bin())
                .args(["history", "--config", cfg.to_str().unwrap()])
                .args(["--param", p.as_str(), "--cutoff", "0.8", "--component", c])
                .output()
                .unwrap();
            let out = String::from_utf8_lossy(&o.stdout);
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            let v = stored(&r, c, p);
            let (sym, scale) = shown(p);
            let head = format!(
                "{c} {} 0.8 mm{}",
                p.as_str(),
                sym.map_or(String::new(), |s| format!(" ({s})"))
            );
            // The series column comes last but for the part's.
            let columns = out.lines().next().unwrap().trim_end();
            assert!(columns.ends_with(&format!("{head}  part")), "{head}\n{out}");
            let row = out.lines().nth(1).unwrap();
            let number = format!("{:.4}", v * scale);
            let cell = row.split_whitespace().rev().nth(1);
            assert_eq!(cell, Some(number.as_str()), "{p:?} {c}\n{out}");
            // One value: its mean is the value, σ needs two.
            let stats = format!(
                "{c} {} at 0.8 mm: n = 1, mean = {}, σ = - (needs two values)",
                p.as_str(),
                expected(p, v)
            );
            assert!(out.contains(&stats), "{stats}\n{out}");
            if limit_key(p).is_some() {
                let usl = 2.0 * v.abs().max(1e-9);
                let limits = format!("USL = {}", expected(p, usl));
                assert!(out.contains(&limits), "{limits}\n{out}");
            }
        }
    }
}

/// `unit` of the API as the test's table says it: the stored symbol, the
/// shown one and the factor.
fn assert_unit(p: Parameter, unit: &Value, what: &str) {
    let (sym, scale) = shown(p);
    let stored = match sym {
        Some("µm") => Some("mm"),
        Some("µm³/µm²") => Some("mm³/mm²"),
        other => other,
    };
    assert_eq!(unit["symbol"].as_str(), stored, "{what} {p:?}: {unit}");
    assert_eq!(unit["shown"].as_str(), sym, "{what} {p:?}: {unit}");
    assert_eq!(unit["scale"].as_f64(), Some(scale), "{what} {p:?}: {unit}");
}

/// GET `path` from 127.0.0.1:`port`: the JSON body of a 200 reply.
fn get_json(port: u16, path: &str) -> Value {
    common::http::get(port, path, "").json()
}

/// The daemon of `cfg` (an empty watched folder: it measures nothing)
/// serving the web API on a free port, once it answers.
fn serve(dir: &Path, cfg: &Path) -> (std::process::Child, u16) {
    let port = free_port();
    let text = std::fs::read_to_string(cfg).unwrap();
    std::fs::write(
        cfg,
        format!("{text}\n[http]\nlisten = \"127.0.0.1:{port}\"\n"),
    )
    .unwrap();
    let log = std::fs::File::create(dir.join("daemon.log")).unwrap();
    let child = Command::new(bin())
        .args(["run", "--config", cfg.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while TcpStream::connect(("127.0.0.1", port)).is_err() {
        let log = std::fs::read_to_string(dir.join("daemon.log")).unwrap_or_default();
        assert!(t0.elapsed() < Duration::from_secs(60), "no web API\n{log}");
        std::thread::sleep(Duration::from_millis(20));
    }
    (child, port)
}

#[test]
fn the_api_the_summary_and_the_trends_give_every_parameter_with_its_unit() {
    let (dir, cfg, r) = one_result("api");
    let (mut daemon, port) = serve(&dir, &cfg);
    let results = get_json(port, "/api/results?last=5");
    let entry = results["results"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["key"] == "1")
        .unwrap_or_else(|| panic!("no result 1: {results}"));
    let summary = get_json(port, "/api/results/1");
    let trends = get_json(port, "/api/trends?last=5");
    for c in COMPONENTS {
        for p in Parameter::ALL {
            let v = stored(&r, c, p);
            // /api/results: the history's value, exactly (SQLite REAL
            // keeps every bit of an f64), with its unit.
            let value = entry["values"]
                .as_array()
                .unwrap()
                .iter()
                .find(|x| x["component"] == c && x["parameter"] == p.as_str())
                .unwrap_or_else(|| panic!("{c} {p:?} not in {entry}"));
            assert_eq!(value["value"].as_f64(), Some(v), "{c} {p:?}");
            assert_unit(p, &value["unit"], "/api/results");
            // /api/results/<key>: the summary every sink sends.
            assert_eq!(
                summary["filters"][0][c][p.as_str()].as_f64(),
                Some(v),
                "{c} {p:?}"
            );
            assert_unit(p, &summary["units"][p.as_str()], "/api/results/1");
            // /api/trends: a trend per limited parameter, in its unit.
            if limit_key(p).is_some() {
                let t = trends["trends"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .find(|t| t["component"] == c && t["parameter"] == p.as_str())
                    .unwrap_or_else(|| panic!("no trend of {c} {p:?}"));
                assert_eq!(t["points"][0]["value"].as_f64(), Some(v), "{c} {p:?}");
                assert_eq!(
                    t["limit"].as_f64(),
                    Some(2.0 * v.abs().max(1e-9)),
                    "{c} {p:?}"
                );
                assert_unit(p, &t["unit"], "/api/trends");
            }
        }
    }
    common::terminate(daemon.id()).unwrap();
    assert_eq!(wait(&mut daemon, Duration::from_secs(20)), Some(0));
}

/// The DFQ of the result: each characteristic's unit (K2142, none for the
/// dimensionless) and value as result.json has them.
#[test]
fn the_dfq_gives_every_parameter_its_unit_and_value() {
    let (dir, _cfg, r) = one_result("dfq");
    let bytes = std::fs::read(dir.join("results/cmm-t/1/result.dfq")).unwrap();
    // ISO 8859-1: each byte is its code point.
    let text: String = bytes.iter().map(|&b| b as char).collect();
    let field = |k: &str, i: usize| {
        text.lines()
            .find_map(|l| l.strip_prefix(&format!("{k}/{i} ")))
            .map(str::to_string)
    };
    let values: Vec<Vec<String>> = text
        .lines()
        .find(|l| l.contains('\u{14}'))
        .unwrap()
        .split('\u{0f}')
        .map(|v| v.split('\u{14}').map(str::to_string).collect())
        .collect();
    let mut seen = 0;
    for (i, v) in values.iter().enumerate() {
        let number = field("K2001", i + 1).unwrap();
        for c in COMPONENTS {
            for p in Parameter::ALL {
                let code = format!("{}-{}-{CUTOFF}", &c[..1].to_uppercase(), p.as_str());
                if number != code {
                    continue;
                }
                seen += 1;
                let (sym, _) = shown(p);
                let stored = match sym {
                    Some("µm") => Some("mm"),
                    Some("µm³/µm²") => Some("mm³/mm²"),
                    other => other,
                };
                assert_eq!(field("K2142", i + 1).as_deref(), stored, "{code}");
                assert_eq!(
                    v[0].parse::<f64>().unwrap(),
                    stored_value(&r, c, p),
                    "{code}"
                );
                assert_eq!(v[1], "0", "{code}: a judged value is valid");
            }
        }
    }
    assert_eq!(seen, 2 * Parameter::ALL.len(), "{text}");
}

fn stored_value(r: &Value, c: &str, p: Parameter) -> f64 {
    stored(r, c, p)
}

/// The unit result.json and the files for machines keep `p` in (the
/// test's table: the shown unit before its scaling), or "dimensionless".
fn stored_unit(p: Parameter) -> &'static str {
    match shown(p).0 {
        Some("µm") => "mm",
        Some("µm³/µm²") => "mm³/mm²",
        Some(other) => other,
        None => "dimensionless",
    }
}

/// Input registers `start..start + count` of the Modbus TCP server at
/// `addr`, by the test's own request and reply framing (FC 04).
fn input_registers(addr: &str, start: u16, count: u16) -> Option<Vec<u16>> {
    use std::io::{Read, Write};
    let mut s = TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    let mut req = vec![0x00, 0x01, 0, 0, 0, 6, 1, 4];
    req.extend_from_slice(&start.to_be_bytes());
    req.extend_from_slice(&count.to_be_bytes());
    s.write_all(&req).ok()?;
    let mut head = [0u8; 9];
    s.read_exact(&mut head).ok()?;
    let mut body = vec![0u8; head[8] as usize];
    s.read_exact(&mut body).ok()?;
    Some(
        body.chunks(2)
            .map(|c| u16::from_be_bytes([c[0], c[1]]))
            .collect(),
    )
}

/// An f64 in four registers, word order ABCD (high word first).
fn f64_abcd(w: &[u16]) -> f64 {
    let bits = w.iter().fold(0u64, |acc, &x| (acc << 16) | u64::from(x));
    f64::from_bits(bits)
}

/// The PLC registers hold the roughness Sq and Sa of each cut-off (docs/
/// plc-map.md, at 22 + 12k and 26 + 12k), in mm as result.json keeps them
/// (scale 1), with the cut-off, the fit RMS and the coverage; the real
/// daemon serves them over Modbus TCP from the result on disk. The slots
/// of cut-offs past the result's read 0.
#[test]
fn the_plc_registers_give_their_parameters_in_result_json_s_unit_and_value() {
    let (dir, cfg, r) = one_result("plc");
    assert_eq!(
        r["parameters"]["units"]["heights"], "mm",
        "result.json's unit"
    );
    let plc = format!("127.0.0.1:{}", free_port());
    let text = std::fs::read_to_string(&cfg).unwrap();
    let plc_table = format!("\n[plc]\nlisten = \"{plc}\"\nword_order = \"ABCD\"\n");
    std::fs::write(&cfg, text + &plc_table).unwrap();
    let (mut daemon, _port) = serve(&dir, &cfg);
    let t0 = Instant::now();
    let regs = loop {
        match input_registers(&plc, 0, 42) {
            Some(regs) if regs[8] != 0 => break regs,
            _ => {
                let log = std::fs::read_to_string(dir.join("daemon.log")).unwrap_or_default();
                assert!(
                    t0.elapsed() < Duration::from_secs(30),
                    "no result in the registers\n{log}"
                );
                std::thread::sleep(Duration::from_millis(20));
            }
        }
    };
    assert_eq!(regs[0], 0x4646, "MAGIC");
    assert_eq!(regs[8], 1, "VERDICT: PASS");
    assert_eq!(regs[9], 1, "N_CUTOFFS");
    // `freeformd process` writes no coverage (a daemon's acquisition
    // does): a value not available is NaN.
    let coverage = f64_abcd(&regs[10..14]);
    match r["coverage"].as_f64() {
        Some(c) => assert_eq!(coverage, c, "COVERAGE"),
        None => assert!(coverage.is_nan(), "COVERAGE {coverage} of no coverage"),
    }
    assert_eq!(f64_abcd(&regs[14..18]), r["fit"]["rms"].as_f64().unwrap());
    // The parameters the registers hold, by the test's own map.
    let held = [
        (22, "roughness", Parameter::Sq),
        (26, "roughness", Parameter::Sa),
    ];
    assert_eq!(f64_abcd(&regs[18..22]), CUTOFF, "CUTOFF_0");
    for (at, c, p) in held {
        assert_eq!(stored_unit(p), "mm", "{p:?}: the registers are in mm");
        let v = f64_abcd(&regs[at..at + 4]);
        assert_eq!(v, stored(&r, c, p), "{c} {p:?} at register {at}");
    }
    // The slots of cut-offs past N_CUTOFFS hold nothing (docs/plc-map.md).
    assert!(regs[30..42].iter().all(|&w| w == 0), "{:?}", &regs[30..42]);
    common::terminate(daemon.id()).unwrap();
    assert_eq!(wait(&mut daemon, Duration::from_secs(20)), Some(0));
}

/// The text of `n`'s child `name` (any namespace).
fn child_text<'a>(n: roxmltree::Node<'a, 'a>, name: &str) -> Option<&'a str> {
    n.children()
        .find(|c| c.tag_name().name() == name)
        .and_then(|c| c.text())
}

/// Each characteristic of the QIF document by its name: (value, the unit
/// its definition's text ends with, the limit), found through the ids
/// measurement → item → nominal → definition.
fn qif_characteristics(doc: &roxmltree::Document) -> Vec<(String, f64, String, Option<f64>)> {
    let by_id: std::collections::HashMap<&str, roxmltree::Node> = doc
        .descendants()
        .filter_map(|n| n.attribute("id").map(|id| (id, n)))
        .collect();
    let follow = |n: roxmltree::Node, link: &str| by_id[child_text(n, link).unwrap()];
    doc.descendants()
        .filter(|n| n.tag_name().name().ends_with("CharacteristicMeasurement"))
        .map(|m| {
            let item = follow(m, "CharacteristicItemId");
            let definition = follow(
                follow(item, "CharacteristicNominalId"),
                "CharacteristicDefinitionId",
            );
            let what = child_text(definition, "WhatToMeasure")
                .or_else(|| child_text(definition, "Description"))
                .unwrap();
            let limit = definition
                .descendants()
                .find(|d| matches!(d.tag_name().name(), "MaxValue" | "RoughnessAverage"))
                .and_then(|d| d.text())
                .map(|t| t.parse::<f64>().unwrap());
            let value = child_text(m, "Value")
                .or_else(|| child_text(m, "RoughnessAverageValue"))
                .unwrap();
            let unit = what.rsplit(", ").next().unwrap().to_string();
            let name = child_text(item, "Name").unwrap().to_string();
            (name, value.parse::<f64>().unwrap(), unit, limit)
        })
        .collect()
}

/// The QIF document of the result validates against the QIF 3.0 XSDs
/// (xmllint), declares mm, and has every parameter of result.json with a
/// limit, each with result.json's value, its unit and its limit; Ssk and
/// Sku, which have no limit, are not in it (docs/formats.md).
#[test]
fn the_qif_gives_every_limited_parameter_its_value_unit_and_limit_and_validates() {
    let (dir, _cfg, r) = one_result("qif");
    let path = dir.join("results/cmm-t/1/result.qif");
    common::validate_qif(&path);
    let text = std::fs::read_to_string(&path).unwrap();
    let doc = roxmltree::Document::parse(&text).unwrap();
    let linear = doc
        .descendants()
        .find(|n| n.tag_name().name() == "LinearUnit")
        .and_then(|n| child_text(n, "UnitName"));
    assert_eq!(linear, Some("mm"), "FileUnits");
    let chars = qif_characteristics(&doc);
    let mut seen = 0;
    for c in COMPONENTS {
        for p in Parameter::ALL {
            let name = format!("{} {c} λc {CUTOFF} mm", p.as_str());
            let found = chars.iter().find(|(n, ..)| *n == name);
            let Some((_, value, unit, limit)) = found else {
                assert!(limit_key(p).is_none(), "{name} is not in the QIF");
                continue;
            };
            assert!(
                limit_key(p).is_some(),
                "{name} has no limit but is in the QIF"
            );
            seen += 1;
            let v = stored(&r, c, p);
            assert_eq!(*value, v, "{name}: the value");
            assert_eq!(unit, stored_unit(p), "{name}: the unit");
            assert_eq!(*limit, Some(2.0 * v.abs().max(1e-9)), "{name}: the limit");
        }
    }
    assert_eq!(seen, 2 * (Parameter::ALL.len() - 2), "{chars:?}");
}

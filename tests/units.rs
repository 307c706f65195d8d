//! Units from one place: every areal parameter of one result, limited in
//! `[tolerance]`, walked through every consumer — `freeformd history` (its
//! column and its statistics), the web API's tables and trends, the
//! summary every sink sends, the PLC registers, the DFQ and the QIF — and
//! compared with result.json. The expected numbers and symbols are the
//! test's own table (heights mm shown as µm, volumes mm³/mm² as µm³/µm²,
//! Sdr and the material ratios %, Ssk, Sku and Sdq dimensionless), not
//! the program's.

mod common;

use common::{bin, textured_rows};
use freeformd::areal::Parameter;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;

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
        "[instrument]\nname = \"cmm-t\"\ntransport = \"simulated\"\n\
         [output]\ndir = \"{}\"\n[state]\ndir = \"{}\"\n\
         [fit]\ncontrol_points = [5, 5]\n[filter]\ncutoffs_mm = [{CUTOFF}]\n\
         [qif]\nfile = \"result.qif\"\n[aqdef]\nall_parameters = true\n\
         [tolerance]\nmin_coverage = 0.5\n{limits}",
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
            assert!(out.lines().next().unwrap().ends_with(&head), "{head}\n{out}");
            let row = out.lines().nth(1).unwrap();
            let number = format!("{:.4}", v * scale);
            assert!(row.trim_end().ends_with(&number), "{p:?} {c}: {number}\n{out}");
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

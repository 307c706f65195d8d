//! The README's first command, as a new user runs it: `config/demo.toml`
//! on the built-in simulated CMM gives one PASS and one FAIL with no
//! warnings, says what it measured, and a second run does not overwrite or
//! shadow the first run's results.

mod common;

use common::{bin, wait};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

/// `config/demo.toml` copied into a fresh directory, so its relative
/// output and state paths land there.
fn demo_dir(name: &str) -> (PathBuf, PathBuf) {
    let dir = std::env::temp_dir().join(format!("freeformd-demo-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("config")).unwrap();
    let cfg = dir.join("config").join("demo.toml");
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("config/demo.toml"),
        &cfg,
    )
    .unwrap();
    (dir, cfg)
}

/// Runs the demo for two scans: (stdout, stderr).
fn run_demo(cfg: &Path) -> (String, String) {
    let mut child = Command::new(bin())
        .args(["run", "--config", cfg.to_str().unwrap(), "--scans", "2"])
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let out = child.stdout.take().unwrap();
    let err = child.stderr.take().unwrap();
    let read = |mut r: Box<dyn std::io::Read + Send>| {
        std::thread::spawn(move || {
            let mut s = String::new();
            let _ = r.read_to_string(&mut s);
            s
        })
    };
    let (o, e) = (read(Box::new(out)), read(Box::new(err)));
    let code = wait(&mut child, Duration::from_secs(300));
    let (o, e) = (o.join().unwrap(), e.join().unwrap());
    assert_eq!(code, Some(0), "{e}");
    (o, e)
}

fn result(dir: &Path, grid: u32) -> serde_json::Value {
    let p = dir.join(format!("demo-output/results/demo-cmm/{grid}/result.json"));
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

#[test]
fn the_demo_gives_one_pass_and_one_fail_without_warnings_and_says_so() {
    let (dir, cfg) = demo_dir("two");
    let (stdout, stderr) = run_demo(&cfg);
    let (first, second) = (result(&dir, 1), result(&dir, 2));
    assert_eq!(first["verdict"]["status"], "PASS", "{stdout}");
    assert_eq!(second["verdict"]["status"], "FAIL", "{stdout}");
    for r in [&first, &second] {
        assert_eq!(r["warnings"], serde_json::json!([]), "{r}");
        for f in r["filters"].as_array().unwrap() {
            assert_eq!(f["warnings"], serde_json::json!([]), "{f}");
        }
    }
    for grid in [1, 2] {
        let out = dir.join(format!("demo-output/results/demo-cmm/{grid}"));
        for want in [
            "residual.png",
            "smooth_0.8.png",
            "rough_0.8.png",
            "surface_3d.png",
        ] {
            assert!(
                out.join(want).is_file(),
                "{want} missing in {}",
                out.display()
            );
        }
    }
    // The 5 mm waviness (3 µm amplitude: Sq 2.1 µm) lies above the band's
    // top λf = 2.9 mm, which is all the 7 × 7 reference keeps: it is the
    // long-wave remainder (what the reference left of it: above 1 µm on
    // both parts), not waviness, and not in the rough part: the roughness
    // Sq is well below it on the first part.
    let sq = |r: &serde_json::Value, part: &str| r["filters"][0][part]["Sq"].as_f64().unwrap();
    for r in [&first, &second] {
        let f = &r["filters"][0];
        assert_eq!(f["waviness_band_mm"], serde_json::json!([0.8, 2.9]), "{f}");
        assert!(f["remainder"]["Sq"].as_f64().unwrap() > 0.001, "{f}");
        assert!(sq(r, "waviness") < f["remainder"]["Sq"].as_f64().unwrap());
    }
    assert!(sq(&first, "roughness") < 0.0008 && sq(&second, "roughness") > 0.0008);
    // What the run says: a table of both results, then the last summary.
    assert!(stdout.contains("this run's results"), "{stdout}");
    for (grid, verdict) in [(1, "PASS"), (2, "FAIL")] {
        assert!(
            stdout.lines().any(|l| {
                let w: Vec<&str> = l.split_whitespace().collect();
                w.first() == Some(&grid.to_string().as_str()) && w.get(1) == Some(&verdict)
            }),
            "no row for grid {grid}:\n{stdout}"
        );
    }
    // The README shows the table as this run prints it, number for number.
    let readme =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap();
    let printed: Vec<&str> = stdout.lines().map(str::trim).collect();
    for grid in ["1", "2"] {
        let row = readme
            .lines()
            .map(str::trim)
            .find(|l| l.split_whitespace().next() == Some(grid) && l.contains("0.8 mm"))
            .unwrap_or_else(|| panic!("no row of grid {grid} in the README's demo table"));
        assert!(
            printed.contains(&row),
            "the README's row '{row}' is not what the demo prints:\n{stdout}"
        );
    }
    assert!(stdout.contains("roughness Sq at 0.8 mm"), "{stdout}");
    // One INFO line per grid with verdict, coverage and Sa/Sq per cut-off
    // in µm with 3 significant digits; no Rust debug formatting anywhere.
    let written: Vec<&str> = stderr
        .lines()
        .filter(|l| l.contains("result written"))
        .collect();
    assert_eq!(written.len(), 2, "{stderr}");
    assert!(
        written[0].contains("grid=1") && written[0].contains("verdict=PASS"),
        "{}",
        written[0]
    );
    assert!(written[1].contains("verdict=FAIL") && written[1].contains("coverage_pct=100"));
    assert!(written[0].contains("0.8 mm: rough Sa "), "{}", written[0]);
    for bad in ["Some(", "None", "Tcp(", "Simulated"] {
        assert!(
            !stderr.contains(bad),
            "debug formatting {bad:?} in the log:\n{stderr}"
        );
    }
    // No number with more than 3 significant digits in the parameters.
    let params = written[0].split("parameters_um=").nth(1).unwrap();
    let params = params.split(" fit_rms_um=").next().unwrap();
    for word in params.split([' ', ',', ';']) {
        if word.parse::<f64>().is_ok() {
            let digits = word.trim_start_matches(['-', '0', '.']).replace('.', "");
            assert!(digits.len() <= 3, "{word} in {params}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_second_demo_run_continues_the_grid_numbers_instead_of_writing_beside_them() {
    let (dir, cfg) = demo_dir("again");
    run_demo(&cfg);
    let (stdout, _) = run_demo(&cfg);
    let results = dir.join("demo-output/results/demo-cmm");
    let mut names: Vec<String> = std::fs::read_dir(&results)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["1", "2", "3", "4"], "{stdout}");
    assert_eq!(result(&dir, 3)["verdict"]["status"], "PASS");
    assert_eq!(result(&dir, 4)["verdict"]["status"], "FAIL");
    // Kept on a failure, for a look; 120 MB of figures otherwise.
    let _ = std::fs::remove_dir_all(&dir);
}

//! `freeformd process` end to end: output format, invariances, bad input.

mod common;

use common::assert_schema;
use std::path::{Path, PathBuf};
use std::process::Command;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_freeformd")
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("freeformd-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A doubly curved patch with a deterministic texture, as rows `(i, j, p)`.
fn curved_scan(nu: usize, nv: usize) -> Vec<(usize, usize, [f64; 3])> {
    let mut rows = Vec::new();
    for i in 0..nu {
        for j in 0..nv {
            let (x, y) = (i as f64 * 0.1, j as f64 * 0.1);
            let tex = 0.002 * (2.0 * std::f64::consts::PI * x / 0.7).sin()
                + 0.001 * ((i * 7919 + j * 6841) % 97) as f64 / 97.0;
            let z = 5.0 - (x - 2.0).powi(2) / 12.0 - (y - 1.5).powi(2) / 9.0 + tex;
            rows.push((i, j, [x, y, z]));
        }
    }
    rows
}

fn write_csv(path: &Path, rows: &[(usize, usize, [f64; 3])]) {
    let mut s = String::from("i,j,x,y,z\n");
    for (i, j, p) in rows {
        s.push_str(&format!("{i},{j},{},{},{}\n", p[0], p[1], p[2]));
    }
    std::fs::write(path, s).unwrap();
}

fn run(args: &[&str]) -> std::process::Output {
    Command::new(bin()).args(args).output().unwrap()
}

fn process(
    dir: &Path,
    rows: &[(usize, usize, [f64; 3])],
    extra: &[&str],
) -> (String, serde_json::Value) {
    let scan = dir.join("scan.csv");
    write_csv(&scan, rows);
    let out = dir.join("out");
    let mut args = vec![
        "process",
        scan.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--control-points",
        "8,7",
        "--cutoff",
        "0.8",
        "--cutoff",
        "2",
    ];
    args.extend_from_slice(extra);
    let o = run(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let csv = std::fs::read_to_string(out.join("points.csv")).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("result.json")).unwrap()).unwrap();
    assert_schema("result-file", &json);
    (csv, json)
}

#[test]
fn writes_the_documented_columns_and_result_fields() {
    let dir = tmpdir("format");
    let (csv, json) = process(&dir, &curved_scan(40, 30), &[]);
    let header = csv.lines().next().unwrap();
    assert_eq!(
        header,
        "i,j,x,y,z,u,v,foot_x,foot_y,foot_z,residual,interior,smooth_0.8,rough_0.8,smooth_2,rough_2"
    );
    assert_eq!(csv.lines().count(), 1 + 1200);
    // Boundary rows have empty filter cells, interior rows have numbers and
    // rough = residual − smooth.
    let first: Vec<&str> = csv.lines().nth(1).unwrap().split(',').collect();
    assert_eq!(&first[11..], &["0", "", "", "", ""]);
    let inner = csv.lines().find(|l| l.starts_with("20,15,")).unwrap();
    let f: Vec<f64> = inner.split(',').map(|x| x.parse().unwrap()).collect();
    assert_eq!(f[11], 1.0);
    assert!((f[10] - f[12] - f[13]).abs() < 1e-18);
    for key in [
        "points",
        "lattice",
        "interior_points",
        "fit",
        "filters",
        "timings_ms",
        "input",
        "software",
    ] {
        assert!(json.get(key).is_some(), "result.json lacks {key}");
    }
    assert_eq!(json["points"], 1200);
    assert_eq!(json["lattice"], serde_json::json!([40, 30]));
    assert_eq!(json["interior_points"], 38 * 28);
    let f0 = &json["filters"][0];
    for key in [
        "cutoff_mm",
        "time",
        "steps",
        "scheme",
        "laplacian",
        "evaluated_points",
        "roughness",
        "waviness",
    ] {
        assert!(f0.get(key).is_some(), "filter lacks {key}");
    }
    for p in ["Sa", "Sq", "Sp", "Sv", "Sz", "Ssk", "Sku"] {
        assert!(f0["roughness"][p].as_f64().unwrap().is_finite());
    }
    assert!((f0["time"].as_f64().unwrap() - 0.0175576 * 0.64).abs() < 1e-7);
    for stage in [
        "read",
        "fit",
        "foot_points",
        "mesh",
        "operators",
        "factorization",
        "solves",
        "write",
    ] {
        assert!(
            json["timings_ms"][stage].as_f64().is_some(),
            "timing {stage}"
        );
    }
    assert_eq!(json["input"]["sha256"].as_str().unwrap().len(), 64);
}

#[test]
fn row_order_does_not_change_a_single_output_digit() {
    let rows = curved_scan(30, 25);
    let (csv_a, json_a) = process(&tmpdir("order-a"), &rows, &[]);
    let mut shuffled = rows.clone();
    // Deterministic shuffle.
    let n = shuffled.len();
    for k in 0..n {
        shuffled.swap(k, (k * 7919 + 13) % n);
    }
    let (csv_b, json_b) = process(&tmpdir("order-b"), &shuffled, &[]);
    assert_eq!(csv_a, csv_b);
    assert_eq!(json_a["fit"], json_b["fit"]);
    assert_eq!(json_a["filters"], json_b["filters"]);
}

#[test]
fn rigid_motion_leaves_residuals_and_filtered_values_unchanged() {
    let rows = curved_scan(30, 25);
    let (ca, sa) = (0.6f64.cos(), 0.6f64.sin());
    let (cb, sb) = (0.3f64.cos(), 0.3f64.sin());
    let moved: Vec<_> = rows
        .iter()
        .map(|&(i, j, p)| {
            // Rotate about z then about x, then translate.
            let q = [ca * p[0] - sa * p[1], sa * p[0] + ca * p[1], p[2]];
            let q = [q[0], cb * q[1] - sb * q[2], sb * q[1] + cb * q[2]];
            (i, j, [q[0] + 120.0, q[1] - 35.5, q[2] + 410.25])
        })
        .collect();
    let (csv_a, _) = process(&tmpdir("rigid-a"), &rows, &[]);
    let (csv_b, _) = process(&tmpdir("rigid-b"), &moved, &[]);
    // residual and smooth/rough columns: 10 and 12.. ; tolerance 1e-9 mm,
    // round-off of a fit at coordinates of ~400 mm is ~1e-12.
    for (la, lb) in csv_a.lines().skip(1).zip(csv_b.lines().skip(1)) {
        let a: Vec<&str> = la.split(',').collect();
        let b: Vec<&str> = lb.split(',').collect();
        for c in [5, 6, 10, 11, 12, 13, 14, 15] {
            if a[c].is_empty() {
                assert!(b[c].is_empty());
                continue;
            }
            let (x, y): (f64, f64) = (a[c].parse().unwrap(), b[c].parse().unwrap());
            assert!((x - y).abs() < 1e-9, "column {c}: {x} vs {y}");
        }
    }
}

#[test]
fn holes_and_both_laplacians_work() {
    let mut rows = curved_scan(40, 30);
    rows.retain(|&(i, j, _)| {
        !((10..14).contains(&i) && (12..15).contains(&j)) && (i, j) != (0, 0) && (i, j) != (25, 7)
    });
    for lap in ["meyer", "desbrun"] {
        let (csv, json) = process(
            &tmpdir(&format!("holes-{lap}")),
            &rows,
            &["--laplacian", lap],
        );
        assert_eq!(csv.lines().count(), 1 + rows.len());
        assert_eq!(json["filters"][0]["laplacian"], lap);
        // A 4x3 hole removes its own 12 nodes and leaves its ring non-interior.
        let interior = json["interior_points"].as_u64().unwrap();
        assert!(interior < 38 * 28 - 12 - 2);
    }
}

fn expect_failure(name: &str, content: &str, extra: &[&str], needle: &str) {
    let dir = tmpdir(name);
    let scan = dir.join("scan.csv");
    std::fs::write(&scan, content).unwrap();
    let out = dir.join("out");
    let mut args = vec![
        "process",
        scan.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let o = run(&args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{name}: succeeded");
    assert_ne!(o.status.code(), Some(101), "{name}: panicked: {err}");
    assert_eq!(err.trim().lines().count(), 1, "{name}: not one line: {err}");
    assert!(err.contains(needle), "{name}: {err:?} lacks {needle:?}");
    assert!(
        !out.join("result.json").exists() && !out.join("points.csv").exists(),
        "{name}: partial output"
    );
}

#[test]
fn bad_input_fails_with_one_clear_line_and_no_output() {
    expect_failure("empty", "", &[], "empty");
    expect_failure("header", "1,2,3\n4,5,6\n", &[], "no column");
    expect_failure(
        "nan",
        "i,j,x,y,z\n0,0,1,2,3\n0,1,1,NaN,3\n",
        &[],
        "not finite",
    );
    expect_failure(
        "dup",
        "i,j,x,y,z\n0,0,1,2,3\n0,0,1,2,3.5\n",
        &[],
        "appears twice",
    );
    expect_failure("one-row", "i,j,x,y,z\n0,0,1,2,3\n", &[], "point");
    let mut collinear = String::from("i,j,x,y,z\n");
    for i in 0..20 {
        for j in 0..20 {
            let t = (i + j) as f64;
            collinear.push_str(&format!("{i},{j},{t},{},{}\n", 2.0 * t, -t));
        }
    }
    expect_failure(
        "collinear",
        &collinear,
        &["--control-points", "5,5"],
        "cannot be fitted",
    );
    let mut small = String::from("i,j,x,y,z\n");
    for i in 0..10 {
        for j in 0..10 {
            small.push_str(&format!("{i},{j},{i},{j},0\n"));
        }
    }
    expect_failure(
        "too-many-ctrl",
        &small,
        &["--control-points", "14,17"],
        "too many control points",
    );
}

#[test]
fn bad_config_names_file_line_and_key_and_exits_2() {
    let dir = tmpdir("badcfg");
    let cfg = dir.join("part.toml");
    std::fs::write(
        &cfg,
        "[fit]\ndegree = [3, 3]\n\n[filter]\nlaplacain = \"meyer\"\n",
    )
    .unwrap();
    let o = run(&["check-config", cfg.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("part.toml:5:1") && err.contains("filter.laplacain"),
        "{err}"
    );
    std::fs::write(&cfg, "[instrument]\ntransport = \"serial\"\nbaud = 9600\n").unwrap();
    let o = run(&["check-config", cfg.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("part.toml:1:1") && err.contains("instrument.path"),
        "{err}"
    );
    std::fs::write(&cfg, "[instrument]\nbaud = \"fast\"\n").unwrap();
    let o = run(&["check-config", cfg.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.code() == Some(2)
            && err.contains("part.toml:2:")
            && err.contains("instrument.baud"),
        "{err}"
    );
    std::fs::write(
        &cfg,
        "[instrument]\ntransport = \"simulated\"\n[filter]\ncutoffs_mm = [0.8]\n",
    )
    .unwrap();
    // The default directories under /var/lib are not this machine's
    // business here: the file only.
    let o = run(&["check-config", cfg.to_str().unwrap(), "--no-environment"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("cutoffs_mm = [0.8]"));
}

#[test]
fn shipped_config_files_are_valid() {
    // The reference names a serial device and /var/lib directories of an
    // installed system; the demo runs here, environment and all.
    for (f, scope) in [
        ("config/reference.toml", "--no-environment"),
        ("config/demo.toml", "--"),
    ] {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(f);
        let o = run(&["check-config", scope, path.to_str().unwrap()]);
        assert!(
            o.status.success(),
            "{f}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
}

#[test]
fn tolerance_limits_give_a_verdict_and_bad_limits_are_located() {
    let dir = tmpdir("tolerance");
    let cfg = dir.join("part.toml");
    std::fs::write(
        &cfg,
        "[fit]\ncontrol_points = [8, 7]\n[filter]\ncutoffs_mm = [0.8]\n[tolerance]\nfit_rms_max_mm = 1e-9\n[[tolerance.filter]]\ncutoff_mm = 0.8\nroughness = { Sq_max_mm = 1.0 }\n",
    )
    .unwrap();
    let scan = dir.join("scan.csv");
    write_csv(&scan, &curved_scan(30, 25));
    let out = dir.join("out");
    let o = run(&[
        "process",
        scan.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("verdict: FAIL"));
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("result.json")).unwrap()).unwrap();
    assert_schema("result-file", &r);
    assert_eq!(r["verdict"]["status"], "FAIL");
    assert_eq!(r["verdict"]["violated"][0]["name"], "fit RMS");
    assert_eq!(r["verdict"]["checks"].as_array().unwrap().len(), 2);
    std::fs::write(
        &cfg,
        "[filter]\ncutoffs_mm = [0.8]\n[[tolerance.filter]]\ncutoff_mm = 2.5\n",
    )
    .unwrap();
    let o = run(&[
        "process",
        scan.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("tolerance.filter.cutoff_mm") && err.contains("not in [filter]"),
        "{err}"
    );
}

#[test]
fn plots_decode_have_the_expected_size_and_are_not_blank() {
    let dir = tmpdir("plots");
    let (_, json) = process(&dir, &curved_scan(40, 30), &[]);
    let out = dir.join("out");
    let mut names = vec!["residual".to_string()];
    for f in json["filters"].as_array().unwrap() {
        let l = f["cutoff_mm"].as_f64().unwrap();
        names.push(format!("smooth_{l}"));
        names.push(format!("rough_{l}"));
    }
    for n in names {
        let img = image::open(out.join(format!("{n}.png")))
            .unwrap_or_else(|e| panic!("{n}.png: {e}"))
            .to_rgb8();
        assert_eq!(
            img.dimensions(),
            (
                freeformd::output::plots::WIDTH,
                freeformd::output::plots::HEIGHT
            ),
            "{n}"
        );
        let mut colours = std::collections::HashSet::new();
        for p in img.pixels() {
            colours.insert(p.0);
        }
        // A heat map of a textured surface has hundreds of shades; a blank
        // or single-colour image has a handful.
        assert!(
            colours.len() > 100,
            "{n}.png has only {} colours",
            colours.len()
        );
        let svg = std::fs::read_to_string(out.join(format!("{n}.svg"))).unwrap();
        assert!(
            svg.starts_with("<svg") && svg.contains("<rect") && svg.contains("µm"),
            "{n}.svg"
        );
    }
}

// ---------------------------------------------------------------------------
// The scan reader against the files measuring programs write and against
// hostile ones, and the numerics' refusals. Plots are off (speed); every
// run has a deadline, and the resource checks run under a 2 GiB address
// space limit so that a reader that allocates what a file declares fails
// here instead of taking the machine.

const NO_PLOTS: &str = "[plots]\nenabled = false\n";

/// Exit code (None: killed by a signal or the deadline), stderr, out dir.
struct Run {
    code: Option<i32>,
    stderr: String,
    out: PathBuf,
}

fn process_file(
    name: &str,
    scan: &Path,
    extra: &[&str],
    memory_limit_kib: Option<u64>,
    deadline: std::time::Duration,
) -> Run {
    let dir = tmpdir(name);
    let cfg = dir.join("part.toml");
    std::fs::write(&cfg, NO_PLOTS).unwrap();
    let out = dir.join("out");
    let mut args: Vec<String> = vec![
        "process".into(),
        scan.to_str().unwrap().into(),
        "--out".into(),
        out.to_str().unwrap().into(),
        "--config".into(),
        cfg.to_str().unwrap().into(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    let mut cmd = match memory_limit_kib {
        Some(kib) => {
            let mut c = Command::new("sh");
            c.arg("-c")
                .arg(format!("ulimit -v {kib} && exec \"$0\" \"$@\""))
                .arg(bin())
                .args(&args);
            c
        }
        None => {
            let mut c = Command::new(bin());
            c.args(&args);
            c
        }
    };
    let mut child = cmd
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break Some(s);
        }
        if t0.elapsed() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let mut stderr = String::new();
    use std::io::Read;
    let _ = child.stderr.take().unwrap().read_to_string(&mut stderr);
    if status.is_none() {
        stderr = format!("still running after {deadline:?}; {stderr}");
    }
    Run {
        code: status.and_then(|s| s.code()),
        stderr,
        out,
    }
}

fn process_text(name: &str, content: &[u8], extra: &[&str]) -> Run {
    let dir = tmpdir(&format!("{name}-in"));
    let scan = dir.join("scan.csv");
    std::fs::write(&scan, content).unwrap();
    process_file(
        name,
        &scan,
        extra,
        Some(2 << 20),
        std::time::Duration::from_secs(60),
    )
}

/// A data error: exit 1, one line on stderr containing every needle, no output.
fn assert_refused(name: &str, r: &Run, needles: &[&str]) {
    assert_refused_with(1, name, r, needles)
}

/// Refused as bad usage (exit 2): settings no scan could honour.
fn assert_refused_as_usage(name: &str, r: &Run, needles: &[&str]) {
    assert_refused_with(2, name, r, needles)
}

fn assert_refused_with(code: i32, name: &str, r: &Run, needles: &[&str]) {
    assert_eq!(r.code, Some(code), "{name}: {}", r.stderr);
    assert_eq!(r.stderr.trim().lines().count(), 1, "{name}: {}", r.stderr);
    assert!(r.stderr.starts_with("freeformd: "), "{name}: {}", r.stderr);
    for n in needles {
        assert!(r.stderr.contains(n), "{name}: {:?} lacks {n:?}", r.stderr);
    }
    assert!(
        !r.out.join("result.json").exists(),
        "{name}: partial output"
    );
}

fn points_of(name: &str, content: &[u8]) -> String {
    let r = process_text(
        name,
        content,
        &["--control-points", "8,7", "--cutoff", "0.5"],
    );
    assert_eq!(r.code, Some(0), "{name}: {}", r.stderr);
    std::fs::read_to_string(r.out.join("points.csv")).unwrap()
}

#[test]
fn csv_dialects_of_measuring_programs_read_the_same_numbers() {
    let rows = curved_scan(20, 16);
    let mut plain = String::from("i,j,x,y,z\n");
    for (i, j, p) in &rows {
        plain.push_str(&format!("{i},{j},{},{},{}\n", p[0], p[1], p[2]));
    }
    let reference = points_of("dialect-plain", plain.as_bytes());

    // A UTF-8 byte-order mark (Excel, Windows tools).
    let bom = format!("\u{feff}{plain}");
    assert_eq!(points_of("dialect-bom", bom.as_bytes()), reference, "BOM");

    // ';' with a decimal comma, a quoted upper-case header, CRLF.
    let mut semi = String::from("\"I\";\"J\";\"X\";\"Y\";\"Z\"\r\n");
    for (i, j, p) in &rows {
        let c = |x: f64| format!("{x}").replace('.', ",");
        semi.push_str(&format!("{i};{j};{};{};{}\r\n", c(p[0]), c(p[1]), c(p[2])));
    }
    assert_eq!(
        points_of("dialect-semicolon", semi.as_bytes()),
        reference,
        "';' and decimal comma"
    );

    // Tab separated, other column order, units in the header, extra columns.
    let mut tab = String::from("Point\tZ (mm)\tX (mm)\tY (mm)\tI\tJ\tProbe\n");
    for (k, (i, j, p)) in rows.iter().enumerate() {
        tab.push_str(&format!(
            "P{k}\t{}\t{}\t{}\t{i}\t{j}\tT1\n",
            p[2], p[0], p[1]
        ));
    }
    assert_eq!(points_of("dialect-tab", tab.as_bytes()), reference, "tab");

    // Quoted fields, a separator inside a quoted extra field, a trailing
    // empty field.
    let mut quoted = String::from("\"i\",\"j\",\"x\",\"y\",\"z\",\"note\"\n");
    for (i, j, p) in &rows {
        quoted.push_str(&format!(
            "\"{i}\",{j},\"{}\",\"{}\",\"{}\",\"probe A, \"\"tip\"\" 2\",\n",
            p[0], p[1], p[2]
        ));
    }
    assert_eq!(
        points_of("dialect-quoted", quoted.as_bytes()),
        reference,
        "quoted"
    );
}

#[test]
fn x_y_z_files_read_with_lattice_and_order_the_same_numbers_as_with_i_j() {
    let rows = curved_scan(20, 16);
    let mut plain = String::from("i,j,x,y,z\n");
    for (i, j, p) in &rows {
        plain.push_str(&format!("{i},{j},{},{},{}\n", p[0], p[1], p[2]));
    }
    let reference = points_of("lattice-plain", plain.as_bytes());
    let fast = ["--control-points", "8,7", "--cutoff", "0.5"];
    // Serpentine rows, x;y;z with decimal commas and an extra column.
    let mut serpentine = String::from("X;Y;Z;Probe\n");
    for i in 0..20 {
        for k in 0..16 {
            let j = if i % 2 == 1 { 15 - k } else { k };
            let p = rows[i * 16 + j].2;
            let c = |x: f64| format!("{x}").replace('.', ",");
            serpentine.push_str(&format!("{};{};{};T1\n", c(p[0]), c(p[1]), c(p[2])));
        }
    }
    fn with<'a>(fast: &[&'a str], extra: &[&'a str]) -> Vec<&'a str> {
        [fast, extra].concat()
    }
    let r = process_text(
        "lattice-serpentine",
        serpentine.as_bytes(),
        &with(
            &fast,
            &[
                "--lattice",
                "20,16",
                "--order",
                "serpentine",
                "--decimal",
                ",",
            ],
        ),
    );
    assert_eq!(r.code, Some(0), "{}", r.stderr);
    assert_eq!(
        std::fs::read_to_string(r.out.join("points.csv")).unwrap(),
        reference
    );

    // Without --lattice: refused, saying what would read it.
    let r = process_text("lattice-missing", serpentine.as_bytes(), &fast);
    assert_refused(
        "lattice-missing",
        &r,
        &[
            "no column for i, j",
            "--lattice NU,NV",
            "\"X;Y;Z;Probe\"",
            "line 1",
        ],
    );
    // A lattice the rows do not fill, and a decimal mark the file does not use.
    let r = process_text(
        "lattice-wrong",
        serpentine.as_bytes(),
        &with(&fast, &["--lattice", "20,17"]),
    );
    assert_refused(
        "lattice-wrong",
        &r,
        &["320 point rows", "20 x 17", "340 nodes"],
    );
    let r = process_text(
        "decimal-wrong",
        serpentine.as_bytes(),
        &with(&fast, &["--lattice", "20,16", "--decimal", "."]),
    );
    assert_refused(
        "decimal-wrong",
        &r,
        &["line 2", "decimal comma", "set to \".\""],
    );
}

#[test]
fn a_file_that_is_not_a_scan_gets_a_sentence_with_what_was_expected_and_found() {
    let r = process_text("not-a-scan", b"x y z\n1 2 3\n4 5 6\n", &[]);
    assert_refused("not-a-scan", &r, &["i, j, x, y, z", "\"x y z\"", "line 1"]);
    let r = process_text("directions", b"X,Y,Z,I,J,K\n1,2,3,0.7071,0,0.7071\n", &[]);
    assert_refused("directions", &r, &["line 2", "i = \"0.7071\"", "direction"]);
}

#[test]
fn hostile_rows_are_refused_with_their_line_and_never_read_as_wrong_numbers() {
    // A decimal-comma file saved with ',' as separator: "5,348305" must not
    // become z = 5.
    let mut shifted = String::from("i,j,x,y,z\n");
    for i in 0..20 {
        for j in 0..16 {
            shifted.push_str(&format!("{i},{j},{i},{j},5,{}\n", 348305 + i * j));
        }
    }
    let r = process_text(
        "decimal-comma-in-comma-file",
        shifted.as_bytes(),
        &["--control-points", "8,7", "--cutoff", "0.5"],
    );
    assert_refused(
        "decimal-comma-in-comma-file",
        &r,
        &["line 2", "6 fields", "5 columns"],
    );

    let mut text = String::from("i,j,x,y,z\n0,0,0,0,0\n0,1,0,1,0\n1,0,inf,0,0\n");
    let r = process_text("inf", text.as_bytes(), &[]);
    assert_refused("inf", &r, &["line 4", "not finite"]);
    text = String::from("i,j,x,y,z\n0,0,0,0,0\n0,1,0,1,1e999\n");
    let r = process_text("overflow", text.as_bytes(), &[]);
    assert_refused("overflow", &r, &["line 3", "not finite"]);

    // Duplicates: an identical repeat is read once, a conflicting one is
    // refused naming both lines (documented in docs/limits.md).
    let rows = curved_scan(20, 16);
    let mut dup = String::from("i,j,x,y,z\n");
    for (i, j, p) in rows.iter().chain(&rows[..5]) {
        dup.push_str(&format!("{i},{j},{},{},{}\n", p[0], p[1], p[2]));
    }
    let r = process_text(
        "identical-duplicates",
        dup.as_bytes(),
        &["--control-points", "8,7", "--cutoff", "0.5"],
    );
    assert_eq!(r.code, Some(0), "{}", r.stderr);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(r.out.join("result.json")).unwrap()).unwrap();
    assert_schema("result-file", &json);
    assert_eq!(json["points"], 320);
}

#[test]
fn memory_follows_the_data_not_a_declared_lattice() {
    // 118 bytes declaring a 7070 x 7070 lattice (50 M nodes).
    let r = process_text(
        "declared-lattice",
        b"i,j,x,y,z\n0,0,0,0,0\n0,1,0,1,0\n1,0,1,0,0\n1,1,1,1,0\n7069,7069,7069,7069,0\n",
        &[],
    );
    assert_refused("declared-lattice", &r, &["7070 x 7070", "16777216"]);

    // A lattice within the node limit but covered at 0.001 %.
    let mut sparse = String::from("i,j,x,y,z\n");
    for i in 0..3 {
        for j in 0..3 {
            sparse.push_str(&format!("{i},{j},{i},{j},0\n"));
        }
    }
    sparse.push_str("900,900,900,900,0\n");
    let r = process_text("low-coverage", sparse.as_bytes(), &[]);
    assert_refused("low-coverage", &r, &["coverage", "901 x 901", "10 points"]);

    // A 2 GiB sparse file is refused by its size, before reading it.
    let dir = tmpdir("huge-in");
    let huge = dir.join("huge.csv");
    std::fs::File::create(&huge)
        .unwrap()
        .set_len(2 << 30)
        .unwrap();
    let r = process_file(
        "huge",
        &huge,
        &[],
        Some(2 << 20),
        std::time::Duration::from_secs(20),
    );
    let _ = std::fs::remove_file(&huge);
    assert_refused("huge", &r, &["2147483648 bytes", "1 GiB"]);

    // An endless device is refused at its first bytes.
    let r = process_file(
        "dev-zero",
        Path::new("/dev/zero"),
        &[],
        Some(2 << 20),
        std::time::Duration::from_secs(20),
    );
    assert_refused("dev-zero", &r, &["NUL byte", "not a text file"]);
}
#[test]
fn settings_the_numerics_cannot_honour_are_refused_with_a_sentence() {
    let rows = curved_scan(20, 16);
    let mut plain = String::from("i,j,x,y,z\n");
    for (i, j, p) in &rows {
        plain.push_str(&format!("{i},{j},{},{},{}\n", p[0], p[1], p[2]));
    }
    let base = ["--control-points", "8,7"];
    let with =
        |more: &[&'static str]| -> Vec<&'static str> { base.iter().chain(more).copied().collect() };
    // The scan's longest lattice direction is 19 x 0.1 mm along the points.
    let r = process_text("long-cutoff", plain.as_bytes(), &with(&["--cutoff", "5"]));
    assert_refused(
        "long-cutoff",
        &r,
        &["cut-off 5 mm", "longer than the scan", "1.9"],
    );
    let r = process_text(
        "duplicate-cutoff",
        plain.as_bytes(),
        &with(&["--cutoff", "0.5", "--cutoff", "0.8", "--cutoff", "0.5"]),
    );
    assert_refused_as_usage("duplicate-cutoff", &r, &["cut-off 0.5 mm", "twice"]);
    let r = process_text(
        "chebyshev-degree",
        plain.as_bytes(),
        &with(&[
            "--cutoff",
            "0.5",
            "--scheme",
            "chebyshev",
            "--steps",
            "100000",
        ]),
    );
    assert_refused_as_usage("chebyshev-degree", &r, &["100000", "1000"]);
    let r = process_text(
        "euler-steps",
        plain.as_bytes(),
        &with(&[
            "--cutoff",
            "0.5",
            "--scheme",
            "backward-euler",
            "--steps",
            "100000000",
        ]),
    );
    assert_refused_as_usage("euler-steps", &r, &["100000000", "10000"]);
}

#[test]
fn one_gross_outlier_is_diagnosed_as_an_outlier() {
    let mut text = String::from("i,j,x,y,z\n");
    for i in 0..20 {
        for j in 0..20 {
            let (x, y) = (i as f64 * 0.5, j as f64 * 0.5);
            let z = if (i, j) == (3, 4) {
                1e10
            } else {
                0.1 * x + 0.2 * y
            };
            text.push_str(&format!("{i},{j},{x},{y},{z}\n"));
        }
    }
    let r = process_text(
        "outlier",
        text.as_bytes(),
        &["--control-points", "8,8", "--cutoff", "2"],
    );
    assert_refused("outlier", &r, &["node (3, 4)", "1e10 mm", "outlier"]);
}

#[test]
fn s_filter_and_robust_flags_reach_result_json_and_the_rough_column() {
    let rows = curved_scan(40, 30);
    let (csv, json) = process(
        &tmpdir("s-filter-robust"),
        &rows,
        &["--s-filter", "0.3", "--robust"],
    );
    for f in json["filters"].as_array().unwrap() {
        assert_eq!(f["s_filter_mm"], 0.3, "{f}");
        let robust = &f["robust"];
        assert!(robust["iterations"].as_u64().unwrap() >= 1, "{f}");
        assert!(robust["converged"].as_bool().unwrap(), "{f}");
        // h = 0.1 mm in plan: s = h²/16 with the quads' area on the
        // curved patch a few per cent above h².
        let s = f["bias_correction_mm2"].as_f64().unwrap();
        assert!((s / (0.01 / 16.0) - 1.0).abs() < 0.05, "{s}");
    }
    // The rough column is the S-L band: no longer residual − smooth.
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    let (r, s, q) = (col("residual"), col("smooth_0.8"), col("rough_0.8"));
    let differs = csv.lines().skip(1).any(|line| {
        let v: Vec<&str> = line.split(',').collect();
        match (
            v[r].parse::<f64>(),
            v[s].parse::<f64>(),
            v[q].parse::<f64>(),
        ) {
            (Ok(r), Ok(s), Ok(q)) => (r - s - q).abs() > 1e-7,
            _ => false,
        }
    });
    assert!(differs);
    let (_, plain) = process(&tmpdir("no-s-filter"), &rows, &[]);
    assert!(plain["filters"][0].get("s_filter_mm").is_none());
    assert!(plain["filters"][0].get("robust").is_none());
}

#[test]
fn a_plane_is_asked_for_by_name_and_auto_takes_it_on_a_patch_too_short_for_a_curve() {
    // A 4 × 3 mm tilted plane with 1 µm texture: "plane" gives the
    // least-squares plane; "auto" with a 2.5 mm cut-off takes it too (no
    // curved fit over 4 mm can tell form from 2.5 mm waviness), and both
    // report it in result.json and the summary.
    let dir = tmpdir("plane-by-name");
    let rows: Vec<(usize, usize, [f64; 3])> = (0..81)
        .flat_map(|i| (0..61).map(move |j| (i, j)))
        .map(|(i, j)| {
            let (x, y) = (i as f64 * 0.05, j as f64 * 0.05);
            (
                i,
                j,
                [
                    x,
                    y,
                    2.0 + 0.01 * x - 0.02 * y + 1e-3 * (7.0 * x).sin() * (5.0 * y).cos(),
                ],
            )
        })
        .collect();
    let scan = dir.join("scan.csv");
    write_csv(&scan, &rows);
    for (choice, rule) in [("plane", "plane"), ("auto", "auto")] {
        let out = dir.join(choice);
        let o = run(&[
            "process",
            scan.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--control-points",
            choice,
            "--cutoff",
            "2.5",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let text = std::fs::read_to_string(out.join("result.json")).unwrap();
        let r: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_schema("result-file", &r);
        assert_eq!(r["fit"]["surface"], "plane", "{choice}");
        assert_eq!(r["fit"]["control_points_rule"], rule);
        assert_eq!(r["fit"]["degree"], serde_json::json!([1, 1]));
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(stdout.contains("fit least-squares plane"), "{stdout}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

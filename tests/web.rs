//! The result history, the web page, its JSON API and /metrics, against a
//! running daemon on the simulated instrument: every number the API and
//! `freeformd history` give is compared with the result files it came
//! from, /metrics is read by a parser written from the Prometheus text
//! format, a token is required on a non-loopback bind, the index agrees
//! with the files after a `kill -9`, and headless Chromium renders the page.

mod common;

use common::browser::chromium;
use common::http::get;
use common::{assert_schema, bin, free_port, Env};
use serde_json::Value;
use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::Duration;

/// A daemon on the simulated CMM with the web page on `listen`.
fn config(env: &Env, listen: &str, scans: usize, http_extra: &str) -> PathBuf {
    env.config(
        "transport = \"simulated\"",
        &format!(
            "[simulated]\nscans = {scans}\nidle_ms = 200\n[fit]\ncontrol_points = [8, 8]\n\
             [filter]\ncutoffs_mm = [0.8, 2.5]\n\
             [tolerance]\nmin_coverage = 0.5\n[[tolerance.filter]]\ncutoff_mm = 0.8\nroughness = {{ Sq_max_mm = 0.0012 }}\n\
             [http]\nlisten = \"{listen}\"\n{http_extra}\n"
        ),
    )
}

/// Waits until the web page answers, and returns the port.
fn wait_for_http(env: &Env, port: u16) {
    env.wait_until(
        Duration::from_secs(60),
        "the web page is not served",
        || TcpStream::connect(("127.0.0.1", port)).is_ok(),
    );
}

/// The result directories of the daemon, by key.
fn result_dirs(env: &Env) -> BTreeMap<String, PathBuf> {
    let dir = env.dir.join("results").join("cmm-t");
    std::fs::read_dir(&dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| e.path())
                .filter(|p| p.join("result.json").exists() || p.join("failure.json").exists())
                .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), p))
                .collect()
        })
        .unwrap_or_default()
}

fn record(dir: &Path) -> Value {
    let f = if dir.join("result.json").exists() {
        "result.json"
    } else {
        "failure.json"
    };
    serde_json::from_str(&std::fs::read_to_string(dir.join(f)).unwrap()).unwrap()
}

/// Roughness Sq at 0.8 mm of a result file, if it has one.
fn sq_08(r: &Value) -> Option<f64> {
    r["filters"]
        .as_array()?
        .iter()
        .find(|f| f["cutoff_mm"] == 0.8)?["roughness"]["Sq"]
        .as_f64()
}

fn start(env: &Env, cfg: &Path, results: usize) -> Child {
    let d = env.spawn(cfg, 1000);
    env.wait_until(
        Duration::from_secs(120),
        "the daemon wrote too few results",
        || result_dirs(env).len() >= results,
    );
    d
}

#[test]
fn the_api_the_history_and_the_metrics_agree_with_the_result_files() {
    let env = Env::new("web-api");
    let port = free_port();
    let cfg = config(&env, &format!("127.0.0.1:{port}"), 3, "");
    let mut daemon = start(&env, &cfg, 3);
    wait_for_http(&env, port);
    // The third result is indexed once the daemon reports it.
    env.wait_until(Duration::from_secs(30), "three results reported", || {
        get(port, "/api/status", "").json()["results"] == 3
    });
    let dirs = result_dirs(&env);

    let status = get(port, "/api/status", "").json();
    assert_eq!(status["schema"], "freeformd.http-status/1");
    assert_eq!(status["instrument"], "cmm-t");
    assert_schema("http-status", &status);

    let results = get(port, "/api/results?last=10", "").json();
    assert_schema("http-results", &results);
    assert_eq!(results["total"], 3);
    let listed = results["results"].as_array().unwrap();
    assert_eq!(listed.len(), 3);
    for e in listed {
        let key = e["key"].as_str().unwrap();
        let r = record(&dirs[key]);
        assert_eq!(e["verdict"], r["verdict"]["status"], "{key}");
        assert_eq!(e["grid_id"], r["grid_id"], "{key}");
        assert_eq!(e["ended"], r["ended"], "{key}");
        assert_eq!(e["fit_rms"], r["fit"]["rms"], "{key}");
        let sq = e["values"]
            .as_array()
            .unwrap()
            .iter()
            .find(|v| {
                v["component"] == "roughness" && v["parameter"] == "Sq" && v["cutoff_mm"] == 0.8
            })
            .map(|v| v["value"].as_f64().unwrap());
        assert_eq!(sq, sq_08(&r), "{key}");

        let one = get(port, &format!("/api/results/{key}"), "").json();
        assert_schema("summary", &one);
        assert_eq!(one["verdict"], r["verdict"], "{key}");
        let file = get(port, &format!("/api/results/{key}/files/result.json"), "");
        assert_eq!(file.status, 200);
        assert_eq!(
            file.body,
            std::fs::read(dirs[key].join("result.json")).unwrap()
        );
        for plot in one["files"]["plots"].as_array().unwrap() {
            let png = get(
                port,
                &format!("/api/results/{key}/files/{}", plot.as_str().unwrap()),
                "",
            );
            assert_eq!(
                (png.status, png.header("content-type")),
                (200, Some("image/png"))
            );
            assert_eq!(&png.body[1..4], b"PNG");
        }
    }
    // Newest last, by end time.
    let ended: Vec<&str> = listed
        .iter()
        .map(|e| e["ended"].as_str().unwrap())
        .collect();
    assert!(ended.windows(2).all(|w| w[0] <= w[1]), "{ended:?}");

    no_path_leads_outside_a_result(port, listed[0]["key"].as_str().unwrap());

    let trends = get(port, "/api/trends?last=10", "").json();
    assert_schema("http-trends", &trends);
    let t = &trends["trends"][0];
    assert_eq!(
        (
            t["component"].as_str(),
            t["parameter"].as_str(),
            t["cutoff_mm"].as_f64()
        ),
        (Some("roughness"), Some("Sq"), Some(0.8))
    );
    assert_eq!(t["limit"], 0.0012);
    let values: Vec<f64> = listed
        .iter()
        .filter_map(|e| sq_08(&record(&dirs[e["key"].as_str().unwrap()])))
        .collect();
    let points: Vec<f64> = t["points"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["value"].as_f64().unwrap())
        .collect();
    assert_eq!(points, values);

    metrics_count_what_the_files_show(port, &dirs);
    history_prints_the_statistics_of_the_files(&cfg, &values);
    env.stop(&mut daemon);
}

/// Keys and file names that try to leave the result directory are 404.
fn no_path_leads_outside_a_result(port: u16, key: &str) {
    for path in [
        format!("/api/results/{key}/files/..%2F..%2F..%2Fcmm.toml"),
        format!("/api/results/{key}/files/%2E%2E%2Fcmm-t"),
        format!("/api/results/{key}/files/grid.json"),
        "/api/results/..%2F..%2Fstate/files/status.json".to_string(),
        "/api/results/..".to_string(),
        "/api/results/%2E%2E/files/cmm.toml".to_string(),
        format!("/api/results/{key}/files/../../../cmm.toml"),
    ] {
        let r = get(port, &path, "");
        assert_eq!(r.status, 404, "{path}: {}", r.text());
    }
}

/// One sample of the Prometheus text format: name, labels, value.
#[derive(Debug)]
struct Sample {
    name: String,
    labels: BTreeMap<String, String>,
    value: f64,
}

/// Parses the text exposition format 0.0.4: `# HELP`/`# TYPE` lines, then
/// samples `name{label="value",...} number`, label values with `\\`, `\"`
/// and `\n` escapes. Every sample must belong to a family whose TYPE came
/// before it. Returns the samples and the family types.
fn parse_prometheus(text: &str) -> (Vec<Sample>, BTreeMap<String, String>) {
    let mut types = BTreeMap::new();
    let mut samples = Vec::new();
    for line in text.lines().filter(|l| !l.is_empty()) {
        if let Some(rest) = line.strip_prefix("# ") {
            let mut parts = rest.splitn(3, ' ');
            match (parts.next(), parts.next(), parts.next()) {
                (Some("TYPE"), Some(name), Some(kind)) => {
                    assert!(
                        ["counter", "gauge", "histogram", "summary", "untyped"].contains(&kind),
                        "{line}"
                    );
                    assert!(
                        types.insert(name.to_string(), kind.to_string()).is_none(),
                        "TYPE twice: {line}"
                    );
                }
                (Some("HELP"), Some(_), Some(_)) => {}
                _ => panic!("not a comment of the format: {line}"),
            }
            continue;
        }
        let (name, rest) = match line.find(['{', ' ']) {
            Some(i) => line.split_at(i),
            None => panic!("no value: {line}"),
        };
        assert!(
            name.chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == ':'),
            "{line}"
        );
        let mut labels = BTreeMap::new();
        let mut rest = rest;
        if let Some(body) = rest.strip_prefix('{') {
            let mut chars = body.char_indices();
            let mut key = String::new();
            let end = loop {
                let (i, c) = chars
                    .next()
                    .unwrap_or_else(|| panic!("unclosed labels: {line}"));
                match c {
                    '}' => break i,
                    ',' => {}
                    '=' => {
                        assert_eq!(chars.next().map(|x| x.1), Some('"'), "{line}");
                        let mut v = String::new();
                        loop {
                            match chars.next().unwrap().1 {
                                '"' => break,
                                '\\' => match chars.next().unwrap().1 {
                                    'n' => v.push('\n'),
                                    c => v.push(c),
                                },
                                c => v.push(c),
                            }
                        }
                        labels.insert(std::mem::take(&mut key), v);
                    }
                    c => key.push(c),
                }
            };
            rest = &body[end + 1..];
        }
        let value = match rest.trim() {
            "+Inf" => f64::INFINITY,
            "-Inf" => f64::NEG_INFINITY,
            "NaN" => f64::NAN,
            v => v.parse().unwrap_or_else(|_| panic!("not a number: {line}")),
        };
        let family = ["_bucket", "_sum", "_count"]
            .iter()
            .find_map(|s| {
                name.strip_suffix(s)
                    .filter(|f| types.get(*f).is_some_and(|t| t == "histogram"))
            })
            .unwrap_or(name);
        assert!(types.contains_key(family), "sample before its TYPE: {line}");
        samples.push(Sample {
            name: name.to_string(),
            labels,
            value,
        });
    }
    (samples, types)
}

fn metrics_count_what_the_files_show(port: u16, dirs: &BTreeMap<String, PathBuf>) {
    let r = get(port, "/metrics", "");
    assert_eq!(r.status, 200);
    assert!(r
        .header("content-type")
        .unwrap()
        .starts_with("text/plain; version=0.0.4"));
    let (samples, types) = parse_prometheus(&r.text());
    let sum = |name: &str, f: &dyn Fn(&Sample) -> bool| -> f64 {
        samples
            .iter()
            .filter(|s| s.name == name && f(s))
            .map(|s| s.value)
            .sum()
    };
    let records: Vec<Value> = dirs.values().map(|d| record(d)).collect();
    let by = |status: &str| {
        records
            .iter()
            .filter(|r| r["verdict"]["status"] == status && r.get("failure").is_none())
            .count() as f64
    };
    let outcome =
        |o: &'static str| move |s: &Sample| s.labels.get("outcome").map(String::as_str) == Some(o);
    assert_eq!(sum("freeformd_grids_total", &outcome("pass")), by("PASS"));
    assert_eq!(sum("freeformd_grids_total", &outcome("fail")), by("FAIL"));
    assert_eq!(sum("freeformd_grids_total", &|_| true), 3.0);
    let points: f64 = records
        .iter()
        .map(|r| r["points"].as_f64().unwrap_or(0.0))
        .sum();
    assert_eq!(sum("freeformd_points_accepted_total", &|_| true), points);
    assert_eq!(sum("freeformd_lines_rejected_total", &|_| true), 0.0);
    for h in [
        "freeformd_processing_seconds",
        "freeformd_journal_sync_seconds",
    ] {
        assert_eq!(types[h], "histogram");
        let buckets: Vec<&Sample> = samples
            .iter()
            .filter(|s| s.name == format!("{h}_bucket"))
            .collect();
        assert!(
            buckets.windows(2).all(|w| w[0].value <= w[1].value),
            "{h} buckets not cumulative"
        );
        let inf = buckets.last().unwrap();
        assert_eq!(inf.labels["le"], "+Inf");
        assert_eq!(inf.value, sum(&format!("{h}_count"), &|_| true));
        assert!(inf.value >= 1.0, "{h} observed nothing");
    }
    assert_eq!(
        sum("freeformd_grids_total", &|_| true),
        sum("freeformd_processing_seconds_count", &|_| true)
    );
    let newest = records
        .iter()
        .max_by(|a, b| a["ended"].as_str().cmp(&b["ended"].as_str()))
        .unwrap();
    let last: Vec<&Sample> = samples
        .iter()
        .filter(|s| s.name == "freeformd_last_verdict")
        .collect();
    assert_eq!(last.len(), 1);
    assert_eq!(
        Some(&last[0].labels["verdict"].as_str()),
        newest["verdict"]["status"].as_str().as_ref()
    );
}

/// `freeformd history --param Sq --cutoff 0.8` against the statistics
/// computed here from the result files: μ, the sample σ, Cp = (USL − 0)/6σ,
/// Cpk = min(USL − μ, μ − 0)/3σ with USL = 0.0012 mm.
fn history_prints_the_statistics_of_the_files(cfg: &Path, values: &[f64]) {
    let o = Command::new(bin())
        .args([
            "history",
            "--config",
            cfg.to_str().unwrap(),
            "--last",
            "10",
            "--param",
            "Sq",
            "--cutoff",
            "0.8",
        ])
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let sigma = (values.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
    let usl = 0.0012;
    let cp = usl / (6.0 * sigma);
    let cpk = (usl - mean).min(mean) / (3.0 * sigma);
    let expect = format!(
        "n = {}, mean = {:.4} µm, σ = {:.4} µm",
        values.len(),
        mean * 1e3,
        sigma * 1e3
    );
    assert!(out.contains(&expect), "{expect}\n{out}");
    let expect = format!("Cp = {cp:.3}, Cpk = {cpk:.3}");
    assert!(out.contains(&expect), "{expect}\n{out}");
    assert!(out.contains("3 of 3 results"), "{out}");
}

#[test]
fn a_non_loopback_bind_refuses_requests_without_the_token() {
    let env = Env::new("web-token");
    // Without a token, a non-loopback address is a configuration error.
    let bad = config(&env, "0.0.0.0:8080", 1, "");
    let o = Command::new(bin())
        .args(["check-config", bad.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("key http.listen") && err.contains("token"),
        "{err}"
    );

    let port = free_port();
    let cfg = config(
        &env,
        &format!("0.0.0.0:{port}"),
        1,
        "token = \"s3cret-t0ken\"",
    );
    let mut daemon = env.spawn(&cfg, 1000);
    wait_for_http(&env, port);
    for path in [
        "/",
        "/api/status",
        "/api/results?last=5",
        "/metrics",
        "/app.js",
    ] {
        let r = get(port, path, "");
        assert_eq!(r.status, 401, "{path}");
        assert_eq!(r.header("www-authenticate"), Some("Bearer"));
        assert_eq!(
            get(port, path, "Authorization: Bearer wrong\r\n").status,
            401,
            "{path}"
        );
        assert_eq!(
            get(port, path, "Cookie: freeformd_token=wrong\r\n").status,
            401,
            "{path}"
        );
        assert_eq!(
            get(port, path, "Authorization: Bearer s3cret-t0ken\r\n").status,
            200,
            "{path}"
        );
    }
    assert_eq!(get(port, "/login?token=wrong", "").status, 401);
    let login = get(port, "/login?token=s3cret-t0ken", "");
    assert_eq!((login.status, login.header("location")), (303, Some("/")));
    let cookie = login
        .header("set-cookie")
        .unwrap()
        .split(';')
        .next()
        .unwrap()
        .to_string();
    assert_eq!(cookie, "freeformd_token=s3cret-t0ken");
    let page = get(port, "/", &format!("Cookie: other=1; {cookie}\r\n"));
    assert_eq!(page.status, 200);
    assert!(page.text().contains("<script src=\"/app.js\">"));
    env.stop(&mut daemon);
}

#[test]
fn the_history_agrees_with_the_files_after_a_kill_9() {
    let env = Env::new("web-kill");
    let port = free_port();
    let cfg = config(&env, &format!("127.0.0.1:{port}"), 20, "");
    let db = env.dir.join("state").join("cmm-t").join("history.sqlite");
    for round in 0..2 {
        let mut daemon = start(&env, &cfg, 2 + round * 2);
        // SIGKILL while the simulator keeps scanning: maybe mid-grid, maybe
        // between a result's files and its index entry.
        daemon.kill().unwrap();
        let _ = daemon.wait();
        // What the killed daemon left: an intact database whose every
        // entry has its result directory (one written last may be missing).
        let conn = rusqlite::Connection::open(&db).unwrap();
        let check: String = conn
            .query_row("PRAGMA integrity_check", [], |r| r.get(0))
            .unwrap();
        assert_eq!(check, "ok");
        let keys: Vec<String> = conn
            .prepare("SELECT key FROM results")
            .unwrap()
            .query_map([], |r| r.get(0))
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        let dirs = result_dirs(&env);
        assert!(keys.len() >= 2 + round * 2 - 1, "{keys:?}");
        assert!(
            keys.iter().all(|k| dirs.contains_key(k)),
            "{keys:?} {dirs:?}"
        );
    }
    let history = |args: &[&str]| {
        let o = Command::new(bin()).args(args).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let c = cfg.to_str().unwrap();
    let table = history(&["history", "--config", c, "--last", "1000"]);
    let dirs = result_dirs(&env);
    assert!(
        table.contains(&format!("{} of {} results", dirs.len(), dirs.len())),
        "{table}"
    );
    for (key, dir) in &dirs {
        let r = record(dir);
        let line = table
            .lines()
            .find(|l| l.split_whitespace().next() == Some(key))
            .unwrap_or_else(|| panic!("{key} missing:\n{table}"));
        assert!(
            line.contains(r["verdict"]["status"].as_str().unwrap()),
            "{line}"
        );
    }
    // A rebuilt index gives the same table.
    assert!(history(&["reindex", "--config", c])
        .starts_with(&format!("{} results indexed", dirs.len())));
    assert_eq!(
        history(&["history", "--config", c, "--last", "1000"]),
        table
    );
    // A damaged database file is set aside and rebuilt, not fatal.
    for side in ["-wal", "-shm"] {
        let _ = std::fs::remove_file(format!("{}{side}", db.display()));
    }
    std::fs::write(
        &db,
        b"not a database at all, but more than sixteen bytes long",
    )
    .unwrap();
    assert_eq!(
        history(&["history", "--config", c, "--last", "1000"]),
        table
    );
    assert!(db.with_extension("sqlite.corrupt").exists());
}

/// Headless Chromium at `url` in a 1280 × 1000 window without scroll
/// bars (the screenshot's size), `args` after the common flags.
fn headless(browser: &str, args: &[&str], url: &str) -> std::process::Output {
    let mut all = vec!["--hide-scrollbars", "--window-size=1280,1000"];
    all.extend_from_slice(args);
    common::browser::headless(browser, "web", &[], &all, url)
}

#[test]
fn chromium_renders_the_last_grid_its_verdict_and_a_trend_point_per_result() {
    let Some(browser) = chromium() else { return };
    let env = Env::new("web-browser");
    let port = free_port();
    let cfg = config(&env, &format!("127.0.0.1:{port}"), 4, "");
    let mut daemon = start(&env, &cfg, 4);
    wait_for_http(&env, port);
    env.wait_until(Duration::from_secs(30), "four results reported", || {
        get(port, "/api/status", "").json()["results"] == 4
    });
    let url = format!("http://127.0.0.1:{port}/");
    let o = headless(browser, &["--dump-dom"], &url);
    let dom = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let dirs = result_dirs(&env);
    let newest = dirs
        .values()
        .map(|d| record(d))
        .max_by(|a, b| a["ended"].as_str().cmp(&b["ended"].as_str()))
        .unwrap();
    let grid = format!("id=\"last-grid\" class=\"big\">{}<", newest["grid_id"]);
    assert!(dom.contains(&grid), "{grid} not in\n{dom}");
    let status = newest["verdict"]["status"].as_str().unwrap();
    let verdict = format!("id=\"last-verdict\" class=\"big {status}\">{status}<");
    assert!(dom.contains(&verdict), "{verdict} not in\n{dom}");
    // The first chart is roughness Sq at 0.8 mm (the limited parameter),
    // one circle per result.
    let chart_start = dom.find("<svg class=\"trend\"").expect("no trend chart");
    let chart = &dom[chart_start..chart_start + dom[chart_start..].find("</svg>").unwrap()];
    assert!(
        chart.contains(&format!("data-points=\"{}\"", dirs.len())),
        "{chart}"
    );
    assert_eq!(
        chart.matches("<circle class=\"pt").count(),
        dirs.len(),
        "{chart}"
    );
    assert!(
        chart.contains("class=\"limit\"") && chart.contains("class=\"band\""),
        "{chart}"
    );
    assert!(dom.contains("roughness Sq at 0.8 mm"));

    // The README's screenshot is refreshed only on request
    // (FREEFORMD_DOCS_SCREENSHOT=1): a test run leaves the tree clean.
    let shot = match std::env::var_os("FREEFORMD_DOCS_SCREENSHOT") {
        Some(_) => Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/img/dashboard.png"),
        None => env.dir.join("dashboard.png"),
    };
    let arg = format!("--screenshot={}", shot.display());
    let o = headless(browser, &[&arg], &url);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let png = image::open(&shot).unwrap();
    assert_eq!((png.width(), png.height()), (1280, 1000));
    env.stop(&mut daemon);
}

/// A daemon on a free loopback port that wrote `scans` results and exited:
/// its environment, the port and the address, for a second run to serve.
fn after_a_run(name: &str, scans: usize) -> (Env, u16, String) {
    let env = Env::new(name);
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    env.run(
        &config(&env, &listen, scans, ""),
        scans,
        Duration::from_secs(120),
    );
    (env, port, listen)
}

/// Sets the modification time of `path` to `ago` before now.
fn set_age(path: &Path, ago: Duration) {
    std::fs::File::options()
        .write(true)
        .open(path)
        .unwrap()
        .set_modified(std::time::SystemTime::now() - ago)
        .unwrap();
}

fn record_file(dir: &Path) -> PathBuf {
    ["result.json", "failure.json"]
        .iter()
        .map(|f| dir.join(f))
        .find(|p| p.exists())
        .unwrap()
}

#[test]
fn results_retention_deleted_are_listed_as_retired_with_no_link_and_still_count_in_the_trends() {
    let (env, port, listen) = after_a_run("web-retired", 3);
    let before = result_dirs(&env);
    let mut by_end: Vec<(String, Value)> =
        before.iter().map(|(k, d)| (k.clone(), record(d))).collect();
    by_end.sort_by(|a, b| a.1["ended"].as_str().cmp(&b.1["ended"].as_str()));
    // The two oldest are ten days old: a sweep with keep_days = 7 at the
    // next start deletes them (the third is kept as the newest).
    let old: Vec<String> = by_end[..2].iter().map(|(k, _)| k.clone()).collect();
    for k in &old {
        set_age(&record_file(&before[k]), Duration::from_secs(10 * 86_400));
    }
    let cfg = config(&env, &listen, 1, "[retention]\nkeep_days = 7\n");
    let mut daemon = env.spawn(&cfg, 2);
    wait_for_http(&env, port);
    env.wait_until(Duration::from_secs(120), "one new result reported", || {
        get(port, "/api/status", "").json()["results"] == 1
    });
    let now = result_dirs(&env);
    assert!(old.iter().all(|k| !now.contains_key(k)), "{now:?}");
    assert_eq!(now.len(), 2, "{now:?}");

    let results = get(port, "/api/results?last=10", "").json();
    assert_schema("http-results", &results);
    assert_eq!(
        (results["total"].as_u64(), results["retired"].as_u64()),
        (Some(4), Some(2))
    );
    for e in results["results"].as_array().unwrap() {
        let key = e["key"].as_str().unwrap();
        assert_eq!(e["retired"], old.iter().any(|k| k == key), "{e}");
    }
    for k in &old {
        for path in [
            format!("/api/results/{k}"),
            format!("/api/results/{k}/files/result.json"),
        ] {
            let r = get(port, &path, "");
            assert_eq!(r.status, 410, "{path}: {}", r.text());
            assert!(
                r.text().contains(&format!(
                    "the result {k} was retired: [retention] deleted its files"
                )),
                "{}",
                r.text()
            );
        }
    }
    for k in now.keys() {
        assert_eq!(
            get(port, &format!("/api/results/{k}"), "").status,
            200,
            "{k}"
        );
    }
    assert_eq!(get(port, "/api/results/999999", "").status, 404);

    // The trend counts all four parts, the retired ones with the values
    // their files held before they were deleted.
    let mut expected: Vec<(String, Value)> = by_end;
    expected.extend(
        now.iter()
            .filter(|(k, _)| !before.contains_key(*k))
            .map(|(k, d)| (k.clone(), record(d))),
    );
    let expected: Vec<(String, f64)> = expected
        .iter()
        .filter_map(|(k, r)| Some((k.clone(), sq_08(r)?)))
        .collect();
    let trends = get(port, "/api/trends?last=10", "").json();
    let points: Vec<(String, f64)> = trends["trends"][0]["points"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p["key"].as_str().unwrap().to_string(),
                p["value"].as_f64().unwrap(),
            )
        })
        .collect();
    assert_eq!(points, expected);

    let history = Command::new(bin())
        .args(["history", "--config", cfg.to_str().unwrap()])
        .output()
        .unwrap();
    let table = String::from_utf8_lossy(&history.stdout);
    assert!(table.contains("4 of 4 results\n2 retired:"), "{table}");
    for k in &old {
        let line = table
            .lines()
            .find(|l| l.split_whitespace().next() == Some(k))
            .unwrap();
        assert!(line.ends_with("retired: files deleted"), "{line}");
    }
    retired_rows_are_no_links_in_chromium(port, &old, now.len());
    env.stop(&mut daemon);
}

/// The page lists the retired results greyed with "files deleted" and no
/// link, the others as links; a retired result's address says why.
fn retired_rows_are_no_links_in_chromium(port: u16, retired: &[String], kept: usize) {
    let Some(browser) = chromium() else { return };
    let o = headless(
        browser,
        &["--dump-dom"],
        &format!("http://127.0.0.1:{port}/"),
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let dom = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        dom.matches("<tr class=\"link\" data-key=").count(),
        kept,
        "{dom}"
    );
    for k in retired {
        let row = format!("<tr class=\"retired\" title=\"[retention] deleted its files; its values still count in the trends\"><td>{k}</td>");
        assert!(dom.contains(&row), "{row} not in\n{dom}");
        assert!(!dom.contains(&format!("data-key=\"{k}\"")), "{dom}");
    }
    assert_eq!(
        dom.matches("<td>retired: files deleted</td>").count(),
        retired.len()
    );
    assert!(
        dom.contains("(2 retired: files deleted, values kept)"),
        "{dom}"
    );
    let url = format!("http://127.0.0.1:{port}/#/result/{}", retired[0]);
    let o = headless(browser, &["--dump-dom"], &url);
    let dom = String::from_utf8_lossy(&o.stdout);
    let head = format!(
        "Result {}: <span class=\"retired\">retired</span>",
        retired[0]
    );
    assert!(dom.contains(&head), "{head} not in\n{dom}");
    assert!(dom.contains("[retention] deleted its files"), "{dom}");
}

/// Sends `bytes` to 127.0.0.1:`port` as they are and returns the status
/// of the reply, `None` when the server closed without one.
fn raw_status(port: u16, bytes: &[u8]) -> Option<u16> {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    // The server may answer and close before it has read everything.
    let _ = s.write_all(bytes);
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    let head = String::from_utf8_lossy(&raw);
    head.strip_prefix("HTTP/1.1 ")?.get(..3)?.parse().ok()
}

#[test]
fn hostile_requests_and_a_damaged_history_get_clear_answers_and_the_page_keeps_serving() {
    let (env, port, listen) = after_a_run("web-hostile", 2);
    // Every page after the first (the tables and indexes; the header and
    // schema stay) overwritten while the daemon is down.
    let db = env.dir.join("state/cmm-t/history.sqlite");
    rusqlite::Connection::open(&db)
        .unwrap()
        .execute_batch("PRAGMA wal_checkpoint(TRUNCATE);")
        .unwrap();
    for side in ["-wal", "-shm"] {
        let _ = std::fs::remove_file(format!("{}{side}", db.display()));
    }
    let mut bytes = std::fs::read(&db).unwrap();
    assert!(bytes.len() > 8192, "{} bytes", bytes.len());
    bytes[4096..].fill(0xa5);
    std::fs::write(&db, &bytes).unwrap();

    let mut daemon = env.spawn(&config(&env, &listen, 1, ""), 2);
    wait_for_http(&env, port);
    // Found damaged at start, set aside and rebuilt from the directories.
    env.wait_until(Duration::from_secs(120), "the history is rebuilt", || {
        get(port, "/api/results?last=10", "").json()["total"] == 3
    });
    assert!(
        env.log()
            .contains("the result history is damaged; rebuilding it"),
        "{}",
        env.log()
    );
    assert!(db.with_extension("sqlite.corrupt").exists());

    let long_path = format!("GET /{} HTTP/1.1\r\nHost: x\r\n\r\n", "a".repeat(100_000));
    let huge_header = format!(
        "GET / HTTP/1.1\r\nHost: x\r\nX-Big: {}\r\n\r\n",
        "b".repeat(1 << 20)
    );
    let hostile: [(&str, &[u8]); 6] = [
        ("a request line that is no request", b"GARBAGE\r\n\r\n"),
        (
            "an unknown HTTP version",
            b"GET /api/status HTTP/9.9\r\n\r\n",
        ),
        (
            "TLS bytes on the plain port",
            b"\x16\x03\x01\x00\xa5\x01\x00\x00\xa1\x03\x03\r\n\r\n",
        ),
        (
            "a header line without a colon",
            b"GET / HTTP/1.1\r\nHost: x\r\nBroken\r\n\r\n",
        ),
        ("a path of 100 kB", long_path.as_bytes()),
        ("a header of 1 MiB", huge_header.as_bytes()),
    ];
    for (what, bytes) in hostile {
        let status = raw_status(port, bytes);
        assert!(
            status.is_some_and(|s| (400..500).contains(&s)),
            "{what}: {status:?}"
        );
    }
    for path in [
        "/api/results?last=abc",
        "/api/results?last=-1",
        "/api/trends?last=99999999999999999999999",
        "/api/results/%FF%FE",
        "/api/results/%FF/files/result.json",
        "/api/results/1/files/%C0%AF",
        "/login",
    ] {
        let r = get(port, path, "");
        assert!(
            (400..500).contains(&r.status),
            "{path}: {} {}",
            r.status,
            r.text()
        );
        assert!(!r.text().trim().is_empty(), "{path}: no reason given");
    }
    assert_eq!(get(port, "/api/status", "").json()["instrument"], "cmm-t");
    env.stop(&mut daemon);
    assert!(!env.log().contains("panicked"), "{}", env.log());
}

#[test]
fn links_in_the_results_tree_serve_and_index_nothing() {
    let (env, port, listen) = after_a_run("web-links", 1);
    let dirs = result_dirs(&env);
    let (key, dir) = dirs.iter().next().unwrap();
    let secret = env.dir.join("shadow");
    std::fs::write(&secret, "root:TOPSECRET-hash:19000:0:99999:7:::\n").unwrap();
    // A file the page lists, replaced by a link to the secret.
    let cfg = config(&env, &listen, 1, "");
    let mut daemon = env.spawn(&cfg, 1);
    wait_for_http(&env, port);
    let summary = get(port, &format!("/api/results/{key}"), "").json();
    let listed: Vec<String> = ["points", "scan", "qif"]
        .iter()
        .filter_map(|f| summary["files"][f].as_str().map(String::from))
        .collect();
    let name = listed.first().expect("a listed file besides the record");
    std::fs::remove_file(dir.join(name)).unwrap();
    std::os::unix::fs::symlink(&secret, dir.join(name)).unwrap();
    // A result directory that is a link to one elsewhere, whose record
    // is the secret.
    let elsewhere = env.dir.join("elsewhere");
    std::fs::create_dir_all(&elsewhere).unwrap();
    std::fs::copy(record_file(dir), elsewhere.join("result.json")).unwrap();
    std::os::unix::fs::symlink(&secret, elsewhere.join(name)).unwrap();
    let linked = dir.parent().unwrap().join("999");
    std::os::unix::fs::symlink(&elsewhere, &linked).unwrap();
    for path in [
        format!("/api/results/{key}/files/{name}"),
        format!("/api/results/999/files/{name}"),
        "/api/results/999/files/result.json".to_string(),
        "/api/results/999".to_string(),
    ] {
        let r = get(port, &path, "");
        assert_eq!(r.status, 404, "{path}: {}", r.text());
        assert!(!r.text().contains("TOPSECRET"), "{path}: {}", r.text());
    }
    env.stop(&mut daemon);
    // reindex indexes the real result only, not the linked directory.
    let o = Command::new(bin())
        .args(["reindex", "--config", cfg.to_str().unwrap()])
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    let real = result_dirs(&env).len() - 1;
    assert!(out.starts_with(&format!("{real} results indexed")), "{out}");
}

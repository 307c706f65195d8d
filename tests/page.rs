//! What the operator sees on the page (headless Chromium, the real daemon
//! on the simulated CMM): the files column links each result's files, times
//! are in the browser's time zone with the zone's name, trend axes have
//! round ticks, a trend per limited parameter is labelled with its unit,
//! and the result view lists every parameter of every component with its
//! unit. And what the administrator sees in the log: the start line names
//! every output file and every sink.

mod common;

use common::browser::{self, chromium};
use common::{free_port, Env};
use freeformd::areal::Parameter;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::process::Command;
use std::time::Duration;

/// The DOM Chromium renders at `url`, in the time zone `tz`.
fn dom(browser: &str, url: &str, tz: &str) -> String {
    browser::dom(browser, "page", &[("TZ", tz)], &["--lang=en-US"], url)
}

/// The number of results `/api/status` reports (0 while the page is not up).
fn results(port: u16) -> u64 {
    let Ok(mut s) = TcpStream::connect(("127.0.0.1", port)) else {
        return 0;
    };
    let _ = s.set_read_timeout(Some(Duration::from_secs(10)));
    let req = "GET /api/status HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n";
    if s.write_all(req.as_bytes()).is_err() {
        return 0;
    }
    let mut raw = String::new();
    let _ = s.read_to_string(&mut raw);
    raw.split("\"results\":")
        .nth(1)
        .and_then(|r| r.split(|c: char| !c.is_ascii_digit()).next())
        .and_then(|n| n.parse().ok())
        .unwrap_or(0)
}

/// The text of every element `<tag class="tick" …>text<` in `html`.
fn tick_texts(html: &str) -> Vec<String> {
    html.split("<text class=\"tick\"")
        .skip(1)
        .filter_map(|t| {
            let start = t.find('>')? + 1;
            let end = t[start..].find('<')? + start;
            Some(t[start..end].to_string())
        })
        .collect()
}

#[test]
fn the_page_links_files_shows_local_times_round_ticks_and_every_parameter_with_its_unit() {
    let Some(browser) = chromium() else { return };
    let env = Env::new("page");
    let (port, mqtt) = (free_port(), free_port());
    let cfg = env.config(
        "transport = \"simulated\"",
        &format!(
            "[simulated]\nscans = 3\nidle_ms = 200\n[fit]\ncontrol_points = [8, 8]\n\
             [filter]\ncutoffs_mm = [0.8]\n[plots]\nenabled = false\n[qif]\n[aqdef]\n\
             [mqtt]\nhost = \"127.0.0.1\"\nport = {mqtt}\n\
             [http]\nlisten = \"127.0.0.1:{port}\"\n\
             [tolerance]\nmin_coverage = 0.5\non_warning = \"pass\"\n\
             [[tolerance.filter]]\ncutoff_mm = 0.8\n\
             roughness = {{ Sq_max_mm = 0.01, Smr1_max_percent = 90.0 }}\n\
             waviness = {{ Sdr_max_percent = 50.0 }}\n"
        ),
    );
    let mut daemon = env.spawn(&cfg, 99);
    env.wait_until(Duration::from_secs(120), "three results", || {
        results(port) >= 3
    });

    // The start line: every output file and every sink.
    let log = env.log();
    let start = log
        .lines()
        .find(|l| l.contains("freeformd starting"))
        .expect("no start line");
    for name in ["result.json", "points.csv", "result.qif", "result.dfq"] {
        assert!(start.contains(name), "{name} not in {start}");
    }
    assert!(start.contains("sinks=mqtt"), "{start}");

    let list = dom(browser, &format!("http://127.0.0.1:{port}/"), "Asia/Tokyo");
    let row_start = list
        .find("<tr class=\"link\" data-key=\"1\">")
        .unwrap_or_else(|| panic!("no row of result 1 in\n{list}"));
    let row = &list[row_start..row_start + list[row_start..].find("</tr>").unwrap()];
    for f in ["result.json", "result.qif", "result.dfq"] {
        let link = format!("href=\"/api/results/1/files/{f}\"");
        assert!(row.contains(&link), "{link} not in {row}");
    }
    // The end time: UTC in the title, Tokyo's time (UTC+9) in the text.
    let r = env.result(1);
    let ended = r["ended"].as_str().unwrap();
    assert!(row.contains(&format!("title=\"{ended}\"")), "{row}");
    assert!(row.contains("GMT+9"), "no zone name in {row}");
    // Three trends (one per limited parameter), each axis with round ticks
    // (a 1, 2 or 5 step: at most 3 significant digits).
    assert_eq!(list.matches("<figure class=\"chart\"").count(), 3, "{list}");
    assert!(list.contains("roughness Smr1 at 0.8 mm</b> (%)"), "{list}");
    assert!(list.contains("roughness Sq at 0.8 mm</b> (µm)"), "{list}");
    let ticks = tick_texts(&list);
    assert!(ticks.len() >= 6, "{ticks:?}");
    for t in &ticks {
        let digits = t.chars().filter(|c| c.is_ascii_digit()).collect::<String>();
        let significant = digits.trim_start_matches('0').trim_end_matches('0').len();
        assert!(significant <= 3, "tick {t} is not round: {ticks:?}");
    }

    // The result view: every parameter, both components, with its unit.
    let view = dom(
        browser,
        &format!("http://127.0.0.1:{port}/#/result/1"),
        "UTC",
    );
    for p in Parameter::ALL {
        let row = format!(
            "<tr data-param=\"{}\"><td>{}</td><td>",
            p.as_str(),
            p.as_str()
        );
        let at = view
            .find(&row)
            .unwrap_or_else(|| panic!("{p:?} not in the result view\n{view}"));
        let unit = &view[at + row.len()..];
        let expected = p.unit().shown_symbol().unwrap_or("–");
        assert!(
            unit.starts_with(&format!("{expected}</td>")),
            "{p:?}: {}",
            &unit[..40]
        );
    }
    assert!(
        view.contains("<th>roughness 0.8 mm</th><th>waviness 0.8 mm</th>"),
        "{view}"
    );
    env.stop(&mut daemon);
}

/// `replay` to a broker that refuses the connection names the refusal,
/// not "no acknowledgement".
#[test]
fn replay_names_a_refused_connection() {
    let env = Env::new("page-replay");
    let mqtt = free_port();
    let cfg = env.config(
        "transport = \"simulated\"",
        &format!(
            "[fit]\ncontrol_points = [5, 5]\n[filter]\ncutoffs_mm = [0.8]\n[plots]\nenabled = false\n\
             [mqtt]\nhost = \"127.0.0.1\"\nport = {mqtt}\n\
             [tolerance]\nmin_coverage = 0.5\nform_max_abs_mm = 1.0\n"
        ),
    );
    std::fs::write(env.dir.join("scan.csv"), common::textured_rows(&[])).unwrap();
    let grid = env.grid_dir(1);
    let o = Command::new(common::bin())
        .arg("process")
        .arg(env.dir.join("scan.csv"))
        .arg("--out")
        .arg(&grid)
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = Command::new(common::bin())
        .args([
            "replay",
            "--config",
            cfg.to_str().unwrap(),
            "--timeout-s",
            "3",
        ])
        .arg(&grid)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{stderr}");
    assert!(stderr.contains("not delivered"), "{stderr}");
    assert!(stderr.to_lowercase().contains("refused"), "{stderr}");
    assert!(!stderr.contains("no acknowledgement"), "{stderr}");
}

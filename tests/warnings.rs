//! A warning is part of the verdict. A grid whose cut-off spans fewer than
//! 4 node spacings (the filter is invalid at that lattice) is NOT_EVALUATED
//! by default, and its warning reaches everyone who looks: result.json's
//! verdict, one WARN line in the log per grid, the summary the MQTT sink
//! publishes (as it waits in the outbox for a broker), `/api/results` and
//! `/api/results/<key>`, the page in headless Chromium (a badge on the row,
//! the sentence in the result view), the QIF (a note) and the DFQ (the
//! value attribute 255 of the characteristics at that cut-off). With
//! `[tolerance] on_warning = "pass"` the same grid is judged.
//!
//! The lattice: 24 × 24 nodes of the simulated part, whose median spacing
//! along the surface is 0.2965 mm; cut-off 0.8 mm, so 2.7
//! spacings per cut-off (below 4: `WarningKind::FilterUnresolved`).

mod common;

use common::browser::{self, chromium};
use common::{bin, free_port, Env};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// `on_warning`: the line of `[tolerance]` ("" for none); `tables`: more
/// tables.
fn config(env: &Env, on_warning: &str, tables: &str) -> PathBuf {
    env.config(
        "transport = \"simulated\"",
        &format!(
            "[simulated]\nscans = 1\nlattice = [24, 24]\nspacing_mm = 0.25\nidle_ms = 200\n\
             [fit]\ncontrol_points = [5, 5]\n[filter]\ncutoffs_mm = [0.8]\n[plots]\nenabled = false\n\
             [qif]\n[aqdef]\n{tables}\n\
             [tolerance]\nmin_coverage = 0.5\n{on_warning}\n\
             [[tolerance.filter]]\ncutoff_mm = 0.8\nroughness = {{ Sq_max_mm = 1.0 }}\n"
        ),
    )
}

/// GET `path`: the JSON body of a 200 reply.
fn get_json(port: u16, path: &str) -> Value {
    common::http::get(port, path, "").json()
}

/// The one warning every consumer must show, from result.json.
fn the_warning(result: &Value) -> Value {
    let ws = result["verdict"]["warnings"].as_array().unwrap();
    let unresolved: Vec<&Value> = ws
        .iter()
        .filter(|w| w["kind"] == "filter_unresolved")
        .collect();
    assert_eq!(unresolved.len(), 1, "{ws:?}");
    let w = unresolved[0].clone();
    assert_eq!(w["cutoff_mm"], 0.8);
    assert_eq!(w["invalidates_filter"], true);
    assert!(
        w["message"]
            .as_str()
            .unwrap()
            .starts_with("cut-off 0.8 mm spans only 2.7 node spacings"),
        "{w}"
    );
    w
}

#[test]
fn a_filter_invalid_at_the_lattice_is_not_evaluated_and_said_everywhere() {
    let env = Env::new("warnings");
    let (port, mqtt) = (free_port(), free_port());
    // No broker listens on `mqtt`: the summary waits in the outbox, as
    // the sink publishes it.
    let cfg = config(
        &env,
        "",
        &format!(
            "[http]\nlisten = \"127.0.0.1:{port}\"\n[mqtt]\nhost = \"127.0.0.1\"\nport = {mqtt}\n"
        ),
    );
    // More scans than the simulated device makes: the daemon stays up to
    // serve the page after its one grid.
    let mut daemon = env.spawn(&cfg, 99);
    env.wait_until(Duration::from_secs(120), "no result", || {
        env.grid_dir(1).join("result.json").exists()
    });
    let result = env.result(1);
    assert_eq!(
        result["verdict"]["status"], "NOT_EVALUATED",
        "{}",
        result["verdict"]
    );
    let reason = result["verdict"]["reason"].as_str().unwrap();
    assert!(
        reason.starts_with(
            "the limits at 0.8 mm cannot be judged: the filter is invalid at this lattice"
        ),
        "{reason}"
    );
    let w = the_warning(&result);
    // Every warning of the verdict a WARN line, once for the grid.
    env.wait_until(Duration::from_secs(30), "no WARN line", || {
        env.log().contains("result warning")
    });
    let lines: Vec<String> = env
        .log()
        .lines()
        .filter(|l| l.contains("result warning") && l.contains("filter_unresolved"))
        .map(String::from)
        .collect();
    assert_eq!(lines.len(), 1, "{lines:?}");
    assert!(
        lines[0].contains("WARN") && lines[0].contains("grid=1"),
        "{}",
        lines[0]
    );
    assert!(
        lines[0].contains(w["message"].as_str().unwrap()),
        "{}",
        lines[0]
    );
    // The MQTT summary, as queued for the broker.
    let outbox = env.dir.join("state/cmm-t/outbox/mqtt");
    env.wait_until(Duration::from_secs(30), "nothing queued for MQTT", || {
        queued(&outbox).is_some()
    });
    let summary = queued(&outbox).unwrap();
    common::assert_summary(&summary);
    assert!(
        summary["verdict"]["warnings"]
            .as_array()
            .unwrap()
            .contains(&w),
        "{summary}"
    );
    // The API: the list and the result.
    env.wait_until(Duration::from_secs(30), "the API lists no result", || {
        get_json(port, "/api/results?last=5")["results"]
            .as_array()
            .is_some_and(|r| !r.is_empty())
    });
    let list = get_json(port, "/api/results?last=5");
    common::assert_schema("http-results", &list);
    assert!(
        list["results"][0]["warnings"]
            .as_array()
            .unwrap()
            .contains(&w),
        "{list}"
    );
    let one = get_json(port, "/api/results/1");
    common::assert_summary(&one);
    assert!(
        one["verdict"]["warnings"].as_array().unwrap().contains(&w),
        "{one}"
    );
    // The QIF: a note; the DFQ: the value of the 0.8 mm characteristic
    // there, marked 255 (not to be used).
    let qif = std::fs::read_to_string(env.grid_dir(1).join("result.qif")).unwrap();
    assert!(
        qif.contains("<AttributeStr name=\"freeformd warning\" value=\"filter_unresolved: cut-off 0.8 mm spans only 2.7"),
        "{qif}"
    );
    let dfq: String = std::fs::read(env.grid_dir(1).join("result.dfq"))
        .unwrap()
        .iter()
        .map(|&b| b as char)
        .collect();
    let values = dfq.lines().find(|l| l.contains('\u{14}')).unwrap();
    let attributes: Vec<&str> = values
        .split('\u{0f}')
        .map(|v| v.split('\u{14}').nth(1).unwrap())
        .collect();
    let numbers: Vec<&str> = (1..=attributes.len())
        .map(|i| {
            dfq.lines()
                .find_map(|l| l.strip_prefix(&format!("K2001/{i} ")))
                .unwrap()
        })
        .collect();
    for (n, a) in numbers.iter().zip(&attributes) {
        let expected = if n.ends_with("-0.8") { "255" } else { "0" };
        assert_eq!(*a, expected, "{n}: {values:?}");
    }
    assert!(numbers.contains(&"R-Sq-0.8"), "{numbers:?}");
    page_shows_the_warning(port, w["message"].as_str().unwrap());
    env.stop(&mut daemon);
}

/// The summary of the first entry queued in `outbox`.
fn queued(outbox: &Path) -> Option<Value> {
    let mut names: Vec<PathBuf> = std::fs::read_dir(outbox)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    names.sort();
    let text = std::fs::read_to_string(names.first()?).ok()?;
    let v: Value = serde_json::from_str(&text).ok()?;
    Some(v["summary"].clone())
}

/// The DOM headless Chromium renders at `url`.
fn dom(browser: &str, url: &str) -> String {
    browser::dom(browser, "warn", &[], &[], url)
}

/// The row of the result has a badge, the result view the sentence.
fn page_shows_the_warning(port: u16, message: &str) {
    let Some(browser) = chromium() else { return };
    let list = dom(browser, &format!("http://127.0.0.1:{port}/"));
    let row_start = list
        .find("<tr class=\"link\" data-key=\"1\">")
        .unwrap_or_else(|| panic!("no row of result 1 in\n{list}"));
    let row = &list[row_start..row_start + list[row_start..].find("</tr>").unwrap()];
    assert!(row.contains("class=\"warn-badge\""), "{row}");
    let view = dom(browser, &format!("http://127.0.0.1:{port}/#/result/1"));
    let escaped = message
        .replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;");
    assert!(
        view.contains("<ul class=\"warnings\"><li data-kind=\"filter_unresolved\">0.8 mm: "),
        "{view}"
    );
    assert!(view.contains(&escaped), "{view}");
    assert!(
        view.contains("(the filter is invalid at this lattice)"),
        "{view}"
    );
}

/// `process` of the daemon's grid: NOT_EVALUATED by default, judged with
/// `on_warning = "pass"`, and with `"not_evaluated"` every warning counts
/// (the same one here). The terminal summary says the warning.
#[test]
fn on_warning_pass_judges_the_same_grid() {
    let env = Env::new("warnings-pass");
    let cfg = config(&env, "", "");
    env.run(&cfg, 1, Duration::from_secs(120));
    let scan = env.grid_dir(1).join("scan.csv");
    for (setting, status) in [
        ("", "NOT_EVALUATED"),
        ("on_warning = \"pass\"", "PASS"),
        ("on_warning = \"not_evaluated\"", "NOT_EVALUATED"),
    ] {
        let cfg = config(&env, setting, "");
        let out = env
            .dir
            .join(format!("process-{}", status.len() + setting.len()));
        let o = Command::new(bin())
            .arg("process")
            .arg(&scan)
            .arg("--out")
            .arg(&out)
            .arg("--config")
            .arg(&cfg)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let text = std::fs::read_to_string(out.join("result.json")).unwrap();
        let r: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(
            r["verdict"]["status"], status,
            "{setting}: {}",
            r["verdict"]
        );
        the_warning(&r);
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(
            stdout.contains("  warning: cut-off 0.8 mm spans only 2.7 node spacings"),
            "{stdout}"
        );
    }
}

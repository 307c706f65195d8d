//! The daemon's log lines as their readers need them: no colour codes in
//! a pipe or file, syslog priorities for journald, one JSON object per
//! line for shippers, and a start-up line saying what runs.

mod common;

use common::Env;
use std::time::Duration;

fn run_with(format: Option<&str>, name: &str) -> String {
    let env = Env::new(name);
    let log = format.map_or(String::new(), |f| format!("[log]\nformat = \"{f}\"\n"));
    let cfg = env.config(
        "transport = \"simulated\"",
        &format!("[simulated]\nscans = 1\n[fit]\ncontrol_points = [8, 8]\n{log}"),
    );
    env.run(&cfg, 1, Duration::from_secs(60));
    env.log()
}

#[test]
fn logs_to_a_file_carry_no_colour_codes_and_start_with_what_runs() {
    let log = run_with(None, "log-text");
    assert!(
        !log.contains('\u{1b}'),
        "ANSI escapes in a non-terminal log:\n{log}"
    );
    let first = log.lines().next().unwrap_or_default();
    assert!(
        first.contains("freeformd starting") && first.contains(env!("CARGO_PKG_VERSION")),
        "{first}"
    );
    assert!(
        first.contains("transport=simulated") && first.contains("sinks=none"),
        "{first}"
    );
}

#[test]
fn journald_lines_carry_their_syslog_priority() {
    let log = run_with(Some("journald"), "log-journald");
    for line in log.lines() {
        assert!(
            ["<3>", "<4>", "<6>", "<7>"]
                .iter()
                .any(|p| line.starts_with(p)),
            "no priority prefix: {line}"
        );
    }
    assert!(log
        .lines()
        .any(|l| l.starts_with("<6>") && l.contains("freeformd starting")));
    assert!(!log.contains('\u{1b}'));
}

#[test]
fn json_lines_are_objects_with_level_and_message() {
    let log = run_with(Some("json"), "log-json");
    let mut n = 0;
    for line in log.lines() {
        let v: serde_json::Value =
            serde_json::from_str(line).unwrap_or_else(|e| panic!("not JSON ({e}): {line}"));
        assert!(
            v["level"].is_string() && v["fields"]["message"].is_string(),
            "{line}"
        );
        n += 1;
    }
    assert!(n > 3, "{log}");
}

//! The configuration as the command line sees it: `check-config` shows
//! absolute paths taken from the file's own directory and refuses names
//! and files that would escape their place; two daemons on one state
//! directory cannot run at once.

mod common;

use common::{bin, wait, Env};
use std::process::Command;
use std::time::Duration;

fn check_config(path: &std::path::Path, cwd: &std::path::Path) -> (i32, String, String) {
    let o = Command::new(bin())
        .args(["check-config"])
        .arg(path)
        .current_dir(cwd)
        .output()
        .unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn check_config_shows_relative_paths_resolved_against_the_files_directory() {
    let env = Env::new("cfg-relative");
    let sub = env.dir.join("etc");
    std::fs::create_dir_all(&sub).unwrap();
    let file = sub.join("cmm.toml");
    std::fs::write(
        &file,
        "[instrument]\ntransport = \"simulated\"\n[output]\ndir = \"../results\"\n[state]\ndir = \"state\"\n",
    )
    .unwrap();
    // Run from somewhere else entirely: the file's directory counts.
    let (code, out, err) = check_config(&file, std::path::Path::new("/"));
    assert_eq!(code, 0, "{err}");
    let results = format!("dir = \"{}\"", env.dir.join("results").display());
    let state = format!("dir = \"{}\"", sub.join("state").display());
    assert!(out.contains(&results) && out.contains(&state), "{out}");
}

#[test]
fn check_config_refuses_a_qif_file_outside_the_result_directory_naming_line_and_key() {
    let env = Env::new("cfg-qif");
    for (name, bad) in [
        ("abs", "/tmp/x.qif"),
        ("up", "../../../x.qif"),
        ("own", "result.json"),
    ] {
        let file = env.dir.join(format!("{name}.toml"));
        std::fs::write(
            &file,
            format!("[instrument]\ntransport = \"simulated\"\n\n[qif]\nfile = \"{bad}\"\n"),
        )
        .unwrap();
        let (code, _, err) = check_config(&file, &env.dir);
        assert_eq!(code, 2, "{bad}: {err}");
        assert!(
            err.contains(":5:") && err.contains("key qif.file"),
            "{bad}: {err}"
        );
    }
}

#[test]
fn a_second_daemon_on_the_same_state_directory_exits_2_naming_the_first() {
    let env = Env::new("cfg-lock");
    let cfg = env.config(
        "transport = \"simulated\"",
        "[simulated]\nrate = 50\n[fit]\ncontrol_points = [8, 8]\n",
    );
    let mut first = env.spawn(&cfg, 99);
    let lock = env.dir.join("state/cmm-t/lock");
    let pid = first.id().to_string();
    env.wait_until(
        Duration::from_secs(30),
        "the first daemon never took its lock",
        || std::fs::read_to_string(&lock).is_ok_and(|t| t.trim() == pid),
    );
    let o = Command::new(bin())
        .args(["run", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains(&format!("pid {pid}")) && err.contains("already running"),
        "{err}"
    );
    env.stop(&mut first);
    // The lock goes with the process: a new daemon starts at once.
    let mut again = env.spawn(&cfg, 99);
    env.wait_until(Duration::from_secs(30), "the lock was not released", || {
        std::fs::read_to_string(&lock).is_ok_and(|t| t.trim() == again.id().to_string())
    });
    env.stop(&mut again);
    assert_eq!(wait(&mut again, Duration::from_secs(1)), Some(0));
}

fn status(cfg: &std::path::Path, cwd: &std::path::Path) -> (i32, String) {
    let o = Command::new(bin())
        .args(["status", "--config"])
        .arg(cfg)
        .current_dir(cwd)
        .output()
        .unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stdout).into_owned() + &String::from_utf8_lossy(&o.stderr),
    )
}

#[test]
fn status_run_from_elsewhere_reads_the_state_directory_the_config_names() {
    let env = Env::new("cfg-status");
    let file = env.dir.join("cmm.toml");
    std::fs::write(
        &file,
        "[instrument]\nname = \"cmm-s\"\ntransport = \"simulated\"\n[state]\ndir = \"state\"\n",
    )
    .unwrap();
    let state = env.dir.join("state/cmm-s");
    std::fs::create_dir_all(&state).unwrap();
    let (code, out) = status(&file, std::path::Path::new("/"));
    assert_eq!(code, 3, "{out}");
    assert!(
        out.contains(&format!("no status file in {}", state.display())),
        "{out}"
    );
    // A damaged status file is said to be damaged, not "never started".
    std::fs::write(state.join("status.json"), "{ \"pid\": 12").unwrap();
    let (code, out) = status(&file, std::path::Path::new("/"));
    assert_eq!(code, 3, "{out}");
    assert!(
        out.contains("cannot be read") && !out.contains("never started"),
        "{out}"
    );
}

#[test]
fn check_config_refuses_nonsense_that_used_to_pass_and_fail_later() {
    let env = Env::new("cfg-nonsense");
    let long = "a".repeat(300);
    for (name, table) in [
        (
            "points",
            "[scan]\nmax_points = 100_000_000_000\n".to_string(),
        ),
        ("cutoff", "[filter]\ncutoffs_mm = [1e308]\n".to_string()),
        ("twice", "[filter]\ncutoffs_mm = [0.8, 0.8]\n".to_string()),
        ("long-name", format!("[instrument]\nname = \"{long}\"\n")),
        (
            "nul-name",
            "[instrument]\nname = \"cmm\\u0000\"\n".to_string(),
        ),
        (
            "steps",
            "[filter]\nscheme = \"chebyshev\"\nsteps = 100000\n".to_string(),
        ),
    ] {
        let file = env.dir.join(format!("{name}.toml"));
        let text = if table.starts_with("[instrument]") {
            table.replace(
                "[instrument]\n",
                "[instrument]\ntransport = \"simulated\"\n",
            )
        } else {
            format!("[instrument]\ntransport = \"simulated\"\n{table}")
        };
        std::fs::write(&file, text).unwrap();
        let (code, _, err) = check_config(&file, &env.dir);
        assert_eq!(code, 2, "{name}: {err}");
        assert!(err.contains(": key "), "{name}: {err}");
    }
}

#[test]
fn run_logs_each_deprecated_transport_key_at_its_file_line_and_key() {
    let env = Env::new("cfg-deprecated");
    let cfg = env.config(
        "transport = \"simulated\"\nbaud = 9600",
        "[simulated]\nrate = 50\n[fit]\ncontrol_points = [8, 8]\n",
    );
    let mut d = env.spawn(&cfg, 99);
    let want = format!(
        "{}:4:1: key instrument.baud: is not used by transport \"simulated\"",
        cfg.display()
    );
    env.wait_until(Duration::from_secs(30), "no located warning logged", || {
        env.log().contains(&want)
    });
    let log = env.log();
    let starting = log.find("freeformd starting").unwrap_or(usize::MAX);
    assert!(starting < log.find(&want).unwrap(), "{log}");
    env.stop(&mut d);
}

/// Every `key = number` (or array or inline table of numbers) of
/// `config/reference.toml`, commented out or not, with the table it is
/// documented in: (table, key as written, value text).
fn reference_numbers() -> Vec<(String, String, toml::Value)> {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/reference.toml"
    ))
    .unwrap();
    let mut table = String::new();
    let mut out = Vec::new();
    for raw in text.lines() {
        let line = raw.trim_start_matches('#').trim();
        if line.starts_with('[') {
            table = line.trim_matches(|c| c == '[' || c == ']').to_string();
            continue;
        }
        let Some((key, _)) = line.split_once('=') else {
            continue;
        };
        let key = key.trim();
        if key.is_empty() || !key.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            continue;
        }
        // The value, without a trailing comment.
        let Ok(doc) = toml::from_str::<toml::Table>(line)
            .or_else(|_| toml::from_str::<toml::Table>(line.split(" #").next().unwrap_or("")))
        else {
            continue;
        };
        let Some(v) = doc.get(key) else { continue };
        let numeric = |v: &toml::Value| v.is_integer() || v.is_float();
        let has_number = match v {
            v if numeric(v) => true,
            toml::Value::Array(a) => a.iter().any(numeric),
            toml::Value::Table(t) => t.values().any(numeric),
            _ => false,
        };
        if has_number {
            out.push((table.clone(), key.to_string(), v.clone()));
        }
    }
    out
}

/// The bound of `table.key` (`key.inner` for an inline table's key).
fn bound_of(table: &str, key: &str) -> Option<freeformd::config::Bound> {
    freeformd::config::BOUNDS.iter().copied().find(|b| {
        b.tables.contains(&table)
            && (b.key == key
                || b.key
                    .strip_suffix(".*")
                    .is_some_and(|h| key.starts_with(&format!("{h}."))))
    })
}

/// Values outside `b`, as TOML text: the common hostile ones and the ones
/// just past each end.
fn beyond(b: &freeformd::config::Bound) -> Vec<String> {
    let mut v: Vec<String> = [
        "1e20",
        "-1e20",
        "nan",
        "inf",
        "-inf",
        "18446744073709551616",
    ]
    .map(String::from)
    .to_vec();
    match b.range {
        freeformd::config::Range::Whole { min, max } => {
            if min > i64::MIN {
                v.push((min - 1).to_string());
            }
            if max < i64::MAX {
                v.push((max + 1).to_string());
            }
            v.push(format!("{min}.5"));
        }
        freeformd::config::Range::Real {
            min,
            max,
            above_min,
        } => {
            v.push(if above_min {
                format!("{min:?}")
            } else {
                format!("{:?}", min - 1e-3 * (max - min).max(1.0))
            });
            v.push(format!("{:?}", max + 1e-3 * (max - min).max(1.0)));
        }
    }
    v
}

#[test]
fn every_number_of_the_reference_configuration_has_a_bound_refused_beyond_it_at_its_line_and_key() {
    let numbers = reference_numbers();
    assert!(
        numbers.len() > 60,
        "only {} numeric keys found",
        numbers.len()
    );
    for (table, key, value) in numbers {
        // An inline table's keys each, a plain key as itself.
        let keys: Vec<String> = match &value {
            toml::Value::Table(t) => t.keys().map(|k| format!("{key}.{k}")).collect(),
            _ => vec![key.clone()],
        };
        for full in keys {
            let b = bound_of(&table, &full)
                .unwrap_or_else(|| panic!("[{table}] {full} has no bound in config::BOUNDS"));
            for bad in beyond(&b) {
                let assignment = match full.split_once('.') {
                    Some((head, inner)) => format!("{head} = {{ {inner} = {bad} }}"),
                    None if value.is_array() => format!("{key} = [{bad}]"),
                    None => format!("{key} = {bad}"),
                };
                let header = if table.contains('.') && table.starts_with("tolerance") {
                    format!("[[{table}]]")
                } else {
                    format!("[{table}]")
                };
                let text =
                    format!("[instrument]\ntransport = \"simulated\"\n\n{header}\n{assignment}\n");
                let parsed = std::panic::catch_unwind(|| {
                    freeformd::config::Config::parse(&text, std::path::Path::new("hostile.toml"))
                });
                let Ok(result) = parsed else {
                    panic!("{text}: the parser panicked");
                };
                let e = match result {
                    Ok(_) => panic!("{text}: accepted"),
                    Err(e) => e,
                };
                let shown = e.to_string();
                assert!(shown.starts_with("hostile.toml:5:"), "{text}: {shown}");
                // The TOML parser names a number it cannot hold by its line.
                if !bad.starts_with("18446744073709551616") {
                    assert!(
                        shown.contains(&format!("key {table}.{key}")),
                        "{text}: {shown}"
                    );
                }
            }
        }
    }
}

#[test]
fn a_stall_timeout_no_duration_holds_is_refused_by_check_config_and_run_alike() {
    let env = Env::new("cfg-stall");
    let file = env.dir.join("cmm.toml");
    std::fs::write(
        &file,
        format!(
            "[instrument]\ntransport = \"simulated\"\n[output]\ndir = \"{0}/out\"\n[state]\ndir = \"{0}/state\"\n[scan]\nstall_timeout_s = 1e20\n",
            env.dir.display()
        ),
    )
    .unwrap();
    let (code, _, err) = check_config(&file, &env.dir);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("cmm.toml:8:1: key scan.stall_timeout_s: 1e20 is out of range"),
        "{err}"
    );
    let o = Command::new(bin())
        .arg("run")
        .arg("--config")
        .arg(&file)
        .output()
        .unwrap();
    let run_err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{run_err}");
    assert!(run_err.contains("key scan.stall_timeout_s"), "{run_err}");
    assert!(!run_err.contains("panicked"), "{run_err}");
}

#[test]
fn docs_limits_lists_every_bound_of_the_configuration() {
    let doc =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/limits.md")).unwrap();
    for b in freeformd::config::BOUNDS {
        let row = format!("| {} | `{}` |", b.tables.join(", "), b.key);
        assert!(doc.contains(&row), "docs/limits.md has no row {row}");
    }
}

/// Three mistakes of different kinds in one file, each reported in the one
/// run with its line and key, in sentences: a misspelt key (with the key
/// meant), a number written as a string (named as what TOML holds, not
/// as a Rust type), and a limit on a cut-off that is not filtered.
#[test]
fn check_config_reports_three_mistakes_of_one_file_in_one_run() {
    let env = Env::new("cfg-three");
    let file = env.dir.join("cmm.toml");
    std::fs::write(
        &file,
        "[instrument]\ntransport = \"simulated\"\n\
         [fit]\ncontrol_pionts = [5, 5]\n\
         [plc]\nlisten = \"127.0.0.1:1503\"\nmax_connections = \"16\"\n\
         [filter]\ncutoffs_mm = [0.8]\n\
         [[tolerance.filter]]\ncutoff_mm = 2.5\nroughness = { Sq_max_mm = 0.001 }\n",
    )
    .unwrap();
    let (code, out, err) = check_config(&file, &env.dir);
    assert_eq!(code, 2, "{err}");
    assert!(out.is_empty(), "{out}");
    let lines: Vec<&str> = err.lines().collect();
    let path = file.display().to_string();
    assert_eq!(lines.len(), 4, "{err}");
    assert!(
        lines[0].starts_with(&format!("freeformd: {path}:4:1: key fit.control_pionts: unknown key `control_pionts`: did you mean `control_points`?")),
        "{err}"
    );
    assert!(
        lines[1].starts_with(&format!("freeformd: {path}:7"))
            && lines[1].contains("key plc.max_connections")
            && lines[1].contains("found the string \"16\""),
        "{err}"
    );
    assert!(
        !lines[1].contains("usize") && !lines[1].contains("u16"),
        "{err}"
    );
    assert!(
        lines[2].contains("key tolerance.filter.cutoff_mm")
            && lines[2].contains("cut-off 2.5 mm has limits but is not in [filter] cutoffs_mm"),
        "{err}"
    );
    assert_eq!(
        lines[3],
        format!("freeformd: 3 problems in {path}"),
        "{err}"
    );
}

//! Every command that writes to standard output survives a reader that has
//! gone, as `ls | head` does: `freeformd status | head -1` and
//! `freeformd history | head` exit 0 with nothing on standard error (they
//! panicked with "failed printing to stdout: Broken pipe", exit 101).
//!
//! Two real pipes: one whose reading end is closed before the command
//! starts (so its first write already meets the closed pipe, whatever the
//! timing), and the shell's `| head -1` with `pipefail`, as people type it.

mod common;

use common::{bin, textured_rows, Env};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

/// A configuration with one result (`freeformd process` of the textured
/// scan into `<results>/cmm-t/1`), so `history` has rows to print.
fn instance(name: &str) -> (Env, PathBuf) {
    let env = Env::new(&format!("pipe-{name}"));
    let cfg = env.config(
        "transport = \"simulated\"",
        "[fit]\ncontrol_points = [5, 5]\n[filter]\ncutoffs_mm = [0.8]\n\
         [plots]\nenabled = false\n[tolerance]\nmin_coverage = 0.5\nform_max_abs_mm = 1.0\n",
    );
    std::fs::write(env.dir.join("scan.csv"), textured_rows(&[])).unwrap();
    let o = Command::new(bin())
        .arg("process")
        .arg(env.dir.join("scan.csv"))
        .arg("--out")
        .arg(env.grid_dir(1))
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    (env, cfg)
}

/// `freeformd <args>` with standard output a pipe nobody reads any more.
fn into_closed_pipe(args: &[&str]) -> Output {
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    Command::new(bin())
        .args(args)
        .stdout(writer)
        .stderr(Stdio::piped())
        .output()
        .unwrap()
}

fn assert_quiet_success(what: &str, o: &Output) {
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{what}: {stderr}");
    assert!(
        stderr.is_empty(),
        "{what} wrote to standard error: {stderr}"
    );
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn every_command_that_prints_exits_0_quietly_into_a_closed_pipe() {
    let (env, cfg) = instance("closed");
    let c = s(&cfg);
    let scan = env.dir.join("scan.csv");
    let again = env.dir.join("again");
    let commands: Vec<Vec<&str>> = vec![
        vec!["status", "--config", c],
        vec!["history", "--config", c],
        vec!["history", "--config", c, "--param", "Sq", "--cutoff", "0.8"],
        vec!["reindex", "--config", c],
        vec!["check-config", c, "--no-environment"],
        vec!["process", s(&scan), "--out", s(&again), "--config", c],
        vec!["--help"],
        vec!["--version"],
    ];
    for args in commands {
        let o = into_closed_pipe(&args);
        assert_quiet_success(&args.join(" "), &o);
    }
}

/// As people type it. `status` of an instance that is not running exits 3
/// when it wrote everything before `head` went, 0 when `head` went first;
/// neither is a panic.
#[test]
fn status_and_history_piped_into_head_exit_quietly() {
    let (_env, cfg) = instance("head");
    for (command, codes) in [("history", &[0][..]), ("status", &[0, 3][..])] {
        let line = format!(
            "set -o pipefail; '{}' {command} --config '{}' | head -1",
            bin(),
            s(&cfg)
        );
        let o = Command::new("bash").args(["-c", &line]).output().unwrap();
        let stdout = String::from_utf8_lossy(&o.stdout);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(
            o.status.code().is_some_and(|c| codes.contains(&c)),
            "{line}: {:?} {stderr}",
            o.status
        );
        assert!(
            stderr.is_empty(),
            "{line} wrote to standard error: {stderr}"
        );
        assert_eq!(stdout.lines().count(), 1, "{stdout}");
    }
}

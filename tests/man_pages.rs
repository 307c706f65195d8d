//! The man pages and completions `freeformd generate-man` and
//! `generate-completions` write: one page per visible subcommand of
//! `freeformd help`, none for the hidden ones, rendered by man-db's own
//! reader (`man -l`) with the options the command line has; a bash
//! completion that bash parses and that offers the subcommands.

use std::path::{Path, PathBuf};
use std::process::Command;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_freeformd")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("freeformd-man-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn stdout(cmd: &mut Command) -> String {
    let o = cmd.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The subcommands `freeformd help` lists (not `help` itself).
fn subcommands() -> Vec<String> {
    let help = stdout(Command::new(bin()).arg("help"));
    help.lines()
        .skip_while(|l| !l.starts_with("Commands:"))
        .skip(1)
        .take_while(|l| !l.trim().is_empty())
        .filter_map(|l| l.split_whitespace().next())
        .filter(|s| *s != "help")
        .map(str::to_owned)
        .collect()
}

/// The page as man-db renders it, or None where `man` is not installed.
fn rendered(page: &Path) -> Option<String> {
    let o = Command::new("man")
        .arg("-l")
        .arg(page)
        .env("MANPAGER", "cat")
        .env("MANWIDTH", "120")
        .env("LC_ALL", "C.UTF-8")
        // No hyphenation, so words are found whole.
        .env("MANROFFOPT", "-rHY=0")
        .output()
        .ok()?;
    assert!(
        o.status.success(),
        "man -l {}: {}",
        page.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    // Lines joined: a phrase may wrap.
    let text = String::from_utf8_lossy(&o.stdout);
    Some(text.split_whitespace().collect::<Vec<_>>().join(" "))
}

#[test]
fn every_visible_subcommand_has_a_man_page_and_the_hidden_ones_none() {
    let dir = tmp("pages");
    let listed = stdout(Command::new(bin()).arg("generate-man").arg(&dir));
    let subs = subcommands();
    assert!(
        subs.iter().any(|s| s == "check-config") && subs.len() >= 5,
        "{subs:?}"
    );
    let mut want: Vec<String> = subs.iter().map(|s| format!("freeformd-{s}.1")).collect();
    want.push("freeformd.8".into());
    // The configuration's page (tests/manual.rs checks its content).
    want.push("freeformd.toml.5".into());
    want.sort();
    let mut have: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    have.sort();
    assert_eq!(have, want, "pages written");
    assert_eq!(listed.lines().count(), want.len(), "{listed}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn man_renders_the_pages_with_the_options_and_the_exit_status() {
    let dir = tmp("render");
    stdout(Command::new(bin()).arg("generate-man").arg(&dir));
    let Some(main) = rendered(&dir.join("freeformd.8")) else {
        eprintln!("skipped: man (man-db) is not installed");
        return;
    };
    assert!(main.contains("Exit status: 0 success"), "{main}");
    assert!(main.contains("check-config"), "{main}");
    let check = rendered(&dir.join("freeformd-check-config.1")).unwrap();
    assert!(check.contains("--no-environment"), "{check}");
    assert!(check.contains("sudo -u freeformd"), "{check}");
    let run = rendered(&dir.join("freeformd-run.1")).unwrap();
    assert!(run.contains("--config") && run.contains("--scans"), "{run}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bash_parses_the_completion_and_it_offers_the_subcommands() {
    let dir = tmp("completions");
    stdout(Command::new(bin()).arg("generate-completions").arg(&dir));
    for f in ["bash/freeformd", "zsh/_freeformd", "fish/freeformd.fish"] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    let bash = dir.join("bash/freeformd");
    // Load it and ask for the completions of `freeformd ch`.
    let script = format!(
        "source {}; COMP_WORDS=(freeformd ch); COMP_CWORD=1; COMP_LINE='freeformd ch'; COMP_POINT=12; _freeformd freeformd ch freeformd; printf '%s\\n' \"${{COMPREPLY[@]}}\"",
        bash.display()
    );
    let out = stdout(Command::new("bash").arg("-c").arg(&script));
    assert_eq!(out.trim(), "check-config", "{out}");
    std::fs::remove_dir_all(&dir).unwrap();
}

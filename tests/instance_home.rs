//! One idea of where an instance lives: a root shell's `history`,
//! `status` and `check-config` of `/etc/freeformd/<x>.toml` read
//! `/var/lib/freeformd/<x>/…`, the directories the unit
//! `freeformd@<x>.service` gives it (`StateDirectory=freeformd/%i`), and
//! create nothing owned by root there: they run as the directory's owner.
//!
//! Real paths, so root only (elsewhere the test says it is skipped): a
//! throw-away instance `ffd-test-<pid>` whose directory belongs to
//! `nobody` (uid 65534) stands for the service's.

mod common;

use common::{bin, is_root, textured_rows};
use std::os::unix::fs::{chown, MetadataExt};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const NOBODY: u32 = 65534;

/// The user the instance's files belong to, as the unit's would: the
/// owner of /var/lib/freeformd where the package made it (its `freeformd`
/// user; the directory is 0750, so nobody else could reach the instance),
/// otherwise `nobody`.
fn service_user() -> (u32, u32) {
    match std::fs::metadata("/var/lib/freeformd") {
        Ok(m) if m.uid() != 0 => (m.uid(), m.gid()),
        _ => (NOBODY, NOBODY),
    }
}

/// Removes the instance's configuration and directory when the test ends.
struct Instance {
    config: PathBuf,
    home: PathBuf,
}

impl Drop for Instance {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.config);
        let _ = std::fs::remove_dir_all(&self.home);
    }
}

fn run(args: &[&str]) -> Output {
    Command::new(bin()).args(args).output().unwrap()
}

/// Every path under `dir` (itself included) with its owner.
fn owners(dir: &Path, out: &mut Vec<(PathBuf, u32)>) {
    let Ok(m) = std::fs::symlink_metadata(dir) else {
        return;
    };
    out.push((dir.to_path_buf(), m.uid()));
    if m.is_dir() {
        for e in std::fs::read_dir(dir).unwrap().flatten() {
            owners(&e.path(), out);
        }
    }
}

#[test]
fn a_root_shell_reads_the_units_directories_and_creates_nothing_owned_by_root() {
    if !is_root() {
        eprintln!("skipped: needs root (it writes /etc/freeformd and /var/lib/freeformd)");
        return;
    }
    let name = format!("ffd-test-{}", std::process::id());
    std::fs::create_dir_all("/etc/freeformd").unwrap();
    let inst = Instance {
        config: PathBuf::from(format!("/etc/freeformd/{name}.toml")),
        home: PathBuf::from(format!("/var/lib/freeformd/{name}")),
    };
    // The result of one scan where the unit's daemon would have put it.
    let cfg_text = "[instrument]\nname = \"cmm-t\"\ntransport = \"simulated\"\n\
         [fit]\ncontrol_points = [5, 5]\n[filter]\ncutoffs_mm = [0.8]\n[plots]\nenabled = false\n\
         [tolerance]\nmin_coverage = 0.5\nform_max_abs_mm = 1.0\n";
    std::fs::write(&inst.config, cfg_text).unwrap();
    let results = inst.home.join("results/cmm-t");
    std::fs::create_dir_all(&results).unwrap();
    let scan = inst.home.join("scan.csv");
    std::fs::write(&scan, textured_rows(&[])).unwrap();
    let config = inst.config.to_str().unwrap();
    let grid = results.join("1");
    let o = run(&[
        "process",
        scan.to_str().unwrap(),
        "--out",
        grid.to_str().unwrap(),
        "--config",
        config,
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // The service's: every file of the instance belongs to its user.
    let (user, group) = service_user();
    let mut all = Vec::new();
    owners(&inst.home, &mut all);
    for (p, _) in &all {
        chown(p, Some(user), Some(group)).unwrap();
    }

    let o = run(&["history", "--config", config]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.contains("1 of 1 results"), "{out}");
    let db = inst.home.join("state/cmm-t/history.sqlite");
    assert!(db.exists(), "no {}", db.display());
    let o = run(&["status", "--config", config]);
    let out = String::from_utf8_lossy(&o.stdout);
    let state = inst.home.join("state/cmm-t");
    assert!(out.contains(&state.display().to_string()), "{out}");
    let o = run(&["check-config", config, "--no-environment"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains(&format!("dir = \"{}\"", inst.home.join("state").display())),
        "{out}"
    );

    let mut all = Vec::new();
    owners(&inst.home, &mut all);
    let roots: Vec<&PathBuf> = all
        .iter()
        .filter(|(_, u)| *u != user)
        .map(|(p, _)| p)
        .collect();
    assert!(
        roots.is_empty(),
        "owned by another user than the instance's: {roots:?}"
    );
    assert!(
        !Path::new("/var/lib/freeformd/state/cmm-t").exists(),
        "the old layout was used"
    );
}

//! The systemd unit's promises that a test can keep without a booted
//! systemd (CI has none; `systemd/verify.sh` adds systemd-analyze and the
//! system call filter): exit 2 for a bad configuration is final under
//! `RestartPreventExitStatus=2`, and under the unit's `UMask=` a result is
//! readable by the group and by nobody else.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::Command;

fn unit() -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("systemd/freeformd@.service");
    std::fs::read_to_string(path).unwrap()
}

/// The value of `Key=` in the unit (the last one, as systemd takes it).
fn setting(key: &str) -> Option<String> {
    unit()
        .lines()
        .filter_map(|l| l.strip_prefix(&format!("{key}=")))
        .next_back()
        .map(str::to_owned)
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("freeformd-unit-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn a_bad_configuration_exits_2_which_the_unit_never_restarts() {
    assert_eq!(setting("Restart").as_deref(), Some("on-failure"));
    assert_eq!(setting("RestartPreventExitStatus").as_deref(), Some("2"));
    let d = tmp("bad");
    let file = d.join("cmm-01.toml");
    std::fs::write(&file, "[instrument]\ntransport = \"serial\"\n").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_freeformd"))
        .args(["run", "--config"])
        .arg(&file)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("serial.path"), "{err}");
    std::fs::remove_dir_all(&d).unwrap();
}

fn mode(p: &Path) -> u32 {
    std::fs::metadata(p).unwrap().permissions().mode() & 0o777
}

#[test]
fn under_the_units_umask_results_are_group_readable_and_not_world_readable() {
    let umask = setting("UMask").expect("the unit sets UMask=");
    assert_eq!(umask, "0027");
    assert_eq!(setting("StateDirectoryMode").as_deref(), Some("0750"));
    assert_eq!(setting("User").as_deref(), Some("freeformd"));
    let d = tmp("umask");
    let demo =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/demo.toml"))
            .unwrap()
            .replace("../demo-output", &d.display().to_string());
    let file = d.join("demo.toml");
    std::fs::write(&file, demo).unwrap();
    // The umask as systemd sets it before exec.
    let o = Command::new("sh")
        .arg("-c")
        .arg(format!(
            "umask {umask} && exec \"$0\" run --config \"$1\" --scans 1"
        ))
        .arg(env!("CARGO_BIN_EXE_freeformd"))
        .arg(&file)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let grid = d.join("results/demo-cmm/1");
    let mut files = 0;
    for entry in std::fs::read_dir(&grid).unwrap() {
        let p = entry.unwrap().path();
        if p.is_file() {
            assert_eq!(mode(&p), 0o640, "{}", p.display());
            files += 1;
        }
    }
    assert!(
        files >= 4 && grid.join("result.json").is_file(),
        "{files} files"
    );
    for dir in [&grid, &d.join("results"), &d.join("state")] {
        assert_eq!(mode(dir), 0o750, "{}", dir.display());
    }
    std::fs::remove_dir_all(&d).unwrap();
}

//! Every fault flag of `cmm-sim serve` says what its number is (a
//! probability per line, message, point or request; a point count; seconds
//! or milliseconds), in `--help` and in the man page `generate-man` writes.

use std::process::Command;

fn help() -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_cmm-sim"))
        .args(["serve", "--help"])
        .output()
        .unwrap();
    assert!(o.status.success());
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The help text of `--flag` (its line and the continuation lines).
fn text_of(help: &str, flag: &str) -> String {
    let mut lines = help
        .lines()
        .skip_while(|l| !l.trim_start().starts_with(&format!("{flag} ")) && l.trim_start() != flag);
    let first = lines.next().unwrap_or_default().to_string();
    let rest: Vec<&str> = lines
        .take_while(|l| !l.trim_start().starts_with("--"))
        .collect();
    format!("{first} {}", rest.join(" "))
}

#[test]
fn each_fault_flag_states_its_unit() {
    let help = help();
    for flag in [
        "--garbage",
        "--bad-crc",
        "--truncated",
        "--overlong",
        "--drop",
        "--dup-same",
        "--dup-different",
        "--seq-gap",
        "--missing",
        "--exception",
    ] {
        let t = text_of(&help, flag);
        assert!(
            t.contains("probability per") && t.contains("(0 to 1)"),
            "{flag}: {t}"
        );
    }
    for (flag, unit) in [
        ("--stall", "seconds"),
        ("--slow", "milliseconds"),
        ("--hangup-at", "point K"),
        ("--reboot-at", "point K"),
        ("--idle-ms", "(ms)"),
        ("--rate", "Points per second"),
    ] {
        let t = text_of(&help, flag);
        assert!(t.contains(unit), "{flag}: {t}");
    }
    assert!(
        help.contains("Serial faults:") && help.contains("Modbus faults:"),
        "{help}"
    );
}

#[test]
fn the_man_pages_carry_the_same_texts() {
    let dir = std::env::temp_dir().join(format!("cmm-sim-man-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let o = Command::new(env!("CARGO_BIN_EXE_cmm-sim"))
        .arg("generate-man")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for page in ["cmm-sim.1", "cmm-sim-serve.1", "cmm-sim-generate.1"] {
        assert!(dir.join(page).is_file(), "{page} missing");
    }
    let serve = std::fs::read_to_string(dir.join("cmm-sim-serve.1")).unwrap();
    assert!(
        serve.contains("probability per line of a wrong checksum"),
        "{serve}"
    );
    assert!(
        !dir.join("cmm-sim-generate-man.1").exists(),
        "a hidden subcommand got a page"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

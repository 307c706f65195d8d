//! `check-config` checks the machine as well as the file: each environment
//! problem is one sentence located at its key (file:line), exit 1; a
//! valid file in a fitting environment ends with `ok: ...`, exit 0; and
//! `--no-environment` checks the file alone. Secret files are taken from
//! `$CREDENTIALS_DIRECTORY` as systemd sets it.

use std::path::{Path, PathBuf};
use std::process::Command;

struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Dir {
        let d =
            std::env::temp_dir().join(format!("freeformd-envcheck-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Dir(d)
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

struct Outcome {
    code: Option<i32>,
    out: String,
    err: String,
}

fn check(file: &Path, extra: &[&str], creds: Option<&Path>) -> Outcome {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_freeformd"));
    cmd.arg("check-config").arg(file).args(extra);
    cmd.env_remove("CREDENTIALS_DIRECTORY");
    if let Some(c) = creds {
        cmd.env("CREDENTIALS_DIRECTORY", c);
    }
    let o = cmd.output().unwrap();
    Outcome {
        code: o.status.code(),
        out: String::from_utf8_lossy(&o.stdout).into_owned(),
        err: String::from_utf8_lossy(&o.stderr).into_owned(),
    }
}

/// A configuration whose every path is inside `d` and works there.
fn good(d: &Path) -> String {
    format!(
        "[instrument]\nname = \"cmm-07\"\ntransport = \"simulated\"\n\n[output]\ndir = \"{0}/results\"\n\n[state]\ndir = \"{0}/state\"\n\n[plots]\nenabled = false\n",
        d.display()
    )
}

#[test]
fn a_fitting_environment_ends_with_the_ok_line_and_exit_0() {
    let d = Dir::new("good");
    let file = d.0.join("cmm.toml");
    std::fs::write(&file, good(&d.0)).unwrap();
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(0), "{}", o.err);
    assert_eq!(
        o.out.trim_end().lines().last(),
        Some("ok: cmm-07, simulated, no sinks"),
        "{}",
        o.out
    );
    assert!(
        !d.0.join("results").exists(),
        "check-config created a directory"
    );
}

#[test]
fn a_missing_serial_device_is_named_at_its_key_with_exit_1() {
    let d = Dir::new("device");
    let file = d.0.join("cmm.toml");
    let text = good(&d.0).replace(
        "transport = \"simulated\"\n",
        &format!(
            "transport = \"serial\"\npath = \"{}/ttyUSB7\"\n",
            d.0.display()
        ),
    );
    std::fs::write(&file, text).unwrap();
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(1), "{}", o.err);
    let want = format!(
        "{}:4:1: key instrument.path: the serial device",
        file.display()
    );
    assert!(
        o.err.contains(&want) && o.err.contains("does not exist"),
        "{}",
        o.err
    );
    assert!(!o.out.contains("ok:"), "{}", o.out);
    // The same file, for another machine: valid.
    let o = check(&file, &["--no-environment"], None);
    assert_eq!(o.code, Some(0), "{}", o.err);
    assert!(o.out.contains("ok: cmm-07, serial, no sinks"), "{}", o.out);
    // A regular file is no serial port.
    std::fs::write(d.0.join("ttyUSB7"), "").unwrap();
    let o = check(&file, &[], None);
    assert!(o.err.contains("is not a character device"), "{}", o.err);
}

#[test]
fn an_output_directory_that_cannot_be_created_is_named_at_its_key() {
    let d = Dir::new("output");
    let file = d.0.join("cmm.toml");
    // A plain file where a directory would have to be made: refused even
    // for root, who passes every permission check.
    std::fs::write(d.0.join("blocker"), "").unwrap();
    let text = good(&d.0).replace("/results\"", "/blocker/results\"");
    std::fs::write(&file, text).unwrap();
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(1), "{}", o.err);
    let want = format!("{}:6:1: key output.dir: ", file.display());
    assert!(
        o.err.contains(&want) && o.err.contains("is not a directory"),
        "{}",
        o.err
    );
}

#[test]
fn a_missing_watched_folder_and_an_archive_that_cannot_be_made_are_named_at_their_keys() {
    let d = Dir::new("folder");
    let file = d.0.join("cmm.toml");
    std::fs::write(d.0.join("blocker"), "").unwrap();
    let text = good(&d.0).replace("\"simulated\"", "\"folder\"")
        + &format!(
            "\n[folder]\npath = \"{0}/export\"\narchive = \"{0}/blocker/archive\"\n",
            d.0.display()
        );
    std::fs::write(&file, &text).unwrap();
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(1), "{}", o.err);
    let at = |line: usize, key: &str| format!("{}:{line}:1: key folder.{key}: ", file.display());
    assert!(
        o.err.contains(&at(15, "path")) && o.err.contains("does not exist (is the share mounted?)"),
        "{}",
        o.err
    );
    assert!(
        o.err.contains(&at(16, "archive")) && o.err.contains("is not a directory"),
        "{}",
        o.err
    );
    // Once the folder is there and the archive can be made, all is well.
    std::fs::create_dir(d.0.join("export")).unwrap();
    std::fs::write(&file, text.replace("/blocker/archive", "/archive")).unwrap();
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(0), "{}", o.err);
    assert!(o.out.contains("ok: cmm-07, folder"), "{}", o.out);
}

#[test]
fn a_missing_font_is_named_with_the_package_that_has_it() {
    let d = Dir::new("font");
    let file = d.0.join("cmm.toml");
    let text = good(&d.0).replace(
        "enabled = false\n",
        "enabled = true\nfont = \"fonts/Missing.ttf\"\n",
    );
    std::fs::write(&file, text).unwrap();
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(1), "{}", o.err);
    let want = format!(
        "{}:13:1: key plots.font: the plot font {}",
        file.display(),
        d.0.join("fonts/Missing.ttf").display()
    );
    assert!(
        o.err.contains(&want) && o.err.contains("fonts-dejavu-core"),
        "{}",
        o.err
    );
}

fn with_mqtt(d: &Path, password_file: &str) -> String {
    format!(
        "{}\n[mqtt]\nusername = \"cmm\"\npassword_file = \"{password_file}\"\n",
        good(d)
    )
}

#[test]
fn a_missing_password_file_is_named_at_its_key() {
    let d = Dir::new("password");
    let file = d.0.join("cmm.toml");
    std::fs::write(&file, with_mqtt(&d.0, "secrets/mqtt.pass")).unwrap();
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(1), "{}", o.err);
    let want = format!(
        "{}:16:1: key mqtt.password_file: {} does not exist",
        file.display(),
        d.0.join("secrets/mqtt.pass").display()
    );
    assert!(o.err.contains(&want), "{}", o.err);
    std::fs::create_dir_all(d.0.join("secrets")).unwrap();
    std::fs::write(d.0.join("secrets/mqtt.pass"), "hunter2\n").unwrap();
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(0), "{}", o.err);
    assert!(
        o.out.contains("ok: cmm-07, simulated, sinks mqtt"),
        "{}",
        o.out
    );
}

#[test]
fn a_relative_password_file_is_a_systemd_credential_when_the_unit_has_credentials() {
    let d = Dir::new("credentials");
    let creds = d.0.join("run-credentials");
    std::fs::create_dir_all(&creds).unwrap();
    let file = d.0.join("cmm.toml");
    std::fs::write(&file, with_mqtt(&d.0, "mqtt.pass")).unwrap();
    // Beside the config file, but not among the credentials: not found.
    std::fs::write(d.0.join("mqtt.pass"), "wrong\n").unwrap();
    let o = check(&file, &[], Some(&creds));
    assert_eq!(o.code, Some(1), "{}", o.err);
    assert!(
        o.err.contains(&format!(
            "{} does not exist",
            creds.join("mqtt.pass").display()
        )) && o.err.contains("LoadCredential="),
        "{}",
        o.err
    );
    std::fs::write(creds.join("mqtt.pass"), "hunter2\n").unwrap();
    let o = check(&file, &[], Some(&creds));
    assert_eq!(o.code, Some(0), "{}", o.err);
    let shown = format!("password_file = \"{}\"", creds.join("mqtt.pass").display());
    assert!(o.out.contains(&shown), "{}", o.out);
    // The hard-coded path of another instance's unit reads this one's.
    let other = "/run/credentials/freeformd@cmm-01.service/mqtt.pass";
    std::fs::write(&file, with_mqtt(&d.0, other)).unwrap();
    let o = check(&file, &[], Some(&creds));
    assert_eq!(o.code, Some(0), "{}", o.err);
    assert!(o.out.contains(&shown), "{}", o.out);
}

#[test]
fn a_plc_listen_address_in_use_is_named_at_its_key() {
    let d = Dir::new("listen");
    let held = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = held.local_addr().unwrap();
    let file = d.0.join("cmm.toml");
    std::fs::write(
        &file,
        format!("{}\n[plc]\nlisten = \"{addr}\"\n", good(&d.0)),
    )
    .unwrap();
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(1), "{}", o.err);
    let want = format!(
        "{}:15:1: key plc.listen: {addr} is already in use",
        file.display()
    );
    assert!(o.err.contains(&want), "{}", o.err);
    drop(held);
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(0), "{}", o.err);
}

#[test]
fn default_directories_are_under_the_units_state_directory() {
    let d = Dir::new("statedir");
    let file = d.0.join("cmm.toml");
    std::fs::write(
        &file,
        "[instrument]\ntransport = \"simulated\"\n[plots]\nenabled = false\n",
    )
    .unwrap();
    let unit_dir = d.0.join("var-lib-freeformd-cmm-01");
    let o = Command::new(env!("CARGO_BIN_EXE_freeformd"))
        .arg("check-config")
        .arg(&file)
        .env("STATE_DIRECTORY", &unit_dir)
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    for leaf in ["state", "results"] {
        let want = format!("dir = \"{}\"", unit_dir.join(leaf).display());
        assert!(out.contains(&want), "{want} not in {out}");
    }
}

#[test]
fn a_missing_plan_file_is_named_at_its_key_and_a_damaged_one_at_its_line() {
    let d = Dir::new("plan");
    let file = d.0.join("cmm.toml");
    let text = good(&d.0).replace(
        "transport = \"simulated\"\n",
        "transport = \"ipp\"\naddress = \"127.0.0.1:1294\"\n",
    ) + "\n[ipp]\nplan = \"nominal.csv\"\n";
    std::fs::write(&file, &text).unwrap();
    let line = text.lines().position(|l| l.starts_with("plan =")).unwrap() + 1;
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(2), "{}", o.err);
    let want = format!(
        "{}:{line}:1: key ipp.plan: the plan {}/nominal.csv cannot be read",
        file.display(),
        d.0.display()
    );
    assert!(o.err.contains(&want), "{}", o.err);
    // Readable but without the normal columns: its own file and line.
    std::fs::write(d.0.join("nominal.csv"), "i,j,x,y,z\n0,0,1,2,3\n").unwrap();
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(2), "{}", o.err);
    assert!(o.err.contains("nominal.csv:1:"), "{}", o.err);
}

/// `good(d)` on `transport`, with `tables` after it (from line 14).
fn on(d: &Path, transport: &str, tables: &str) -> String {
    good(d).replace("\"simulated\"", &format!("\"{transport}\"")) + "\n" + tables
}

#[test]
fn a_transport_table_is_read_without_warnings_and_its_device_named_at_its_own_key() {
    let d = Dir::new("serial-table");
    let file = d.0.join("cmm.toml");
    let tables = format!(
        "[serial]\npath = \"{}/ttyUSB7\"\nbaud = 9600\nack = \"cumulative\"\n",
        d.0.display()
    );
    std::fs::write(&file, on(&d.0, "serial", &tables)).unwrap();
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(1), "{}", o.err);
    let want = format!(
        "{}:15:1: key serial.path: the serial device",
        file.display()
    );
    assert!(o.err.contains(&want), "{}", o.err);
    assert!(!o.err.contains("warning"), "{}", o.err);
    let o = check(&file, &["--no-environment"], None);
    assert_eq!(o.code, Some(0), "{}", o.err);
    assert_eq!(o.err, "", "a table gives no warning");
    assert!(
        o.out.contains("[serial]\n") && o.out.contains("baud = 9600"),
        "{}",
        o.out
    );
    assert!(o.out.contains("ok: cmm-07, serial, no sinks"), "{}", o.out);
}

#[test]
fn flat_transport_keys_are_still_read_with_a_located_deprecation_warning_each() {
    let d = Dir::new("flat");
    let file = d.0.join("cmm.toml");
    let text = good(&d.0).replace(
        "transport = \"simulated\"\n",
        "transport = \"tcp\"\naddress = \"127.0.0.1:4001\"\ntimeout_ms = 6000\nbaud = 9600\n",
    );
    std::fs::write(&file, text).unwrap();
    let o = check(&file, &["--no-environment"], None);
    assert_eq!(o.code, Some(0), "{}", o.err);
    let at = |line: usize, key: &str| {
        format!(
            "freeformd: warning: {}:{line}:1: key instrument.{key}: ",
            file.display()
        )
    };
    for (line, key, says) in [
        (
            4,
            "address",
            "is deprecated in [instrument]: write it in [tcp]",
        ),
        (
            5,
            "timeout_ms",
            "is deprecated in [instrument]: write it in [tcp]",
        ),
        (6, "baud", "is not used by transport \"tcp\""),
    ] {
        let want = format!("{}{says}", at(line, key));
        assert!(o.err.contains(&want), "{want} not in {}", o.err);
    }
    // The old shape's echo is what it always was.
    assert!(o.out.contains("address = \"127.0.0.1:4001\""), "{}", o.out);
    assert!(o.out.contains("ok: cmm-07, tcp, no sinks"), "{}", o.out);
}

#[test]
fn a_transport_key_given_flat_and_in_its_table_is_an_error_at_the_table_key() {
    let d = Dir::new("twice");
    let file = d.0.join("cmm.toml");
    let text = on(
        &d.0,
        "modbus-tcp",
        "[modbus]\naddress = \"127.0.0.1:502\"\nunit_id = 3\n",
    )
    .replace(
        "transport = \"modbus-tcp\"\n",
        "transport = \"modbus-tcp\"\nunit_id = 4\n",
    );
    std::fs::write(&file, text).unwrap();
    let o = check(&file, &["--no-environment"], None);
    assert_eq!(o.code, Some(2), "{}", o.err);
    let want = format!(
        "{}:17:1: key modbus.unit_id: is given twice, here and as instrument.unit_id",
        file.display()
    );
    assert!(o.err.contains(&want), "{}", o.err);
}

#[test]
fn a_wrong_key_in_a_transport_table_is_named_at_its_line() {
    let d = Dir::new("wrong-key");
    let file = d.0.join("cmm.toml");
    for (transport, tables, line, key) in [
        (
            "tcp",
            "[tcp]\nadress = \"127.0.0.1:4001\"\n",
            15,
            "tcp.adress",
        ),
        (
            "tcp",
            "[tcp]\naddress = \"127.0.0.1:4001\"\ntimeout_ms = 0\n",
            16,
            "tcp.timeout_ms",
        ),
        (
            "tcp-listen",
            "[tcp]\naddress = \"127.0.0.1:4001\"\nlisten = \"0.0.0.0:4001\"\n",
            15,
            "tcp.address",
        ),
        (
            "modbus-tcp",
            "[modbus]\naddress = \"plc:502\"\nstop_bits = 2\n",
            16,
            "modbus.stop_bits",
        ),
        (
            "serial",
            "[serial]\npath = \"/dev/null\"\nprotocol = \"xyz\"\n[xyz]\nformat = \"X{x}{y}Z{z}\"\n",
            18,
            "xyz.format",
        ),
        ("serial", "[serial]\nbaud = 9600\n", 14, "serial.path"),
    ] {
        std::fs::write(&file, on(&d.0, transport, tables)).unwrap();
        let o = check(&file, &["--no-environment"], None);
        assert_eq!(o.code, Some(2), "{tables}: {}", o.err);
        let want = format!("{}:{line}:", file.display());
        assert!(
            o.err.contains(&want) && o.err.contains(&format!("key {key}: ")),
            "{tables}: {want} key {key} not in {}",
            o.err
        );
    }
}

#[test]
fn a_transport_table_the_transport_does_not_read_is_warned_at_its_header() {
    let d = Dir::new("unused-table");
    let file = d.0.join("cmm.toml");
    let text = on(&d.0, "simulated", "[modbus]\naddress = \"plc:502\"\n");
    std::fs::write(&file, text).unwrap();
    let o = check(&file, &["--no-environment"], None);
    assert_eq!(o.code, Some(0), "{}", o.err);
    let want = format!(
        "freeformd: warning: {}:14:1: key modbus: is not used by transport \"simulated\"",
        file.display()
    );
    assert!(o.err.contains(&want), "{}", o.err);
}

#[test]
fn secrets_and_folders_are_checked_as_run_uses_them() {
    let d = Dir::new("secrets");
    let file = d.0.join("cmm.toml");
    // An empty token file: the web server would refuse to start.
    std::fs::write(d.0.join("http.token"), "\n  \n").unwrap();
    let text = format!(
        "{}\n[http]\nlisten = \"127.0.0.1:0\"\ntoken_file = \"{}/http.token\"\n",
        good(&d.0),
        d.0.display()
    );
    std::fs::write(&file, &text).unwrap();
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(1), "{}", o.err);
    assert!(
        o.err.contains(":16:1: key http.token_file:") && o.err.contains("is empty"),
        "{}",
        o.err
    );
    // A token with white space at its end: no client can send it.
    let text = format!(
        "{}\n[http]\nlisten = \"127.0.0.1:0\"\ntoken = \"s3cret \"\n",
        good(&d.0)
    );
    std::fs::write(&file, &text).unwrap();
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(2), "{}", o.err);
    assert!(
        o.err.contains(":16:1: key http.token:") && o.err.contains("white space"),
        "{}",
        o.err
    );
    // The aqdef sink's import folder missing: the sink would wait forever.
    let text = format!(
        "{}\n[aqdef]\ndir = \"{}/qdas\"\n",
        good(&d.0),
        d.0.display()
    );
    std::fs::write(&file, &text).unwrap();
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(1), "{}", o.err);
    assert!(
        o.err.contains(":15:1: key aqdef.dir:") && o.err.contains("does not exist"),
        "{}",
        o.err
    );
    // MQTT port 0.
    let text = format!("{}\n[mqtt]\nhost = \"localhost\"\nport = 0\n", good(&d.0));
    std::fs::write(&file, &text).unwrap();
    let o = check(&file, &[], None);
    assert_eq!(o.code, Some(2), "{}", o.err);
    assert!(o.err.contains(":16:1: key mqtt.port:"), "{}", o.err);
}

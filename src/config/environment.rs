//! `check-config`'s environment checks: what a valid configuration still
//! needs from the machine it runs on (the serial device, writable
//! directories, the plot font, secret files, a free listen address).
//!
//! Each finding is a `ConfigError` located at its key, so the operator
//! reads the same `file:line: key table.key: sentence` as for a syntax
//! error. The checks are done as the user running `check-config`: run it
//! as the service user (`sudo -u freeformd`) to check what the daemon will
//! find. They touch nothing the daemon owns: a directory is probed with a
//! file of its own, removed at once; a device is opened without blocking
//! and closed.

use super::error::{read_config_text, Locator};
use super::{DaemonConfig, Transport};
use std::fs::OpenOptions;
use std::io::{ErrorKind, Read};
use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

/// One finding: (table, key, sentence).
type Finding = (&'static str, &'static str, String);

/// Every environment problem of `d`, loaded from `origin`, located in
/// that file.
pub fn environment_problems(d: &DaemonConfig, origin: &Path) -> Vec<super::ConfigError> {
    let text = read_config_text(origin).unwrap_or_default();
    let at = Locator {
        text: &text,
        origin,
    };
    findings(d)
        .into_iter()
        .map(|(table, key, message)| at.error(table, key, message))
        .collect()
}

fn findings(d: &DaemonConfig) -> Vec<Finding> {
    let cfg = &d.config;
    let mut out = transport_findings(d);
    out.extend(writable_problem(&cfg.state.dir).map(|m| ("state", "dir", m)));
    out.extend(writable_problem(&cfg.output.dir).map(|m| ("output", "dir", m)));
    if cfg.plots.enabled {
        out.extend(font_problem(&cfg.plots.font).map(|m| ("plots", "font", m)));
    }
    if let Some(m) = &cfg.mqtt {
        if let Some(p) = &m.password_file {
            out.extend(secret_problem(p, false).map(|e| ("mqtt", "password_file", e)));
        }
        for (key, p) in [
            ("ca_file", &m.ca_file),
            ("client_cert", &m.client_cert),
            ("client_key", &m.client_key),
        ] {
            if let Some(p) = p {
                out.extend(secret_problem(p, true).map(|e| ("mqtt", key, e)));
            }
        }
    }
    if let Some(plc) = &cfg.plc {
        out.extend(listen_problem(&plc.listen).map(|m| ("plc", "listen", m)));
    }
    if let Some(dir) = cfg
        .aqdef
        .as_ref()
        .and_then(|a| a.sink.as_ref())
        .map(|s| &s.dir)
    {
        out.extend(import_folder_problem(dir).map(|m| ("aqdef", "dir", m)));
    }
    if let Some(h) = &cfg.http {
        if h.token_file.is_some() {
            // As the web server reads it at start: the first line, trimmed.
            out.extend(h.read_token().err().map(|m| ("http", "token_file", m)));
        }
    }
    out
}

/// The aqdef sink's import folder exists and takes a new file. The sink
/// waits for a missing one (a share mounted after boot) and never creates
/// it, so check-config says so, as for the watched folder.
fn import_folder_problem(dir: &Path) -> Option<String> {
    if !dir.exists() {
        return Some(format!(
            "the import folder {} does not exist (is the share mounted?); the sink would wait for it",
            dir.display()
        ));
    }
    if !dir.is_dir() {
        return Some(format!(
            "the import folder {} is not a directory",
            dir.display()
        ));
    }
    writable_problem(dir)
}

/// What the transport needs from this machine: its serial device (named
/// at the key it was written as), or its watched folder.
fn transport_findings(d: &DaemonConfig) -> Vec<Finding> {
    let mut out = Vec::new();
    match &d.transport {
        Transport::Serial { path, .. } | Transport::ModbusRtu { path, .. } => {
            let table = d.origins.table_of("path").unwrap_or("instrument");
            out.extend(device_problem(path).map(|m| (table, "path", m)));
        }
        Transport::Folder(f) => {
            out.extend(watched_folder_problem(&f.path).map(|m| ("folder", "path", m)));
            out.extend(writable_problem(&f.archive_dir()).map(|m| ("folder", "archive", m)));
            out.extend(writable_problem(&f.rejected_dir()).map(|m| ("folder", "rejected", m)));
        }
        // A TCP peer may be down while the daemon waits for it, and a
        // listen address is the source's to bind: nothing to check here.
        Transport::Tcp { .. }
        | Transport::TcpListen { .. }
        | Transport::ModbusTcp { .. }
        | Transport::Simulated
        | Transport::Ipp { .. } => {}
    }
    out
}

/// The serial device exists, is a character device and opens for reading
/// and writing (busy counts as present: the running daemon holds it).
fn device_problem(path: &Path) -> Option<String> {
    let shown = path.display();
    let meta = match std::fs::metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == ErrorKind::NotFound => {
            return Some(format!(
                "the serial device {shown} does not exist (is the adapter plugged in?)"
            ))
        }
        Err(e) => return Some(format!("the serial device {shown} cannot be read: {e}")),
    };
    if !meta.file_type().is_char_device() {
        return Some(format!("{shown} is not a character device (a serial port)"));
    }
    let opened = OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags((rustix::fs::OFlags::NOCTTY | rustix::fs::OFlags::NONBLOCK).bits() as i32)
        .open(path);
    match opened {
        Ok(_) => None,
        Err(e) if e.raw_os_error() == Some(rustix::io::Errno::BUSY.raw_os_error()) => None,
        Err(e) if e.kind() == ErrorKind::PermissionDenied => Some(format!(
            "the serial device {shown} cannot be opened by this user ({e}): the service user needs the group owning it (dialout)"
        )),
        Err(e) => Some(format!("the serial device {shown} cannot be opened: {e}")),
    }
}

/// The watched export folder exists, is a directory and can be listed.
/// The daemon itself waits for a missing one (a share mounted after it
/// starts); check-config says so, because on the machine being set up a
/// missing folder is most often an unmounted share or a typing error.
fn watched_folder_problem(dir: &Path) -> Option<String> {
    let shown = dir.display();
    match std::fs::read_dir(dir) {
        Ok(_) => None,
        Err(e) if e.kind() == ErrorKind::NotFound => Some(format!(
            "the watched folder {shown} does not exist (is the share mounted?); the daemon would wait for it"
        )),
        Err(_) if !dir.is_dir() => Some(format!("the watched folder {shown} is not a directory")),
        Err(e) => Some(format!(
            "the watched folder {shown} cannot be listed by this user: {e}"
        )),
    }
}

/// A directory the daemon creates if missing: the nearest existing one of
/// it and its ancestors must take a new file.
fn writable_problem(dir: &Path) -> Option<String> {
    let existing = dir.ancestors().find(|a| a.exists())?;
    if !existing.is_dir() {
        return Some(format!(
            "{} cannot be created: {} is not a directory",
            dir.display(),
            existing.display()
        ));
    }
    let probe = probe_name(existing);
    let made = OpenOptions::new().write(true).create_new(true).open(&probe);
    match made {
        Ok(_) => {
            let _ = std::fs::remove_file(&probe);
            None
        }
        Err(e) if existing == dir => Some(format!(
            "{} cannot be written by this user: {e}",
            dir.display()
        )),
        Err(e) => Some(format!(
            "{} cannot be created: {} cannot be written by this user: {e}",
            dir.display(),
            existing.display()
        )),
    }
}

fn probe_name(dir: &Path) -> PathBuf {
    dir.join(format!(".freeformd-check-config.{}", std::process::id()))
}

/// The plot font is a readable TrueType or OpenType file.
fn font_problem(path: &Path) -> Option<String> {
    let mut head = [0u8; 4];
    let read = std::fs::File::open(path).and_then(|mut f| f.read_exact(&mut head));
    match read {
        Err(e) if e.kind() == ErrorKind::NotFound => Some(format!(
            "the plot font {} does not exist (Debian: apt-get install fonts-dejavu-core), or set [plots] enabled = false",
            path.display()
        )),
        Err(e) => Some(format!("the plot font {} cannot be read: {e}", path.display())),
        Ok(()) if is_font_magic(head) => None,
        Ok(()) => Some(format!(
            "{} is not a TrueType or OpenType font",
            path.display()
        )),
    }
}

fn is_font_magic(head: [u8; 4]) -> bool {
    matches!(&head, [0, 1, 0, 0] | b"true" | b"OTTO" | b"ttcf")
}

/// A secret file is readable and not empty; a PEM file holds a PEM block.
fn secret_problem(path: &Path, pem: bool) -> Option<String> {
    let shown = path.display();
    let text = match std::fs::read(path) {
        Ok(t) => t,
        Err(e) if e.kind() == ErrorKind::NotFound => {
            let hint = if super::credentials::directory().is_some() {
                " (not among this unit's credentials: LoadCredential=)"
            } else {
                ""
            };
            return Some(format!("{shown} does not exist{hint}"));
        }
        Err(e) => return Some(format!("{shown} cannot be read by this user: {e}")),
    };
    if text.iter().all(u8::is_ascii_whitespace) {
        return Some(format!("{shown} is empty"));
    }
    let has_block = text.windows(11).any(|w| w == b"-----BEGIN ");
    (pem && !has_block).then(|| format!("{shown} holds no PEM block (-----BEGIN ...)"))
}

/// The PLC listen address can be bound now.
fn listen_problem(listen: &str) -> Option<String> {
    match std::net::TcpListener::bind(listen) {
        Ok(_) => None,
        Err(e) if e.kind() == ErrorKind::AddrInUse => Some(format!(
            "{listen} is already in use (another program, or this instance running)"
        )),
        Err(e) => Some(format!("{listen} cannot be listened on: {e}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("freeformd-env-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_directory_to_be_created_is_probed_at_its_nearest_existing_parent() {
        let d = tmp("dirs");
        assert_eq!(writable_problem(&d.join("a/b/c")), None);
        assert!(!d.join("a").exists(), "the check created a directory");
        std::fs::write(d.join("file"), "x").unwrap();
        let m = writable_problem(&d.join("file/results")).unwrap();
        assert!(m.contains("is not a directory"), "{m}");
        assert_eq!(
            std::fs::read_dir(&d).unwrap().count(),
            1,
            "probe left behind"
        );
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_font_is_recognised_by_its_first_four_bytes() {
        let d = tmp("font");
        let f = d.join("f.ttf");
        std::fs::write(&f, b"<html>not a font</html>").unwrap();
        assert!(font_problem(&f).unwrap().contains("not a TrueType"));
        std::fs::write(&f, [0u8, 1, 0, 0, 0, 9]).unwrap();
        assert_eq!(font_problem(&f), None);
        assert!(font_problem(&d.join("none.ttf"))
            .unwrap()
            .contains("does not exist"));
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_secret_must_be_readable_and_not_empty_and_a_pem_file_hold_a_block() {
        let d = tmp("secret");
        let f = d.join("s");
        std::fs::write(&f, "\n").unwrap();
        assert!(secret_problem(&f, false).unwrap().contains("is empty"));
        std::fs::write(&f, "hunter2\n").unwrap();
        assert_eq!(secret_problem(&f, false), None);
        assert!(secret_problem(&f, true).unwrap().contains("no PEM block"));
        std::fs::write(&f, "-----BEGIN CERTIFICATE-----\nAA==\n").unwrap();
        assert_eq!(secret_problem(&f, true), None);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_listen_address_in_use_is_named() {
        let held = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = held.local_addr().unwrap().to_string();
        assert!(listen_problem(&addr).unwrap().contains("already in use"));
        drop(held);
    }

    #[test]
    fn a_regular_file_is_not_a_serial_device_and_a_missing_one_is_named() {
        let d = tmp("dev");
        std::fs::write(d.join("ttyUSB9"), "").unwrap();
        let m = device_problem(&d.join("ttyUSB9")).unwrap();
        assert!(m.contains("not a character device"), "{m}");
        let m = device_problem(&d.join("ttyUSB8")).unwrap();
        assert!(m.contains("does not exist"), "{m}");
        // /dev/null is a character device anyone may open.
        assert_eq!(device_problem(Path::new("/dev/null")), None);
        std::fs::remove_dir_all(&d).unwrap();
    }
}

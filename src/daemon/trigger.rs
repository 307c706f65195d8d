//! `freeformd trigger`: a measurement trigger delivered to the running
//! daemon of a configuration through a Unix socket in its state directory
//! (`<state>/trigger.sock`), which exists whenever the daemon runs, with or
//! without `[http]`, and is reachable only by who may write the state
//! directory.
//!
//! One request line, one answer line: `TRIGGER` or `TRIGGER <serial>`;
//! `ACCEPTED <sentence>`, `BUSY <sentence>` or `REFUSED <sentence>`. The
//! serial is checked by both ends (a client built from other code is held
//! to the same rule).

use crate::protocol::part::{PartId, PartSource, Serial};
use crate::runtime::{Shared, TriggerRefusal};
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

/// The socket's name in the state directory.
pub const SOCKET: &str = "trigger.sock";

/// Longest request line.
const MAX_REQUEST: u64 = 128;

/// Where the daemon of `state_dir` listens.
pub fn socket_path(state_dir: &Path) -> PathBuf {
    state_dir.join(SOCKET)
}

/// How a trigger request ended, for the command's exit status.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Answer {
    /// Exit 0.
    Accepted(String),
    /// No daemon runs for the configuration: exit 3.
    NotRunning(String),
    /// Busy, not triggered this way, or a bad serial: exit 1.
    Refused(String),
}

/// Binds the socket (a stale one from a killed daemon is replaced: the
/// instance lock is held) and serves it on its own thread until shutdown.
pub fn start(state_dir: &Path, shared: Arc<Shared>) -> std::io::Result<()> {
    let path = socket_path(state_dir);
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path)?;
    listener.set_nonblocking(true)?;
    let span = tracing::Span::current();
    std::thread::Builder::new()
        .name("trigger".into())
        .spawn(move || {
            let _in = span.enter();
            while !shared.shutdown.load(Ordering::SeqCst) {
                match listener.accept() {
                    Ok((conn, _)) => serve(conn, &shared),
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                        std::thread::sleep(Duration::from_millis(50))
                    }
                    Err(e) => {
                        tracing::warn!(error = %e, "the trigger socket cannot accept");
                        std::thread::sleep(Duration::from_millis(500));
                    }
                }
            }
            let _ = std::fs::remove_file(&path);
        })?;
    Ok(())
}

/// One request: read the line, offer the trigger, answer.
fn serve(conn: UnixStream, shared: &Shared) {
    let _ = conn.set_nonblocking(false);
    let _ = conn.set_read_timeout(Some(Duration::from_secs(2)));
    let _ = conn.set_write_timeout(Some(Duration::from_secs(2)));
    let mut line = String::new();
    let read = BufReader::new((&conn).take(MAX_REQUEST)).read_line(&mut line);
    let answer = match read {
        Ok(_) if line.ends_with('\n') => answer(line.trim_end_matches(['\r', '\n']), shared),
        _ => "REFUSED the request is not one line of at most 128 bytes".to_string(),
    };
    let _ = (&conn).write_all(format!("{answer}\n").as_bytes());
}

fn answer(line: &str, shared: &Shared) -> String {
    let serial = match line.strip_prefix("TRIGGER") {
        Some("") => None,
        Some(rest) if rest.starts_with(' ') => {
            match Serial::parse(&rest[1..], "freeformd trigger --part") {
                Ok(s) => Some(s),
                Err(e) => {
                    tracing::warn!(error = %crate::util::text::escaped(&e), "trigger refused");
                    return format!("REFUSED {e}");
                }
            }
        }
        _ => return "REFUSED the request is not TRIGGER [SERIAL]".into(),
    };
    let part = PartId::new(serial, PartSource::Command);
    let shown = part.serial_str().unwrap_or("no serial").to_string();
    match shared.triggers.offer(part) {
        Ok(()) => format!("ACCEPTED the daemon measures part {shown}"),
        Err(TriggerRefusal::Busy(m)) => {
            tracing::warn!(reason = %m, "trigger refused");
            format!("BUSY {m}")
        }
        Err(TriggerRefusal::NotAccepted(m)) => format!("REFUSED {m}"),
    }
}

/// Sends a trigger to the daemon of `state_dir` (`freeformd trigger`).
pub fn send(state_dir: &Path, serial: Option<&str>) -> Answer {
    let path = socket_path(state_dir);
    if let Some(s) = serial {
        if let Err(e) = Serial::parse(s, "--part") {
            return Answer::Refused(e);
        }
    }
    let mut conn = match UnixStream::connect(&path) {
        Ok(c) => c,
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::NotFound | std::io::ErrorKind::ConnectionRefused
            ) =>
        {
            return Answer::NotRunning(format!(
                "no daemon runs for this configuration (nothing listens on {})",
                path.display()
            ))
        }
        Err(e) => {
            return Answer::Refused(format!(
                "cannot reach the daemon at {}: {e}",
                path.display()
            ))
        }
    };
    let _ = conn.set_read_timeout(Some(Duration::from_secs(5)));
    let request = match serial {
        Some(s) => format!("TRIGGER {s}\n"),
        None => "TRIGGER\n".into(),
    };
    if let Err(e) = conn.write_all(request.as_bytes()) {
        return Answer::Refused(format!("cannot send the trigger: {e}"));
    }
    let mut reply = String::new();
    if let Err(e) = BufReader::new(conn.take(1024)).read_line(&mut reply) {
        return Answer::Refused(format!("the daemon did not answer: {e}"));
    }
    let reply = reply.trim_end();
    match reply.split_once(' ') {
        Some(("ACCEPTED", m)) => Answer::Accepted(m.to_string()),
        Some(("BUSY" | "REFUSED", m)) => Answer::Refused(m.to_string()),
        _ => Answer::Refused(format!("the daemon answered {reply:?}")),
    }
}

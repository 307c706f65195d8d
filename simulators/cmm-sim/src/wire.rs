//! What the simulated serial device writes its lines to: a pty pair (the
//! serial line itself) or TCP, as a serial device server puts that line on
//! the network, either listening for the host (`tcp`) or connecting to a
//! host that listens (`tcp-listen`).
//!
//! A TCP connection that the host closes, or that fails, is replaced by the
//! next one (accepted or connected); what was written meanwhile is lost, as
//! on a device server whose network side went away, and recovered from the
//! device's resend ring when the host asks (`$NAK`). A half-open connection
//! (the peer vanished without FIN) is [`Wire::go_silent`]: nothing is sent
//! or acted on any more until the host gives the connection up.

use freeformd::sim::pty::{open_pair, port_path};
use serialport::TTYPort;
use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// The TCP side of the device.
pub enum TcpRole {
    /// Listen here for the host (port 0 picks a free one).
    Listen(SocketAddr),
    /// Connect to a host listening here; retried until it answers.
    Connect(String),
}

pub(crate) enum Side {
    Listen(TcpListener),
    Connect(String),
}

/// The device's line.
pub(crate) enum Wire {
    Pty {
        master: TTYPort,
        /// Held open so the pty survives the host closing and reopening it.
        slave: Option<TTYPort>,
    },
    Tcp {
        side: Side,
        conn: Option<TcpStream>,
        /// Set by the reader when the host closed the connection.
        closed: Arc<AtomicBool>,
        /// Half-open: writes vanish, the host's lines are not acted on.
        silent: bool,
    },
}

/// What reads the host's lines, and the flag it sets when the TCP
/// connection ends (`None` on a pty).
pub(crate) type HostReader = (Box<dyn Read + Send>, Option<Arc<AtomicBool>>);

/// How long a write may wait for room before the device serves the host.
const WRITE_WAIT: Duration = Duration::from_millis(50);

impl Wire {
    /// A pty pair, with `link` (if given) pointing at the slave.
    pub fn pty(link: Option<&Path>) -> io::Result<(Wire, PathBuf)> {
        let (master, slave) = open_pair(link)?;
        let path = port_path(&slave, link);
        let wire = Wire::Pty {
            master,
            slave: Some(slave),
        };
        Ok((wire, path))
    }

    /// A TCP wire; the listening address is bound now (and returned).
    pub fn tcp(role: TcpRole) -> io::Result<(Wire, Option<SocketAddr>)> {
        let (side, addr) = match role {
            TcpRole::Listen(a) => {
                let l = TcpListener::bind(a)?;
                l.set_nonblocking(true)?;
                let addr = l.local_addr()?;
                (Side::Listen(l), Some(addr))
            }
            TcpRole::Connect(a) => (Side::Connect(a), None),
        };
        let wire = Wire::Tcp {
            side,
            conn: None,
            closed: Arc::new(AtomicBool::new(false)),
            silent: false,
        };
        Ok((wire, addr))
    }

    /// Writes what fits; on TCP a lost connection swallows the bytes (the
    /// host will ask for them again).
    pub fn write(&mut self, bytes: &[u8]) -> io::Result<usize> {
        match self {
            Wire::Pty { master, .. } => master.write(bytes),
            Wire::Tcp { conn: None, .. } | Wire::Tcp { silent: true, .. } => Ok(bytes.len()),
            Wire::Tcp { conn: Some(c), .. } => match c.write(bytes) {
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                    Err(io::Error::from(io::ErrorKind::TimedOut))
                }
                Err(e) if e.kind() == io::ErrorKind::TimedOut => Err(e),
                Err(e) => {
                    tracing::info!(error = %e, "connection to the host lost");
                    self.drop_connection();
                    Ok(bytes.len())
                }
                ok => ok,
            },
        }
    }

    /// The peer vanishes without closing: nothing more goes out on this
    /// connection.
    pub fn go_silent(&mut self) {
        if let Wire::Tcp { silent, .. } = self {
            *silent = true;
        }
    }

    /// Whether a TCP connection must be (re)made before the next write.
    pub fn needs_connection(&self) -> bool {
        match self {
            Wire::Pty { .. } => false,
            Wire::Tcp { conn, closed, .. } => conn.is_none() || closed.load(Ordering::SeqCst),
        }
    }

    /// Closes the TCP connection (a FIN for the host).
    pub fn drop_connection(&mut self) {
        if let Wire::Tcp { conn, .. } = self {
            if let Some(c) = conn.take() {
                let _ = c.shutdown(std::net::Shutdown::Both);
            }
        }
    }

    /// Waits for the next TCP connection (accepted, or connected with
    /// retries) until `stop`.
    pub fn connect(&mut self, stop: &AtomicBool) -> io::Result<()> {
        let Wire::Tcp {
            side,
            conn,
            closed,
            silent,
        } = self
        else {
            return Ok(());
        };
        let c = loop {
            if stop.load(Ordering::SeqCst) {
                return Err(io::Error::new(io::ErrorKind::Interrupted, "stopped"));
            }
            let attempt = match side {
                Side::Listen(l) => l.accept().map(|(c, _)| c),
                Side::Connect(a) => TcpStream::connect(a.as_str()),
            };
            match attempt {
                Ok(c) => break c,
                Err(_) => std::thread::sleep(Duration::from_millis(20)),
            }
        };
        c.set_nonblocking(false)?;
        c.set_write_timeout(Some(WRITE_WAIT))?;
        c.set_nodelay(true)?;
        tracing::info!(peer = ?c.peer_addr().ok(), "host connected");
        *conn = Some(c);
        closed.store(false, Ordering::SeqCst);
        *silent = false;
        Ok(())
    }

    /// A reader of the host's lines and the flag it sets when they end
    /// (TCP only: a pty stays open across the host's reopenings).
    pub fn reader(&self) -> io::Result<HostReader> {
        match self {
            Wire::Pty { master, .. } => {
                let r = master.try_clone_native().map_err(io::Error::other)?;
                Ok((Box::new(r), None))
            }
            Wire::Tcp { conn, closed, .. } => {
                let c = conn
                    .as_ref()
                    .ok_or_else(|| io::Error::from(io::ErrorKind::NotConnected))?
                    .try_clone()?;
                c.set_read_timeout(Some(WRITE_WAIT))?;
                Ok((Box::new(c), Some(closed.clone())))
            }
        }
    }

    /// Whether the host's lines are to be ignored (half-open).
    pub fn is_silent(&self) -> bool {
        matches!(self, Wire::Tcp { silent: true, .. })
    }

    /// The pty hang-up: both ends closed, a new pair (its path returned).
    pub fn reopen_pty(&mut self, link: Option<&Path>) -> io::Result<Option<PathBuf>> {
        let Wire::Pty { master, slave } = self else {
            return Ok(None);
        };
        // Closing both ends makes the host see the port vanish.
        let _ = slave.take();
        let (m, s) = open_pair(link)?;
        // The old master is dropped here, after the new pair exists, so the
        // new pts number differs from the old one.
        *master = m;
        std::thread::sleep(Duration::from_secs(1));
        let path = port_path(&s, link);
        *slave = Some(s);
        Ok(Some(path))
    }
}

//! The byte stream under the line protocols (CMML/1 and xyz lists): a
//! serial port, a TCP connection to a serial device server (`tcp`), or one
//! accepted from a device server configured as a TCP client
//! (`tcp-listen`). The line sources see one [`Stream`] and one reconnect
//! loop ([`run`]) whatever carries the bytes; only opening differs, and the
//! idle timeout, which only a TCP link needs: a device server whose serial
//! side died keeps answering keepalives, so silence while a grid is open is
//! the only sign (the NAK path recovers what was lost after the reconnect).
//! Keepalive is on as well, for a peer host that vanished altogether.

use crate::runtime::{DaemonState, Shared};
use crate::util::backoff::Backoff;
use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// How long one read waits: the sources' periodic work (acknowledgements,
/// NAK repeats, idle gaps) runs at least this often.
const READ_WAIT: Duration = Duration::from_millis(50);
/// How long a connection attempt to a device server may take.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(3);
/// Keepalive: first probe after this much silence, then every interval,
/// given up after the count (about 25 s for a host that vanished).
const KEEPALIVE_IDLE: Duration = Duration::from_secs(10);
const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(5);
const KEEPALIVE_PROBES: u32 = 3;

/// Where the bytes come from.
#[derive(Clone, Debug, PartialEq)]
pub enum Endpoint {
    Serial {
        path: PathBuf,
        baud: u32,
    },
    /// Connect to `host:port` (a device server in TCP server mode).
    TcpConnect {
        address: String,
    },
    /// Accept one connection at a time on `listen` (a device server in TCP
    /// client mode).
    TcpListen {
        listen: String,
    },
}

impl Endpoint {
    /// What the log calls the link.
    pub(crate) fn noun(&self) -> &'static str {
        match self {
            Endpoint::Serial { .. } => "serial port",
            Endpoint::TcpConnect { .. } | Endpoint::TcpListen { .. } => "TCP connection",
        }
    }

    /// The device path or address, for logs and the status line.
    pub(crate) fn describe(&self) -> String {
        match self {
            Endpoint::Serial { path, .. } => path.display().to_string(),
            Endpoint::TcpConnect { address } => address.clone(),
            Endpoint::TcpListen { listen } => format!("clients on {listen}"),
        }
    }
}

/// An open link; reads wait at most [`READ_WAIT`] and report that as
/// `TimedOut`, whatever the link.
pub enum Stream {
    Serial(serialport::TTYPort),
    Tcp(TcpStream),
    /// An accepted connection; the listener is kept to refuse a second
    /// client while this one is served.
    Accepted {
        conn: TcpStream,
        peer: SocketAddr,
        listener: TcpListener,
    },
}

impl Stream {
    fn tcp(&mut self) -> Option<&mut TcpStream> {
        match self {
            Stream::Serial(_) => None,
            Stream::Tcp(c) | Stream::Accepted { conn: c, .. } => Some(c),
        }
    }

    /// Closes every connection waiting on the listener: one client at a
    /// time, the others are told so by a closed socket and logged.
    fn refuse_waiting(&mut self) {
        let Stream::Accepted { peer, listener, .. } = self else {
            return;
        };
        while let Ok((extra, from)) = listener.accept() {
            tracing::warn!(%from, connected = %peer, "second TCP client refused: one connection at a time");
            let _ = extra.shutdown(std::net::Shutdown::Both);
        }
    }
}

impl Read for Stream {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        self.refuse_waiting();
        let r = match self {
            Stream::Serial(p) => p.read(buf),
            Stream::Tcp(c) | Stream::Accepted { conn: c, .. } => c.read(buf),
        };
        match r {
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                Err(io::Error::from(io::ErrorKind::TimedOut))
            }
            r => r,
        }
    }
}

impl Write for Stream {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        match self {
            Stream::Serial(p) => p.write(buf),
            Stream::Tcp(c) | Stream::Accepted { conn: c, .. } => c.write(buf),
        }
    }

    fn flush(&mut self) -> io::Result<()> {
        match self {
            Stream::Serial(p) => p.flush(),
            Stream::Tcp(c) | Stream::Accepted { conn: c, .. } => c.flush(),
        }
    }
}

/// Read timeout, no Nagle delay (acks are small and urgent), keepalive.
fn prepare(conn: &TcpStream) -> io::Result<()> {
    conn.set_read_timeout(Some(READ_WAIT))?;
    conn.set_write_timeout(Some(Duration::from_secs(5)))?;
    conn.set_nodelay(true)?;
    let ka = socket2::TcpKeepalive::new()
        .with_time(KEEPALIVE_IDLE)
        .with_interval(KEEPALIVE_INTERVAL)
        .with_retries(KEEPALIVE_PROBES);
    socket2::SockRef::from(conn).set_tcp_keepalive(&ka)
}

/// Opens an [`Endpoint`]; a listening one keeps its socket between
/// connections.
pub struct Opener {
    pub(crate) endpoint: Endpoint,
    /// Silence this long while a grid is open drops a TCP link.
    pub(crate) idle_timeout: Duration,
    listener: Option<TcpListener>,
}

impl Opener {
    pub fn new(endpoint: Endpoint, idle_timeout: Duration) -> Opener {
        Opener {
            endpoint,
            idle_timeout,
            listener: None,
        }
    }

    /// One attempt; a listener waits (for the stop too) until a client
    /// connects.
    fn open(&mut self, shared: &Shared) -> io::Result<Stream> {
        match &self.endpoint {
            Endpoint::Serial { path, baud } => serialport::new(path.to_string_lossy(), *baud)
                .timeout(READ_WAIT)
                .open_native()
                .map(Stream::Serial)
                .map_err(io::Error::other),
            Endpoint::TcpConnect { address } => connect(address).map(Stream::Tcp),
            Endpoint::TcpListen { listen } => {
                let listen = listen.clone();
                self.accept(&listen, shared)
            }
        }
    }

    fn accept(&mut self, listen: &str, shared: &Shared) -> io::Result<Stream> {
        if self.listener.is_none() {
            let l = TcpListener::bind(listen)?;
            l.set_nonblocking(true)?;
            tracing::info!(address = %l.local_addr()?, "listening for the device server");
            self.listener = Some(l);
        }
        let listener = self
            .listener
            .as_ref()
            .ok_or_else(|| io::Error::other("no listener"))?;
        shared.set_status(
            DaemonState::WaitingForDevice,
            format!("waiting for a device server to connect to {listen}"),
        );
        loop {
            if shared.shutdown.load(Ordering::SeqCst) {
                return Err(io::Error::new(io::ErrorKind::Interrupted, "shutting down"));
            }
            match listener.accept() {
                Ok((conn, peer)) => {
                    conn.set_nonblocking(false)?;
                    prepare(&conn)?;
                    tracing::info!(%peer, "device server connected");
                    let listener = listener.try_clone()?;
                    return Ok(Stream::Accepted {
                        conn,
                        peer,
                        listener,
                    });
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => shared.sleep(READ_WAIT),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
    }
}

/// Connects to the first address of `address` that answers.
fn connect(address: &str) -> io::Result<TcpStream> {
    let mut last = io::Error::new(
        io::ErrorKind::NotFound,
        format!("{address} resolves to no address"),
    );
    for a in address.to_socket_addrs()? {
        match TcpStream::connect_timeout(&a, CONNECT_TIMEOUT) {
            Ok(c) => {
                prepare(&c)?;
                return Ok(c);
            }
            Err(e) => last = e,
        }
    }
    Err(last)
}

/// What a line protocol does with its stream.
pub trait LineHandler {
    /// The stream is open (again): CMML/1 asks for what it is missing.
    fn on_open(&mut self, stream: &mut Stream) -> io::Result<()>;
    /// Bytes arrived; `Err` names why the link must be closed.
    fn on_bytes(&mut self, bytes: &[u8], stream: &mut Stream) -> Result<(), String>;
    /// Runs at least every [`READ_WAIT`] (acknowledgements, idle gaps).
    fn on_tick(&mut self, stream: &mut Stream) -> Result<(), String>;
    /// Whether a grid is open: only then does silence mean a dead link.
    fn grid_open(&self) -> bool;
}

/// Opens, reads and reopens `opener`'s link with backoff (0.5 s to 30 s)
/// until the daemon stops; what a source keeps across reopenings lives in
/// `handler`.
pub fn run(opener: &mut Opener, shared: &Shared, handler: &mut impl LineHandler) {
    let mut backoff = Backoff::new(Duration::from_millis(500), Duration::from_secs(30));
    let mut attempt = 0u32;
    let (noun, what) = (opener.endpoint.noun(), opener.endpoint.describe());
    while !shared.shutdown.load(Ordering::SeqCst) {
        attempt += 1;
        let mut stream = match opener.open(shared) {
            Ok(s) => s,
            Err(_) if shared.shutdown.load(Ordering::SeqCst) => break,
            Err(e) => {
                let wait = backoff.next_delay();
                tracing::warn!(device = %what, attempt, error = %e, retry_in_ms = wait.as_millis() as u64, "cannot open the {noun}");
                shared.set_status(
                    DaemonState::WaitingForDevice,
                    format!("waiting for {what} ({e})"),
                );
                shared.sleep(wait);
                continue;
            }
        };
        tracing::info!(device = %what, attempt, "{noun} open");
        backoff.reset();
        attempt = 0;
        let reason = match handler.on_open(&mut stream) {
            Ok(()) => read(&mut stream, opener.idle_timeout, shared, handler),
            Err(e) => e.to_string(),
        };
        if let Some(c) = stream.tcp() {
            let _ = c.shutdown(std::net::Shutdown::Both);
        }
        drop(stream);
        if shared.shutdown.load(Ordering::SeqCst) {
            tracing::info!(device = %what, "{noun} closed for the stop");
            break;
        }
        tracing::warn!(device = %what, %reason, "{noun} closed; the open grid is kept");
        shared.sleep(backoff.next_delay());
    }
}

/// Reads until the link fails, falls silent with a grid open (TCP only) or
/// the daemon stops; returns why.
fn read(
    stream: &mut Stream,
    idle_timeout: Duration,
    shared: &Shared,
    handler: &mut impl LineHandler,
) -> String {
    let watch_silence = !matches!(stream, Stream::Serial(_));
    let mut buf = [0u8; 4096];
    let mut last_byte = Instant::now();
    loop {
        if shared.shutdown.load(Ordering::SeqCst) {
            return "shutting down".into();
        }
        match stream.read(&mut buf) {
            Ok(0) => return "end of file (the device side closed)".into(),
            Ok(n) => {
                last_byte = Instant::now();
                if let Err(reason) = handler.on_bytes(&buf[..n], stream) {
                    return reason;
                }
            }
            Err(e) if e.kind() == io::ErrorKind::TimedOut => {}
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return e.to_string(),
        }
        if let Err(reason) = handler.on_tick(stream) {
            return reason;
        }
        let silent = last_byte.elapsed();
        if watch_silence && handler.grid_open() && silent >= idle_timeout {
            return format!(
                "no byte for {} ms while a grid is open (the device side fell silent)",
                silent.as_millis()
            );
        }
    }
}

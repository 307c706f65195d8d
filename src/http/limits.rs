//! The web server's bounds: how many connections, how long a request head
//! may take, how long a connection may sit idle, how large a request body
//! may be. None of them needs a token: they hold before a request is read.
//!
//! Without them, idle or slowly sent connections (one header byte a
//! second) cost a descriptor each for ever, and once the process has none
//! left the acquisition cannot open its journal. So connections are
//! accepted by a loop of our own (not `axum::serve`): one over the limit
//! is closed at once, and the limit is held below `RLIMIT_NOFILE` minus
//! the descriptors the acquisition, the history and the PLC server need
//! ([`RESERVED_DESCRIPTORS`]). An accept that fails anyway (no descriptor
//! left) backs off and tries again, logged once per episode with the
//! errno's own words.
//!
//! Each connection has a [`Clock`]: its IO marks when bytes arrive and
//! leave, the service when a handler starts and ends. A connection that
//! waits for a request (a new one, or a kept-alive one between requests)
//! and moves no byte for `idle_timeout_ms` is closed; once a request's
//! first byte has arrived, its whole head must follow within
//! `header_timeout_ms`, however slowly it trickles.

use crate::config::HttpConfig;
use crate::runtime::Shared;
use crate::util::episode::Episode;
use axum::extract::Request;
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::Router;
use hyper::body::Incoming;
use hyper_util::rt::TokioIo;
use hyper_util::service::TowerToHyperService;
use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;

/// Descriptors kept for everything but the web server: journal, pending
/// queue, result files being written, the history's three SQLite files,
/// the instrument's port or socket, inotify, the runtimes' epoll and
/// event descriptors, sinks. A running daemon holds about 40; the PLC
/// server's connections are counted on top.
pub(crate) const RESERVED_DESCRIPTORS: u64 = 128;

/// The most request-head bytes a connection buffers (hyper's read buffer).
const MAX_HEAD_BYTES: usize = 64 << 10;

/// The bounds one server applies, from `[http]` and the descriptor limit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    pub max_connections: usize,
    pub(crate) header_timeout: Duration,
    pub(crate) idle_timeout: Duration,
    pub max_body_bytes: u64,
}

impl Limits {
    /// `[http]`'s bounds, the connection limit held within the descriptors
    /// `soft_nofile` (the process's `RLIMIT_NOFILE`, if any) leaves beside
    /// [`RESERVED_DESCRIPTORS`] and `plc_connections`; also why it was
    /// lowered, a sentence to log.
    pub fn of(
        cfg: &HttpConfig,
        soft_nofile: Option<u64>,
        plc_connections: usize,
    ) -> (Limits, Option<String>) {
        let mut limits = Limits {
            max_connections: cfg.max_connections,
            header_timeout: Duration::from_millis(cfg.header_timeout_ms),
            idle_timeout: Duration::from_millis(cfg.idle_timeout_ms),
            max_body_bytes: cfg.max_body_bytes,
        };
        let Some(soft) = soft_nofile else {
            return (limits, None);
        };
        let kept = RESERVED_DESCRIPTORS + plc_connections as u64;
        let budget = soft.saturating_sub(kept).max(1);
        if (limits.max_connections as u64) <= budget {
            return (limits, None);
        }
        limits.max_connections = budget as usize;
        let why = format!(
            "the web server serves at most {budget} connections at once, not the {} of http.max_connections: the process may open {soft} descriptors (RLIMIT_NOFILE, LimitNOFILE= in the unit) and keeps {kept} for the acquisition, the history and the PLC server",
            cfg.max_connections
        );
        (limits, Some(why))
    }
}

/// The process's soft `RLIMIT_NOFILE`; None when unlimited.
pub(crate) fn soft_nofile() -> Option<u64> {
    rustix::process::getrlimit(rustix::process::Resource::Nofile).current
}

/// Accepts until the daemon stops, serving each connection on a task of
/// its own under `limits`.
pub async fn accept_loop(
    listener: tokio::net::TcpListener,
    router: Router,
    limits: Limits,
    shared: Arc<Shared>,
) {
    let active = Arc::new(AtomicUsize::new(0));
    let quiet = Duration::from_secs(5);
    let (mut failing, mut full) = (Episode::new(quiet), Episode::new(quiet));
    let mut backoff = Duration::from_millis(100);
    while !shared.sinks_stop.load(Ordering::SeqCst) {
        if let Some(closed) = full.ends() {
            tracing::info!(closed, "the web server is below its connection limit again");
        }
        let accepted = tokio::select! {
            a = listener.accept() => a,
            () = tokio::time::sleep(Duration::from_millis(100)) => continue,
        };
        let stream = match accepted {
            Ok((stream, _)) => stream,
            Err(e) => {
                if failing.begins() {
                    tracing::warn!(error = %e, "the web server cannot accept connections (its own descriptors count against the limit it keeps below RLIMIT_NOFILE); retrying with backoff, the acquisition goes on");
                }
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(2));
                continue;
            }
        };
        backoff = Duration::from_millis(100);
        if let Some(failed) = failing.ends() {
            tracing::info!(failed, "the web server accepts connections again");
        }
        let Some(slot) = Slot::take(&active, limits.max_connections) else {
            if full.begins() {
                tracing::warn!(
                    max = limits.max_connections,
                    "the web server is at its connection limit: new connections are closed until one ends"
                );
            }
            drop(stream);
            continue;
        };
        tokio::spawn(serve_connection(stream, router.clone(), limits, slot));
    }
}

/// One of the connections the limit allows; given back when dropped (also
/// when the connection's task is cancelled).
struct Slot(Arc<AtomicUsize>);

impl Slot {
    fn take(active: &Arc<AtomicUsize>, max: usize) -> Option<Slot> {
        active
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| {
                (n < max).then_some(n + 1)
            })
            .ok()
            .map(|_| Slot(active.clone()))
    }
}

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Serves one connection until it ends or a deadline of its clock passes.
async fn serve_connection(stream: TcpStream, router: Router, limits: Limits, slot: Slot) {
    let _slot = slot;
    let _ = stream.set_nodelay(true);
    let clock = Arc::new(Clock::new());
    let io = TokioIo::new(Watched {
        stream,
        clock: clock.clone(),
    });
    let service = Marked {
        inner: TowerToHyperService::new(router),
        clock: clock.clone(),
    };
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder
        .header_read_timeout(None)
        .max_buf_size(MAX_HEAD_BYTES)
        .keep_alive(true);
    let conn = builder.serve_connection(io, service);
    tokio::select! {
        r = conn => {
            if let Err(e) = r {
                tracing::debug!(error = %e, "web connection ended");
            }
        }
        why = clock.expired(limits) => tracing::debug!(%why, "web connection closed"),
    }
}

/// Refuses a request whose body would pass `max`: 413, and the connection
/// closed so that the body is never read.
pub(crate) async fn limit_body(max: u64, req: Request, next: Next) -> Response {
    let h = req.headers();
    let length = h
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    let chunked = h.contains_key(header::TRANSFER_ENCODING);
    if !chunked && length.is_none_or(|n| n <= max) {
        return next.run(req).await;
    }
    let why = match length {
        Some(n) => format!("the request body is {n} bytes, more than the {max} this server takes (http.max_body_bytes)\n"),
        None => format!("a request body of unknown length is refused: this server takes at most {max} bytes, with Content-Length (http.max_body_bytes)\n"),
    };
    let mut r = (
        StatusCode::PAYLOAD_TOO_LARGE,
        [(header::CONTENT_TYPE, "text/plain; charset=utf-8")],
        why,
    )
        .into_response();
    r.headers_mut()
        .insert(header::CONNECTION, HeaderValue::from_static("close"));
    r
}

/// What a connection is waiting for.
#[derive(Clone, Copy, Debug)]
enum Phase {
    /// For a request, since then (a new connection, or after an answer).
    Waiting(Instant),
    /// For the rest of a request head whose first byte came then.
    Head(Instant),
    /// For a handler.
    Busy,
}

/// A connection's phase and when it last wrote.
#[derive(Debug)]
struct Clock {
    state: Mutex<(Phase, Instant)>,
}

/// Why a connection was closed.
#[derive(Debug)]
enum Expired {
    Idle(Duration),
    Head(Duration),
}

impl std::fmt::Display for Expired {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Expired::Idle(t) => write!(f, "idle for {} ms", t.as_millis()),
            Expired::Head(t) => write!(
                f,
                "a request head not complete {} ms after its first byte",
                t.as_millis()
            ),
        }
    }
}

impl Clock {
    fn new() -> Clock {
        let now = Instant::now();
        Clock {
            state: Mutex::new((Phase::Waiting(now), now)),
        }
    }

    fn with<T>(&self, f: impl FnOnce(&mut (Phase, Instant)) -> T) -> T {
        f(&mut self.state.lock().unwrap_or_else(|p| p.into_inner()))
    }

    /// Bytes arrived: a request head begins, unless one is under way.
    fn read(&self) {
        self.with(|(phase, _)| {
            if let Phase::Waiting(_) = phase {
                *phase = Phase::Head(Instant::now());
            }
        });
    }

    fn wrote(&self) {
        self.with(|(_, last)| *last = Instant::now());
    }

    fn busy(&self) {
        self.with(|(phase, _)| *phase = Phase::Busy);
    }

    fn answered(&self) {
        self.with(|(phase, _)| *phase = Phase::Waiting(Instant::now()));
    }

    /// When the connection is to be closed, and why; None while a
    /// handler runs.
    fn deadline(&self, limits: Limits) -> Option<(Instant, Expired)> {
        self.with(|(phase, last)| match *phase {
            Phase::Waiting(since) => Some((
                since.max(*last) + limits.idle_timeout,
                Expired::Idle(limits.idle_timeout),
            )),
            Phase::Head(since) => Some((
                since + limits.header_timeout,
                Expired::Head(limits.header_timeout),
            )),
            Phase::Busy => None,
        })
    }

    /// Returns once a deadline has passed.
    async fn expired(&self, limits: Limits) -> Expired {
        let tick = limits.header_timeout.min(limits.idle_timeout) / 4;
        loop {
            let now = Instant::now();
            let wait = match self.deadline(limits) {
                Some((at, why)) if at <= now => return why,
                Some((at, _)) => (at - now).min(tick),
                None => tick,
            };
            tokio::time::sleep(wait.max(Duration::from_millis(5))).await;
        }
    }
}

/// The socket, telling the clock when bytes move.
struct Watched {
    stream: TcpStream,
    clock: Arc<Clock>,
}

impl AsyncRead for Watched {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        let r = Pin::new(&mut this.stream).poll_read(cx, buf);
        if matches!(r, Poll::Ready(Ok(()))) && buf.filled().len() > before {
            this.clock.read();
        }
        r
    }
}

impl AsyncWrite for Watched {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let r = Pin::new(&mut this.stream).poll_write(cx, buf);
        if matches!(r, Poll::Ready(Ok(n)) if n > 0) {
            this.clock.wrote();
        }
        r
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let r = Pin::new(&mut this.stream).poll_write_vectored(cx, bufs);
        if matches!(r, Poll::Ready(Ok(n)) if n > 0) {
            this.clock.wrote();
        }
        r
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().stream).poll_shutdown(cx)
    }
}

/// The router, telling the clock when a handler starts and ends.
struct Marked {
    inner: TowerToHyperService<Router>,
    clock: Arc<Clock>,
}

type Answer = Pin<Box<dyn Future<Output = Result<Response, std::convert::Infallible>> + Send>>;

impl hyper::service::Service<hyper::Request<Incoming>> for Marked {
    type Response = Response;
    type Error = std::convert::Infallible;
    type Future = Answer;

    fn call(&self, req: hyper::Request<Incoming>) -> Answer {
        self.clock.busy();
        let answer = self.inner.call(req);
        let clock = self.clock.clone();
        Box::pin(async move {
            let r = answer.await;
            clock.answered();
            r
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(max: usize) -> HttpConfig {
        HttpConfig {
            max_connections: max,
            ..HttpConfig::default()
        }
    }

    #[test]
    fn the_connection_limit_stays_below_the_descriptor_limit() {
        let (l, why) = Limits::of(&cfg(64), Some(512), 16);
        assert_eq!((l.max_connections, why), (64, None));
        let (l, why) = Limits::of(&cfg(1000), Some(1024), 16);
        assert_eq!(l.max_connections, 1024 - 128 - 16);
        let why = why.unwrap();
        assert!(
            why.contains("at most 880 connections at once, not the 1000"),
            "{why}"
        );
        let (l, _) = Limits::of(&cfg(64), Some(100), 0);
        assert_eq!(l.max_connections, 1, "one connection whatever is left");
        assert_eq!(Limits::of(&cfg(4096), None, 0).0.max_connections, 4096);
    }

    #[test]
    fn a_waiting_connection_expires_when_idle_and_a_started_head_after_its_timeout() {
        let limits = Limits {
            max_connections: 1,
            header_timeout: Duration::from_millis(500),
            idle_timeout: Duration::from_millis(2000),
            max_body_bytes: 0,
        };
        let c = Clock::new();
        let (at, why) = c.deadline(limits).unwrap();
        assert!(matches!(why, Expired::Idle(_)));
        let first = at;
        c.read();
        let (at, why) = c.deadline(limits).unwrap();
        assert!(matches!(why, Expired::Head(_)) && at < first);
        // More bytes do not move the head's deadline (one a second).
        std::thread::sleep(Duration::from_millis(10));
        c.read();
        assert_eq!(c.deadline(limits).unwrap().0, at);
        c.busy();
        assert!(c.deadline(limits).is_none());
        c.answered();
        assert!(matches!(c.deadline(limits), Some((_, Expired::Idle(_)))));
    }

    #[test]
    fn slots_are_given_back_when_dropped() {
        let active = Arc::new(AtomicUsize::new(0));
        let a = Slot::take(&active, 2).unwrap();
        let b = Slot::take(&active, 2).unwrap();
        assert!(Slot::take(&active, 2).is_none());
        drop(a);
        let _c = Slot::take(&active, 2).unwrap();
        drop(b);
        assert_eq!(active.load(Ordering::SeqCst), 1);
    }
}

//! The web server's bounds (issue 25, class 3), through real sockets on
//! loopback against the daemon: connections over `[http]
//! max_connections` are closed at accept, an idle connection is closed
//! after `idle_timeout_ms`, a request head trickled one byte at a time
//! after `header_timeout_ms` from its first byte, a body over
//! `max_body_bytes` is 413, none of it waiting for a token; and with
//! `RLIMIT_NOFILE` 512 and 900 idle or slowloris connections kept open
//! (reopened as the daemon closes them), a grid streamed from the
//! simulator at the same time takes at most twice its time without them.
//! Every wait has a deadline.

mod common;

use common::{bin, free_port, Env, FAST};
use std::io::{ErrorKind, Read, Write};
use std::net::TcpStream;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

const LIMIT: Duration = Duration::from_secs(120);

/// `freeformd run --config cfg` with its descriptor limit set to `nofile`
/// (soft and hard), its log appended to the environment's.
fn spawn_with_nofile(env: &Env, cfg: &Path, nofile: u64) -> Child {
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(env.dir.join("daemon.log"))
        .unwrap();
    let mut cmd = Command::new(bin());
    cmd.args(["run", "--config", cfg.to_str().unwrap(), "--scans", "1000"])
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(log);
    // SAFETY: the closure runs in the child between fork and exec, where
    // only async-signal-safe calls are allowed; setrlimit(2) is a plain
    // system call (it allocates nothing and takes no lock).
    unsafe {
        cmd.pre_exec(move || {
            let lim = libc::rlimit {
                rlim_cur: nofile as libc::rlim_t,
                rlim_max: nofile as libc::rlim_t,
            };
            match libc::setrlimit(libc::RLIMIT_NOFILE, &lim) {
                0 => Ok(()),
                _ => Err(std::io::Error::last_os_error()),
            }
        });
    }
    cmd.spawn().unwrap()
}

/// Raises this test process's own descriptor limit to its hard limit:
/// the flood needs 900 sockets.
fn raise_own_nofile() -> u64 {
    use rustix::process::{getrlimit, setrlimit, Resource};
    let mut lim = getrlimit(Resource::Nofile);
    lim.current = lim.maximum;
    setrlimit(Resource::Nofile, lim).unwrap();
    getrlimit(Resource::Nofile).current.unwrap_or(u64::MAX)
}

fn wait_for_http(env: &Env, port: u16) {
    env.wait_until(LIMIT, "the web page is not served", || {
        TcpStream::connect(("127.0.0.1", port)).is_ok()
    });
}

/// GET `path` on a connection of its own; None when the server closes it
/// without an answer (at its connection limit).
fn get(port: u16, path: &str) -> Option<(u16, String)> {
    let mut s = TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).ok()?;
    let text = String::from_utf8_lossy(&raw).into_owned();
    let status = text.split(' ').nth(1)?.parse().ok()?;
    Some((status, text))
}

/// Whether the server has closed `s` (a read gives end of file or an
/// error) within `within`.
fn closed_within(s: &mut TcpStream, within: Duration) -> bool {
    s.set_read_timeout(Some(within)).unwrap();
    let mut b = [0u8; 512];
    loop {
        match s.read(&mut b) {
            Ok(0) => return true,
            Ok(_) => continue,
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                return false
            }
            Err(_) => return true,
        }
    }
}

/// 900 connections held open against `port` by one thread until `stop`:
/// half idle, half sending a request head one byte a second (slowloris);
/// every second those the server closed are opened again.
struct Flood {
    stop: Arc<AtomicBool>,
    /// Connections the flood opened in all.
    opened: Arc<AtomicUsize>,
    thread: Option<std::thread::JoinHandle<()>>,
}

const HEAD: &[u8] = b"GET /api/status HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ";

impl Flood {
    fn start(port: u16, connections: usize) -> Flood {
        let stop = Arc::new(AtomicBool::new(false));
        let opened = Arc::new(AtomicUsize::new(0));
        let (s, o) = (stop.clone(), opened.clone());
        let thread = std::thread::spawn(move || flood(port, connections, &s, &o));
        Flood {
            stop,
            opened,
            thread: Some(thread),
        }
    }
}

impl Drop for Flood {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn flood(port: u16, n: usize, stop: &AtomicBool, opened: &AtomicUsize) {
    let addr = std::net::SocketAddr::from(([127, 0, 0, 1], port));
    let mut conns: Vec<Option<(TcpStream, usize)>> = (0..n).map(|_| None).collect();
    while !stop.load(Ordering::SeqCst) {
        let pass = Instant::now();
        for (k, slot) in conns.iter_mut().enumerate() {
            if stop.load(Ordering::SeqCst) {
                return;
            }
            let alive = match slot {
                Some((s, sent)) => tend(s, sent, k % 2 == 1),
                None => false,
            };
            if !alive {
                *slot = TcpStream::connect_timeout(&addr, Duration::from_millis(200))
                    .ok()
                    .inspect(|s| {
                        let _ = s.set_nonblocking(true);
                        opened.fetch_add(1, Ordering::SeqCst);
                    })
                    .map(|s| (s, 0));
            }
        }
        let rest = Duration::from_secs(1).saturating_sub(pass.elapsed());
        std::thread::sleep(rest);
    }
}

/// One second of one flood connection: false once the server closed it.
fn tend(s: &mut TcpStream, sent: &mut usize, slow: bool) -> bool {
    let mut b = [0u8; 256];
    match s.read(&mut b) {
        Ok(0) => return false,
        Ok(_) => {}
        Err(e) if e.kind() == ErrorKind::WouldBlock => {}
        Err(_) => return false,
    }
    if slow {
        let byte = HEAD.get(*sent).copied().unwrap_or(b'x');
        if s.write(&[byte]).is_err() {
            return false;
        }
        *sent += 1;
    }
    true
}

/// A daemon streaming two 30 x 30 grids from the simulator at 300 points
/// a second (3 s each), with the web page on `port`.
fn streaming_config(env: &Env, port: u16) -> PathBuf {
    env.config(
        "transport = \"simulated\"",
        &format!(
            "[simulated]\nscans = 2\nlattice = [30, 30]\nrate = 300\nidle_ms = 200\n{FAST}\n\
             [plots]\nenabled = false\n[http]\nlisten = \"127.0.0.1:{port}\"\n"
        ),
    )
}

/// The time from grid 1's result to grid 2's (grid 2 streamed whole in
/// between), with `flood` connections held open from when the web page
/// answers.
fn second_grid_time(name: &str, flood: usize) -> (Duration, String, usize) {
    let env = Env::new(name);
    let port = free_port();
    let cfg = streaming_config(&env, port);
    let mut daemon = spawn_with_nofile(&env, &cfg, 512);
    wait_for_http(&env, port);
    let flood = (flood > 0).then(|| Flood::start(port, flood));
    let (one, two) = (env.grid_dir(1), env.grid_dir(2));
    let done = |d: &Path| d.join("result.json").exists() || d.join("failure.json").exists();
    env.wait_until(LIMIT, "no record for grid 1", || done(&one));
    let t1 = Instant::now();
    env.wait_until(LIMIT, "no record for grid 2", || done(&two));
    let took = t1.elapsed();
    let opened = flood
        .as_ref()
        .map_or(0, |f| f.opened.load(Ordering::SeqCst));
    drop(flood);
    assert!(
        one.join("result.json").exists() && two.join("result.json").exists(),
        "{}",
        env.log()
    );
    // Once the flood is gone the page answers again, without a restart.
    let limit = Instant::now() + Duration::from_secs(30);
    let mut answer = None;
    while answer.is_none() && Instant::now() < limit {
        answer = get(port, "/api/status").filter(|(code, _)| *code == 200);
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(
        answer.is_some(),
        "the page does not answer after the flood\n{}",
        env.log()
    );
    assert_eq!(daemon.try_wait().unwrap(), None, "{}", env.log());
    env.stop(&mut daemon);
    (took, env.log(), opened)
}

#[test]
fn nine_hundred_idle_and_slow_connections_under_rlimit_512_leave_a_streamed_grid_its_normal_time() {
    let own = raise_own_nofile();
    assert!(
        own >= 2048,
        "the test needs 900 sockets; RLIMIT_NOFILE is {own}"
    );
    let (quiet, _, _) = second_grid_time("http-flood-quiet", 0);
    let (flooded, log, opened) = second_grid_time("http-flood", 900);
    eprintln!(
        "grid 2: {quiet:?} without the flood, {flooded:?} with it ({opened} connections opened)"
    );
    assert!(
        opened >= 900,
        "the flood opened only {opened} connections\n{log}"
    );
    assert!(
        flooded <= quiet * 2,
        "grid 2 took {flooded:?} under the flood, {quiet:?} without it\n{log}"
    );
    // The real cause in the log, once per episode, and no false one.
    assert!(
        !log.contains("not writable") && !log.contains("no file descriptor left"),
        "{log}"
    );
    let warnings = log
        .matches("the web server is at its connection limit")
        .count();
    assert!(
        (1..=10).contains(&warnings),
        "{warnings} limit warnings\n{log}"
    );
}

/// A daemon watching an empty folder (nothing else to do) with the web
/// page on `port` under `http` (the rest of its table).
fn idle_config(env: &Env, port: u16, http: &str) -> PathBuf {
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    env.config(
        "transport = \"folder\"",
        &format!(
            "[folder]\npath = \"{}\"\n[http]\nlisten = \"127.0.0.1:{port}\"\ntoken = \"s3cret\"\n{http}\n",
            inbox.display()
        ),
    )
}

#[test]
fn the_limit_the_timeouts_and_the_body_bound_hold_without_a_token() {
    let env = Env::new("http-bounds");
    let port = free_port();
    let http = "max_connections = 4\nheader_timeout_ms = 600\nidle_timeout_ms = 1000\nmax_body_bytes = 100";
    let cfg = idle_config(&env, port, http);
    let mut daemon = spawn_with_nofile(&env, &cfg, 1024);
    wait_for_http(&env, port);
    std::thread::sleep(Duration::from_millis(1200));
    // Four idle connections fill the limit; a fifth is closed at once.
    let t0 = Instant::now();
    let mut idle: Vec<TcpStream> = (0..4)
        .map(|_| TcpStream::connect(("127.0.0.1", port)).unwrap())
        .collect();
    std::thread::sleep(Duration::from_millis(100));
    let mut fifth = TcpStream::connect(("127.0.0.1", port)).unwrap();
    assert!(
        closed_within(&mut fifth, Duration::from_millis(300)),
        "the fifth was served"
    );
    // The idle ones are closed after idle_timeout_ms, not before.
    for s in &mut idle {
        assert!(!closed_within(s, Duration::from_millis(1)));
    }
    for s in &mut idle {
        assert!(
            closed_within(s, Duration::from_secs(3)),
            "an idle connection stayed"
        );
    }
    let idle_for = t0.elapsed();
    assert!(
        idle_for >= Duration::from_millis(900) && idle_for < Duration::from_secs(3),
        "{idle_for:?}"
    );
    // A head trickled one byte per 100 ms (never idle) is closed 600 ms
    // after its first byte.
    let mut slow = TcpStream::connect(("127.0.0.1", port)).unwrap();
    let t0 = Instant::now();
    let mut closed = false;
    for &b in HEAD.iter().cycle().take(60) {
        if slow.write_all(&[b]).is_err() || closed_within(&mut slow, Duration::from_millis(100)) {
            closed = true;
            break;
        }
    }
    let slow_for = t0.elapsed();
    assert!(closed, "the slow head was never cut");
    assert!(
        slow_for >= Duration::from_millis(500) && slow_for < Duration::from_millis(2000),
        "{slow_for:?}"
    );
    // A kept-alive connection answers again within the idle time.
    let mut kept = TcpStream::connect(("127.0.0.1", port)).unwrap();
    kept.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    for _ in 0..2 {
        kept.write_all(b"GET /api/status HTTP/1.1\r\nHost: x\r\n\r\n")
            .unwrap();
        let mut b = [0u8; 4096];
        let n = kept.read(&mut b).unwrap();
        assert!(String::from_utf8_lossy(&b[..n]).starts_with("HTTP/1.1 401"));
        std::thread::sleep(Duration::from_millis(500));
    }
    // Bodies over max_body_bytes, or of unknown length: 413, closed.
    for head in [
        "POST /api/status HTTP/1.1\r\nHost: x\r\nContent-Length: 1000000\r\n\r\n",
        "POST /api/status HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n",
    ] {
        let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
        s.write_all(head.as_bytes()).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut raw = Vec::new();
        let _ = s.read_to_end(&mut raw);
        let text = String::from_utf8_lossy(&raw);
        assert!(text.starts_with("HTTP/1.1 413"), "{head:?}: {text}");
        assert!(text.contains("http.max_body_bytes"), "{text}");
    }
    assert_eq!(daemon.try_wait().unwrap(), None, "{}", env.log());
    env.stop(&mut daemon);
    let log = env.log();
    assert_eq!(
        log.matches("the web server is at its connection limit")
            .count(),
        1,
        "{log}"
    );
}

#[test]
fn http_bounds_outside_their_ranges_are_refused_at_their_line_and_key() {
    let env = Env::new("http-bounds-config");
    for (line, key) in [
        ("max_connections = 0", "http.max_connections"),
        ("max_connections = 5000", "http.max_connections"),
        ("header_timeout_ms = 10", "http.header_timeout_ms"),
        ("idle_timeout_ms = 6000000", "http.idle_timeout_ms"),
        ("max_body_bytes = 2000000", "http.max_body_bytes"),
    ] {
        let cfg = idle_config(&env, 8080, line);
        let o = Command::new(bin())
            .args(["check-config", "--no-environment"])
            .arg(&cfg)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{line}: {err}");
        let text = std::fs::read_to_string(&cfg).unwrap();
        let n = text[..text.find(line).unwrap()].matches('\n').count() + 1;
        let at = format!("{}:{n}:1: key {key}: ", cfg.display());
        assert!(err.contains(&at), "{line}: {err}");
        assert!(err.contains("is out of range: it must be"), "{err}");
    }
}

//! The built-in instrument of `transport = "simulated"`: a CMML/1 device on
//! a pty pair that streams scans the way the daemon's serial source reads a
//! real one: HELLO, GRID, the points, END, heartbeats while idle, and the
//! host's `$ACK` (flow control, at most [`RING`] messages unacknowledged)
//! and `$NAK` (a resend from the ring) honoured.
//!
//! It is fault-free and pty only, because that is all the daemon runs. The
//! device that injects line and firmware faults, and the one a serial
//! device server puts on TCP, are `cmm-sim`'s (`cmm_sim::serial`), used by
//! the simulator binary and the tests.
//!
//! The device writes to the pty master and keeps the slave open itself, so
//! the pty survives the host closing and reopening it; the host opens the
//! slave through a stable symlink. After the last scan the device lingers,
//! heartbeating, until it is stopped, as a switched-on instrument does.

use super::pty::open_pair;
use crate::protocol::cmml::{
    parse_host_line, Chunk, DeviceState, HostMessage, LineSplitter, Message, ScanOrder,
};
use crate::scan::Scan;
use serialport::TTYPort;
use std::collections::VecDeque;
use std::io::{self, Read, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The device id HELLO declares.
pub const DEVICE_ID: &str = "CMM01";

/// Messages the device holds unacknowledged before it stops producing.
pub(crate) const RING: usize = 4096;

/// Heartbeat interval while idle.
const HEARTBEAT: Duration = Duration::from_secs(5);

/// How the built-in device plays its scans.
#[derive(Clone, Debug)]
pub(crate) struct DeviceOptions {
    /// The grid id of the first scan; the next ones count up from it.
    pub first_grid_id: u32,
    /// Points per second (0 = as fast as the host takes them).
    pub rate: f64,
    /// Idle time between scans.
    pub idle: Duration,
    /// The stable symlink to the pty slave that the host opens.
    pub link: PathBuf,
}

/// A running built-in device (its thread stops when this is dropped).
pub(crate) struct CmmlDevice {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<io::Result<()>>>,
}

impl CmmlDevice {
    /// Opens the pty pair behind `opts.link` and streams `scans` in a
    /// thread, taken one at a time, so an endless device is a lazy
    /// iterator rather than lattices made up front.
    pub fn start<I>(scans: I, opts: DeviceOptions) -> io::Result<CmmlDevice>
    where
        I: IntoIterator<Item = Scan>,
        I::IntoIter: Send + 'static,
    {
        let (master, slave) = open_pair(Some(&opts.link))?;
        let stop = Arc::new(AtomicBool::new(false));
        let line = Line {
            reader: master.try_clone_native().map_err(io::Error::other)?,
            master,
            _slave: slave,
            host: Arc::new(Mutex::new(HostState::default())),
            stop: stop.clone(),
            seq: 0,
            ring: VecDeque::new(),
        };
        let scans = scans.into_iter();
        let handle = std::thread::Builder::new()
            .name("simulated-cmm".into())
            .spawn(move || line.run(scans, opts))?;
        Ok(CmmlDevice {
            stop,
            handle: Some(handle),
        })
    }

    /// Stops the device and closes the pty; the error is the device's own,
    /// if it failed before.
    pub fn stop(mut self) -> io::Result<()> {
        self.stop.store(true, Ordering::SeqCst);
        self.join()
    }

    fn join(&mut self) -> io::Result<()> {
        match self.handle.take() {
            Some(h) => h
                .join()
                .unwrap_or_else(|_| Err(io::Error::other("the simulated CMM's thread panicked"))),
            None => Ok(()),
        }
    }
}

impl Drop for CmmlDevice {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        let _ = self.join();
    }
}

/// What the host has said: the highest SEQ acknowledged, the lowest one
/// asked for again.
#[derive(Default)]
struct HostState {
    acked: u32,
    nak: Option<u32>,
}

/// The device's end of the pty and its session state.
struct Line {
    master: TTYPort,
    /// The host's lines are read from a clone of the master.
    reader: TTYPort,
    /// Held open so the pty survives the host closing and reopening it.
    _slave: TTYPort,
    host: Arc<Mutex<HostState>>,
    stop: Arc<AtomicBool>,
    seq: u32,
    /// Sent messages not yet acknowledged.
    ring: VecDeque<(u32, Message)>,
}

/// Raised through `?` when the device is stopped; [`Line::run`] turns it
/// into a clean end.
fn stopped() -> io::Error {
    io::Error::new(io::ErrorKind::Interrupted, "stopped")
}

impl Line {
    fn run(mut self, scans: impl Iterator<Item = Scan>, opts: DeviceOptions) -> io::Result<()> {
        let reader = self.start_reader()?;
        let result = self.session(scans, &opts);
        self.stop.store(true, Ordering::SeqCst);
        let _ = reader.join();
        match result {
            Err(e) if e.kind() == io::ErrorKind::Interrupted => Ok(()),
            r => r,
        }
    }

    fn is_stopped(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }

    /// Reads the host's lines until the device stops.
    fn start_reader(&mut self) -> io::Result<JoinHandle<()>> {
        let mut port = self.reader.try_clone_native().map_err(io::Error::other)?;
        let (host, stop) = (self.host.clone(), self.stop.clone());
        std::thread::Builder::new()
            .name("simulated-cmm-host".into())
            .spawn(move || {
                let mut splitter = LineSplitter::new();
                let mut buf = [0u8; 512];
                while !stop.load(Ordering::SeqCst) {
                    match port.read(&mut buf) {
                        Ok(n) if n > 0 => splitter.feed(&buf[..n], |c| host_line(c, &host)),
                        Err(e) if e.kind() == io::ErrorKind::TimedOut => {}
                        _ => std::thread::sleep(Duration::from_millis(10)),
                    }
                }
            })
    }

    fn session(
        &mut self,
        scans: impl Iterator<Item = Scan>,
        opts: &DeviceOptions,
    ) -> io::Result<()> {
        self.send(|seq| Message::Hello {
            seq,
            proto: 1,
            device_id: DEVICE_ID.into(),
            units: "mm".into(),
            resume_grid: None,
        })?;
        for (n, scan) in scans.enumerate() {
            let grid_id = opts.first_grid_id.saturating_add(n as u32);
            self.scan(grid_id, &scan, opts.rate)?;
            self.idle(opts.idle)?;
        }
        loop {
            self.idle(HEARTBEAT)?;
        }
    }

    /// Streams one scan: GRID, its measured points in raster order, END.
    fn scan(&mut self, grid_id: u32, scan: &Scan, rate: f64) -> io::Result<()> {
        let (nu, nv) = (scan.nu as u32, scan.nv as u32);
        self.send(|seq| Message::Grid {
            seq,
            grid_id,
            nu,
            nv,
            order: ScanOrder::Raster,
            serial: None,
        })?;
        let interval = (rate > 0.0).then(|| Duration::from_secs_f64(1.0 / rate));
        let mut next = Instant::now();
        let mut sent = 0u32;
        for k in 0..scan.nu * scan.nv {
            let (i, j) = ScanOrder::Raster.node(k, scan.nv);
            if let Some(xyz) = scan.get(i, j) {
                let (i, j) = (i as u32, j as u32);
                self.send(|seq| Message::Point {
                    seq,
                    grid_id,
                    i,
                    j,
                    xyz,
                    probe_dir: None,
                })?;
                sent += 1;
            }
            if let Some(iv) = interval {
                next += iv;
                self.pace_until(next)?;
            }
        }
        self.send(|seq| Message::End {
            seq,
            grid_id,
            n_points: sent,
        })?;
        tracing::info!(grid_id, points = sent, "grid sent");
        Ok(())
    }

    /// Heartbeats (one at once, then every [`HEARTBEAT`]) for `dur`.
    fn idle(&mut self, dur: Duration) -> io::Result<()> {
        let end = Instant::now() + dur;
        let mut next_hb = Instant::now();
        while Instant::now() < end {
            if Instant::now() >= next_hb {
                self.send(|seq| Message::Heartbeat {
                    seq,
                    state: DeviceState::Idle,
                })?;
                next_hb = Instant::now() + HEARTBEAT;
            }
            self.pace_until(Instant::now() + Duration::from_millis(5))?;
        }
        Ok(())
    }

    /// Serves the host until `next`.
    fn pace_until(&mut self, next: Instant) -> io::Result<()> {
        loop {
            self.service_host()?;
            let left = next.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(());
            }
            std::thread::sleep(left.min(Duration::from_millis(2)));
        }
    }

    /// Assigns the next SEQ, keeps the message for resending and writes it,
    /// first waiting while [`RING`] messages are unacknowledged.
    fn send(&mut self, make: impl FnOnce(u32) -> Message) -> io::Result<()> {
        while self.ring.len() >= RING {
            self.pace_until(Instant::now() + Duration::from_millis(2))?;
        }
        self.seq = self.seq.wrapping_add(1);
        let msg = make(self.seq);
        let line = msg.encode();
        self.ring.push_back((self.seq, msg));
        self.write_all(line.as_bytes())?;
        self.service_host()
    }

    /// Drops what the host acknowledged and resends what it asked for.
    fn service_host(&mut self) -> io::Result<()> {
        if self.is_stopped() {
            return Err(stopped());
        }
        let (acked, nak) = match self.host.lock() {
            Ok(mut h) => (h.acked, h.nak.take()),
            Err(_) => return Ok(()),
        };
        while self.ring.front().is_some_and(|(s, _)| *s <= acked) {
            self.ring.pop_front();
        }
        let Some(from) = nak else {
            return Ok(());
        };
        let resend: Vec<String> = self
            .ring
            .iter()
            .filter(|(s, _)| *s >= from)
            .map(|(_, m)| m.encode())
            .collect();
        tracing::debug!(from, count = resend.len(), "resending on NAK");
        resend
            .iter()
            .try_for_each(|line| self.write_all(line.as_bytes()))
    }

    /// Writes all of `bytes`, waiting while the host has not read the line
    /// empty (the host's acknowledgements are read meanwhile by the reader).
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        let mut off = 0;
        while off < bytes.len() {
            if self.is_stopped() {
                return Err(stopped());
            }
            match self.master.write(&bytes[off..]) {
                Ok(n) => off += n,
                Err(e)
                    if e.kind() == io::ErrorKind::TimedOut
                        || e.kind() == io::ErrorKind::WouldBlock => {}
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }
}

/// One line from the host: `$ACK` and `$NAK` update what the device knows.
fn host_line(c: Chunk<'_>, host: &Mutex<HostState>) {
    if let Chunk::Line(l) = c {
        if let (Ok(m), Ok(mut h)) = (parse_host_line(l), host.lock()) {
            match m {
                HostMessage::Ack(s) => h.acked = h.acked.max(s),
                HostMessage::Nak(s) => h.nak = Some(h.nak.map_or(s, |o| o.min(s))),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::cmml::parse_line;

    /// The host's end: the slave behind the link, read line by line.
    struct Host {
        port: TTYPort,
        splitter: LineSplitter,
        lines: VecDeque<Message>,
    }

    impl Host {
        fn open(link: &std::path::Path) -> Host {
            let port = serialport::new(link.to_string_lossy(), 115_200)
                .timeout(Duration::from_millis(50))
                .open_native()
                .unwrap();
            Host {
                port,
                splitter: LineSplitter::new(),
                lines: VecDeque::new(),
            }
        }

        /// The next message, skipping heartbeats; panics after 10 s.
        fn next(&mut self) -> Message {
            let deadline = Instant::now() + Duration::from_secs(10);
            loop {
                while let Some(m) = self.lines.pop_front() {
                    if !matches!(m, Message::Heartbeat { .. }) {
                        return m;
                    }
                }
                assert!(Instant::now() < deadline, "no message from the device");
                let mut buf = [0u8; 512];
                if let Ok(n) = self.port.read(&mut buf) {
                    let lines = &mut self.lines;
                    self.splitter.feed(&buf[..n], |c| {
                        if let Chunk::Line(l) = c {
                            lines.push_back(parse_line(l).unwrap());
                        }
                    });
                }
            }
        }

        fn say(&mut self, line: &str) {
            self.port.write_all(line.as_bytes()).unwrap();
        }
    }

    fn link(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("freeformd-device-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(name)
    }

    fn two_by_two() -> Scan {
        let mut s = Scan::new(2, 2);
        for k in 0..4 {
            s.set(k / 2, k % 2, [k as f64, 0.5, -1.0]);
        }
        s
    }

    fn options(link: PathBuf) -> DeviceOptions {
        DeviceOptions {
            first_grid_id: 7,
            rate: 0.0,
            idle: Duration::from_millis(10),
            link,
        }
    }

    #[test]
    fn the_device_says_hello_and_streams_each_scan_as_grid_points_and_end() {
        let link = link("stream.pty");
        let dev = CmmlDevice::start(vec![two_by_two(); 2], options(link.clone())).unwrap();
        let mut host = Host::open(&link);
        assert!(
            matches!(host.next(), Message::Hello { seq: 1, ref device_id, ref units, resume_grid: None, .. } if device_id == DEVICE_ID && units == "mm")
        );
        for grid in [7, 8] {
            assert!(
                matches!(host.next(), Message::Grid { grid_id, nu: 2, nv: 2, .. } if grid_id == grid)
            );
            for k in 0..4u32 {
                let m = host.next();
                assert!(
                    matches!(m, Message::Point { grid_id, i, j, xyz, .. } if grid_id == grid && (i, j) == (k / 2, k % 2) && xyz == [f64::from(k), 0.5, -1.0]),
                    "{m:?}"
                );
            }
            assert!(
                matches!(host.next(), Message::End { grid_id, n_points: 4, .. } if grid_id == grid)
            );
        }
        dev.stop().unwrap();
    }

    #[test]
    fn a_nak_has_the_device_send_again_from_that_seq() {
        let link = link("nak.pty");
        let dev = CmmlDevice::start(vec![two_by_two()], options(link.clone())).unwrap();
        let mut host = Host::open(&link);
        let seqs: Vec<u32> = (0..7).map(|_| host.next().seq()).collect();
        assert_eq!(seqs, [1, 2, 3, 4, 5, 6, 7]);
        host.say(&HostMessage::Nak(4).encode());
        let again: Vec<u32> = (0..4).map(|_| host.next().seq()).collect();
        assert_eq!(again, [4, 5, 6, 7]);
        dev.stop().unwrap();
    }
}

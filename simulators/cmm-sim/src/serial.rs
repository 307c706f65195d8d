//! The CMML/1 serial device: streams scans over a pseudo-terminal pair (or a
//! real serial device), optionally with host acknowledgements and a resend
//! ring, and injects the faults real lines and controllers produce.
//!
//! The device writes to the pty master; the host opens the slave path
//! (printed, or a stable symlink given by `link`). Every injected fault is
//! logged through `tracing` at DEBUG (one INFO line per grid counts them)
//! and recorded in [`SerialSim::injected`] so tests
//! can compare what the host saw with what was done.
//!
//! The daemon's `transport = "simulated"` runs its own device,
//! `freeformd::sim::device`: this one without faults, options or TCP (the
//! library carries only what the daemon runs). A change to how the device
//! side of CMML/1 behaves belongs in both.

pub use super::wire::TcpRole;
use super::wire::Wire;
use freeformd::protocol::cmml::{
    parse_host_line, Chunk, DeviceState, HostMessage, LineSplitter, Message, ScanOrder, Units,
};
use freeformd::scan::Scan;
use freeformd::sim::Rng;
use std::collections::VecDeque;
use std::io::{self, Read};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Fault probabilities (per message) and scheduled events (by point index
/// across the whole session, counting from 0).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SerialFaults {
    /// Random bytes before a line.
    pub garbage: f64,
    /// A line with a wrong checksum (the message is resent only on NAK).
    pub bad_crc: f64,
    /// A line cut short (no checksum, no end of line).
    pub truncated: f64,
    /// A line longer than the 200-byte limit.
    pub overlong: f64,
    /// A point that is never sent (a SEQ gap the host must notice).
    pub drop: f64,
    /// A point sent twice with the same seq (a resend).
    pub duplicate_same: f64,
    /// An extra point for an already sent node with different coordinates.
    pub duplicate_different: f64,
    /// A sequence number skipped (no message has it).
    pub seq_gap: f64,
    /// Points within each scan in random order (seq stays sequential).
    pub out_of_order: bool,
    /// Stall for the given time before sending point k.
    pub stall: Option<(usize, Duration)>,
    /// Close the port before point k, reopen after 1 s (TCP: close the
    /// connection and take the next one).
    pub hangup_at: Option<usize>,
    /// TCP only: before point k the peer vanishes without closing (a
    /// half-open connection) until the host gives the connection up.
    pub half_open_at: Option<usize>,
    /// Reboot before point k: HELLO (SEQ back to 1) with resume_grid.
    pub reboot_at: Option<usize>,
}

/// Faults of the device's firmware rather than of the line, by point index
/// across the session (counting from 0). Kept apart from [`SerialFaults`]
/// so the `cmm-sim` command line, which lists those, is unchanged.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SerialDeviceFaults {
    /// Before point k, one CRC-valid heartbeat carrying this SEQ; the
    /// device's own numbering goes on as if it had not been sent.
    pub wild_seq: Option<(usize, u32)>,
    /// Before point k the device numbers on from this SEQ, without a HELLO
    /// (a firmware that resets or jumps its counter).
    pub renumber: Option<(usize, u32)>,
}

/// Holds the device before point k (across the session, from 0) until the
/// flag is set: a test's way to act at a known point of a scan.
#[derive(Clone, Debug)]
pub struct Hold {
    pub before_point: usize,
    pub release: Arc<AtomicBool>,
}

/// How the device behaves.
#[derive(Clone, Debug)]
pub struct SerialOptions {
    pub device_id: String,
    pub first_grid_id: u32,
    pub order: ScanOrder,
    /// Points per second (0 = as fast as the line takes them).
    pub rate: f64,
    /// Idle time between scans.
    pub idle: Duration,
    pub heartbeat: Duration,
    /// Honour `$ACK`/`$NAK` and keep a resend ring.
    pub acks: bool,
    /// Resend ring size (messages); with acks the device stops producing
    /// when this many messages are unacknowledged.
    pub ring: usize,
    /// Keep serving heartbeats after the last scan until stopped.
    pub linger: bool,
    /// A stable symlink to the current slave path.
    pub link: Option<PathBuf>,
    pub faults: SerialFaults,
    pub device_faults: SerialDeviceFaults,
    /// The units HELLO declares (`mm` by default); with `in` or `inch` the
    /// points are sent divided by 25.4, any other word is sent as is (a
    /// device the host must refuse).
    pub units: String,
    pub hold: Option<Hold>,
    pub seed: u64,
    /// The part serials GRID carries, one per scan in turn (none: GRID
    /// has no serial field).
    pub serials: Vec<String>,
}

impl Default for SerialOptions {
    fn default() -> Self {
        SerialOptions {
            device_id: "CMM01".into(),
            first_grid_id: 1,
            order: ScanOrder::Raster,
            rate: 0.0,
            idle: Duration::from_millis(200),
            heartbeat: Duration::from_secs(5),
            acks: false,
            ring: 4096,
            linger: false,
            link: None,
            faults: SerialFaults::default(),
            device_faults: SerialDeviceFaults::default(),
            units: "mm".into(),
            hold: None,
            seed: 1,
            serials: Vec::new(),
        }
    }
}

/// One injected fault.
#[derive(Clone, Debug, PartialEq)]
pub struct Injected {
    pub kind: &'static str,
    pub seq: u32,
    /// Point (i, j) concerned, if any.
    pub node: Option<(u32, u32)>,
    /// Drawn on a heartbeat: between grids, so no grid's counters see it.
    pub on_heartbeat: bool,
}

#[derive(Default)]
struct HostState {
    acked: u32,
    nak: Option<u32>,
}

/// A running simulated serial device.
pub struct SerialSim {
    /// The listening address of a TCP device (`TcpRole::Listen`).
    pub addr: Option<std::net::SocketAddr>,
    host: Arc<Mutex<HostState>>,
    sent: Arc<AtomicU32>,
    path: Arc<Mutex<PathBuf>>,
    stop: Arc<AtomicBool>,
    injected: Arc<Mutex<Vec<Injected>>>,
    handle: Option<JoinHandle<io::Result<()>>>,
}

/// The scans a device plays, in order.
type Scans = Box<dyn Iterator<Item = Scan> + Send>;

impl SerialSim {
    /// Opens a pty pair and starts streaming `scans` in a thread. The scans
    /// are taken one at a time, so an endless device is a lazy iterator,
    /// not a thousand lattices made up front.
    pub fn start<I>(scans: I, opts: SerialOptions) -> io::Result<SerialSim>
    where
        I: IntoIterator<Item = Scan>,
        I::IntoIter: Send + 'static,
    {
        let (wire, path) = Wire::pty(opts.link.as_deref())?;
        Self::start_on(Box::new(scans.into_iter()), opts, wire, path, None)
    }

    /// Serves the line over TCP, as a serial device server would: listening
    /// for the host or connecting to it.
    pub fn start_tcp<I>(scans: I, opts: SerialOptions, role: TcpRole) -> io::Result<SerialSim>
    where
        I: IntoIterator<Item = Scan>,
        I::IntoIter: Send + 'static,
    {
        let (wire, addr) = Wire::tcp(role)?;
        Self::start_on(
            Box::new(scans.into_iter()),
            opts,
            wire,
            PathBuf::new(),
            addr,
        )
    }

    fn start_on(
        scans: Scans,
        opts: SerialOptions,
        wire: Wire,
        path: PathBuf,
        addr: Option<std::net::SocketAddr>,
    ) -> io::Result<SerialSim> {
        let path = Arc::new(Mutex::new(path));
        let stop = Arc::new(AtomicBool::new(false));
        let injected = Arc::new(Mutex::new(Vec::new()));
        let host = Arc::new(Mutex::new(HostState::default()));
        let sent = Arc::new(AtomicU32::new(0));
        let mut dev = Device {
            sent: sent.clone(),
            opts,
            wire,
            path: path.clone(),
            stop: stop.clone(),
            injected: injected.clone(),
            host: host.clone(),
            reader: None,
            seq: 0,
            ring: VecDeque::new(),
            rng: Rng::new(0),
        };
        dev.rng = Rng::new(dev.opts.seed);
        let handle = std::thread::Builder::new()
            .name("cmm-sim-serial".into())
            .spawn(move || dev.run(scans))?;
        Ok(SerialSim {
            addr,
            host,
            sent,
            path,
            stop,
            injected,
            handle: Some(handle),
        })
    }

    /// The path the host opens (the symlink when one was asked for).
    pub fn path(&self) -> PathBuf {
        self.path.lock().map(|p| p.clone()).unwrap_or_default()
    }

    pub fn injected(&self) -> Vec<Injected> {
        self.injected.lock().map(|v| v.clone()).unwrap_or_default()
    }

    /// The SEQ of the last message the device has written (first copies;
    /// resends do not count).
    pub fn sent(&self) -> u32 {
        self.sent.load(Ordering::SeqCst)
    }

    /// The highest SEQ the host has acknowledged (`$ACK`) so far.
    pub fn acked(&self) -> u32 {
        self.host.lock().map(|h| h.acked).unwrap_or(0)
    }

    /// Whether the device has finished its scans (and, with acks, had all
    /// of them acknowledged).
    pub fn is_finished(&self) -> bool {
        self.handle.as_ref().is_none_or(|h| h.is_finished())
    }

    /// Waits for the device to finish.
    pub fn join(mut self) -> io::Result<()> {
        match self.handle.take() {
            Some(h) => h
                .join()
                .unwrap_or_else(|_| Err(io::Error::other("simulator thread panicked"))),
            None => Ok(()),
        }
    }

    /// Stops the device and closes the port.
    pub fn stop(mut self) -> io::Result<()> {
        self.stop.store(true, Ordering::SeqCst);
        match self.handle.take() {
            Some(h) => h
                .join()
                .unwrap_or_else(|_| Err(io::Error::other("simulator thread panicked"))),
            None => Ok(()),
        }
    }
}

impl Drop for SerialSim {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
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

struct Device {
    sent: Arc<AtomicU32>,
    opts: SerialOptions,
    wire: Wire,
    path: Arc<Mutex<PathBuf>>,
    stop: Arc<AtomicBool>,
    injected: Arc<Mutex<Vec<Injected>>>,
    host: Arc<Mutex<HostState>>,
    reader: Option<(JoinHandle<()>, Arc<AtomicBool>)>,
    seq: u32,
    /// Sent messages not yet acknowledged (all recent ones without acks).
    ring: VecDeque<(u32, Message)>,
    rng: Rng,
}

impl Device {
    fn stopped(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }

    fn inject(&self, kind: &'static str, seq: u32, node: Option<(u32, u32)>) {
        self.inject_on(kind, seq, node, false);
    }

    fn inject_on(
        &self,
        kind: &'static str,
        seq: u32,
        node: Option<(u32, u32)>,
        on_heartbeat: bool,
    ) {
        tracing::debug!(kind, seq, ?node, on_heartbeat, "injected fault");
        if let Ok(mut v) = self.injected.lock() {
            v.push(Injected {
                kind,
                seq,
                node,
                on_heartbeat,
            });
        }
    }

    fn start_reader(&mut self) -> io::Result<()> {
        let (mut port, closed) = self.wire.reader()?;
        let host = self.host.clone();
        let quit = Arc::new(AtomicBool::new(false));
        let q = quit.clone();
        let handle = std::thread::spawn(move || {
            let mut splitter = LineSplitter::new();
            let mut buf = [0u8; 512];
            while !q.load(Ordering::SeqCst) {
                match port.read(&mut buf) {
                    Ok(0) if closed.is_some() => break,
                    Ok(0) => std::thread::sleep(Duration::from_millis(10)),
                    Ok(n) => splitter.feed(&buf[..n], |c| host_line(c, &host)),
                    Err(e)
                        if e.kind() == io::ErrorKind::TimedOut
                            || e.kind() == io::ErrorKind::WouldBlock => {}
                    Err(_) if closed.is_some() => break,
                    Err(_) => std::thread::sleep(Duration::from_millis(20)),
                }
            }
            // The host closed the TCP connection (or it failed).
            if let Some(c) = closed {
                c.store(true, Ordering::SeqCst);
            }
        });
        self.reader = Some((handle, quit));
        Ok(())
    }

    fn stop_reader(&mut self) {
        if let Some((h, q)) = self.reader.take() {
            q.store(true, Ordering::SeqCst);
            let _ = h.join();
        }
    }

    /// Writes raw bytes, waiting while the line is full.
    fn write_raw(&mut self, bytes: &[u8]) -> io::Result<()> {
        let mut off = 0;
        while off < bytes.len() {
            if self.stopped() {
                return Err(io::Error::new(io::ErrorKind::Interrupted, "stopped"));
            }
            match self.wire.write(&bytes[off..]) {
                Ok(n) => off += n,
                Err(e)
                    if e.kind() == io::ErrorKind::TimedOut
                        || e.kind() == io::ErrorKind::WouldBlock =>
                {
                    self.service_host()?;
                }
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }

    /// Handles acknowledgements and resend requests.
    fn service_host(&mut self) -> io::Result<()> {
        if self.wire.needs_connection() {
            self.reconnect()?;
        }
        if !self.opts.acks || self.wire.is_silent() {
            return Ok(());
        }
        let (acked, nak) = match self.host.lock() {
            Ok(mut h) => (h.acked, h.nak.take()),
            Err(_) => return Ok(()),
        };
        while self.ring.front().is_some_and(|(s, _)| *s <= acked) {
            self.ring.pop_front();
        }
        if let Some(from) = nak {
            let resend: Vec<String> = self
                .ring
                .iter()
                .filter(|(s, _)| *s >= from)
                .map(|(_, m)| m.encode())
                .collect();
            tracing::debug!(from, count = resend.len(), "resending on NAK");
            for line in resend {
                let mut off = 0;
                let bytes = line.as_bytes();
                while off < bytes.len() {
                    match self.wire.write(&bytes[off..]) {
                        Ok(n) => off += n,
                        Err(e) if e.kind() == io::ErrorKind::TimedOut => {
                            if self.stopped() {
                                return Ok(());
                            }
                        }
                        Err(e) => return Err(e),
                    }
                }
            }
        }
        Ok(())
    }

    fn next_seq(&mut self) -> u32 {
        self.seq = self.seq.wrapping_add(1);
        self.seq
    }

    /// Assigns the next seq, stores the message for resending and writes it
    /// (with any faults drawn for it).
    fn send(&mut self, make: impl FnOnce(u32) -> Message) -> io::Result<u32> {
        self.flow_control()?;
        let f = self.opts.faults.clone();
        let skipped = (f.seq_gap > 0.0 && self.rng.uniform() < f.seq_gap).then(|| self.next_seq());
        let seq = self.next_seq();
        let msg = make(seq);
        let node = match &msg {
            Message::Point { i, j, .. } => Some((*i, *j)),
            _ => None,
        };
        let hb = matches!(msg, Message::Heartbeat { .. });
        if let Some(skipped) = skipped {
            self.inject_on("seq_gap", skipped, None, hb);
        }
        self.ring.push_back((seq, msg.clone()));
        if !self.opts.acks && self.ring.len() > self.opts.ring {
            self.ring.pop_front();
        }
        if node.is_some() && f.drop > 0.0 && self.rng.uniform() < f.drop {
            self.inject("drop", seq, node);
            return Ok(seq);
        }
        self.garbage(seq, node, hb)?;
        let line = self.damage(msg.encode(), seq, node, hb);
        self.write_raw(line.as_bytes())?;
        self.sent.store(seq, Ordering::SeqCst);
        self.duplicates(&msg, seq)?;
        self.service_host()?;
        Ok(seq)
    }

    /// With acks, never hold more than `ring` unacknowledged messages.
    fn flow_control(&mut self) -> io::Result<()> {
        while self.opts.acks && self.ring.len() >= self.opts.ring {
            self.service_host()?;
            if self.stopped() {
                return Err(io::Error::new(io::ErrorKind::Interrupted, "stopped"));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        Ok(())
    }

    /// Random bytes before a line, sometimes.
    fn garbage(&mut self, seq: u32, node: Option<(u32, u32)>, hb: bool) -> io::Result<()> {
        let p = self.opts.faults.garbage;
        if !(p > 0.0 && self.rng.uniform() < p) {
            return Ok(());
        }
        let n = 1 + (self.rng.next_u64() % 20) as usize;
        // Anything but '$', which would start a line.
        let junk: Vec<u8> = (0..n)
            .map(|_| (self.rng.next_u64() % 255) as u8)
            .map(|b| if b == b'$' { b'#' } else { b })
            .collect();
        self.inject_on("garbage", seq, node, hb);
        self.write_raw(&junk)
    }

    /// The line as the faults leave it: a wrong checksum, cut short, or
    /// replaced by an over-long one (at most one of them).
    fn damage(&mut self, mut line: String, seq: u32, node: Option<(u32, u32)>, hb: bool) -> String {
        let f = self.opts.faults.clone();
        if f.bad_crc > 0.0 && self.rng.uniform() < f.bad_crc {
            let k = line.len() - 3; // last hex digit before \r\n
            let c = line.as_bytes()[k];
            let flipped = if c == b'0' { '1' } else { '0' };
            line.replace_range(k..k + 1, &flipped.to_string());
            self.inject_on("bad_crc", seq, node, hb);
        } else if f.truncated > 0.0 && self.rng.uniform() < f.truncated {
            let cut = 1 + (self.rng.next_u64() as usize) % (line.len() - 3);
            line.truncate(cut);
            self.inject_on("truncated", seq, node, hb);
        } else if f.overlong > 0.0 && self.rng.uniform() < f.overlong {
            line = format!("${}*0000\r\n", "9".repeat(250));
            self.inject_on("overlong", seq, node, hb);
        }
        line
    }

    /// A point sent again under its own seq, or an extra point for the same
    /// node with other coordinates under a new seq, sometimes.
    fn duplicates(&mut self, msg: &Message, seq: u32) -> io::Result<()> {
        let Message::Point {
            grid_id, i, j, xyz, ..
        } = *msg
        else {
            return Ok(());
        };
        let f = self.opts.faults.clone();
        if f.duplicate_same > 0.0 && self.rng.uniform() < f.duplicate_same {
            self.inject("duplicate_same", seq, Some((i, j)));
            self.write_raw(msg.encode().as_bytes())?;
        }
        if f.duplicate_different > 0.0 && self.rng.uniform() < f.duplicate_different {
            let dup_seq = self.next_seq();
            let moved = Message::Point {
                seq: dup_seq,
                grid_id,
                i,
                j,
                xyz: [xyz[0], xyz[1], xyz[2] + 0.5],
                probe_dir: None,
            };
            self.ring.push_back((dup_seq, moved.clone()));
            self.inject("duplicate_different", dup_seq, Some((i, j)));
            self.write_raw(moved.encode().as_bytes())?;
        }
        Ok(())
    }

    /// Millimetres per unit of what the device sends (1 unless it declares
    /// inches).
    fn mm_per_unit(&self) -> f64 {
        Units::parse(&self.opts.units).map_or(1.0, Units::mm_per_unit)
    }

    fn hello(&mut self, resume: Option<u32>) -> io::Result<()> {
        self.seq = 0;
        self.ring.clear();
        let id = self.opts.device_id.clone();
        let units = self.opts.units.clone();
        self.send(|seq| Message::Hello {
            seq,
            proto: 1,
            device_id: id,
            units,
            resume_grid: resume,
        })?;
        Ok(())
    }

    fn hang_up(&mut self) -> io::Result<()> {
        tracing::debug!("hang-up: stopping the reader");
        self.stop_reader();
        tracing::debug!("hang-up: closing the port");
        if let Some(path) = self.wire.reopen_pty(self.opts.link.as_deref())? {
            if let Ok(mut p) = self.path.lock() {
                *p = path;
            }
            tracing::debug!(path = ?self.path.lock().map(|p| p.clone()).ok(), "hang-up: new port open");
            return self.start_reader();
        }
        self.wire.drop_connection();
        self.reconnect()
    }

    /// Takes the next TCP connection (the last one was closed or lost).
    fn reconnect(&mut self) -> io::Result<()> {
        self.stop_reader();
        // A NAK of the old connection is superseded by the host's first
        // line on the new one.
        if let Ok(mut h) = self.host.lock() {
            h.nak = None;
        }
        self.wire.drop_connection();
        self.wire.connect(&self.stop)?;
        self.start_reader()
    }

    fn idle(&mut self, dur: Duration) -> io::Result<()> {
        let end = Instant::now() + dur;
        let mut next_hb = Instant::now();
        while Instant::now() < end && !self.stopped() {
            if Instant::now() >= next_hb {
                self.send(|seq| Message::Heartbeat {
                    seq,
                    state: DeviceState::Idle,
                })?;
                next_hb = Instant::now() + self.opts.heartbeat;
            }
            self.service_host()?;
            std::thread::sleep(Duration::from_millis(5));
        }
        Ok(())
    }

    fn run(mut self, scans: Scans) -> io::Result<()> {
        let result = self
            .wire
            .connect(&self.stop)
            .and_then(|()| self.start_reader())
            .and_then(|()| self.session(scans));
        self.stop_reader();
        match result {
            Err(e) if e.kind() == io::ErrorKind::Interrupted => Ok(()),
            r => r,
        }
    }

    fn session(&mut self, scans: Scans) -> io::Result<()> {
        self.hello(None)?;
        let mut point_index = 0usize;
        for (n, scan) in scans.enumerate() {
            let grid_id = self.opts.first_grid_id + n as u32;
            if !self.scan(grid_id, &scan, &mut point_index)? {
                return Ok(());
            }
            self.idle(self.opts.idle)?;
        }
        self.wait_for_acks()?;
        while self.opts.linger && !self.stopped() {
            self.idle(self.opts.heartbeat)?;
        }
        Ok(())
    }

    /// Streams one scan: GRID, its points (with the scheduled faults), END.
    /// `false` when stopped on the way.
    fn scan(&mut self, grid_id: u32, scan: &Scan, point_index: &mut usize) -> io::Result<bool> {
        let (nu, nv) = (scan.nu as u32, scan.nv as u32);
        let order = self.opts.order;
        let serials = &self.opts.serials;
        let serial = (!serials.is_empty()).then(|| {
            let k = grid_id.wrapping_sub(self.opts.first_grid_id) as usize;
            serials[k % serials.len()].clone()
        });
        self.send(|seq| Message::Grid {
            seq,
            grid_id,
            nu,
            nv,
            order,
            serial: serial.clone(),
        })?;
        let faults_before = self.injected.lock().map_or(0, |v| v.len());
        let nodes = self.visiting_order(scan);
        let interval =
            (self.opts.rate > 0.0).then(|| Duration::from_secs_f64(1.0 / self.opts.rate));
        let scale = self.mm_per_unit();
        let mut sent = 0u32;
        let mut next = Instant::now();
        for &(i, j) in &nodes {
            if self.stopped() {
                return Ok(false);
            }
            if self.before_point(*point_index, grid_id)? {
                next = Instant::now();
            }
            *point_index += 1;
            if let Some(p) = scan.get(i, j) {
                let (iu, ju) = (i as u32, j as u32);
                let xyz = p.map(|x| if scale == 1.0 { x } else { x / scale });
                self.send(|seq| Message::Point {
                    seq,
                    grid_id,
                    i: iu,
                    j: ju,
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
        let n_points = if self.opts.acks {
            scan.measured() as u32
        } else {
            sent
        };
        self.send(|seq| Message::End {
            seq,
            grid_id,
            n_points,
        })?;
        let faults = self.faults_since(faults_before);
        tracing::info!(grid_id, points = sent, faults = %faults, "grid sent");
        Ok(true)
    }

    /// The faults injected since the `from`-th, counted by kind, e.g.
    /// "drop 2, bad_crc 1" ("none" when there were none): the one INFO line
    /// per grid (each fault itself is logged at DEBUG).
    fn faults_since(&self, from: usize) -> String {
        let mut counts: Vec<(&'static str, usize)> = Vec::new();
        if let Ok(v) = self.injected.lock() {
            for i in v.iter().skip(from) {
                match counts.iter_mut().find(|(k, _)| *k == i.kind) {
                    Some((_, n)) => *n += 1,
                    None => counts.push((i.kind, 1)),
                }
            }
        }
        if counts.is_empty() {
            return "none".into();
        }
        let parts: Vec<String> = counts.iter().map(|(k, n)| format!("{k} {n}")).collect();
        parts.join(", ")
    }

    /// The lattice nodes in the order they are probed (shuffled with the
    /// out-of-order fault).
    fn visiting_order(&mut self, scan: &Scan) -> Vec<(usize, usize)> {
        let order = self.opts.order;
        let mut nodes: Vec<(usize, usize)> = (0..scan.nu * scan.nv)
            .map(|k| order.node(k, scan.nv))
            .collect();
        if self.opts.faults.out_of_order {
            for k in (1..nodes.len()).rev() {
                let r = (self.rng.next_u64() % (k as u64 + 1)) as usize;
                nodes.swap(k, r);
            }
            self.inject("out_of_order", self.seq, None);
        }
        nodes
    }

    /// Serves the host until `next`.
    fn pace_until(&mut self, next: Instant) -> io::Result<()> {
        while Instant::now() < next {
            self.service_host()?;
            let left = next.saturating_duration_since(Instant::now());
            std::thread::sleep(left.min(Duration::from_millis(2)));
        }
        Ok(())
    }

    /// The faults and holds scheduled before point `k`; `true` when the
    /// device paused (the pacing starts again).
    fn before_point(&mut self, k: usize, grid_id: u32) -> io::Result<bool> {
        let f = self.opts.faults.clone();
        let mut paused = false;
        if let Some(h) = self.opts.hold.clone().filter(|h| h.before_point == k) {
            self.inject("hold", self.seq, None);
            while !h.release.load(Ordering::SeqCst) && !self.stopped() {
                self.service_host()?;
                std::thread::sleep(Duration::from_millis(5));
            }
            paused = true;
        }
        if let Some((_, d)) = f.stall.filter(|(at, _)| *at == k) {
            self.inject("stall", self.seq, None);
            let end = Instant::now() + d;
            while Instant::now() < end && !self.stopped() {
                self.service_host()?;
                std::thread::sleep(Duration::from_millis(10));
            }
            paused = true;
        }
        if f.hangup_at == Some(k) {
            self.inject("hangup", self.seq, None);
            self.opts.faults.hangup_at = None;
            self.hang_up()?;
        }
        if f.half_open_at == Some(k) {
            self.inject("half_open", self.seq, None);
            self.opts.faults.half_open_at = None;
            self.wire.go_silent();
        }
        if f.reboot_at == Some(k) {
            self.inject("reboot", self.seq, None);
            self.opts.faults.reboot_at = None;
            self.reboot(grid_id)?;
        }
        self.firmware_faults(k)?;
        Ok(paused)
    }

    /// A wild SEQ or a renumbering scheduled before point `k`.
    fn firmware_faults(&mut self, k: usize) -> io::Result<()> {
        let d = self.opts.device_faults.clone();
        if let Some((_, wild)) = d.wild_seq.filter(|(at, _)| *at == k) {
            self.inject("wild_seq", wild, None);
            let hb = Message::Heartbeat {
                seq: wild,
                state: DeviceState::Measuring,
            };
            self.write_raw(hb.encode().as_bytes())?;
        }
        if let Some((_, from)) = d.renumber.filter(|(at, _)| *at == k) {
            self.inject("renumber", from, None);
            self.seq = from.wrapping_sub(1);
        }
        Ok(())
    }

    /// A reboot: HELLO (SEQ back to 1) resuming `grid_id`. Seqs restart, so
    /// the host cannot NAK what it missed: with acks the device re-sends,
    /// under new seqs, the grid's points still unacknowledged.
    fn reboot(&mut self, grid_id: u32) -> io::Result<()> {
        let pending: Vec<(u32, u32, [f64; 3])> = if self.opts.acks {
            self.service_host()?;
            self.ring
                .iter()
                .filter_map(|(_, m)| match m {
                    Message::Point {
                        grid_id: g,
                        i,
                        j,
                        xyz,
                        ..
                    } if *g == grid_id => Some((*i, *j, *xyz)),
                    _ => None,
                })
                .collect()
        } else {
            Vec::new()
        };
        self.hello(Some(grid_id))?;
        for (i, j, xyz) in pending {
            self.send(|seq| Message::Point {
                seq,
                grid_id,
                i,
                j,
                xyz,
                probe_dir: None,
            })?;
        }
        Ok(())
    }

    /// With acks, holds the session open until the host has everything
    /// (heartbeats stay in the ring, a resend must not leave seq gaps, but
    /// need no acknowledgement to finish).
    fn wait_for_acks(&mut self) -> io::Result<()> {
        let deadline = Instant::now() + Duration::from_secs(600);
        let unacked = |ring: &VecDeque<(u32, Message)>| {
            ring.iter()
                .any(|(_, m)| !matches!(m, Message::Heartbeat { .. }))
        };
        while self.opts.acks && unacked(&self.ring) && !self.stopped() && Instant::now() < deadline
        {
            self.idle(Duration::from_millis(50))?;
        }
        Ok(())
    }
}

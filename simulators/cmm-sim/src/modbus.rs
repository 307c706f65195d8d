//! The Modbus device: the register map of `freeformd::protocol::modbus_map`
//! served over Modbus TCP (tokio-modbus's server) and Modbus RTU over a pty
//! pair (a small RTU framer of our own on the pty master), with fault
//! injection: slow and missing replies, exception responses, a wrong word
//! order, and dropped connections.

use freeformd::protocol::cmml::ScanOrder;
use freeformd::protocol::modbus_map::{
    self as map, command, encode_u32, encode_window, holding, input, status, Record, WordOrder,
};
use freeformd::scan::Scan;
use freeformd::sim::Rng;
use std::collections::VecDeque;
use std::io;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Faults a Modbus line or controller produces.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ModbusFaults {
    /// Probability of a reply delayed by `slow_ms`.
    pub slow: f64,
    pub slow_ms: u64,
    /// Probability of a request left unanswered.
    pub missing: f64,
    /// Probability of an exception response (server device busy).
    pub exception: f64,
    /// Floats encoded in this order instead of the configured one.
    pub wrong_word_order: Option<WordOrder>,
    /// Drop every connection once, when this many points have been produced.
    pub hangup_after: Option<u32>,
}

/// Faults of the device's firmware rather than of the link. Kept apart
/// from [`ModbusFaults`] so the `cmm-sim` command line, which lists those,
/// is unchanged.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ModbusDeviceFaults {
    /// The point with this SEQ (counting from 1 across the session) is
    /// produced with x set to this value (NaN or an infinity).
    pub non_finite: Vec<(u32, f64)>,
    /// The first ACK_SEQ write of at least this value is lost: neither
    /// applied nor answered, as if the request never arrived.
    pub lost_ack_at: Option<u32>,
    /// GRID_ID changes with every read of the status block (a firmware that
    /// counts polls instead of scans).
    pub grid_id_every_poll: bool,
}

/// How the device behaves.
#[derive(Clone, Debug)]
pub struct ModbusOptions {
    pub device_id: u32,
    pub unit_id: u8,
    pub word_order: WordOrder,
    pub order: ScanOrder,
    pub first_grid_id: u32,
    /// Points per second (0 = as fast as the queue allows).
    pub rate: f64,
    /// Idle time after a grid is done and fully acknowledged.
    pub idle: Duration,
    /// Device queue of unacknowledged points.
    pub queue: usize,
    /// When the queue is full: drop points and set the overrun bit (true)
    /// or stop producing until acknowledged (false).
    pub overrun: bool,
    /// Wait for an ARM command before each scan.
    pub arm_required: bool,
    pub faults: ModbusFaults,
    pub device_faults: ModbusDeviceFaults,
    pub seed: u64,
    /// The part serials of the serial block (input 24..=39), one per scan
    /// in turn (none: the block reads as NUL).
    pub serials: Vec<String>,
}

impl Default for ModbusOptions {
    fn default() -> Self {
        ModbusOptions {
            device_id: 1,
            unit_id: 1,
            word_order: WordOrder::ABCD,
            order: ScanOrder::Raster,
            first_grid_id: 1,
            rate: 0.0,
            idle: Duration::from_millis(300),
            queue: 65536,
            overrun: false,
            arm_required: false,
            faults: ModbusFaults::default(),
            device_faults: ModbusDeviceFaults::default(),
            seed: 1,
            serials: Vec::new(),
        }
    }
}

/// A Modbus exception to answer with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Exception {
    IllegalFunction,
    IllegalDataAddress,
    IllegalDataValue,
    ServerDeviceBusy,
}

impl Exception {
    pub fn code(self) -> u8 {
        match self {
            Exception::IllegalFunction => 1,
            Exception::IllegalDataAddress => 2,
            Exception::IllegalDataValue => 3,
            Exception::ServerDeviceBusy => 6,
        }
    }
}

struct Current {
    grid_id: u32,
    scan: Scan,
    nodes: Vec<(usize, usize)>,
    next: usize,
    started: Instant,
}

/// The register-level device, independent of transport.
pub struct RegisterDevice {
    opts: ModbusOptions,
    scans: VecDeque<Scan>,
    next_grid_id: u32,
    current: Option<Current>,
    status: u16,
    fault_code: u16,
    started: Instant,
    grid_id: u32,
    nu: u16,
    nv: u16,
    /// The serial block of the current grid.
    serial: [u16; 16],
    produced: u32,
    acked: u32,
    queue: VecDeque<Record>,
    holding: [u16; holding::LEN as usize],
    last_token: u16,
    idle_since: Option<Instant>,
    armed: bool,
    hung_up: bool,
    /// GRID_IDs shown by the churn fault.
    grid_ids_shown: u32,
}

impl RegisterDevice {
    pub fn new(scans: Vec<Scan>, opts: ModbusOptions) -> RegisterDevice {
        RegisterDevice {
            next_grid_id: opts.first_grid_id,
            opts,
            scans: scans.into(),
            current: None,
            status: status::ONLINE,
            fault_code: 0,
            started: Instant::now(),
            grid_id: 0,
            nu: 0,
            nv: 0,
            serial: [0; 16],
            produced: 0,
            acked: 0,
            queue: VecDeque::new(),
            holding: [0; holding::LEN as usize],
            last_token: 0,
            idle_since: Some(Instant::now()),
            armed: false,
            hung_up: false,
            grid_ids_shown: 0,
        }
    }

    /// All scans produced and acknowledged.
    pub fn finished(&self) -> bool {
        self.scans.is_empty() && self.current.is_none() && self.acked == self.produced
    }

    /// Advances production to `now`.
    pub fn tick(&mut self, now: Instant) {
        if self.current.is_none() {
            self.maybe_start_grid(now);
            return;
        }
        self.produce(now);
        if self.current.is_none() && self.idle_since.is_none() && self.acked == self.produced {
            self.idle_since = Some(now);
        }
        if let Some(h) = self.opts.faults.hangup_after {
            if !self.hung_up && self.produced >= h {
                self.hung_up = true;
            }
        }
    }

    /// Starts the next scan once the host has everything, the idle time has
    /// passed and (if required) the host armed the device.
    fn maybe_start_grid(&mut self, now: Instant) {
        if self.idle_since.is_none() && self.acked == self.produced {
            // The host has everything: the idle time before the next grid starts now.
            self.idle_since = Some(now);
        }
        let idle_done = self
            .idle_since
            .is_some_and(|t| now.duration_since(t) >= self.opts.idle);
        let may_start =
            self.acked == self.produced && idle_done && (!self.opts.arm_required || self.armed);
        if !may_start {
            return;
        }
        let Some(scan) = self.scans.pop_front() else {
            return;
        };
        let grid_id = self.next_grid_id;
        self.next_grid_id += 1;
        let nodes: Vec<(usize, usize)> = (0..scan.nu * scan.nv)
            .map(|k| self.opts.order.node(k, scan.nv))
            .filter(|&(i, j)| scan.get(i, j).is_some())
            .collect();
        self.grid_id = grid_id;
        self.serial = self.serial_of(grid_id);
        self.nu = scan.nu as u16;
        self.nv = scan.nv as u16;
        self.status = (self.status | status::GRID_ACTIVE)
            & !(status::GRID_DONE | status::ABORTED | status::OVERRUN);
        self.armed = false;
        tracing::info!(grid_id, points = nodes.len(), "grid started");
        self.current = Some(Current {
            grid_id,
            scan,
            nodes,
            next: 0,
            started: now,
        });
    }

    /// Queues the points due by `now` (at `rate`, or all at once), as the
    /// queue allows; ends the grid after its last point.
    fn produce(&mut self, now: Instant) {
        let rate = self.opts.rate;
        let Some(cur) = self.current.as_mut() else {
            return;
        };
        let target = if rate > 0.0 {
            ((now.duration_since(cur.started).as_secs_f64() * rate) as usize).min(cur.nodes.len())
        } else {
            cur.nodes.len()
        };
        while cur.next < target {
            if self.queue.len() >= self.opts.queue {
                if !self.opts.overrun {
                    break;
                }
                self.status |= status::OVERRUN;
                tracing::debug!(kind = "overrun", seq = self.produced + 1, "injected fault");
                cur.next += 1;
                self.produced += 1;
                // The dropped point keeps its seq slot, so the stream
                // has a hole the host can see (PRODUCED advances).
                continue;
            }
            let (i, j) = cur.nodes[cur.next];
            let mut xyz = cur.scan.get(i, j).unwrap_or([0.0; 3]);
            self.produced += 1;
            let seq = self.produced;
            if let Some(&(_, x)) = self
                .opts
                .device_faults
                .non_finite
                .iter()
                .find(|(s, _)| *s == seq)
            {
                tracing::debug!(kind = "non_finite", seq, x, "injected fault");
                xyz[0] = x;
            }
            self.queue.push_back(Record {
                seq,
                i: i as u16,
                j: j as u16,
                xyz,
            });
            cur.next += 1;
        }
        if cur.next >= cur.nodes.len() {
            tracing::info!(grid_id = cur.grid_id, "grid done");
            self.status = (self.status & !status::GRID_ACTIVE) | status::GRID_DONE;
            self.current = None;
            self.idle_since = None;
        }
    }

    /// Whether the lost-ACK fault swallows this request (once).
    fn swallows(&mut self, req: &DeviceRequest) -> bool {
        let Some(at) = self.opts.device_faults.lost_ack_at else {
            return false;
        };
        let DeviceRequest::Write(a, v) = req else {
            return false;
        };
        if *a != holding::ACK_SEQ || v.len() < 2 || map::decode_u32([v[0], v[1]]) < at {
            return false;
        }
        self.opts.device_faults.lost_ack_at = None;
        tracing::debug!(
            kind = "lost_ack",
            ack = map::decode_u32([v[0], v[1]]),
            "injected fault"
        );
        true
    }

    /// The serial block of grid `grid_id`: its serial's bytes as they are
    /// (so a test can send one the host must refuse), NUL-padded.
    fn serial_of(&self, grid_id: u32) -> [u16; 16] {
        let s = &self.opts.serials;
        let mut b = [0u8; 32];
        if !s.is_empty() {
            let k = grid_id.wrapping_sub(self.opts.first_grid_id) as usize % s.len();
            for (d, c) in b.iter_mut().zip(s[k].bytes()) {
                *d = c;
            }
        }
        std::array::from_fn(|k| u16::from_be_bytes([b[2 * k], b[2 * k + 1]]))
    }

    fn input_image(&self, order: WordOrder) -> Vec<u16> {
        let mut r = vec![0u16; 216];
        r[input::MAGIC as usize] = map::MAGIC;
        r[input::PROTO as usize] = map::PROTO;
        r[2..4].copy_from_slice(&encode_u32(self.opts.device_id));
        r[4..8].copy_from_slice(&order.encode_f64(map::ENDIAN_PROBE_VALUE));
        r[input::STATUS as usize] = self.status;
        r[input::FAULT_CODE as usize] = self.fault_code;
        let hb = (self.started.elapsed().as_millis() / 500) as u32;
        r[10..12].copy_from_slice(&encode_u32(hb));
        r[12..14].copy_from_slice(&encode_u32(self.grid_id));
        r[input::NU as usize] = self.nu;
        r[input::NV as usize] = self.nv;
        r[16..18].copy_from_slice(&encode_u32(self.produced));
        r[18..20].copy_from_slice(&encode_u32(self.acked));
        r[input::AVAILABLE as usize] = self.queue.len().min(u16::MAX as usize) as u16;
        let at = input::PART_SERIAL as usize;
        r[at..at + 16].copy_from_slice(&self.serial);
        let recs: Vec<Record> = self
            .queue
            .iter()
            .take(map::RECORDS_PER_WINDOW)
            .copied()
            .collect();
        let w = encode_window(self.acked + 1, &recs, order);
        r[100..216].copy_from_slice(&w);
        r
    }

    /// FC04.
    pub fn read_input(&mut self, addr: u16, count: u16) -> Result<Vec<u16>, Exception> {
        self.tick(Instant::now());
        let order = self
            .opts
            .faults
            .wrong_word_order
            .unwrap_or(self.opts.word_order);
        let (a, n) = (addr as usize, count as usize);
        let in_status = a + n <= input::STATUS_BLOCK_LEN as usize;
        let in_window = a >= 100 && a + n <= 216;
        let serial =
            input::PART_SERIAL as usize..(input::PART_SERIAL + input::PART_SERIAL_LEN) as usize;
        let in_serial = a >= serial.start && a + n <= serial.end;
        if n == 0 || n > 125 || !(in_status || in_window || in_serial) {
            return Err(Exception::IllegalDataAddress);
        }
        if self.opts.device_faults.grid_id_every_poll && in_status && a + n > 13 {
            self.grid_id = self.grid_id.wrapping_add(1);
            self.grid_ids_shown += 1;
        }
        Ok(self.input_image(order)[a..a + n].to_vec())
    }

    /// FC03.
    pub fn read_holding(&self, addr: u16, count: u16) -> Result<Vec<u16>, Exception> {
        let (a, n) = (addr as usize, count as usize);
        if n == 0 || a + n > self.holding.len() {
            return Err(Exception::IllegalDataAddress);
        }
        Ok(self.holding[a..a + n].to_vec())
    }

    /// FC06 / FC16.
    pub fn write_holding(&mut self, addr: u16, values: &[u16]) -> Result<(), Exception> {
        let a = addr as usize;
        if values.is_empty() || a + values.len() > self.holding.len() {
            return Err(Exception::IllegalDataAddress);
        }
        self.holding[a..a + values.len()].copy_from_slice(values);
        let touches = |r: u16| (a..a + values.len()).contains(&(r as usize));
        if touches(holding::ACK_SEQ) || touches(holding::ACK_SEQ + 1) {
            let ack = map::decode_u32([self.holding[0], self.holding[1]]);
            if ack > self.produced {
                return Err(Exception::IllegalDataValue);
            }
            if ack > self.acked {
                self.acked = ack;
                while self.queue.front().is_some_and(|r| r.seq <= ack) {
                    self.queue.pop_front();
                }
            }
        }
        if touches(holding::COMMAND_TOKEN) && self.holding[3] != self.last_token {
            self.last_token = self.holding[3];
            match self.holding[2] {
                command::ARM => self.armed = true,
                command::ABORT => {
                    if let Some(cur) = self.current.take() {
                        tracing::info!(grid_id = cur.grid_id, "grid aborted by host");
                        self.status = (self.status & !status::GRID_ACTIVE) | status::ABORTED;
                        self.idle_since = None;
                    }
                }
                command::CLEAR_FAULT => {
                    self.status &= !status::FAULT;
                    self.fault_code = 0;
                }
                _ => return Err(Exception::IllegalDataValue),
            }
        }
        self.tick(Instant::now());
        Ok(())
    }
}

/// What the fault dice decided for one request.
enum Fate {
    Answer,
    Slow(Duration),
    Missing,
    Busy,
}

fn fate(f: &ModbusFaults, rng: &Mutex<Rng>) -> Fate {
    let Ok(mut r) = rng.lock() else {
        return Fate::Answer;
    };
    if f.missing > 0.0 && r.uniform() < f.missing {
        tracing::debug!(kind = "missing_reply", "injected fault");
        return Fate::Missing;
    }
    if f.exception > 0.0 && r.uniform() < f.exception {
        tracing::debug!(kind = "exception", "injected fault");
        return Fate::Busy;
    }
    if f.slow > 0.0 && r.uniform() < f.slow {
        tracing::debug!(kind = "slow_reply", ms = f.slow_ms, "injected fault");
        return Fate::Slow(Duration::from_millis(f.slow_ms));
    }
    Fate::Answer
}

/// Request as seen by the device.
pub enum DeviceRequest {
    ReadInput(u16, u16),
    ReadHolding(u16, u16),
    Write(u16, Vec<u16>),
    Other,
}

/// Reply.
pub enum DeviceReply {
    Registers(Vec<u16>),
    Written(u16, u16),
    WrittenSingle(u16, u16),
}

/// The device's answer to `req`; `Ok(None)` when the request is lost
/// (no reply at all).
fn handle(
    dev: &Mutex<RegisterDevice>,
    req: DeviceRequest,
) -> Result<Option<DeviceReply>, Exception> {
    let mut d = dev.lock().map_err(|_| Exception::ServerDeviceBusy)?;
    if d.swallows(&req) {
        return Ok(None);
    }
    answer(&mut d, req).map(Some)
}

fn answer(d: &mut RegisterDevice, req: DeviceRequest) -> Result<DeviceReply, Exception> {
    match req {
        DeviceRequest::ReadInput(a, n) => d.read_input(a, n).map(DeviceReply::Registers),
        DeviceRequest::ReadHolding(a, n) => d.read_holding(a, n).map(DeviceReply::Registers),
        DeviceRequest::Write(a, v) => {
            d.write_holding(a, &v)?;
            Ok(if v.len() == 1 {
                DeviceReply::WrittenSingle(a, v[0])
            } else {
                DeviceReply::Written(a, v.len() as u16)
            })
        }
        DeviceRequest::Other => Err(Exception::IllegalFunction),
    }
}

/// tokio-modbus service over the shared device.
#[derive(Clone)]
struct TcpService {
    dev: Arc<Mutex<RegisterDevice>>,
    faults: ModbusFaults,
    rng: Arc<Mutex<Rng>>,
    unit_id: u8,
}

impl tokio_modbus::server::Service for TcpService {
    type Request = tokio_modbus::SlaveRequest<'static>;
    type Response = Option<tokio_modbus::Response>;
    type Exception = tokio_modbus::ExceptionCode;
    type Future = std::pin::Pin<
        Box<dyn std::future::Future<Output = Result<Self::Response, Self::Exception>> + Send>,
    >;

    fn call(&self, req: Self::Request) -> Self::Future {
        use tokio_modbus::{ExceptionCode, Request, Response};
        let dev = self.dev.clone();
        let fate = fate(&self.faults, &self.rng);
        // Unit 0 is broadcast on RTU; on TCP accept our unit and 0xFF.
        let ours = req.slave == self.unit_id || req.slave == 0xFF;
        Box::pin(async move {
            let delay = match fate {
                Fate::Missing => return Ok(None),
                Fate::Busy => return Err(ExceptionCode::ServerDeviceBusy),
                Fate::Slow(d) => Some(d),
                Fate::Answer => None,
            };
            if !ours {
                return Ok(None);
            }
            if let Some(d) = delay {
                tokio::time::sleep(d).await;
            }
            let dreq = match req.request {
                Request::ReadInputRegisters(a, n) => DeviceRequest::ReadInput(a, n),
                Request::ReadHoldingRegisters(a, n) => DeviceRequest::ReadHolding(a, n),
                Request::WriteSingleRegister(a, v) => DeviceRequest::Write(a, vec![v]),
                Request::WriteMultipleRegisters(a, v) => DeviceRequest::Write(a, v.into_owned()),
                _ => DeviceRequest::Other,
            };
            let is_input = matches!(dreq, DeviceRequest::ReadInput(..));
            match handle(&dev, dreq) {
                Ok(None) => Ok(None),
                Ok(Some(DeviceReply::Registers(r))) if is_input => {
                    Ok(Some(Response::ReadInputRegisters(r)))
                }
                Ok(Some(DeviceReply::Registers(r))) => Ok(Some(Response::ReadHoldingRegisters(r))),
                Ok(Some(DeviceReply::Written(a, n))) => {
                    Ok(Some(Response::WriteMultipleRegisters(a, n)))
                }
                Ok(Some(DeviceReply::WrittenSingle(a, v))) => {
                    Ok(Some(Response::WriteSingleRegister(a, v)))
                }
                Err(e) => Err(match e {
                    Exception::IllegalFunction => ExceptionCode::IllegalFunction,
                    Exception::IllegalDataAddress => ExceptionCode::IllegalDataAddress,
                    Exception::IllegalDataValue => ExceptionCode::IllegalDataValue,
                    Exception::ServerDeviceBusy => ExceptionCode::ServerDeviceBusy,
                }),
            }
        })
    }
}

/// A running Modbus device.
pub struct ModbusSim {
    dev: Arc<Mutex<RegisterDevice>>,
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
    /// TCP: the bound address.
    pub addr: Option<SocketAddr>,
    /// RTU: the pty path the host opens.
    pub path: Option<PathBuf>,
    /// RTU: the pty's slave side (a second handle), whose termios is what
    /// the host set when it opened the port.
    line: Option<serialport::TTYPort>,
}

impl ModbusSim {
    /// Serves Modbus TCP on `listen` (port 0 picks a free port, see `addr`).
    pub fn start_tcp(
        scans: Vec<Scan>,
        opts: ModbusOptions,
        listen: SocketAddr,
    ) -> io::Result<ModbusSim> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()?;
        let std_listener = std::net::TcpListener::bind(listen)?;
        std_listener.set_nonblocking(true)?;
        let addr = std_listener.local_addr()?;
        let dev = Arc::new(Mutex::new(RegisterDevice::new(scans, opts.clone())));
        let stop = Arc::new(AtomicBool::new(false));
        let service = TcpService {
            dev: dev.clone(),
            faults: opts.faults.clone(),
            rng: Arc::new(Mutex::new(Rng::new(opts.seed))),
            unit_id: opts.unit_id,
        };
        let (d2, s2) = (dev.clone(), stop.clone());
        let server = std::thread::Builder::new()
            .name("cmm-sim-modbus-tcp".into())
            .spawn(move || {
                rt.block_on(async move {
                    let mut listener = Some(std_listener);
                    loop {
                        let Some(l) = listener.take() else { break };
                        let Ok(l) = tokio::net::TcpListener::from_std(l) else {
                            break;
                        };
                        let server = tokio_modbus::server::tcp::Server::new(l);
                        let svc = service.clone();
                        let on_connected = move |stream, _addr| {
                            let svc = svc.clone();
                            async move { Ok(Some((svc, stream))) }
                        };
                        let d3 = d2.clone();
                        let s3 = s2.clone();
                        // Serve until stopped or until the hang-up fault fires.
                        let abort = async move {
                            loop {
                                tokio::time::sleep(Duration::from_millis(10)).await;
                                if s3.load(Ordering::SeqCst) {
                                    return;
                                }
                                if let Ok(mut d) = d3.lock() {
                                    d.tick(Instant::now());
                                    if d.hung_up && d.opts.faults.hangup_after.is_some() {
                                        d.opts.faults.hangup_after = None;
                                        tracing::debug!(kind = "hangup", "injected fault");
                                        return;
                                    }
                                }
                            }
                        };
                        let _ = server.serve_until(&on_connected, |_e| {}, abort).await;
                        if s2.load(Ordering::SeqCst) {
                            break;
                        }
                        // Rebind the same port for the host to reconnect.
                        tokio::time::sleep(Duration::from_millis(500)).await;
                        listener = std::net::TcpListener::bind(addr)
                            .ok()
                            .and_then(|l| l.set_nonblocking(true).ok().map(|_| l));
                    }
                });
            })?;
        Ok(ModbusSim {
            dev,
            stop,
            threads: vec![server],
            addr: Some(addr),
            path: None,
            line: None,
        })
    }

    /// Serves Modbus RTU on a pty pair; the host opens `path`.
    pub fn start_rtu(
        scans: Vec<Scan>,
        opts: ModbusOptions,
        link: Option<PathBuf>,
    ) -> io::Result<ModbusSim> {
        use serialport::SerialPort;
        let (mut master, slave) = freeformd::sim::pty::open_pair(link.as_deref())?;
        let path = freeformd::sim::pty::port_path(&slave, link.as_deref());
        let line = slave.try_clone_native().map_err(io::Error::other)?;
        master
            .set_timeout(Duration::from_millis(5))
            .map_err(io::Error::other)?;
        let dev = Arc::new(Mutex::new(RegisterDevice::new(scans, opts.clone())));
        let stop = Arc::new(AtomicBool::new(false));
        let (d2, s2) = (dev.clone(), stop.clone());
        let rng = Mutex::new(Rng::new(opts.seed));
        let t = std::thread::Builder::new()
            .name("cmm-sim-modbus-rtu".into())
            .spawn(move || {
                let _slave = slave; // keep the pty alive for reopening hosts
                let mut buf: Vec<u8> = Vec::with_capacity(512);
                let mut last_byte = Instant::now();
                let mut chunk = [0u8; 256];
                while !s2.load(Ordering::SeqCst) {
                    if let Ok(mut d) = d2.lock() {
                        d.tick(Instant::now());
                    }
                    match std::io::Read::read(&mut master, &mut chunk) {
                        Ok(n) if n > 0 => {
                            // A silence of 3.5 characters (here: 2 ms, far above
                            // it at pty speed) separates frames.
                            if last_byte.elapsed() > Duration::from_millis(2) && !buf.is_empty() {
                                buf.clear();
                            }
                            buf.extend_from_slice(&chunk[..n]);
                            last_byte = Instant::now();
                            if buf.len() > 300 {
                                buf.clear();
                            }
                        }
                        _ => {}
                    }
                    if let Some(len) = rtu_frame_len(&buf) {
                        let frame: Vec<u8> = buf.drain(..len).collect();
                        if let Some(reply) = rtu_reply(&d2, &frame, &opts, &rng) {
                            let _ = std::io::Write::write_all(&mut master, &reply);
                        }
                    }
                }
            })?;
        Ok(ModbusSim {
            dev,
            stop,
            threads: vec![t],
            addr: None,
            path: Some(path),
            line: Some(line),
        })
    }

    /// RTU: a second handle on the pty's slave side, whose termios is what
    /// the host set when it opened the port (a test reads it with
    /// tcgetattr); `None` over TCP.
    pub fn line(&self) -> Option<&serialport::TTYPort> {
        self.line.as_ref()
    }

    pub fn finished(&self) -> bool {
        self.dev.lock().map(|d| d.finished()).unwrap_or(false)
    }

    /// How many GRID_IDs the churn fault has shown.
    pub fn grid_ids_shown(&self) -> u32 {
        self.dev.lock().map(|d| d.grid_ids_shown).unwrap_or(0)
    }

    /// (produced, acked) point counts.
    pub fn counters(&self) -> (u32, u32) {
        self.dev
            .lock()
            .map(|d| (d.produced, d.acked))
            .unwrap_or((0, 0))
    }

    pub fn stop(mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for ModbusSim {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Length of a complete RTU request at the start of `b`, if there is one.
fn rtu_frame_len(b: &[u8]) -> Option<usize> {
    if b.len() < 2 {
        return None;
    }
    let len = match b[1] {
        3 | 4 | 6 => 8,
        16 => {
            if b.len() < 7 {
                return None;
            }
            9 + b[6] as usize
        }
        // Unknown function: answer as soon as a minimal frame is there.
        _ => 4,
    };
    (b.len() >= len).then_some(len)
}

fn rtu_crc_ok(frame: &[u8]) -> bool {
    let n = frame.len();
    n >= 4 && map::crc16_modbus(&frame[..n - 2]).to_le_bytes() == [frame[n - 2], frame[n - 1]]
}

fn with_crc(mut v: Vec<u8>) -> Vec<u8> {
    let c = map::crc16_modbus(&v);
    v.extend_from_slice(&c.to_le_bytes());
    v
}

fn rtu_reply(
    dev: &Mutex<RegisterDevice>,
    f: &[u8],
    opts: &ModbusOptions,
    rng: &Mutex<Rng>,
) -> Option<Vec<u8>> {
    if !rtu_crc_ok(f) || f[0] != opts.unit_id {
        // A corrupted frame or another unit's: silence, as on a real bus.
        return None;
    }
    let fc = f[1];
    match fate(&opts.faults, rng) {
        Fate::Missing => return None,
        Fate::Busy => {
            return Some(with_crc(vec![
                f[0],
                fc | 0x80,
                Exception::ServerDeviceBusy.code(),
            ]))
        }
        Fate::Slow(d) => std::thread::sleep(d),
        Fate::Answer => {}
    }
    let word = |k: usize| u16::from_be_bytes([f[k], f[k + 1]]);
    let req = match fc {
        4 => DeviceRequest::ReadInput(word(2), word(4)),
        3 => DeviceRequest::ReadHolding(word(2), word(4)),
        6 => DeviceRequest::Write(word(2), vec![word(4)]),
        16 => {
            let n = word(4) as usize;
            if f[6] as usize != 2 * n {
                return Some(with_crc(vec![
                    f[0],
                    fc | 0x80,
                    Exception::IllegalDataValue.code(),
                ]));
            }
            DeviceRequest::Write(word(2), (0..n).map(|k| word(7 + 2 * k)).collect())
        }
        _ => DeviceRequest::Other,
    };
    let reply = match handle(dev, req) {
        Ok(None) => return None,
        Ok(Some(r)) => Ok(r),
        Err(e) => Err(e),
    };
    Some(with_crc(match reply {
        Ok(DeviceReply::Registers(r)) => {
            let mut v = vec![f[0], fc, (2 * r.len()) as u8];
            for x in r {
                v.extend_from_slice(&x.to_be_bytes());
            }
            v
        }
        Ok(DeviceReply::Written(a, n)) => {
            let mut v = vec![f[0], fc];
            v.extend_from_slice(&a.to_be_bytes());
            v.extend_from_slice(&n.to_be_bytes());
            v
        }
        Ok(DeviceReply::WrittenSingle(a, x)) => {
            let mut v = vec![f[0], fc];
            v.extend_from_slice(&a.to_be_bytes());
            v.extend_from_slice(&x.to_be_bytes());
            v
        }
        Err(e) => vec![f[0], fc | 0x80, e.code()],
    }))
}

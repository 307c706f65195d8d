//! An I++ DME server playing a Cartesian CMM (`cmm-sim serve-ipp`): one
//! client at a time over TCP, the codec of `protocol::ipp`, a spherical tip
//! of known radius and a part placed in the machine at a known pose.
//!
//! The part is a height field in its own frame, z = h(x, y): the form of a
//! simulator surface (`plane`, `knee`, `sphere`, `cylinder`) plus an
//! optional sinusoid along x. A `PtMeas` moves the tip centre from the
//! approach point along −IJK until the ball touches: the contact is the
//! surface point s where s + r·n(s) lies on the search line, found by Newton
//! steps; the reply carries the centre, n(s) and r, in the client's
//! coordinate system. So centre − ER·IJK lies on the surface to rounding,
//! whatever the tip radius, which is what the client must recover.
//!
//! The server enforces what the specification asks of a client and records
//! every breach in [`SimStats::violations`]: a session before other
//! commands, `Home()` before motion, no command before the previous `&`,
//! `ClearAllErrors()` after an error of severity 2 or more, no move through
//! the part. Faults: misses over a hole, an emergency stop released after a
//! delay, a dropped connection, slow acknowledgements, and the formatting of
//! other servers (F3 unquoted, `#` without a space).

use freeformd::protocol::ipp::{
    self, calls, format_response, parse_command, CommandLine, Csy, ErrorReply, Item, LineSplitter,
    PtReport, Reply, Tag,
};
use freeformd::sim::Surface;
use freeformd::util::vec3::{add, cross, dot, scale, sub};
use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

mod scan;
pub use scan::ScanOptions;

/// The part and the machine.
#[derive(Clone, Debug)]
pub struct IppOptions {
    pub surface: Surface,
    /// Sinusoid (amplitude, wavelength) in mm along the part's x.
    pub sine: Option<(f64, f64)>,
    pub tip_radius: f64,
    /// Where the part sits in the machine (a `SetCsyTransformation` of the
    /// true pose; a client that sets another one measures elsewhere).
    pub pose: Csy,
    /// Leave `IJK()` and `ER()` out of what `OnPtMeasReport` may select
    /// (a server that cannot report them answers 0506).
    pub no_ijk: bool,
    pub faults: IppFaults,
    /// Scanning, its faults and the machine-time model.
    pub scan: ScanOptions,
}

impl Default for IppOptions {
    fn default() -> Self {
        IppOptions {
            surface: Surface::Knee,
            sine: None,
            tip_radius: 1.0,
            pose: Csy::default(),
            no_ijk: false,
            faults: IppFaults::default(),
            scan: ScanOptions::default(),
        }
    }
}

/// Faults a real cell produces.
#[derive(Clone, Debug, Default)]
pub struct IppFaults {
    /// A hole (x, y, radius) in part coordinates: a `PtMeas` whose nominal
    /// lies over it finds no surface (error 1006).
    pub hole: Option<[f64; 3]>,
    /// The emergency stop is pressed at this `PtMeas` (counted from 1 over
    /// the server's life), once.
    pub estop_at: Option<u32>,
    /// ... and released this long after.
    pub estop_release: Duration,
    /// The connection drops (no reply) at this `PtMeas`, once.
    pub drop_at: Option<u32>,
    /// Every `&` waits this long.
    pub slow_ack: Duration,
    /// F3 written without quotes, `#` without the space after it.
    pub terse: bool,
}

/// What the server saw, for tests.
#[derive(Clone, Debug, Default)]
pub struct SimStats {
    /// Nominal points (the client's coordinates) of every `PtMeas` that
    /// touched, in order, one list per pass: a pass ends when a client ends
    /// its session with `EndSession()` (a dropped connection or a killed
    /// client does not end it).
    pub touched: Vec<Vec<[f64; 3]>>,
    /// Commands received, by name.
    pub commands: Vec<String>,
    pub sessions: u32,
    pub violations: Vec<String>,
    /// Failed contacts: `PtMeas` errors 1006 and `Q(100)` scan points.
    pub misses: u32,
    /// `ScanOnCurve` commands that reported points.
    pub scans: u32,
    /// Simulated machine time in seconds, one a pass like `touched`:
    /// moves at the move speed, a probing time a `PtMeas` or scan, scan
    /// length over the scan speed.
    pub machine_s: Vec<f64>,
}

/// The probe and everything the client set.
#[derive(Clone, Debug)]
struct Machine {
    homed: bool,
    /// Tip centre, machine coordinates.
    pos: [f64; 3],
    approach: f64,
    search: f64,
    retract: f64,
    part_csy: Csy,
    use_part: bool,
    report: Vec<String>,
    /// Other `Tool.` properties as set (speeds, accelerations).
    props: std::collections::BTreeMap<String, f64>,
    scan: scan::ScanState,
}

impl Machine {
    fn new() -> Machine {
        Machine {
            homed: false,
            pos: HOME,
            approach: DEFAULT_APPROACH,
            search: DEFAULT_SEARCH,
            retract: DEFAULT_RETRACT,
            part_csy: Csy::default(),
            use_part: false,
            report: vec!["X".into(), "Y".into(), "Z".into()],
            props: std::collections::BTreeMap::new(),
            scan: scan::ScanState::default(),
        }
    }

    /// The client's coordinate system (machine or part).
    fn csy(&self) -> Csy {
        if self.use_part {
            self.part_csy
        } else {
            Csy::default()
        }
    }
}

const HOME: [f64; 3] = [0.0, 0.0, 800.0];
/// The machine's travel: every axis within ±LIMIT mm.
const LIMIT: f64 = 2000.0;
const DEFAULT_APPROACH: f64 = 2.0;
const DEFAULT_SEARCH: f64 = 4.0;
const DEFAULT_RETRACT: f64 = 2.0;

struct State {
    opts: IppOptions,
    machine: Machine,
    stats: SimStats,
    pt_meas_count: u32,
    scan_count: u32,
    estop_until: Option<Instant>,
}

/// A running server.
pub struct IppSim {
    pub addr: SocketAddr,
    state: Arc<Mutex<State>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl IppSim {
    /// Listens on `listen` (port 0 picks one; see `addr`).
    pub fn start(opts: IppOptions, listen: SocketAddr) -> io::Result<IppSim> {
        if matches!(opts.surface, Surface::Paper) {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "the I++ server plays height-field parts: plane, knee, sphere or cylinder",
            ));
        }
        let listener = TcpListener::bind(listen)?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let state = Arc::new(Mutex::new(State {
            opts,
            machine: Machine::new(),
            stats: SimStats::default(),
            pt_meas_count: 0,
            scan_count: 0,
            estop_until: None,
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let (st, sp) = (state.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("cmm-sim-ipp".into())
            .spawn(move || accept_loop(&listener, &st, &sp))?;
        Ok(IppSim {
            addr,
            state,
            stop,
            thread: Some(thread),
        })
    }

    pub fn stats(&self) -> SimStats {
        self.state
            .lock()
            .map(|s| s.stats.clone())
            .unwrap_or_default()
    }

    /// Releases a pressed emergency stop now (the operator's key).
    pub fn release_estop(&self) {
        if let Ok(mut s) = self.state.lock() {
            s.estop_until = s.estop_until.map(|_| Instant::now());
        }
    }

    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for IppSim {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn accept_loop(listener: &TcpListener, state: &Arc<Mutex<State>>, stop: &AtomicBool) {
    while !stop.load(Ordering::SeqCst) {
        match listener.accept() {
            Ok((sock, peer)) => {
                tracing::info!(%peer, "I++ client connected");
                if let Err(e) = serve(sock, state, stop) {
                    tracing::info!(%peer, error = %e, "I++ client gone");
                }
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(5));
            }
            Err(e) => {
                tracing::warn!(error = %e, "accept failed");
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

/// One connection: a session is per connection; the machine's state
/// (homed, tool, pose) outlives it.
fn serve(mut sock: TcpStream, state: &Arc<Mutex<State>>, stop: &AtomicBool) -> io::Result<()> {
    sock.set_nodelay(true)?;
    sock.set_read_timeout(Some(Duration::from_millis(20)))?;
    let mut conn = Conn {
        splitter: LineSplitter::default(),
        queued: std::collections::VecDeque::new(),
        session: false,
        error: false,
        estop_announced: false,
        terse: lock(state).opts.faults.terse,
    };
    let mut buf = vec![0u8; 8192];
    while !stop.load(Ordering::SeqCst) {
        conn.announce_estop(&mut sock, state)?;
        let Some(line) = conn.next_line(&mut sock, &mut buf)? else {
            continue;
        };
        match parse_command(&line) {
            Ok(cmd) => {
                if conn.handle(&mut sock, state, cmd)? == Flow::Drop {
                    return Ok(());
                }
            }
            Err(e) => {
                lock(state)
                    .stats
                    .violations
                    .push(format!("unparsable line {line:?}: {e}"));
                let err = ErrorReply::new(2, 1, "Parser", "Illegal tag");
                conn.send(&mut sock, Tag::Unsolicited, &Reply::Error(err))?;
            }
        }
    }
    Ok(())
}

fn lock(state: &Mutex<State>) -> std::sync::MutexGuard<'_, State> {
    state.lock().unwrap_or_else(|e| e.into_inner())
}

#[derive(PartialEq)]
enum Flow {
    Go,
    Drop,
}

struct Conn {
    splitter: LineSplitter,
    queued: std::collections::VecDeque<String>,
    session: bool,
    /// An error of severity ≥ 2 waits for `ClearAllErrors()`.
    error: bool,
    estop_announced: bool,
    terse: bool,
}

impl Conn {
    /// The next complete line, or `None` after a short wait.
    fn next_line(&mut self, sock: &mut TcpStream, buf: &mut [u8]) -> io::Result<Option<String>> {
        if let Some(l) = self.queued.pop_front() {
            return Ok(Some(l));
        }
        self.read_more(sock, buf)?;
        Ok(self.queued.pop_front())
    }

    fn read_more(&mut self, sock: &mut TcpStream, buf: &mut [u8]) -> io::Result<()> {
        match sock.read(buf) {
            Ok(0) => Err(io::Error::new(io::ErrorKind::UnexpectedEof, "closed")),
            Ok(n) => {
                for l in self.splitter.push(&buf[..n]) {
                    match l {
                        Ok(l) => self.queued.push_back(l),
                        Err(e) => tracing::warn!(error = %e, "line refused"),
                    }
                }
                Ok(())
            }
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                Ok(())
            }
            Err(e) => Err(e),
        }
    }

    fn send(&self, sock: &mut TcpStream, tag: Tag, reply: &Reply) -> io::Result<()> {
        let mut line = format_response(tag, reply);
        if self.terse {
            line = terse(&line);
        }
        sock.write_all(line.as_bytes())
    }

    fn error(&self, sock: &mut TcpStream, tag: Tag, e: ErrorReply) -> io::Result<()> {
        self.send(sock, tag, &Reply::Error(e))
    }

    /// `E0000 ! Error(3, 0500, ...)` once per press.
    fn announce_estop(&mut self, sock: &mut TcpStream, state: &Mutex<State>) -> io::Result<()> {
        let pressed = lock(state).estop_until.is_some();
        if pressed && !self.estop_announced {
            self.estop_announced = true;
            self.error = true;
            let e = ErrorReply::new(3, 500, "HealthCheck", "Emergency stop");
            self.error(sock, Tag::Unsolicited, e)?;
        }
        Ok(())
    }

    fn handle(
        &mut self,
        sock: &mut TcpStream,
        state: &Mutex<State>,
        cmd: CommandLine,
    ) -> io::Result<Flow> {
        let slow = {
            let mut s = lock(state);
            s.stats.commands.push(cmd.name.clone());
            s.opts.faults.slow_ack
        };
        if !slow.is_zero() {
            std::thread::sleep(slow);
            // A line that arrived before this `&` broke the pacing rule.
            let mut buf = [0u8; 4096];
            self.read_more(sock, &mut buf)?;
            if !self.queued.is_empty() {
                lock(state).stats.violations.push(format!(
                    "a command arrived before the & of {} {}",
                    cmd.tag, cmd.name
                ));
            }
        }
        if cmd.name == "PtMeas" && matches!(self.pt_meas_fault(state), Some(Fault::Drop)) {
            return Ok(Flow::Drop);
        }
        if cmd.name == "ScanOnCurve" && scan::drop_due(&mut lock(state)) {
            self.send(sock, cmd.tag, &Reply::Ack)?;
            return Ok(Flow::Drop);
        }
        self.send(sock, cmd.tag, &Reply::Ack)?;
        self.announce_estop(sock, state)?;
        for reply in self.execute(state, &cmd) {
            self.send(sock, cmd.tag, &reply)?;
        }
        self.send(sock, cmd.tag, &Reply::Done)?;
        Ok(Flow::Go)
    }

    /// Counts a `PtMeas` and fires the fault due at it.
    fn pt_meas_fault(&mut self, state: &Mutex<State>) -> Option<Fault> {
        let mut s = lock(state);
        s.pt_meas_count += 1;
        let n = s.pt_meas_count;
        let f = &mut s.opts.faults;
        if f.drop_at == Some(n) {
            f.drop_at = None;
            tracing::info!(kind = "drop", at = n, "injected fault");
            return Some(Fault::Drop);
        }
        if f.estop_at == Some(n) {
            f.estop_at = None;
            let until = Instant::now() + f.estop_release;
            s.estop_until = Some(until);
            self.estop_announced = false;
            tracing::info!(kind = "estop", at = n, "injected fault");
            return Some(Fault::Estop);
        }
        None
    }

    /// The data and error lines of one command.
    fn execute(&mut self, state: &Mutex<State>, cmd: &CommandLine) -> Vec<Reply> {
        let mut s = lock(state);
        let name = cmd.name.as_str();
        let err =
            |sev, code, text: &str| vec![Reply::Error(ErrorReply::new(sev, code, name, text))];
        match name {
            "StartSession" if self.session => {
                return err(3, 8, "Protocol error");
            }
            "StartSession" => {
                self.session = true;
                self.error = s.estop_until.is_some();
                s.stats.sessions += 1;
                s.machine.report = vec!["X".into(), "Y".into(), "Z".into()];
                s.machine.scan = scan::ScanState::default();
                return vec![];
            }
            "EndSession" => {
                if std::mem::take(&mut self.session) {
                    s.pass_mut();
                    s.stats.touched.push(Vec::new());
                    s.stats.machine_s.push(0.0);
                }
                return vec![];
            }
            _ if !self.session => {
                s.stats.violations.push(format!("{name} outside a session"));
                return err(3, 8, "Protocol error");
            }
            "ClearAllErrors" => {
                if let Some(until) = s.estop_until {
                    if Instant::now() < until {
                        return err(3, 500, "Emergency stop");
                    }
                    s.estop_until = None;
                }
                self.error = false;
                return vec![];
            }
            "GetErrStatusE" => {
                return vec![Reply::Data(format!("ErrStatus({})", self.error as u8))];
            }
            "GetXtdErrStatus" => return vec![],
            _ if self.error => {
                return err(2, 514, "Use ClearAllErrors to continue");
            }
            _ => {}
        }
        let replies = command(&mut s, name, &cmd.args);
        if replies
            .iter()
            .any(|r| matches!(r, Reply::Error(e) if e.severity >= 2))
        {
            self.error = true;
        }
        replies
    }
}

enum Fault {
    Drop,
    Estop,
}

/// `Error(3, 0500, HealthCheck, "x")` and `# X(1)` as terse servers write them.
fn terse(line: &str) -> String {
    let line = line.replacen(" # ", " #", 1);
    match line.find("! Error(") {
        Some(_) => {
            let parts: Vec<&str> = line.splitn(4, ", ").collect();
            if parts.len() == 4 {
                format!(
                    "{},{},{},{}",
                    parts[0],
                    parts[1],
                    parts[2].trim_matches('"'),
                    parts[3]
                )
            } else {
                line
            }
        }
        None => line,
    }
}

/// Everything after the session and error checks.
fn command(s: &mut State, name: &str, args: &[Item]) -> Vec<Reply> {
    let err = |sev, code, text: &str| vec![Reply::Error(ErrorReply::new(sev, code, name, text))];
    let motion = matches!(name, "GoTo" | "PtMeas" | "ScanOnCurve");
    if motion && !s.machine.homed {
        s.stats.violations.push(format!("{name} before Home()"));
        return err(3, 1000, "Machine in error state");
    }
    match name {
        "GetDMEVersion" => vec![Reply::Data("DMEVersion(\"1.4\")".into())],
        "IsHomed" => vec![Reply::Data(format!("IsHomed({})", s.machine.homed as u8))],
        "Home" => {
            s.machine.homed = true;
            s.machine.pos = HOME;
            vec![]
        }
        "ChangeTool" | "SetTool" => {
            s.machine.approach = DEFAULT_APPROACH;
            s.machine.search = DEFAULT_SEARCH;
            s.machine.retract = DEFAULT_RETRACT;
            s.machine.props.clear();
            vec![]
        }
        "SetProp" => set_prop(s, name, args),
        "GetProp" => get_prop(s, name, args),
        "OnPtMeasReport" => on_pt_meas_report(s, name, args),
        "SetCsyTransformation" => set_csy(s, name, args),
        "SetCoordSystem" => match args.first() {
            Some(Item::Name(n)) if n == "PartCsy" => {
                s.machine.use_part = true;
                vec![]
            }
            Some(Item::Name(n)) if n == "MachineCsy" => {
                s.machine.use_part = false;
                vec![]
            }
            _ => err(3, 509, "Bad argument"),
        },
        "Get" => {
            let c = s.machine.csy().to_part(s.machine.pos);
            let mut r = PtReport::default();
            for (n, _) in calls(args) {
                match n {
                    "X" => r.x = Some(c[0]),
                    "Y" => r.y = Some(c[1]),
                    "Z" => r.z = Some(c[2]),
                    _ => return err(3, 506, "Argument not supported"),
                }
            }
            vec![Reply::Data(r.format())]
        }
        "GoTo" => go_to(s, name, args),
        "PtMeas" => pt_meas(s, name, args),
        _ if scan::is_scan_command(name) => scan::command(s, name, args),
        _ => err(3, 501, "Unsupported command"),
    }
}

fn set_prop(s: &mut State, name: &str, args: &[Item]) -> Vec<Reply> {
    for (n, v) in calls(args) {
        let slot = match n {
            "Tool.PtMeasPar.Approach" => &mut s.machine.approach,
            "Tool.PtMeasPar.Search" => &mut s.machine.search,
            "Tool.PtMeasPar.Retract" => &mut s.machine.retract,
            // Speeds and accelerations only change the time a move takes.
            _ if n.starts_with("Tool.") => s.machine.props.entry(n.to_string()).or_default(),
            _ => return vec![Reply::Error(ErrorReply::new(3, 510, name, "Bad property"))],
        };
        match v.as_slice() {
            [x] if x.is_finite() => *slot = *x,
            _ => return vec![Reply::Error(ErrorReply::new(3, 509, name, "Bad argument"))],
        }
    }
    vec![]
}

fn get_prop(s: &mut State, name: &str, args: &[Item]) -> Vec<Reply> {
    let mut parts = Vec::new();
    for (n, _) in calls(args) {
        let v = match n {
            "Tool.PtMeasPar.Approach" => s.machine.approach,
            "Tool.PtMeasPar.Search" => s.machine.search,
            "Tool.PtMeasPar.Retract" => s.machine.retract,
            "Tool.Radius" => s.opts.tip_radius,
            _ if s.machine.props.contains_key(n) => s.machine.props[n],
            _ => return vec![Reply::Error(ErrorReply::new(3, 510, name, "Bad property"))],
        };
        parts.push(format!("{n}({})", ipp::fmt_number(v)));
    }
    vec![Reply::Data(parts.join(", "))]
}

fn on_pt_meas_report(s: &mut State, name: &str, args: &[Item]) -> Vec<Reply> {
    let mut fields = Vec::new();
    for (n, _) in calls(args) {
        let ok = match n {
            // R: the rotary table this machine does not have stays at 0.
            "X" | "Y" | "Z" | "R" => true,
            "IJK" | "ER" => !s.opts.no_ijk,
            _ => false,
        };
        if !ok {
            return vec![Reply::Error(ErrorReply::new(
                3,
                506,
                name,
                "Argument not supported",
            ))];
        }
        fields.push(n.to_string());
    }
    s.machine.report = fields;
    vec![]
}

fn set_csy(s: &mut State, name: &str, args: &[Item]) -> Vec<Reply> {
    let nums: Vec<f64> = args.iter().filter_map(Item::number).collect();
    match (args.first(), nums.as_slice()) {
        (Some(Item::Name(n)), &[x, y, z, t, p, f]) if n == "PartCsy" => {
            if !(0.0..=180.0).contains(&t) {
                return vec![Reply::Error(ErrorReply::new(
                    3,
                    1007,
                    name,
                    "Theta out of range",
                ))];
            }
            s.machine.part_csy = Csy::new([x, y, z, t, p, f]);
            vec![]
        }
        _ => vec![Reply::Error(ErrorReply::new(3, 509, name, "Bad argument"))],
    }
}

/// X, Y, Z (missing ones keep the current value) and IJK of a motion.
fn target(s: &State, args: &[Item]) -> Option<([f64; 3], Option<[f64; 3]>)> {
    let mut p = s.machine.csy().to_part(s.machine.pos);
    let mut ijk = None;
    for (n, v) in calls(args) {
        match (n, v.as_slice()) {
            ("X", [x]) => p[0] = *x,
            ("Y", [y]) => p[1] = *y,
            ("Z", [z]) => p[2] = *z,
            ("IJK", [i, j, k]) => ijk = Some([*i, *j, *k]),
            _ => return None,
        }
    }
    Some((p, ijk))
}

fn go_to(s: &mut State, name: &str, args: &[Item]) -> Vec<Reply> {
    let Some((p, _)) = target(s, args) else {
        return vec![Reply::Error(ErrorReply::new(3, 509, name, "Bad argument"))];
    };
    let to = s.machine.csy().to_machine(p);
    if let Err(e) = s.move_to(to, name) {
        return vec![Reply::Error(e)];
    }
    vec![]
}

fn pt_meas(s: &mut State, name: &str, args: &[Item]) -> Vec<Reply> {
    let bad = |code, text: &str| vec![Reply::Error(ErrorReply::new(3, code, name, text))];
    let Some((p, ijk)) = target(s, args) else {
        return bad(509, "Bad argument");
    };
    let Some(ijk) = ijk else {
        // Without IJK the direction is from the current position; this
        // server asks for it.
        return bad(502, "Incorrect arguments");
    };
    let norm = (ijk[0] * ijk[0] + ijk[1] * ijk[1] + ijk[2] * ijk[2]).sqrt();
    if !(norm > 1e-12) {
        return vec![Reply::Error(ErrorReply::new(
            2,
            1010,
            name,
            "Vector has no norm",
        ))];
    }
    let csy = s.machine.csy();
    let n_cmd = ijk.map(|c| c / norm);
    // Machine frame, then the part's own frame.
    let (p_m, n_m) = (csy.to_machine(p), csy.dir_to_machine(n_cmd));
    let r = s.opts.tip_radius;
    let m = &s.machine;
    let approach_at = add(p_m, scale(n_m, m.approach + r));
    if let Err(e) = s.move_to(approach_at, name) {
        return vec![Reply::Error(e)];
    }
    let pose = s.opts.pose;
    let (a_part, d_part) = (pose.to_part(approach_at), pose.dir_to_part(n_m));
    let over_hole = s.opts.faults.hole.is_some_and(|[hx, hy, hr]| {
        let q = pose.to_part(p_m);
        (q[0] - hx).hypot(q[1] - hy) < hr
    });
    let reach = s.machine.approach + s.machine.search;
    let contact = (!over_hole)
        .then(|| contact(&s.opts, a_part, d_part, reach))
        .flatten();
    let Some((c_part, n_surf)) = contact else {
        // Like many controllers, back to the approach point after a
        // search that found nothing.
        s.machine.pos = approach_at;
        s.stats.misses += 1;
        return vec![Reply::Error(ErrorReply::new(
            2,
            1006,
            name,
            "Surface not found",
        ))];
    };
    let c_m = pose.to_machine(c_part);
    s.machine.pos = add(c_m, scale(n_m, s.machine.retract.max(0.0)));
    s.clock(s.opts.scan.probe_time);
    s.pass_mut().push(p);
    let (c, n) = (
        csy.to_part(c_m),
        csy.dir_to_part(pose.dir_to_machine(n_surf)),
    );
    let f = ipp::fmt_number;
    // The fields in the order OnPtMeasReport asked for them.
    let parts: Vec<String> = s
        .machine
        .report
        .iter()
        .map(|name| match name.as_str() {
            "X" => format!("X({})", f(c[0])),
            "Y" => format!("Y({})", f(c[1])),
            "Z" => format!("Z({})", f(c[2])),
            "IJK" => format!("IJK({}, {}, {})", f(n[0]), f(n[1]), f(n[2])),
            "ER" => format!("ER({})", f(r)),
            other => format!("{other}(0)"),
        })
        .collect();
    vec![Reply::Data(parts.join(", "))]
}

impl State {
    /// The touched nominals of the pass under way (one made if none is).
    fn pass_mut(&mut self) -> &mut Vec<[f64; 3]> {
        if self.stats.touched.is_empty() {
            self.stats.touched.push(Vec::new());
        }
        while self.stats.machine_s.len() < self.stats.touched.len() {
            self.stats.machine_s.push(0.0);
        }
        let last = self.stats.touched.len() - 1;
        &mut self.stats.touched[last]
    }

    /// Adds machine time to the pass under way.
    fn clock(&mut self, seconds: f64) {
        self.pass_mut();
        if let Some(t) = self.stats.machine_s.last_mut() {
            *t += seconds;
        }
    }

    /// A straight move of the tip centre; through the part it is a
    /// collision (2504), recorded as a violation, and the probe stays.
    fn move_to(&mut self, to: [f64; 3], name: &str) -> Result<(), ErrorReply> {
        if to.iter().any(|c| !(c.abs() <= LIMIT)) {
            return Err(ErrorReply::new(
                3,
                2500,
                name,
                "Machine limit encountered [Move Out Of Limits]",
            ));
        }
        let from = self.machine.pos;
        let pose = self.opts.pose;
        let r = self.opts.tip_radius;
        for k in 0..=64 {
            let t = k as f64 / 64.0;
            let q = pose.to_part(add(from, scale(sub(to, from), t)));
            let in_hole = self
                .opts
                .faults
                .hole
                .is_some_and(|[hx, hy, hr]| (q[0] - hx).hypot(q[1] - hy) < hr + r);
            if in_hole {
                continue;
            }
            if let Some(h) = height(&self.opts, q[0], q[1]) {
                // The ball's lowest point below the surface at its axis.
                if q[2] - r * 0.5 < h {
                    self.stats.violations.push(format!(
                        "{name} from {from:?} to {to:?} goes through the part"
                    ));
                    return Err(ErrorReply::new(3, 2504, name, "Collision"));
                }
            }
        }
        let d = sub(to, from);
        self.clock(dot(d, d).sqrt() / self.opts.scan.move_speed);
        self.machine.pos = to;
        Ok(())
    }
}

/// The part's height and gradient at (x, y), `None` off the part.
fn height_grad(o: &IppOptions, x: f64, y: f64) -> Option<(f64, f64, f64)> {
    let (mut h, mut hx, hy) = match o.surface {
        Surface::Plane => (0.0, 0.0, 0.0),
        Surface::Knee => (
            20.0 - (x - 15.0).powi(2) / 40.0 - (y - 8.5).powi(2) / 18.0 + 0.4 * (x / 9.0).sin(),
            -(x - 15.0) / 20.0 + 0.4 / 9.0 * (x / 9.0).cos(),
            -(y - 8.5) / 9.0,
        ),
        Surface::Sphere { radius } => {
            let z2 = radius * radius - x * x - y * y;
            if z2 <= 1e-6 * radius * radius {
                return None;
            }
            let z = z2.sqrt();
            (z, -x / z, -y / z)
        }
        Surface::Cylinder { radius } => {
            let z2 = radius * radius - x * x;
            if z2 <= 1e-6 * radius * radius {
                return None;
            }
            let z = z2.sqrt();
            (z, -x / z, 0.0)
        }
        Surface::Paper => return None,
    };
    if let Some((a, wl)) = o.sine {
        let w = 2.0 * std::f64::consts::PI / wl;
        h += a * (w * x).cos();
        hx -= a * w * (w * x).sin();
    }
    Some((h, hx, hy))
}

/// The true surface height at (x, y) of the part frame (for tests).
pub fn height(o: &IppOptions, x: f64, y: f64) -> Option<f64> {
    height_grad(o, x, y).map(|(h, _, _)| h)
}

fn surface_point(o: &IppOptions, x: f64, y: f64) -> Option<([f64; 3], [f64; 3])> {
    let (h, hx, hy) = height_grad(o, x, y)?;
    let n = normalise([-hx, -hy, 1.0]);
    Some(([x, y, h], n))
}

/// The ball's first contact moving from `a` along −`d` (part frame) over
/// at most `reach`: (tip centre, surface normal at the contact).
fn contact(o: &IppOptions, a: [f64; 3], d: [f64; 3], reach: f64) -> Option<([f64; 3], [f64; 3])> {
    let r = o.tip_radius;
    let d = normalise(d);
    let e1 = normalise(if d[0].abs() < 0.9 {
        cross(d, [1.0, 0.0, 0.0])
    } else {
        cross(d, [0.0, 1.0, 0.0])
    });
    let e2 = cross(d, e1);
    // Residual: the offset point's distance from the search line, in (e1, e2).
    let f = |x: f64, y: f64| -> Option<[f64; 2]> {
        let (s, n) = surface_point(o, x, y)?;
        let w = sub(add(s, scale(n, r)), a);
        Some([dot(w, e1), dot(w, e2)])
    };
    let (mut x, mut y) = (a[0], a[1]);
    for _ in 0..50 {
        let f0 = f(x, y)?;
        if f0[0].abs() < 1e-13 && f0[1].abs() < 1e-13 {
            break;
        }
        let h = 1e-7;
        let fx = f(x + h, y)?;
        let fy = f(x, y + h)?;
        let j = [
            [(fx[0] - f0[0]) / h, (fy[0] - f0[0]) / h],
            [(fx[1] - f0[1]) / h, (fy[1] - f0[1]) / h],
        ];
        let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
        if det.abs() < 1e-14 {
            return None;
        }
        x -= (j[1][1] * f0[0] - j[0][1] * f0[1]) / det;
        y -= (-j[1][0] * f0[0] + j[0][0] * f0[1]) / det;
    }
    let (s, n) = surface_point(o, x, y)?;
    let c = add(s, scale(n, r));
    let t = dot(sub(a, c), d);
    let off = sub(sub(a, c), scale(d, t));
    (dot(off, off).sqrt() < 1e-9 && (0.0..=reach).contains(&t)).then_some((c, n))
}

/// The plan of a lattice on the part's form (no texture): rows in
/// serpentine order, `i,j,x,y,z,nx,ny,nz`, nodes `spacing` apart centred
/// like the simulator's scans.
pub fn plan_csv(surface: &Surface, nu: usize, nv: usize, spacing: f64) -> String {
    use std::fmt::Write;
    let o = IppOptions {
        surface: surface.clone(),
        ..IppOptions::default()
    };
    let (cx, cy) = match surface {
        Surface::Knee => (0.0, 0.0),
        _ => (
            (nu - 1) as f64 * spacing / 2.0,
            (nv - 1) as f64 * spacing / 2.0,
        ),
    };
    let mut s = String::from("i,j,x,y,z,nx,ny,nz\n");
    for i in 0..nu {
        for jj in 0..nv {
            let j = if i % 2 == 0 { jj } else { nv - 1 - jj };
            let (x, y) = (i as f64 * spacing - cx, j as f64 * spacing - cy);
            if let Some((p, n)) = surface_point(&o, x, y) {
                let _ = writeln!(
                    s,
                    "{i},{j},{},{},{},{},{},{}",
                    p[0], p[1], p[2], n[0], n[1], n[2]
                );
            }
        }
    }
    s
}

/// Not `vec3::normalise`: a product with the reciprocal length (a few ulp
/// from the quotient), which the simulated contacts were made with.
fn normalise(v: [f64; 3]) -> [f64; 3] {
    scale(v, 1.0 / dot(v, v).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_contact_centre_less_the_radius_along_the_normal_lies_on_the_surface() {
        for r in [0.5, 2.0] {
            let o = IppOptions {
                tip_radius: r,
                sine: Some((0.002, 0.8)),
                ..IppOptions::default()
            };
            let (s, n) = surface_point(&o, 12.0, 4.0).unwrap();
            let a = add(s, scale(n, 2.0 + r));
            let (c, ns) = contact(&o, a, n, 6.0).unwrap();
            let p = sub(c, scale(ns, r));
            let h = height(&o, p[0], p[1]).unwrap();
            assert!((p[2] - h).abs() < 1e-9, "{} off", p[2] - h);
        }
    }

    #[test]
    fn a_surface_beyond_the_search_distance_is_not_found() {
        let o = IppOptions::default();
        let (s, n) = surface_point(&o, 12.0, 4.0).unwrap();
        assert!(contact(&o, add(s, scale(n, 20.0)), n, 6.0).is_none());
    }

    #[test]
    fn terse_servers_drop_the_quotes_of_f3_and_the_space_after_the_hash() {
        assert_eq!(
            terse("00001 ! Error(2, 1006, \"PtMeas\", \"Surface not found\")\r\n"),
            "00001 ! Error(2,1006,PtMeas,\"Surface not found\")\r\n"
        );
        assert_eq!(terse("00001 # X(1)\r\n"), "00001 #X(1)\r\n");
    }
}

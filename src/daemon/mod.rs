//! `freeformd run`: the long-running service, one per instrument.
//!
//! ```text
//!  source thread ──Event──▶ accumulator thread ──pending/──▶ worker thread
//!  (serial | modbus)  bounded   (journal, grids)   (on disk)   (pipeline, results)
//!        ▲                          │
//!        └──── Durable watermark ◀──┘  (acks only after the journal sync)
//! ```
//!
//! The main thread supervises: signals, the systemd watchdog and status,
//! `--scans`, and an orderly shutdown.

pub mod accumulator;
pub mod async_tty;
pub mod events;
pub mod journal;
pub mod plc;
pub mod replay;
pub mod source_modbus;
pub mod source_serial;
pub mod source_xyz;
pub mod worker;

use crate::config::{AckMode, Config, LineProtocol, OrderName, TransportKind};
use crate::protocol::cmml::ScanOrder;
use crate::protocol::modbus_map::WordOrder;
use events::{Durable, Event};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, RwLock};
use std::time::{Duration, Instant};

/// State shared by the daemon's threads.
pub struct Shared {
    pub instrument: String,
    config: RwLock<Config>,
    pub shutdown: AtomicBool,
    /// An unrecoverable error (the journal cannot be written): exit non-zero
    /// so systemd restarts us.
    pub fatal: AtomicBool,
    /// Set after the worker has stopped, so the sinks can still deliver the
    /// last results of an orderly shutdown.
    pub sinks_stop: AtomicBool,
    pub grids_closed: AtomicUsize,
    /// Grids with a result or a recorded failure on disk.
    pub results: AtomicUsize,
    status: Mutex<String>,
    /// The newest result or failure written (for `freeformd status`).
    pub last_result: Mutex<Option<serde_json::Value>>,
    /// What the PLC registers show.
    pub plc: Arc<Mutex<plc::PlcState>>,
    /// The grid being acquired (for the MQTT progress topic).
    progress: Mutex<serde_json::Value>,
    /// Each sink's connection state and queue length (for `status`).
    sinks: Mutex<std::collections::BTreeMap<String, serde_json::Value>>,
    work: (Mutex<bool>, Condvar),
}

impl Shared {
    pub fn new(cfg: Config) -> Shared {
        Shared {
            instrument: cfg.instrument.name.clone(),
            config: RwLock::new(cfg),
            shutdown: AtomicBool::new(false),
            fatal: AtomicBool::new(false),
            sinks_stop: AtomicBool::new(false),
            grids_closed: AtomicUsize::new(0),
            results: AtomicUsize::new(0),
            status: Mutex::new("starting".into()),
            last_result: Mutex::new(None),
            plc: Arc::new(Mutex::new(plc::PlcState::default())),
            progress: Mutex::new(serde_json::json!({ "state": "starting" })),
            sinks: Mutex::new(Default::default()),
            work: (Mutex::new(false), Condvar::new()),
        }
    }

    /// A snapshot of the current configuration.
    pub fn config(&self) -> Config {
        match self.config.read() {
            Ok(c) => c.clone(),
            Err(p) => p.into_inner().clone(),
        }
    }

    pub fn set_config(&self, cfg: Config) {
        if let Ok(mut c) = self.config.write() {
            *c = cfg;
        }
    }

    pub fn set_status(&self, s: String) {
        if let Ok(mut st) = self.status.lock() {
            *st = s;
        }
    }

    pub fn status(&self) -> String {
        self.status.lock().map(|s| s.clone()).unwrap_or_default()
    }

    pub fn set_progress(&self, v: serde_json::Value) {
        if let Ok(mut p) = self.progress.lock() {
            *p = v;
        }
    }

    pub fn progress(&self) -> serde_json::Value {
        self.progress
            .lock()
            .map(|p| p.clone())
            .unwrap_or(serde_json::Value::Null)
    }

    pub fn set_sink_state(&self, sink: &str, v: serde_json::Value) {
        if let Ok(mut m) = self.sinks.lock() {
            m.insert(sink.to_string(), v);
        }
    }

    pub fn sink_states(&self) -> serde_json::Value {
        self.sinks
            .lock()
            .map(|m| serde_json::json!(*m))
            .unwrap_or(serde_json::Value::Null)
    }

    pub fn wake_worker(&self) {
        if let Ok(mut w) = self.work.0.lock() {
            *w = true;
            self.work.1.notify_all();
        }
    }

    pub fn wait_for_work(&self, timeout: Duration) {
        if let Ok(w) = self.work.0.lock() {
            if let Ok((mut w, _)) = self
                .work
                .1
                .wait_timeout_while(w, timeout, |w| !*w && !self.shutdown.load(Ordering::SeqCst))
            {
                *w = false;
            }
        }
    }

    /// Sleeps, waking early on shutdown.
    pub fn sleep(&self, d: Duration) {
        let end = Instant::now() + d;
        while Instant::now() < end && !self.shutdown.load(Ordering::SeqCst) {
            std::thread::sleep((end - Instant::now()).min(Duration::from_millis(50)));
        }
    }
}

/// Exponential backoff with jitter (±20 %).
pub struct Backoff {
    min: Duration,
    max: Duration,
    cur: Duration,
    seed: u64,
}

impl Backoff {
    pub fn new(min: Duration, max: Duration) -> Backoff {
        Backoff {
            min,
            max,
            cur: min,
            seed: now_ms() | 1,
        }
    }

    pub fn next_delay(&mut self) -> Duration {
        self.seed ^= self.seed << 13;
        self.seed ^= self.seed >> 7;
        self.seed ^= self.seed << 17;
        let jitter = 0.8 + 0.4 * ((self.seed >> 11) as f64 / (1u64 << 53) as f64);
        let d = self.cur.mul_f64(jitter);
        self.cur = (self.cur * 2).min(self.max);
        d
    }

    pub fn reset(&mut self) {
        self.cur = self.min;
    }
}

pub fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// `YYYY-MM-DDTHH:MM:SS.mmmZ` from Unix milliseconds.
pub fn iso8601(ms: u64) -> String {
    let secs = (ms / 1000) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil from days (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{:03}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60,
        ms % 1000
    )
}

pub fn write_json_atomic(path: &Path, v: &impl serde::Serialize) -> std::io::Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(std::io::Error::other)?;
    crate::report::write_atomic(path, (text + "\n").as_bytes())
}

/// systemd notification (`sd_notify`) over `$NOTIFY_SOCKET`; a no-op when
/// not run by systemd.
pub fn sd_notify(msg: &str) {
    use std::os::unix::net::UnixDatagram;
    let Some(path) = std::env::var_os("NOTIFY_SOCKET") else {
        return;
    };
    let Ok(sock) = UnixDatagram::unbound() else {
        return;
    };
    let bytes = path.as_encoded_bytes();
    let _ = if let Some(name) = bytes.strip_prefix(b"@") {
        use std::os::linux::net::SocketAddrExt;
        std::os::unix::net::SocketAddr::from_abstract_name(name)
            .and_then(|a| sock.send_to_addr(msg.as_bytes(), &a))
    } else {
        sock.send_to(msg.as_bytes(), PathBuf::from(path))
    };
}

/// Options of `freeformd run` beyond the configuration file.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Stop by itself after this many grids have a result or a recorded
    /// failure.
    pub scans: Option<usize>,
}

fn init_logging(level: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// Runs the daemon; returns the process exit code.
pub fn run(config_path: &Path, opts: RunOptions) -> ExitCode {
    let cfg = match Config::load_daemon(config_path) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("freeformd: {e}");
            return ExitCode::from(2);
        }
    };
    init_logging(&cfg.log.level);
    let instrument = cfg.instrument.name.clone();
    let state_dir = cfg.state.dir.join(&instrument);
    if let Err(e) =
        std::fs::create_dir_all(&state_dir).and_then(|_| std::fs::create_dir_all(&cfg.output.dir))
    {
        tracing::error!(state = %state_dir.display(), output = %cfg.output.dir.display(), error = %e, "cannot create the state or output directory");
        return ExitCode::from(1);
    }
    let shared = Arc::new(Shared::new(cfg.clone()));
    let durable = Arc::new(Durable::default());

    // Signals first, so a SIGTERM during recovery is not lost.
    let term = Arc::new(AtomicBool::new(false));
    let hup = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        let _ = signal_hook::flag::register(sig, term.clone());
    }
    let _ = signal_hook::flag::register(signal_hook::consts::SIGHUP, hup.clone());

    let (acc, resume) = match accumulator::Accumulator::recover(
        shared.clone(),
        durable.clone(),
        state_dir.clone(),
    ) {
        Ok(x) => x,
        Err(e) => {
            tracing::error!(state = %state_dir.display(), error = %e, "journal recovery failed");
            return ExitCode::from(1);
        }
    };
    if let Some(g) = resume.grid_id {
        tracing::info!(
            grid = g,
            token = resume.token.unwrap_or(0),
            "resuming the open grid from its journal"
        );
    }
    sd_notify("READY=1\nSTATUS=journals recovered, connecting to the instrument");

    let (tx, rx) = std::sync::mpsc::sync_channel::<Event>(4096);
    // Every thread logs inside the instrument's span: each line carries the
    // structured field `instrument`.
    let span = tracing::info_span!("freeformd", instrument = %instrument);
    let sp = span.clone();
    let acc_thread = std::thread::Builder::new()
        .name("accumulator".into())
        .spawn(move || sp.in_scope(|| acc.run(rx)));
    let worker = worker::Worker::new(shared.clone(), &state_dir, &cfg.output.dir);
    let sp = span.clone();
    let worker_thread = std::thread::Builder::new()
        .name("worker".into())
        .spawn(move || sp.in_scope(|| worker.run()));

    if let Some(pc) = &cfg.plc {
        if let Ok(mut st) = shared.plc.lock() {
            st.result = newest_result(&cfg.output.dir.join(&instrument))
                .map(|r| plc::PlcResult::from_json(&r));
        }
        match plc::start(pc, shared.clone(), shared.plc.clone()) {
            Ok(addr) => tracing::info!(%addr, "PLC registers served"),
            Err(e) => {
                tracing::error!(listen = %pc.listen, error = %e, "cannot serve the PLC registers; acquisition continues")
            }
        }
    }

    // One thread per queued sink the configuration enables, each
    // delivering from its own outbox.
    let mut sink_threads = Vec::new();
    for name in crate::sinks::enabled(&cfg) {
        let ob = match crate::sinks::Outbox::open(&crate::sinks::outbox_dir(&state_dir, name)) {
            Ok(ob) => ob,
            Err(e) => {
                tracing::error!(sink = name, error = %e, "cannot open the outbox; results stay in the files");
                continue;
            }
        };
        ob.remove_stale_temporaries();
        let deliver: Box<dyn FnOnce(Arc<Shared>) + Send> = match (name, cfg.mqtt.clone()) {
            ("mqtt", Some(mc)) => {
                let sink = crate::sinks::mqtt::MqttSink::new(mc, &instrument, ob, true);
                Box::new(move |shared| sink.run(shared))
            }
            ("plc", _) => Box::new(move |shared| plc::feed(ob, shared)),
            _ => continue,
        };
        let (shared, sp) = (shared.clone(), span.clone());
        sink_threads.push(
            std::thread::Builder::new()
                .name(format!("sink-{name}"))
                .spawn(move || sp.in_scope(|| deliver(shared))),
        );
    }

    // The built-in simulated instrument, on a pty pair behind a link in the
    // state directory.
    let mut sim = None;
    let ins = cfg.instrument.clone();
    let (transport, serial_path) = match ins.transport {
        TransportKind::Simulated => {
            let link = state_dir.join("simulated.pty");
            match start_simulator(&cfg, &link) {
                Ok(s) => {
                    tracing::info!(pty = %link.display(), surface = %cfg.simulated.surface, "simulated CMM started");
                    sim = Some(s);
                    (TransportKind::Serial, Some(link))
                }
                Err(e) => {
                    tracing::error!(error = %e, "cannot start the simulated CMM");
                    return ExitCode::from(1);
                }
            }
        }
        t => (t, ins.path.clone()),
    };
    let acks = ins.ack == AckMode::Cumulative || ins.transport == TransportKind::Simulated;
    let source_thread = {
        let sp = span.clone();
        let shared = shared.clone();
        let durable = durable.clone();
        let timeout = Duration::from_millis(ins.timeout_ms);
        let poll = Duration::from_millis(ins.poll_interval_ms);
        let word_order = WordOrder::parse(&ins.word_order).unwrap_or_default();
        let grid_counter = state_dir.join("xyz-next-grid");
        std::thread::Builder::new()
            .name("source".into())
            .spawn(move || {
                sp.in_scope(|| match transport {
                    TransportKind::ModbusTcp | TransportKind::ModbusRtu => {
                        let link = if transport == TransportKind::ModbusTcp {
                            source_modbus::Link::Tcp(ins.address.clone().unwrap_or_default())
                        } else {
                            source_modbus::Link::Rtu {
                                path: serial_path.unwrap_or_default(),
                                baud: ins.baud,
                            }
                        };
                        source_modbus::ModbusSource {
                            link,
                            unit_id: ins.unit_id,
                            word_order,
                            poll,
                            timeout,
                            shared,
                            durable,
                            tx,
                        }
                        .run()
                    }
                    _ if ins.protocol == LineProtocol::Xyz => {
                        let [nu, nv] = ins.lattice.unwrap_or([2, 2]);
                        source_xyz::XyzSource {
                            path: serial_path.unwrap_or_default(),
                            baud: ins.baud,
                            separator: if ins.separator == "auto" {
                                None
                            } else {
                                ins.separator.chars().next()
                            },
                            skip_header: ins.skip_header,
                            nu,
                            nv,
                            order: match ins.order {
                                OrderName::Raster => ScanOrder::Raster,
                                OrderName::Serpentine => ScanOrder::Serpentine,
                            },
                            idle_gap: Duration::from_millis(ins.idle_gap_ms),
                            shared,
                            tx,
                            grid_counter,
                        }
                        .run()
                    }
                    _ => source_serial::SerialSource {
                        path: serial_path.unwrap_or_default(),
                        baud: ins.baud,
                        acks,
                        shared,
                        durable,
                        tx,
                        resume_token: resume.token,
                    }
                    .run(),
                })
            })
    };
    let (Ok(acc_thread), Ok(worker_thread), Ok(source_thread)) =
        (acc_thread, worker_thread, source_thread)
    else {
        tracing::error!("cannot start the daemon threads");
        return ExitCode::from(1);
    };

    let _main_span = span.enter();
    let watchdog = std::env::var("WATCHDOG_USEC")
        .ok()
        .and_then(|u| u.parse::<u64>().ok())
        .map(|u| Duration::from_micros(u / 2));
    let mut last_ping = Instant::now();
    let mut last_status = String::new();
    let mut last_status_file = Instant::now() - Duration::from_secs(10);
    let started_ms = now_ms();
    let mut exit = ExitCode::SUCCESS;
    loop {
        std::thread::sleep(Duration::from_millis(50));
        if term.load(Ordering::SeqCst) {
            tracing::info!("termination requested");
            break;
        }
        if hup.swap(false, Ordering::SeqCst) {
            reload(&shared, config_path);
        }
        if shared.fatal.load(Ordering::SeqCst) {
            tracing::error!("stopping after an unrecoverable error");
            exit = ExitCode::from(1);
            break;
        }
        if source_thread.is_finished() || acc_thread.is_finished() {
            tracing::error!("an acquisition thread stopped unexpectedly");
            exit = ExitCode::from(1);
            break;
        }
        if let Some(n) = opts.scans {
            if shared.results.load(Ordering::SeqCst) >= n {
                tracing::info!(results = n, "requested number of scans done");
                break;
            }
        }
        if let Some(w) = watchdog {
            if last_ping.elapsed() >= w {
                sd_notify("WATCHDOG=1");
                last_ping = Instant::now();
            }
        }
        let st = shared.status();
        if st != last_status {
            sd_notify(&format!("STATUS={st}"));
            last_status = st;
        }
        if last_status_file.elapsed() >= Duration::from_millis(500) {
            write_status_file(&shared, &state_dir, started_ms);
            last_status_file = Instant::now();
        }
    }

    sd_notify("STOPPING=1");
    shared.set_status("stopped".into());
    write_status_file(&shared, &state_dir, started_ms);
    shared.shutdown.store(true, Ordering::SeqCst);
    shared.wake_worker();
    // The source closes its port and drops its sender; the accumulator then
    // drains the channel and syncs the journal.
    let _ = source_thread.join();
    let _ = acc_thread.join();
    if let Some(s) = sim.take() {
        let _ = s.stop();
    }
    // Give a running job a few seconds; otherwise it stays parked in the
    // pending queue and is redone at the next start.
    let t0 = Instant::now();
    while !worker_thread.is_finished() && t0.elapsed() < Duration::from_secs(3) {
        std::thread::sleep(Duration::from_millis(20));
    }
    if worker_thread.is_finished() {
        let _ = worker_thread.join();
    } else {
        tracing::warn!("processing parked: it resumes at the next start");
    }
    // Sinks get a few seconds to deliver what is queued (and to say
    // `offline`); anything left is delivered after the next start.
    shared.sinks_stop.store(true, Ordering::SeqCst);
    let t0 = Instant::now();
    for t in sink_threads.into_iter().flatten() {
        while !t.is_finished() && t0.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(20));
        }
        if t.is_finished() {
            let _ = t.join();
        }
    }
    tracing::info!("stopped");
    exit
}

/// The newest `result.json` below `dir` (by the grid's end time), so the PLC
/// registers show the last result again after a restart.
fn newest_result(dir: &Path) -> Option<serde_json::Value> {
    std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let text = std::fs::read(e.path().join("result.json")).ok()?;
            let v: serde_json::Value = serde_json::from_slice(&text).ok()?;
            let ended = v["ended"].as_str().unwrap_or("").to_string();
            Some((ended, v))
        })
        .max_by(|a, b| a.0.cmp(&b.0))
        .map(|x| x.1)
}

/// `status.json` in the instrument's state directory, rewritten twice a
/// second: what `freeformd status` shows. Not fsynced: it is a snapshot.
fn write_status_file(shared: &Shared, state_dir: &Path, started_ms: u64) {
    let last = shared.last_result.lock().ok().and_then(|l| l.clone());
    let v = serde_json::json!({
        "pid": std::process::id(),
        "instrument": shared.instrument,
        "started": iso8601(started_ms),
        "updated": iso8601(now_ms()),
        "updated_ms": now_ms(),
        "status": shared.status(),
        "grids_closed": shared.grids_closed.load(Ordering::SeqCst),
        "results": shared.results.load(Ordering::SeqCst),
        "last_result": last,
        "sinks": shared.sink_states(),
    });
    let path = state_dir.join("status.json");
    let tmp = state_dir.join(".status.json.tmp");
    let text = serde_json::to_string_pretty(&v).unwrap_or_default();
    if std::fs::write(&tmp, text)
        .and_then(|_| std::fs::rename(&tmp, &path))
        .is_err()
    {
        tracing::debug!(path = %path.display(), "cannot write the status file");
    }
}

fn reload(shared: &Shared, path: &Path) {
    match Config::load_daemon(path) {
        Ok(new) => {
            let old = shared.config();
            if new.instrument != old.instrument
                || new.state != old.state
                || new.output != old.output
            {
                tracing::warn!(
                    "[instrument], [state] and [output] changes take effect at the next restart"
                );
            }
            if new.mqtt != old.mqtt || new.plc != old.plc {
                tracing::warn!("[mqtt] and [plc] changes take effect at the next restart");
            }
            let mut merged = new;
            merged.instrument = old.instrument;
            merged.state = old.state;
            merged.output = old.output;
            shared.set_config(merged);
            tracing::info!(config = %path.display(), "configuration reloaded");
        }
        Err(e) => tracing::error!(error = %e, "configuration not reloaded; keeping the old one"),
    }
}

fn start_simulator(cfg: &Config, link: &Path) -> std::io::Result<crate::sim::serial::SerialSim> {
    use crate::sim::{generate, ScanSpec, Surface};
    let s = &cfg.simulated;
    let surface = match s.surface.as_str() {
        "paper" => Surface::Paper,
        "plane" => Surface::Plane,
        "sphere" => Surface::Sphere { radius: 10.0 },
        "cylinder" => Surface::Cylinder { radius: 10.0 },
        _ => Surface::Knee,
    };
    let spec = ScanSpec::for_surface(surface);
    let count = if s.scans == 0 { 1000 } else { s.scans };
    let scans = (0..count as u64)
        .map(|k| {
            let mut sp = spec.clone();
            sp.seed = s.seed + k;
            if let Some(r) = sp.texture.random.as_mut() {
                r.0 = s.sq_mm;
            }
            generate(&sp).scan
        })
        .collect();
    let opts = crate::sim::serial::SerialOptions {
        rate: s.rate,
        idle: Duration::from_millis(s.idle_ms),
        acks: true,
        linger: true,
        link: Some(link.to_path_buf()),
        seed: s.seed,
        ..Default::default()
    };
    crate::sim::serial::SerialSim::start(scans, opts)
}

fn status_snapshot(state_dir: &Path) -> Option<serde_json::Value> {
    std::fs::read(state_dir.join("status.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
}

/// The pid of the daemon running on `state_dir`, judged by its status file
/// (rewritten twice a second) and `/proc`.
pub fn running_pid(state_dir: &Path) -> Option<u64> {
    let s = status_snapshot(state_dir)?;
    let pid = s["pid"].as_u64()?;
    let fresh = now_ms().saturating_sub(s["updated_ms"].as_u64().unwrap_or(0)) < 5_000;
    (fresh && s["status"] != "stopped" && Path::new(&format!("/proc/{pid}")).exists())
        .then_some(pid)
}

/// `freeformd status`: what the instance configured by `config_path` is
/// doing, read from its state directory (no connection to the daemon).
/// Exit code 0 when it is running, 3 when it is not (as `systemctl status`).
pub fn status(config_path: &Path) -> ExitCode {
    let cfg = match Config::load_daemon(config_path) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("freeformd: {e}");
            return ExitCode::from(2);
        }
    };
    let name = &cfg.instrument.name;
    let state_dir = cfg.state.dir.join(name);
    let snapshot = status_snapshot(&state_dir);
    let running = running_pid(&state_dir).is_some();
    println!(
        "instrument {name}: {}",
        if running { "running" } else { "not running" }
    );
    if let Some(s) = &snapshot {
        println!("  status:   {}", s["status"].as_str().unwrap_or(""));
        println!(
            "  since:    {} (pid {})",
            s["started"].as_str().unwrap_or("?"),
            s["pid"]
        );
        println!("  updated:  {}", s["updated"].as_str().unwrap_or("?"));
        println!(
            "  grids:    {} closed, {} with a result or failure",
            s["grids_closed"], s["results"]
        );
        if let Some(l) = s["last_result"].as_object() {
            println!(
                "  last:     grid {} at {}: {} ({})",
                l.get("grid_id").unwrap_or(&serde_json::Value::Null),
                l.get("ended").and_then(|v| v.as_str()).unwrap_or("?"),
                l.get("verdict").and_then(|v| v.as_str()).unwrap_or("?"),
                l.get("failure")
                    .and_then(|v| v.as_str())
                    .unwrap_or("result written"),
            );
        }
    } else {
        println!(
            "  no status file in {} (never started here?)",
            state_dir.display()
        );
    }
    let list = |dir: &Path, ext: Option<&str>| -> Vec<(String, u64)> {
        let mut v: Vec<(String, u64)> = std::fs::read_dir(dir)
            .map(|rd| {
                rd.filter_map(|e| e.ok())
                    .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
                    .filter(|e| ext.is_none_or(|x| e.path().extension().is_some_and(|y| y == x)))
                    .map(|e| {
                        (
                            e.file_name().to_string_lossy().into_owned(),
                            e.metadata().map(|m| m.len()).unwrap_or(0),
                        )
                    })
                    .collect()
            })
            .unwrap_or_default();
        v.sort();
        v
    };
    for (j, bytes) in list(&state_dir, Some("journal")) {
        // Each point record is 49 bytes: an estimate, without replaying.
        println!("  open grid journal {j}: about {} points", bytes / 49);
    }
    let pending = list(&state_dir.join("pending"), None);
    println!("  pending processing: {}", pending.len());
    for (p, _) in pending.iter().take(5) {
        println!("    {p}");
    }
    for (c, _) in list(&state_dir, Some("corrupt")) {
        println!("  quarantined journal: {c}");
    }
    for sink in crate::sinks::QUEUED_SINKS {
        let dir = crate::sinks::outbox_dir(&state_dir, sink);
        if !dir.exists() {
            continue;
        }
        let queued = list(&dir, Some("json")).len();
        let state = snapshot
            .as_ref()
            .and_then(|s| s["sinks"][sink].as_object().cloned());
        let how = match state {
            Some(st) if running => format!(
                ", {}{}",
                st.get("state").and_then(|v| v.as_str()).unwrap_or("?"),
                st.get("detail")
                    .and_then(|v| v.as_str())
                    .map(|d| format!(" ({d})"))
                    .unwrap_or_default()
            ),
            _ => String::new(),
        };
        println!("  sink {sink}: {queued} queued{how}");
        for (bad, _) in list(&dir, Some("bad")) {
            println!("    unreadable entry set aside: {bad}");
        }
    }
    if running {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(3)
    }
}

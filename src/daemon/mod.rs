//! Layer 5: `freeformd run`, the long-running service, one per instrument.
//!
//! ```text
//!  source thread ──Event──▶ accumulator thread ──pending/──▶ worker thread ──outbox/──▶ sinks
//!  (sources/)      bounded   (journal, grids)     (on disk)   (output/)       (on disk)  (sinks/)
//!        ▲                          │
//!        └──── Durable watermark ◀──┘  (acks only after the journal sync)
//! ```
//!
//! [`run`] is recover → spawn → supervise → stop. The main thread
//! supervises: signals, the systemd watchdog and status, `--scans`, and an
//! orderly shutdown.

pub mod accumulator;
pub mod journal;
pub mod lock;
pub mod logging;
pub mod owner;
pub mod replay;
pub mod retention;
pub mod status;
pub mod trigger;
pub mod worker;

use crate::config::{Config, DaemonConfig, SurfaceName, Transport, TransportKind};
use crate::output::record::{Files, Record, Summary};
use crate::runtime::{sd_notify, DaemonState, Shared};
use crate::sim::device::{CmmlDevice, DeviceOptions};
use crate::sim::Surface;
use crate::sinks::plc::{PlcResult, PlcState};
use crate::sinks::Outbox;
use crate::sources::{Durable, Event};
use crate::util::time::now_ms;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Options of `freeformd run` beyond the configuration file.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Stop by itself after this many grids have a result or a recorded
    /// failure.
    pub scans: Option<usize>,
}

/// The daemon's threads and what they share.
struct Running {
    shared: Arc<Shared>,
    state_dir: PathBuf,
    source: JoinHandle<()>,
    accumulator: JoinHandle<()>,
    worker: JoinHandle<()>,
    sinks: Vec<JoinHandle<()>>,
    simulator: Option<CmmlDevice>,
    span: tracing::Span,
}

/// SIGTERM/SIGINT and SIGHUP as flags the supervisor polls.
struct Signals {
    term: Arc<AtomicBool>,
    hup: Arc<AtomicBool>,
}

impl Signals {
    fn register() -> Signals {
        let term = Arc::new(AtomicBool::new(false));
        let hup = Arc::new(AtomicBool::new(false));
        for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
            let _ = signal_hook::flag::register(sig, term.clone());
        }
        let _ = signal_hook::flag::register(signal_hook::consts::SIGHUP, hup.clone());
        Signals { term, hup }
    }
}

/// Runs the daemon; returns the process exit code.
pub fn run(config_path: &Path, opts: RunOptions) -> ExitCode {
    let mut loaded = match DaemonConfig::load(config_path) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("freeformd: {e}");
            return ExitCode::from(2);
        }
    };
    logging::init(&loaded.config.log);
    let warnings = std::mem::take(&mut loaded.warnings);
    let (cfg, transport) = with_scans(loaded, opts.scans);
    let sinks: Vec<&str> = crate::sinks::enabled(&cfg)
        .iter()
        .map(|s| s.name())
        .collect();
    tracing::info!(
        version = env!("CARGO_PKG_VERSION"),
        config = %config_path.display(),
        instrument = %cfg.instrument.name,
        transport = %transport.kind(),
        device = %transport.device_label(),
        listen = %listen_addresses(&cfg, &transport),
        sinks = %if sinks.is_empty() { "none".to_string() } else { sinks.join(",") },
        outputs = %output_files(&cfg),
        output = %cfg.output.dir.display(),
        "freeformd starting"
    );
    // Deprecated and unused keys, each at its file:line and key.
    for w in &warnings {
        tracing::warn!("{w}");
    }
    let state_dir = cfg.state.dir.join(&cfg.instrument.name);
    if let Err(e) =
        std::fs::create_dir_all(&state_dir).and_then(|_| std::fs::create_dir_all(&cfg.output.dir))
    {
        tracing::error!(state = %state_dir.display(), output = %cfg.output.dir.display(), error = %e, "cannot create the state or output directory");
        return ExitCode::from(1);
    }
    let _lock = match lock::InstanceLock::acquire(&state_dir) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("freeformd: {e}");
            return ExitCode::from(2);
        }
    };
    // Signals first, so a SIGTERM during recovery is not lost.
    let signals = Signals::register();
    let running = match start(cfg, &transport, state_dir) {
        Ok(r) => r,
        Err(code) => return code,
    };
    let exit = supervise(&running, &signals, config_path, &opts);
    let results = running.shared.run_results();
    stop(running);
    if opts.scans.is_some() {
        if results.len() > 1 {
            crate::out!("{}", run_table(&results));
        }
        if let Some(l) = results.last() {
            crate::out!("{}", last_result_summary(l));
        }
    }
    exit
}

/// `run --scans N`: the built-in instrument measures N parts and no more,
/// so the run does not stop in the middle of part N + 1 (and the next run
/// does not find that part half measured); an I++ instrument likewise
/// measures the plan N times, not N + 1.
fn with_scans(d: DaemonConfig, scans: Option<usize>) -> (Config, Transport) {
    let (mut cfg, mut transport) = (d.config, d.transport);
    let Some(n) = scans else {
        return (cfg, transport);
    };
    if let (0, Transport::Simulated) = (cfg.simulated.scans, &transport) {
        cfg.simulated.scans = n;
    }
    if let Transport::Ipp { ipp, .. } = &mut transport {
        ipp.max_passes = Some(n);
    }
    (cfg, transport)
}

/// What the daemon serves, for the start-up line: `plc=ADDR,http=ADDR`,
/// `tcp-listen=ADDR`, or `none`.
fn listen_addresses(cfg: &Config, transport: &Transport) -> String {
    let plc = cfg.plc.iter().map(|p| format!("plc={}", p.listen));
    let http = cfg.http.iter().map(|h| format!("http={}", h.listen));
    let device = match transport {
        Transport::TcpListen { listen, .. } => Some(format!("tcp-listen={listen}")),
        _ => None,
    };
    let listens: Vec<String> = plc.chain(http).chain(device).collect();
    if listens.is_empty() {
        "none".into()
    } else {
        listens.join(",")
    }
}

/// Recovers the journals and starts every thread.
fn start(cfg: Config, transport: &Transport, state_dir: PathBuf) -> Result<Running, ExitCode> {
    let shared = Arc::new(Shared::new(cfg.clone()));
    let durable = Arc::new(Durable::default());
    let (acc, resume) = accumulator::Accumulator::recover(
        shared.clone(),
        durable.clone(),
        state_dir.clone(),
    )
    .map_err(|e| {
        tracing::error!(state = %state_dir.display(), error = %e, "journal recovery failed");
        ExitCode::from(1)
    })?;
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
    let span = tracing::info_span!("freeformd", instrument = %cfg.instrument.name);
    let in_span = |name: &str, f: Box<dyn FnOnce() + Send>| {
        let sp = span.clone();
        std::thread::Builder::new()
            .name(name.into())
            .spawn(move || sp.in_scope(f))
    };
    let accumulator = in_span("accumulator", Box::new(move || acc.run(rx)));
    let w = worker::Worker::new(shared.clone(), &state_dir, &cfg.output.dir)
        .with_history(open_history(&state_dir));
    let worker = in_span("worker", Box::new(move || w.run()));
    let sinks = span.in_scope(|| start_sinks(&cfg, &shared, &state_dir));
    span.in_scope(|| start_http(&cfg, &shared, &state_dir));
    span.in_scope(|| {
        if let Err(e) = trigger::start(&state_dir, shared.clone()) {
            tracing::warn!(socket = %trigger::socket_path(&state_dir).display(), error = %e, "no trigger socket: freeformd trigger cannot reach this daemon");
        }
    });
    let (simulator, link) =
        span.in_scope(|| start_simulator(&cfg, &state_dir, resume.last_grid_id))?;
    let ctx = crate::sources::Context {
        shared: shared.clone(),
        durable,
        tx,
        resume_token: resume.token,
        resume_grid: resume.grid_id,
        resend_after: resume.resend_after,
        state_dir: state_dir.clone(),
    };
    let source = span.in_scope(|| crate::sources::spawn(transport, link.as_deref(), ctx));
    let (Ok(accumulator), Ok(worker), Ok(source)) = (accumulator, worker, source) else {
        tracing::error!("cannot start the daemon threads");
        return Err(ExitCode::from(1));
    };
    Ok(Running {
        shared,
        state_dir,
        source,
        accumulator,
        worker,
        sinks,
        simulator,
        span,
    })
}

/// The result history, or a warning: results are written without it.
fn open_history(state_dir: &Path) -> Option<crate::history::History> {
    let path = crate::history::path(state_dir);
    crate::history::History::open(&path)
        .inspect_err(|e| tracing::warn!(error = %e, "results are written without the history"))
        .ok()
}

/// The web page, JSON API and /metrics when `[http]` is set; a failure to
/// serve them is logged and acquisition goes on.
fn start_http(cfg: &Config, shared: &Arc<Shared>, state_dir: &Path) {
    let Some(h) = &cfg.http else { return };
    let results = cfg.output.dir.join(&cfg.instrument.name);
    let db = crate::history::path(state_dir);
    match crate::http::start(h, shared.clone(), &db, results) {
        Ok(addr) => tracing::info!(url = %format!("http://{addr}/"), "web page served"),
        Err(e) => {
            tracing::error!(listen = %h.listen, error = %e, "cannot serve the web page; acquisition continues")
        }
    }
}

/// The PLC server and one delivery thread per enabled sink, each from its
/// own outbox.
fn start_sinks(cfg: &Config, shared: &Arc<Shared>, state_dir: &Path) -> Vec<JoinHandle<()>> {
    let plc = Arc::new(Mutex::new(PlcState::default()));
    if let Some(pc) = &cfg.plc {
        if let Ok(mut st) = plc.lock() {
            st.result = newest_result(&cfg.output.dir.join(&cfg.instrument.name));
        }
        match crate::sinks::plc::start(pc, shared.clone(), plc.clone()) {
            Ok(addr) => tracing::info!(%addr, "PLC registers served"),
            Err(e) => {
                tracing::error!(listen = %pc.listen, error = %e, "cannot serve the PLC registers; acquisition continues")
            }
        }
    }
    let mut threads = Vec::new();
    for sink in crate::sinks::enabled(cfg) {
        let outbox = match Outbox::open(&crate::sinks::outbox_dir(state_dir, sink)) {
            Ok(ob) => ob,
            Err(e) => {
                tracing::error!(sink = sink.name(), error = %e, "cannot open the outbox; results stay in the files");
                continue;
            }
        };
        outbox.remove_stale_temporaries();
        match crate::sinks::spawn(sink, cfg, outbox, shared.clone(), &plc) {
            Ok(t) => threads.push(t),
            Err(e) => tracing::error!(sink = sink.name(), error = %e, "cannot start the sink"),
        }
    }
    threads
}

/// The main thread's loop: signals, reloads, the watchdog, the status
/// file, `--scans`. Returns the exit code.
fn supervise(r: &Running, signals: &Signals, config_path: &Path, opts: &RunOptions) -> ExitCode {
    let _main_span = r.span.enter();
    let shared = &r.shared;
    let watchdog = std::env::var("WATCHDOG_USEC")
        .ok()
        .and_then(|u| u.parse::<u64>().ok())
        .map(|u| Duration::from_micros(u / 2));
    let mut last_ping = Instant::now();
    let mut last_status = String::new();
    let mut last_status_file = Instant::now() - Duration::from_secs(10);
    let started_ms = now_ms();
    loop {
        std::thread::sleep(Duration::from_millis(50));
        if signals.term.load(Ordering::SeqCst) {
            tracing::info!("termination requested");
            break;
        }
        if signals.hup.swap(false, Ordering::SeqCst) {
            reload(shared, config_path);
        }
        if shared.fatal.load(Ordering::SeqCst) {
            tracing::error!("stopping after an unrecoverable error");
            return finish(r, started_ms, ExitCode::from(1));
        }
        if r.source.is_finished() || r.accumulator.is_finished() {
            tracing::error!("an acquisition thread stopped unexpectedly");
            return finish(r, started_ms, ExitCode::from(1));
        }
        if let Some(n) = opts.scans {
            if shared.results.load(Ordering::SeqCst) >= n {
                tracing::info!(results = n, "requested number of scans done");
                break;
            }
        }
        if watchdog.is_some_and(|w| last_ping.elapsed() >= w) {
            sd_notify("WATCHDOG=1");
            last_ping = Instant::now();
        }
        let st = shared.status();
        if st != last_status {
            sd_notify(&format!("STATUS={st}"));
            last_status = st;
        }
        if last_status_file.elapsed() >= Duration::from_millis(500) {
            status::write_status_file(shared, &r.state_dir, started_ms);
            last_status_file = Instant::now();
        }
    }
    finish(r, started_ms, ExitCode::SUCCESS)
}

/// Says "stopped" everywhere a person or a PLC looks, then returns `code`.
fn finish(r: &Running, started_ms: u64, code: ExitCode) -> ExitCode {
    sd_notify("STOPPING=1");
    r.shared.set_status(DaemonState::Stopped, "stopped".into());
    status::write_status_file(&r.shared, &r.state_dir, started_ms);
    code
}

/// The orderly stop: source and accumulator first (the journal is synced),
/// then the worker (up to 3 s), then the sinks (up to 5 s overall).
fn stop(r: Running) {
    let _main_span = r.span.enter();
    let shared = &r.shared;
    shared.shutdown.store(true, Ordering::SeqCst);
    shared.wake_worker();
    // The source closes its port and drops its sender; the accumulator then
    // drains the channel and syncs the journal.
    let _ = r.source.join();
    let _ = r.accumulator.join();
    if let Some(s) = r.simulator {
        let _ = s.stop();
    }
    // Give a running job a few seconds; otherwise it stays parked in the
    // pending queue and is redone at the next start.
    if join_within(r.worker, Instant::now() + Duration::from_secs(3)).is_err() {
        tracing::warn!("processing parked: it resumes at the next start");
    }
    // Sinks get a few seconds to deliver what is queued (and to say
    // `offline`); anything left is delivered after the next start.
    shared.sinks_stop.store(true, Ordering::SeqCst);
    let deadline = Instant::now() + Duration::from_secs(5);
    for t in r.sinks {
        let _ = join_within(t, deadline);
    }
    tracing::info!("stopped");
}

/// Every file a result directory gets with `cfg`, in the order they are
/// written (`failure.json` instead of the result's files when a grid
/// fails): the start line names them beside the sinks, so an administrator
/// sees that `[qif]` and `[aqdef]` were read.
fn output_files(cfg: &Config) -> String {
    use crate::config::{FileName, OutputFormat};
    OutputFormat::ALL
        .iter()
        .filter_map(|f| match f.file_name(cfg)? {
            FileName::One(name) => Some(name.to_string()),
            FileName::Figures => cfg.plots.enabled.then(|| "figures".to_string()),
        })
        .collect::<Vec<_>>()
        .join(",")
}

/// What `run --scans N` prints when it is done: the last grid, then the
/// summary `freeformd process` prints, and where the files are.
/// One row per result of this run: grid, verdict, coverage, the nodes
/// missed (`counters.misses`), the part serial and Sq of the roughness and
/// waviness per cut-off (µm) with the number of the verdict's warnings (the
/// summary of the last grid below says them), then a blank line.
fn run_table(results: &[crate::runtime::LastResult]) -> String {
    use crate::util::num::sig;
    use std::fmt::Write as _;
    let mut s = String::from("this run's results (Sq in µm per cut-off, roughness / waviness):\n");
    let _ = writeln!(
        s,
        "  {:>6}  {:<13}  {:>8}  {:>6}  {:<12}  parameters",
        "grid", "verdict", "coverage", "misses", "part"
    );
    for l in results {
        let record = Record::load(Path::new(&l.dir));
        let misses = record
            .as_ref()
            .ok()
            .and_then(Record::grid)
            .map_or("-".into(), |g| g.counters.misses.to_string());
        let part = record
            .as_ref()
            .ok()
            .and_then(Record::part)
            .and_then(|p| p.serial_str())
            .unwrap_or("-")
            .to_string();
        let params = match record {
            Ok(Record::Result(r)) => {
                let sq = r
                    .filters
                    .iter()
                    .map(|f| {
                        let sq = |a: &Option<crate::areal::ArealParameters>| {
                            a.as_ref().map_or("-".into(), |a| sig(a.Sq * 1e3, 3))
                        };
                        format!(
                            "{} mm {} / {}",
                            sig(f.cutoff_mm, 3),
                            sq(&f.roughness),
                            sq(&f.waviness)
                        )
                    })
                    .collect::<Vec<_>>()
                    .join(", ");
                match r.verdict.warnings.len() {
                    0 => sq,
                    1 => format!("{sq}; 1 warning"),
                    n => format!("{sq}; {n} warnings"),
                }
            }
            Ok(Record::Failure(f)) => f.failure,
            Err(e) => e.to_string(),
        };
        let coverage = format!("{} %", sig(l.coverage * 100.0, 3));
        let _ = writeln!(
            s,
            "  {:>6}  {:<13}  {:>8}  {misses:>6}  {part:<12}  {params}",
            l.grid_id, l.verdict, coverage
        );
    }
    s.push('\n');
    s
}

fn last_result_summary(l: &crate::runtime::LastResult) -> String {
    use std::fmt::Write as _;
    let mut s = format!(
        "grid {} ({} points, coverage {} %): {}\n",
        l.grid_id,
        l.points,
        crate::util::num::sig(l.coverage * 100.0, 3),
        l.verdict
    );
    match Record::load(Path::new(&l.dir)) {
        Ok(Record::Result(r)) => s.push_str(&crate::output::report::summary(&r)),
        Ok(Record::Failure(f)) => {
            let _ = writeln!(s, "  not evaluated: {}", f.failure);
        }
        Err(e) => {
            let _ = writeln!(s, "  {e}");
        }
    }
    let _ = writeln!(s, "results in {}", l.dir);
    s
}

/// Joins `t` if it finishes before `deadline`; otherwise leaves it.
fn join_within(t: JoinHandle<()>, deadline: Instant) -> Result<(), JoinHandle<()>> {
    while !t.is_finished() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    if t.is_finished() {
        let _ = t.join();
        Ok(())
    } else {
        Err(t)
    }
}

/// What the PLC showed before a restart: the newest result below `dir` (by
/// the grid's end time).
fn newest_result(dir: &Path) -> Option<PlcResult> {
    crate::util::fs::visible_entries(dir)
        .ok()?
        .into_iter()
        .filter_map(|d| match Record::load(&d) {
            Ok(r @ Record::Result(_)) => Some(r),
            _ => None,
        })
        .max_by(|a, b| ended(a).cmp(ended(b)))
        .map(|r| PlcResult::of(&Summary::new(&r, "", Files::default())))
}

fn ended(r: &Record) -> &str {
    r.grid().map_or("", |g| g.ended.as_str())
}

fn reload(shared: &Shared, path: &Path) {
    match Config::load_daemon(path) {
        Ok(new) => {
            let old = shared.config();
            if !new.same_instrument(&old) || new.state != old.state || new.output != old.output {
                tracing::warn!(
                    "[instrument] and transport tables, [state] and [output] changes take effect at the next restart"
                );
            }
            if new.mqtt != old.mqtt || new.plc != old.plc {
                tracing::warn!("[mqtt] and [plc] changes take effect at the next restart");
            }
            let mut merged = new;
            merged.keep_instrument_of(&old);
            merged.state = old.state.clone();
            merged.output = old.output.clone();
            shared.set_config(merged);
            tracing::info!(config = %path.display(), "configuration reloaded");
        }
        Err(e) => tracing::error!(error = %e, "configuration not reloaded; keeping the old one"),
    }
}

/// The built-in simulated instrument (`transport = "simulated"`), on a pty
/// pair behind a link in the state directory: (the simulator, the link).
fn start_simulator(
    cfg: &Config,
    state_dir: &Path,
    open_grid: Option<u32>,
) -> Result<(Option<CmmlDevice>, Option<PathBuf>), ExitCode> {
    if cfg.instrument.transport != TransportKind::Simulated {
        return Ok((None, None));
    }
    let link = state_dir.join("simulated.pty");
    match simulator(cfg, &link, open_grid) {
        Ok(s) => {
            tracing::info!(pty = %link.display(), surface = %cfg.simulated.surface.as_str(), "simulated CMM started");
            Ok((Some(s), Some(link)))
        }
        Err(e) => {
            tracing::error!(error = %e, "cannot start the simulated CMM");
            Err(ExitCode::from(1))
        }
    }
}

fn simulator(cfg: &Config, link: &Path, open_grid: Option<u32>) -> std::io::Result<CmmlDevice> {
    let s = &cfg.simulated;
    let count = if s.scans == 0 { usize::MAX } else { s.scans };
    let parts = s.clone();
    let scans = (0..count).map(move |k| simulated_part(&parts, k));
    let first_grid_id = next_grid_id(&cfg.output.dir.join(&cfg.instrument.name))
        .max(open_grid.map_or(1, |g| g.saturating_add(1)));
    let opts = DeviceOptions {
        first_grid_id,
        rate: s.rate,
        idle: Duration::from_millis(s.idle_ms),
        link: link.to_path_buf(),
    };
    CmmlDevice::start(scans, opts)
}

/// The `k`-th part (0-based) the built-in instrument measures.
fn simulated_part(s: &crate::config::SimulatedConfig, k: usize) -> crate::scan::Scan {
    use crate::sim::{generate, ScanSpec};
    let mut spec = ScanSpec::for_surface(simulated_surface(s.surface));
    if let Some([nu, nv]) = s.lattice {
        (spec.nu, spec.nv) = (nu, nv);
    }
    if let Some(h) = s.spacing_mm {
        // The jitter is the instrument's positioning noise, a fixed
        // fraction of the spacing it was set for.
        spec.jitter *= h / spec.spacing;
        spec.spacing = h;
    }
    spec.seed = s.seed + k as u64;
    spec.texture.random = Some((s.sq_of_part(k), s.correlation_mm));
    spec.texture.sine = s.waviness.map(|w| (w.amplitude_mm, w.wavelength_mm));
    generate(&spec).scan
}

/// The part `[simulated] surface` names; the sphere and the cylinder have
/// a radius of 10 mm.
fn simulated_surface(name: SurfaceName) -> Surface {
    match name {
        SurfaceName::Paper => Surface::Paper,
        SurfaceName::Knee => Surface::Knee,
        SurfaceName::Plane => Surface::Plane,
        SurfaceName::Sphere => Surface::Sphere { radius: 10.0 },
        SurfaceName::Cylinder => Surface::Cylinder { radius: 10.0 },
    }
}

/// One past the largest grid id with a result directory under `dir`, so
/// that the built-in instrument, which starts afresh at every run, does not
/// measure "grid 1" again and land in `1.1/`.
fn next_grid_id(dir: &Path) -> u32 {
    let names = crate::util::fs::visible_entries(dir).unwrap_or_default();
    let largest = names
        .iter()
        .filter_map(|p| {
            p.file_name()?
                .to_str()?
                .split('.')
                .next()?
                .parse::<u32>()
                .ok()
        })
        .max();
    largest.map_or(1, |g| g.saturating_add(1))
}

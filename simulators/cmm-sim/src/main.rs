//! `cmm-sim`: the simulated CMM.

mod serve_ipp;

use clap::{CommandFactory, Parser, Subcommand, ValueEnum};
use cmm_sim::modbus::{ModbusFaults, ModbusOptions, ModbusSim};
use cmm_sim::serial::{SerialFaults, SerialOptions, SerialSim, TcpRole};
use cmm_sim::{generate, truth_csv, ScanSpec, SurfaceName, Texture};
use freeformd::protocol::cmml::ScanOrder;
use freeformd::protocol::modbus_map::WordOrder;
use freeformd::scan::Scan;
use freeformd::util::cli_docs::DocsCommand;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Parser)]
#[command(
    name = "cmm-sim",
    version,
    about = "Simulated coordinate measuring machine"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a lattice scan (and optionally its ground truth) as CSV.
    Generate {
        #[command(flatten)]
        part: PartArgs,
        /// Scan CSV to write.
        #[arg(long)]
        out: PathBuf,
        /// Ground-truth CSV to write.
        #[arg(long)]
        truth: Option<PathBuf>,
        /// The I++ plan of the same lattice on the form (i,j,x,y,z,nx,ny,nz).
        #[arg(long)]
        plan: Option<PathBuf>,
    },
    /// Play the instrument: stream scans over serial (CMML/1) or Modbus.
    Serve(Box<ServeArgs>),
    /// Play a CMM controller: an I++ DME server over TCP.
    ServeIpp(Box<serve_ipp::ServeIppArgs>),
    #[command(flatten)]
    Docs(DocsCommand),
}

#[derive(clap::Args, Clone)]
struct PartArgs {
    /// paper | knee | plane | sphere | cylinder | file:PATH
    #[arg(long, default_value = "knee")]
    surface: String,
    /// Radius for sphere and cylinder (mm).
    #[arg(long, default_value_t = 10.0)]
    radius: f64,
    /// Lattice size nu,nv (default: the surface's own).
    #[arg(long)]
    lattice: Option<String>,
    /// Grid spacing (mm) on the instrument plane.
    #[arg(long)]
    spacing: Option<f64>,
    /// Probe position jitter, standard deviation (mm).
    #[arg(long)]
    jitter: Option<f64>,
    /// Gaussian random texture Sq (mm); 0 disables.
    #[arg(long, default_value_t = 0.001)]
    sq: f64,
    /// Correlation length of the random texture (mm).
    #[arg(long, default_value_t = 0.1)]
    correlation: f64,
    /// Sinusoid amplitude (mm), with --wavelength (geodesic, mm).
    #[arg(long)]
    amplitude: Option<f64>,
    /// Sinusoid wavelength (mm, geodesic), with --amplitude.
    #[arg(long, default_value_t = 0.8)]
    wavelength: f64,
    /// Random seed of texture and jitter (scan k of a run uses seed + k).
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

#[derive(Clone, Copy, ValueEnum)]
enum Transport {
    Serial,
    /// CMML/1 over TCP, as a serial device server carries it: listening
    /// on --listen, or connecting to --connect.
    Tcp,
    ModbusTcp,
    ModbusRtu,
}

#[derive(Clone, Copy, ValueEnum)]
enum Order {
    Raster,
    Serpentine,
}

#[derive(clap::Args)]
struct ServeArgs {
    #[command(flatten)]
    part: PartArgs,
    /// The link: CMML/1 on a pty, Modbus TCP on --listen, or Modbus RTU on a pty.
    #[arg(long, value_enum, default_value = "serial")]
    transport: Transport,
    /// Stable symlink to the pty (serial, modbus-rtu).
    #[arg(long)]
    link: Option<PathBuf>,
    /// A part serial for GRID's serial field (serial, tcp), one per scan in
    /// turn; repeat it for several.
    #[arg(long = "part-serial")]
    part_serials: Vec<String>,
    /// Listen address (modbus-tcp, tcp); port 0 picks a free one.
    #[arg(long, default_value = "127.0.0.1:1502")]
    listen: String,
    /// tcp: connect to a host listening here (freeformd's tcp-listen)
    /// instead of listening.
    #[arg(long)]
    connect: Option<String>,
    /// Modbus unit (slave) id the device answers to.
    #[arg(long, default_value_t = 1)]
    unit_id: u8,
    /// Modbus float word order: ABCD, CDAB, BADC or DCBA.
    #[arg(long, default_value = "ABCD")]
    word_order: String,
    /// Device identity: in HELLO (serial); its digits are the Modbus
    /// DEVICE_ID register.
    #[arg(long, default_value = "CMM01")]
    device_id: String,
    /// Honour $ACK/$NAK and keep a resend ring (serial).
    #[arg(long)]
    acks: bool,
    /// Points per second (0 = as fast as the link allows).
    #[arg(long, default_value_t = 2000.0)]
    rate: f64,
    /// Number of scans (0 = forever).
    #[arg(long, default_value_t = 1)]
    scans: usize,
    /// Idle time between scans (ms).
    #[arg(long, default_value_t = 1000)]
    idle_ms: u64,
    /// Probing order of the lattice nodes.
    #[arg(long, value_enum, default_value = "raster")]
    order: Order,
    /// Modbus device queue (points).
    #[arg(long, default_value_t = 65536)]
    queue: usize,
    /// Modbus: drop points when the queue is full (sets the overrun bit).
    #[arg(long)]
    overrun: bool,
    // Serial faults: probabilities per message, 0 to 1. Each injected
    // fault is logged at DEBUG (RUST_LOG=debug), one INFO line per grid.
    /// Serial: probability per line of random bytes before it (0 to 1).
    #[arg(long, default_value_t = 0.0, help_heading = "Serial faults")]
    garbage: f64,
    /// Serial: probability per line of a wrong checksum (0 to 1); resent only on NAK.
    #[arg(long, default_value_t = 0.0, help_heading = "Serial faults")]
    bad_crc: f64,
    /// Serial: probability per line of a line cut short, no checksum or end (0 to 1).
    #[arg(long, default_value_t = 0.0, help_heading = "Serial faults")]
    truncated: f64,
    /// Serial: probability per line of a line over the 200-byte limit (0 to 1).
    #[arg(long, default_value_t = 0.0, help_heading = "Serial faults")]
    overlong: f64,
    /// Serial: probability per point that it is never sent, a SEQ gap (0 to 1).
    #[arg(long, default_value_t = 0.0, help_heading = "Serial faults")]
    drop: f64,
    /// Serial: probability per point that it is sent twice with the same SEQ (0 to 1).
    #[arg(long, default_value_t = 0.0, help_heading = "Serial faults")]
    dup_same: f64,
    /// Serial: probability per point of an extra point for a sent node with other coordinates (0 to 1).
    #[arg(long, default_value_t = 0.0, help_heading = "Serial faults")]
    dup_different: f64,
    /// Serial: probability per message that a SEQ number is skipped (0 to 1).
    #[arg(long, default_value_t = 0.0, help_heading = "Serial faults")]
    seq_gap: f64,
    /// Serial: the points of each scan in random order (SEQ stays sequential).
    #[arg(long, help_heading = "Serial faults")]
    out_of_order: bool,
    /// Stall before point K (a count from 0 across the session) for S seconds: K:S.
    #[arg(long, help_heading = "Serial faults")]
    stall: Option<String>,
    /// Close the port (serial; reopened after 1 s) or drop the connections
    /// (modbus-tcp) at point K (a count from 0 across the session).
    #[arg(long, help_heading = "Serial faults")]
    hangup_at: Option<usize>,
    /// tcp: the peer vanishes without FIN before point K (a count from 0
    /// across the session; half-open), until the host drops the connection.
    #[arg(long, help_heading = "Serial faults")]
    half_open_at: Option<usize>,
    /// Serial: reboot (HELLO with resume_grid, SEQ back to 1) before point K
    /// (a count from 0 across the session).
    #[arg(long, help_heading = "Serial faults")]
    reboot_at: Option<usize>,
    // Modbus faults.
    /// Modbus: probability per request of a slow reply (0 to 1) and its delay
    /// in milliseconds: P:MS, e.g. 0.1:500.
    #[arg(long, help_heading = "Modbus faults")]
    slow: Option<String>,
    /// Modbus: probability per request of no reply at all (0 to 1).
    #[arg(long, default_value_t = 0.0, help_heading = "Modbus faults")]
    missing: f64,
    /// Modbus: probability per request of an exception reply (0 to 1).
    #[arg(long, default_value_t = 0.0, help_heading = "Modbus faults")]
    exception: f64,
    /// Modbus: encode floats in this word order (ABCD, CDAB, BADC or DCBA)
    /// regardless of --word-order.
    #[arg(long, help_heading = "Modbus faults")]
    wrong_word_order: Option<String>,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Generate {
            part,
            out,
            truth,
            plan,
        } => match plan.map(|p| run_plan(&part, &p)) {
            Some(Err(code)) => code,
            _ => run_generate(&part, &out, truth.as_ref()),
        },
        Command::Docs(d) => d.run(Cli::command(), "1"),
        Command::ServeIpp(args) => match serve_ipp::run(*args) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("cmm-sim: {e}");
                ExitCode::from(2)
            }
        },
        Command::Serve(args) => match run_serve(*args) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("cmm-sim: {e}");
                ExitCode::from(2)
            }
        },
    }
}

fn spec_of(part: &PartArgs) -> Result<ScanSpec, String> {
    let name = part.surface.parse::<SurfaceName>().map_err(|_| {
        format!(
            "unknown surface {:?} (paper, knee, plane, sphere, cylinder, file:PATH)",
            part.surface
        )
    })?;
    let mut spec = ScanSpec::for_surface(cmm_sim::part(name, part.radius));
    if let Some(l) = &part.lattice {
        let parts: Vec<Option<usize>> = l.split(',').map(|s| s.trim().parse().ok()).collect();
        match parts.as_slice() {
            [Some(nu), Some(nv)] if *nu >= 2 && *nv >= 2 => {
                spec.nu = *nu;
                spec.nv = *nv;
            }
            _ => {
                return Err(format!(
                    "--lattice {l:?} is not two whole numbers >= 2 like 60,35"
                ))
            }
        }
    }
    if let Some(s) = part.spacing {
        spec.spacing = s;
    }
    if let Some(j) = part.jitter {
        spec.jitter = j;
    }
    spec.seed = part.seed;
    spec.texture = Texture {
        sine: part.amplitude.map(|amp| (amp, part.wavelength)),
        random: (part.sq > 0.0).then_some((part.sq, part.correlation)),
    };
    Ok(spec)
}

/// The scan(s) a part describes: a replayed file, or generated ones
/// (seed + k for the k-th scan, so repeated scans differ like real ones).
fn scans_of(part: &PartArgs, count: usize) -> Result<Vec<Scan>, String> {
    if let Some(path) = part.surface.strip_prefix("file:") {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{path}: {e}"))?;
        let scan = Scan::from_csv(&text).map_err(|e| format!("{path}: {e}"))?;
        return Ok(vec![scan; count]);
    }
    let spec = spec_of(part)?;
    Ok((0..count as u64)
        .map(|k| {
            generate(&ScanSpec {
                seed: spec.seed + k,
                ..spec.clone()
            })
            .scan
        })
        .collect())
}

/// `generate --plan`: the nominal lattice of the part's form for `[ipp]`.
fn run_plan(part: &PartArgs, plan: &PathBuf) -> Result<(), ExitCode> {
    let text = spec_of(part).map(|s| cmm_sim::ipp::plan_csv(&s.surface, s.nu, s.nv, s.spacing));
    match text.map(|t| std::fs::write(plan, t).map_err(|e| format!("{}: {e}", plan.display()))) {
        Ok(Ok(())) => Ok(()),
        Ok(Err(e)) | Err(e) => {
            eprintln!("cmm-sim: {e}");
            Err(ExitCode::from(2))
        }
    }
}

fn run_generate(part: &PartArgs, out: &PathBuf, truth: Option<&PathBuf>) -> ExitCode {
    if let Some(path) = part.surface.strip_prefix("file:") {
        // Replay a recorded scan unchanged.
        return match std::fs::copy(path, out) {
            Ok(_) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("cmm-sim: {path}: {e}");
                ExitCode::FAILURE
            }
        };
    }
    let spec = match spec_of(part) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("cmm-sim: {e}");
            return ExitCode::from(2);
        }
    };
    let g = generate(&spec);
    if let Err(e) = std::fs::write(out, g.scan.to_csv()) {
        eprintln!("cmm-sim: {}: {e}", out.display());
        return ExitCode::FAILURE;
    }
    if let Some(t) = truth {
        if let Err(e) = std::fs::write(t, truth_csv(&g)) {
            eprintln!("cmm-sim: {}: {e}", t.display());
            return ExitCode::FAILURE;
        }
    }
    ExitCode::SUCCESS
}

fn parse_pair<A: std::str::FromStr, B: std::str::FromStr>(
    s: &str,
    what: &str,
) -> Result<(A, B), String> {
    let (a, b) = s
        .split_once(':')
        .ok_or_else(|| format!("--{what} {s:?}: expected A:B"))?;
    match (a.parse(), b.parse()) {
        (Ok(a), Ok(b)) => Ok((a, b)),
        _ => Err(format!("--{what} {s:?}: expected two numbers A:B")),
    }
}

fn run_serve(a: ServeArgs) -> Result<(), String> {
    let forever = a.scans == 0;
    // "Forever" replays a long run of distinct scans.
    let scans = scans_of(&a.part, if forever { 10_000 } else { a.scans })?;
    let order = match a.order {
        Order::Raster => ScanOrder::Raster,
        Order::Serpentine => ScanOrder::Serpentine,
    };
    let word_order = WordOrder::parse(&a.word_order).ok_or_else(|| {
        format!(
            "--word-order {:?}: one of ABCD CDAB BADC DCBA",
            a.word_order
        )
    })?;
    let stall = a
        .stall
        .as_deref()
        .map(|s| {
            parse_pair::<usize, f64>(s, "stall").map(|(k, secs)| (k, Duration::from_secs_f64(secs)))
        })
        .transpose()?;
    match a.transport {
        Transport::Serial | Transport::Tcp => {
            let opts = SerialOptions {
                device_id: a.device_id.clone(),
                order,
                rate: a.rate,
                idle: Duration::from_millis(a.idle_ms),
                acks: a.acks,
                linger: forever,
                link: a.link.clone(),
                serials: a.part_serials.clone(),
                faults: SerialFaults {
                    garbage: a.garbage,
                    bad_crc: a.bad_crc,
                    truncated: a.truncated,
                    overlong: a.overlong,
                    drop: a.drop,
                    duplicate_same: a.dup_same,
                    duplicate_different: a.dup_different,
                    seq_gap: a.seq_gap,
                    out_of_order: a.out_of_order,
                    stall,
                    hangup_at: a.hangup_at,
                    half_open_at: a.half_open_at,
                    reboot_at: a.reboot_at,
                },
                seed: a.part.seed,
                ..SerialOptions::default()
            };
            let sim = start_line_device(&a, scans, opts)?;
            sim.join().map_err(|e| e.to_string())
        }
        Transport::ModbusTcp | Transport::ModbusRtu => {
            let (slow, slow_ms) = match a.slow.as_deref() {
                Some(s) => parse_pair::<f64, u64>(s, "slow")?,
                None => (0.0, 0),
            };
            let wrong = a
                .wrong_word_order
                .as_deref()
                .map(|w| {
                    WordOrder::parse(w).ok_or_else(|| {
                        format!("--wrong-word-order {w:?}: one of ABCD CDAB BADC DCBA")
                    })
                })
                .transpose()?;
            let device_id = a
                .device_id
                .trim_start_matches(|c: char| !c.is_ascii_digit())
                .parse()
                .unwrap_or(1);
            let opts = ModbusOptions {
                device_id,
                unit_id: a.unit_id,
                word_order,
                order,
                rate: a.rate,
                idle: Duration::from_millis(a.idle_ms),
                queue: a.queue,
                overrun: a.overrun,
                faults: ModbusFaults {
                    slow,
                    slow_ms,
                    missing: a.missing,
                    exception: a.exception,
                    wrong_word_order: wrong,
                    hangup_after: a.hangup_at.map(|k| k as u32),
                },
                seed: a.part.seed,
                ..ModbusOptions::default()
            };
            let sim = match a.transport {
                Transport::ModbusTcp => {
                    let addr = a.listen.parse().map_err(|_| {
                        format!(
                            "--listen {:?} is not an address like 127.0.0.1:1502",
                            a.listen
                        )
                    })?;
                    let sim = ModbusSim::start_tcp(scans, opts, addr)
                        .map_err(|e| format!("cannot listen on {}: {e}", a.listen))?;
                    println!("{}", sim.addr.map(|a| a.to_string()).unwrap_or_default());
                    sim
                }
                _ => {
                    let sim = ModbusSim::start_rtu(scans, opts, a.link.clone())
                        .map_err(|e| format!("cannot open a pty pair: {e}"))?;
                    println!(
                        "{}",
                        sim.path
                            .as_ref()
                            .map(|p| p.display().to_string())
                            .unwrap_or_default()
                    );
                    sim
                }
            };
            while forever || !sim.finished() {
                std::thread::sleep(Duration::from_millis(100));
            }
            sim.stop();
            Ok(())
        }
    }
}

/// The CMML/1 device on a pty (printing its path) or on TCP (printing the
/// address it listens on, or the one it connects to).
fn start_line_device(
    a: &ServeArgs,
    scans: Vec<Scan>,
    opts: SerialOptions,
) -> Result<SerialSim, String> {
    if !matches!(a.transport, Transport::Tcp) {
        let sim =
            SerialSim::start(scans, opts).map_err(|e| format!("cannot open a pty pair: {e}"))?;
        println!("{}", sim.path().display());
        return Ok(sim);
    }
    let role = match &a.connect {
        Some(c) => TcpRole::Connect(c.clone()),
        None => TcpRole::Listen(a.listen.parse().map_err(|_| {
            format!(
                "--listen {:?} is not an address like 127.0.0.1:4001",
                a.listen
            )
        })?),
    };
    let sim = SerialSim::start_tcp(scans, opts, role)
        .map_err(|e| format!("cannot listen on {}: {e}", a.listen))?;
    match (&a.connect, sim.addr) {
        (Some(c), _) => println!("{c}"),
        (None, Some(addr)) => println!("{addr}"),
        (None, None) => {}
    }
    Ok(sim)
}

//! Layer 4: acquisition. Each transport turns what its device sends into
//! [`Event`]s for the accumulator and acknowledges only what the
//! [`Durable`] watermark says is on disk. Sources never import sinks or
//! output.
//!
//! Each source is given its variant of the typed [`Transport`], resolved
//! once when the configuration was loaded: no source reads a key, nor
//! stands a default in for one validation "guaranteed".
//!
//! Adding a transport: a file here, a variant of `config::TransportKind`
//! and of `config::Transport` (its table and resolution in `config/`), and
//! an arm in [`spawn`]; the compiler lists what else must know of it.

pub mod async_tty;
pub mod events;
pub mod folder;
pub mod grid_counter;
pub mod ipp;
pub mod modbus;
pub mod seq;
pub mod serial;
pub mod stream;
pub mod xyz;

use crate::config::{FolderConfig, IppConfig, Line, ModbusOptions, Transport};
pub use events::{Durable, Event, WholeGrid};
use std::path::{Path, PathBuf};
use std::sync::mpsc::SyncSender;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use stream::{Endpoint, Opener};

/// Lets a log line through at most once per `every`, counting what it
/// held back in between (a noisy line must not flood the journal of the
/// system, nor go unmentioned).
#[derive(Debug)]
pub(crate) struct LogThrottle {
    every: Duration,
    last: Option<Instant>,
    held_back: u64,
}

impl LogThrottle {
    pub fn new(every: Duration) -> LogThrottle {
        LogThrottle {
            every,
            last: None,
            held_back: 0,
        }
    }

    /// `Some(held back since the last line)` when a line may be logged now.
    pub fn allow(&mut self, now: Instant) -> Option<u64> {
        if self
            .last
            .is_some_and(|t| now.duration_since(t) < self.every)
        {
            self.held_back += 1;
            return None;
        }
        self.last = Some(now);
        Some(std::mem::take(&mut self.held_back))
    }
}

/// What every source is given.
pub struct Context {
    pub shared: Arc<crate::runtime::Shared>,
    pub(crate) durable: Arc<Durable>,
    pub(crate) tx: SyncSender<Event>,
    /// Highest journaled token at start-up (where the stream goes on).
    pub(crate) resume_token: Option<u64>,
    /// The grid still open at start-up, which the source resumes.
    pub resume_grid: Option<u32>,
    /// The open grid's journal lost records after this token (CMML/1 with
    /// acks asks the device for them again).
    pub resend_after: Option<u64>,
    /// The instance's state directory (the xyz source keeps its grid
    /// counter there).
    pub(crate) state_dir: PathBuf,
}

/// A serial port is never dropped for silence (only a TCP link to a
/// device server can be half-open).
const NO_IDLE_TIMEOUT: Duration = Duration::MAX;

/// The built-in instrument's pty takes any speed; this is the one asked.
const SIMULATED_BAUD: u32 = 115_200;

/// Starts the source thread of `transport`. `simulated` is the pty of the
/// built-in instrument (`transport = "simulated"`).
pub fn spawn(
    transport: &Transport,
    simulated: Option<&Path>,
    ctx: Context,
) -> std::io::Result<JoinHandle<()>> {
    let run: Box<dyn FnOnce() + Send> = match transport {
        Transport::Serial { path, baud, line } => {
            let endpoint = Endpoint::Serial {
                path: path.clone(),
                baud: *baud,
            };
            line_source(Opener::new(endpoint, NO_IDLE_TIMEOUT), line, ctx)
        }
        Transport::Tcp {
            address,
            idle_timeout,
            line,
        } => {
            let endpoint = Endpoint::TcpConnect {
                address: address.clone(),
            };
            line_source(Opener::new(endpoint, *idle_timeout), line, ctx)
        }
        Transport::TcpListen {
            listen,
            idle_timeout,
            line,
        } => {
            let endpoint = Endpoint::TcpListen {
                listen: listen.clone(),
            };
            line_source(Opener::new(endpoint, *idle_timeout), line, ctx)
        }
        // The built-in instrument speaks CMML/1 and always acknowledges.
        Transport::Simulated => {
            let Some(path) = simulated else {
                return Err(std::io::Error::other(
                    "transport \"simulated\" without its pseudo-terminal",
                ));
            };
            let endpoint = Endpoint::Serial {
                path: path.to_path_buf(),
                baud: SIMULATED_BAUD,
            };
            let line = Line::Cmml { acks: true };
            line_source(Opener::new(endpoint, NO_IDLE_TIMEOUT), &line, ctx)
        }
        Transport::ModbusTcp { address, modbus } => {
            modbus_source(modbus::Link::Tcp(address.clone()), modbus, ctx)
        }
        Transport::ModbusRtu {
            path,
            baud,
            parity,
            stop_bits,
            modbus,
        } => {
            let link = modbus::Link::Rtu {
                path: path.clone(),
                baud: *baud,
                parity: *parity,
                stop_bits: *stop_bits,
            };
            modbus_source(link, modbus, ctx)
        }
        Transport::Ipp {
            address,
            timeout,
            ipp,
        } => ipp_source(address, *timeout, ipp, ctx),
        Transport::Folder(folder) => folder_source(folder, ctx),
    };
    let span = tracing::Span::current();
    std::thread::Builder::new()
        .name("source".into())
        .spawn(move || span.in_scope(run))
}

/// A serial line (or a TCP link to one) speaking CMML/1 or plain xyz lists.
fn line_source(opener: Opener, line: &Line, ctx: Context) -> Box<dyn FnOnce() + Send> {
    match line {
        Line::Cmml { acks } => {
            let s = serial::SerialSource {
                acks: *acks,
                shared: ctx.shared,
                durable: ctx.durable,
                tx: ctx.tx,
                resume_token: ctx.resume_token,
                resume_grid: ctx.resume_grid,
                resend_after: ctx.resend_after,
            };
            Box::new(move || s.run(opener))
        }
        Line::Xyz(x) => {
            let [nu, nv] = x.lattice;
            let s = xyz::XyzSource {
                format: x.format.clone(),
                skip_header: x.skip_header,
                nu,
                nv,
                order: x.order,
                idle_gap: x.idle_gap,
                shared: ctx.shared,
                tx: ctx.tx,
                grid_counter: ctx.state_dir.join("xyz-next-grid"),
            };
            Box::new(move || s.run(opener))
        }
    }
}

/// An I++ DME client measuring the `[ipp]` plan.
fn ipp_source(
    address: &str,
    timeout: Duration,
    ipp: &IppConfig,
    ctx: Context,
) -> Box<dyn FnOnce() + Send> {
    let s = ipp::IppSource {
        address: address.to_string(),
        timeout,
        cfg: ipp.clone(),
        shared: ctx.shared,
        durable: ctx.durable,
        tx: ctx.tx,
        resume_token: ctx.resume_token,
        grid_counter: ctx.state_dir.join("ipp-next-grid"),
    };
    Box::new(move || s.run())
}

/// The watched export folder of `[folder]`.
fn folder_source(folder: &FolderConfig, ctx: Context) -> Box<dyn FnOnce() + Send> {
    let s = folder::FolderSource {
        cfg: folder.clone(),
        shared: ctx.shared,
        durable: ctx.durable,
        tx: ctx.tx,
        state: ctx.state_dir.join("folder"),
    };
    Box::new(move || s.run())
}

fn modbus_source(
    link: modbus::Link,
    opts: &ModbusOptions,
    ctx: Context,
) -> Box<dyn FnOnce() + Send> {
    let s = modbus::ModbusSource {
        link,
        unit_id: opts.unit_id,
        word_order: opts.word_order,
        poll: opts.poll,
        timeout: opts.timeout,
        shared: ctx.shared,
        durable: ctx.durable,
        tx: ctx.tx,
        resume_token: ctx.resume_token,
    };
    Box::new(move || s.run())
}

//! Layer 4: acquisition. Each transport turns what its device sends into
//! [`Event`]s for the accumulator and acknowledges only what the
//! [`Durable`] watermark says is on disk. Sources never import sinks or
//! output.
//!
//! Adding a transport: a file here, a variant of
//! `config::TransportKind` (with its keys in `config/instrument.rs`), and an
//! arm in [`spawn`]; the compiler lists what else must know of it.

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

use crate::config::{AckMode, InstrumentConfig, LineProtocol, TransportKind};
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
pub struct LogThrottle {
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
    pub durable: Arc<Durable>,
    pub tx: SyncSender<Event>,
    /// Highest journaled token at start-up (where the stream goes on).
    pub resume_token: Option<u64>,
    /// The grid still open at start-up, which the source resumes.
    pub resume_grid: Option<u32>,
    /// The instance's state directory (the xyz source keeps its grid
    /// counter there).
    pub state_dir: PathBuf,
}

/// Starts the source thread of `ins`. `simulated` is the pty of the
/// built-in instrument (`transport = "simulated"`).
pub fn spawn(
    ins: &InstrumentConfig,
    simulated: Option<&Path>,
    ctx: Context,
) -> std::io::Result<JoinHandle<()>> {
    let run: Box<dyn FnOnce() + Send> = match ins.transport {
        TransportKind::Serial => {
            let path = ins.path.clone().unwrap_or_default();
            let endpoint = Endpoint::Serial {
                path,
                baud: ins.baud,
            };
            line_source(ins, endpoint, ins.ack == AckMode::Cumulative, ctx)
        }
        TransportKind::Tcp => {
            let address = ins.address.clone().unwrap_or_default();
            let endpoint = Endpoint::TcpConnect { address };
            line_source(ins, endpoint, ins.ack == AckMode::Cumulative, ctx)
        }
        TransportKind::TcpListen => {
            let listen = ins.listen.clone().unwrap_or_default();
            let endpoint = Endpoint::TcpListen { listen };
            line_source(ins, endpoint, ins.ack == AckMode::Cumulative, ctx)
        }
        // The built-in instrument always acknowledges.
        TransportKind::Simulated => {
            let path = simulated.map(Path::to_path_buf).unwrap_or_default();
            let endpoint = Endpoint::Serial {
                path,
                baud: ins.baud,
            };
            line_source(ins, endpoint, true, ctx)
        }
        TransportKind::ModbusTcp => {
            let link = modbus::Link::Tcp(ins.address.clone().unwrap_or_default());
            modbus_source(ins, link, ctx)
        }
        TransportKind::Ipp => ipp_source(ins, ctx),
        TransportKind::Folder => folder_source(ctx),
        TransportKind::ModbusRtu => {
            let link = modbus::Link::Rtu {
                path: ins.path.clone().unwrap_or_default(),
                baud: ins.baud,
                parity: ins.parity,
                stop_bits: ins.stop_bits,
            };
            modbus_source(ins, link, ctx)
        }
    };
    let span = tracing::Span::current();
    std::thread::Builder::new()
        .name("source".into())
        .spawn(move || span.in_scope(run))
}

/// A serial line (or a TCP link to one) speaking CMML/1 or plain xyz lists.
fn line_source(
    ins: &InstrumentConfig,
    endpoint: Endpoint,
    acks: bool,
    ctx: Context,
) -> Box<dyn FnOnce() + Send> {
    let opener = Opener::new(endpoint, Duration::from_millis(ins.timeout_ms));
    match ins.protocol {
        LineProtocol::Cmml => {
            let s = serial::SerialSource {
                acks,
                shared: ctx.shared,
                durable: ctx.durable,
                tx: ctx.tx,
                resume_token: ctx.resume_token,
                resume_grid: ctx.resume_grid,
            };
            Box::new(move || s.run(opener))
        }
        LineProtocol::Xyz => {
            // Validation guarantees the lattice; [2, 2] only keeps this total.
            let [nu, nv] = ins.lattice.unwrap_or([2, 2]);
            let s = xyz::XyzSource {
                format: ins.point_format(),
                skip_header: ins.skip_header,
                nu,
                nv,
                order: ins.order,
                idle_gap: Duration::from_millis(ins.idle_gap_ms),
                shared: ctx.shared,
                tx: ctx.tx,
                grid_counter: ctx.state_dir.join("xyz-next-grid"),
            };
            Box::new(move || s.run(opener))
        }
    }
}

/// An I++ DME client measuring the `[ipp]` plan (validation guarantees
/// the table).
fn ipp_source(ins: &InstrumentConfig, ctx: Context) -> Box<dyn FnOnce() + Send> {
    let Some(cfg) = ctx.shared.config().ipp.clone() else {
        return Box::new(|| tracing::error!("transport \"ipp\" without an [ipp] table"));
    };
    let s = ipp::IppSource {
        address: ins.address.clone().unwrap_or_default(),
        timeout: Duration::from_millis(ins.timeout_ms),
        cfg,
        shared: ctx.shared,
        durable: ctx.durable,
        tx: ctx.tx,
        resume_token: ctx.resume_token,
        grid_counter: ctx.state_dir.join("ipp-next-grid"),
    };
    Box::new(move || s.run())
}

/// The watched export folder of `[folder]` (validation guarantees the table).
fn folder_source(ctx: Context) -> Box<dyn FnOnce() + Send> {
    let Some(cfg) = ctx.shared.config().folder.clone() else {
        return Box::new(|| tracing::error!("transport \"folder\" without a [folder] table"));
    };
    let s = folder::FolderSource {
        cfg,
        shared: ctx.shared,
        durable: ctx.durable,
        tx: ctx.tx,
        state: ctx.state_dir.join("folder"),
    };
    Box::new(move || s.run())
}

fn modbus_source(
    ins: &InstrumentConfig,
    link: modbus::Link,
    ctx: Context,
) -> Box<dyn FnOnce() + Send> {
    let s = modbus::ModbusSource {
        link,
        unit_id: ins.unit_id,
        word_order: ins.word_order,
        poll: Duration::from_millis(ins.poll_interval_ms),
        timeout: Duration::from_millis(ins.timeout_ms),
        shared: ctx.shared,
        durable: ctx.durable,
        tx: ctx.tx,
        resume_token: ctx.resume_token,
    };
    Box::new(move || s.run())
}

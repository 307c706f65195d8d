//! Modbus acquisition (TCP and RTU) with tokio-modbus: check MAGIC and the
//! ENDIAN_PROBE on connect, poll the status block, read the point window,
//! verify WIN_CRC, FIRST_SEQ and contiguous SEQs, store, and only then write
//! ACK_SEQ. tokio-modbus has no timeouts, so every request runs under one; on
//! a timeout, an exception or a mismatch the connection is dropped and
//! re-established with backoff.
//!
//! What a reconnect reads again (records whose ACK_SEQ write was lost) was
//! handed on before and is only acknowledged, not handed on twice. A point
//! with a non-finite coordinate is handed on as rejected. Tokens are
//! `epoch << 32 | SEQ`; the epoch goes up when the device's counters go
//! back (it was reset), so they stay monotonic. While the state directory
//! cannot be written the source waits for the journal instead of dropping
//! the device.

use super::events::{Durable, Event};
use crate::config::{Parity, StopBits, WordOrderSetting};
use crate::protocol::modbus_map::{
    self as map, decode_u32, decode_window, holding, input, status, WordOrder,
};
use crate::protocol::part::{serial_from_registers, PartId, PartSource};
use crate::runtime::{DaemonState, Shared};
use crate::util::backoff::Backoff;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::mpsc::SyncSender;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio_modbus::client::{Context, Reader, Writer};
use tokio_modbus::Slave;

#[derive(Clone, Debug)]
pub(crate) enum Link {
    Tcp(String),
    Rtu {
        path: PathBuf,
        baud: u32,
        parity: Parity,
        stop_bits: StopBits,
    },
}

impl std::fmt::Display for Link {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Link::Tcp(address) => write!(f, "tcp {address}"),
            Link::Rtu {
                path,
                baud,
                parity,
                stop_bits,
            } => write!(
                f,
                "rtu {} at {baud} baud, 8{}{}",
                path.display(),
                match parity {
                    Parity::None => 'N',
                    Parity::Even => 'E',
                    Parity::Odd => 'O',
                },
                u8::from(*stop_bits)
            ),
        }
    }
}

pub(crate) struct ModbusSource {
    pub link: Link,
    pub unit_id: u8,
    pub word_order: WordOrderSetting,
    pub poll: Duration,
    pub timeout: Duration,
    pub shared: Arc<Shared>,
    pub(crate) durable: Arc<Durable>,
    pub(crate) tx: SyncSender<Event>,
    /// Highest journaled token of the grid open at start-up.
    pub(crate) resume_token: Option<u64>,
}

/// Why a session ended.
type SessionError = String;

impl ModbusSource {
    pub fn run(self) {
        let rt = match crate::util::rt::current_thread("the Modbus source") {
            Ok(rt) => rt,
            Err(e) => {
                tracing::error!("{e}");
                self.shared.fatal.store(true, Ordering::SeqCst);
                return;
            }
        };
        let mut backoff = Backoff::new(Duration::from_millis(500), Duration::from_secs(30));
        let mut state = GridTracker {
            epoch: self.resume_token.map_or(0, |t| t >> 32),
            forwarded: self.resume_token.map_or(0, |t| t as u32),
            ..GridTracker::default()
        };
        let mut attempt = 0u32;
        while !self.shared.shutdown.load(Ordering::SeqCst) {
            attempt += 1;
            let result = rt.block_on(async {
                let mut ctx = self.connect().await?;
                tracing::info!(link = %self.link, attempt, "Modbus connected");
                state.order = self.check_identity(&mut ctx).await?;
                if self.word_order == WordOrderSetting::Auto && state.detected != Some(state.order)
                {
                    state.detected = Some(state.order);
                    tracing::info!(link = %self.link, "word order detected: {:?}", state.order);
                }
                self.poll_loop(&mut ctx, &mut state, &mut backoff).await
            });
            if let Err(e) = result {
                let wait = backoff.next_delay();
                tracing::warn!(link = %self.link, attempt, error = %e, retry_in_ms = wait.as_millis() as u64, "Modbus session ended");
                self.shared
                    .set_status(DaemonState::WaitingForDevice, format!("Modbus: {e}"));
                self.shared.sleep(wait);
            }
        }
    }

    async fn connect(&self) -> Result<Context, SessionError> {
        let slave = Slave(self.unit_id);
        match &self.link {
            Link::Tcp(addr) => {
                let sock =
                    tokio::time::timeout(self.timeout, tokio::net::lookup_host(addr.as_str()))
                        .await
                        .map_err(|_| format!("resolving {addr} timed out"))?
                        .map_err(|e| format!("cannot resolve {addr}: {e}"))?
                        .next()
                        .ok_or_else(|| format!("{addr} resolves to no address"))?;
                tokio::time::timeout(
                    self.timeout,
                    tokio_modbus::client::tcp::connect_slave(sock, slave),
                )
                .await
                .map_err(|_| format!("connecting to {addr} timed out"))?
                .map_err(|e| format!("cannot connect to {addr}: {e}"))
            }
            Link::Rtu {
                path,
                baud,
                parity,
                stop_bits,
            } => {
                let port = super::async_tty::AsyncTty::open(path, *baud, *parity, *stop_bits)
                    .map_err(|e| format!("cannot open {}: {e}", path.display()))?;
                Ok(tokio_modbus::client::rtu::attach_slave(port, slave))
            }
        }
    }

    /// Minimum silence between RTU frames: 3.5 characters of 11 bits.
    fn frame_gap(&self) -> Duration {
        match &self.link {
            Link::Rtu { baud, .. } => {
                Duration::from_secs_f64((3.5 * 11.0 / *baud as f64).max(0.002))
            }
            Link::Tcp(_) => Duration::ZERO,
        }
    }

    async fn read_input(
        &self,
        ctx: &mut Context,
        addr: u16,
        n: u16,
    ) -> Result<Vec<u16>, SessionError> {
        let gap = self.frame_gap();
        if !gap.is_zero() {
            tokio::time::sleep(gap).await;
        }
        match tokio::time::timeout(self.timeout, ctx.read_input_registers(addr, n)).await {
            Err(_) => Err(format!(
                "no reply to reading input registers {addr}..{} within {:?}",
                addr + n,
                self.timeout
            )),
            Ok(Err(e)) => Err(format!("reading input registers {addr}: {e}")),
            Ok(Ok(Err(ex))) => Err(format!(
                "device answered exception {ex:?} reading input registers {addr}"
            )),
            Ok(Ok(Ok(r))) if r.len() == n as usize => Ok(r),
            Ok(Ok(Ok(r))) => Err(format!("asked for {n} registers, got {}", r.len())),
        }
    }

    async fn write_regs(
        &self,
        ctx: &mut Context,
        addr: u16,
        v: &[u16],
    ) -> Result<(), SessionError> {
        let gap = self.frame_gap();
        if !gap.is_zero() {
            tokio::time::sleep(gap).await;
        }
        match tokio::time::timeout(self.timeout, ctx.write_multiple_registers(addr, v)).await {
            Err(_) => Err(format!(
                "no reply to writing holding register {addr} within {:?}",
                self.timeout
            )),
            Ok(Err(e)) => Err(format!("writing holding register {addr}: {e}")),
            Ok(Ok(Err(ex))) => Err(format!(
                "device answered exception {ex:?} writing holding register {addr}"
            )),
            Ok(Ok(Ok(()))) => Ok(()),
        }
    }

    /// MAGIC, the map version and the word order; returns the word order
    /// to decode the session with.
    async fn check_identity(&self, ctx: &mut Context) -> Result<WordOrder, SessionError> {
        let r = self.read_input(ctx, 0, input::STATUS_BLOCK_LEN).await?;
        if r[0] != map::MAGIC {
            return Err(format!(
                "not a CMM register map: MAGIC is {:#06x}, expected {:#06x}",
                r[0],
                map::MAGIC
            ));
        }
        if r[1] != map::PROTO {
            return Err(format!(
                "unsupported map version {} (expected {})",
                r[1],
                map::PROTO
            ));
        }
        let probe = [r[4], r[5], r[6], r[7]];
        let decodes = |o: &WordOrder| o.decode_f64(probe) == map::ENDIAN_PROBE_VALUE;
        let actual = WordOrder::ALL.into_iter().find(decodes);
        match (self.word_order.fixed(), actual) {
            (_, None) => Err("ENDIAN_PROBE does not decode to 1234.5678 in any word order".into()),
            (None, Some(o)) => Ok(o),
            (Some(want), Some(o)) if want == o => Ok(o),
            (Some(want), Some(o)) => Err(format!(
                "word order mismatch: the device sends floats as {o:?} but the configured word_order is {want:?}; refusing its data"
            )),
        }
    }

    async fn poll_loop(
        &self,
        ctx: &mut Context,
        st: &mut GridTracker,
        backoff: &mut Backoff,
    ) -> Result<(), SessionError> {
        backoff.reset();
        loop {
            if self.shared.shutdown.load(Ordering::SeqCst) {
                return Ok(());
            }
            let r = self.read_input(ctx, 0, input::STATUS_BLOCK_LEN).await?;
            let s = Status::decode(&r);
            let part = if begins_grid(st, &s) {
                self.part_of(ctx, s.grid_id).await
            } else {
                PartId::device()
            };
            self.watch(st, &s, part)?;
            if s.produced > s.acked && self.take_window(ctx, st, &s).await? {
                continue; // more may be waiting
            }
            self.end_or_abort(st, &s)?;
            tokio::time::sleep(self.poll).await;
        }
    }

    /// What the status block says beyond points: the heartbeat, a reset
    /// device, a new grid, an overrun.
    /// The serial block of grid `grid` (input 24..=39): `None` from a
    /// device without it (an exception) or when it is all NUL; a serial
    /// that is none is logged with where it came from and left out.
    async fn part_of(&self, ctx: &mut Context, grid: u32) -> PartId {
        let regs = match self
            .read_input(ctx, input::PART_SERIAL, input::PART_SERIAL_LEN)
            .await
        {
            Ok(r) => r,
            Err(e) => {
                tracing::debug!(grid, error = %e, "no serial block: the grid has no part serial");
                return PartId::device();
            }
        };
        let from = format!("the Modbus serial block (input 24-39) of grid {grid}");
        match serial_from_registers(&regs, &from) {
            Ok(serial) => PartId::new(serial, PartSource::Device),
            Err(e) => {
                tracing::warn!(grid, error = %crate::util::text::escaped(&e), "part serial refused: the grid has none");
                PartId::device()
            }
        }
    }

    fn watch(&self, st: &mut GridTracker, s: &Status, part: PartId) -> Result<(), SessionError> {
        match st.last_hb {
            Some((v, at)) if v == s.heartbeat && at.elapsed() > Duration::from_secs(5) => {
                tracing::warn!("device heartbeat frozen for 5 s");
                st.last_hb = Some((s.heartbeat, Instant::now()));
            }
            Some((v, _)) if v == s.heartbeat => {}
            _ => st.last_hb = Some((s.heartbeat, Instant::now())),
        }
        if s.produced < st.forwarded {
            tracing::warn!(
                produced = s.produced,
                forwarded = st.forwarded,
                "the device's point counter went back: it was reset; its points are numbered anew"
            );
            st.epoch += 1;
            st.forwarded = 0;
        }
        if begins_grid(st, s) {
            st.grid = Some(s.grid_id);
            st.ended = false;
            self.send(Event::GridStarted {
                grid_id: s.grid_id,
                nu: s.nu,
                nv: s.nv,
                part,
                token: st.token(s.acked),
            })?;
        }
        if s.has(status::OVERRUN) && !st.overrun_reported {
            st.overrun_reported = true;
            tracing::error!(
                grid = s.grid_id,
                "device queue overrun: points were dropped"
            );
        }
        Ok(())
    }

    /// Reads the window, hands on what was not handed on before, waits for
    /// the journal and acknowledges. `false` when there was nothing to take.
    async fn take_window(
        &self,
        ctx: &mut Context,
        st: &mut GridTracker,
        s: &Status,
    ) -> Result<bool, SessionError> {
        let w = self
            .read_input(ctx, input::WINDOW, input::WINDOW_LEN)
            .await?;
        let recs = decode_window(&w, st.order, Some(s.acked + 1))
            .map_err(|e| format!("window rejected: {e}"))?;
        let (Some(g), Some(last)) = (st.grid, recs.last()) else {
            return Ok(false);
        };
        let before = st.forwarded;
        for rec in recs.iter().filter(|r| r.seq > before) {
            self.send(point_event(g, rec, st.token(rec.seq)))?;
            st.forwarded = rec.seq;
        }
        self.send(Event::Sync)?;
        // Acknowledge only what is on disk.
        self.wait_durable(st.token(last.seq)).await?;
        self.write_regs(ctx, holding::ACK_SEQ, &map::encode_u32(last.seq))
            .await?;
        Ok(true)
    }

    /// Waits until `token` is durable: at most 10 s, or as long as the state
    /// directory cannot be written (the accumulator retries; the device
    /// keeps its data meanwhile).
    async fn wait_durable(&self, token: u64) -> Result<(), SessionError> {
        loop {
            let durable = self.durable.clone();
            let ok = tokio::task::spawn_blocking(move || {
                durable.wait_for(token, Duration::from_secs(10))
            })
            .await
            .unwrap_or(false);
            if ok {
                return Ok(());
            }
            if self.shared.shutdown.load(Ordering::SeqCst) {
                return Err("stopping before the journal synced".into());
            }
            if !self.durable.storage_down() {
                return Err("the journal did not sync within 10 s".into());
            }
        }
    }

    /// The grid's end (done and everything acknowledged) or its abort.
    fn end_or_abort(&self, st: &mut GridTracker, s: &Status) -> Result<(), SessionError> {
        let Some(g) = st.grid.filter(|_| !st.ended) else {
            return Ok(());
        };
        if s.has(status::GRID_DONE) && s.produced == s.acked {
            st.ended = true;
            self.send(Event::GridEnded {
                grid_id: g,
                n_points: None,
                token: st.token(s.acked),
            })?;
        } else if s.has(status::ABORTED) {
            st.ended = true;
            self.send(Event::Aborted {
                grid_id: g,
                code: format!("status {:#06x}", s.stat),
                token: st.token(s.acked),
            })?;
        }
        Ok(())
    }

    fn send(&self, ev: Event) -> Result<(), SessionError> {
        self.tx
            .send(ev)
            .map_err(|_| "accumulator stopped".to_string())
    }
}

/// The point of a window record, or its rejection when a coordinate is
/// not finite.
fn point_event(grid_id: u32, rec: &map::Record, token: u64) -> Event {
    let (i, j) = (rec.i as u32, rec.j as u32);
    let context = || format!(" at node ({i}, {j}), SEQ {}", rec.seq);
    Event::point(grid_id, i, j, rec.xyz, token, context)
}

/// The status block, decoded.
struct Status {
    stat: u16,
    heartbeat: u32,
    grid_id: u32,
    nu: u32,
    nv: u32,
    produced: u32,
    acked: u32,
}

impl Status {
    fn decode(r: &[u16]) -> Status {
        Status {
            stat: r[input::STATUS as usize],
            heartbeat: decode_u32([r[10], r[11]]),
            grid_id: decode_u32([r[12], r[13]]),
            nu: r[input::NU as usize] as u32,
            nv: r[input::NV as usize] as u32,
            produced: decode_u32([r[16], r[17]]),
            acked: decode_u32([r[18], r[19]]),
        }
    }

    fn has(&self, bit: u16) -> bool {
        self.stat & bit != 0
    }
}

/// What a source keeps across sessions.
#[derive(Default)]
struct GridTracker {
    grid: Option<u32>,
    ended: bool,
    overrun_reported: bool,
    /// Token epoch, bumped when the device was reset.
    epoch: u64,
    /// The highest point SEQ (of this epoch) handed on: a record at or
    /// below it is read again, not sent again.
    forwarded: u32,
    last_hb: Option<(u32, Instant)>,
    /// The word order of this session (the fixed one, or what ENDIAN_PROBE
    /// said on connect).
    order: WordOrder,
    /// What `auto` detected last, so it is logged once, not on every
    /// reconnect (again only if the device changes).
    detected: Option<WordOrder>,
}

impl GridTracker {
    fn token(&self, seq: u32) -> u64 {
        (self.epoch << 32) | seq as u64
    }
}

/// Whether the status block shows a grid the tracker has not started.
fn begins_grid(st: &GridTracker, s: &Status) -> bool {
    let (active, done) = (s.has(status::GRID_ACTIVE), s.has(status::GRID_DONE));
    (active || done) && s.grid_id != 0 && st.grid != Some(s.grid_id) && s.nu > 0
}

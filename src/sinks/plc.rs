//! A Modbus TCP server for a PLC: the latest result (grid id, verdict,
//! coverage, fit RMS, roughness Sq/Sa per cut-off), a result counter to
//! watch, and the daemon's health. Register map: docs/plc-map.md. Served by
//! tokio-modbus on its own thread; a PLC that is absent or misbehaves never
//! touches acquisition.

use crate::config::PlcConfig;
use crate::output::record::Summary;
use crate::protocol::modbus_map::{encode_u32, WordOrder};
use crate::protocol::part::{serial_from_registers, serial_registers, PartId, PartSource, Serial};
use crate::runtime::Shared;
use crate::verdict::Status;
use std::net::SocketAddr;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub const MAGIC: u16 = 0x4646;
pub const VERSION: u16 = 1;
pub const MAX_CUTOFFS: usize = 4;
/// The serial of the latest result (16 registers, 66–81).
pub const RESULT_SERIAL: usize = 18 + 12 * MAX_CUTOFFS;
/// The trigger register a PLC writes 1 to (`[ipp] trigger = "plc"`); the
/// daemon sets it back to 0 when it accepts the trigger.
pub const TRIGGER: usize = 100;
/// The part serial of the next trigger (16 registers, 101–116).
pub const TRIGGER_SERIAL: usize = 101;
/// Registers in the image (0..IMAGE_LEN); 82–99 read as 0.
pub const IMAGE_LEN: usize = TRIGGER_SERIAL + 16;

/// The latest result as the PLC sees it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PlcResult {
    pub grid_id: u32,
    /// 1 PASS, 2 FAIL, 3 NOT_EVALUATED.
    pub verdict: u16,
    pub coverage: f64,
    pub(crate) fit_rms_mm: f64,
    /// (cut-off, roughness Sq, roughness Sa), mm.
    pub cutoffs: Vec<(f64, f64, f64)>,
    /// The part serial, if the result has one.
    pub serial: Option<Serial>,
}

/// Shows each queued publication in the registers (and bumps the counter
/// the PLC watches), oldest first, until shutdown. Fed by the worker and by
/// `freeformd replay`.
pub fn feed(outbox: super::Outbox, shared: Arc<Shared>, state: Arc<Mutex<PlcState>>) {
    while !shared.sinks_stop.load(Ordering::SeqCst) {
        let Some(e) = outbox.oldest() else {
            std::thread::sleep(std::time::Duration::from_millis(100));
            continue;
        };
        if let Ok(mut st) = state.lock() {
            st.result = Some(PlcResult::of(&e.publication.summary));
            st.counter = st.counter.wrapping_add(1);
        }
        if let Err(err) = outbox.remove(&e) {
            tracing::error!(entry = %e.path.display(), error = %err, "cannot remove the PLC outbox entry");
            std::thread::sleep(std::time::Duration::from_secs(1));
        }
    }
}

impl PlcResult {
    /// What the registers show of a result's summary.
    pub fn of(s: &Summary) -> PlcResult {
        let verdict = match s.verdict.status {
            Status::Pass => 1,
            Status::Fail => 2,
            Status::NotEvaluated => 3,
        };
        let cutoffs = s
            .filters
            .iter()
            .flatten()
            .take(MAX_CUTOFFS)
            .map(|f| {
                let r = f.roughness.as_ref();
                (
                    f.cutoff_mm,
                    r.map_or(f64::NAN, |r| r.Sq),
                    r.map_or(f64::NAN, |r| r.Sa),
                )
            })
            .collect();
        PlcResult {
            grid_id: s.grid_id.unwrap_or(0),
            verdict,
            coverage: s.coverage.unwrap_or(f64::NAN),
            fit_rms_mm: s.fit.as_ref().map_or(f64::NAN, |f| f.rms),
            cutoffs,
            serial: s.part.as_ref().and_then(|p| p.serial.clone()),
        }
    }
}

/// What the server publishes.
#[derive(Default)]
pub struct PlcState {
    pub result: Option<PlcResult>,
    pub counter: u16,
    /// Registers 100–116 as the PLC last wrote them (100 back to 0 once a
    /// trigger is accepted).
    pub writable: [u16; 17],
}

/// Builds the register image.
pub fn image(state: &PlcState, shared: &Shared, started: Instant, order: WordOrder) -> Vec<u16> {
    let mut r = vec![0u16; IMAGE_LEN];
    r[0] = MAGIC;
    r[1] = VERSION;
    r[2..4].copy_from_slice(&encode_u32(started.elapsed().as_secs() as u32));
    r[4] = shared.state().code();
    r[5] = state.counter;
    if let Some(res) = &state.result {
        r[6..8].copy_from_slice(&encode_u32(res.grid_id));
        r[8] = res.verdict;
        r[9] = res.cutoffs.len() as u16;
        r[10..14].copy_from_slice(&order.encode_f64(res.coverage));
        r[14..18].copy_from_slice(&order.encode_f64(res.fit_rms_mm));
        for (k, (c, sq, sa)) in res.cutoffs.iter().enumerate() {
            let b = 18 + 12 * k;
            r[b..b + 4].copy_from_slice(&order.encode_f64(*c));
            r[b + 4..b + 8].copy_from_slice(&order.encode_f64(*sq));
            r[b + 8..b + 12].copy_from_slice(&order.encode_f64(*sa));
        }
        r[RESULT_SERIAL..RESULT_SERIAL + 16]
            .copy_from_slice(&serial_registers(res.serial.as_ref()));
    }
    r[TRIGGER..IMAGE_LEN].copy_from_slice(&state.writable);
    r
}

/// What the server answers: the register image of the moment.
#[derive(Clone)]
struct Service {
    shared: Arc<Shared>,
    state: Arc<Mutex<PlcState>>,
    started: Instant,
    order: WordOrder,
}

/// Modbus exception codes (Modbus Application Protocol 1.1b3, 7).
const ILLEGAL_FUNCTION: u8 = 1;
const ILLEGAL_DATA_ADDRESS: u8 = 2;
const ILLEGAL_DATA_VALUE: u8 = 3;
const SERVER_DEVICE_FAILURE: u8 = 4;
const SERVER_DEVICE_BUSY: u8 = 6;

impl Service {
    /// The response PDU to a request PDU: FC 03 and 04 read the image; any
    /// other function is an exception.
    fn respond(&self, pdu: &[u8]) -> Vec<u8> {
        let Some(&fc) = pdu.first() else {
            return vec![0x80, ILLEGAL_FUNCTION];
        };
        let exception = |code: u8| vec![fc | 0x80, code];
        if fc == 6 || fc == 16 {
            return match self.write(fc, &pdu[1..]) {
                Ok(()) if fc == 6 => pdu.to_vec(),
                Ok(()) => pdu[..5].to_vec(),
                Err(code) => exception(code),
            };
        }
        if fc != 3 && fc != 4 {
            return exception(ILLEGAL_FUNCTION);
        }
        if pdu.len() != 5 {
            return exception(ILLEGAL_DATA_VALUE);
        }
        let addr = u16::from_be_bytes([pdu[1], pdu[2]]) as usize;
        let n = u16::from_be_bytes([pdu[3], pdu[4]]) as usize;
        if n == 0 || n > 125 {
            return exception(ILLEGAL_DATA_VALUE);
        }
        let img = match self.state.lock() {
            Ok(s) => image(&s, &self.shared, self.started, self.order),
            Err(_) => return exception(SERVER_DEVICE_FAILURE),
        };
        if addr + n > img.len() {
            return exception(ILLEGAL_DATA_ADDRESS);
        }
        let mut out = Vec::with_capacity(2 + 2 * n);
        out.push(fc);
        out.push((2 * n) as u8);
        for r in &img[addr..addr + n] {
            out.extend_from_slice(&r.to_be_bytes());
        }
        out
    }
}

impl Service {
    /// FC 06 (`addr, value`) or FC 16 (`addr, count, bytes, values`): only
    /// registers 100–116, only with `trigger = "plc"`, all or nothing; a 1
    /// in register 100 offers the trigger with the serial in 101–116.
    fn write(&self, fc: u8, body: &[u8]) -> Result<(), u8> {
        let be = |k: usize| u16::from_be_bytes([body[k], body[k + 1]]);
        let (addr, values): (usize, Vec<u16>) = match fc {
            6 if body.len() == 4 => (be(0) as usize, vec![be(2)]),
            16 if body.len() >= 5 => {
                let n = be(2) as usize;
                if n == 0 || n > 123 || body[4] as usize != 2 * n || body.len() != 5 + 2 * n {
                    return Err(ILLEGAL_DATA_VALUE);
                }
                (be(0) as usize, (0..n).map(|k| be(5 + 2 * k)).collect())
            }
            _ => return Err(ILLEGAL_DATA_VALUE),
        };
        let writable = TRIGGER..IMAGE_LEN;
        if addr < writable.start || addr + values.len() > writable.end {
            tracing::warn!(
                address = addr,
                count = values.len(),
                "PLC write refused: registers 0-99 are read-only (only 100-116 may be written)"
            );
            return Err(ILLEGAL_DATA_ADDRESS);
        }
        if !self.shared.triggers.accepts(PartSource::Plc) {
            tracing::warn!(
                address = addr,
                "PLC write refused: registers 100-116 are writable only with [ipp] trigger = \"plc\""
            );
            return Err(ILLEGAL_DATA_ADDRESS);
        }
        let Ok(mut st) = self.state.lock() else {
            return Err(SERVER_DEVICE_FAILURE);
        };
        let mut next = st.writable;
        next[addr - TRIGGER..addr - TRIGGER + values.len()].copy_from_slice(&values);
        match next[0] {
            0 => {}
            1 => {
                let serial = serial_from_registers(&next[1..], "the PLC registers 101-116")
                    .map_err(|e| {
                        tracing::warn!(error = %e, "PLC trigger refused");
                        ILLEGAL_DATA_VALUE
                    })?;
                match self
                    .shared
                    .triggers
                    .offer(PartId::new(serial, PartSource::Plc))
                {
                    Ok(()) => next[0] = 0,
                    Err(r) => {
                        tracing::warn!(reason = r.message(), "PLC trigger refused");
                        return Err(SERVER_DEVICE_BUSY);
                    }
                }
            }
            v => {
                tracing::warn!(value = v, "PLC write refused: register 100 takes 0 or 1");
                return Err(ILLEGAL_DATA_VALUE);
            }
        }
        st.writable = next;
        Ok(())
    }
}

/// Serves one connection (Modbus TCP: MBAP header, then the PDU) until
/// the peer closes it, sends something that is not Modbus TCP, or stays
/// silent for `idle`.
async fn serve_connection(mut s: tokio::net::TcpStream, svc: Service, idle: Duration) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    use tokio::time::timeout;
    let mut hdr = [0u8; 7];
    loop {
        match timeout(idle, s.read_exact(&mut hdr)).await {
            Ok(Ok(_)) => {}
            Ok(Err(_)) => return,
            Err(_) => {
                tracing::debug!("PLC connection idle for {} s: closed", idle.as_secs());
                return;
            }
        }
        let protocol = u16::from_be_bytes([hdr[2], hdr[3]]);
        let len = u16::from_be_bytes([hdr[4], hdr[5]]) as usize;
        if protocol != 0 || !(2..=254).contains(&len) {
            tracing::debug!(protocol, len, "not a Modbus TCP request: connection closed");
            return;
        }
        let mut pdu = vec![0u8; len - 1];
        if !matches!(timeout(idle, s.read_exact(&mut pdu)).await, Ok(Ok(_))) {
            return;
        }
        let resp = svc.respond(&pdu);
        let mut out = Vec::with_capacity(7 + resp.len());
        out.extend_from_slice(&hdr[0..4]);
        out.extend_from_slice(&(resp.len() as u16 + 1).to_be_bytes());
        out.push(hdr[6]);
        out.extend_from_slice(&resp);
        if s.write_all(&out).await.is_err() {
            return;
        }
    }
}

/// A condition logged once when it begins and once when it has been over
/// for [`Episode::QUIET`] (a condition that flickers, such as descriptors
/// freed and taken again, is one episode).
#[derive(Default)]
struct Episode {
    last: Option<Instant>,
    count: u64,
}

impl Episode {
    const QUIET: Duration = Duration::from_secs(5);

    /// The condition happened; true if this begins an episode.
    fn begins(&mut self) -> bool {
        self.count += 1;
        self.last.replace(Instant::now()).is_none()
    }

    /// The condition did not happen; the episode's count if it is over.
    fn ends(&mut self) -> Option<u64> {
        let over = self.last.is_some_and(|t| t.elapsed() >= Self::QUIET);
        if over {
            self.last = None;
        }
        over.then(|| std::mem::take(&mut self.count))
    }
}

/// Accepts until shutdown. The listener outlives every error: an accept
/// that fails (no descriptor left) backs off and tries again, logged once
/// per episode; connections over the limit are closed at once.
async fn accept_loop(
    listener: tokio::net::TcpListener,
    svc: Service,
    limits: (usize, Duration),
    shared: Arc<Shared>,
) {
    let (max, idle) = limits;
    let active = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let (mut failing, mut full) = (Episode::default(), Episode::default());
    let mut backoff = Duration::from_millis(100);
    while !shared.shutdown.load(Ordering::SeqCst) {
        let accepted = tokio::select! {
            a = listener.accept() => a,
            () = tokio::time::sleep(Duration::from_millis(100)) => continue,
        };
        let stream = match accepted {
            Ok((stream, _)) => stream,
            Err(e) => {
                if failing.begins() {
                    tracing::warn!(error = %e, "the PLC server cannot accept connections; retrying");
                }
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue;
            }
        };
        backoff = Duration::from_millis(100);
        if let Some(n) = failing.ends() {
            tracing::info!(
                failed_accepts = n,
                "the PLC server accepts connections again"
            );
        }
        if active.load(Ordering::SeqCst) >= max {
            if full.begins() {
                tracing::warn!(
                    max,
                    "PLC connection limit reached: new connections are closed until one ends"
                );
            }
            drop(stream);
            continue;
        }
        if let Some(n) = full.ends() {
            tracing::info!(closed = n, "PLC connections below the limit again");
        }
        active.fetch_add(1, Ordering::SeqCst);
        let (svc, active) = (svc.clone(), active.clone());
        tokio::spawn(async move {
            serve_connection(stream, svc, idle).await;
            active.fetch_sub(1, Ordering::SeqCst);
        });
    }
}

/// Starts the server thread. Errors (address in use) are returned so the
/// daemon can log them; acquisition continues regardless.
pub fn start(
    cfg: &PlcConfig,
    shared: Arc<Shared>,
    state: Arc<Mutex<PlcState>>,
) -> std::io::Result<SocketAddr> {
    let addr: SocketAddr = cfg.listen.parse().map_err(|_| {
        std::io::Error::other(format!(
            "plc.listen {:?} is not an address like 127.0.0.1:1503",
            cfg.listen
        ))
    })?;
    let std_listener = std::net::TcpListener::bind(addr)?;
    std_listener.set_nonblocking(true)?;
    let bound = std_listener.local_addr()?;
    let svc = Service {
        shared: shared.clone(),
        state,
        started: Instant::now(),
        order: cfg.word_order,
    };
    let limits = (cfg.max_connections, Duration::from_secs(cfg.idle_timeout_s));
    let span = tracing::Span::current();
    std::thread::Builder::new()
        .name("plc".into())
        .spawn(move || {
            let _in = span.enter();
            let rt = match crate::util::rt::current_thread("the PLC server") {
                Ok(rt) => rt,
                Err(e) => {
                    tracing::error!("{e}");
                    return;
                }
            };
            rt.block_on(async move {
                match tokio::net::TcpListener::from_std(std_listener) {
                    Ok(l) => accept_loop(l, svc, limits, shared).await,
                    Err(e) => tracing::error!(error = %e, "the PLC server cannot listen"),
                }
            });
        })?;
    Ok(bound)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    fn service(result: Option<PlcResult>) -> Service {
        Service {
            shared: Arc::new(Shared::new(Config::default())),
            state: Arc::new(Mutex::new(PlcState {
                result,
                counter: 3,
                writable: [0; 17],
            })),
            started: Instant::now(),
            order: WordOrder::CDAB,
        }
    }

    #[test]
    fn the_image_of_a_result_record_is_the_documented_map() {
        let s = crate::output::record::tests::summary("7", 7);
        let r = PlcResult::of(&s);
        assert_eq!((r.grid_id, r.verdict, r.fit_rms_mm), (7, 1, 0.001));
        let svc = service(Some(r));
        let img = image(
            &svc.state.lock().unwrap(),
            &svc.shared,
            svc.started,
            svc.order,
        );
        assert_eq!(img.len(), IMAGE_LEN);
        assert_eq!((img[0], img[1], img[4], img[5]), (MAGIC, VERSION, 4, 3));
        assert_eq!((img[6], img[7], img[8], img[9]), (0, 7, 1, 1));
        let f = |w: &[u16]| WordOrder::CDAB.decode_f64([w[0], w[1], w[2], w[3]]);
        assert_eq!(f(&img[10..14]), 1.0);
        assert_eq!(f(&img[14..18]), 0.001);
        assert_eq!(
            (f(&img[18..22]), f(&img[22..26]), f(&img[26..30])),
            (0.8, 0.0002, 0.0001)
        );
        assert!(
            img[30..].iter().all(|&w| w == 0),
            "no second cut-off, no serial"
        );
    }

    #[test]
    fn requests_are_answered_as_the_modbus_specification_says() {
        let svc = service(None);
        // FC 04, 2 registers from 0: MAGIC and VERSION.
        assert_eq!(svc.respond(&[4, 0, 0, 0, 2]), [4, 4, 0x46, 0x46, 0, 1]);
        assert_eq!(svc.respond(&[3, 0, 1, 0, 1]), [3, 2, 0, 1]);
        assert_eq!(svc.respond(&[6, 0, 0, 0, 1]), [0x86, ILLEGAL_DATA_ADDRESS]);
        assert_eq!(svc.respond(&[5, 0, 0, 0, 1]), [0x85, ILLEGAL_FUNCTION]);
        let past = (IMAGE_LEN as u16).to_be_bytes();
        assert_eq!(
            svc.respond(&[4, past[0], past[1], 0, 1]),
            [0x84, ILLEGAL_DATA_ADDRESS]
        );
        assert_eq!(svc.respond(&[4, 0, 0, 0, 126]), [0x84, ILLEGAL_DATA_VALUE]);
        assert_eq!(svc.respond(&[4, 0, 0]), [0x84, ILLEGAL_DATA_VALUE]);
    }

    #[test]
    fn a_plc_trigger_takes_the_serial_and_clears_register_100_and_read_only_writes_are_refused() {
        let svc = service(None);
        svc.shared.triggers.accept_from(&[PartSource::Plc]);
        svc.shared.triggers.arm();
        // A write that touches register 99 is refused whole.
        assert_eq!(
            svc.respond(&[16, 0, 99, 0, 2, 4, 0, 0, 0, 1]),
            [0x90, ILLEGAL_DATA_ADDRESS]
        );
        // The serial "SN-1", then the trigger in one FC 16 write.
        let mut w = vec![16, 0, 100, 0, 3, 6, 0, 1];
        w.extend_from_slice(b"SN-1");
        assert_eq!(svc.respond(&w), [16, 0, 100, 0, 3]);
        let img = image(
            &svc.state.lock().unwrap(),
            &svc.shared,
            svc.started,
            svc.order,
        );
        assert_eq!((img[TRIGGER], img[101], img[102]), (0, 0x534E, 0x2D31));
        let part = svc.shared.triggers.take(Duration::from_millis(10)).unwrap();
        assert_eq!(part.serial_str(), Some("SN-1"));
        assert_eq!(part.source, PartSource::Plc);
        // Busy: the source has not armed again.
        assert_eq!(svc.respond(&[6, 0, 100, 0, 1]), [0x86, SERVER_DEVICE_BUSY]);
        // A serial with a space is refused, nothing stored.
        svc.shared.triggers.arm();
        assert_eq!(
            svc.respond(&[16, 0, 100, 0, 2, 4, 0, 1, b'A', b' ']),
            [0x90, ILLEGAL_DATA_VALUE]
        );
        let img = image(
            &svc.state.lock().unwrap(),
            &svc.shared,
            svc.started,
            svc.order,
        );
        assert_eq!(img[101], 0x534E, "the refused write stored nothing");
        assert_eq!(svc.respond(&[6, 0, 100, 0, 2]), [0x86, ILLEGAL_DATA_VALUE]);
    }
}

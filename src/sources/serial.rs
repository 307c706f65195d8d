//! Serial acquisition (CMML/1): read lines, resynchronise on `$`, count and
//! skip bad lines, track SEQ ([`super::seq`]), send `$ACK` after the
//! journal is synced and `$NAK` on gaps, convert the units HELLO declares
//! (or refuse the session); reopen a vanished port with exponential
//! backoff. The same over a TCP link to a serial device server
//! ([`super::stream`] carries the bytes either way).

use super::events::{Durable, Event};
use super::seq::{SeqTracker, Step};
use super::stream::{self, LineHandler, Opener, Stream};
use super::LogThrottle;
use crate::protocol::cmml::{parse_line, Chunk, HostMessage, LineSplitter, Message, Units};
use crate::runtime::Shared;
use crate::util::text::escaped;
use std::io::Write;
use std::sync::mpsc::SyncSender;
use std::sync::Arc;
use std::time::{Duration, Instant};

pub(crate) struct SerialSource {
    pub acks: bool,
    pub shared: Arc<Shared>,
    pub(crate) durable: Arc<Durable>,
    pub(crate) tx: SyncSender<Event>,
    /// Highest journaled token at start-up (where the stream goes on).
    pub(crate) resume_token: Option<u64>,
    /// The grid still open at start-up: its silence watch is armed at once.
    pub resume_grid: Option<u32>,
    /// The open grid's journal lost records after this token: with acks
    /// the first NAK asks from there (`SeqTracker::resending_after`).
    pub resend_after: Option<u64>,
}

/// How the coordinates of the current device session are read.
enum SessionUnits {
    /// Millimetres per unit (1 for mm, 25.4 for inches). A session resumed
    /// from the journal before its device says HELLO again is in mm, as
    /// every journal is.
    Convert(f64),
    /// HELLO declared units the host cannot convert: nothing of the session
    /// is taken in. The count of messages dropped so far.
    Refused(u64),
}

/// What a source keeps across port reopenings.
struct Link {
    seq: SeqTracker<Message>,
    units: SessionUnits,
    bad_lines: LogThrottle,
    /// A GRID was delivered and neither its END nor an ABORT yet.
    grid_open: bool,
}

/// What one read produced: events for the accumulator, NAKs for the device.
#[derive(Default)]
struct Output {
    events: Vec<Event>,
    naks: Vec<u32>,
    steps: Vec<Step<Message>>,
}

/// The source and its link state, as the stream loop drives them.
struct Session<'a> {
    source: &'a SerialSource,
    link: Link,
    splitter: LineSplitter,
    out: Output,
    last_ack_check: Instant,
}

impl SerialSource {
    /// Reads the link `opener` opens (a serial port or a TCP connection)
    /// until the daemon stops.
    pub fn run(self, mut opener: Opener) {
        let shared = self.shared.clone();
        let mut session = Session {
            link: Link {
                seq: SeqTracker::new(self.acks, self.resume_token)
                    .resending_after(self.resend_after),
                units: SessionUnits::Convert(1.0),
                bad_lines: LogThrottle::new(Duration::from_secs(10)),
                grid_open: self.resume_grid.is_some(),
            },
            source: &self,
            splitter: LineSplitter::new(),
            out: Output::default(),
            last_ack_check: Instant::now(),
        };
        stream::run(&mut opener, &shared, &mut session);
    }

    /// `$ACK` what is durable; repeat a `$NAK` nothing answered.
    fn acknowledge(&self, port: &mut Stream, link: &mut Link) -> std::io::Result<()> {
        if let Some(a) = link.seq.ack_due(self.durable.get()) {
            port.write_all(HostMessage::Ack(a).encode().as_bytes())?;
        }
        if let Some(n) = link.seq.poll(Instant::now()) {
            let _ = port.write_all(HostMessage::Nak(n).encode().as_bytes());
        }
        Ok(())
    }

    fn on_chunk(&self, c: Chunk<'_>, link: &mut Link, out: &mut Output) {
        let reason = match c {
            Chunk::Line(l) => match parse_line(l) {
                Ok(m) => return self.on_message(m, link, out),
                Err(e) => e.to_string(),
            },
            Chunk::Garbage(n) => format!("{n} bytes outside any line"),
            Chunk::Overlong => "over-long line".into(),
            Chunk::Truncated => "truncated line".into(),
        };
        if let Some(more) = link.bad_lines.allow(Instant::now()) {
            tracing::warn!(reason = %escaped(&reason), also_since_last_report = more, "line rejected");
        }
        out.events.push(Event::Rejected { reason });
    }

    fn on_message(&self, m: Message, link: &mut Link, out: &mut Output) {
        if let Message::Hello { .. } = m {
            return self.on_hello(m, link, out);
        }
        if let SessionUnits::Refused(dropped) = &mut link.units {
            // The session was refused (and counted) as a whole.
            *dropped += 1;
            return;
        }
        link.seq.frame(m.seq(), m, Instant::now(), &mut out.steps);
        self.apply(link, out);
    }

    /// A session start: the SEQ numbering starts again, and the declared
    /// units are converted or the session is refused.
    fn on_hello(&self, m: Message, link: &mut Link, out: &mut Output) {
        let Message::Hello {
            seq,
            device_id,
            units,
            resume_grid,
            ..
        } = m
        else {
            return;
        };
        let token = link.seq.hello(seq, &mut out.steps);
        // What was held from the old session is read in its units.
        self.apply(link, out);
        if let SessionUnits::Refused(dropped) = link.units {
            tracing::info!(
                dropped,
                "the refused session ended: its messages were not taken in"
            );
        }
        match Units::parse(&units) {
            Some(u) => {
                if u != Units::Millimetre {
                    tracing::info!(device = %escaped(&device_id), units = %escaped(&units), "coordinates converted to mm");
                }
                link.units = SessionUnits::Convert(u.mm_per_unit());
                out.events.push(Event::Hello {
                    device_id,
                    resume_grid,
                    token,
                });
            }
            None => {
                link.units = SessionUnits::Refused(0);
                out.events.push(Event::SessionRefused {
                    device_id,
                    reason: format!(
                        "HELLO declares units {units:?}; accepted: {}",
                        Units::ACCEPTED
                    ),
                });
            }
        }
    }

    /// Turns the tracker's steps into events, NAKs and log lines.
    fn apply(&self, link: &mut Link, out: &mut Output) {
        let scale = match link.units {
            SessionUnits::Convert(s) => s,
            SessionUnits::Refused(_) => 1.0,
        };
        for step in std::mem::take(&mut out.steps) {
            match step {
                Step::Deliver { item, token } => out.events.push(event(item, token, scale)),
                Step::Gap { missing } => out.events.push(Event::Gap { missing }),
                Step::Nak(seq) => out.naks.push(seq),
                Step::Reject {
                    seq, expected, ..
                } => {
                    let reason = format!(
                        "a frame with SEQ {seq} fits neither the stream before it (SEQ {expected} expected) nor the one after it"
                    );
                    tracing::warn!(seq, expected, "frame rejected: {reason}");
                    out.events.push(Event::Rejected { reason });
                }
                Step::Renumbered { from, to } => tracing::warn!(
                    expected = from,
                    seq = to,
                    "the device renumbered its messages without a HELLO: followed as a new numbering"
                ),
                Step::GaveUp { seq, resume_at } => tracing::warn!(
                    seq,
                    resume_at,
                    "the device does not resend this SEQ; gap counted"
                ),
            }
        }
    }
}

impl LineHandler for Session<'_> {
    fn on_open(&mut self, port: &mut Stream) -> std::io::Result<()> {
        // A partial line from before belongs to no message any more.
        self.splitter = LineSplitter::new();
        if let Some(e) = self.link.seq.on_open(Instant::now()) {
            // Ask for everything after what is journaled; on a fresh
            // start the device's ring begins where the last ACK left it.
            port.write_all(HostMessage::Nak(e).encode().as_bytes())?;
        }
        Ok(())
    }

    fn on_bytes(&mut self, bytes: &[u8], port: &mut Stream) -> Result<(), String> {
        let (source, link, out) = (self.source, &mut self.link, &mut self.out);
        self.splitter.feed(bytes, |c| source.on_chunk(c, link, out));
        for ev in self.out.events.drain(..) {
            self.link.grid_open = match ev {
                Event::GridStarted { .. } => true,
                Event::GridEnded { .. } | Event::Aborted { .. } => false,
                Event::Hello { resume_grid, .. } => resume_grid.is_some(),
                _ => self.link.grid_open,
            };
            if self.source.tx.send(ev).is_err() {
                return Err("accumulator stopped".into());
            }
        }
        for seq in self.out.naks.drain(..) {
            let _ = port.write_all(HostMessage::Nak(seq).encode().as_bytes());
        }
        Ok(())
    }

    fn on_tick(&mut self, port: &mut Stream) -> Result<(), String> {
        if !self.source.acks || self.last_ack_check.elapsed() < Duration::from_millis(10) {
            return Ok(());
        }
        self.last_ack_check = Instant::now();
        self.source
            .acknowledge(port, &mut self.link)
            .map_err(|e| e.to_string())
    }

    fn grid_open(&self) -> bool {
        self.link.grid_open
    }
}

/// The part of a GRID message: its serial field, checked; a serial that is
/// none is logged with where it came from and left out (the grid goes on).
fn grid_part(grid_id: u32, serial: Option<&str>) -> crate::protocol::part::PartId {
    use crate::protocol::part::{PartId, PartSource, Serial};
    let from = format!("the CMML/1 GRID message of grid {grid_id}");
    match serial.map(|s| Serial::parse(s, &from)) {
        None => PartId::device(),
        Some(Ok(s)) => PartId::new(Some(s), PartSource::Device),
        Some(Err(e)) => {
            tracing::warn!(grid = grid_id, error = %crate::util::text::escaped(&e), "part serial refused: the grid has none");
            PartId::device()
        }
    }
}

/// The event of a delivered message; coordinates in mm (`scale` mm per
/// unit), a point with a non-finite one rejected.
fn event(m: Message, token: u64, scale: f64) -> Event {
    match m {
        Message::Grid {
            grid_id,
            nu,
            nv,
            serial,
            ..
        } => Event::GridStarted {
            grid_id,
            nu,
            nv,
            part: grid_part(grid_id, serial.as_deref()),
            token,
        },
        Message::Point {
            grid_id, i, j, xyz, ..
        } => {
            let xyz = if scale == 1.0 {
                xyz
            } else {
                xyz.map(|x| x * scale)
            };
            Event::point(grid_id, i, j, xyz, token, String::new)
        }
        Message::End {
            grid_id, n_points, ..
        } => Event::GridEnded {
            grid_id,
            n_points: Some(n_points),
            token,
        },
        Message::Abort { grid_id, code, .. } => Event::Aborted {
            grid_id,
            code,
            token,
        },
        Message::Heartbeat { state, .. } => Event::Device {
            state: format!("{state:?}"),
            token,
        },
        Message::Error {
            severity,
            code,
            text,
            ..
        } => {
            tracing::warn!(severity, code = %escaped(&code), text = %escaped(&text), "device error");
            Event::Device {
                state: format!("error {code}: {text}"),
                token,
            }
        }
        // Handled before the tracker; never delivered through it.
        Message::Hello { device_id, .. } => Event::Device {
            state: format!("HELLO from {device_id}"),
            token,
        },
    }
}

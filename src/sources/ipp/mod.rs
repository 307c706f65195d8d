//! I++ DME client (`transport = "ipp"`): freeformd drives the probe to every
//! node of the `[ipp]` plan and turns each contact into an [`Event::Point`]
//! for the accumulator, journaled like every other source's points.
//!
//! Per connection: `EndSession()`, `StartSession()`, `ClearAllErrors()`,
//! `GetDMEVersion()`, `IsHomed()` (and `Home()`), `ChangeTool`, `SetProp`
//! (after the tool change, which resets them), `OnPtMeasReport(X(), Y(),
//! Z(), IJK(), ER())`, the part coordinate system; then per node a `GoTo` to
//! its clearance point and a `PtMeas` along its nominal normal, with one
//! command pipelined (sent after the previous one's `&`, never more).
//! A contact is made durable (journal fsynced) before the next `PtMeas` is
//! sent, so a crash at any moment loses no measured node, and the restart
//! measures only the nodes after the last journaled one.
//!
//! Tokens are `grid << 32 | plan row + 1`: monotonic, and after a restart
//! the highest journaled token says which grid and row to resume.
//!
//! Errors branch on the severity (docs/protocol-ipp.md): a miss (1006,
//! 1003) leaves the node empty and goes on; other errors of severity 2 or
//! 3 are cleared (an emergency stop: `ClearAllErrors()` with backoff until
//! the operator releases it) and the node is tried again, up to `retries`
//! times; severity 9 ends the grid as a failure. After every error the
//! probe first retreats along the nearest node's normal to clearance.

mod link;
mod session;
mod touch;

use super::events::{Durable, Event};
use crate::config::{IppConfig, Plan, PlanPoint, Trigger};
use crate::protocol::ipp::{self as codec, ErrorReply};
use crate::protocol::part::PartId;
use crate::runtime::{DaemonState, Shared};
use crate::util::backoff::Backoff;
use crate::util::text::escaped;
use link::Link;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::mpsc::SyncSender;
use std::sync::Arc;
use std::time::Duration;

pub(crate) struct IppSource {
    pub address: String,
    /// Per command, for the `&` and for the `%`.
    pub timeout: Duration,
    pub cfg: IppConfig,
    pub shared: Arc<Shared>,
    pub(crate) durable: Arc<Durable>,
    pub(crate) tx: SyncSender<Event>,
    pub(crate) resume_token: Option<u64>,
    pub(crate) grid_counter: PathBuf,
}

/// Why a session ended.
#[derive(Debug)]
enum End {
    /// The link failed or timed out: reconnect with backoff.
    Link(String),
    /// A severity 9 error: the grid ends as a failure.
    Fatal(ErrorReply),
    Shutdown,
}

impl From<std::io::Error> for End {
    fn from(e: std::io::Error) -> End {
        End::Link(format!("connection: {e}"))
    }
}

/// The measurement in progress.
struct Grid {
    id: u32,
    /// The first plan row not yet done.
    next: usize,
    /// Tries of the row `next` that ended in an error other than a miss.
    tries: u32,
    misses: u32,
    /// The row of the last command sent in this process: the probe is on
    /// its normal line, so the retreat follows that line.
    at: Option<usize>,
}

impl IppSource {
    pub fn run(self) {
        self.shared.triggers.accept_from(self.cfg.trigger.sources());
        let plan = match Plan::read(&self.cfg.plan) {
            Ok(p) => p,
            Err(e) => {
                tracing::error!(error = %e, "cannot read the I++ plan");
                self.shared.fatal.store(true, Ordering::SeqCst);
                return;
            }
        };
        let mut grid = self.resumed(&plan);
        let _ = self.tx.send(Event::Hello {
            device_id: format!("ipp:{}", self.address),
            resume_grid: grid.as_ref().map(|g| g.id),
            token: self.resume_token.unwrap_or(0),
        });
        let mut backoff = Backoff::new(Duration::from_millis(500), Duration::from_secs(30));
        let mut last_tag = 0;
        let mut passes = 0usize;
        while !self.stopping() {
            if self.cfg.max_passes.is_some_and(|n| passes >= n) {
                // `run --scans N` is done measuring: wait for the stop.
                self.shared.sleep(Duration::from_millis(200));
                continue;
            }
            if grid.is_none() {
                let Some(part) = self.wait_for_trigger() else {
                    continue;
                };
                grid = self.start_grid(&plan, part);
            }
            // None: the daemon stops before the grid's id could be kept.
            let Some(g) = grid.as_mut() else {
                continue;
            };
            let result = self.session(&plan, g, &mut last_tag, &mut backoff);
            match result {
                Ok(()) => {
                    self.send(Event::GridEnded {
                        grid_id: g.id,
                        n_points: None,
                        token: token(g.id, plan.points.len() + 1),
                    });
                    tracing::info!(grid = g.id, misses = g.misses, "plan measured");
                    grid = None;
                    passes += 1;
                }
                Err(End::Shutdown) => break,
                Err(End::Fatal(e)) => {
                    tracing::error!(grid = g.id, severity = e.severity, code = e.code, method = %escaped(&e.method), text = %escaped(&e.text), "fatal I++ server error: the grid ends");
                    self.send(Event::Aborted {
                        grid_id: g.id,
                        code: format!("I++ {e}"),
                        token: token(g.id, plan.points.len() + 1),
                    });
                    grid = None;
                    self.wait(&mut backoff, &e.to_string());
                }
                Err(End::Link(why)) => self.wait(&mut backoff, &why),
            }
        }
    }

    fn wait(&self, backoff: &mut Backoff, why: &str) {
        let d = backoff.next_delay();
        tracing::warn!(address = %self.address, error = %escaped(why), retry_in_ms = d.as_millis() as u64, "I++ session ended");
        self.shared
            .set_status(DaemonState::WaitingForDevice, format!("I++: {why}"));
        self.shared.sleep(d);
    }

    fn stopping(&self) -> bool {
        self.shared.shutdown.load(Ordering::SeqCst)
    }

    fn send(&self, ev: Event) {
        let _ = self.tx.send(ev);
    }

    /// The grid a crash left open, from the highest journaled token.
    fn resumed(&self, plan: &Plan) -> Option<Grid> {
        let t = self.resume_token?;
        let id = (t >> 32) as u32;
        let next = (t & 0xffff_ffff) as usize;
        (id > 0 && next <= plan.points.len()).then(|| {
            tracing::info!(
                grid = id,
                from_row = next,
                "resuming the plan after the last journaled node"
            );
            Grid {
                id,
                next,
                tries: 0,
                misses: 0,
                at: None,
            }
        })
    }

    /// The part of the next measurement: at once with `trigger =
    /// "continuous"`, else once a trigger arrives (nothing is connected,
    /// so nothing moves, until then); `None` when the daemon stops first.
    fn wait_for_trigger(&self) -> Option<PartId> {
        if self.cfg.trigger == Trigger::Continuous {
            return Some(PartId::device());
        }
        let triggers = &self.shared.triggers;
        triggers.arm();
        self.shared.set_status(
            DaemonState::Idle,
            format!(
                "idle: waiting for a trigger ({})",
                trigger_name(self.cfg.trigger)
            ),
        );
        while !self.stopping() {
            if let Some(part) = triggers.take(Duration::from_millis(200)) {
                triggers.disarm("a measurement is under way".into());
                tracing::info!(part = %escaped(part.serial_str().unwrap_or("-")), source = part.source.as_str(), "trigger accepted: measuring the plan once");
                return Some(part);
            }
        }
        triggers.disarm("it is stopping".into());
        None
    }

    /// A new grid of `part` under an id kept on disk first; `None` when the
    /// daemon stops while the counter cannot be written.
    fn start_grid(&self, plan: &Plan, part: PartId) -> Option<Grid> {
        let id = super::grid_counter::take_retrying(&self.grid_counter, &self.shared)?;
        self.shared
            .triggers
            .disarm(format!("it is measuring grid {id}"));
        self.send(Event::GridStarted {
            grid_id: id,
            nu: plan.nu,
            nv: plan.nv,
            part,
            token: token(id, 0),
        });
        Some(Grid {
            id,
            next: 0,
            tries: 0,
            misses: 0,
            at: None,
        })
    }

    /// One connection: set up, then measure from `g.next` to the end.
    fn session(
        &self,
        plan: &Plan,
        g: &mut Grid,
        last_tag: &mut u32,
        backoff: &mut Backoff,
    ) -> Result<(), End> {
        let mut link = Link::connect(&self.address, self.timeout, *last_tag)?;
        tracing::info!(address = %self.address, grid = g.id, from_row = g.next, "I++ server connected");
        let result = self.set_up(&mut link).and_then(|()| {
            backoff.reset();
            self.shared.set_status(
                DaemonState::Acquiring,
                format!("measuring grid {} on {}", g.id, self.address),
            );
            self.measure(&mut link, plan, g)
        });
        *last_tag = link.tags_used();
        if !matches!(result, Err(End::Link(_))) {
            // A fresh session next time; the server keeps tool and csy.
            let _ = link.transact("EndSession()", self);
        }
        result
    }
}

/// How far beyond approach + search a contact may still lie from its
/// node (mm): the tip's compensation and a skid along a steep surface.
pub const CONTACT_TOLERANCE_MM: f64 = 1.0;

fn trigger_name(t: Trigger) -> &'static str {
    match t {
        Trigger::Continuous => "continuous",
        Trigger::Command => "freeformd trigger or POST /api/measure",
        Trigger::Plc => "the PLC's register 100",
    }
}

fn token(grid: u32, row: usize) -> u64 {
    (grid as u64) << 32 | row as u64
}

fn is_miss(e: &ErrorReply) -> bool {
    matches!(e.code, 1003 | 1006)
}

fn unit(v: [f64; 3]) -> Option<[f64; 3]> {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    (n > 1e-9).then(|| v.map(|c| c / n))
}

fn dist2(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum()
}

/// A plan step.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Op {
    GoTo(usize),
    PtMeas(usize),
}

impl Op {
    fn row(self) -> usize {
        match self {
            Op::GoTo(k) | Op::PtMeas(k) => k,
        }
    }

    fn command(self, pts: &[PlanPoint], clearance: f64) -> String {
        match self {
            Op::GoTo(k) => {
                let p = &pts[k];
                codec::go_to([0, 1, 2].map(|a| p.p[a] + clearance * p.n[a]))
            }
            Op::PtMeas(k) => codec::pt_meas(pts[k].p, pts[k].n),
        }
    }
}

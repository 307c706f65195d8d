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

use super::events::{Durable, Event};
use crate::config::{IppConfig, Plan, PlanPoint, Trigger};
use crate::protocol::ipp::{
    self as codec, format_command, parse_response, Csy, ErrorReply, LineSplitter, PtReport, Reply,
    Tag, Tags,
};
use crate::protocol::part::PartId;
use crate::runtime::{DaemonState, Shared};
use crate::util::backoff::Backoff;
use crate::util::episode::Episode;
use crate::util::text::escaped;
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::mpsc::SyncSender;
use std::sync::Arc;
use std::time::{Duration, Instant};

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

    fn set_up(&self, link: &mut Link) -> Result<(), End> {
        link.transact("EndSession()", self)?;
        self.expect_ok(link, "StartSession()")?;
        self.clear(link)?;
        match link.transact("GetDMEVersion()", self)? {
            Outcome::Ok(d) => tracing::info!(version = ?d, "I++ server version"),
            Outcome::Err(e) => self.unsupported(link, "GetDMEVersion()", &e)?,
        }
        let homed = match self.expect_ok(link, "IsHomed()")?.first() {
            Some(d) => d.replace(' ', "") == "IsHomed(1)",
            None => false,
        };
        if !homed {
            tracing::info!("the machine is not homed: Home()");
            self.expect_ok(link, "Home()")?;
        }
        if let Some(t) = &self.cfg.tool {
            self.expect_ok(link, &format!("ChangeTool(\"{t}\")"))?;
        }
        self.set_props(link)?;
        self.report_format(link)?;
        if let Some(c) = self.cfg.part_csy {
            self.expect_ok(link, &Csy::new(c).command())?;
            self.expect_ok(link, "SetCoordSystem(PartCsy)")?;
        }
        Ok(())
    }

    fn set_props(&self, link: &mut Link) -> Result<(), End> {
        let props: Vec<String> = [
            ("Approach", self.cfg.approach_mm),
            ("Search", self.cfg.search_mm),
            ("Retract", self.cfg.retract_mm),
        ]
        .iter()
        .filter_map(|(n, v)| v.map(|v| format!("Tool.PtMeasPar.{n}({})", codec::fmt_number(v))))
        .collect();
        if props.is_empty() {
            return Ok(());
        }
        let cmd = format!("SetProp({})", props.join(", "));
        match link.transact(&cmd, self)? {
            Outcome::Ok(_) => Ok(()),
            Outcome::Err(e) => self.unsupported(link, &cmd, &e),
        }
    }

    /// Asks for the tip normal and radius; a server that cannot report them
    /// gets X, Y, Z only and the nominal normal is used (with a warning).
    fn report_format(&self, link: &mut Link) -> Result<(), End> {
        match link.transact("OnPtMeasReport(X(), Y(), Z(), IJK(), ER())", self)? {
            Outcome::Ok(_) => Ok(()),
            Outcome::Err(e) => {
                tracing::warn!(error = %escaped(&e), "the server cannot report IJK and ER: points are the reported positions, without probe compensation along the nominal normal");
                self.clear(link)?;
                self.expect_ok(link, "OnPtMeasReport(X(), Y(), Z())")
                    .map(|_| ())
            }
        }
    }

    /// A command the server does not support (0501) is cleared and left out.
    fn unsupported(&self, link: &mut Link, cmd: &str, e: &ErrorReply) -> Result<(), End> {
        if e.code == 501 || e.severity < 2 {
            tracing::info!(command = cmd, error = %escaped(e), "the server does not support it: carrying on without");
            return self.clear(link);
        }
        Err(End::Link(format!("{cmd} failed: {e}")))
    }

    /// A set-up command that must succeed (after an emergency stop is
    /// released, it is sent again).
    fn expect_ok(&self, link: &mut Link, cmd: &str) -> Result<Vec<String>, End> {
        loop {
            match link.transact(cmd, self)? {
                Outcome::Ok(d) => return Ok(d),
                Outcome::Err(e) if e.severity == 9 => return Err(End::Fatal(e)),
                Outcome::Err(e) if e.severity == 3 && link.estop => self.clear(link)?,
                Outcome::Err(e) => return Err(End::Link(format!("{cmd} failed: {e}"))),
            }
        }
    }

    /// `ClearAllErrors()` until it succeeds: at once after a repairable
    /// error, with backoff while an emergency stop is not released.
    fn clear(&self, link: &mut Link) -> Result<(), End> {
        let mut backoff = Backoff::new(Duration::from_millis(100), Duration::from_secs(5));
        let mut logged = false;
        loop {
            match link.transact("ClearAllErrors()", self)? {
                Outcome::Ok(_) => {
                    let reports = link.stops.end();
                    if logged || link.estop || reports.is_some() {
                        let reports = reports.unwrap_or(0);
                        tracing::info!(reports, "the machine is released: measuring resumes");
                    }
                    link.estop = false;
                    return Ok(());
                }
                Outcome::Err(e) if e.severity == 9 => return Err(End::Fatal(e)),
                Outcome::Err(e) => {
                    if !logged {
                        tracing::error!(severity = e.severity, code = e.code, text = %escaped(&e.text), "the machine needs the operator (ClearAllErrors refused): waiting");
                        self.shared.set_status(
                            DaemonState::WaitingForDevice,
                            format!("I++: waiting for the operator: {e}"),
                        );
                        logged = true;
                    }
                    if self.stopping() {
                        return Err(End::Shutdown);
                    }
                    self.shared.sleep(backoff.next_delay());
                }
            }
        }
    }

    /// Measures rows `g.next..`: `GoTo` clearance, `PtMeas`, one pipelined.
    fn measure(&self, link: &mut Link, plan: &Plan, g: &mut Grid) -> Result<(), End> {
        self.retreat(link, plan, g.at)?;
        while g.next < plan.points.len() {
            if self.stopping() {
                return Err(End::Shutdown);
            }
            match self.run_rows(link, plan, g)? {
                None => {}
                Some(e) => self.recover(link, plan, g, e)?,
            }
        }
        Ok(())
    }

    /// Sends the commands of rows from `g.next` on until the plan ends or
    /// an error stops it (returned after every open command completed).
    ///
    /// A `PtMeas` waits for the journal to hold every row before it, but
    /// the socket is read meanwhile: a server may complete the `GoTo`
    /// pipelined behind a `PtMeas` before that `PtMeas` (completions are
    /// per tag), and the reply the journal waits for is then still unread.
    /// Reading on keeps the open commands' timeouts running too.
    fn run_rows(
        &self,
        link: &mut Link,
        plan: &Plan,
        g: &mut Grid,
    ) -> Result<Option<ErrorReply>, End> {
        let mut ops = (g.next..plan.points.len())
            .flat_map(|k| [Op::GoTo(k), Op::PtMeas(k)])
            .peekable();
        let mut failed: Option<ErrorReply> = None;
        loop {
            let may_send = failed.is_none()
                && !self.stopping()
                && link.open.len() < 2
                && link.open.back().is_none_or(|t| t.acked);
            if may_send {
                match ops.peek().copied() {
                    Some(Op::PtMeas(k)) if !self.durable_now(g.id, k, link.open.is_empty())? => {}
                    Some(op) => {
                        ops.next();
                        g.at = Some(op.row());
                        link.send(&op.command(&plan.points, self.cfg.clearance_mm), Some(op))?;
                        continue;
                    }
                    None => {}
                }
            }
            if link.open.is_empty() {
                if may_send && ops.peek().is_some() {
                    // Waiting for the journal alone: nothing to read.
                    continue;
                }
                return Ok(failed);
            }
            let Some(done) = link.next_completion(self)? else {
                continue;
            };
            if let Some(e) = done.errors.iter().find(|e| e.severity >= 2) {
                failed.get_or_insert_with(|| e.clone());
                if let Some(Op::PtMeas(k)) = done.op {
                    if is_miss(e) && g.next == k {
                        self.missed(g, plan, k, e);
                    }
                }
                continue;
            }
            if let (Some(Op::PtMeas(k)), None) = (done.op, &failed) {
                self.contact(g, &plan.points[k], k, &done.data)?;
            }
        }
    }

    /// A contact: the surface point is the tip centre less ER along IJK.
    fn contact(&self, g: &mut Grid, pt: &PlanPoint, k: usize, data: &[String]) -> Result<(), End> {
        let line = data.first().map(String::as_str).unwrap_or("");
        let r =
            PtReport::parse(line).map_err(|e| End::Link(format!("PtMeas reply {line:?}: {e}")))?;
        let c = r
            .xyz()
            .ok_or_else(|| End::Link(format!("PtMeas reply {line:?} lacks X, Y or Z")))?;
        let n = r.ijk.and_then(unit).unwrap_or(pt.n);
        let er = r.er.unwrap_or(0.0);
        let xyz = [0, 1, 2].map(|a| c[a] - er * n[a]);
        let distance = dist2(xyz, pt.p).sqrt();
        let reach = self.reach_mm();
        if !(distance <= reach) {
            self.implausible(g, pt, k, distance, reach);
            return Ok(());
        }
        self.send(Event::point(
            g.id,
            pt.i,
            pt.j,
            xyz,
            token(g.id, k + 1),
            || format!(" in the PtMeas reply {line:?}"),
        ));
        // The journal has the point before the next PtMeas goes out.
        self.send(Event::Sync);
        g.next = k + 1;
        g.tries = 0;
        Ok(())
    }

    /// The farthest a contact can lie from its node: the probe starts
    /// `approach` before it and searches `search` past it (an unset one,
    /// the tool's own, counted as the clearance the probe starts from),
    /// plus [`CONTACT_TOLERANCE_MM`].
    fn reach_mm(&self) -> f64 {
        let c = self.cfg.clearance_mm;
        let approach = self.cfg.approach_mm.unwrap_or(c).max(c);
        approach + self.cfg.search_mm.unwrap_or(c) + CONTACT_TOLERANCE_MM
    }

    /// A contact the probe cannot have made at its node (a wrong report, a
    /// collision with a fixture, a wrong csy): not a point; the node is
    /// left missing like a miss, with a warning naming it and the distance.
    fn implausible(&self, g: &mut Grid, pt: &PlanPoint, k: usize, distance: f64, reach: f64) {
        g.misses += 1;
        tracing::warn!(
            grid = g.id,
            i = pt.i,
            j = pt.j,
            distance_mm = %format!("{distance:.3}"),
            reach_mm = %format!("{reach:.3}"),
            "a contact farther from its node than the probe can reach: not a point, the node is left missing"
        );
        self.send(Event::Device {
            state: format!(
                "contact {distance:.3} mm from node ({}, {}): left missing",
                pt.i, pt.j
            ),
            token: token(g.id, k + 1),
        });
        g.next = k + 1;
        g.tries = 0;
    }

    fn missed(&self, g: &mut Grid, plan: &Plan, k: usize, e: &ErrorReply) {
        let pt = &plan.points[k];
        g.misses += 1;
        tracing::warn!(grid = g.id, i = pt.i, j = pt.j, severity = e.severity, code = e.code, text = %escaped(&e.text), "no surface at the node: left missing");
        self.send(Event::Missed {
            grid_id: g.id,
            i: pt.i,
            j: pt.j,
            token: token(g.id, k + 1),
        });
        g.next = k + 1;
        g.tries = 0;
    }

    /// After an error: clear it (waiting for the operator if need be),
    /// retreat, and go on from the first row not done.
    fn recover(
        &self,
        link: &mut Link,
        plan: &Plan,
        g: &mut Grid,
        e: ErrorReply,
    ) -> Result<(), End> {
        if e.severity == 9 {
            return Err(End::Fatal(e));
        }
        // An emergency stop is the operator's, not the node's fault.
        let operator = link.estop || e.code == 500;
        if !is_miss(&e) {
            tracing::warn!(grid = g.id, row = g.next, severity = e.severity, code = e.code, method = %escaped(&e.method), text = %escaped(&e.text), "I++ server error: cleared, the node is measured again");
            g.tries += u32::from(!operator);
        }
        self.clear(link)?;
        if g.tries > self.cfg.retries && g.next < plan.points.len() {
            let k = g.next;
            tracing::error!(
                grid = g.id,
                row = k,
                tries = g.tries,
                "the node failed every try: left missing"
            );
            self.missed(g, plan, k, &e);
        }
        self.retreat(link, plan, g.at)
    }

    /// Reads the position and moves along the normal of the row last sent
    /// (else the nearest node's) out to the clearance distance: a move along
    /// the line the probe came in on, which cannot go through the part.
    fn retreat(&self, link: &mut Link, plan: &Plan, at: Option<usize>) -> Result<(), End> {
        let d = self.expect_ok(link, "Get(X(), Y(), Z())")?;
        let Some(q) = d
            .first()
            .and_then(|l| PtReport::parse(l).ok())
            .and_then(|r| r.xyz())
        else {
            return Err(End::Link(format!("Get(X(), Y(), Z()) answered {d:?}")));
        };
        let near = at.and_then(|k| plan.points.get(k)).copied().or_else(|| {
            plan.points
                .iter()
                .min_by(|a, b| dist2(a.p, q).total_cmp(&dist2(b.p, q)))
                .copied()
        });
        if let Some(pt) = near {
            let h: f64 = (0..3).map(|a| (q[a] - pt.p[a]) * pt.n[a]).sum();
            if h < self.cfg.clearance_mm {
                let up = self.cfg.clearance_mm - h;
                let to = [0, 1, 2].map(|a| q[a] + up * pt.n[a]);
                self.expect_ok(link, &codec::go_to(to))?;
            }
        }
        Ok(())
    }

    /// Every row before `k` of grid `id` is on disk. With nothing open on
    /// the link it waits a moment for that; otherwise it only looks, and
    /// the caller reads the socket.
    fn durable_now(&self, id: u32, k: usize, idle: bool) -> Result<bool, End> {
        let t = token(id, k);
        let wait = if idle {
            Duration::from_millis(200)
        } else {
            Duration::ZERO
        };
        if self.durable.wait_for(t, wait) {
            return Ok(true);
        }
        if self.stopping() {
            return Err(End::Shutdown);
        }
        Ok(false)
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

/// How a transaction ended.
enum Outcome {
    Ok(Vec<String>),
    Err(ErrorReply),
}

/// A transaction the server has not completed.
struct Open {
    tag: Tag,
    command: String,
    op: Option<Op>,
    acked: bool,
    sent: Instant,
    data: Vec<String>,
    errors: Vec<ErrorReply>,
}

/// A completed transaction.
struct Done {
    op: Option<Op>,
    data: Vec<String>,
    errors: Vec<ErrorReply>,
}

/// The TCP link: tags, the line splitter and the open transactions.
struct Link {
    sock: TcpStream,
    splitter: LineSplitter,
    lines: VecDeque<String>,
    tags: Tags,
    last_tag: u32,
    timeout: Duration,
    open: VecDeque<Open>,
    /// An emergency stop was reported and not yet cleared.
    estop: bool,
    /// The stop reports (unsolicited, or commands refused with 0500) of
    /// one emergency stop: logged once, counted, the count logged when
    /// the machine is released or the link ends.
    stops: Episode,
}

impl Drop for Link {
    fn drop(&mut self) {
        if let Some(reports) = self.stops.end() {
            tracing::info!(reports, "emergency stop reports while the link was up");
        }
    }
}

impl Link {
    fn connect(address: &str, timeout: Duration, last_tag: u32) -> Result<Link, End> {
        let address = if address.contains(':') {
            address.to_string()
        } else {
            format!("{address}:1294")
        };
        let addr = address
            .to_socket_addrs()
            .map_err(|e| End::Link(format!("cannot resolve {address}: {e}")))?
            .next()
            .ok_or_else(|| End::Link(format!("{address} resolves to no address")))?;
        let sock = TcpStream::connect_timeout(&addr, timeout)
            .map_err(|e| End::Link(format!("cannot connect to {address}: {e}")))?;
        sock.set_nodelay(true)?;
        sock.set_read_timeout(Some(Duration::from_millis(50)))?;
        Ok(Link {
            sock,
            splitter: LineSplitter::default(),
            lines: VecDeque::new(),
            tags: Tags::after(last_tag),
            last_tag,
            timeout,
            open: VecDeque::new(),
            estop: false,
            stops: Episode::new(Duration::from_secs(10)),
        })
    }

    fn tags_used(&self) -> u32 {
        self.last_tag
    }

    fn send(&mut self, method: &str, op: Option<Op>) -> Result<(), End> {
        let tag = self.tags.for_method(method);
        if let Tag::Command(n) = tag {
            self.last_tag = n;
        }
        tracing::debug!(%tag, method, "I++ send");
        self.sock
            .write_all(format_command(tag, method).as_bytes())?;
        self.open.push_back(Open {
            tag,
            command: method.to_string(),
            op,
            acked: false,
            sent: Instant::now(),
            data: Vec::new(),
            errors: Vec::new(),
        });
        Ok(())
    }

    /// One command on its own, to its `%`.
    fn transact(&mut self, method: &str, src: &IppSource) -> Result<Outcome, End> {
        self.send(method, None)?;
        loop {
            if let Some(d) = self.next_completion(src)? {
                return Ok(match d.errors.into_iter().find(|e| e.severity >= 2) {
                    Some(e) => Outcome::Err(e),
                    None => Outcome::Ok(d.data),
                });
            }
        }
    }

    /// Reads lines until a transaction completes (`Some`) or a short wait
    /// passes (`None`); a command without `&` or `%` in time is an error.
    fn next_completion(&mut self, src: &IppSource) -> Result<Option<Done>, End> {
        let Some(line) = self.next_line(src)? else {
            if let Some(o) = self.open.front() {
                if o.sent.elapsed() > self.timeout && !(self.estop && o.acked) {
                    let what = if o.acked { "%" } else { "&" };
                    return Err(End::Link(format!(
                        "no {what} for {} {} within {} ms",
                        o.tag,
                        o.command,
                        self.timeout.as_millis()
                    )));
                }
            }
            if src.stopping() && self.open.is_empty() {
                return Err(End::Shutdown);
            }
            return Ok(None);
        };
        let r = match parse_response(&line) {
            Ok(r) => r,
            Err(e) => {
                tracing::debug!(line = %escaped(&line), error = %escaped(&e), "I++ line refused");
                src.send(Event::Rejected {
                    reason: format!("I++ line: {e}"),
                });
                return Ok(None);
            }
        };
        if r.tag == Tag::Unsolicited {
            self.unsolicited(r.reply);
            return Ok(None);
        }
        let Some(pos) = self.open.iter().position(|o| o.tag == r.tag) else {
            tracing::warn!(line = %escaped(&line), "I++ reply for no open command: ignored");
            return Ok(None);
        };
        let o = &mut self.open[pos];
        match r.reply {
            Reply::Ack => {
                o.acked = true;
                o.sent = Instant::now();
            }
            Reply::Data(d) => o.data.push(d),
            Reply::Error(e) => {
                // An emergency stop refuses every command until released:
                // one line for the episode, not one per refusal.
                if e.code != 500 || self.stops.begins() {
                    log_error(&o.command, &e);
                }
                if e.code == 500 {
                    self.estop = true;
                }
                o.errors.push(e);
            }
            Reply::Done => {
                let Some(o) = self.open.remove(pos) else {
                    return Ok(None);
                };
                return Ok(Some(Done {
                    op: o.op,
                    data: o.data,
                    errors: o.errors,
                }));
            }
        }
        Ok(None)
    }

    fn unsolicited(&mut self, reply: Reply) {
        match reply {
            Reply::Error(e) => {
                if e.severity >= 3 {
                    self.estop = true;
                    if self.stops.begins() {
                        tracing::error!(severity = e.severity, code = e.code, text = %escaped(&e.text), "I++ server: the machine stopped (unsolicited); further stop reports are counted until it is released");
                    }
                } else {
                    tracing::warn!(severity = e.severity, code = e.code, text = %escaped(&e.text), "I++ server event");
                }
            }
            Reply::Data(d) => {
                tracing::info!(data = %escaped(&d), "I++ server event (manual hit or key): ignored")
            }
            _ => {}
        }
    }

    fn next_line(&mut self, src: &IppSource) -> Result<Option<String>, End> {
        if let Some(l) = self.lines.pop_front() {
            return Ok(Some(l));
        }
        let mut buf = [0u8; 16384];
        match self.sock.read(&mut buf) {
            Ok(0) => return Err(End::Link("the server closed the connection".into())),
            Ok(n) => {
                for l in self.splitter.push(&buf[..n]) {
                    match l {
                        Ok(l) => self.lines.push_back(l),
                        Err(e) => {
                            tracing::warn!(error = %escaped(&e), "I++ line refused");
                            src.send(Event::Rejected {
                                reason: format!("I++ line: {e}"),
                            });
                        }
                    }
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => return Err(e.into()),
        }
        Ok(self.lines.pop_front())
    }
}

fn log_error(command: &str, e: &ErrorReply) {
    let cmd = command.split('(').next().unwrap_or(command);
    match e.severity {
        0 | 1 => {
            tracing::info!(command = %escaped(cmd), severity = e.severity, code = e.code, text = %escaped(&e.text), "I++ server note")
        }
        _ => {
            tracing::warn!(command = %escaped(cmd), severity = e.severity, code = e.code, text = %escaped(&e.text), "I++ server error")
        }
    }
}

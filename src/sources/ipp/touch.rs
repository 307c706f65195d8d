//! Point-by-point measurement: per node a `GoTo` to its clearance point
//! and a `PtMeas` along its nominal normal, one command pipelined, each
//! contact journaled before the next `PtMeas` goes out.

use super::link::Link;
use super::{dist2, is_miss, token, unit, End, Grid, IppSource, Op, CONTACT_TOLERANCE_MM};
use crate::config::{Plan, PlanPoint};
use crate::protocol::ipp::{ErrorReply, PtReport};
use crate::sources::events::Event;
use crate::util::text::escaped;
use std::time::Duration;

impl IppSource {
    /// Measures rows `g.next..`: `GoTo` clearance, `PtMeas`, one pipelined.
    pub(super) fn measure(&self, link: &mut Link, plan: &Plan, g: &mut Grid) -> Result<(), End> {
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
    pub(super) fn run_rows(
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
    pub(super) fn contact(
        &self,
        g: &mut Grid,
        pt: &PlanPoint,
        k: usize,
        data: &[String],
    ) -> Result<(), End> {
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
    pub(super) fn reach_mm(&self) -> f64 {
        let c = self.cfg.clearance_mm;
        let approach = self.cfg.approach_mm.unwrap_or(c).max(c);
        approach + self.cfg.search_mm.unwrap_or(c) + CONTACT_TOLERANCE_MM
    }

    /// A contact the probe cannot have made at its node (a wrong report, a
    /// collision with a fixture, a wrong csy): not a point; the node is
    /// left missing like a miss, with a warning naming it and the distance.
    pub(super) fn implausible(
        &self,
        g: &mut Grid,
        pt: &PlanPoint,
        k: usize,
        distance: f64,
        reach: f64,
    ) {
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

    pub(super) fn missed(&self, g: &mut Grid, plan: &Plan, k: usize, e: &ErrorReply) {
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
    pub(super) fn recover(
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

    /// Every row before `k` of grid `id` is on disk. With nothing open on
    /// the link it waits a moment for that; otherwise it only looks, and
    /// the caller reads the socket.
    pub(super) fn durable_now(&self, id: u32, k: usize, idle: bool) -> Result<bool, End> {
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

//! Scanning (`[ipp] method = "scan"`, and `"auto"` where the server can):
//! one `ScanOnCurve` a lattice row (the plan's nodes with one `i`, in plan
//! order) through the row's nominal points and normals, one reported point
//! a nominal (`ScanOnCurveDensity(AtNominals(1))`, specification 1.4.3
//! §11.2.6–11.2.8).
//!
//! Per session, after the touch set-up: `OnScanReport(X(), Y(), Z(),
//! IJK(), ER(), Q())` (a server that refuses it is asked field by field
//! and gets the fields it takes), the density, the scan speed. Per row: the
//! moves to the row's first clearance point, then the scan. A row's points
//! are made durable (journal fsynced) before the next row's `ScanOnCurve`
//! goes out, so a `kill -9` loses at most the row in flight, and a restart
//! scans only from the first node not journaled.
//!
//! Why the moves back along a row go through every clearance point: a
//! row that must be scanned again (an error half way, a reply that could
//! not be used) starts where the probe stopped, at the far end, and a
//! straight move back at clearance height cuts the chord of a convex row,
//! which lies below the surface when the row is long enough. Node by
//! node at clearance is the path a touch measurement makes, known safe.

use super::link::{Link, Outcome};
use super::{token, End, Grid, IppSource};
use crate::config::{Method, Plan};
use crate::protocol::ipp::scan::{
    density_at_nominals, scan_on_curve, scan_speed, ScanCollector, ScanField, ScanFormat, ScanPoint,
};
use crate::protocol::ipp::{self as codec, calls, parse_items, ErrorReply};
use crate::sources::events::Event;
use crate::util::text::escaped;
use std::sync::atomic::Ordering;
use std::time::Duration;

/// What the session's scanning set-up left: the reply's fields and the
/// radius to take where the reply has no ER.
#[derive(Clone, Debug)]
pub(super) struct ScanSession {
    format: ScanFormat,
    radius: f64,
}

/// How a row's scan ended.
enum RowEnd {
    /// One point a nominal.
    Points(Vec<ScanPoint>),
    /// The server reported an error of severity 2 or more.
    Error(ErrorReply),
    /// The reply could not be used (a refused line, the wrong number of
    /// points): nothing of it is kept.
    BadReply(String),
}

/// An error that says the server cannot scan at all: 0501 (the command is
/// not supported) or 2002 (the probe does not allow the operation).
fn cannot_scan(e: &ErrorReply) -> bool {
    matches!(e.code, 501 | 2002)
}

/// The end (exclusive) of the lattice row holding plan node `k`: the
/// nodes after it with the same `i`.
fn row_end(plan: &Plan, k: usize) -> usize {
    let i = plan.points[k].i;
    plan.points[k..]
        .iter()
        .position(|p| p.i != i)
        .map_or(plan.points.len(), |n| k + n)
}

impl IppSource {
    /// The scanning set-up of a session, or `None` to measure by touch
    /// (`method = "touch"`, a grid that fell back, or a server that cannot
    /// scan under `auto`). Under `scan`, a server that cannot scan ends
    /// the grid with its error.
    pub(super) fn scan_set_up(
        &self,
        link: &mut Link,
        g: &mut Grid,
    ) -> Result<Option<ScanSession>, End> {
        if self.cfg.method == Method::Touch || g.touch {
            return Ok(None);
        }
        let format = match self.scan_format(link)? {
            Ok(f) => f,
            Err(e) => return self.cannot_scan(link, g, e).map(|()| None),
        };
        if let Outcome::Err(e) = link.transact(&density_at_nominals(), self)? {
            // One point a nominal is what a lattice needs: a server that
            // cannot report at the nominals cannot scan it.
            return self.cannot_scan(link, g, e).map(|()| None);
        }
        if let Some(v) = self.cfg.scan_speed_mm_s {
            let cmd = scan_speed(v);
            match link.transact(&cmd, self)? {
                Outcome::Ok(_) => {}
                Outcome::Err(e) if cannot_scan(&e) && e.code == 2002 => {
                    return self.cannot_scan(link, g, e).map(|()| None)
                }
                Outcome::Err(e) => self.unsupported(link, &cmd, &e)?,
            }
        }
        let radius = if format.has(ScanField::Er) {
            0.0
        } else {
            self.tool_radius(link)?
        };
        Ok(Some(ScanSession { format, radius }))
    }

    /// `OnScanReport` with every field; refused (not as "cannot scan"),
    /// each optional field is tried alone and the ones taken are kept.
    /// The inner `Err` is an error that says the server cannot scan.
    fn scan_format(&self, link: &mut Link) -> Result<Result<ScanFormat, ErrorReply>, End> {
        let full = ScanFormat::full();
        let e = match link.transact(&full.command(), self)? {
            Outcome::Ok(_) => return Ok(Ok(full)),
            Outcome::Err(e) if cannot_scan(&e) => return Ok(Err(e)),
            Outcome::Err(e) => e,
        };
        self.clear(link)?;
        let base = [ScanField::X, ScanField::Y, ScanField::Z];
        let mut kept = base.to_vec();
        let mut refused = Vec::new();
        for f in [ScanField::Ijk, ScanField::Er, ScanField::Q] {
            let one = ScanFormat::new(base.iter().copied().chain([f]).collect())
                .unwrap_or_else(|_| ScanFormat::session_default());
            match link.transact(&one.command(), self)? {
                Outcome::Ok(_) => kept.push(f),
                Outcome::Err(e) if cannot_scan(&e) => return Ok(Err(e)),
                Outcome::Err(_) => {
                    refused.push(f.name());
                    self.clear(link)?;
                }
            }
        }
        let format = ScanFormat::new(kept).unwrap_or_else(|_| ScanFormat::session_default());
        tracing::warn!(error = %escaped(&e), left_out = %refused.join(", "), report = %format.command(), "the server refused the full scan report: scanning with the fields it takes");
        match link.transact(&format.command(), self)? {
            Outcome::Ok(_) => Ok(Ok(format)),
            Outcome::Err(e) => Ok(Err(e)),
        }
    }

    /// The tip radius where scans report no ER (`GetProp(Tool.Radius())`);
    /// 0 with a warning when the server does not say it.
    fn tool_radius(&self, link: &mut Link) -> Result<f64, End> {
        let r = match link.transact("GetProp(Tool.Radius())", self)? {
            Outcome::Ok(d) => d.first().and_then(|l| {
                let items = parse_items(l).ok()?;
                let r = calls(&items)
                    .into_iter()
                    .find(|(n, _)| *n == "Tool.Radius")
                    .and_then(|(_, v)| v.first().copied());
                r.filter(|r| r.is_finite() && *r >= 0.0)
            }),
            Outcome::Err(_) => {
                self.clear(link)?;
                None
            }
        };
        Ok(r.unwrap_or_else(|| {
            tracing::warn!("the scan reports no ER and the server gives no Tool.Radius: scanned points are the reported tip centres, without probe compensation");
            0.0
        }))
    }

    /// A server that cannot scan: under `auto` the error is cleared, said
    /// once in the log and in the grid's warnings, and the grid goes on by
    /// touch; under `scan` the grid ends naming the error.
    fn cannot_scan(&self, link: &mut Link, g: &mut Grid, e: ErrorReply) -> Result<(), End> {
        if self.cfg.method == Method::Scan || e.severity == 9 {
            tracing::error!(grid = g.id, code = e.code, text = %escaped(&e.text), "the server cannot scan and method = \"scan\" allows no fall-back");
            return Err(End::Fatal(e));
        }
        self.clear(link)?;
        if !self.said_cannot_scan.swap(true, Ordering::SeqCst) {
            tracing::warn!(code = e.code, method = %escaped(&e.method), text = %escaped(&e.text), "the server cannot scan: measuring point by point (method = \"auto\")");
        }
        if !g.touch {
            g.touch = true;
            self.send(Event::Warning {
                grid_id: g.id,
                text: format!(
                    "measured point by point: the I++ server cannot scan (error {:04} on {}: {})",
                    e.code, e.method, e.text
                ),
                token: token(g.id, g.next),
            });
        }
        Ok(())
    }

    /// Scans rows from `g.next` on until the plan is done or the grid falls
    /// back to touch (`g.touch`).
    pub(super) fn scan(
        &self,
        link: &mut Link,
        plan: &Plan,
        g: &mut Grid,
        s: &ScanSession,
    ) -> Result<(), End> {
        if g.next < plan.points.len() {
            g.at = self.back_off(link, plan, g.next, row_end(plan, g.next))?;
        }
        while g.next < plan.points.len() && !g.touch {
            if self.stopping() {
                return Err(End::Shutdown);
            }
            let (from, to) = (g.next, row_end(plan, g.next));
            // Every row before this one is on disk before it is scanned.
            while !self.durable_now(g.id, from, true)? {}
            match self.scan_row(link, plan, g, s, from, to)? {
                RowEnd::Points(points) => self.store_row(g, plan, s, from, &points),
                RowEnd::Error(e) if cannot_scan(&e) => self.cannot_scan(link, g, e)?,
                RowEnd::Error(e) => self.recover_row(link, plan, g, e, to)?,
                RowEnd::BadReply(why) => self.bad_reply(g, plan, to, &why),
            }
        }
        Ok(())
    }

    /// The moves to the row's first clearance point and the row's scan.
    fn scan_row(
        &self,
        link: &mut Link,
        plan: &Plan,
        g: &mut Grid,
        s: &ScanSession,
        from: usize,
        to: usize,
    ) -> Result<RowEnd, End> {
        let c = self.cfg.clearance_mm;
        let pts = &plan.points;
        for k in path_to(plan, g.at, from) {
            let p = &pts[k];
            let cmd = codec::go_to([0, 1, 2].map(|a| p.p[a] + c * p.n[a]));
            match link.transact(&cmd, self)? {
                Outcome::Ok(_) => g.at = Some(k),
                Outcome::Err(e) => return Ok(RowEnd::Error(e)),
            }
        }
        let nominals: Vec<([f64; 3], [f64; 3])> =
            pts[from..to].iter().map(|p| (p.p, p.n)).collect();
        // Somewhere along the row until the reply says where it ended.
        g.at = None;
        let done =
            link.transact_within(&scan_on_curve(&nominals), self, self.scan_time(&nominals))?;
        let data = match done {
            Outcome::Ok(d) => d,
            Outcome::Err(e) => return Ok(RowEnd::Error(e)),
        };
        g.at = Some(to - 1);
        let mut collector = ScanCollector::new(s.format.clone());
        for line in &data {
            if let Err(e) = collector.push_line(line) {
                let reason = format!("I++ scan reply of row i = {}: {e}", pts[from].i);
                self.send(Event::Rejected {
                    reason: reason.clone(),
                });
                return Ok(RowEnd::BadReply(reason));
            }
        }
        Ok(match collector.finish(to - from) {
            Ok(points) => RowEnd::Points(points),
            Err(e) => RowEnd::BadReply(format!("I++ scan reply of row i = {}: {e}", pts[from].i)),
        })
    }

    /// How much longer than `timeout_ms` a scan's `%` may take: twice the
    /// path at the configured scan speed (1 mm/s where none is set).
    fn scan_time(&self, nominals: &[([f64; 3], [f64; 3])]) -> Duration {
        let length: f64 = nominals
            .windows(2)
            .map(|w| super::dist2(w[0].0, w[1].0).sqrt())
            .sum();
        let speed = self.cfg.scan_speed_mm_s.unwrap_or(1.0);
        Duration::from_secs_f64((2.0 * length / speed).min(3600.0))
    }

    /// A row's points: the surface points to the journal (Q ≥ 100: the node
    /// is missing and counted), then a sync, before the next row's scan.
    fn store_row(
        &self,
        g: &mut Grid,
        plan: &Plan,
        s: &ScanSession,
        from: usize,
        points: &[ScanPoint],
    ) {
        let reach = self.reach_mm();
        let mut bad = 0;
        for (k, p) in (from..).zip(points) {
            let pt = &plan.points[k];
            let t = token(g.id, k + 1);
            if p.is_bad() {
                bad += 1;
                g.misses += 1;
                self.send(Event::Missed {
                    grid_id: g.id,
                    i: pt.i,
                    j: pt.j,
                    token: t,
                });
                continue;
            }
            let xyz = p.surface(pt.n, s.radius);
            let distance = super::dist2(xyz, pt.p).sqrt();
            if !(distance <= reach) {
                self.implausible(g, pt, k, distance, reach);
                continue;
            }
            self.send(Event::point(g.id, pt.i, pt.j, xyz, t, || {
                format!(" in the scan of row i = {}", pt.i)
            }));
        }
        if bad > 0 {
            tracing::warn!(
                grid = g.id,
                i = plan.points[from].i,
                bad,
                "scanned points reported bad (Q >= 100): their nodes are left missing"
            );
        }
        self.send(Event::Sync);
        g.next = from + points.len();
        g.tries = 0;
        g.bad_replies = 0;
    }

    /// A row whose reply could not be used: scanned once more, then its
    /// nodes are left missing, with a warning.
    fn bad_reply(&self, g: &mut Grid, plan: &Plan, to: usize, why: &str) {
        g.bad_replies += 1;
        if g.bad_replies < 2 {
            tracing::warn!(grid = g.id, error = %escaped(why), "a scan reply that cannot be used: nothing of it is kept, the row is scanned again");
            return;
        }
        tracing::warn!(grid = g.id, error = %escaped(why), "the row's scan reply could not be used twice: its nodes are left missing");
        self.row_missing(g, plan, to);
    }

    /// The nodes `g.next..to` left missing (counted in the misses).
    fn row_missing(&self, g: &mut Grid, plan: &Plan, to: usize) {
        for k in g.next..to {
            let pt = &plan.points[k];
            g.misses += 1;
            self.send(Event::Missed {
                grid_id: g.id,
                i: pt.i,
                j: pt.j,
                token: token(g.id, k + 1),
            });
        }
        g.next = to;
        g.tries = 0;
        g.bad_replies = 0;
    }

    /// An error during a row: cleared, the probe retreats, and the row is
    /// scanned again; after `retries` tries (an emergency stop not counted)
    /// its nodes are left missing.
    fn recover_row(
        &self,
        link: &mut Link,
        plan: &Plan,
        g: &mut Grid,
        e: ErrorReply,
        to: usize,
    ) -> Result<(), End> {
        if e.severity == 9 {
            return Err(End::Fatal(e));
        }
        let operator = link.estop || e.code == 500;
        tracing::warn!(grid = g.id, i = plan.points[g.next].i, severity = e.severity, code = e.code, method = %escaped(&e.method), text = %escaped(&e.text), "I++ server error during a row: cleared, the row is scanned again");
        g.tries += u32::from(!operator);
        self.clear(link)?;
        if g.tries > self.cfg.retries {
            tracing::error!(
                grid = g.id,
                i = plan.points[g.next].i,
                tries = g.tries,
                "the row failed every try: its nodes are left missing"
            );
            self.row_missing(g, plan, to);
        }
        if g.next < plan.points.len() {
            g.at = self.back_off(link, plan, g.next, row_end(plan, g.next))?;
        }
        Ok(())
    }

    /// Reads the position and, when the probe is nearer the part than the
    /// clearance, moves it out along the normal of the nearest node of the
    /// row `from..to` (the row it was scanning or is to scan) to clearance:
    /// that node, from which the way back along the row starts. `None`: the
    /// probe is clear of the part (at home, say) and goes straight to the
    /// row's first clearance point.
    fn back_off(
        &self,
        link: &mut Link,
        plan: &Plan,
        from: usize,
        to: usize,
    ) -> Result<Option<usize>, End> {
        let q = self.position(link)?;
        let pts = &plan.points;
        let Some(k) = (from..to)
            .min_by(|a, b| super::dist2(pts[*a].p, q).total_cmp(&super::dist2(pts[*b].p, q)))
        else {
            return Ok(None);
        };
        let pt = &pts[k];
        let h: f64 = (0..3).map(|a| (q[a] - pt.p[a]) * pt.n[a]).sum();
        let c = self.cfg.clearance_mm;
        if h >= c {
            return Ok(None);
        }
        let to = [0, 1, 2].map(|a| q[a] + (c - h) * pt.n[a]);
        self.expect_ok(link, &codec::go_to(to))?;
        Ok(Some(k))
    }
}

/// The nodes whose clearance points lead from the probe (above node `at`)
/// to node `from`: through every node between them when both are on one
/// lattice row, else straight to `from`.
fn path_to(plan: &Plan, at: Option<usize>, from: usize) -> Vec<usize> {
    let pts = &plan.points;
    match at {
        Some(a) if a != from && pts[a].i == pts[from].i => {
            if a > from {
                (from..=a).rev().collect()
            } else {
                (a..=from).collect()
            }
        }
        _ => vec![from],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> Plan {
        let mut s = String::from("i,j,x,y,z,nx,ny,nz\n");
        for i in 0..3u32 {
            for jj in 0..4u32 {
                let j = if i % 2 == 0 { jj } else { 3 - jj };
                s += &format!("{i},{j},{i},{j},0,0,0,1\n");
            }
        }
        Plan::parse(&s).unwrap()
    }

    #[test]
    fn a_lattice_row_is_the_run_of_nodes_with_one_i_in_plan_order() {
        let p = plan();
        assert_eq!(row_end(&p, 0), 4);
        assert_eq!(row_end(&p, 2), 4);
        assert_eq!(row_end(&p, 4), 8);
        assert_eq!(row_end(&p, 11), 12);
    }

    #[test]
    fn the_way_back_along_a_row_goes_through_every_clearance_point() {
        let p = plan();
        assert_eq!(path_to(&p, Some(7), 4), vec![7, 6, 5, 4]);
        assert_eq!(path_to(&p, Some(3), 4), vec![4]);
        assert_eq!(path_to(&p, None, 4), vec![4]);
        assert_eq!(path_to(&p, Some(4), 4), vec![4]);
    }
}

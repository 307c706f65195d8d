//! The session's set-up (`StartSession` to the part coordinate system),
//! the commands that must succeed, `ClearAllErrors()` and the retreat:
//! what every way of measuring needs around its own commands.

use super::link::{Link, Outcome};
use super::{dist2, End, IppSource};
use crate::config::Plan;
use crate::protocol::ipp::{self as codec, Csy, ErrorReply, PtReport};
use crate::runtime::DaemonState;
use crate::util::backoff::Backoff;
use crate::util::text::escaped;
use std::time::Duration;

impl IppSource {
    pub(super) fn set_up(&self, link: &mut Link) -> Result<(), End> {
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

    pub(super) fn set_props(&self, link: &mut Link) -> Result<(), End> {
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
    pub(super) fn report_format(&self, link: &mut Link) -> Result<(), End> {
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
    pub(super) fn unsupported(
        &self,
        link: &mut Link,
        cmd: &str,
        e: &ErrorReply,
    ) -> Result<(), End> {
        if e.code == 501 || e.severity < 2 {
            tracing::info!(command = cmd, error = %escaped(e), "the server does not support it: carrying on without");
            return self.clear(link);
        }
        Err(End::Link(format!("{cmd} failed: {e}")))
    }

    /// A set-up command that must succeed (after an emergency stop is
    /// released, it is sent again).
    pub(super) fn expect_ok(&self, link: &mut Link, cmd: &str) -> Result<Vec<String>, End> {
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
    pub(super) fn clear(&self, link: &mut Link) -> Result<(), End> {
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

    /// The probe's position now (`Get(X(), Y(), Z())`).
    pub(super) fn position(&self, link: &mut Link) -> Result<[f64; 3], End> {
        let d = self.expect_ok(link, "Get(X(), Y(), Z())")?;
        d.first()
            .and_then(|l| PtReport::parse(l).ok())
            .and_then(|r| r.xyz())
            .ok_or_else(|| End::Link(format!("Get(X(), Y(), Z()) answered {d:?}")))
    }

    /// Reads the position and moves along the normal of the row last sent
    /// (else the nearest node's) out to the clearance distance: a move along
    /// the line the probe came in on, which cannot go through the part.
    pub(super) fn retreat(
        &self,
        link: &mut Link,
        plan: &Plan,
        at: Option<usize>,
    ) -> Result<(), End> {
        let q = self.position(link)?;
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
}

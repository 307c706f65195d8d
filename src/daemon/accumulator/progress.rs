//! What a person sees of the open grid: the status line, the MQTT
//! progress topic and a log line every 2 s; the stall rule
//! (`stall_timeout_s` without a point closes the grid); the log lines and
//! `/metrics` counters of a closed grid.

use super::{Accumulator, GridMeta};
use crate::runtime::{DaemonState, Progress};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

impl Accumulator {
    /// The status line, the progress topic and a log line every 2 s.
    pub(super) fn report_progress(&mut self) {
        let Some(g) = self.grid.as_mut() else {
            return;
        };
        let total = g.nodes.len();
        if g.progress_at.elapsed() >= Duration::from_secs(2) && g.received != g.progress_count {
            let rate =
                (g.received - g.progress_count) as f64 / g.progress_at.elapsed().as_secs_f64();
            tracing::info!(
                grid = g.grid_id,
                points = g.received,
                of = total,
                rate = format!("{rate:.0}/s"),
                coverage = format!("{:.1}%", 100.0 * g.received as f64 / total as f64),
                "acquiring"
            );
            g.progress_at = Instant::now();
            g.progress_count = g.received;
        }
        self.shared.set_status(
            DaemonState::Acquiring,
            format!("grid {}: {}/{} points", g.grid_id, g.received, total),
        );
        self.shared.set_progress(Progress::Acquiring {
            grid_id: g.grid_id,
            points: g.received,
            lattice_points: total,
            coverage: g.received as f64 / total.max(1) as f64,
        });
    }

    pub(super) fn check_stall(&mut self) -> std::io::Result<()> {
        // The configuration bounds it (a week); a value that slipped past
        // would stall never rather than panic.
        let secs = self.shared.config().scan.stall_timeout_s;
        let stall = Duration::try_from_secs_f64(secs).unwrap_or(Duration::MAX);
        let Some(g) = self.grid.as_ref() else {
            return Ok(());
        };
        if g.last_point.elapsed() < stall {
            return Ok(());
        }
        let secs = stall.as_secs_f64();
        tracing::warn!(grid = g.grid_id, "no point for {secs} s: grid stalled");
        self.finish(false, Some(format!("stalled: no point for {secs} s")))
    }
}

pub(super) fn log_closed(meta: &GridMeta) {
    warn_rejected_rate(meta);
    if meta.complete {
        tracing::info!(grid = meta.grid_id, points = meta.points, "grid complete");
    } else {
        tracing::warn!(
            grid = meta.grid_id,
            points = meta.points,
            reason = meta.reason.as_deref().unwrap_or(""),
            process = meta.process,
            "grid incomplete"
        );
    }
}

/// Above this fraction of rejected lines per point a grid's link is
/// suspect (noise, wrong baud, a wrong format) and says so, even when the
/// grid completes.
const REJECTED_RATE_WARNING: f64 = 0.01;

fn warn_rejected_rate(meta: &GridMeta) {
    let rejected = meta.counters.rejected_lines;
    let rate = rejected as f64 / (meta.points as f64).max(1.0);
    if rate > REJECTED_RATE_WARNING {
        tracing::warn!(
            grid = meta.grid_id,
            rejected,
            points = meta.points,
            rate_pct = %crate::util::num::sig(rate * 100.0, 3),
            "many lines of this grid were rejected (more than 1 % of its points): check the link and the device's format"
        );
    }
}

/// Adds a closed grid's points and rejections to the `/metrics` counters.
pub(super) fn count_closed(m: &crate::runtime::Metrics, meta: &GridMeta) {
    let c = &meta.counters;
    m.points_accepted
        .fetch_add(meta.points as u64, Ordering::Relaxed);
    for (counter, n) in [
        (&m.rejected_lines, c.rejected_lines),
        (&m.duplicates, c.duplicates),
        (&m.conflicts, c.conflicts),
        (&m.out_of_range, c.out_of_range),
        (&m.gaps, c.gaps),
    ] {
        counter.fetch_add(n, Ordering::Relaxed);
    }
}

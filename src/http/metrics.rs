//! `/metrics` in the Prometheus text exposition format (version 0.0.4):
//! `# HELP` and `# TYPE` before each family, label values escaped,
//! histograms as cumulative `_bucket{le=...}` lines with `+Inf`, `_sum`
//! and `_count`.

use crate::runtime::{Histogram, Metrics, Shared};
use std::fmt::Write as _;
use std::sync::atomic::Ordering;

/// A label value with `\`, `"` and newlines escaped.
fn escape(v: &str) -> String {
    v.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

struct Out {
    text: String,
    instrument: String,
}

impl Out {
    fn family(&mut self, name: &str, kind: &str, help: &str) {
        let _ = writeln!(self.text, "# HELP {name} {help}");
        let _ = writeln!(self.text, "# TYPE {name} {kind}");
    }

    fn sample(&mut self, name: &str, labels: &[(&str, &str)], v: f64) {
        let mut l = format!("instrument=\"{}\"", self.instrument);
        for (k, val) in labels {
            let _ = write!(l, ",{k}=\"{}\"", escape(val));
        }
        let _ = writeln!(self.text, "{name}{{{l}}} {}", number(v));
    }

    fn histogram(&mut self, name: &str, help: &str, h: Option<Histogram>) {
        self.family(name, "histogram", help);
        let Some(h) = h else { return };
        let mut cumulative = 0;
        for (b, c) in h.bounds.iter().zip(&h.counts) {
            cumulative += c;
            self.sample(
                &format!("{name}_bucket"),
                &[("le", &number(*b))],
                cumulative as f64,
            );
        }
        self.sample(&format!("{name}_bucket"), &[("le", "+Inf")], h.count as f64);
        self.sample(&format!("{name}_sum"), &[], h.sum);
        self.sample(&format!("{name}_count"), &[], h.count as f64);
    }
}

/// A sample value as Prometheus reads it (`+Inf`, `NaN`, or a float).
fn number(v: f64) -> String {
    if v.is_nan() {
        "NaN".into()
    } else if v.is_infinite() {
        if v > 0.0 { "+Inf" } else { "-Inf" }.into()
    } else {
        format!("{v}")
    }
}

/// The whole `/metrics` page.
pub fn render(shared: &Shared) -> String {
    let m = &shared.metrics;
    let mut o = Out {
        text: String::new(),
        instrument: escape(&shared.instrument),
    };
    let get = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed) as f64;
    o.family(
        "freeformd_points_accepted_total",
        "counter",
        "Points stored in the grids closed since the start.",
    );
    o.sample(
        "freeformd_points_accepted_total",
        &[],
        get(&m.points_accepted),
    );
    o.family(
        "freeformd_lines_rejected_total",
        "counter",
        "Lines and points not stored, by reason, in the grids closed since the start.",
    );
    for (reason, c) in [
        ("bad_line", &m.rejected_lines),
        ("duplicate", &m.duplicates),
        ("conflict", &m.conflicts),
        ("out_of_range", &m.out_of_range),
        ("gap", &m.gaps),
    ] {
        o.sample(
            "freeformd_lines_rejected_total",
            &[("reason", reason)],
            get(c),
        );
    }
    o.family(
        "freeformd_grids_closed_total",
        "counter",
        "Grids closed by the accumulator since the start.",
    );
    let closed = shared.grids_closed.load(Ordering::SeqCst) as f64;
    o.sample("freeformd_grids_closed_total", &[], closed);
    grids(&mut o, m);
    o.histogram(
        "freeformd_processing_seconds",
        "Seconds from taking a grid off the queue to its result files.",
        Metrics::snapshot(&m.processing),
    );
    o.histogram(
        "freeformd_journal_sync_seconds",
        "Seconds of one journal write and fsync.",
        Metrics::snapshot(&m.journal_sync),
    );
    sinks(&mut o, shared);
    state(&mut o, shared);
    o.text
}

fn grids(o: &mut Out, m: &Metrics) {
    o.family(
        "freeformd_grids_total",
        "counter",
        "Grids written since the start, by outcome (a failure record is `failed`).",
    );
    for (outcome, c) in [
        ("pass", &m.passed),
        ("fail", &m.failed_verdict),
        ("not_evaluated", &m.not_evaluated),
        ("failed", &m.failures),
    ] {
        let v = c.load(Ordering::Relaxed) as f64;
        o.sample("freeformd_grids_total", &[("outcome", outcome)], v);
    }
}

fn sinks(o: &mut Out, shared: &Shared) {
    let states = shared.sink_states();
    o.family(
        "freeformd_sink_queue_depth",
        "gauge",
        "Messages waiting in a sink's outbox.",
    );
    for (name, s) in &states {
        o.sample(
            "freeformd_sink_queue_depth",
            &[("sink", name)],
            s.queued as f64,
        );
    }
    o.family(
        "freeformd_sink_state",
        "gauge",
        "1 for a sink's current connection state.",
    );
    for (name, s) in &states {
        o.sample(
            "freeformd_sink_state",
            &[("sink", name), ("state", &s.state)],
            1.0,
        );
    }
}

fn state(o: &mut Out, shared: &Shared) {
    o.family(
        "freeformd_state",
        "gauge",
        "The daemon's state as the PLC register codes it (0 stopped, 1 idle, 2 acquiring, 3 waiting for the device, 4 starting, 5 storage not writable).",
    );
    let code = f64::from(shared.state().code());
    o.sample("freeformd_state", &[], code);
    let last = shared.last_result();
    o.family(
        "freeformd_last_verdict",
        "gauge",
        "1 for the verdict of the newest result (PASS, FAIL, NOT_EVALUATED).",
    );
    if let Some(l) = &last {
        o.sample("freeformd_last_verdict", &[("verdict", &l.verdict)], 1.0);
    }
    o.family(
        "freeformd_last_grid_id",
        "gauge",
        "The grid id of the newest result or failure.",
    );
    if let Some(l) = &last {
        o.sample("freeformd_last_grid_id", &[], f64::from(l.grid_id));
    }
}

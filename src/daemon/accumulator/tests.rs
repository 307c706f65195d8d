//! The accumulator's unit tests: events in, the pending queue and the
//! state directory out.

use super::burst::BURST_FILE;
use super::*;
use crate::config::Config;
use crate::daemon::journal::JournalWriter;
use crate::scan::Scan;
use crate::util::fs::{visible_entries, write_json_atomic};
use std::path::Path;

struct Fixture {
    acc: Accumulator,
    dir: PathBuf,
    durable: Arc<Durable>,
    resume: Resume,
}

fn fixture(name: &str, setup: impl FnOnce(&Path)) -> Fixture {
    let dir = std::env::temp_dir().join(format!("freeformd-acc-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    setup(&dir);
    let mut cfg = Config::default();
    cfg.instrument.name = "t".into();
    let shared = Arc::new(Shared::new(cfg));
    let durable = Arc::new(Durable::default());
    let (acc, resume) = Accumulator::recover(shared, durable.clone(), dir.clone()).unwrap();
    Fixture {
        acc,
        dir,
        durable,
        resume,
    }
}

impl Fixture {
    fn feed(&mut self, events: impl IntoIterator<Item = Event>) {
        for ev in events {
            self.acc.handle(ev).unwrap();
        }
    }

    /// The pending queue, oldest first.
    fn pending(&self) -> Vec<(GridMeta, Scan)> {
        visible_entries(&self.dir.join("pending"))
            .unwrap()
            .iter()
            .map(|d| {
                let m = serde_json::from_slice(&std::fs::read(d.join("meta.json")).unwrap());
                let s = Scan::from_csv(&std::fs::read_to_string(d.join("scan.csv")).unwrap());
                (m.unwrap(), s.unwrap_or(Scan::new(0, 0)))
            })
            .collect()
    }
}

impl Drop for Fixture {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

fn start(grid_id: u32, token: u64) -> Event {
    Event::GridStarted {
        grid_id,
        nu: 2,
        nv: 3,
        part: crate::protocol::part::PartId::device(),
        token,
    }
}

fn pt(grid_id: u32, k: u32, z: f64, token: u64) -> Event {
    Event::Point {
        grid_id,
        i: k / 3,
        j: k % 3,
        xyz: [k as f64, 1.0, z],
        token,
    }
}

fn end(grid_id: u32, n: Option<u32>, token: u64) -> Event {
    Event::GridEnded {
        grid_id,
        n_points: n,
        token,
    }
}

/// Grid 7 with the points `ks` (z = 0) and END announcing `n`.
fn grid(grid_id: u32, ks: &[u32], n: Option<u32>) -> Vec<Event> {
    let mut v = vec![start(grid_id, 1)];
    v.extend(ks.iter().map(|&k| pt(grid_id, k, 0.0, 10 + k as u64)));
    v.push(end(grid_id, n, 20));
    v
}

#[test]
fn a_grid_whose_announced_points_all_arrived_is_queued_complete() {
    let mut f = fixture("complete", |_| {});
    f.feed(grid(7, &[5, 0, 1, 2, 3, 4], Some(6)));
    let q = f.pending();
    assert_eq!(q.len(), 1);
    let (m, s) = &q[0];
    assert_eq!(
        (m.grid_id, m.points, m.complete, m.process),
        (7, 6, true, true)
    );
    assert_eq!((m.coverage, m.reason.as_deref()), (1.0, None));
    assert_eq!(s.get(1, 2), Some([5.0, 1.0, 0.0]));
    assert!(!f.dir.join("grid-7.journal").exists());
    assert_eq!(f.durable.get(), 20, "everything up to END is durable");
}

#[test]
fn a_missing_point_makes_the_grid_incomplete_and_below_min_coverage_failed() {
    let mut f = fixture("incomplete", |_| {});
    f.feed(grid(7, &[0, 1, 2, 3, 4], Some(6)));
    let (m, s) = &f.pending()[0];
    assert!(!m.complete && !m.process);
    let why = m.reason.as_deref().unwrap();
    assert!(
        why.contains("END announced 6 points, 5 arrived") && why.contains("below min_coverage"),
        "{why}"
    );
    assert_eq!(s.measured(), 5, "the points are kept with the failure");
}

#[test]
fn duplicates_conflicts_and_deliveries_again_are_told_apart() {
    let mut f = fixture("dups", |_| {});
    f.feed([start(7, 1), pt(7, 0, 0.0, 10)]);
    // The same message again (a re-read, a resend): nothing happened.
    f.feed([pt(7, 0, 0.0, 10)]);
    // The same value under a new SEQ: the device sent it twice.
    f.feed([pt(7, 0, 0.0, 11)]);
    // Another value: a conflict, the first is kept.
    f.feed([pt(7, 0, 0.5, 12)]);
    // Out of the lattice.
    f.feed([Event::Point {
        grid_id: 7,
        i: 2,
        j: 0,
        xyz: [0.0; 3],
        token: 13,
    }]);
    f.feed((1..6).map(|k| pt(7, k, 0.0, 20 + k as u64)));
    f.feed([end(7, Some(6), 30)]);
    let (m, s) = &f.pending()[0];
    assert!(m.complete);
    let c = m.counters;
    assert_eq!((c.duplicates, c.conflicts, c.out_of_range), (1, 1, 1));
    assert_eq!(s.get(0, 0), Some([0.0, 1.0, 0.0]));
}

#[test]
fn a_rejected_point_is_counted_and_leaves_its_node_empty() {
    let mut f = fixture("rejected", |_| {});
    f.feed([start(7, 1)]);
    f.feed((0..5).map(|k| pt(7, k, 0.0, 10 + k as u64)));
    f.feed([
        Event::PointRejected {
            grid_id: 7,
            i: 1,
            j: 2,
            reason: "non-finite coordinate".into(),
            token: 15,
        },
        // Modbus: no count announced.
        end(7, None, 16),
    ]);
    let (m, s) = &f.pending()[0];
    assert!(!m.complete);
    assert_eq!(
        m.reason.as_deref().unwrap(),
        "1 of 6 points rejected; coverage 83.3 % is below min_coverage 100.0 %"
    );
    assert_eq!(m.counters.rejected_lines, 1);
    assert_eq!(s.get(1, 2), None);
    assert_eq!(f.durable.get(), 16, "the rejected point is acknowledged");
}

/// GRID of 4 x 3 and its first ten points (not a short-lived grid).
fn ten_points(grid_id: u32, token: u64) -> Vec<Event> {
    let mut v = vec![Event::GridStarted {
        grid_id,
        nu: 4,
        nv: 3,
        part: crate::protocol::part::PartId::device(),
        token,
    }];
    v.extend((0..10).map(|k| pt(grid_id, k, 0.0, token + 1 + k as u64)));
    v
}

#[test]
fn a_new_grid_or_a_new_session_ends_the_open_grid() {
    let mut f = fixture("superseded", |_| {});
    f.feed(ten_points(7, 1));
    f.feed(ten_points(8, 20));
    f.feed([Event::Hello {
        device_id: "CMM01".into(),
        resume_grid: None,
        token: 40,
    }]);
    let q = f.pending();
    assert_eq!(q.len(), 2);
    assert!(q[0]
        .0
        .reason
        .as_deref()
        .unwrap()
        .contains("grid 8 began before grid 7 ended"));
    assert!(q[1]
        .0
        .reason
        .as_deref()
        .unwrap()
        .contains("restarted without resuming grid 8"));
    // A session that resumes the grid keeps it open.
    f.feed(ten_points(9, 50));
    f.feed([Event::Hello {
        device_id: "CMM01".into(),
        resume_grid: Some(9),
        token: 70,
    }]);
    assert_eq!(f.pending().len(), 2);
}

#[test]
fn an_oversized_grid_is_refused_with_a_failure_record() {
    let mut f = fixture("oversized", |_| {});
    f.feed([
        Event::GridStarted {
            grid_id: 3,
            nu: 100_000,
            nv: 100_000,
            part: crate::protocol::part::PartId::device(),
            token: 1,
        },
        pt(3, 0, 0.0, 2),
    ]);
    let (m, _) = &f.pending()[0];
    assert_eq!((m.grid_id, m.process), (3, false));
    assert!(m.reason.as_deref().unwrap().contains("max_points"));
    assert_eq!(
        m.counters.rejected_lines, 0,
        "its points are not counted as strays"
    );
}

#[test]
fn short_lived_failed_grids_in_a_row_are_merged_into_one_record() {
    let mut f = fixture("burst", |_| {});
    // Grids 1..=5 each superseded at once, with a point or none.
    for g in 1..=5 {
        f.feed([start(g, g as u64 * 10), pt(g, 0, 0.0, g as u64 * 10 + 1)]);
    }
    assert!(f.dir.join(BURST_FILE).exists(), "the burst is kept on disk");
    // A real grid: the burst gets its record first.
    f.feed(grid(6, &[0, 1, 2, 3, 4, 5], Some(6)));
    let q = f.pending();
    let ids: Vec<u32> = q.iter().map(|(m, _)| m.grid_id).collect();
    assert_eq!(
        ids,
        [1, 2, 6],
        "grid 1 has its own record, 2..=5 one together"
    );
    assert_eq!(q[0].0.merged, None);
    let merged = q[1].0.merged.clone().unwrap();
    assert_eq!(
        merged,
        Merged {
            grids: 4,
            first_grid_id: 2,
            last_grid_id: 5,
            points: 4
        }
    );
    let why = q[1].0.reason.as_deref().unwrap();
    assert!(why.starts_with("4 grids (2 to 5)"), "{why}");
    assert!(why.contains("grid 6 began before grid 5 ended"), "{why}");
    assert!(q[2].0.complete);
    assert!(!f.dir.join(BURST_FILE).exists());
}

#[test]
fn a_burst_left_by_a_crash_gets_its_record_at_the_next_start() {
    let meta = GridMeta {
        grid_id: 2,
        merged: Some(Merged {
            grids: 3,
            first_grid_id: 2,
            last_grid_id: 4,
            points: 0,
        }),
        ..GridMeta::default()
    };
    let f = fixture("burst-crash", |d| {
        write_json_atomic(&d.join(BURST_FILE), &meta).unwrap();
    });
    let q = f.pending();
    assert_eq!(q.len(), 1);
    assert_eq!(q[0].0, meta);
    assert!(!f.dir.join(BURST_FILE).exists());
}

fn journal(dir: &Path, grid_id: u32, points: &[(u64, u32)], end: Option<u32>) -> PathBuf {
    let p = dir.join(format!("grid-{grid_id}.journal"));
    let mut w = JournalWriter::create(
        &p,
        grid_id,
        2,
        3,
        "CMM01",
        1,
        &crate::protocol::part::PartId::device(),
    )
    .unwrap();
    for &(token, k) in points {
        w.point(token, k / 3, k % 3, [k as f64, 1.0, 0.0]);
    }
    if let Some(n) = end {
        w.end(n);
    }
    w.sync().unwrap();
    p
}

#[test]
fn a_resumed_grid_does_not_count_points_it_is_sent_again_as_duplicates() {
    let mut f = fixture("resume", |d| {
        journal(d, 7, &[(11, 0), (12, 1), (13, 2)], None);
    });
    // The device resends what was not yet acknowledged, then the rest.
    f.feed((1..6).map(|k| pt(7, k, 0.0, 11 + k as u64)));
    f.feed([end(7, Some(6), 20)]);
    let (m, _) = &f.pending()[0];
    assert!(m.complete && m.recovered);
    assert_eq!(m.counters.duplicates, 0);
}

#[test]
fn a_damaged_journal_record_costs_that_point_and_is_named_in_the_reason() {
    let f = fixture("damaged", |d| {
        let p = journal(d, 7, &[(11, 0), (12, 1), (13, 2), (14, 3)], Some(4));
        let mut b = std::fs::read(&p).unwrap();
        b[34 + 49 + 30] ^= 0xFF; // inside point 1
        std::fs::write(&p, b).unwrap();
    });
    let (m, s) = &f.pending()[0];
    assert_eq!(m.points, 3);
    assert_eq!(s.get(0, 1), None);
    let why = m.reason.as_deref().unwrap();
    assert!(
        why.contains("grid-7.journal") && why.contains("checksum"),
        "{why}"
    );
}

#[test]
fn a_journal_with_a_damaged_header_gets_a_failure_record() {
    let f = fixture("header", |d| {
        let p = journal(d, 9, &[(11, 0)], None);
        let mut b = std::fs::read(&p).unwrap();
        b[6] ^= 0xFF;
        std::fs::write(&p, b).unwrap();
    });
    let (m, _) = &f.pending()[0];
    assert_eq!((m.grid_id, m.process), (9, false));
    let why = m.reason.as_deref().unwrap();
    assert!(
        why.contains("header") && why.contains("grid-9.corrupt"),
        "{why}"
    );
}

#[test]
fn a_refused_grid_is_never_merged_into_a_burst_of_short_grids() {
    let mut f = fixture("refusal-burst", |_| {});
    // Grids 1..=3 each superseded at once: 1 alone, 2 and 3 a burst.
    for g in 1..=3 {
        f.feed([start(g, g as u64 * 10), pt(g, 0, 0.0, g as u64 * 10 + 1)]);
    }
    // An oversized GRID: grid 3 ends, grid 4 is refused (0 points, ended
    // as it began: short-lived to look at, but a refusal).
    f.feed([Event::GridStarted {
        grid_id: 4,
        nu: 100_000,
        nv: 100_000,
        part: crate::protocol::part::PartId::device(),
        token: 40,
    }]);
    f.feed(grid(5, &[0, 1, 2, 3, 4, 5], Some(6)));
    let q = f.pending();
    let ids: Vec<u32> = q.iter().map(|(m, _)| m.grid_id).collect();
    assert_eq!(ids, [1, 2, 4, 5], "the refusal has a record of its own");
    assert_eq!(q[1].0.merged.as_ref().map(|m| m.grids), Some(2));
    assert_eq!(q[2].0.merged, None);
    let why = q[2].0.reason.as_deref().unwrap();
    assert!(why.starts_with("GRID 4 of 100000 x 100000"), "{why}");
}

#[test]
fn a_journal_that_says_its_grid_ended_leaves_no_grid_to_resume() {
    let f = fixture("resume-ended", |d| {
        journal(d, 7, &[(11, 0), (12, 1)], Some(2));
    });
    assert_eq!(f.pending().len(), 1, "grid 7 is closed from its journal");
    assert!(f.acc.grid.is_none());
    assert_eq!(f.resume.grid_id, None, "no open grid is resumed");
    assert_eq!(f.resume.last_grid_id, Some(7));
    assert_eq!(f.resume.token, Some(12), "the stream goes on after it");
}

#[test]
fn a_journal_without_an_end_is_resumed_as_the_open_grid() {
    let f = fixture("resume-open", |d| {
        journal(d, 7, &[(11, 0), (12, 1)], None);
    });
    assert!(f.pending().is_empty());
    assert_eq!(
        (f.resume.grid_id, f.resume.last_grid_id, f.resume.token),
        (Some(7), Some(7), Some(12))
    );
}

/// The pending entry of grid 7, staged (hidden) with its journal moved
/// into it, as a crash just before the entry's last rename leaves it.
fn staged_with_journal(d: &Path) {
    let p = journal(d, 7, &[(11, 0), (12, 1)], Some(2));
    let stage = d.join("pending").join(".00000001-grid-7.tmp");
    std::fs::create_dir_all(&stage).unwrap();
    let meta = GridMeta {
        grid_id: 7,
        started_ms: 1,
        ended_ms: 5,
        points: 2,
        ..GridMeta::default()
    };
    write_json_atomic(&stage.join("meta.json"), &meta).unwrap();
    std::fs::write(stage.join("scan.csv"), Scan::new(2, 3).to_csv()).unwrap();
    std::fs::rename(&p, stage.join("journal")).unwrap();
}

#[test]
fn a_grid_whose_entry_was_staged_with_its_journal_is_queued_once_at_the_next_start() {
    let f = fixture("staged", |d| {
        std::fs::create_dir_all(d.join("pending")).unwrap();
        staged_with_journal(d);
    });
    let q = f.pending();
    assert_eq!(q.len(), 1, "the staged entry is the grid's one record");
    assert_eq!((q[0].0.grid_id, q[0].0.ended_ms), (7, 5));
    assert!(!f.dir.join("grid-7.journal").exists());
    assert_eq!(f.resume.grid_id, None);
}

#[test]
fn a_closed_grid_leaves_its_journal_only_inside_its_pending_entry() {
    let mut f = fixture("closed-journal", |_| {});
    f.feed(grid(7, &[0, 1, 2, 3, 4, 5], Some(6)));
    let entries = visible_entries(&f.dir.join("pending")).unwrap();
    assert_eq!(entries.len(), 1);
    assert!(entries[0].join("journal").exists(), "{entries:?}");
    assert!(!f.dir.join("grid-7.journal").exists());
    // The next start finds nothing to close again.
    let shared = Arc::new(Shared::new(Config::default()));
    let (_, resume) =
        Accumulator::recover(shared, Arc::new(Durable::default()), f.dir.clone()).unwrap();
    assert_eq!(resume.token, None);
    assert_eq!(visible_entries(&f.dir.join("pending")).unwrap().len(), 1);
}

#[test]
fn a_short_grid_whose_journal_outlived_its_merge_is_not_closed_again() {
    let f = fixture("burst-journal", |d| {
        journal(d, 5, &[(11, 0)], None);
        // The burst as written just before grid 5's journal would have
        // been removed.
        let burst = serde_json::json!({
            "instrument": "t", "grid_id": 2, "device_id": "CMM01", "nu": 0, "nv": 0,
            "started_ms": 1, "ended_ms": 3, "points": 4, "coverage": 0.0,
            "complete": false, "process": false, "reason": "4 grids (2 to 5)",
            "counters": Counters::default(), "recovered": false,
            "merged": {"grids": 4, "first_grid_id": 2, "last_grid_id": 5, "points": 4},
            "closing": {"grid_id": 5, "device_id": "CMM01", "started_ms": 1}
        });
        write_json_atomic(&d.join(BURST_FILE), &burst).unwrap();
    });
    let q = f.pending();
    assert_eq!(q.len(), 1, "the burst once, grid 5 not again");
    assert_eq!(q[0].0.merged.as_ref().map(|m| m.last_grid_id), Some(5));
    assert!(!f.dir.join("grid-5.journal").exists());
    assert_eq!(f.resume.grid_id, None);
    assert!(!f.dir.join(BURST_FILE).exists());
}

#[test]
fn a_grid_read_whole_and_one_assembled_are_judged_by_one_rule() {
    let min = 0.9;
    // Every node: complete and processed, no reason.
    let all = GridOutcome::judge(6, 6, true, Vec::new(), min);
    assert_eq!((all.complete, all.process, all.reason), (true, true, None));
    // Announced complete but no point: neither.
    let none = GridOutcome::judge(0, 6, true, Vec::new(), min);
    assert!(!none.complete && !none.process);
    assert_eq!(
        none.reason.as_deref(),
        Some("no point arrived; coverage 0.0 % is below min_coverage 90.0 %")
    );
    // Incomplete above min_coverage: processed with its reason.
    let most = GridOutcome::judge(19, 20, false, vec!["END announced 20".into()], min);
    assert!(!most.complete && most.process);
    assert_eq!(most.reason.as_deref(), Some("END announced 20"));
    // A refusal: never processed.
    let refused = GridOutcome::refused("GRID too big".into());
    assert!(!refused.process && refused.reason.is_some());
}

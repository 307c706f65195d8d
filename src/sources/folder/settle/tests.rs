//! The folder's state machine, case by case and by property.

use super::*;
use proptest::prelude::*;
use std::time::{Duration, UNIX_EPOCH};

const SETTLE: u64 = 500;

fn file(bytes: u64, mtime_s: u64) -> Option<Look> {
    Some(Look {
        kind: Kind::Regular,
        ino: 1,
        bytes,
        mtime: Some(UNIX_EPOCH + Duration::from_secs(mtime_s)),
    })
}

#[test]
fn a_closed_file_still_for_settle_ms_is_taken() {
    let mut c = Candidate::new(Heard::Written, 0);
    assert_eq!(c.looked(file(10, 1), 0, SETTLE), Next::Wait);
    c.heard(Heard::Closed, 100);
    assert_eq!(c.looked(file(10, 1), 599, SETTLE), Next::Wait);
    assert_eq!(c.looked(file(10, 1), 600, SETTLE), Next::Take);
}

#[test]
fn a_writer_that_pauses_longer_than_settle_ms_holding_the_file_open_is_waited_for() {
    let mut c = Candidate::new(Heard::Written, 0);
    assert_eq!(c.looked(file(10, 1), 0, SETTLE), Next::Wait);
    assert_eq!(c.looked(file(10, 1), 5_000, SETTLE), Next::Wait);
    c.heard(Heard::Written, 5_000);
    assert_eq!(c.looked(file(20, 6), 5_000, SETTLE), Next::Wait);
    c.heard(Heard::Closed, 5_010);
    assert_eq!(c.looked(file(20, 6), 5_510, SETTLE), Next::Take);
}

#[test]
fn a_file_whose_close_is_never_heard_is_taken_after_the_silent_bound() {
    let mut c = Candidate::new(Heard::Written, 0);
    assert_eq!(c.looked(file(10, 1), 0, SETTLE), Next::Wait);
    let late = WRITER_SILENT_MS;
    assert_eq!(c.looked(file(10, 1), late - 1, SETTLE), Next::Wait);
    assert_eq!(c.looked(file(10, 1), late, SETTLE), Next::TakeUnclosed);
}

#[test]
fn a_listed_file_is_taken_once_its_size_and_mtime_are_still() {
    let mut c = Candidate::new(Heard::Listed, 0);
    assert_eq!(c.looked(file(10, 1), 0, SETTLE), Next::Wait);
    assert_eq!(c.looked(file(20, 2), 400, SETTLE), Next::Wait);
    assert_eq!(c.looked(file(20, 2), 899, SETTLE), Next::Wait);
    assert_eq!(c.looked(file(20, 2), 900, SETTLE), Next::Take);
}

#[test]
fn a_renamed_file_is_taken_at_once_unless_it_changes() {
    let mut c = Candidate::new(Heard::RenamedIn, 0);
    assert_eq!(c.looked(file(10, 1), 0, SETTLE), Next::Take);
    let mut c = Candidate::new(Heard::RenamedIn, 0);
    c.look = file(10, 1);
    assert_eq!(c.looked(file(30, 2), 10, SETTLE), Next::Wait);
}

#[test]
fn an_empty_file_is_never_taken_and_one_filled_later_is() {
    let mut c = Candidate::new(Heard::Written, 0);
    c.heard(Heard::Closed, 1);
    for t in [0, 1_000, 100_000, WRITER_SILENT_MS * 2] {
        assert_eq!(c.looked(file(0, 1), t, SETTLE), Next::Wait);
    }
    let t = WRITER_SILENT_MS * 2;
    c.heard(Heard::Written, t);
    c.heard(Heard::Closed, t + 10);
    assert_eq!(c.looked(file(40, 9), t + 10, SETTLE), Next::Wait);
    assert_eq!(c.looked(file(40, 9), t + 10 + SETTLE, SETTLE), Next::Take);
}

#[test]
fn links_and_other_names_are_set_aside_and_other_kinds_left_alone() {
    let mut c = Candidate::new(Heard::RenamedIn, 0);
    let look = |kind| {
        Some(Look {
            kind,
            ino: 1,
            bytes: 10,
            mtime: None,
        })
    };
    assert_eq!(
        c.looked(look(Kind::Link), 0, SETTLE),
        Next::SetAside(Kind::Link)
    );
    assert_eq!(
        c.looked(look(Kind::ManyNames), 0, SETTLE),
        Next::SetAside(Kind::ManyNames)
    );
    assert_eq!(c.looked(look(Kind::Other), 0, SETTLE), Next::Ignore);
    assert_eq!(c.looked(None, 0, SETTLE), Next::Forget);
}

#[test]
fn a_file_changed_while_read_is_read_again_once_still() {
    let mut c = Candidate::new(Heard::RenamedIn, 0);
    assert_eq!(c.looked(file(10, 1), 0, SETTLE), Next::Take);
    c.changed(50);
    assert_eq!(c.looked(file(25, 2), 50, SETTLE), Next::Wait);
    assert_eq!(c.looked(file(25, 2), 550, SETTLE), Next::Take);
}

#[test]
fn a_lost_event_queue_leaves_stillness_to_decide() {
    let mut c = Candidate::new(Heard::Written, 0);
    assert_eq!(c.looked(file(10, 1), 0, SETTLE), Next::Wait);
    c.heard(Heard::Lost, 10);
    assert_eq!(c.looked(file(10, 1), SETTLE, SETTLE), Next::Take);
}

/// One step of what happens to a file: an event, a write (its size and
/// mtime change), a look, or time passing.
#[derive(Clone, Debug)]
enum Step {
    Hear(Heard),
    /// Grows (or is truncated to) this size with a new mtime.
    Write(u64),
    Relink(Kind),
    Wait(u64),
}

fn step() -> impl Strategy<Value = Step> {
    prop_oneof![
        prop_oneof![
            Just(Heard::Written),
            Just(Heard::Closed),
            Just(Heard::RenamedIn),
            Just(Heard::Listed),
            Just(Heard::Lost),
        ]
        .prop_map(Step::Hear),
        (0u64..4).prop_map(Step::Write),
        prop_oneof![
            Just(Kind::Regular),
            Just(Kind::Link),
            Just(Kind::ManyNames),
            Just(Kind::Other),
        ]
        .prop_map(Step::Relink),
        prop_oneof![(0u64..2 * SETTLE), Just(WRITER_SILENT_MS)].prop_map(Step::Wait),
    ]
}

/// What the model knows of the file, beside the candidate.
struct World {
    look: Look,
    now: u64,
    /// When the file last changed (size, mtime or kind).
    changed: u64,
    /// Heard written with no close, rename or loss heard since.
    open: bool,
    /// Renamed in, with no write heard or seen since.
    renamed: bool,
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    /// Whatever happens (grow, pause, truncate, rename, link), a file is
    /// taken only when it is a regular non-empty file, not heard open
    /// (unless silent for the bound), and still since its last change for
    /// settle_ms or renamed in since; links and other names are never
    /// taken; and a closed, still, non-empty file is taken in the end.
    #[test]
    fn the_folder_takes_only_finished_regular_files(steps in proptest::collection::vec(step(), 1..40)) {
        let mut c = Candidate::new(Heard::Listed, 0);
        let mut w = World {
            look: Look { kind: Kind::Regular, ino: 1, bytes: 1, mtime: Some(UNIX_EPOCH) },
            now: 0,
            changed: 0,
            open: false,
            renamed: false,
        };
        let mut mtime = 0;
        for s in steps {
            match s {
                Step::Hear(h) => {
                    c.heard(h, w.now);
                    match h {
                        Heard::Written => {
                            w.open = true;
                            w.renamed = false;
                        }
                        Heard::RenamedIn => {
                            w.open = false;
                            w.renamed = true;
                        }
                        Heard::Closed | Heard::Lost => w.open = false,
                        Heard::Listed => {}
                    }
                }
                Step::Write(bytes) => {
                    mtime += 1;
                    w.look.bytes = bytes;
                    w.look.mtime = Some(UNIX_EPOCH + Duration::from_secs(mtime));
                    w.changed = w.now;
                    w.renamed = false;
                }
                Step::Relink(kind) if kind != w.look.kind => {
                    w.look.kind = kind;
                    w.changed = w.now;
                    w.renamed = false;
                }
                Step::Relink(_) => {}
                Step::Wait(ms) => w.now += ms,
            }
            let next = c.looked(Some(w.look), w.now, SETTLE);
            match next {
                Next::Take => {
                    prop_assert_eq!(w.look.kind, Kind::Regular);
                    prop_assert!(w.look.bytes > 0);
                    prop_assert!(!w.open);
                    prop_assert!(w.renamed || w.now - w.changed >= SETTLE);
                }
                Next::TakeUnclosed => {
                    prop_assert!(w.look.bytes > 0);
                    prop_assert!(w.now - w.changed >= WRITER_SILENT_MS);
                }
                Next::SetAside(k) => prop_assert!(matches!(k, Kind::Link | Kind::ManyNames)),
                Next::Ignore => prop_assert_eq!(w.look.kind, Kind::Other),
                Next::Wait => prop_assert_eq!(w.look.kind, Kind::Regular),
                Next::Forget => prop_assert!(false, "the file is there"),
            }
        }
        if w.look.kind == Kind::Regular && w.look.bytes > 0 {
            c.heard(Heard::Closed, w.now);
            prop_assert_eq!(c.looked(Some(w.look), w.now + SETTLE, SETTLE), Next::Take);
        }
    }
}

//! A crash at the step where the accumulator hands a closed grid on
//! (issue 26): the daemon is aborted right after the grid's pending entry
//! is written (`FREEFORMD_CRASH_AT=grid-queued`, as `kill -9` at that
//! instant), started again, and the grid must end with exactly one result
//! and one outbox entry per sink, not be closed a second time from its
//! journal.

use cmm_sim::serial::{SerialOptions, SerialSim};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

mod common;
use common::*;

/// The daemon on `cfg` with `FREEFORMD_CRASH_AT=point`; its exit code
/// (`None` for a death by a signal, as an abort is).
fn run_until_crash(env: &Env, cfg: &Path, point: &str) -> Option<i32> {
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(env.dir.join("daemon.log"))
        .unwrap();
    let mut d = Command::new(bin())
        .args(["run", "--config", cfg.to_str().unwrap(), "--scans", "1"])
        .env("RUST_LOG", "info")
        .env("FREEFORMD_CRASH_AT", point)
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap();
    let code = wait(&mut d, Duration::from_secs(60));
    assert!(
        env.log().contains("FREEFORMD_CRASH_AT: aborting here"),
        "the daemon never reached {point}\n{}",
        env.log()
    );
    code
}

fn names_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn a_kill_between_the_pending_write_and_the_journal_removal_leaves_one_result_and_one_outbox_entry_per_sink(
) {
    let env = Env::new("crash-grid-queued");
    let opts = SerialOptions {
        acks: true,
        linger: true,
        ..SerialOptions::default()
    };
    let sim = SerialSim::start(vec![small(12, 11, 41)], opts).unwrap();
    // The Q-DAS import folder is not there: every DFQ stays queued in the
    // aqdef outbox, where it can be counted.
    let import = env.dir.join("qdas-import");
    let extra = format!(
        "{FAST}[filter]\ncutoffs_mm = [0.8]\n[aqdef]\npart_number = \"P-1\"\ndir = \"{}\"\n",
        import.display()
    );
    let cfg = env.config(&serial_instrument(&sim, true), &extra);
    let code = run_until_crash(&env, &cfg, "grid-queued");
    assert_ne!(code, Some(0), "the daemon did not crash\n{}", env.log());

    let mut d = env.spawn(&cfg, 99);
    let state = env.dir.join("state/cmm-t");
    env.wait_until(
        Duration::from_secs(60),
        "grid 1 never left the pending queue with its result",
        || {
            env.grid_dir(1).join("result.json").exists()
                && names_in(&state.join("pending")).is_empty()
        },
    );
    // Whatever would be done twice is done by now.
    std::thread::sleep(Duration::from_secs(1));
    env.stop(&mut d);
    sim.stop().unwrap();

    assert_eq!(
        names_in(&env.dir.join("results/cmm-t")),
        ["1"],
        "one result directory"
    );
    let queued = files_ending(&state.join("outbox/aqdef"), ".json");
    assert_eq!(
        queued.len(),
        1,
        "one outbox entry: {queued:?}\n{}",
        env.log()
    );
    assert!(
        files_ending(&state, ".journal").is_empty(),
        "no journal is left to close the grid again"
    );
    assert_eq!(
        env.log().matches("journal replayed").count(),
        0,
        "{}",
        env.log()
    );
}

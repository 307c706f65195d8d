//! Hostile input that reaches a parser or a log (issue 25): every reader
//! is bounded in depth and size, so an over-deep or oversized file is one
//! located sentence, never a stack overflow or gigabytes of memory, in
//! `process` and in the daemon; a file that made a reader fail goes to
//! `rejected/` once and the daemon keeps running across a restart;
//! external text in the log stays on its line. Real files and real
//! processes throughout; every wait has a deadline.

mod common;

use common::{bin, Env, FAST};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

const LIMIT: Duration = Duration::from_secs(60);

/// A directory of its own for a test that runs no daemon.
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("freeformd-hostile-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `freeformd ARGS`.
fn freeformd(args: &[&std::ffi::OsStr]) -> Output {
    Command::new(bin()).args(args).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The daemon's pinned QIF document (a valid one, with its lattice).
fn pinned_qif() -> String {
    let golden = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/daemon");
    std::fs::read_to_string(golden.join("result.qif"))
        .unwrap()
        .replace("<TIME>", "2026-12-17T22:00:00.000Z")
}

/// `qif` with `depth` nested elements just inside its root element (on
/// the root's line), as an attacker would hide them in an export.
fn nested_qif(qif: &str, depth: usize) -> String {
    let open = qif.find("<QIFDocument").unwrap();
    let root_end = open + qif[open..].find('>').unwrap() + 1;
    format!(
        "{}{}{}{}",
        &qif[..root_end],
        "<Attributes>".repeat(depth),
        "</Attributes>".repeat(depth),
        &qif[root_end..]
    )
}

fn line_of(text: &str, needle: &str) -> usize {
    text[..text.find(needle).unwrap()].matches('\n').count() + 1
}

#[test]
fn a_qif_of_a_hundred_thousand_nested_elements_is_refused_by_process_at_its_line() {
    let d = scratch("deep-process");
    let qif = nested_qif(&pinned_qif(), 100_000);
    let path = d.join("deep.qif");
    std::fs::write(&path, &qif).unwrap();
    let out = d.join("out");
    let o = freeformd(&[
        "process".as_ref(),
        path.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    let line = line_of(&qif, "<QIFDocument");
    assert_eq!(
        err.trim_end(),
        format!(
            "freeformd: {}: line {line}: the elements nest more than 256 deep; a QIF document nests a few dozen at most, so this is not one freeformd reads",
            path.display()
        )
    );
    assert!(!out.exists());
}

/// The daemon's configuration for a QIF folder `inbox`.
fn qif_folder(env: &Env, inbox: &Path) -> PathBuf {
    env.config(
        "transport = \"folder\"",
        &format!(
            "{FAST}\n[plots]\nenabled = false\n\n[folder]\npath = \"{}\"\nformat = \"qif\"\nsettle_ms = 200\nrescan_ms = 200\n",
            inbox.display()
        ),
    )
}

#[test]
fn a_deeply_nested_qif_in_the_folder_is_rejected_once_and_the_daemon_keeps_running_across_a_restart(
) {
    let env = Env::new("hostile-deep-folder");
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let cfg = qif_folder(&env, &inbox);
    // There before the first start, as after a crash it caused.
    std::fs::write(inbox.join("deep.qif"), nested_qif(&pinned_qif(), 100_000)).unwrap();
    let mut daemon = env.spawn(&cfg, 100);
    let reason = inbox.join("rejected").join("deep.qif.reason.txt");
    env.wait_until(LIMIT, "deep.qif not rejected", || reason.exists());
    let why = std::fs::read_to_string(&reason).unwrap();
    assert!(
        why.contains("the elements nest more than 256 deep"),
        "{why}"
    );
    // The daemon lives on and takes the next file.
    std::fs::write(env.dir.join("part.tmp"), pinned_qif()).unwrap();
    std::fs::rename(env.dir.join("part.tmp"), inbox.join("part.qif")).unwrap();
    let result = env.grid_dir(1).join("result.json");
    env.wait_until(LIMIT, "no result after the rejection", || result.exists());
    assert_eq!(daemon.try_wait().unwrap(), None, "{}", env.log());
    env.stop(&mut daemon);
    // A restart finds nothing to trip over, and rejects nothing twice.
    let mut again = env.spawn(&cfg, 100);
    env.wait_until(LIMIT, "second start not watching", || {
        env.log().matches("watching the folder").count() == 2
    });
    std::thread::sleep(Duration::from_millis(600));
    assert_eq!(again.try_wait().unwrap(), None, "{}", env.log());
    env.stop(&mut again);
    let rejected: Vec<_> = std::fs::read_dir(inbox.join("rejected")).unwrap().collect();
    assert_eq!(rejected.len(), 2, "deep.qif and its reason only");
    assert_eq!(
        env.log().matches("file rejected").count(),
        1,
        "{}",
        env.log()
    );
}

/// Most address space a refusal may take (256 MiB): a process that
/// buffered what it refuses (a gigabyte stream, the 2.4 GB a 48 MB TOML
/// costs the parser) runs out of memory under it instead. (A peak RSS from
/// `wait4` would count the test process's own, inherited at exec.)
const SMALL_BOUND: u64 = 256 << 20;

/// Runs `cmd` to its end under [`SMALL_BOUND`] of address space: its exit
/// code and its stderr.
fn run_bounded(cmd: &mut Command) -> (Option<i32>, String) {
    use std::os::unix::process::CommandExt;
    // SAFETY: the closure runs in the child between fork and exec, where
    // only async-signal-safe calls are allowed; setrlimit(2) is a plain
    // system call (it allocates nothing and takes no lock).
    unsafe {
        cmd.pre_exec(|| {
            let lim = libc::rlimit {
                rlim_cur: SMALL_BOUND as libc::rlim_t,
                rlim_max: SMALL_BOUND as libc::rlim_t,
            };
            match libc::setrlimit(libc::RLIMIT_AS, &lim) {
                0 => Ok(()),
                _ => Err(std::io::Error::last_os_error()),
            }
        });
    }
    let o = cmd.output().unwrap();
    (o.status.code(), stderr(&o))
}

fn check_config(path: &Path) -> (Option<i32>, String) {
    run_bounded(
        Command::new(bin())
            .args(["check-config", "--no-environment"])
            .arg(path),
    )
}

#[test]
fn a_48_mb_configuration_is_refused_from_its_size_within_a_small_bound_of_memory() {
    use std::io::Write;
    let d = scratch("big-config");
    let path = d.join("big.toml");
    let mut f = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    write!(f, "[filter]\ncutoffs_mm = [").unwrap();
    for _ in 0..6_000_000 {
        f.write_all(b"0.8,0.8,").unwrap();
    }
    writeln!(f, "0.8]").unwrap();
    drop(f);
    let bytes = std::fs::metadata(&path).unwrap().len();
    assert!(bytes > 48_000_000);
    let (code, err) = check_config(&path);
    assert_eq!(code, Some(2), "{err}");
    assert_eq!(
        err.trim_end(),
        format!(
            "freeformd: {}: the file is {bytes} bytes, more than the 1048576 bytes (1 MiB) a configuration file may have; it was not read",
            path.display()
        )
    );
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn an_endless_configuration_stream_is_refused_within_its_bound() {
    let (code, err) = check_config(Path::new("/dev/zero"));
    assert_eq!(code, Some(2), "{err}");
    assert_eq!(
        err.trim_end(),
        "freeformd: /dev/zero: the file goes on past 1048576 bytes (1 MiB), more than a configuration file may have"
    );
}

#[test]
fn over_deep_toml_is_a_located_sentence_not_a_stack_overflow() {
    let d = scratch("deep-toml");
    let deep = 100_000;
    let cases = [
        (
            "arrays",
            format!(
                "[filter]\ncutoffs_mm = {}{}\n",
                "[".repeat(deep),
                "]".repeat(deep)
            ),
        ),
        (
            "inline",
            format!(
                "[filter]\nx = {}{}\n",
                "{a = ".repeat(deep),
                "}".repeat(deep)
            ),
        ),
        (
            "dotted",
            format!("[filter]\n{} = 1\n", vec!["a"; deep].join(".")),
        ),
        ("header", format!("[{}]\n", vec!["a"; deep].join("."))),
    ];
    for (name, text) in cases {
        let path = d.join(format!("{name}.toml"));
        std::fs::write(&path, text).unwrap();
        let (code, err) = check_config(&path);
        assert_eq!(code, Some(2), "{name}: {err}");
        assert_eq!(err.lines().count(), 1, "{name}: {err}");
        let at = format!("freeformd: {}:", path.display());
        assert!(err.starts_with(&at), "{name}: {err}");
        let located = err[at.len()..].split(':').next().unwrap();
        assert!(located.parse::<usize>().is_ok(), "{name}: no line in {err}");
    }
}

/// `[[[...` of `depth`, closed.
fn deep_json(depth: usize) -> String {
    format!("{{\"a\": {}{}}}", "[".repeat(depth), "]".repeat(depth))
}

#[test]
fn over_deep_json_in_results_outboxes_and_status_is_a_located_sentence() {
    use freeformd::daemon::status::{snapshot, Snapshot};
    use freeformd::history::History;
    use freeformd::sinks::Outbox;
    let d = scratch("deep-json");
    let json = deep_json(100_000);
    // A result directory the history indexes.
    let results = d.join("results");
    std::fs::create_dir_all(results.join("7")).unwrap();
    std::fs::write(results.join("7").join("result.json"), &json).unwrap();
    let mut h = History::open(&d.join("history.sqlite")).unwrap();
    let caught = h.catch_up(&results).unwrap();
    assert_eq!(caught.added, 0);
    let [why] = &caught.unreadable[..] else {
        panic!("{caught:?}")
    };
    assert!(
        why.contains("not a result file: recursion limit exceeded at line 1 column"),
        "{why}"
    );
    // An outbox entry: set aside, not delivered, not a crash.
    let outbox = Outbox::open(&d.join("outbox")).unwrap();
    std::fs::write(d.join("outbox").join("0000000000001-7.json"), &json).unwrap();
    assert!(outbox.oldest().is_none());
    assert!(d.join("outbox").join("0000000000001-7.bad").exists());
    // The status file `freeformd status` reads.
    std::fs::write(d.join("status.json"), &json).unwrap();
    match snapshot(&d) {
        // serde_json skips an unknown field without recursing; a known
        // one over-deep is refused at its depth.
        Snapshot::Unreadable(why) => assert!(why.contains("at line 1 column"), "{why}"),
        _ => panic!("an over-deep status file was read"),
    }
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn a_second_history_corruption_keeps_the_first_corrupt_copy() {
    use freeformd::history::History;
    let d = scratch("history-corrupt");
    let db = d.join("history.sqlite");
    for damage in [
        "first damage, not a database",
        "second damage, not one either",
    ] {
        std::fs::write(&db, damage.repeat(200)).unwrap();
        drop(History::open(&db).unwrap());
    }
    let first = std::fs::read_to_string(d.join("history.sqlite.corrupt")).unwrap();
    let second = std::fs::read_to_string(d.join("history.sqlite.2.corrupt")).unwrap();
    assert!(first.starts_with("first damage"), "{first:.40}");
    assert!(second.starts_with("second damage"), "{second:.40}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn file_names_with_newlines_and_escapes_stay_on_their_log_line() {
    let env = Env::new("hostile-log-names");
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let cfg = env.config(
        "transport = \"folder\"",
        &format!(
            "{FAST}\n[plots]\nenabled = false\n[log]\nformat = \"journald\"\n\n[folder]\npath = \"{}\"\nsettle_ms = 200\nrescan_ms = 200\n",
            inbox.display()
        ),
    );
    let forged = "\n<3>freeformd: the instrument is on fire\x1b[2J";
    let garbage = format!("bad{forged}.csv");
    let good = format!("good{forged}.csv");
    let mut daemon = env.spawn(&cfg, 100);
    std::fs::write(inbox.join(&garbage), "no scan here\n").unwrap();
    std::fs::write(inbox.join(&good), common::small(20, 16, 1).to_csv()).unwrap();
    let reason = inbox.join("rejected").join(format!("{garbage}.reason.txt"));
    env.wait_until(LIMIT, "the garbage file was not rejected", || {
        reason.exists()
    });
    let result = env.grid_dir(1).join("result.json");
    env.wait_until(LIMIT, "the good file gave no result", || result.exists());
    env.stop(&mut daemon);
    let log = env.log();
    assert!(!log.contains('\x1b'), "a raw escape in the log");
    for line in log.lines() {
        assert!(
            !line.starts_with("<3>freeformd: the instrument"),
            "a forged line: {line:?}"
        );
    }
    let shown = "\\n<3>freeformd: the instrument is on fire\\x1b[2J.csv";
    for what in ["file rejected", "file taken", "archived"] {
        let line = log
            .lines()
            .find(|l| l.contains(what))
            .unwrap_or_else(|| panic!("no {what:?} line\n{log}"));
        assert!(line.contains(shown), "{what}: {line}");
    }
}

/// An I++ server written from the specification's dialogue, just enough
/// for the client's set-up: every command acknowledged (`&`) and done
/// (`%`), `IsHomed` yes, the position far above the part. At the first
/// `PtMeas` it reports an emergency stop `storm` times (a bouncing stop
/// button, a faulty safety circuit), then closes the link and takes no
/// other connection.
fn stop_storm_server(storm: usize) -> std::net::SocketAddr {
    use freeformd::protocol::ipp::{format_response, parse_command, ErrorReply, Reply, Tag};
    use std::io::{BufRead, BufReader, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    std::thread::spawn(move || {
        let (sock, _) = listener.accept().unwrap();
        drop(listener);
        let mut out = sock.try_clone().unwrap();
        for line in BufReader::new(sock).split(b'\n') {
            let Ok(line) = line else { return };
            let text = String::from_utf8_lossy(&line).trim_end().to_string();
            let Ok(cmd) = parse_command(&text) else {
                continue;
            };
            let mut reply = format_response(cmd.tag, &Reply::Ack);
            match cmd.name.as_str() {
                "IsHomed" => reply += &format_response(cmd.tag, &Reply::Data("IsHomed(1)".into())),
                "Get" => {
                    reply += &format_response(cmd.tag, &Reply::Data("X(0), Y(0), Z(1000)".into()))
                }
                "PtMeas" => {
                    let stop = ErrorReply::new(3, 500, "HealthCheck", "Emergency stop");
                    for _ in 0..storm {
                        reply += &format_response(Tag::Unsolicited, &Reply::Error(stop.clone()));
                    }
                    let _ = out.write_all(reply.as_bytes());
                    std::thread::sleep(Duration::from_millis(500));
                    return;
                }
                _ => {}
            }
            reply += &format_response(cmd.tag, &Reply::Done);
            if out.write_all(reply.as_bytes()).is_err() {
                return;
            }
        }
    });
    addr
}

#[test]
fn an_emergency_stop_storm_is_one_error_line_and_a_count() {
    let env = Env::new("hostile-estop-storm");
    let addr = stop_storm_server(1000);
    std::fs::write(
        env.dir.join("plan.csv"),
        cmm_sim::ipp::plan_csv(&freeformd::sim::Surface::Knee, 6, 5, 0.5),
    )
    .unwrap();
    let cfg = env.config(
        &format!("transport = \"ipp\"\naddress = \"{addr}\"\ntimeout_ms = 3000"),
        &format!("{FAST}\n[ipp]\nplan = \"plan.csv\"\n"),
    );
    let mut daemon = env.spawn(&cfg, 1);
    env.wait_until(LIMIT, "no count of the stop reports", || {
        env.log()
            .contains("emergency stop reports while the link was up")
    });
    env.stop(&mut daemon);
    let log = env.log();
    let stops = log.lines().filter(|l| l.contains("Emergency stop")).count();
    assert_eq!(stops, 1, "{log}");
    let count = log
        .lines()
        .find(|l| l.contains("emergency stop reports while the link was up"))
        .unwrap();
    assert!(count.contains("reports=1000"), "{count}");
}

#[test]
fn an_endless_fifo_of_comments_is_refused_by_process_in_a_small_bound_of_memory() {
    use std::io::Write;
    let d = scratch("fifo");
    let fifo = d.join("endless.csv");
    let made = Command::new("mkfifo").arg(&fifo).status().unwrap();
    assert!(made.success());
    let writer = {
        let fifo = fifo.clone();
        std::thread::spawn(move || {
            let block =
                "# a comment line, as a CMM export heads its columns with\n".repeat(1 << 14);
            let mut f = std::fs::OpenOptions::new().write(true).open(&fifo).unwrap();
            let mut sent = 0u64;
            // Until the reader gives up (EPIPE), or long past its bound.
            while sent < 3 << 30 && f.write_all(block.as_bytes()).is_ok() {
                sent += block.len() as u64;
            }
            // The block the reader gave up in counts too.
            sent + block.len() as u64
        })
    };
    let out = d.join("out");
    let (code, err) = run_bounded(
        Command::new(bin())
            .arg("process")
            .arg(&fifo)
            .arg("--out")
            .arg(&out),
    );
    let sent = writer.join().unwrap();
    assert_eq!(code, Some(1), "{err}");
    assert_eq!(
        err.trim_end(),
        format!(
            "freeformd: {}: the file goes on past 1073741824 bytes (1 GiB), the most a scan file may have",
            fifo.display()
        )
    );
    assert!(sent > 1 << 30 && sent < 3 << 30, "{sent} bytes sent");
    assert!(!out.exists());
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn a_file_the_last_run_died_reading_is_rejected_before_anything_is_read() {
    let env = Env::new("hostile-died-reading");
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let cfg = env.config(
        "transport = \"folder\"",
        &format!(
            "{FAST}\n[plots]\nenabled = false\n[folder]\npath = \"{}\"\nsettle_ms = 200\nrescan_ms = 200\n",
            inbox.display()
        ),
    );
    // The mark a run leaves when it is killed reading a file (here one that
    // reads fine: what the mark says is all that counts).
    let poison = inbox.join("poison.csv");
    std::fs::write(&poison, common::small(20, 16, 1).to_csv()).unwrap();
    let meta = std::fs::metadata(&poison).unwrap();
    let mtime = meta
        .modified()
        .unwrap()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap();
    let state = env.dir.join("state").join("cmm-t").join("folder");
    std::fs::create_dir_all(&state).unwrap();
    let mark = serde_json::json!({
        "file": "poison.csv",
        "signature": [meta.len(), {"secs_since_epoch": mtime.as_secs(), "nanos_since_epoch": mtime.subsec_nanos()}],
    });
    std::fs::write(state.join("reading"), mark.to_string()).unwrap();
    let mut daemon = env.spawn(&cfg, 100);
    let reason = inbox.join("rejected").join("poison.csv.reason.txt");
    env.wait_until(LIMIT, "poison.csv not rejected", || reason.exists());
    let why = std::fs::read_to_string(&reason).unwrap();
    assert!(
        why.contains("freeformd stopped while reading this file"),
        "{why}"
    );
    env.wait_until(LIMIT, "the mark stays", || !state.join("reading").exists());
    // The daemon reads on, and unmarks what it has read.
    std::fs::write(inbox.join("next.csv"), common::small(20, 16, 2).to_csv()).unwrap();
    let result = env.grid_dir(1).join("result.json");
    env.wait_until(LIMIT, "no result for the next file", || result.exists());
    env.stop(&mut daemon);
    assert!(!state.join("reading").exists());
    assert_eq!(env.result(1)["source_file"], "next.csv");
}

//! `transport = "folder"`: the daemon watching an export folder on the real
//! file system (inotify and rescans), files written as measuring programs
//! and copy tools write them. Every wait is on a file or a log line, with a
//! deadline.

mod common;
use common::{bin, small, Env, FAST};
use freeformd::scan::Scan;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

const LIMIT: Duration = Duration::from_secs(60);

/// The daemon's configuration for the folder `inbox` (fast fit, no plots).
fn folder_config(env: &Env, inbox: &Path, folder_extra: &str) -> PathBuf {
    env.config(
        "transport = \"folder\"",
        &format!(
            "{FAST}\n[plots]\nenabled = false\n\n[folder]\npath = \"{}\"\nsettle_ms = 500\nrescan_ms = 200\n{folder_extra}\n",
            inbox.display()
        ),
    )
}

/// `scan` as a European program writes it: a BOM, `;`, decimal commas,
/// a quoted upper-case header, CRLF, an extra column.
fn european_csv(scan: &Scan) -> String {
    let mut s = String::from("\u{feff}\"I\";\"J\";\"X\";\"Y\";\"Z\";\"Probe\"\r\n");
    for (i, j, p) in scan.iter_measured() {
        let c = |x: f64| format!("{x}").replace('.', ",");
        s.push_str(&format!(
            "{i};{j};{};{};{};T1\r\n",
            c(p[0]),
            c(p[1]),
            c(p[2])
        ));
    }
    s
}

/// Appends `text` to `path` in `chunks` pieces, `gap` apart (a program
/// writing its result as it measures, each piece its own open and close).
fn write_in_chunks(path: &Path, text: &str, chunks: usize, gap: Duration) {
    let bytes = text.as_bytes();
    let size = bytes.len().div_ceil(chunks);
    for (k, piece) in bytes.chunks(size).enumerate() {
        if k > 0 {
            std::thread::sleep(gap);
        }
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .unwrap();
        f.write_all(piece).unwrap();
    }
}

fn result_dirs(env: &Env) -> Vec<String> {
    names_in(&env.dir.join("results").join("cmm-t"))
}

fn names_in(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    names
}

fn wait_for_result(env: &Env, grid: u32) {
    let path = env.grid_dir(grid).join("result.json");
    env.wait_until(LIMIT, &format!("no result for grid {grid}"), || {
        path.exists()
    });
}

fn wait_for_log(env: &Env, needle: &str, count: usize) {
    env.wait_until(LIMIT, &format!("{count} x {needle:?} in the log"), || {
        env.log().matches(needle).count() >= count
    });
}

#[test]
fn chunked_renamed_duplicate_garbage_and_european_files_give_three_results_once() {
    let env = Env::new("folder-five");
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let cfg = folder_config(&env, &inbox, "");
    let (a, b, c) = (small(20, 16, 1), small(20, 16, 2), small(20, 16, 3));
    let mut daemon = env.spawn(&cfg, 100);
    wait_for_log(&env, "watching the folder", 1);

    // 1: written in five chunks over a second; settle_ms is 500.
    write_in_chunks(
        &inbox.join("a.csv"),
        &a.to_csv(),
        5,
        Duration::from_millis(250),
    );
    wait_for_result(&env, 1);
    // 2: written elsewhere on the same file system, renamed in.
    let staged = env.dir.join("b.csv.partial");
    std::fs::write(&staged, b.to_csv()).unwrap();
    std::fs::rename(&staged, inbox.join("b.csv")).unwrap();
    wait_for_result(&env, 2);
    // 3: a second copy of the first file under another name.
    std::fs::write(inbox.join("a-copy.csv"), a.to_csv()).unwrap();
    wait_for_log(&env, "duplicate of a file already processed", 1);
    // 4: not a scan.
    std::fs::write(inbox.join("garbage.csv"), "hello, world\nno scan here\n").unwrap();
    // 5: BOM, ';', decimal commas, CRLF.
    std::fs::write(inbox.join("EUROPE.CSV"), european_csv(&c)).unwrap();
    wait_for_result(&env, 3);
    let rejected = inbox.join("rejected");
    env.wait_until(LIMIT, "garbage.csv not rejected", || {
        rejected.join("garbage.csv.reason.txt").exists() && rejected.join("garbage.csv").exists()
    });
    env.stop(&mut daemon);

    assert_eq!(result_dirs(&env), ["1", "2", "3"], "{}", env.log());
    for (grid, scan, name) in [(1, &a, "a.csv"), (2, &b, "b.csv"), (3, &c, "EUROPE.CSV")] {
        env.assert_matches_process(grid, &cfg, scan);
        assert_eq!(env.result(grid)["source_file"], name);
    }
    assert_eq!(
        names_in(&inbox.join("archive")),
        [
            "1-a.csv",
            "1-duplicate-a-copy.csv",
            "2-b.csv",
            "3-EUROPE.CSV"
        ]
    );
    assert_eq!(
        names_in(&rejected),
        ["garbage.csv", "garbage.csv.reason.txt"]
    );
    let reason = std::fs::read_to_string(rejected.join("garbage.csv.reason.txt")).unwrap();
    assert!(
        reason.starts_with("garbage.csv was not read: the header has no column for i, j, x, y, z")
            && reason.contains("\"hello, world\""),
        "{reason}"
    );
    assert_eq!(names_in(&inbox), ["archive", "rejected"]);

    // After a restart: the same bytes re-saved under the first name, and
    // a copy of the renamed one, make no second result.
    std::fs::write(inbox.join("a.csv"), a.to_csv()).unwrap();
    std::fs::write(inbox.join("b (2).csv"), b.to_csv()).unwrap();
    let mut daemon = env.spawn(&cfg, 100);
    wait_for_log(&env, "duplicate of a file already processed", 3);
    env.wait_until(LIMIT, "the duplicates were not archived", || {
        names_in(&inbox) == ["archive", "rejected"]
    });
    env.stop(&mut daemon);
    assert_eq!(result_dirs(&env), ["1", "2", "3"], "{}", env.log());
    assert!(inbox.join("archive").join("1-duplicate-a.csv").exists());
    assert!(inbox.join("archive").join("2-duplicate-b (2).csv").exists());
}

#[test]
fn x_y_z_files_are_read_on_the_configured_lattice_and_order() {
    let env = Env::new("folder-lattice");
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let archive = env.dir.join("done");
    let cfg = folder_config(
        &env,
        &inbox,
        &format!(
            "lattice = [20, 16]\norder = \"serpentine\"\narchive = \"{}\"\n",
            archive.display()
        ),
    );
    let scan = small(20, 16, 4);
    let mut text = String::from("X;Y;Z\n");
    for k in 0..20 * 16 {
        let (i, j) = freeformd::protocol::cmml::ScanOrder::Serpentine.node(k, 16);
        let p = scan.get(i, j).unwrap();
        text.push_str(&format!("{};{};{}\n", p[0], p[1], p[2]));
    }
    let mut daemon = env.spawn(&cfg, 100);
    wait_for_log(&env, "watching the folder", 1);
    std::fs::write(env.dir.join("part.tmp"), &text).unwrap();
    std::fs::rename(env.dir.join("part.tmp"), inbox.join("part.csv")).unwrap();
    wait_for_result(&env, 1);
    env.stop(&mut daemon);
    env.assert_matches_process(1, &cfg, &scan);
    assert_eq!(names_in(&archive), ["1-part.csv"]);

    // `process` reads the same file with the same lattice and order.
    let out = env.dir.join("process-out");
    let o = Command::new(bin())
        .arg("process")
        .arg(archive.join("1-part.csv"))
        .args(["--lattice", "20,16", "--order", "serpentine", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        std::fs::read_to_string(out.join("points.csv")).unwrap(),
        std::fs::read_to_string(env.grid_dir(1).join("points.csv")).unwrap()
    );
}

#[test]
fn qif_documents_in_the_folder_are_read_as_process_reads_them() {
    let env = Env::new("folder-qif");
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let cfg = folder_config(&env, &inbox, "format = \"qif\"\n");
    // The daemon's pinned QIF (time stamps masked) holds the pinned scan and
    // says its own lattice, so no `lattice` key is needed.
    let golden = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/daemon");
    let qif = std::fs::read_to_string(golden.join("result.qif"))
        .unwrap()
        .replace("<TIME>", "2026-12-17T22:00:00.000Z");
    let scan = Scan::from_csv(&std::fs::read_to_string(golden.join("scan.csv")).unwrap()).unwrap();
    let mut daemon = env.spawn(&cfg, 100);
    wait_for_log(&env, "watching the folder", 1);
    // The default pattern for QIF is `*.qif`: a CSV beside it is left alone.
    std::fs::write(inbox.join("other.csv"), "i,j,x,y,z\n").unwrap();
    std::fs::write(env.dir.join("part.tmp"), &qif).unwrap();
    std::fs::rename(env.dir.join("part.tmp"), inbox.join("part.qif")).unwrap();
    wait_for_result(&env, 1);
    env.stop(&mut daemon);
    env.assert_matches_process(1, &cfg, &scan);
    assert_eq!(names_in(&inbox.join("archive")), ["1-part.qif"]);
    assert!(inbox.join("other.csv").exists());
    assert_eq!(result_dirs(&env).len(), 1);
}

/// `freeformd check-config` of `folder` (the body of `[folder]`).
fn check(env: &Env, instrument: &str, folder: &str) -> (i32, String) {
    let cfg = env.config(instrument, folder);
    let o = Command::new(bin())
        .args(["check-config", "--no-environment"])
        .arg(&cfg)
        .output()
        .unwrap();
    (
        o.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn folder_settings_that_cannot_work_are_refused_at_their_line_and_key() {
    let env = Env::new("folder-config");
    let folder = "transport = \"folder\"";
    let cases = [
        (
            "[folder]\npath = \"in\"\nformat = \"xml\"\n",
            "key folder.format",
            "format \"xml\" is not one this build of freeformd reads",
        ),
        ("", "key instrument.transport", "needs a [folder] table"),
        (
            "[folder]\npath = \"in\"\narchive = \"in/\"\n",
            "key folder.archive",
            "is the watched folder itself",
        ),
        (
            "[folder]\npath = \"in\"\nsettle_ms = 10\n",
            "key folder.settle_ms",
            "it must be a whole number from 100 to",
        ),
        (
            "[folder]\npath = \"in\"\npattern = \"[a\"\n",
            "key folder.pattern",
            "not a file-name pattern",
        ),
        (
            "[folder]\npath = \"in\"\nseparator = \",\"\ndecimal = \",\"\n",
            "key folder.separator",
            "both the separator and the decimal mark",
        ),
        (
            "[folder]\npath = \"in\"\nlattice = [1, 5]\n",
            "key folder.lattice",
            "at least 2 nodes",
        ),
    ];
    for (table, at, needle) in cases {
        let (code, stderr) = check(&env, folder, table);
        assert_eq!(code, 2, "{table}: {stderr}");
        assert!(
            stderr.contains("cmm.toml:") && stderr.contains(at) && stderr.contains(needle),
            "{table}: {stderr}"
        );
    }
    let (code, stderr) = check(&env, folder, "[folder]\npath = \"in\"\n");
    assert_eq!(code, 0, "{stderr}");
}

#[test]
fn a_file_claimed_but_not_archived_by_a_crash_is_queued_again_into_the_same_result() {
    let env = Env::new("folder-crash");
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let cfg = folder_config(&env, &inbox, "");
    let scan = small(20, 16, 5);
    let mut daemon = env.spawn(&cfg, 100);
    wait_for_log(&env, "watching the folder", 1);
    std::fs::write(env.dir.join("a.tmp"), scan.to_csv()).unwrap();
    std::fs::rename(env.dir.join("a.tmp"), inbox.join("a.csv")).unwrap();
    wait_for_result(&env, 1);
    let archived = inbox.join("archive").join("1-a.csv");
    env.wait_until(LIMIT, "a.csv not archived", || archived.exists());
    env.stop(&mut daemon);
    let first = env.result(1);

    // What a crash after the grid was queued and before the file was
    // archived leaves: the claim not marked archived, the file in place.
    let seen = env
        .dir
        .join("state")
        .join("cmm-t")
        .join("folder")
        .join("seen");
    let claims = names_in(&seen);
    assert_eq!(claims.len(), 1, "{claims:?}");
    let claim_path = seen.join(&claims[0]);
    let claim = std::fs::read_to_string(&claim_path).unwrap();
    assert!(claim.contains("\"archived\": true"), "{claim}");
    std::fs::write(
        &claim_path,
        claim.replace("\"archived\": true", "\"archived\": false"),
    )
    .unwrap();
    std::fs::rename(&archived, inbox.join("a.csv")).unwrap();

    let mut daemon = env.spawn(&cfg, 100);
    wait_for_log(&env, "queued again", 1);
    env.wait_until(LIMIT, "a.csv not archived again", || archived.exists());
    wait_for_log(&env, "result written", 2);
    env.stop(&mut daemon);
    assert_eq!(result_dirs(&env), ["1"], "{}", env.log());
    assert_eq!(names_in(&inbox.join("archive")), ["1-a.csv"]);
    let again = env.result(1);
    for key in [
        "grid_id",
        "started",
        "ended",
        "source_file",
        "fit",
        "filters",
    ] {
        assert_eq!(again[key], first[key], "{key}");
    }
    env.assert_matches_process(1, &cfg, &scan);
}

#[test]
fn a_file_larger_than_max_points_is_rejected_with_the_bound() {
    let env = Env::new("folder-max-points");
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let cfg = env.config(
        "transport = \"folder\"",
        &format!(
            "[scan]\nmax_points = 100\n\n[folder]\npath = \"{}\"\nsettle_ms = 100\nrescan_ms = 100\n",
            inbox.display()
        ),
    );
    let mut daemon = env.spawn(&cfg, 100);
    wait_for_log(&env, "watching the folder", 1);
    std::fs::write(inbox.join("big.csv"), small(20, 16, 6).to_csv()).unwrap();
    let reason = inbox.join("rejected").join("big.csv.reason.txt");
    env.wait_until(LIMIT, "big.csv not rejected", || reason.exists());
    env.stop(&mut daemon);
    let text = std::fs::read_to_string(&reason).unwrap();
    assert_eq!(
        text,
        "big.csv was not read: the lattice 20 x 16 has 320 nodes, more than [scan] max_points = 100\n"
    );
    assert!(result_dirs(&env).is_empty(), "{}", env.log());
}

/// Every file below `dir` (recursively), as text where it is text.
fn every_text_below(dir: &Path) -> String {
    let mut out = String::new();
    let Ok(rd) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in rd.flatten() {
        let p = e.path();
        let Ok(t) = e.file_type() else { continue };
        if t.is_dir() {
            out.push_str(&every_text_below(&p));
        } else if t.is_file() {
            out.push_str(&String::from_utf8_lossy(
                &std::fs::read(&p).unwrap_or_default(),
            ));
        }
    }
    out
}

#[test]
fn a_link_to_a_file_outside_the_folder_leaves_no_trace_of_its_content_anywhere() {
    let env = Env::new("folder-link-secret");
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let secret = env.dir.join("token");
    let words = "TOPSECRET-3f9a1c token for the HTTP API";
    std::fs::write(&secret, format!("{words}\nsecond line\n")).unwrap();
    let outside = env.dir.join("outside.csv");
    std::fs::write(&outside, small(20, 16, 7).to_csv()).unwrap();
    let cfg = folder_config(&env, &inbox, "");
    let mut daemon = env.spawn(&cfg, 100);
    wait_for_log(&env, "watching the folder", 1);
    std::os::unix::fs::symlink(&secret, inbox.join("secret.csv")).unwrap();
    std::os::unix::fs::symlink(&outside, inbox.join("grid.csv")).unwrap();
    // A file written afterwards is read: the links were dealt with first.
    std::fs::write(inbox.join("real.csv"), small(20, 16, 8).to_csv()).unwrap();
    wait_for_result(&env, 1);
    let rejected = inbox.join("rejected");
    env.wait_until(LIMIT, "the links not set aside", || {
        names_in(&rejected).len() == 4
    });
    env.stop(&mut daemon);
    assert_eq!(
        names_in(&rejected),
        [
            "grid.csv",
            "grid.csv.reason.txt",
            "secret.csv",
            "secret.csv.reason.txt"
        ]
    );
    for name in ["grid.csv", "secret.csv"] {
        let kept = std::fs::symlink_metadata(rejected.join(name)).unwrap();
        assert!(kept.file_type().is_symlink(), "{name} is the link itself");
        let why = std::fs::read_to_string(rejected.join(format!("{name}.reason.txt"))).unwrap();
        assert!(why.contains("symbolic link"), "{why}");
    }
    assert_eq!(result_dirs(&env), ["1"], "{}", env.log());
    let result = env.result(1);
    assert_eq!(result["source_file"], "real.csv");
    let traces = format!(
        "{}{}{}",
        env.log(),
        every_text_below(&env.dir.join("results")),
        every_text_below(&env.dir.join("state"))
    ) + &every_text_below(&rejected);
    assert!(!traces.contains("TOPSECRET"), "the secret leaked");
    assert!(!traces.contains("second line"), "the secret leaked");
}

#[test]
fn a_hard_link_to_another_file_is_set_aside_unread() {
    let env = Env::new("folder-hard-link");
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let secret = env.dir.join("token.csv");
    std::fs::write(&secret, "TOPSECRET-77 token\n").unwrap();
    let cfg = folder_config(&env, &inbox, "");
    let mut daemon = env.spawn(&cfg, 100);
    wait_for_log(&env, "watching the folder", 1);
    std::fs::hard_link(&secret, inbox.join("t.csv")).unwrap();
    let reason = inbox.join("rejected").join("t.csv.reason.txt");
    env.wait_until(LIMIT, "t.csv not set aside", || reason.exists());
    env.stop(&mut daemon);
    let why = std::fs::read_to_string(&reason).unwrap();
    assert!(why.contains("other names"), "{why}");
    assert!(!format!("{why}{}", env.log()).contains("TOPSECRET"));
}

#[test]
fn rejected_files_and_their_reasons_are_not_world_readable() {
    use std::os::unix::fs::PermissionsExt;
    let env = Env::new("folder-reject-mode");
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let cfg = folder_config(&env, &inbox, "");
    let mut daemon = env.spawn(&cfg, 100);
    wait_for_log(&env, "watching the folder", 1);
    let garbage = inbox.join("garbage.csv");
    std::fs::write(&garbage, "hello, world\nno scan here\n").unwrap();
    std::fs::set_permissions(&garbage, std::fs::Permissions::from_mode(0o666)).unwrap();
    let rejected = inbox.join("rejected");
    let reason = rejected.join("garbage.csv.reason.txt");
    env.wait_until(LIMIT, "garbage.csv not rejected", || reason.exists());
    env.stop(&mut daemon);
    for name in ["garbage.csv", "garbage.csv.reason.txt"] {
        let mode = std::fs::metadata(rejected.join(name))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o777, 0o640, "{name}: {mode:o}");
    }
}

#[test]
fn a_writer_that_pauses_longer_than_settle_ms_holding_the_file_open_gives_the_whole_lattice() {
    let env = Env::new("folder-pause");
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let cfg = folder_config(&env, &inbox, "");
    let scan = small(20, 16, 9);
    let text = scan.to_csv();
    let mut daemon = env.spawn(&cfg, 100);
    wait_for_log(&env, "watching the folder", 1);
    // Half the rows ending on a complete row, then 1.5 s (settle_ms is
    // 500) with the file open, then the rest, then the close.
    let lines: Vec<&str> = text.lines().collect();
    let half = 1 + (lines.len() - 1) / 2;
    let mut f = std::fs::File::create(inbox.join("slow.csv")).unwrap();
    f.write_all((lines[..half].join("\n") + "\n").as_bytes())
        .unwrap();
    f.flush().unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    f.write_all((lines[half..].join("\n") + "\n").as_bytes())
        .unwrap();
    drop(f);
    wait_for_result(&env, 1);
    std::thread::sleep(Duration::from_millis(800));
    env.stop(&mut daemon);
    assert_eq!(result_dirs(&env), ["1"], "{}", env.log());
    let result = env.result(1);
    assert_eq!(
        result["points"].as_u64(),
        Some(scan.iter_measured().count() as u64),
        "{result}"
    );
    assert!(names_in(&inbox.join("rejected")).is_empty());
}

#[test]
fn a_file_created_empty_and_filled_later_is_read_once_filled() {
    let env = Env::new("folder-empty-first");
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let cfg = folder_config(&env, &inbox, "");
    let scan = small(20, 16, 10);
    let mut daemon = env.spawn(&cfg, 100);
    wait_for_log(&env, "watching the folder", 1);
    std::fs::write(inbox.join("later.csv"), "").unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    std::fs::write(inbox.join("later.csv"), scan.to_csv()).unwrap();
    wait_for_result(&env, 1);
    env.stop(&mut daemon);
    assert!(
        names_in(&inbox.join("rejected")).is_empty(),
        "{}",
        env.log()
    );
    assert_eq!(names_in(&inbox.join("archive")), ["1-later.csv"]);
    env.assert_matches_process(1, &cfg, &scan);
}

#[test]
fn a_file_left_in_place_because_the_disk_was_full_is_taken_when_space_returns() {
    let env = Env::new("folder-full");
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let Some(fs) = common::Tmpfs::mount(&env.dir.join("rejected"), "64k") else {
        eprintln!("skipped: mounting a tmpfs needs root");
        return;
    };
    let cfg = folder_config(&env, &inbox, &format!("rejected = \"{}\"", fs.0.display()));
    let filler = fs.fill();
    let mut daemon = env.spawn(&cfg, 100);
    wait_for_log(&env, "watching the folder", 1);
    std::fs::write(
        inbox.join("garbage.csv"),
        "hello, world\nno scan here\n".repeat(50),
    )
    .unwrap();
    wait_for_log(&env, "cannot take the file yet", 1);
    assert!(inbox.join("garbage.csv").exists());
    std::fs::remove_file(&filler).unwrap();
    let reason = fs.0.join("garbage.csv.reason.txt");
    env.wait_until(
        LIMIT,
        "garbage.csv not rejected once space returned",
        || reason.exists() && !inbox.join("garbage.csv").exists(),
    );
    env.stop(&mut daemon);
}

#[test]
fn a_file_changed_after_its_claim_is_read_again_as_a_new_version_not_archived() {
    let env = Env::new("folder-changed");
    if !common::is_root() {
        eprintln!("skipped: holding the pending queue with chattr +i needs root");
        return;
    }
    let inbox = env.dir.join("inbox");
    std::fs::create_dir_all(&inbox).unwrap();
    let cfg = folder_config(&env, &inbox, "");
    let (first, second) = (small(20, 16, 11), small(20, 16, 12));
    let mut daemon = env.spawn(&cfg, 100);
    wait_for_log(&env, "watching the folder", 1);
    // The pending queue refuses entries: the claimed grid cannot become
    // durable, so the file waits between its claim and its archive.
    let pending = env.dir.join("state/cmm-t/pending");
    std::fs::create_dir_all(&pending).unwrap();
    let held = Command::new("chattr")
        .arg("+i")
        .arg(&pending)
        .status()
        .is_ok_and(|s| s.success());
    if !held {
        env.stop(&mut daemon);
        eprintln!("skipped: chattr +i does not work here");
        return;
    }
    std::fs::write(inbox.join("a.csv"), first.to_csv()).unwrap();
    wait_for_log(&env, "file taken", 1);
    std::fs::write(inbox.join("a.csv"), second.to_csv()).unwrap();
    let _ = Command::new("chattr").arg("-i").arg(&pending).status();
    wait_for_result(&env, 2);
    env.stop(&mut daemon);
    assert_eq!(result_dirs(&env), ["1", "2"], "{}", env.log());
    assert_eq!(names_in(&inbox.join("archive")), ["2-a.csv"]);
    assert!(env.log().contains("changed after it was claimed"));
    env.assert_matches_process(1, &cfg, &first);
    env.assert_matches_process(2, &cfg, &second);
}

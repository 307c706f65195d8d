//! House rules read off the source tree, as rust-analyzer's tidy tests do:
//! a file a reader can hold at once, a product library that carries no
//! simulator servers, and one build for `cargo run` and `cargo test`.
//! Each failure names the file and what to do.

use std::path::{Path, PathBuf};
use std::process::Command;

/// "About 800 lines" of code before a file's test module (ARCHITECTURE.md,
/// invariants): past this a file does more than one job and is split by
/// job, as `pipeline/` and `cad/step/geometry/` were.
const MAX_CODE_LINES: usize = 850;

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

fn src_files(under: &str) -> Vec<PathBuf> {
    let mut files = Vec::new();
    rust_files(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join(under),
        &mut files,
    );
    files.sort();
    files
}

/// The lines before the first `#[cfg(test)]` at the start of a line: the
/// file's code without its unit tests.
fn code_lines(text: &str) -> usize {
    text.lines()
        .take_while(|l| !l.starts_with("#[cfg(test)]"))
        .count()
}

#[test]
fn no_file_under_src_holds_more_than_about_800_lines_of_code() {
    let long: Vec<String> = src_files("src")
        .iter()
        .filter_map(|p| {
            let n = code_lines(&std::fs::read_to_string(p).ok()?);
            (n > MAX_CODE_LINES).then(|| format!("{}: {n} lines", p.display()))
        })
        .collect();
    assert!(
        long.is_empty(),
        "files over {MAX_CODE_LINES} lines of code before their tests (split them by job): {long:#?}"
    );
}

#[test]
fn a_file_is_measured_up_to_its_test_module() {
    let text = "a\nb\n#[cfg(test)]\nmod tests {\n}\n";
    assert_eq!(code_lines(text), 2);
    assert_eq!(code_lines("a\n    #[cfg(test)]\nb\n"), 3);
}

/// The simulators the daemon does not run live in `simulators/cmm-sim`:
/// the library's `sim/` is the built-in fault-free CMML/1 device and the
/// generated parts, nothing that listens on a socket or speaks Modbus.
#[test]
fn the_library_sim_module_runs_no_tcp_or_modbus_server() {
    let servers = [
        "TcpListener",
        "tokio_modbus",
        "protocol::modbus",
        "protocol::ipp",
    ];
    let found: Vec<String> = src_files("src/sim")
        .iter()
        .flat_map(|p| {
            let text = std::fs::read_to_string(p).unwrap_or_default();
            servers
                .iter()
                .filter(|s| text.contains(*s))
                .map(|s| format!("{} uses {s}", p.display()))
                .collect::<Vec<_>>()
        })
        .collect();
    assert!(
        found.is_empty(),
        "servers belong in simulators/cmm-sim: {found:#?}"
    );
    assert!(
        !src_files("src/sim").is_empty(),
        "src/sim is where the built-in device lives"
    );
}

/// Every crate of the build as `cargo tree` prints it with `args`: `name
/// version [features]`, sorted, once each.
fn crates_with_features(args: &[&str]) -> Vec<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".to_string());
    let o = Command::new(cargo)
        .args(["tree", "--offline", "--locked", "--prefix", "none"])
        .args(["--format", "{p} [{f}]"])
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo tree runs");
    assert!(
        o.status.success(),
        "cargo tree {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let mut lines: Vec<String> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| l.trim_end_matches(" (*)").to_string())
        .filter(|l| !l.is_empty())
        .collect();
    lines.sort();
    lines.dedup();
    lines
}

/// The README's `cargo run` and `cargo test --workspace` share one build
/// (docs/install.md, "The first build"): one profile (Cargo.toml), and
/// every crate `cargo run` builds has the features the tests'
/// dev-dependencies unify into it. A crate with other features would be
/// built twice, with everything above it.
#[test]
fn cargo_run_builds_every_crate_with_the_features_cargo_test_builds_it_with() {
    let run = crates_with_features(&["-p", "freeformd", "-e", "no-dev"]);
    let test = crates_with_features(&["--workspace"]);
    let differ: Vec<String> = run
        .iter()
        .filter(|l| !test.contains(l))
        .map(|l| {
            let name = l.split(" [").next().unwrap_or(l);
            let in_test = test.iter().find(|t| t.starts_with(&format!("{name} [")));
            format!("cargo run: {l}\ncargo test: {}", in_test.map_or("-", |t| t))
        })
        .collect();
    assert!(
        differ.is_empty(),
        "these crates are built twice, once for `cargo run` and again for `cargo test`: \
         turn the test build's features on in Cargo.toml's [dependencies] (\"One build\"):\n{}",
        differ.join("\n")
    );
    assert!(
        run.len() > 100,
        "{} crates in the daemon's build",
        run.len()
    );
}

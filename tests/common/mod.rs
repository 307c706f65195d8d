//! Helpers shared by the integration tests that run `freeformd run`.
// Each test crate uses its own subset.
#![allow(dead_code)]

use cmm_sim::serial::SerialSim;
use freeformd::pipeline::{FilterSettings, ProcessSettings};
use freeformd::scan::Scan;
use freeformd::sim::{generate, ScanSpec, Surface};
use freeformd::surface::{ControlPoints, FitSettings};
pub mod browser;
pub mod http;
pub mod ipp;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_freeformd")
}

pub struct Env {
    pub dir: PathBuf,
}

impl Env {
    pub fn new(name: &str) -> Env {
        let dir =
            std::env::temp_dir().join(format!("freeformd-daemon-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Env { dir }
    }

    /// Writes the config: `instrument` is the body of the [instrument] table.
    pub fn config(&self, instrument: &str, extra: &str) -> PathBuf {
        let p = self.dir.join("cmm.toml");
        let text = format!(
            "[instrument]\nname = \"cmm-t\"\n{instrument}\n\n[output]\ndir = \"{}\"\n\n[state]\ndir = \"{}\"\n\n{extra}\n",
            self.dir.join("results").display(),
            self.dir.join("state").display()
        );
        std::fs::write(&p, text).unwrap();
        p
    }

    pub fn spawn(&self, cfg: &Path, scans: usize) -> Child {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.dir.join("daemon.log"))
            .unwrap();
        Command::new(bin())
            .args([
                "run",
                "--config",
                cfg.to_str().unwrap(),
                "--scans",
                &scans.to_string(),
            ])
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .unwrap()
    }

    /// Polls `cond` until it holds; after `limit` fails saying `what`, with
    /// the daemon's log.
    pub fn wait_until(&self, limit: Duration, what: &str, mut cond: impl FnMut() -> bool) {
        let t0 = Instant::now();
        while !cond() {
            assert!(t0.elapsed() < limit, "{what}\n{}", self.log());
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Runs the daemon for `scans` results; it must exit 0 within `limit`
    /// (the log on failure).
    pub fn run(&self, cfg: &Path, scans: usize, limit: Duration) {
        let mut d = self.spawn(cfg, scans);
        self.exits_cleanly(&mut d, limit);
    }

    /// The daemon must exit 0 within `limit` (the log on failure; killed
    /// if it is still running).
    pub fn exits_cleanly(&self, daemon: &mut Child, limit: Duration) {
        assert_eq!(wait(daemon, limit), Some(0), "{}", self.log());
    }

    /// SIGTERM, then the daemon must exit 0 within 20 s (the log on failure).
    pub fn stop(&self, daemon: &mut Child) {
        terminate(daemon.id()).unwrap();
        self.exits_cleanly(daemon, Duration::from_secs(20));
    }

    /// One scan from the device `instrument` (the body of [instrument])
    /// with the fast fit: the daemon must exit 0 within 60 s, and grid 1
    /// be what the device measured and equal `freeformd process` of it.
    /// Returns the configuration and result.json.
    pub fn one_scan(&self, instrument: &str, scan: &Scan) -> (PathBuf, serde_json::Value) {
        let cfg = self.config(instrument, FAST);
        self.run(&cfg, 1, Duration::from_secs(60));
        self.assert_matches_process(1, &cfg, scan);
        let result = self.result(1);
        (cfg, result)
    }

    /// `freeformd replay` of grid `grid` next to the running daemon: it must
    /// succeed and say it left the delivery to that daemon.
    pub fn replay_through_the_daemon(&self, cfg: &Path, grid: u32) {
        let o = Command::new(bin())
            .args(["replay", "--config", cfg.to_str().unwrap()])
            .arg(self.grid_dir(grid))
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(String::from_utf8_lossy(&o.stdout).contains("running daemon"));
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(self.dir.join("daemon.log")).unwrap_or_default()
    }

    pub fn grid_dir(&self, grid: u32) -> PathBuf {
        self.dir
            .join("results")
            .join("cmm-t")
            .join(grid.to_string())
    }

    /// result.json of `grid`; every QIF document beside it must validate
    /// against the official schema.
    pub fn result(&self, grid: u32) -> serde_json::Value {
        let dir = self.grid_dir(grid);
        let text = std::fs::read_to_string(dir.join("result.json"))
            .unwrap_or_else(|e| panic!("no result for grid {grid}: {e}\n{}", self.log()));
        for qif in files_ending(&dir, ".qif") {
            validate_qif(&qif);
        }
        let v = serde_json::from_str(&text).unwrap();
        assert_schema("result-file", &v);
        v
    }

    /// failure.json of `grid`, valid against its schema.
    pub fn failure(&self, grid: u32) -> serde_json::Value {
        let text = std::fs::read_to_string(self.grid_dir(grid).join("failure.json"))
            .unwrap_or_else(|e| panic!("no failure record for grid {grid}: {e}\n{}", self.log()));
        let v = serde_json::from_str(&text).unwrap();
        assert_schema("failure-file", &v);
        v
    }

    /// The daemon's stored scan must be `expected` exactly, and its result
    /// must equal `freeformd process` of that scan to the last digit.
    pub fn assert_matches_process(&self, grid: u32, cfg: &Path, expected: &Scan) {
        let dir = self.grid_dir(grid);
        let stored =
            Scan::from_csv(&std::fs::read_to_string(dir.join("scan.csv")).unwrap()).unwrap();
        let failure = std::fs::read_to_string(dir.join("failure.json")).unwrap_or_default();
        assert!(
            &stored == expected,
            "grid {grid}: stored scan ({} of {} points) differs from what the device measured ({}); {failure}\n{}",
            stored.measured(),
            stored.nodes.len(),
            expected.measured(),
            self.log()
        );
        let out = self.dir.join(format!("reprocess-{grid}"));
        let o = Command::new(bin())
            .args([
                "process",
                dir.join("scan.csv").to_str().unwrap(),
                "--config",
                cfg.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert_eq!(
            std::fs::read_to_string(dir.join("points.csv")).unwrap(),
            std::fs::read_to_string(out.join("points.csv")).unwrap(),
            "grid {grid}: points.csv differs from freeformd process"
        );
        let a = self.result(grid);
        let b: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("result.json")).unwrap())
                .unwrap();
        assert_eq!(a["fit"], b["fit"]);
        assert_eq!(a["filters"], b["filters"]);
    }
}

impl Drop for Env {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// The JSON Schema `schemas/<name>.schema.json`.
/// `freeformd process` of `rows` with the configuration `config`, in a fresh
/// temporary directory named after `name`: it must succeed, and its
/// result.json must match its schema. Returns the directory (holding
/// `scan.csv`, `c.toml` and the output `out/`) and result.json.
pub fn process_in(name: &str, rows: &str, config: &str) -> (PathBuf, serde_json::Value) {
    let dir = std::env::temp_dir().join(format!("freeformd-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("scan.csv"), rows).unwrap();
    std::fs::write(dir.join("c.toml"), config).unwrap();
    let out = dir.join("out");
    let o = Command::new(bin())
        .arg("process")
        .arg(dir.join("scan.csv"))
        .arg("--out")
        .arg(&out)
        .arg("--config")
        .arg(dir.join("c.toml"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r =
        serde_json::from_str(&std::fs::read_to_string(out.join("result.json")).unwrap()).unwrap();
    assert_schema("result-file", &r);
    (dir, r)
}

pub fn schema(name: &str) -> serde_json::Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("schemas")
        .join(format!("{name}.schema.json"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// What is wrong with `doc` by the schema `name` (draft 2020-12): one
/// line per error, empty when it is valid.
pub fn schema_errors(name: &str, doc: &serde_json::Value) -> Vec<String> {
    let s = schema(name);
    assert!(
        jsonschema::meta::is_valid(&s),
        "schemas/{name}.schema.json is not a valid JSON Schema"
    );
    let validator = jsonschema::options()
        .with_draft(jsonschema::Draft::Draft202012)
        .build(&s)
        .unwrap_or_else(|e| panic!("schemas/{name}.schema.json: {e}"));
    validator
        .iter_errors(doc)
        .map(|e| format!("{}: {e}", e.instance_path()))
        .collect()
}

/// `doc` must be valid by the schema `name` and name it in its `schema`
/// field.
pub fn assert_schema(name: &str, doc: &serde_json::Value) {
    let errors = schema_errors(name, doc);
    assert!(
        errors.is_empty(),
        "not a valid {name} document by schemas/{name}.schema.json:\n{}\n{doc}",
        errors.join("\n")
    );
}

/// A result or failure summary (MQTT result payload, outbox entry).
pub fn assert_summary(doc: &serde_json::Value) {
    assert_schema("summary", doc);
}

/// The files in `dir` whose names end with `suffix`, sorted.
pub fn files_ending(dir: &Path, suffix: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .map(|e| e.path())
                .filter(|p| p.to_string_lossy().ends_with(suffix))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// The official QIF 3.0 schema: `shared/qif3/` beside the repository (or
/// beside the directory of its worktrees, `wt/<name>`), or the directory
/// `$FREEFORMD_QIF3_DIR`.
pub fn qif_schema() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let at = |up: &str| root.join(up).join("shared/qif3");
    let qif3 = std::env::var_os("FREEFORMD_QIF3_DIR")
        .map(PathBuf::from)
        .into_iter()
        .chain([at(".."), at("../..")])
        .find(|p| p.exists())
        .unwrap_or_else(|| at(".."));
    let xsd = qif3.join("QIFApplications/QIFDocument.xsd");
    assert!(
        xsd.exists(),
        "{}: the QIF 3.0 XSDs are not there (shared/qif3/ must sit beside the repository)",
        xsd.display()
    );
    xsd
}

/// `xmllint --schema` of the QIF document at `path`: the validator's
/// messages, or `Ok` when it validates.
pub fn xmllint_qif(path: &Path) -> Result<(), String> {
    let o = Command::new("xmllint")
        .args(["--noout", "--nonet", "--schema"])
        .arg(qif_schema())
        .arg(path)
        .output()
        .unwrap_or_else(|e| {
            panic!(
                "cannot run xmllint ({e}): install it (Debian package libxml2-utils; .ci/run does)"
            )
        });
    if o.status.success() {
        Ok(())
    } else {
        let err = String::from_utf8_lossy(&o.stderr);
        let lines: Vec<&str> = err.lines().take(20).collect();
        Err(lines.join("\n"))
    }
}

/// The QIF document at `path` must validate against the official XSDs.
pub fn validate_qif(path: &Path) {
    if let Err(e) = xmllint_qif(path) {
        panic!(
            "{} does not validate against the QIF 3.0 XSDs:\n{e}",
            path.display()
        );
    }
}

pub fn wait(child: &mut Child, limit: Duration) -> Option<i32> {
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        if let Ok(Some(st)) = child.try_wait() {
            return st.code();
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
    None
}

/// A loopback TCP port that was free a moment ago.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// SIGTERM through kill(1) (no libc in the tests).
pub fn terminate(pid: u32) -> std::io::Result<()> {
    let st = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status()?;
    if st.success() {
        Ok(())
    } else {
        Err(std::io::Error::other(format!("kill -TERM {pid} failed")))
    }
}

pub fn part(surface: Surface, seed: u64) -> Scan {
    let mut spec = ScanSpec::for_surface(surface);
    spec.seed = seed;
    generate(&spec).scan
}

pub fn small(nu: usize, nv: usize, seed: u64) -> Scan {
    let mut spec = ScanSpec::for_surface(Surface::Knee);
    spec.nu = nu;
    spec.nv = nv;
    spec.seed = seed;
    generate(&spec).scan
}

pub const FAST: &str = "[fit]\ncontrol_points = [8, 8]\n";

pub fn serial_instrument(sim: &SerialSim, acks: bool) -> String {
    format!(
        "transport = \"serial\"\npath = \"{}\"\nack = \"{}\"",
        sim.path().display(),
        if acks { "cumulative" } else { "none" }
    )
}

/// Whether the tests run as root (a tmpfs, chattr +i).
pub fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
}

/// A small tmpfs (storage faults, retention), unmounted on drop.
pub struct Tmpfs(pub PathBuf);

impl Tmpfs {
    /// Mounts one of `size` (as mount -o size=, "1m") on `dir`; `None`
    /// when not root or mount fails (the caller says "skipped").
    pub fn mount(dir: &Path, size: &str) -> Option<Tmpfs> {
        std::fs::create_dir_all(dir).unwrap();
        let ok = is_root()
            && Command::new("mount")
                .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
                .arg(dir)
                .status()
                .is_ok_and(|s| s.success());
        ok.then(|| Tmpfs(dir.to_path_buf()))
    }

    /// Fills the file system; returns the filler.
    pub fn fill(&self) -> PathBuf {
        use std::io::Write;
        let p = self.0.join("filler");
        let mut f = std::fs::File::create(&p).unwrap();
        let chunk = vec![0u8; 4096];
        while f.write_all(&chunk).is_ok() {}
        let _ = f.sync_all();
        p
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

/// Settings whose reference surface is a plane (degree 1, 2 × 2 control
/// points), so the residual on a planar scan is its texture itself and the
/// filter's answer can be compared with the ISO Gaussian's exact one;
/// `filter` as given, the rest the pipeline's defaults.
pub fn plane_fit(filter: FilterSettings) -> ProcessSettings {
    ProcessSettings {
        fit: FitSettings {
            degree: (1, 1),
            control_points: ControlPoints::Explicit(2, 2),
            ..FitSettings::default()
        },
        filter,
        ..ProcessSettings::default()
    }
}

/// The 24 × 20 lattice the QIF and AQDEF tests process, 0.1 mm apart: a
/// gently curved form with texture and a deterministic rough part, in mm,
/// without the nodes in `holes`.
pub fn textured_points(holes: &[(usize, usize)]) -> Vec<(usize, usize, [f64; 3])> {
    let mut out = Vec::new();
    for i in 0..24 {
        for j in 0..20 {
            if holes.contains(&(i, j)) {
                continue;
            }
            let (x, y) = (i as f64 * 0.1, j as f64 * 0.1);
            let z = 2.0 - (x - 1.0).powi(2) / 8.0
                + 0.001 * (9.0 * x).sin() * (7.0 * y).cos()
                + 0.0005 * ((i * 7919 + j * 6841) % 89) as f64 / 89.0;
            out.push((i, j, [x, y, z]));
        }
    }
    out
}

/// `points` as a scan CSV: the header `i,j,x,y,z`, then one row each
/// (shortest round-trip decimals).
pub fn csv_rows(points: &[(usize, usize, [f64; 3])]) -> String {
    let mut rows = String::from("i,j,x,y,z\n");
    for (i, j, p) in points {
        rows.push_str(&format!("{i},{j},{},{},{}\n", p[0], p[1], p[2]));
    }
    rows
}

/// [`textured_points`] as a scan CSV.
pub fn textured_rows(holes: &[(usize, usize)]) -> String {
    csv_rows(&textured_points(holes))
}

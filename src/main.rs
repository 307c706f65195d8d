//! `freeformd`: command-line entry point.

use clap::{CommandFactory, Parser, Subcommand};
use freeformd::config::Decimal;
use freeformd::config::{
    environment_problems, Config, ControlPointsChoice, DaemonConfig, SchemeName, SurfaceChoice,
};
use freeformd::mesh::MassKind;
use freeformd::output::record::InputInfo;
use freeformd::output::report::summary;
use freeformd::output::{replace_result_dir, Job};
use freeformd::pipeline::process;
use freeformd::protocol::cmml::ScanOrder;
use freeformd::scan::{CsvOptions, FileDigest, Scan};
use freeformd::surface::Align;
use freeformd::util::cli_docs::DocsCommand;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

#[derive(Parser)]
#[command(
    name = "freeformd",
    version,
    about = "Freeform surface texture from CMM lattice scans",
    after_long_help = "Exit status: 0 success; 1 the data could not be processed, the \
        environment lacks something (check-config) or the state directory cannot be written; \
        2 bad usage or configuration, or another daemon holds the state directory (final \
        under systemd: RestartPreventExitStatus=2); 3 not running (status).\n\n\
        Configuration: /etc/freeformd/INSTANCE.toml, every key documented in \
        /etc/freeformd/example.toml. Service: freeformd@INSTANCE.service. \
        See /usr/share/doc/freeformd/docs/install.md."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Fit, filter and characterise one recorded lattice scan.
    Process(Box<ProcessArgs>),
    /// Write the I++ plan (nominal points and normals, i,j,x,y,z,nx,ny,nz)
    /// of a lattice on a CAD face.
    Plan(PlanArgs),
    /// Run the acquisition daemon for one instrument.
    Run {
        /// The instrument's TOML configuration.
        #[arg(long)]
        config: PathBuf,
        /// Stop by itself after this many grids have a result (or a recorded failure).
        #[arg(long)]
        scans: Option<usize>,
    },
    /// Start one measurement on the running daemon of a configuration
    /// (`[ipp] trigger = "command"`), through the socket in its state
    /// directory.
    ///
    /// Exit status: 0 the daemon accepted the trigger; 1 it refused it
    /// (busy measuring, not triggered by command, a bad serial); 3 no
    /// daemon runs for the configuration. Each with a sentence.
    Trigger {
        /// The instrument's TOML configuration.
        #[arg(long)]
        config: PathBuf,
        /// The part's serial (at most 32 printable ASCII characters, no
        /// spaces): result.json `part.serial`, the DFQ's K0014, the QIF's
        /// SerialNumber, the history.
        #[arg(long)]
        part: Option<String>,
    },
    /// Show what the instance of a configuration is doing (from its state directory).
    Status {
        /// The instrument's TOML configuration.
        #[arg(long)]
        config: PathBuf,
    },
    /// Publish stored results again to the configured sinks (MQTT, PLC
    /// registers; a missing QIF file is regenerated).
    Replay {
        /// The instrument's TOML configuration.
        #[arg(long)]
        config: PathBuf,
        /// Result directories (`<output>/<instrument>/<grid>`).
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Without a running daemon: how long to try to deliver before
        /// leaving the rest queued.
        #[arg(long, default_value_t = 30)]
        timeout_s: u64,
    },
    /// The last results from the history index, and for one parameter its
    /// mean, σ, Cp and Cpk.
    History(HistoryArgs),
    /// Rebuild the history index from the result directories.
    Reindex {
        /// The instrument's TOML configuration.
        #[arg(long)]
        config: PathBuf,
    },
    /// Validate a configuration file, check what it needs from this machine
    /// and print the effective configuration.
    ///
    /// Exit status: 0 valid and the environment fits (last line `ok:
    /// <instrument>, <transport>, <sinks>`); 1 valid, but the machine lacks
    /// something it names (serial device, writable directories, plot font,
    /// secret files, a free listen address); 2 invalid.
    CheckConfig {
        /// The TOML file.
        file: PathBuf,
        /// Check the file only, not this machine (for a configuration meant
        /// for another one). Without it the checks run as the calling user:
        /// run it as the service user (sudo -u freeformd).
        #[arg(long)]
        no_environment: bool,
    },
    #[command(flatten)]
    Docs(DocsCommand),
}

#[derive(clap::Args)]
struct HistoryArgs {
    /// The instrument's TOML configuration.
    #[arg(long)]
    config: PathBuf,
    /// How many of the newest results.
    #[arg(long, default_value_t = 20)]
    last: usize,
    /// Only the results of this part serial (result.json `part.serial`).
    #[arg(long)]
    part: Option<String>,
    /// An areal parameter by its ISO 25178-2 name (Sa, Sq, ..., Sdr, Sk, Spk, ..., Vvv): its column and statistics.
    #[arg(long, value_parser = parameter_parser(), requires = "cutoff")]
    param: Option<freeformd::areal::Parameter>,
    /// The cut-off (mm) of --param.
    #[arg(long, requires = "param")]
    cutoff: Option<f64>,
    /// roughness or waviness, for --param.
    #[arg(long, value_parser = parse_enum::<freeformd::verdict::Component>, default_value = "roughness")]
    component: freeformd::verdict::Component,
}

/// `--param`: the parameter names as clap's possible values (so the
/// shell completions offer them), each mapped to its `Parameter`.
fn parameter_parser() -> impl clap::builder::TypedValueParser<Value = freeformd::areal::Parameter> {
    use clap::builder::TypedValueParser as _;
    clap::builder::PossibleValuesParser::new(
        freeformd::areal::Parameter::ALL.map(|p| clap::builder::PossibleValue::new(p.as_str())),
    )
    .try_map(|s| parse_parameter(&s))
}

fn parse_parameter(s: &str) -> Result<freeformd::areal::Parameter, String> {
    freeformd::history::parameter_named(s).ok_or_else(|| {
        let names: Vec<&str> = freeformd::areal::Parameter::ALL
            .iter()
            .map(|p| p.as_str())
            .collect();
        format!("{s:?} is not one of {}", names.join(", "))
    })
}

#[derive(clap::Args)]
struct ProcessArgs {
    /// Scan file: CSV with columns i,j,x,y,z (mm), or x,y,z in scan order
    /// with --lattice, or a QIF 3.0 document (a .qif name, or text starting
    /// like XML).
    scan: PathBuf,
    /// Directory for result.json and points.csv (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// The part's serial (at most 32 printable ASCII characters, no
    /// spaces): result.json `part`, the DFQ's K0014, the QIF's SerialNumber.
    #[arg(long)]
    part: Option<String>,
    /// Configuration file; its [fit], [filter] and [parameters] tables are used.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Degree in u,v, e.g. 3,3.
    #[arg(long, value_parser = parse_pair)]
    degree: Option<[usize; 2]>,
    /// Control points in u,v, e.g. 14,17; auto (from the longest cut-off and
    /// the patch); or plane (the least-squares plane).
    #[arg(long = "control-points", value_parser = ControlPointsChoice::parse)]
    control_points: Option<ControlPointsChoice>,
    /// Cut-off wavelength in mm (repeat for several).
    #[arg(long = "cutoff")]
    cutoffs: Vec<f64>,
    /// Lumped mass of the Laplace–Beltrami operator: meyer or desbrun.
    #[arg(long, value_parser = parse_enum::<MassKind>)]
    laplacian: Option<MassKind>,
    /// Time integrator: auto, polynomial, chebyshev or backward-euler.
    #[arg(long, value_parser = parse_enum::<SchemeName>)]
    scheme: Option<SchemeName>,
    /// Chebyshev degree or backward-Euler steps (0 = automatic/default).
    #[arg(long)]
    steps: Option<usize>,
    /// Lattice size NU,NV of a file without i,j columns or a QIF document that does not say it.
    #[arg(long, value_parser = parse_pair)]
    lattice: Option<[usize; 2]>,
    /// Scan order of those rows: raster or serpentine.
    #[arg(long, value_parser = parse_enum::<ScanOrder>, default_value = "raster")]
    order: ScanOrder,
    /// Decimal mark, "." or "," (detected from the file when not given).
    #[arg(long, value_parser = parse_enum::<Decimal>)]
    decimal: Option<Decimal>,
    /// S-filter nesting index λs in mm: roughness becomes the S-L band.
    #[arg(long = "s-filter")]
    s_filter: Option<f64>,
    /// λf in mm, the top of the waviness band λc … λf (default 5 × the
    /// longest cut-off); above it is the long-wave remainder.
    #[arg(long = "waviness-max")]
    waviness_max: Option<f64>,
    /// Robust L-filter (Tukey-reweighted diffusion): spikes do not smear.
    #[arg(long)]
    robust: bool,
    /// Nominal lattice as the reference surface instead of the fit: CSV
    /// i,j,x,y,z[,nx,ny,nz] of the scan's lattice (normals derived when absent).
    #[arg(long)]
    nominal: Option<PathBuf>,
    /// A face of the part's CAD model as the reference surface: a STEP
    /// (AP203/AP214/AP242) or STL file.
    #[arg(long, conflicts_with = "nominal")]
    cad: Option<PathBuf>,
    /// The CAD face, 1-based among the file's ADVANCED_FACEs in file
    /// order (default: the face nearest the scan).
    #[arg(long, requires = "cad")]
    face: Option<usize>,
    /// What to fit on top of the nominal or CAD face (--nominal, --cad or
    /// the config's [reference]): none or rigid (a best-fit rigid motion).
    #[arg(long, value_parser = parse_enum::<Align>)]
    align: Option<Align>,
}

#[derive(clap::Args)]
struct PlanArgs {
    /// The CAD file (STEP or STL).
    #[arg(long)]
    cad: PathBuf,
    /// The face, 1-based among the file's ADVANCED_FACEs in file order (an
    /// STL is face 1).
    #[arg(long)]
    face: usize,
    /// Nodes NU,NV of the lattice.
    #[arg(long, value_parser = parse_pair)]
    lattice: [usize; 2],
    /// Distance between neighbouring nodes (mm), on the face's tangent
    /// plane at its centre.
    #[arg(long)]
    spacing: f64,
    /// Where to write the plan CSV (default: standard output).
    #[arg(long)]
    out: Option<PathBuf>,
}

impl ProcessArgs {
    /// How the scan file is read.
    fn csv_options(&self) -> CsvOptions {
        CsvOptions {
            separator: None,
            decimal: self.decimal.map(Decimal::char),
            lattice: self.lattice.map(|[nu, nv]| (nu, nv)),
            order: self.order,
        }
    }
}

/// A command-line value by the configuration file's spelling of it (one
/// enum per concept: the same names as in the TOML).
fn parse_enum<T: serde::de::DeserializeOwned>(s: &str) -> Result<T, String> {
    use serde::de::value::{Error, StrDeserializer};
    T::deserialize(StrDeserializer::<Error>::new(s)).map_err(|e| e.to_string())
}

fn parse_pair(s: &str) -> Result<[usize; 2], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    match parts.as_slice() {
        [a, b] => match (a.parse(), b.parse()) {
            (Ok(a), Ok(b)) => Ok([a, b]),
            _ => Err(format!("{s:?} is not two whole numbers like 3,3")),
        },
        [a] => a
            .parse()
            .map(|a| [a, a])
            .map_err(|_| format!("{s:?} is not a whole number")),
        _ => Err(format!("{s:?} is not two whole numbers like 3,3")),
    }
}

/// Exit codes: 0 success, 1 the data could not be processed, 2 bad usage or
/// configuration.
fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Some(config) = instance_config(&cli.command) {
        if let Some(code) = freeformd::daemon::owner::as_instance_owner(config) {
            return code;
        }
    }
    match cli.command {
        Command::Process(args) => run_process(*args),
        Command::Plan(args) => run_plan(&args),
        Command::Status { config } => freeformd::daemon::status::status(&config),
        Command::Trigger { config, part } => trigger(&config, part.as_deref()),
        Command::Replay {
            config,
            dirs,
            timeout_s,
        } => freeformd::daemon::replay::replay(
            &config,
            &dirs,
            std::time::Duration::from_secs(timeout_s),
        ),
        Command::Run { config, scans } => {
            freeformd::daemon::run(&config, freeformd::daemon::RunOptions { scans })
        }
        Command::History(a) => {
            let series =
                a.param
                    .zip(a.cutoff)
                    .map(|(parameter, cutoff_mm)| freeformd::history::SeriesKey {
                        component: a.component,
                        parameter,
                        cutoff_mm,
                    });
            let q = freeformd::history::cli::HistoryQuery {
                last: a.last,
                part: a.part,
                series,
            };
            freeformd::history::cli::history(&a.config, &q)
        }
        Command::Reindex { config } => freeformd::history::cli::reindex(&config),
        Command::CheckConfig {
            file,
            no_environment,
        } => check_config(&file, !no_environment),
        Command::Docs(d) => docs(d),
    }
}

/// The man pages and completions (`--cutoff` completed from the
/// configuration: `completion_extras`); with the man pages, `freeformd.toml(5)`
/// from the reference and the administrator's sections of `freeformd(8)`
/// (a daemon an administrator runs: section 8; the subcommands' pages are
/// in section 1).
fn docs(d: DocsCommand) -> ExitCode {
    use freeformd::config::manual;
    let man_dir = match &d {
        DocsCommand::GenerateMan { dir } => Some(dir.clone()),
        DocsCommand::GenerateCompletions { dir } => {
            let dir = dir.clone();
            let code = d.run(Cli::command(), "8");
            return completion_extras(&dir, code);
        }
    };
    let code = d.run(Cli::command(), "8");
    let Some(dir) = man_dir else { return code };
    let page = manual::man_page(manual::REFERENCE, env!("CARGO_PKG_VERSION"));
    let main_page = dir.join("freeformd.8");
    let written = std::fs::write(dir.join("freeformd.toml.5"), page).and_then(|()| {
        let mut text = std::fs::read_to_string(&main_page)?;
        text.push_str(manual::ADMIN_SECTIONS);
        std::fs::write(&main_page, text)
    });
    match written {
        Ok(()) => {
            freeformd::outln!("{}", dir.join("freeformd.toml.5").display());
            code
        }
        Err(e) => {
            eprintln!(
                "freeformd: cannot write freeformd.toml.5 or freeformd.8 in {}: {e}",
                dir.display()
            );
            ExitCode::FAILURE
        }
    }
}

/// The bash completion written under `dir` with `--cutoff` (history,
/// process) completed from the cut-offs of the `--config` on the line.
fn completion_extras(dir: &Path, code: ExitCode) -> ExitCode {
    use freeformd::util::cli_docs::bash_values_from;
    let path = dir.join("bash/freeformd");
    let defaults = Config::default().filter.cutoffs_mm;
    let written = std::fs::read_to_string(&path).and_then(|script| {
        let (mut script, changed) = bash_values_from(&script, "--cutoff", "_freeformd_cutoffs");
        if changed == 0 {
            return Err(std::io::Error::other("it completes no --cutoff"));
        }
        script.push_str(&freeformd::config::manual::bash_cutoffs_function(&defaults));
        std::fs::write(&path, script)
    });
    match written {
        Ok(()) => code,
        Err(e) => {
            eprintln!(
                "freeformd: cannot complete --cutoff in {}: {e}",
                path.display()
            );
            ExitCode::FAILURE
        }
    }
}

/// The configuration of the instance a command reads (run as root, it
/// runs as the instance's owner: `daemon::owner`); `None` for `run`, which
/// the unit starts as its user, and the commands that read no instance.
fn instance_config(c: &Command) -> Option<&Path> {
    match c {
        Command::Status { config }
        | Command::Trigger { config, .. }
        | Command::Replay { config, .. }
        | Command::Reindex { config } => Some(config),
        Command::History(a) => Some(&a.config),
        Command::CheckConfig { file, .. } => Some(file),
        Command::Process(_) | Command::Plan(_) | Command::Run { .. } | Command::Docs(_) => None,
    }
}

/// `check-config`: the effective configuration on stdout, then each
/// environment problem as a located sentence on stderr.
fn check_config(file: &Path, environment: bool) -> ExitCode {
    let loaded = match DaemonConfig::load_reporting_all(file) {
        Ok(d) => d,
        Err(problems) => {
            for e in &problems {
                eprintln!("freeformd: {e}");
            }
            if problems.len() > 1 {
                eprintln!(
                    "freeformd: {} problems in {}",
                    problems.len(),
                    file.display()
                );
            }
            return ExitCode::from(2);
        }
    };
    for w in &loaded.warnings {
        eprintln!("freeformd: warning: {w}");
    }
    let cfg = &loaded.config;
    match toml::to_string_pretty(cfg) {
        Ok(text) => freeformd::outln!("{text}"),
        Err(e) => {
            eprintln!("freeformd: cannot print the configuration: {e}");
            return ExitCode::from(2);
        }
    }
    let problems = match environment {
        true => environment_problems(&loaded, file),
        false => Vec::new(),
    };
    for p in &problems {
        eprintln!("freeformd: {p}");
    }
    if !problems.is_empty() {
        eprintln!(
            "freeformd: the configuration is valid, but {} environment problem(s) above would stop or hamper the daemon here",
            problems.len()
        );
        return ExitCode::FAILURE;
    }
    freeformd::outln!("ok: {}", ok_line(cfg));
    ExitCode::SUCCESS
}

/// `<instrument>, <transport>, <sinks>` of check-config's last line.
fn ok_line(cfg: &Config) -> String {
    // The configuration's own spelling of the transport.
    let transport = serde_json::to_string(&cfg.instrument.transport).unwrap_or_default();
    let transport = transport.trim_matches('"');
    let sinks: Vec<&str> = [
        ("mqtt", cfg.mqtt.is_some()),
        ("plc", cfg.plc.is_some()),
        ("qif", cfg.qif.is_some()),
        ("aqdef", cfg.aqdef.is_some()),
    ]
    .into_iter()
    .filter_map(|(name, on)| on.then_some(name))
    .collect();
    let sinks = match sinks.is_empty() {
        true => "no sinks".to_string(),
        false => format!("sinks {}", sinks.join(" ")),
    };
    format!("{}, {transport}, {sinks}", cfg.instrument.name)
}

fn run_process(args: ProcessArgs) -> ExitCode {
    use freeformd::protocol::part::{PartId, PartSource, Serial};
    let started = Instant::now();
    let part = match args.part.as_deref().map(|s| Serial::parse(s, "--part")) {
        None => None,
        Some(Ok(s)) => Some(PartId::new(Some(s), PartSource::File)),
        Some(Err(e)) => {
            eprintln!("freeformd: {e}");
            return ExitCode::from(2);
        }
    };
    let mut cfg = match &args.config {
        Some(path) => match Config::load(path) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("freeformd: {e}");
                return ExitCode::from(2);
            }
        },
        None => Config::default(),
    };
    if let Some(d) = args.degree {
        cfg.fit.degree = d;
    }
    if let Some(c) = args.control_points {
        cfg.fit.control_points = c;
    }
    if !args.cutoffs.is_empty() {
        cfg.filter.cutoffs_mm = args.cutoffs.clone();
    }
    if let Some(l) = args.laplacian {
        cfg.filter.laplacian = l;
    }
    if let Some(s) = args.scheme {
        cfg.filter.scheme = s;
    }
    if let Some(s) = args.steps {
        cfg.filter.steps = s;
    }
    if let Some(s) = args.s_filter {
        cfg.filter.s_filter_mm = Some(s);
    }
    if let Some(f) = args.waviness_max {
        cfg.filter.waviness_max_mm = Some(f);
    }
    if args.robust {
        cfg.filter.robust = true;
    }
    if let Some(n) = &args.nominal {
        cfg.reference.surface = SurfaceChoice::Nominal;
        cfg.reference.nominal = Some(n.clone());
    }
    if let Some(c) = &args.cad {
        cfg.reference.surface = SurfaceChoice::Cad;
        cfg.reference.cad = Some(c.clone());
        cfg.reference.nominal = None;
        cfg.reference.face = args.face;
    }
    if let Some(a) = args.align {
        cfg.reference.align = a;
    }
    if let Err(e) = cfg.check() {
        eprintln!("freeformd: {e} (with the command-line options)");
        return ExitCode::from(2);
    }

    let t0 = Instant::now();
    let (scan, digest): (Scan, FileDigest) =
        match freeformd::scan::read_scan_stream(&args.scan, &args.csv_options()) {
            Ok(read) => read,
            Err(e) => return fail(&args.scan, &e.to_string()),
        };
    let read_ms = ms(t0);
    let settings = match cfg.process_settings() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("freeformd: {e}");
            return ExitCode::from(2);
        }
    };
    let processed = match process(&scan, &settings) {
        Ok(p) => p,
        Err(e) => return fail(&args.scan, &e.to_string()),
    };
    // The results are written beside --out and renamed into place.
    let parent = args.out.parent().filter(|p| !p.as_os_str().is_empty());
    if let Err(e) = parent.map_or(Ok(()), std::fs::create_dir_all) {
        return fail(
            &args.out,
            &format!("cannot create the output directory: {e}"),
        );
    }
    let input = InputInfo {
        path: args.scan.display().to_string(),
        bytes: digest.bytes as usize,
        sha256: digest.hex(),
    };
    let coverage = scan.measured() as f64 / (scan.nu * scan.nv).max(1) as f64;
    let job = Job {
        processed: &processed,
        cfg: &cfg,
        input,
        coverage,
        grid: None,
        part,
        warnings: Vec::new(),
        read_ms,
        started,
        time_the_write: true,
        title: ("process".into(), file_stem(&args.scan)),
    };
    let written = match replace_result_dir(&args.out, job) {
        Ok(w) => w,
        Err(e) => return fail(&args.out, &e),
    };
    if let Some(e) = &written.plots_error {
        eprintln!("freeformd: warning: no plots: {e}");
    }
    freeformd::out!("{}", summary(&written.record));
    freeformd::outln!("results in {}", args.out.display());
    ExitCode::SUCCESS
}

/// `plan`: the plan CSV of a lattice on a CAD face (exit 1 with the
/// sentence when the file or the lattice does not do).
fn run_plan(args: &PlanArgs) -> ExitCode {
    use freeformd::cad::{file::read_cad_file, plan::plan_csv};
    let model = match read_cad_file(&args.cad) {
        Ok(m) => m,
        Err(e) => return fail(&args.cad, &e.to_string()),
    };
    let [nu, nv] = args.lattice;
    let csv = model
        .face(args.face)
        .and_then(|face| plan_csv(face, nu, nv, args.spacing));
    let csv = match csv {
        Ok(c) => c,
        Err(e) => return fail(&args.cad, &e.to_string()),
    };
    match &args.out {
        Some(out) => match freeformd::util::fs::write_atomic(out, csv.as_bytes()) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => fail(out, &format!("cannot write the plan: {e}")),
        },
        None => {
            freeformd::out!("{csv}");
            ExitCode::SUCCESS
        }
    }
}

fn file_stem(p: &Path) -> String {
    p.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn fail(path: &Path, message: &str) -> ExitCode {
    eprintln!("freeformd: {}: {message}", path.display());
    ExitCode::FAILURE
}

fn ms(t0: Instant) -> f64 {
    t0.elapsed().as_secs_f64() * 1e3
}

/// `freeformd trigger`: the answer of the daemon of `config`, as an exit
/// status with its sentence.
fn trigger(config: &Path, part: Option<&str>) -> ExitCode {
    use freeformd::daemon::trigger::{send, Answer};
    let cfg = match Config::load_daemon(config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("freeformd: {e}");
            return ExitCode::from(2);
        }
    };
    let state_dir = cfg.state.dir.join(&cfg.instrument.name);
    match send(&state_dir, part) {
        Answer::Accepted(m) => {
            freeformd::outln!("freeformd: trigger accepted: {m}");
            ExitCode::SUCCESS
        }
        Answer::Refused(m) => {
            eprintln!("freeformd: trigger refused: {m}");
            ExitCode::from(1)
        }
        Answer::NotRunning(m) => {
            eprintln!("freeformd: {m}");
            ExitCode::from(3)
        }
    }
}

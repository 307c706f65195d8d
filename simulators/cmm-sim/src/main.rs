//! `cmm-sim`: the simulated CMM.

use clap::{Parser, Subcommand};
use cmm_sim::{generate, truth_csv, ScanSpec, Surface, Texture};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "cmm-sim",
    version,
    about = "Simulated coordinate measuring machine"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a lattice scan (and optionally its ground truth) as CSV.
    Generate(GenerateArgs),
}

#[derive(clap::Args)]
struct GenerateArgs {
    /// paper | knee | plane | sphere | cylinder | file:PATH
    #[arg(long, default_value = "knee")]
    surface: String,
    /// Radius for sphere and cylinder (mm).
    #[arg(long, default_value_t = 10.0)]
    radius: f64,
    /// Lattice size nu,nv (default: the surface's own).
    #[arg(long)]
    lattice: Option<String>,
    /// Grid spacing (mm) on the instrument plane.
    #[arg(long)]
    spacing: Option<f64>,
    /// Probe position jitter, standard deviation (mm).
    #[arg(long)]
    jitter: Option<f64>,
    /// Gaussian random texture Sq (mm); 0 disables.
    #[arg(long, default_value_t = 0.001)]
    sq: f64,
    /// Correlation length of the random texture (mm).
    #[arg(long, default_value_t = 0.3)]
    correlation: f64,
    /// Sinusoid amplitude (mm), with --wavelength (geodesic, mm).
    #[arg(long)]
    amplitude: Option<f64>,
    #[arg(long, default_value_t = 0.8)]
    wavelength: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Scan CSV to write.
    #[arg(long)]
    out: PathBuf,
    /// Ground-truth CSV to write.
    #[arg(long)]
    truth: Option<PathBuf>,
}

fn main() -> ExitCode {
    let Command::Generate(a) = Cli::parse().command;
    if let Some(path) = a.surface.strip_prefix("file:") {
        // Replay a recorded scan unchanged.
        return match std::fs::copy(path, &a.out) {
            Ok(_) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("cmm-sim: {path}: {e}");
                ExitCode::FAILURE
            }
        };
    }
    let surface = match a.surface.as_str() {
        "paper" => Surface::Paper,
        "knee" => Surface::Knee,
        "plane" => Surface::Plane,
        "sphere" => Surface::Sphere { radius: a.radius },
        "cylinder" => Surface::Cylinder { radius: a.radius },
        other => {
            eprintln!("cmm-sim: unknown surface {other:?} (paper, knee, plane, sphere, cylinder, file:PATH)");
            return ExitCode::from(2);
        }
    };
    let mut spec = ScanSpec::for_surface(surface);
    if let Some(l) = &a.lattice {
        let parts: Vec<Option<usize>> = l.split(',').map(|s| s.trim().parse().ok()).collect();
        match parts.as_slice() {
            [Some(nu), Some(nv)] if *nu >= 2 && *nv >= 2 => {
                spec.nu = *nu;
                spec.nv = *nv;
            }
            _ => {
                eprintln!("cmm-sim: --lattice {l:?} is not two whole numbers >= 2 like 60,35");
                return ExitCode::from(2);
            }
        }
    }
    if let Some(s) = a.spacing {
        spec.spacing = s;
    }
    if let Some(j) = a.jitter {
        spec.jitter = j;
    }
    spec.seed = a.seed;
    spec.texture = Texture {
        sine: a.amplitude.map(|amp| (amp, a.wavelength)),
        random: (a.sq > 0.0).then_some((a.sq, a.correlation)),
    };
    let g = generate(&spec);
    if let Err(e) = std::fs::write(&a.out, g.scan.to_csv()) {
        eprintln!("cmm-sim: {}: {e}", a.out.display());
        return ExitCode::FAILURE;
    }
    if let Some(t) = &a.truth {
        if let Err(e) = std::fs::write(t, truth_csv(&g)) {
            eprintln!("cmm-sim: {}: {e}", t.display());
            return ExitCode::FAILURE;
        }
    }
    ExitCode::SUCCESS
}

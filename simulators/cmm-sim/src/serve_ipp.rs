//! `cmm-sim serve-ipp`: the I++ DME server of `cmm_sim::ipp`.

use cmm_sim::ipp::{IppFaults, IppOptions, IppSim};
use cmm_sim::SurfaceName;
use freeformd::protocol::ipp::Csy;
use std::time::Duration;

#[derive(clap::Args)]
pub struct ServeIppArgs {
    /// Listen address; port 0 picks a free one (printed on stdout).
    #[arg(long, default_value = "127.0.0.1:1294")]
    listen: String,
    /// plane | knee | sphere | cylinder (the part's form, a height field).
    #[arg(long, default_value = "knee")]
    surface: String,
    /// Radius for sphere and cylinder (mm).
    #[arg(long, default_value_t = 10.0)]
    radius: f64,
    /// Sinusoidal texture along x: amplitude in mm (with --wavelength).
    #[arg(long)]
    amplitude: Option<f64>,
    #[arg(long, default_value_t = 0.8)]
    wavelength: f64,
    /// Radius of the probe tip (mm).
    #[arg(long, default_value_t = 1.0)]
    tip_radius: f64,
    /// Where the part sits in the machine: x0,y0,z0,theta,psi,phi (mm, degrees).
    #[arg(long)]
    pose: Option<String>,
    /// Refuse IJK() and ER() in OnPtMeasReport (a server without them).
    #[arg(long)]
    no_ijk: bool,
    /// A hole x,y,r (part mm): PtMeas over it finds no surface (error 1006).
    #[arg(long)]
    hole: Option<String>,
    /// Press the emergency stop at the K-th PtMeas (once) ...
    #[arg(long)]
    estop_at: Option<u32>,
    /// ... and release it after this many ms.
    #[arg(long, default_value_t = 2000)]
    estop_ms: u64,
    /// Drop the connection at the K-th PtMeas (once).
    #[arg(long)]
    drop_at: Option<u32>,
    /// Delay every & by this many ms.
    #[arg(long, default_value_t = 0)]
    slow_ack_ms: u64,
    /// Write like terser servers: F3 unquoted, '#' without a space.
    #[arg(long)]
    terse: bool,
    /// Refuse scanning with this error code: 501 (unsupported) or 2002
    /// (the probe cannot scan).
    #[arg(long)]
    refuse_scan: Option<u16>,
    /// A head error (2001) half way through the K-th ScanOnCurve (once).
    #[arg(long)]
    scan_error_at: Option<u32>,
    /// Drop the connection at the K-th ScanOnCurve (once).
    #[arg(long)]
    scan_drop_at: Option<u32>,
    /// Scan points blocked in one '#' line.
    #[arg(long, default_value_t = 4)]
    per_line: usize,
    /// Machine-time model: positioning speed (mm/s) ...
    #[arg(long, default_value_t = 100.0)]
    move_speed: f64,
    /// ... time of one PtMeas contact beyond its moves (s) ...
    #[arg(long, default_value_t = 1.0)]
    probe_time: f64,
    /// ... and the scan speed where the client sets none (mm/s).
    #[arg(long, default_value_t = 10.0)]
    scan_speed: f64,
}

fn numbers<const N: usize>(s: &str, what: &str) -> Result<[f64; N], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("--{what} {s:?}: expected {N} numbers separated by commas"))?;
    v.try_into()
        .map_err(|_| format!("--{what} {s:?}: expected {N} numbers separated by commas"))
}

pub fn run(a: ServeIppArgs) -> Result<(), String> {
    let surface = cmm_sim::part(a.surface.parse::<SurfaceName>()?, a.radius);
    let opts = IppOptions {
        surface,
        sine: a.amplitude.map(|amp| (amp, a.wavelength)),
        tip_radius: a.tip_radius,
        pose: a
            .pose
            .as_deref()
            .map(|p| numbers::<6>(p, "pose").map(Csy::new))
            .transpose()?
            .unwrap_or_default(),
        no_ijk: a.no_ijk,
        faults: IppFaults {
            hole: a
                .hole
                .as_deref()
                .map(|h| numbers::<3>(h, "hole"))
                .transpose()?,
            estop_at: a.estop_at,
            estop_release: Duration::from_millis(a.estop_ms),
            drop_at: a.drop_at,
            slow_ack: Duration::from_millis(a.slow_ack_ms),
            terse: a.terse,
        },
        scan: cmm_sim::ipp::ScanOptions {
            refuse: a.refuse_scan,
            error_at: a.scan_error_at,
            drop_at: a.scan_drop_at,
            per_line: a.per_line,
            move_speed: a.move_speed,
            probe_time: a.probe_time,
            scan_speed: a.scan_speed,
        },
    };
    let addr = a.listen.parse().map_err(|_| {
        format!(
            "--listen {:?} is not an address like 127.0.0.1:1294",
            a.listen
        )
    })?;
    let sim =
        IppSim::start(opts, addr).map_err(|e| format!("cannot serve on {}: {e}", a.listen))?;
    println!("{}", sim.addr);
    // Each pass's machine time once its session ended (the last entry is
    // the pass under way).
    let mut reported = 0;
    loop {
        std::thread::sleep(Duration::from_millis(500));
        let stats = sim.stats();
        let done = stats.machine_s.len().saturating_sub(1);
        for (k, t) in stats.machine_s.iter().enumerate().take(done).skip(reported) {
            let points = stats.touched.get(k).map_or(0, Vec::len);
            eprintln!("pass {}: machine time {t:.1} s for {points} points", k + 1);
        }
        reported = reported.max(done);
    }
}

//! Scanning on the true-surface model (specification 1.4.3 §11): the
//! server's `OnScanReport`, `ScanOnCurveDensity`, `ScanOnCurveHint` and
//! `ScanOnCurve`, with the faults a scanning cell has (a hole gives
//! `Q(100)` points, a head error half way along a curve, a drop after the `&`)
//! and a refusal of scanning for a server without it (0501, or 2002 for a
//! touch-trigger probe). Each nominal is found as a `PtMeas` would find it
//! (the same contact), without the moves between nominals: the probe stays
//! on the surface, and the time is the path length over the scan speed.

use super::{contact, normalise, State};
use freeformd::protocol::ipp::scan::{Curve, ScanFormat, ScanPoint, BAD_QUALITY};
use freeformd::protocol::ipp::{ErrorReply, Item, Reply};
use freeformd::util::vec3::{add, dot, scale, sub};

/// Scanning options and the machine-time model.
#[derive(Clone, Debug)]
pub struct ScanOptions {
    /// Refuse every scanning command with this code: 501 (unsupported
    /// command) or 2002 (the probe cannot scan).
    pub refuse: Option<u16>,
    /// The K-th `ScanOnCurve` (over the server's life) stops half way with
    /// a head error (2001, severity 2), once.
    pub error_at: Option<u32>,
    /// The K-th `ScanOnCurve` drops the connection after its `&`, once.
    pub drop_at: Option<u32>,
    /// Points blocked in one `#` line.
    pub per_line: usize,
    /// Positioning speed, mm/s.
    pub move_speed: f64,
    /// Time of one `PtMeas` contact beyond its moves (approach, touch,
    /// retract), s.
    pub probe_time: f64,
    /// Scan speed where the client sets no `Tool.ScanPar.Speed`, mm/s.
    pub scan_speed: f64,
}

impl Default for ScanOptions {
    fn default() -> Self {
        ScanOptions {
            refuse: None,
            error_at: None,
            drop_at: None,
            per_line: 4,
            move_speed: 100.0,
            probe_time: 1.0,
            scan_speed: 10.0,
        }
    }
}

/// The machine's scan settings, reset by `StartSession`.
#[derive(Clone, Debug)]
pub(super) struct ScanState {
    pub format: ScanFormat,
    pub at_nominals: bool,
}

impl Default for ScanState {
    fn default() -> Self {
        ScanState {
            format: ScanFormat::session_default(),
            at_nominals: false,
        }
    }
}

pub(super) fn is_scan_command(name: &str) -> bool {
    matches!(
        name,
        "OnScanReport" | "ScanOnCurveDensity" | "ScanOnCurveHint" | "ScanOnCurve"
    )
}

/// Counts a `ScanOnCurve` and says whether it drops the connection (after
/// its acknowledgement, before any point).
pub(super) fn drop_due(s: &mut State) -> bool {
    s.scan_count += 1;
    if s.opts.scan.refuse.is_some() || s.opts.scan.drop_at != Some(s.scan_count) {
        return false;
    }
    s.opts.scan.drop_at = None;
    tracing::info!(kind = "drop", at = s.scan_count, "injected scan fault");
    true
}

pub(super) fn command(s: &mut State, name: &str, args: &[Item]) -> Vec<Reply> {
    let err = |sev, code, text: &str| vec![Reply::Error(ErrorReply::new(sev, code, name, text))];
    match s.opts.scan.refuse {
        Some(2002) => return err(3, 2002, "Type of probe does not allow this operation"),
        Some(code) => return err(3, code, "Unsupported command"),
        None => {}
    }
    match name {
        "OnScanReport" => match ScanFormat::from_args(args) {
            Ok(f) => {
                s.machine.scan.format = f;
                vec![]
            }
            Err(e) => err(3, 510, &format!("Bad property: {e}")),
        },
        "ScanOnCurveDensity" => {
            for (n, v) in super::calls(args) {
                match (n, v.as_slice()) {
                    ("AtNominals", [b]) if *b == 0.0 || *b == 1.0 => {
                        s.machine.scan.at_nominals = *b == 1.0
                    }
                    ("Dis" | "Angle", [v]) if *v > 0.0 => {}
                    _ => return err(3, 509, "Bad argument"),
                }
            }
            vec![]
        }
        "ScanOnCurveHint" => match args {
            [Item::Number(_), Item::Number(r)] if *r > 0.0 => vec![],
            _ => err(3, 509, "Bad argument"),
        },
        _ => scan_on_curve(s, name, args),
    }
}

fn scan_on_curve(s: &mut State, name: &str, args: &[Item]) -> Vec<Reply> {
    let err = |sev, code, text: &str| vec![Reply::Error(ErrorReply::new(sev, code, name, text))];
    let curve = match Curve::from_args(args) {
        Ok(c) => c,
        Err(e) => return err(3, 509, &format!("Bad argument: {e}")),
    };
    if !s.machine.scan.at_nominals {
        // This server reports only at the nominals.
        return err(
            3,
            509,
            "Bad argument: ScanOnCurveDensity(AtNominals(1)) first",
        );
    }
    let on: Vec<_> = curve.points.iter().filter(|c| c.on_surface).collect();
    let Some(first) = on.first() else {
        return vec![];
    };
    let csy = s.machine.csy();
    let r = s.opts.tip_radius;
    let lift = s.machine.approach + r;
    let start = add(
        csy.to_machine(first.p),
        scale(csy.dir_to_machine(normalise(first.n)), lift),
    );
    if let Err(e) = s.move_to(start, name) {
        return vec![Reply::Error(e)];
    }
    let points: Vec<ScanPoint> = on.iter().map(|c| scan_point(s, c.p, c.n)).collect();
    let length: f64 = points
        .windows(2)
        .map(|w| dot(sub(w[1].xyz, w[0].xyz), sub(w[1].xyz, w[0].xyz)).sqrt())
        .sum();
    let speed = s
        .machine
        .props
        .get("Tool.ScanPar.Speed")
        .copied()
        .filter(|v| *v > 0.0)
        .unwrap_or(s.opts.scan.scan_speed);
    s.clock(length / speed + s.opts.scan.probe_time);
    let last = points.last().map_or(first.p, |p| p.xyz);
    s.machine.pos = add(
        csy.to_machine(last),
        scale(
            csy.dir_to_machine(normalise(on[on.len() - 1].n)),
            s.machine.retract.max(0.0),
        ),
    );
    let fails = s.opts.scan.error_at == Some(s.scan_count);
    let kept = if fails {
        points.len() / 2
    } else {
        points.len()
    };
    let good: Vec<[f64; 3]> = on
        .iter()
        .zip(&points)
        .take(kept)
        .filter(|(_, p)| !p.is_bad())
        .map(|(c, _)| c.p)
        .collect();
    s.stats.misses += points[..kept].iter().filter(|p| p.is_bad()).count() as u32;
    s.pass_mut().extend(good);
    s.stats.scans += 1;
    let format = s.machine.scan.format.clone();
    let mut replies: Vec<Reply> = format
        .data_lines(&points[..kept], s.opts.scan.per_line)
        .into_iter()
        .map(Reply::Data)
        .collect();
    if fails {
        s.opts.scan.error_at = None;
        tracing::info!(
            kind = "head error",
            at = s.scan_count,
            "injected scan fault"
        );
        replies.push(Reply::Error(ErrorReply::new(
            2,
            2001,
            name,
            "Head error excessive force",
        )));
    }
    replies
}

/// The point a scan reports at nominal `p`, `n` (client coordinates): the
/// contact a `PtMeas` would find, or `Q(100)` over a hole or off the part.
fn scan_point(s: &State, p: [f64; 3], n: [f64; 3]) -> ScanPoint {
    let csy = s.machine.csy();
    let pose = s.opts.pose;
    let r = s.opts.tip_radius;
    let n_m = csy.dir_to_machine(normalise(n));
    let p_m = csy.to_machine(p);
    let approach_at = add(p_m, scale(n_m, s.machine.approach + r));
    let over_hole = s.opts.faults.hole.is_some_and(|[hx, hy, hr]| {
        let q = pose.to_part(p_m);
        (q[0] - hx).hypot(q[1] - hy) < hr
    });
    let reach = s.machine.approach + s.machine.search;
    let found = (!over_hole)
        .then(|| {
            contact(
                &s.opts,
                pose.to_part(approach_at),
                pose.dir_to_part(n_m),
                reach,
            )
        })
        .flatten();
    match found {
        Some((c_part, n_surf)) => ScanPoint {
            xyz: csy.to_part(pose.to_machine(c_part)),
            ijk: Some(csy.dir_to_part(pose.dir_to_machine(n_surf))),
            er: Some(r),
            q: Some(0.0),
        },
        None => ScanPoint {
            xyz: csy.to_part(add(p_m, scale(n_m, r))),
            ijk: Some(normalise(n)),
            er: Some(r),
            q: Some(BAD_QUALITY),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::super::{height, IppFaults, IppOptions, IppSim};
    use super::*;
    use freeformd::protocol::ipp::scan::{density_at_nominals, scan_on_curve, ScanCollector};
    use freeformd::protocol::ipp::{parse_response, Csy, LineSplitter};
    use std::io::{Read, Write};
    use std::net::TcpStream;

    /// A client speaking the wire: each command's lines up to its `%`.
    struct Client {
        sock: TcpStream,
        split: LineSplitter,
        lines: std::collections::VecDeque<String>,
        tag: u32,
    }

    impl Client {
        fn connect(sim: &IppSim) -> Client {
            let sock = TcpStream::connect(sim.addr).unwrap();
            sock.set_read_timeout(Some(std::time::Duration::from_secs(5)))
                .unwrap();
            Client {
                sock,
                split: LineSplitter::default(),
                lines: Default::default(),
                tag: 0,
            }
        }

        fn call(&mut self, cmd: &str) -> Vec<Reply> {
            self.tag += 1;
            let line = format!("{:05} {cmd}\r\n", self.tag);
            self.sock.write_all(line.as_bytes()).unwrap();
            let mut out = Vec::new();
            loop {
                while let Some(l) = self.lines.pop_front() {
                    let r = parse_response(&l).unwrap().reply;
                    if r == Reply::Done {
                        return out;
                    }
                    if r != Reply::Ack {
                        out.push(r);
                    }
                }
                let mut buf = [0u8; 65536];
                let n = self.sock.read(&mut buf).unwrap();
                assert!(n > 0, "closed during {cmd}");
                for l in self.split.push(&buf[..n]) {
                    self.lines.push_back(l.unwrap());
                }
            }
        }
    }

    const POSE: [f64; 6] = [120.0, 80.0, -40.0, 12.0, 30.0, -20.0];

    fn sim(scan: ScanOptions, faults: IppFaults) -> (IppSim, IppOptions) {
        let opts = IppOptions {
            sine: Some((0.003, 2.0)),
            pose: Csy::new(POSE),
            scan,
            faults,
            ..IppOptions::default()
        };
        let sim = IppSim::start(opts.clone(), "127.0.0.1:0".parse().unwrap()).unwrap();
        (sim, opts)
    }

    /// A row of the knee at x = 5 in the part frame, its nominals on the form.
    fn row(o: &IppOptions) -> Vec<([f64; 3], [f64; 3])> {
        (0..12)
            .map(|j| {
                let (p, n) = super::super::surface_point(o, 5.0, j as f64 * 0.5).unwrap();
                (p, n)
            })
            .collect()
    }

    fn set_up(c: &mut Client) {
        for cmd in [
            "StartSession()".to_string(),
            "Home()".into(),
            Csy::new(POSE).command(),
            "SetCoordSystem(PartCsy)".into(),
            ScanFormat::full().command(),
            density_at_nominals(),
            "SetProp(Tool.ScanPar.Speed(20))".into(),
        ] {
            assert_eq!(c.call(&cmd), vec![], "{cmd}");
        }
    }

    fn scan(c: &mut Client, nominals: &[([f64; 3], [f64; 3])]) -> (Vec<ScanPoint>, Vec<Reply>) {
        let mut col = ScanCollector::new(ScanFormat::full());
        let mut errors = Vec::new();
        for r in c.call(&scan_on_curve(nominals)) {
            match r {
                Reply::Data(d) => col.push_line(&d).unwrap(),
                other => errors.push(other),
            }
        }
        let n = if errors.is_empty() {
            nominals.len()
        } else {
            nominals.len() / 2
        };
        (col.finish(n).unwrap(), errors)
    }

    #[test]
    fn a_scanned_row_lies_on_the_true_surface_in_a_rotated_part_frame() {
        let (sim, o) = sim(ScanOptions::default(), IppFaults::default());
        let mut c = Client::connect(&sim);
        set_up(&mut c);
        let nominals = row(&o);
        let (points, errors) = scan(&mut c, &nominals);
        assert!(errors.is_empty(), "{errors:?}");
        for (p, (_, n)) in points.iter().zip(&nominals) {
            let s = p.surface(*n, 1.0);
            let h = height(&o, s[0], s[1]).unwrap();
            assert!(
                (s[2] - h).abs() < 1e-6,
                "{s:?} off the surface by {}",
                s[2] - h
            );
        }
        assert_eq!(c.call("EndSession()"), vec![]);
        let stats = sim.stats();
        assert_eq!(stats.scans, 1);
        assert_eq!(stats.touched[0].len(), nominals.len());
        assert!(stats.machine_s[0] > 1.0, "{:?}", stats.machine_s);
        assert!(stats.violations.is_empty(), "{:?}", stats.violations);
    }

    #[test]
    fn a_hole_gives_bad_points_and_a_head_error_stops_the_row_half_way() {
        let faults = IppFaults {
            hole: Some([5.0, 2.5, 0.6]),
            ..IppFaults::default()
        };
        let scan_opts = ScanOptions {
            error_at: Some(2),
            ..ScanOptions::default()
        };
        let (sim, o) = sim(scan_opts, faults);
        let mut c = Client::connect(&sim);
        set_up(&mut c);
        let nominals = row(&o);
        let (points, _) = scan(&mut c, &nominals);
        let bad: Vec<usize> = (0..points.len()).filter(|k| points[*k].is_bad()).collect();
        assert_eq!(bad, vec![4, 5, 6]);
        assert_eq!(sim.stats().misses, 3);
        let (half, errors) = scan(&mut c, &nominals);
        assert_eq!(half.len(), nominals.len() / 2);
        assert!(matches!(&errors[..], [Reply::Error(e)] if e.code == 2001 && e.severity == 2));
        // A motion before ClearAllErrors is refused.
        assert!(
            matches!(&c.call(&scan_on_curve(&nominals))[..], [Reply::Error(e)] if e.code == 514)
        );
    }

    #[test]
    fn a_server_refusing_scanning_answers_each_scan_command_with_its_code() {
        for code in [501, 2002] {
            let (sim, _) = sim(
                ScanOptions {
                    refuse: Some(code),
                    ..ScanOptions::default()
                },
                IppFaults::default(),
            );
            let mut c = Client::connect(&sim);
            assert_eq!(c.call("StartSession()"), vec![]);
            let r = c.call(&ScanFormat::full().command());
            assert!(
                matches!(&r[..], [Reply::Error(e)] if e.code == code),
                "{r:?}"
            );
        }
    }

    #[test]
    fn touch_costs_more_machine_time_than_a_scan_of_the_same_row() {
        let (sim, o) = sim(ScanOptions::default(), IppFaults::default());
        let mut c = Client::connect(&sim);
        set_up(&mut c);
        let nominals = row(&o);
        // Pass 1 brings the probe from home to the row; passes 2 and 3
        // start there.
        let (p, n) = nominals[0];
        let above = [0, 1, 2].map(|a| p[a] + 3.0 * n[a]);
        assert_eq!(c.call(&freeformd::protocol::ipp::go_to(above)), vec![]);
        assert_eq!(c.call("EndSession()"), vec![]);
        // A session resets the scan report and density.
        assert_eq!(c.call("StartSession()"), vec![]);
        assert_eq!(c.call(&ScanFormat::full().command()), vec![]);
        assert_eq!(c.call(&density_at_nominals()), vec![]);
        scan(&mut c, &nominals);
        assert_eq!(c.call("EndSession()"), vec![]);
        assert_eq!(c.call("StartSession()"), vec![]);
        for (p, n) in &nominals {
            let r = c.call(&freeformd::protocol::ipp::pt_meas(*p, *n));
            assert!(matches!(&r[..], [Reply::Data(_)]), "{r:?}");
        }
        assert_eq!(c.call("EndSession()"), vec![]);
        let t = sim.stats().machine_s;
        assert!(t[2] > 5.0 * t[1], "touch {} s, scan {} s", t[2], t[1]);
    }
}

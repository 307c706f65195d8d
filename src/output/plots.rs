//! Figures a person looks at, like the paper's figures 4–12: heat maps of the
//! residual and of the smooth and rough parts per cut-off, and an oblique
//! view of the measured surface coloured by its residual.
//!
//! What a metrologist expects of them, and why it is done so:
//! - The surface is developed onto millimetre axes (each node projected onto
//!   the patch's best-fit plane, x along the lattice's first direction) and
//!   drawn at equal aspect, so a 20 × 12 mm patch looks 20 × 12.
//! - One symmetric colour scale is shared by the residual and every smooth
//!   part of a grid, so smooth and residual compare by colour; the rough
//!   parts share a second, finer one (they would be a uniform white on the
//!   first), and each figure says which scale it uses.
//! - Titles name λc and the diffusion time t; a second line gives Sq, the
//!   evaluated nodes and the spacing. Grey is the boundary band left out of
//!   the parameters, with a legend saying so.
//! - Cells are padded by a fraction of a pixel, so that no white seams
//!   show between them on large lattices.
//!
//! PNG always, SVG when asked for (`[plots] svg`). Drawn with plotters.

use crate::pipeline::{FilterOutcome, Processed};
use crate::util::num::{sig, tick};
use crate::util::vec3::{cross, dot, normalise, sub};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Figure size in pixels.
pub const WIDTH: u32 = 900;
pub const HEIGHT: u32 = 640;
/// Height of the title block above the chart.
const HEAD: u32 = 76;
/// Width of the colour-bar column at the right.
const BAR: u32 = 150;
/// At most this many cells per heat map (a 900-pixel figure cannot show
/// more, and a million SVG rectangles help nobody).
const MAX_CELLS: f64 = 60_000.0;
/// At most this many quadrilaterals in the 3D view.
const MAX_QUADS: f64 = 15_000.0;
const GREY: RGBColor = RGBColor(190, 190, 190);

static FONT: OnceLock<Result<(), String>> = OnceLock::new();

/// Registers the label font once per process.
fn ensure_font(path: &Path) -> Result<(), String> {
    FONT.get_or_init(|| {
        let bytes = std::fs::read(path)
            .map_err(|e| format!("cannot read the plot font {}: {e}", path.display()))?;
        // plotters keeps registered fonts for the life of the process.
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("{} is not a usable TrueType font", path.display()))
    })
    .clone()
}

/// Text for the figure titles, and which formats to write.
#[derive(Clone, Debug)]
pub(crate) struct Labels {
    pub instrument: String,
    pub grid: String,
    pub verdict: String,
    /// Write an SVG beside every PNG.
    pub svg: bool,
}

/// The patch's best-fit plane: centroid and orthonormal axes (e1 along the
/// lattice's first direction, e2 along its second, n the normal).
#[derive(Clone, Copy, Debug)]
struct Frame {
    c: [f64; 3],
    e1: [f64; 3],
    e2: [f64; 3],
    n: [f64; 3],
}

impl Frame {
    /// The least-squares plane through the reference surface's foot points
    /// (normal: the covariance's smallest eigenvector), with e1 the
    /// direction from the first to the last lattice column in that plane.
    fn of(p: &Processed) -> Frame {
        let pts: Vec<[f64; 3]> = p.fit.feet.iter().map(|f| f.point).collect();
        let m = pts.len().max(1) as f64;
        let c = pts.iter().fold([0.0; 3], |s, q| {
            [s[0] + q[0] / m, s[1] + q[1] / m, s[2] + q[2] / m]
        });
        let mut cov = nalgebra::Matrix3::<f64>::zeros();
        for q in &pts {
            let d = nalgebra::Vector3::from(sub(*q, c));
            cov += d * d.transpose();
        }
        let eig = nalgebra::SymmetricEigen::new(cov);
        let k = eig.eigenvalues.imin();
        let mut n = [
            eig.eigenvectors[(0, k)],
            eig.eigenvectors[(1, k)],
            eig.eigenvectors[(2, k)],
        ];
        let along = |axis: usize| -> [f64; 3] {
            let key = |&(i, j): &(usize, usize)| if axis == 0 { i } else { j };
            let (lo, hi) = p
                .nodes
                .iter()
                .map(key)
                .fold((usize::MAX, 0), |(a, b), x| (a.min(x), b.max(x)));
            let mean_at = |want: usize| {
                let sel: Vec<[f64; 3]> = p
                    .nodes
                    .iter()
                    .zip(&pts)
                    .filter(|(ij, _)| key(ij) == want)
                    .map(|(_, q)| *q)
                    .collect();
                let w = sel.len().max(1) as f64;
                sel.iter().fold([0.0; 3], |s, q| {
                    [s[0] + q[0] / w, s[1] + q[1] / w, s[2] + q[2] / w]
                })
            };
            sub(mean_at(hi), mean_at(lo))
        };
        let d1 = along(0);
        let in_plane = |d: [f64; 3], n: [f64; 3]| {
            sub(d, {
                let t = dot(d, n);
                [n[0] * t, n[1] * t, n[2] * t]
            })
        };
        let e1 = normalise(in_plane(d1, n)).unwrap_or([1.0, 0.0, 0.0]);
        let mut e2 = normalise(cross(n, e1)).unwrap_or([0.0, 1.0, 0.0]);
        if dot(e2, along(1)) < 0.0 {
            e2 = [-e2[0], -e2[1], -e2[2]];
            n = [-n[0], -n[1], -n[2]];
        }
        Frame { c, e1, e2, n }
    }

    /// (x, y, height) of `q` in the frame, mm.
    fn local(&self, q: [f64; 3]) -> [f64; 3] {
        let d = sub(q, self.c);
        [dot(d, self.e1), dot(d, self.e2), dot(d, self.n)]
    }
}

/// Node positions on the developed lattice: `(x, y)` mm per measured node.
fn developed(p: &Processed, frame: &Frame) -> Vec<(f64, f64)> {
    let xy: Vec<(f64, f64)> = p
        .fit
        .feet
        .iter()
        .map(|f| {
            let l = frame.local(f.point);
            (l[0], l[1])
        })
        .collect();
    // Shift to start at (0, 0): the axes read as distances on the part.
    let x0 = xy.iter().map(|a| a.0).fold(f64::INFINITY, f64::min);
    let y0 = xy.iter().map(|a| a.1).fold(f64::INFINITY, f64::min);
    xy.into_iter().map(|(x, y)| (x - x0, y - y0)).collect()
}

/// Which colour scale a figure uses.
#[derive(Clone, Copy, Debug, PartialEq)]
enum ScaleKind {
    /// Shared by the residual, the smooth parts and the 3D view.
    Residual,
    /// Shared by the rough parts.
    Rough,
}

/// One heat map: a value per measured node (`None` = greyed).
struct Field {
    name: String,
    title: String,
    /// Second title line: Sq, evaluated nodes, spacing.
    note: String,
    values: Vec<Option<f64>>,
    scale: ScaleKind,
    /// The excluded band's width, when part of the figure is greyed.
    band_mm: Option<f64>,
}

/// Both colour scales of a grid (half-ranges, mm).
#[derive(Clone, Copy, Debug)]
struct Scales {
    residual: f64,
    rough: f64,
}

/// The share of a family's values inside its colour scale: one spike (dust,
/// a probe glitch) must not turn the whole figure white; what lies beyond
/// is drawn in the end colour.
const SCALE_QUANTILE: f64 = 0.995;

impl Scales {
    fn of(fields: &[Field]) -> Scales {
        let quantile = |kind: ScaleKind| {
            let mut mags: Vec<f64> = fields
                .iter()
                .filter(|f| f.scale == kind)
                .flat_map(|f| f.values.iter().flatten().map(|v| v.abs()))
                .filter(|v| v.is_finite())
                .collect();
            if mags.is_empty() {
                return 1e-12;
            }
            let k = ((mags.len() - 1) as f64 * SCALE_QUANTILE).round() as usize;
            let (_, q, _) = mags.select_nth_unstable_by(k, f64::total_cmp);
            q.max(1e-12)
        };
        Scales {
            residual: quantile(ScaleKind::Residual),
            rough: quantile(ScaleKind::Rough),
        }
    }

    fn get(&self, kind: ScaleKind) -> f64 {
        match kind {
            ScaleKind::Residual => self.residual,
            ScaleKind::Rough => self.rough,
        }
    }

    /// What a figure says of its scale.
    fn caption(&self, kind: ScaleKind) -> String {
        match kind {
            ScaleKind::Residual => format!(
                "colour scale ±{} µm, shared by the residual and smooth figures of this grid \
                 (99.5 % of values inside)",
                sig(self.residual * 1e3, 3)
            ),
            ScaleKind::Rough => format!(
                "colour scale ±{} µm, shared by the rough figures of this grid (the residual's: \
                 ±{} µm; 99.5 % of values inside)",
                sig(self.rough * 1e3, 3),
                sig(self.residual * 1e3, 3)
            ),
        }
    }
}

/// Blue–white–red, for signed heights; `t` in [-1, 1].
fn diverging(t: f64) -> RGBColor {
    let t = t.clamp(-1.0, 1.0);
    let (r, g, b) = if t < 0.0 {
        let a = -t;
        (1.0 - 0.8 * a, 1.0 - 0.7 * a, 1.0)
    } else {
        (1.0, 1.0 - 0.75 * t, 1.0 - 0.85 * t)
    };
    RGBColor((r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8)
}

type Err = String;

fn err<E: std::fmt::Display>(e: E) -> Err {
    e.to_string()
}

/// Title and note (one or two lines) at the top of a figure; returns the
/// area below.
fn head<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    note: &str,
) -> Result<DrawingArea<DB, Shift>, Err>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(err)?;
    let (top, rest) = root.split_vertically(HEAD);
    let style = |size| TextStyle::from(("sans-serif", size).into_font()).color(&BLACK);
    top.draw_text(title, &style(19), (14, 8)).map_err(err)?;
    for (k, line) in note.split('\n').enumerate() {
        top.draw_text(line, &style(14), (14, 34 + 19 * k as i32))
            .map_err(err)?;
    }
    Ok(rest)
}

/// Margins that give a chart of `x` by `y` mm equal scales on `area`
/// (after the label areas): (left, right, top, bottom) in pixels.
fn equal_aspect(area: (u32, u32), labels: (u32, u32), x: f64, y: f64) -> (u32, u32, u32, u32) {
    let pad = 10.0;
    let aw = (area.0 as f64 - labels.0 as f64 - 2.0 * pad).max(10.0);
    let ah = (area.1 as f64 - labels.1 as f64 - 2.0 * pad).max(10.0);
    let s = (aw / x.max(1e-9)).min(ah / y.max(1e-9));
    let ex = ((aw - s * x) / 2.0).max(0.0);
    let ey = ((ah - s * y) / 2.0).max(0.0);
    let (ex, ey) = (ex as u32 + pad as u32, ey as u32 + pad as u32);
    (ex, ex, ey, ey)
}

/// `margins` widened so that a plotting area of `got` pixels gets the
/// aspect `want` (width over height).
fn trim_to_aspect(
    margins: (u32, u32, u32, u32),
    got: (u32, u32),
    want: f64,
) -> (u32, u32, u32, u32) {
    let (l, r, t, b) = margins;
    let (w, h) = (got.0 as f64, got.1 as f64);
    if w > want * h {
        let extra = ((w - want * h) / 2.0).round() as u32;
        (l + extra, r + extra, t, b)
    } else {
        let extra = ((h - w / want) / 2.0).round() as u32;
        (l, r, t + extra, b + extra)
    }
}

fn draw_map<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    f: &Field,
    xy: &[(f64, f64)],
    p: &Processed,
    scales: &Scales,
) -> Result<(), Err>
where
    DB::ErrorType: 'static,
{
    let note = format!("{}\n{}", f.note, scales.caption(f.scale));
    let body = head(root, &f.title, &note)?;
    let (main, bar) = body.split_horizontally(WIDTH - BAR);
    // Half a cell beyond the outer nodes, so the edge cells are whole.
    let half = (p.median_spacing_mm / 2.0).max(0.0);
    let xmax = xy.iter().map(|a| a.0).fold(0.0f64, f64::max).max(1e-9) + half;
    let ymax = xy.iter().map(|a| a.1).fold(0.0f64, f64::max).max(1e-9) + half;
    let labels = (58, 44);
    let (xr, yr) = (xmax + half, ymax + half);
    let build = |(l, r, t, b): (u32, u32, u32, u32)| {
        ChartBuilder::on(&main)
            .margin_left(l)
            .margin_right(r)
            .margin_top(t)
            .margin_bottom(b)
            .x_label_area_size(labels.1)
            .y_label_area_size(labels.0)
            .build_cartesian_2d(-half..xmax, -half..ymax)
            .map_err(err)
    };
    let margins = equal_aspect(main.dim_in_pixel(), labels, xr, yr);
    // The plotting area plotters makes of those margins can differ by a
    // few pixels (axis lines, rounding): measure it and correct once.
    let (pw, ph) = build(margins)?.plotting_area().dim_in_pixel();
    let mut chart = build(trim_to_aspect(margins, (pw, ph), xr / yr))?;
    chart
        .configure_mesh()
        .disable_mesh()
        .label_style(("sans-serif", 14))
        .x_label_formatter(&|x| tick(*x, 2))
        .y_label_formatter(&|y| tick(*y, 2))
        .x_desc("x on the best-fit plane (mm)")
        .y_desc("y (mm)")
        .draw()
        .map_err(err)?;
    let scale = scales.get(f.scale);
    let px_mm = chart.plotting_area().dim_in_pixel().0 as f64 / (xmax + half);
    let cells = cells(f, xy, p, scale, 0.6 / px_mm);
    chart
        .draw_series(
            cells
                .into_iter()
                .map(|(c, col)| Rectangle::new(c, col.filled())),
        )
        .map_err(err)?;
    colour_bar(&bar, scale * 1e3, f.band_mm)?;
    root.present().map_err(err)?;
    Ok(())
}

/// One coloured cell per drawn node, between the midpoints to its lattice
/// neighbours, padded by `pad` mm on every side against seams.
fn cells(
    f: &Field,
    xy: &[(f64, f64)],
    p: &Processed,
    scale: f64,
    pad: f64,
) -> Vec<([(f64, f64); 2], RGBColor)> {
    let nv = p.nodes.iter().map(|n| n.1).max().map_or(1, |m| m + 1);
    let nu = p.nodes.iter().map(|n| n.0).max().map_or(1, |m| m + 1);
    let mut at = vec![None; nu * nv];
    for (k, &(i, j)) in p.nodes.iter().enumerate() {
        at[i * nv + j] = Some(xy[k]);
    }
    let coord = |i: isize, j: isize| -> Option<(f64, f64)> {
        if i < 0 || j < 0 || i as usize >= nu || j as usize >= nv {
            return None;
        }
        at[i as usize * nv + j as usize]
    };
    let step = ((p.nodes.len() as f64 / MAX_CELLS).sqrt().ceil() as usize).max(1);
    let st = step as isize;
    let comp = |a: (f64, f64), axis: usize| if axis == 0 { a.0 } else { a.1 };
    let half = |a: Option<(f64, f64)>, b: Option<(f64, f64)>, axis: usize, own: f64| match (a, b) {
        (Some(a), _) => (own + comp(a, axis)) / 2.0,
        (None, Some(b)) => own - (comp(b, axis) - own) / 2.0,
        (None, None) => own,
    };
    p.nodes
        .iter()
        .enumerate()
        .filter(|(_, &(i, j))| i % step == 0 && j % step == 0)
        .map(|(k, &(i, j))| {
            let (i, j) = (i as isize, j as isize);
            let (x, y) = xy[k];
            let x0 = half(coord(i - st, j), coord(i + st, j), 0, x);
            let x1 = half(coord(i + st, j), coord(i - st, j), 0, x);
            let y0 = half(coord(i, j - st), coord(i, j + st), 1, y);
            let y1 = half(coord(i, j + st), coord(i, j - st), 1, y);
            let color = f.values[k].map_or(GREY, |v| diverging(v / scale));
            (
                [
                    (x0.min(x1) - pad, y0.min(y1) - pad),
                    (x0.max(x1) + pad, y0.max(y1) + pad),
                ],
                color,
            )
        })
        .collect()
}

/// The colour bar, ±`um` µm, and under it the legend of the grey band.
fn colour_bar<DB: DrawingBackend>(
    bar: &DrawingArea<DB, Shift>,
    um: f64,
    band_mm: Option<f64>,
) -> Result<(), Err>
where
    DB::ErrorType: 'static,
{
    let (_, h) = bar.dim_in_pixel();
    let (scale_area, legend) = bar.split_vertically(h.saturating_sub(70));
    let mut cb = ChartBuilder::on(&scale_area)
        .margin_top(30)
        .margin_bottom(20)
        .margin_right(14)
        .y_label_area_size(70)
        .caption("µm", ("sans-serif", 16))
        .build_cartesian_2d(0.0..1.0, -um..um)
        .map_err(err)?;
    let decimals = (2 - um.log10().floor() as i32).clamp(0, 6) as usize;
    cb.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_label_style(("sans-serif", 14))
        .y_label_formatter(&|y| tick(*y, decimals))
        .draw()
        .map_err(err)?;
    let steps = 100;
    cb.draw_series((0..steps).map(|s| {
        let a = -um + 2.0 * um * s as f64 / steps as f64;
        let b = -um + 2.0 * um * (s + 1) as f64 / steps as f64;
        Rectangle::new(
            [(0.0, a), (1.0, b)],
            diverging((a + b) / (2.0 * um)).filled(),
        )
    }))
    .map_err(err)?;
    if let Some(w) = band_mm {
        legend
            .draw(&Rectangle::new([(12, 6), (30, 24)], GREY.filled()))
            .map_err(err)?;
        let style = TextStyle::from(("sans-serif", 13).into_font()).color(&BLACK);
        legend
            .draw_text("not evaluated:", &style, (36, 6))
            .map_err(err)?;
        let line = format!("edge band {} mm", sig(w, 3));
        legend.draw_text(&line, &style, (36, 24)).map_err(err)?;
    }
    Ok(())
}

/// The oblique view: the measured surface (equal scales, no exaggeration)
/// seen from 30° above, 35° round, as quadrilaterals coloured by the
/// residual and painted back to front.
fn draw_3d<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    p: &Processed,
    frame: &Frame,
    scales: &Scales,
) -> Result<(), Err>
where
    DB::ErrorType: 'static,
{
    let note = format!(
        "measured points at true scale, seen from 30° above the best-fit plane\n{}",
        scales.caption(ScaleKind::Residual)
    );
    let body = head(root, title, &note)?;
    let (main, bar) = body.split_horizontally(WIDTH - BAR);
    let quads = quads(p, frame, scales.residual);
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for (corners, _, _) in &quads {
        for &(x, y) in corners {
            (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
        }
    }
    if quads.is_empty() {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    let (l, r, t, b) = equal_aspect(main.dim_in_pixel(), (0, 0), x1 - x0, y1 - y0);
    let mut chart = ChartBuilder::on(&main)
        .margin_left(l)
        .margin_right(r)
        .margin_top(t)
        .margin_bottom(b)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(err)?;
    chart
        .draw_series(
            quads
                .into_iter()
                .map(|(c, col, _)| Polygon::new(c.to_vec(), col.filled())),
        )
        .map_err(err)?;
    colour_bar(&bar, scales.residual * 1e3, None)?;
    root.present().map_err(err)?;
    Ok(())
}

type Quad = ([(f64, f64); 4], RGBColor, f64);

/// Screen quadrilaterals of the lattice (every `step`-th node), sorted
/// far to near.
fn quads(p: &Processed, frame: &Frame, scale: f64) -> Vec<Quad> {
    let nv = p.nodes.iter().map(|n| n.1).max().map_or(1, |m| m + 1);
    let nu = p.nodes.iter().map(|n| n.0).max().map_or(1, |m| m + 1);
    let (az, el) = (35f64.to_radians(), 30f64.to_radians());
    let mut at: Vec<Option<([f64; 3], f64)>> = vec![None; nu * nv];
    for (k, &(i, j)) in p.nodes.iter().enumerate() {
        let [x, y, z] = frame.local(p.points[k]);
        let (xr, yr) = (x * az.cos() - y * az.sin(), x * az.sin() + y * az.cos());
        // Screen x, screen y, depth (larger = farther from the viewer).
        let screen = [
            xr,
            yr * el.sin() + z * el.cos(),
            yr * el.cos() - z * el.sin(),
        ];
        at[i * nv + j] = Some((screen, p.fit.feet[k].residual));
    }
    let step = ((p.nodes.len() as f64 / MAX_QUADS).sqrt().ceil() as usize).max(1);
    let get = |i: usize, j: usize| {
        if i < nu && j < nv {
            at[i * nv + j]
        } else {
            None
        }
    };
    let mut out: Vec<Quad> = Vec::new();
    for i in (0..nu).step_by(step) {
        for j in (0..nv).step_by(step) {
            let corners = [
                get(i, j),
                get(i + step, j),
                get(i + step, j + step),
                get(i, j + step),
            ];
            let [Some(a), Some(b), Some(c), Some(d)] = corners else {
                continue;
            };
            let r = (a.1 + b.1 + c.1 + d.1) / 4.0;
            let depth = (a.0[2] + b.0[2] + c.0[2] + d.0[2]) / 4.0;
            let xy = |q: ([f64; 3], f64)| (q.0[0], q.0[1]);
            out.push((
                [xy(a), xy(b), xy(c), xy(d)],
                shade(diverging(r / scale), a.0, b.0, d.0),
                depth,
            ));
        }
    }
    out.sort_by(|a, b| b.2.total_cmp(&a.2));
    out
}

/// The residual colour darkened a little by the facet's slope towards the
/// viewer, so that the form reads as a shape and not as a flat map.
fn shade(c: RGBColor, a: [f64; 3], b: [f64; 3], d: [f64; 3]) -> RGBColor {
    // In screen space (x, y, depth) the facet's normal; lit from the viewer.
    let n = normalise(cross(sub(b, a), sub(d, a))).unwrap_or([0.0, 0.0, 1.0]);
    let light = 0.7 + 0.3 * n[2].abs();
    let f = |v: u8| (v as f64 * light) as u8;
    RGBColor(f(c.0), f(c.1), f(c.2))
}

/// The Sq of a figure's family as its note says it, µm.
fn sq_note(label: &str, sq_mm: Option<f64>, evaluated: usize, spacing: f64) -> String {
    let sq = sq_mm.map_or("not evaluated".into(), |s| {
        format!("{} µm", sig(s * 1e3, 3))
    });
    format!(
        "{label} Sq {sq} · {evaluated} nodes evaluated · spacing {} mm",
        sig(spacing, 3)
    )
}

/// The heat maps of one grid: residual, then smooth and rough per cut-off.
fn fields(p: &Processed, head: &str) -> Vec<Field> {
    let rms = (p
        .fit
        .feet
        .iter()
        .map(|f| f.residual * f.residual)
        .sum::<f64>()
        / p.fit.feet.len().max(1) as f64)
        .sqrt();
    let mut fields = vec![Field {
        name: "residual".into(),
        title: format!("{head}: residual from the reference surface"),
        note: sq_note("RMS", Some(rms), p.nodes.len(), p.median_spacing_mm)
            .replace("RMS Sq", "RMS"),
        values: p.fit.feet.iter().map(|f| Some(f.residual)).collect(),
        scale: ScaleKind::Residual,
        band_mm: None,
    }];
    for f in &p.filters {
        fields.extend(cutoff_fields(p, f, head));
    }
    fields
}

fn cutoff_fields(p: &Processed, f: &FilterOutcome, head: &str) -> [Field; 2] {
    let l = super::report::cutoff_label(f.cutoff_mm);
    let t = format!("t = {} mm²", sig(f.time, 3));
    // Greyed: not interior, or inside the band the parameters leave out.
    let shown: Vec<Option<f64>> = (0..f.smooth.len())
        .map(|k| p.waviness_at(f, k).filter(|_| f.evaluated[k]))
        .collect();
    let rough: Vec<Option<f64>> = (0..shown.len())
        .map(|k| shown[k].and_then(|_| p.rough_at(f, k)))
        .collect();
    let spacing = p.median_spacing_mm;
    [
        Field {
            name: format!("smooth_{l}"),
            title: format!(
                "{head}: waviness, band λc {l} … λf {} mm, {t}",
                super::report::cutoff_label(f.waviness_band_mm[1])
            ),
            note: sq_note(
                "waviness",
                f.waviness.as_ref().map(|w| w.Sq),
                f.evaluated_points,
                spacing,
            ),
            values: shown,
            scale: ScaleKind::Residual,
            band_mm: Some(f.margin_mm),
        },
        Field {
            name: format!("rough_{l}"),
            title: format!("{head}: rough part (roughness), λc {l} mm, {t}"),
            note: sq_note(
                "roughness",
                f.roughness.as_ref().map(|r| r.Sq),
                f.evaluated_points,
                spacing,
            ),
            values: rough,
            scale: ScaleKind::Rough,
            band_mm: Some(f.margin_mm),
        },
    ]
}

/// Writes `residual`, `smooth_λ` / `rough_λ` per cut-off and `surface_3d`
/// into `dir`. Returns the files written.
pub(crate) fn write_plots(
    dir: &Path,
    p: &Processed,
    labels: &Labels,
    font: &Path,
) -> Result<Vec<PathBuf>, String> {
    ensure_font(font)?;
    let head = format!(
        "{} grid {} [{}]",
        labels.instrument, labels.grid, labels.verdict
    );
    let frame = Frame::of(p);
    let xy = developed(p, &frame);
    let fields = fields(p, &head);
    let scales = Scales::of(&fields);
    // One figure per task: at 10⁶ nodes each takes a tenth of a second or
    // more, and nothing is shared but what they read.
    let (maps, surface) = rayon::join(
        || {
            use rayon::prelude::*;
            fields
                .par_iter()
                .map(|f| write_map(dir, f, &xy, p, &scales, labels.svg))
                .collect::<Vec<_>>()
        },
        || write_3d(dir, &head, p, &frame, &scales, labels.svg),
    );
    let mut written = Vec::new();
    for map in maps {
        written.extend(map?);
    }
    written.extend(surface?);
    Ok(written)
}

/// `surface_3d.png` (and `.svg` with `svg`).
fn write_3d(
    dir: &Path,
    head: &str,
    p: &Processed,
    frame: &Frame,
    scales: &Scales,
    svg: bool,
) -> Result<Vec<PathBuf>, Err> {
    let title = format!("{head}: measured surface coloured by residual");
    let png = dir.join("surface_3d.png");
    draw_3d(
        &BitMapBackend::new(&png, (WIDTH, HEIGHT)).into_drawing_area(),
        &title,
        p,
        frame,
        scales,
    )?;
    let mut written = vec![png];
    if svg {
        let path = dir.join("surface_3d.svg");
        draw_3d(
            &SVGBackend::new(&path, (WIDTH, HEIGHT)).into_drawing_area(),
            &title,
            p,
            frame,
            scales,
        )?;
        written.push(path);
    }
    Ok(written)
}

fn write_map(
    dir: &Path,
    f: &Field,
    xy: &[(f64, f64)],
    p: &Processed,
    scales: &Scales,
    svg: bool,
) -> Result<Vec<PathBuf>, Err> {
    let png = dir.join(format!("{}.png", f.name));
    draw_map(
        &BitMapBackend::new(&png, (WIDTH, HEIGHT)).into_drawing_area(),
        f,
        xy,
        p,
        scales,
    )?;
    let mut written = vec![png];
    if svg {
        let path = dir.join(format!("{}.svg", f.name));
        draw_map(
            &SVGBackend::new(&path, (WIDTH, HEIGHT)).into_drawing_area(),
            f,
            xy,
            p,
            scales,
        )?;
        written.push(path);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::{process, ProcessSettings};
    use crate::scan::Scan;
    use crate::surface::fit::{ControlPoints, FitSettings};

    /// A 10 × 5 mm plane lattice (21 × 11 nodes) tilted 30° about x and
    /// turned 20° about z, with a gentle texture so that it fits and
    /// filters like a part.
    fn tilted_plane() -> Processed {
        let (nu, nv, h) = (21, 11, 0.5);
        let (a, b) = (30f64.to_radians(), 20f64.to_radians());
        let mut scan = Scan::new(nu, nv);
        for i in 0..nu {
            for j in 0..nv {
                let (x, y) = (i as f64 * h, j as f64 * h);
                let z = 1e-4 * (x * 2.1).sin() * (y * 1.7).cos();
                let (y1, z1) = (y * a.cos() - z * a.sin(), y * a.sin() + z * a.cos());
                let (x2, y2) = (x * b.cos() - y1 * b.sin(), x * b.sin() + y1 * b.cos());
                scan.set(i, j, [x2 + 5.0, y2 - 3.0, z1 + 40.0]);
            }
        }
        let mut settings = ProcessSettings {
            fit: FitSettings {
                degree: (1, 1),
                control_points: ControlPoints::Explicit(2, 2),
                ..FitSettings::default()
            },
            ..ProcessSettings::default()
        };
        settings.filter.cutoffs_mm = vec![4.0];
        process(&scan, &settings).expect("a tilted plane processes")
    }

    #[test]
    fn a_tilted_plane_develops_onto_millimetre_axes_at_its_true_size() {
        let p = tilted_plane();
        let xy = developed(&p, &Frame::of(&p));
        let extent = |f: fn(&(f64, f64)) -> f64| {
            let v: Vec<f64> = xy.iter().map(f).collect();
            v.iter().cloned().fold(f64::MIN, f64::max) - v.iter().cloned().fold(f64::MAX, f64::min)
        };
        // A plane develops isometrically: the extents are the lattice's
        // 10 and 5 mm up to the texture's 0.1 µm tilt of the best-fit plane.
        assert!((extent(|a| a.0) - 10.0).abs() < 1e-6, "{}", extent(|a| a.0));
        assert!((extent(|a| a.1) - 5.0).abs() < 1e-6, "{}", extent(|a| a.1));
        // x follows the lattice's first direction, y its second.
        let first = xy[0];
        let along_i = xy[p.nodes.iter().position(|&n| n == (20, 0)).unwrap()];
        assert!((along_i.0 - first.0 - 10.0).abs() < 1e-6 && (along_i.1 - first.1).abs() < 1e-6);
    }

    #[test]
    fn a_heat_map_has_equal_aspect_and_no_seams_between_cells() {
        ensure_font(Path::new(crate::config::DEFAULT_FONT)).expect("DejaVu Sans installed");
        let p = tilted_plane();
        let xy = developed(&p, &Frame::of(&p));
        let field = Field {
            name: "uniform".into(),
            title: "uniform".into(),
            note: "a\nb".into(),
            values: vec![Some(1.0); p.nodes.len()],
            scale: ScaleKind::Residual,
            band_mm: None,
        };
        let scales = Scales {
            residual: 1.0,
            rough: 1.0,
        };
        let mut buf = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut buf, (WIDTH, HEIGHT)).into_drawing_area();
            draw_map(&root, &field, &xy, &p, &scales).unwrap();
        }
        let red = diverging(1.0);
        let is_red = |x: u32, y: u32| {
            let k = ((y * WIDTH + x) * 3) as usize;
            buf[k..k + 3] == [red.0, red.1, red.2]
        };
        // The map's pixels: the colour bar (right of WIDTH - BAR) has the
        // same red only at its end, so look left of it.
        let (mut x0, mut x1, mut y0, mut y1) = (u32::MAX, 0, u32::MAX, 0);
        for y in 0..HEIGHT {
            for x in 0..WIDTH - BAR {
                if is_red(x, y) {
                    (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
                }
            }
        }
        let (w, h) = ((x1 - x0 + 1) as f64, (y1 - y0 + 1) as f64);
        // 10 × 5 mm plus half a cell (0.25 mm) each side: 10.5 × 5.5 mm,
        // at equal scales within the 3 pixels that rounding the margins and
        // the axis lines take.
        let expected = 10.5 / 5.5;
        assert!((w - expected * h).abs() <= 3.0, "{w} x {h} px");
        let holes = (y0 + 1..y1)
            .flat_map(|y| (x0 + 1..x1).map(move |x| (x, y)))
            .filter(|&(x, y)| !is_red(x, y))
            .count();
        assert_eq!(holes, 0, "pixels between cells not painted");
    }

    #[test]
    fn the_colour_scale_is_shared_by_residual_and_smooth_and_ignores_a_spike() {
        let field = |scale, values: Vec<f64>| Field {
            name: String::new(),
            title: String::new(),
            note: String::new(),
            values: values.into_iter().map(Some).collect(),
            scale,
            band_mm: None,
        };
        let mut residual: Vec<f64> = (0..1000).map(|k| (k % 10) as f64 * 0.1).collect();
        residual[3] = 50.0; // one spike
        let smooth: Vec<f64> = (0..1000).map(|k| -((k % 5) as f64) * 0.3).collect();
        let rough: Vec<f64> = (0..1000).map(|k| (k % 3) as f64 * 0.01).collect();
        let s = Scales::of(&[
            field(ScaleKind::Residual, residual),
            field(ScaleKind::Residual, smooth),
            field(ScaleKind::Rough, rough),
        ]);
        // The residual and smooth figures share one scale (the smooth part's
        // 1.2 is the largest after the spike), the rough ones their own.
        assert_eq!(s.residual, 1.2);
        assert_eq!(s.rough, 0.02);
    }
}

//! Areal texture parameters on a freeform (ISO 25178-2 definitions with the
//! integrals replaced by sums weighted with the vertex areas of `M`).
//!
//! Every height parameter is taken about the area-weighted mean of the
//! evaluated region, as ISO 25178-2 defines them on a scale-limited surface
//! whose reference is its mean, and as established texture software
//! (surfalize, Gwyddion) computes them: `Sa = mean |z - z̄|`,
//! `Sq = sqrt(mean (z - z̄)²)`, `Sp = max z - z̄`, `Sv = z̄ - min z`,
//! `Sz = Sp + Sv`, `Ssk = mean (z - z̄)³ / Sq³`, `Sku = mean (z - z̄)⁴ / Sq⁴`.
//! Without the centring a residual offset of the region (its share of the
//! form error, or waviness left near the boundary) would enter Sp, Sv and
//! the odd moment Ssk and make them disagree with every other implementation.
//! Sv is reported as a positive depth.
//!
//! Beyond heights: Sdq and Sdr from the gradient on the mesh's triangles
//! ([`slope`]), the material ratio curve and what ISO 25178-2 reads from it
//! (Sk family by the ISO 13565-2 method, Sxp, the volumes, Smr(c), Smc(p);
//! [`material`]). docs/metrology.md has every formula and threshold.

pub mod material;
pub mod slope;

pub use material::{CoreParameters, MaterialCurve};
use serde::{Deserialize, Serialize};
pub use slope::{slopes, Facets, Slopes};

/// The areal parameters of one component over its evaluated region, about
/// the region's area-weighted mean. Heights in mm, Ssk, Sku and Sdq
/// dimensionless, Sdr and material ratios in %, volumes in mm³/mm²
/// ([`Parameter::unit`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[allow(non_snake_case)]
pub struct ArealParameters {
    pub Sa: f64,
    pub Sq: f64,
    pub Sp: f64,
    pub Sv: f64,
    pub Sz: f64,
    pub Ssk: f64,
    pub Sku: f64,
    // The rest is absent (read as NaN) from results written before it existed.
    /// Root mean square gradient on the reference surface.
    #[serde(default = "absent")]
    pub Sdq: f64,
    /// Developed interfacial area ratio, %.
    #[serde(default = "absent")]
    pub Sdr: f64,
    /// Core height of the material ratio curve (ISO 13565-2 method), mm.
    #[serde(default = "absent")]
    pub Sk: f64,
    /// Reduced peak height, mm.
    #[serde(default = "absent")]
    pub Spk: f64,
    /// Reduced dale depth, mm.
    #[serde(default = "absent")]
    pub Svk: f64,
    /// Material ratio separating the peaks from the core, %.
    #[serde(default = "absent")]
    pub Smr1: f64,
    /// Material ratio separating the core from the dales, %.
    #[serde(default = "absent")]
    pub Smr2: f64,
    /// Height difference between the material ratios p and q of
    /// [`ParameterSettings::sxp_percent`] (2.5 % and 50 %), mm.
    #[serde(default = "absent")]
    pub Sxp: f64,
    /// Peak material volume Vm(p), p of [`ParameterSettings::volume_percent`]
    /// (10 %), mm³/mm².
    #[serde(default = "absent")]
    pub Vmp: f64,
    /// Core material volume Vm(q) − Vm(p) (80 %, 10 %), mm³/mm².
    #[serde(default = "absent")]
    pub Vmc: f64,
    /// Core void volume Vv(p) − Vv(q) (10 %, 80 %), mm³/mm².
    #[serde(default = "absent")]
    pub Vvc: f64,
    /// Dale void volume Vv(q) (80 %), mm³/mm².
    #[serde(default = "absent")]
    pub Vvv: f64,
    /// Smr(c) at each configured height c above the mean.
    #[serde(rename = "Smr(c)", default)]
    pub Smr_c: Vec<RatioAtHeight>,
    /// Smc(p) at each configured material ratio p.
    #[serde(rename = "Smc(p)", default)]
    pub Smc_p: Vec<HeightAtRatio>,
}

fn absent() -> f64 {
    f64::NAN
}

/// One Smr(c): the material ratio (%) at height `c_mm` above the mean.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RatioAtHeight {
    pub(crate) c_mm: f64,
    pub percent: f64,
}

/// One Smc(p): the height (mm, above the mean) at material ratio `p_percent`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeightAtRatio {
    pub(crate) p_percent: f64,
    pub mm: f64,
}

/// Where the parameters of the material ratio curve are read (`[parameters]`).
#[derive(Clone, Debug, PartialEq)]
pub struct ParameterSettings {
    /// Heights c (mm above the mean) of the reported Smr(c).
    pub smr_heights_mm: Vec<f64>,
    /// Material ratios p (%) of the reported Smc(p).
    pub smc_ratios_percent: Vec<f64>,
    /// p and q of Sxp = Smc(p) − Smc(q), % (ISO 25178-3: 2.5 and 50).
    pub sxp_percent: [f64; 2],
    /// p and q of the volume parameters, % (ISO 25178-3: 10 and 80).
    pub volume_percent: [f64; 2],
}

impl Default for ParameterSettings {
    fn default() -> Self {
        ParameterSettings {
            smr_heights_mm: vec![0.0],
            smc_ratios_percent: vec![10.0, 80.0],
            sxp_percent: [2.5, 50.0],
            volume_percent: [10.0, 80.0],
        }
    }
}

crate::closed_set! {
    /// One of the areal parameters with a single value, by name (the
    /// ISO 25178-2 symbol). Smr(c) and Smc(p) are lists and not among them.
    /// `Parameter::ALL` (the order result.json lists them) is generated with
    /// the enum: a new parameter cannot be left out of what iterates it.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
    pub enum Parameter {
        Sa,
        Sq,
        Sp,
        Sv,
        Sz,
        Ssk,
        Sku,
        Sdq,
        Sdr,
        Sk,
        Spk,
        Svk,
        Smr1,
        Smr2,
        Sxp,
        Vmp,
        Vmc,
        Vvc,
        Vvv,
    }
}

/// The unit a parameter is stored in (result.json, the summary, the
/// history, the DFQ and QIF) and the unit and scale people read it in (the
/// history's table and statistics, the web page, the terminal summary):
/// every consumer formats a parameter through [`Parameter::unit`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Unit {
    /// Stored in mm, shown in µm.
    Millimetre,
    /// A ratio of lengths (Ssk, Sku, Sdq).
    Dimensionless,
    Percent,
    /// Volume per unit area: stored in mm³/mm², shown in µm³/µm².
    CubicMillimetrePerSquareMillimetre,
}

impl Unit {
    /// Every unit.
    pub const ALL: [Unit; 4] = [
        Unit::Millimetre,
        Unit::Dimensionless,
        Unit::Percent,
        Unit::CubicMillimetrePerSquareMillimetre,
    ];

    /// The symbol of the stored value (`None`: dimensionless).
    pub fn symbol(self) -> Option<&'static str> {
        match self {
            Unit::Millimetre => Some("mm"),
            Unit::Dimensionless => None,
            Unit::Percent => Some("%"),
            Unit::CubicMillimetrePerSquareMillimetre => Some("mm³/mm²"),
        }
    }

    /// The symbol people read (`None`: dimensionless).
    pub fn shown_symbol(self) -> Option<&'static str> {
        match self {
            Unit::Millimetre => Some("µm"),
            Unit::Dimensionless => None,
            Unit::Percent => Some("%"),
            Unit::CubicMillimetrePerSquareMillimetre => Some("µm³/µm²"),
        }
    }

    /// The factor from the stored value to the shown one.
    pub fn shown_scale(self) -> f64 {
        match self {
            Unit::Millimetre | Unit::CubicMillimetrePerSquareMillimetre => 1e3,
            Unit::Dimensionless | Unit::Percent => 1.0,
        }
    }

    /// A stored value in the shown unit, four decimals, without the
    /// symbol (`-` for a value that is not finite).
    pub fn number(self, stored: f64) -> String {
        match stored.is_finite() {
            true => format!("{:.4}", stored * self.shown_scale()),
            false => "-".to_string(),
        }
    }

    /// A stored value as people read it: number and symbol (`1.2346 µm`,
    /// `8.7038 %`, `0.0242`).
    pub fn format(self, stored: f64) -> String {
        match self.shown_symbol() {
            Some(sym) if stored.is_finite() => format!("{} {sym}", self.number(stored)),
            _ => self.number(stored),
        }
    }

    /// `" (µm)"` for a column or axis heading; empty when dimensionless.
    pub fn heading(self) -> String {
        self.shown_symbol()
            .map_or_else(String::new, |s| format!(" ({s})"))
    }
}

/// The JSON of a unit for the page and the API:
/// `{"symbol": "mm", "shown": "µm", "scale": 1000}` (`null` symbols when
/// dimensionless), so a browser scales and labels without knowing the
/// parameters.
impl Serialize for Unit {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeStruct;
        let mut st = s.serialize_struct("Unit", 3)?;
        st.serialize_field("symbol", &self.symbol())?;
        st.serialize_field("shown", &self.shown_symbol())?;
        st.serialize_field("scale", &self.shown_scale())?;
        st.end()
    }
}

/// Reads back what [`Serialize`] wrote (a summary waiting in an outbox),
/// by the stored symbol.
impl<'de> Deserialize<'de> for Unit {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Unit, D::Error> {
        #[derive(Deserialize)]
        struct Fields {
            symbol: Option<String>,
        }
        let f = Fields::deserialize(d)?;
        Unit::ALL
            .into_iter()
            .find(|u| u.symbol() == f.symbol.as_deref())
            .ok_or_else(|| {
                serde::de::Error::custom(format!("no parameter has the unit {:?}", f.symbol))
            })
    }
}

impl Parameter {
    pub fn as_str(self) -> &'static str {
        match self {
            Parameter::Sa => "Sa",
            Parameter::Sq => "Sq",
            Parameter::Sp => "Sp",
            Parameter::Sv => "Sv",
            Parameter::Sz => "Sz",
            Parameter::Ssk => "Ssk",
            Parameter::Sku => "Sku",
            Parameter::Sdq => "Sdq",
            Parameter::Sdr => "Sdr",
            Parameter::Sk => "Sk",
            Parameter::Spk => "Spk",
            Parameter::Svk => "Svk",
            Parameter::Smr1 => "Smr1",
            Parameter::Smr2 => "Smr2",
            Parameter::Sxp => "Sxp",
            Parameter::Vmp => "Vmp",
            Parameter::Vmc => "Vmc",
            Parameter::Vvc => "Vvc",
            Parameter::Vvv => "Vvv",
        }
    }

    /// The unit of the parameter's value, and of its limit in
    /// `[tolerance]`: every consumer formats it through this.
    pub fn unit(self) -> Unit {
        use Parameter::*;
        match self {
            Sa | Sq | Sp | Sv | Sz | Sk | Spk | Svk | Sxp => Unit::Millimetre,
            Ssk | Sku | Sdq => Unit::Dimensionless,
            Sdr | Smr1 | Smr2 => Unit::Percent,
            Vmp | Vmc | Vvc | Vvv => Unit::CubicMillimetrePerSquareMillimetre,
        }
    }
}

impl ArealParameters {
    /// The value of one parameter (an exhaustive match: no fallback).
    pub fn get(&self, p: Parameter) -> f64 {
        match p {
            Parameter::Sa => self.Sa,
            Parameter::Sq => self.Sq,
            Parameter::Sp => self.Sp,
            Parameter::Sv => self.Sv,
            Parameter::Sz => self.Sz,
            Parameter::Ssk => self.Ssk,
            Parameter::Sku => self.Sku,
            Parameter::Sdq => self.Sdq,
            Parameter::Sdr => self.Sdr,
            Parameter::Sk => self.Sk,
            Parameter::Spk => self.Spk,
            Parameter::Svk => self.Svk,
            Parameter::Smr1 => self.Smr1,
            Parameter::Smr2 => self.Smr2,
            Parameter::Sxp => self.Sxp,
            Parameter::Vmp => self.Vmp,
            Parameter::Vmc => self.Vmc,
            Parameter::Vvc => self.Vvc,
            Parameter::Vvv => self.Vvv,
        }
    }
}

/// The area-weighted mean of `heights` over the vertices where `select`
/// holds (`None` when the selection has no area): the level every height
/// parameter is taken about.
pub(crate) fn weighted_mean(
    heights: &[f64],
    area: &[f64],
    select: impl Fn(usize) -> bool,
) -> Option<f64> {
    let (mut a_sum, mut s1) = (0.0, 0.0);
    for (v, (&z, &a)) in heights.iter().zip(area).enumerate() {
        if select(v) {
            a_sum += a;
            s1 += a * z;
        }
    }
    (a_sum > 0.0).then(|| s1 / a_sum)
}

/// Every parameter of `heights` over the vertices where `select` holds,
/// weighted by `area` (the slopes by the areas of the `facets` whose three
/// vertices are selected) and taken about the weighted mean of that
/// selection; `None` when no vertex is selected or the selection has no area.
pub fn areal_parameters(
    heights: &[f64],
    area: &[f64],
    select: impl Fn(usize) -> bool,
    facets: &Facets,
    settings: &ParameterSettings,
) -> Option<ArealParameters> {
    let mean = weighted_mean(heights, area, &select)?;
    let h = height_parameters(heights, area, &select, mean);
    let s = slopes(heights, facets, &select);
    let curve = MaterialCurve::new(heights, area, &select, mean)?;
    let core = curve.core();
    let [sxp_p, sxp_q] = settings.sxp_percent.map(|x| x / 100.0);
    let [vp, vq] = settings.volume_percent.map(|x| x / 100.0);
    Some(ArealParameters {
        Sdq: s.sdq,
        Sdr: 100.0 * s.sdr,
        Sk: core.sk,
        Spk: core.spk,
        Svk: core.svk,
        Smr1: 100.0 * core.smr1,
        Smr2: 100.0 * core.smr2,
        Sxp: curve.height_at(sxp_p) - curve.height_at(sxp_q),
        Vmp: curve.material_volume(vp),
        Vmc: curve.material_volume(vq) - curve.material_volume(vp),
        Vvc: curve.void_volume(vp) - curve.void_volume(vq),
        Vvv: curve.void_volume(vq),
        Smr_c: settings
            .smr_heights_mm
            .iter()
            .map(|&c_mm| RatioAtHeight {
                c_mm,
                percent: 100.0 * curve.ratio_at(c_mm),
            })
            .collect(),
        Smc_p: settings
            .smc_ratios_percent
            .iter()
            .map(|&p_percent| HeightAtRatio {
                p_percent,
                mm: curve.height_at(p_percent / 100.0),
            })
            .collect(),
        ..h
    })
}

/// Sa … Sku about `mean` (the rest left NaN for the caller to fill).
///
/// Two passes (the mean, then the central moments): the one-pass raw-moment
/// formulas lose digits to cancellation when the mean is large against Sq.
fn height_parameters(
    heights: &[f64],
    area: &[f64],
    select: impl Fn(usize) -> bool,
    mean: f64,
) -> ArealParameters {
    let (mut a_sum, mut s1, mut s2, mut s3, mut s4) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let (mut max, mut min) = (f64::NEG_INFINITY, f64::INFINITY);
    for (v, (&z, &a)) in heights.iter().zip(area).enumerate() {
        if !select(v) {
            continue;
        }
        let r = z - mean;
        a_sum += a;
        s1 += a * r.abs();
        s2 += a * r * r;
        s3 += a * r * r * r;
        s4 += a * r * r * r * r;
        max = max.max(r);
        min = min.min(r);
    }
    let sq = (s2 / a_sum).sqrt();
    // A perfectly flat texture has no defined skewness/kurtosis; report 0.
    let (ssk, sku) = if sq > 0.0 {
        (s3 / (a_sum * sq.powi(3)), s4 / (a_sum * sq.powi(4)))
    } else {
        (0.0, 0.0)
    };
    ArealParameters {
        Sa: s1 / a_sum,
        Sq: sq,
        Sp: max,
        Sv: -min,
        Sz: max - min,
        Ssk: ssk,
        Sku: sku,
        Sdq: f64::NAN,
        Sdr: f64::NAN,
        Sk: f64::NAN,
        Spk: f64::NAN,
        Svk: f64::NAN,
        Smr1: f64::NAN,
        Smr2: f64::NAN,
        Sxp: f64::NAN,
        Vmp: f64::NAN,
        Vmc: f64::NAN,
        Vvc: f64::NAN,
        Vvv: f64::NAN,
        Smr_c: Vec::new(),
        Smc_p: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The parameters without a mesh (Sdq and Sdr 0), default thresholds.
    fn heights_only(
        h: &[f64],
        w: &[f64],
        select: impl Fn(usize) -> bool,
    ) -> Option<ArealParameters> {
        areal_parameters(h, w, select, &Facets::NONE, &ParameterSettings::default())
    }

    #[test]
    fn sinusoid_has_textbook_parameters() {
        // A densely, evenly sampled sine of amplitude A: Sa = 2A/π,
        // Sq = A/√2, Ssk = 0, Sku = 1.5, Sz = 2A.
        let a = 0.003;
        let n = 100_000;
        let h: Vec<f64> = (0..n)
            .map(|k| a * (2.0 * std::f64::consts::PI * (k as f64 + 0.5) / n as f64).sin())
            .collect();
        let w = vec![1.0; n];
        let p = heights_only(&h, &w, |_| true).unwrap();
        assert!((p.Sa - 2.0 * a / std::f64::consts::PI).abs() < 1e-9);
        assert!((p.Sq - a / 2f64.sqrt()).abs() < 1e-12);
        assert!(p.Ssk.abs() < 1e-9);
        assert!((p.Sku - 1.5).abs() < 1e-9);
        assert!((p.Sz - 2.0 * a).abs() < 1e-9 && (p.Sp - p.Sv).abs() < 1e-9);
    }

    /// Heights `c + A sin(2π i / 8)` on a 41 x 13 plane lattice (five whole
    /// periods along i) with the lattice's own area weights (trapezoidal:
    /// a quarter cell at a corner, half on an edge), so the weighted sums are
    /// exact discrete sums over whole periods.
    fn sinusoid_on_a_plane(c: f64, a: f64) -> (Vec<f64>, Vec<f64>) {
        let (nu, nv, h) = (41, 13, 0.1);
        let edge = |k: usize, n: usize| if k == 0 || k + 1 == n { 0.5 } else { 1.0 };
        let mut z = Vec::new();
        let mut w = Vec::new();
        for i in 0..nu {
            for j in 0..nv {
                let phase = 2.0 * std::f64::consts::PI * i as f64 / 8.0;
                z.push(c + a * phase.sin());
                w.push(h * h * edge(i, nu) * edge(j, nv));
            }
        }
        (z, w)
    }

    #[test]
    fn a_sinusoid_with_an_offset_has_the_closed_form_parameters_about_its_mean() {
        // Sampled at eighths of a period the sine reaches exactly ±A and its
        // mean over whole periods is 0; at the eighths mean sin² = 1/2,
        // mean sin³ = 0 and mean sin⁴ = 3/8, so Sq = A/√2, Ssk = 0 and
        // Sku = (3/8)/(1/2)² = 1.5 exactly; Sa is the mean of |sin| at the
        // eighths, (0 + √½ + 1 + √½)/4 = (1 + √2)/4.
        let a = 0.002;
        for c in [0.0, 0.0075, -3.0] {
            let (z, w) = sinusoid_on_a_plane(c, a);
            let p = heights_only(&z, &w, |_| true).unwrap();
            // Round-off of the weighted mean of 533 heights of size |c|.
            let tol = 1e-12 * a + 1e-13 * c.abs();
            assert!((p.Sp - a).abs() < tol, "c = {c}: Sp {}", p.Sp);
            assert!((p.Sv - a).abs() < tol, "c = {c}: Sv {}", p.Sv);
            assert!((p.Sz - 2.0 * a).abs() < tol, "c = {c}: Sz {}", p.Sz);
            assert!(p.Ssk.abs() < 1e-9, "c = {c}: Ssk {}", p.Ssk);
            assert!((p.Sku - 1.5).abs() < 1e-9, "c = {c}: Sku {}", p.Sku);
            assert!(
                (p.Sq - a / 2f64.sqrt()).abs() < 1e-9 * a,
                "c = {c}: Sq {}",
                p.Sq
            );
            let sa = a * (1.0 + 2f64.sqrt()) / 4.0;
            assert!(
                (p.Sa - sa).abs() < 1e-9 * a,
                "c = {c}: Sa {} against {sa}",
                p.Sa
            );
            let mean = weighted_mean(&z, &w, |_| true).unwrap();
            assert!((mean - c).abs() < 1e-15 + 1e-13 * c.abs(), "mean {mean}");
        }
    }

    #[test]
    fn an_asymmetric_field_has_the_central_moments_computed_independently() {
        // Skewed heights (an exponential-like spread of pits below a plateau,
        // on an offset of 0.05 mm) with uneven weights. The expectation is
        // computed by another route: weighted raw moments m_k = Σ w z^k / Σ w
        // turned into central ones with the binomial formulas
        // μ2 = m2 - m1², μ3 = m3 - 3 m1 m2 + 2 m1³,
        // μ4 = m4 - 4 m1 m3 + 6 m1² m2 - 3 m1⁴ (exact algebra; in f64 good to
        // about 1e-9 relative here, where the offset is 50 times Sq).
        let n = 2000;
        let z: Vec<f64> = (0..n)
            .map(|k| {
                let u = (k as f64 * 0.618_033_988_749_895).fract();
                0.05 + 0.001 * (1.0 + (1.0 - u).ln()).max(-4.0)
            })
            .collect();
        let w: Vec<f64> = (0..n)
            .map(|k| 0.5 + (k as f64 * 0.414_213_562).fract())
            .collect();
        let select = |v: usize| v % 7 != 3;
        let p = heights_only(&z, &w, select).unwrap();
        let (mut sw, mut m) = (0.0, [0.0f64; 5]);
        let (mut max, mut min) = (f64::NEG_INFINITY, f64::INFINITY);
        for k in (0..n).filter(|&k| select(k)) {
            sw += w[k];
            for (e, mk) in m.iter_mut().enumerate() {
                *mk += w[k] * z[k].powi(e as i32);
            }
            max = max.max(z[k]);
            min = min.min(z[k]);
        }
        let [_, m1, m2, m3, m4] = m.map(|x| x / sw);
        let mu2 = m2 - m1 * m1;
        let mu3 = m3 - 3.0 * m1 * m2 + 2.0 * m1.powi(3);
        let mu4 = m4 - 4.0 * m1 * m3 + 6.0 * m1 * m1 * m2 - 3.0 * m1.powi(4);
        let close = |x: f64, y: f64, tol: f64| (x - y).abs() <= tol * y.abs().max(1e-300);
        assert!(
            close(p.Sq, mu2.sqrt(), 1e-9),
            "Sq {} against {}",
            p.Sq,
            mu2.sqrt()
        );
        let ssk = mu3 / mu2.powf(1.5);
        let sku = mu4 / (mu2 * mu2);
        assert!(ssk < -0.5, "the field is skewed towards its pits: {ssk}");
        assert!(close(p.Ssk, ssk, 1e-6), "Ssk {} against {ssk}", p.Ssk);
        assert!(close(p.Sku, sku, 1e-6), "Sku {} against {sku}", p.Sku);
        assert!(
            close(p.Sp, max - m1, 1e-9),
            "Sp {} against {}",
            p.Sp,
            max - m1
        );
        assert!(
            close(p.Sv, m1 - min, 1e-9),
            "Sv {} against {}",
            p.Sv,
            m1 - min
        );
        assert_eq!(p.Sz, max - min);
        // Shifting every height changes none of the parameters.
        let shifted: Vec<f64> = z.iter().map(|x| x - 0.05).collect();
        let q = heights_only(&shifted, &w, select).unwrap();
        for par in Parameter::ALL {
            assert!(close(q.get(par), p.get(par), 1e-9), "{par:?}");
        }
    }

    #[test]
    fn weights_and_selection_are_honoured() {
        let h = [1.0, -2.0, 100.0];
        let w = [3.0, 1.0, 5.0];
        let p = heights_only(&h, &w, |v| v < 2).unwrap();
        // Mean (3·1 - 2)/4 = 0.25; deviations 0.75 (weight 3), -2.25 (1).
        let sq = ((3.0 * 0.75f64.powi(2) + 2.25f64.powi(2)) / 4.0).sqrt();
        assert!((p.Sq - sq).abs() < 1e-15, "{}", p.Sq);
        assert_eq!((p.Sp, p.Sv, p.Sz), (0.75, 2.25, 3.0));
        assert!(heights_only(&h, &w, |_| false).is_none());
    }

    #[test]
    fn every_unit_formats_its_stored_value_in_the_unit_people_read() {
        assert_eq!(Parameter::Sq.unit().format(0.0012345), "1.2345 µm");
        assert_eq!(Parameter::Smr1.unit().format(8.70376), "8.7038 %");
        assert_eq!(Parameter::Ssk.unit().format(0.0242121), "0.0242");
        assert_eq!(Parameter::Vvv.unit().format(4e-5), "0.0400 µm³/µm²");
        assert_eq!(Parameter::Sdr.unit().heading(), " (%)");
        assert_eq!(Parameter::Sku.unit().heading(), "");
        assert_eq!(Parameter::Sa.unit().format(f64::NAN), "-");
        let json = serde_json::to_value(Parameter::Sa.unit()).unwrap();
        assert_eq!(
            json,
            serde_json::json!({"symbol": "mm", "shown": "µm", "scale": 1000.0})
        );
        let json = serde_json::to_value(Parameter::Sdq.unit()).unwrap();
        assert_eq!(
            json,
            serde_json::json!({"symbol": null, "shown": null, "scale": 1.0})
        );
    }
}

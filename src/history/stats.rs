//! Process-capability statistics of one parameter over many parts. Pure.
//!
//! The limits of `[tolerance]` are upper limits of quantities that are
//! never negative (lengths; the AQDEF export states nominal 0), so the
//! lower specification limit is the natural bound 0:
//!
//! - mean μ = Σx / n, σ the sample standard deviation √(Σ(x−μ)² / (n−1));
//! - Cp = (USL − LSL) / 6σ;
//! - Cpk = min(USL − μ, μ − LSL) / 3σ.
//!
//! σ needs two values; Cp and Cpk need σ > 0 and a limit.

use serde::Serialize;

/// Mean, spread and capability of a series of values.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub(crate) struct Capability {
    pub n: usize,
    pub mean: f64,
    /// Sample standard deviation; `None` below two values.
    pub sigma: Option<f64>,
    pub(crate) lsl: f64,
    pub usl: Option<f64>,
    pub cp: Option<f64>,
    pub cpk: Option<f64>,
}

/// The lower specification limit of every limited parameter: 0, the
/// natural bound of a length.
pub(crate) const LSL: f64 = 0.0;

/// The statistics of `values` against the upper limit `usl` (if any);
/// `None` for an empty series.
pub(crate) fn capability(values: &[f64], usl: Option<f64>) -> Option<Capability> {
    let n = values.len();
    if n == 0 {
        return None;
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let sigma = (n >= 2).then(|| {
        let ss: f64 = values.iter().map(|x| (x - mean) * (x - mean)).sum();
        (ss / (n - 1) as f64).sqrt()
    });
    let spread = sigma.filter(|s| *s > 0.0);
    let cp = usl.zip(spread).map(|(u, s)| (u - LSL) / (6.0 * s));
    let cpk = usl
        .zip(spread)
        .map(|(u, s)| (u - mean).min(mean - LSL) / (3.0 * s));
    Some(Capability {
        n,
        mean,
        sigma,
        lsl: LSL,
        usl,
        cp,
        cpk,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn four_values_give_the_hand_computed_capability() {
        // μ = 2.5, Σ(x−μ)² = 5, σ = √(5/3) = 1.2909944487358056;
        // Cp = 10 / 6σ = 1.2909944487358056, Cpk = min(7.5, 2.5) / 3σ = 0.6454972243679028.
        let c = capability(&[1.0, 2.0, 3.0, 4.0], Some(10.0)).unwrap();
        assert_eq!(c.n, 4);
        assert!((c.mean - 2.5).abs() < 1e-15);
        assert!((c.sigma.unwrap() - 1.2909944487358056).abs() < 1e-15);
        assert!((c.cp.unwrap() - 1.2909944487358056).abs() < 1e-14);
        assert!((c.cpk.unwrap() - 0.6454972243679028).abs() < 1e-14);
    }

    #[test]
    fn a_mean_near_the_upper_limit_sets_cpk() {
        // μ = 9, σ = 1: Cpk = min(10 − 9, 9 − 0) / 3 = 1/3, Cp = 10/6.
        let c = capability(&[8.0, 9.0, 10.0], Some(10.0)).unwrap();
        assert!((c.sigma.unwrap() - 1.0).abs() < 1e-15);
        assert!((c.cpk.unwrap() - 1.0 / 3.0).abs() < 1e-15);
        assert!((c.cp.unwrap() - 10.0 / 6.0).abs() < 1e-15);
    }

    #[test]
    fn one_value_or_no_limit_has_no_capability() {
        let one = capability(&[3.0], Some(10.0)).unwrap();
        assert_eq!((one.sigma, one.cp, one.cpk), (None, None, None));
        let free = capability(&[1.0, 2.0], None).unwrap();
        assert!(free.sigma.is_some() && free.cp.is_none() && free.cpk.is_none());
        let flat = capability(&[2.0, 2.0], Some(5.0)).unwrap();
        assert_eq!((flat.sigma, flat.cp), (Some(0.0), None));
        assert!(capability(&[], Some(1.0)).is_none());
    }
}

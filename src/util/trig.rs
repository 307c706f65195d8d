//! Sine and cosine of many arguments at once, in a loop the compiler turns
//! into SIMD: the transmission probes need two per node, direction and
//! wavelength (some 40 million on a 10⁶-node lattice), and libm's `sin_cos`
//! is a call per argument that no loop around it can vectorise.
//!
//! The method is fdlibm's (the one behind most libms): reduce `x` by the
//! nearest multiple `n` of π/2 with π/2 split into three parts (Cody and
//! Waite; the first two have 33 significant bits, so `n·part` is exact for
//! `|n| < 2²⁰`), evaluate fdlibm's minimax polynomials for sin and cos on
//! `[−π/4, π/4]` and pick the pair and signs by `n mod 4`. Both results are
//! within about one unit in the last place of the true values for
//! `|x| ≤` [`REDUCED_UP_TO`]; beyond that (and for non-finite arguments)
//! `f64::sin_cos` takes over.

// The constants are written as fdlibm publishes them, so that each can be
// checked against its source; the decimal text carries more digits than a
// double holds and rounds to the double fdlibm means.
#![allow(clippy::excessive_precision)]

/// Largest `|x|` the three-part reduction serves (`2¹⁹·π/2`, well inside
/// `|n| < 2²⁰`).
pub const REDUCED_UP_TO: f64 = 823_549.665_582_002_8;

const FRAC_2_PI: f64 = std::f64::consts::FRAC_2_PI;
/// π/2 in three parts: 33 bits, the next 33 bits, the rest (fdlibm's
/// `pio2_1`, `pio2_2`, `pio2_2t`).
const PIO2_1: f64 = 1.570_796_326_734_125_614_17;
const PIO2_2: f64 = 6.077_100_506_303_965_976_60e-11;
const PIO2_3: f64 = 2.022_266_248_795_950_631_54e-21;
/// `1.5·2⁵²`: adding and subtracting it rounds to the nearest integer
/// (ties to even) without a call, and leaves that integer's low bits in
/// the sum's mantissa.
const ROUNDER: f64 = 6_755_399_441_055_744.0;

/// fdlibm's `__kernel_sin` coefficients.
const S: [f64; 6] = [
    -1.666_666_666_666_663_243_48e-01,
    8.333_333_333_322_489_461_24e-03,
    -1.984_126_982_985_794_931_34e-04,
    2.755_731_370_707_006_767_89e-06,
    -2.505_076_025_340_686_341_95e-08,
    1.589_690_995_211_550_102_21e-10,
];
/// fdlibm's `__kernel_cos` coefficients.
const C: [f64; 6] = [
    4.166_666_666_666_660_190_37e-02,
    -1.388_888_888_887_410_957_49e-03,
    2.480_158_728_947_672_941_78e-05,
    -2.755_731_435_139_066_330_35e-07,
    2.087_572_321_298_174_827_90e-09,
    -1.135_964_755_778_819_482_65e-11,
];

/// `(sin x, cos x)` for every `x` of `args`, into `sin` and `cos` (all
/// three of one length).
pub fn sin_cos_many(args: &[f64], sin: &mut [f64], cos: &mut [f64]) {
    assert!(args.len() == sin.len() && args.len() == cos.len());
    for ((&x, s), c) in args.iter().zip(sin.iter_mut()).zip(cos.iter_mut()) {
        (*s, *c) = reduced(x);
    }
    for (k, &x) in args.iter().enumerate() {
        // `!(a <= b)` also catches NaN.
        if !(x.abs() <= REDUCED_UP_TO) {
            (sin[k], cos[k]) = x.sin_cos();
        }
    }
}

/// The reduction and both polynomials, without a branch or a call so that
/// the loop in [`sin_cos_many`] vectorises. Meaningless beyond
/// [`REDUCED_UP_TO`].
#[inline(always)]
fn reduced(x: f64) -> (f64, f64) {
    let shifted = x * FRAC_2_PI + ROUNDER;
    let n = shifted - ROUNDER;
    let quadrant = shifted.to_bits() & 3;
    let r = ((x - n * PIO2_1) - n * PIO2_2) - n * PIO2_3;
    let z = r * r;
    let sin_poly = S[0] + z * (S[1] + z * (S[2] + z * (S[3] + z * (S[4] + z * S[5]))));
    let cos_poly = C[0] + z * (C[1] + z * (C[2] + z * (C[3] + z * (C[4] + z * C[5]))));
    let s = r + r * z * sin_poly;
    let c = 1.0 - 0.5 * z + z * z * cos_poly;
    // Quadrant q: (sin, cos) is (s, c), (c, −s), (−s, −c), (−c, s).
    let swap = quadrant & 1 == 1;
    let (a, b) = if swap { (c, s) } else { (s, c) };
    let sin_sign = (quadrant & 2) << 62;
    let cos_sign = ((quadrant + 1) & 2) << 62;
    (
        f64::from_bits(a.to_bits() ^ sin_sign),
        f64::from_bits(b.to_bits() ^ cos_sign),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps_apart(a: f64, b: f64) -> f64 {
        let ulp = |x: f64| f64::from_bits(x.abs().to_bits() + 1) - x.abs();
        (a - b).abs() / ulp(b.abs().max(f64::MIN_POSITIVE))
    }

    /// Against libm's `sin_cos` over the whole reduced range: the absolute
    /// difference within 2 ulp of 1 (the results' scale: the probes sum
    /// them), which is what two correctly-rounded-to-about-an-ulp
    /// implementations may differ by.
    #[test]
    fn sine_and_cosine_agree_with_libm_to_two_ulp_of_one() {
        let mut args: Vec<f64> = (0..200_001)
            .map(|k| (k as f64 - 100_000.0) * 1.000_000_7e-4)
            .collect();
        args.extend((0..100_000).map(|k| k as f64 * 8.235_496_6));
        args.extend((1..2000).map(|k| k as f64 * std::f64::consts::FRAC_PI_4));
        let (mut s, mut c) = (vec![0.0; args.len()], vec![0.0; args.len()]);
        sin_cos_many(&args, &mut s, &mut c);
        let one_ulp = f64::EPSILON;
        for (k, &x) in args.iter().enumerate() {
            let (es, ec) = x.sin_cos();
            assert!(
                (s[k] - es).abs() <= 2.0 * one_ulp,
                "sin {x}: {} vs {es}",
                s[k]
            );
            assert!(
                (c[k] - ec).abs() <= 2.0 * one_ulp,
                "cos {x}: {} vs {ec}",
                c[k]
            );
        }
    }

    /// Near zero the sine is relative-accurate too (no reduction happens).
    #[test]
    fn small_arguments_keep_their_relative_accuracy() {
        let args: Vec<f64> = (1..1000).map(|k| k as f64 * 7.3e-4).collect();
        let (mut s, mut c) = (vec![0.0; args.len()], vec![0.0; args.len()]);
        sin_cos_many(&args, &mut s, &mut c);
        for (k, &x) in args.iter().enumerate() {
            assert!(ulps_apart(s[k], x.sin()) <= 1.0, "sin {x}");
            assert!(ulps_apart(c[k], x.cos()) <= 1.0, "cos {x}");
        }
    }

    /// Past the reduced range and for non-finite input libm answers.
    #[test]
    fn large_and_non_finite_arguments_are_libms() {
        let args = [1e7, -3.5e12, f64::INFINITY, f64::NAN, REDUCED_UP_TO * 1.5];
        let (mut s, mut c) = ([0.0; 5], [0.0; 5]);
        sin_cos_many(&args, &mut s, &mut c);
        for (k, &x) in args.iter().enumerate() {
            let (es, ec) = x.sin_cos();
            assert_eq!(s[k].to_bits(), es.to_bits(), "sin {x}");
            assert_eq!(c[k].to_bits(), ec.to_bits(), "cos {x}");
        }
    }
}

//! Numbers for people: significant digits without trailing zeros or a
//! negative zero, for log lines, summaries and figure labels.

/// `x` with `digits` significant digits, trailing zeros dropped:
/// `0.9627628` → `0.963`, `3.0` → `3`, `-0.0004` at 3 digits → `-0.0004`,
/// `1234.5` → `1230`. Never `-0`; non-finite values as Rust prints them.
pub fn sig(x: f64, digits: u32) -> String {
    if !x.is_finite() {
        return format!("{x}");
    }
    if x == 0.0 {
        return "0".into();
    }
    let digits = digits.max(1) as i32;
    let magnitude = x.abs().log10().floor() as i32;
    let decimals = (digits - 1 - magnitude).max(0) as usize;
    let rounded = if decimals == 0 {
        let unit = 10f64.powi(magnitude + 1 - digits);
        (x / unit).round() * unit
    } else {
        x
    };
    trim(&format!("{rounded:.decimals$}"))
}

/// A tick label at `decimals` decimals: `3.000` → `3`, `-0.000` → `0`,
/// `2.500` → `2.5`.
pub fn tick(x: f64, decimals: usize) -> String {
    trim(&format!("{x:.decimals$}"))
}

fn trim(s: &str) -> String {
    let t = if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.')
    } else {
        s
    };
    if t.trim_start_matches('-').chars().all(|c| c == '0') {
        "0".into()
    } else {
        t.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn significant_digits_read_as_a_person_writes_them() {
        assert_eq!(sig(0.9627628143952418, 3), "0.963");
        assert_eq!(sig(3.0, 3), "3");
        assert_eq!(sig(-0.00041234, 3), "-0.000412");
        assert_eq!(sig(1234.5, 3), "1230");
        assert_eq!(sig(99.96, 3), "100");
        assert_eq!(sig(0.0, 3), "0");
        assert_eq!(sig(-0.0, 3), "0");
        assert_eq!(sig(f64::NAN, 3), "NaN");
    }

    #[test]
    fn tick_labels_have_no_trailing_zeros_and_no_negative_zero() {
        assert_eq!(tick(3.0, 3), "3");
        assert_eq!(tick(-0.0001, 3), "0");
        assert_eq!(tick(2.5, 3), "2.5");
        assert_eq!(tick(-1.25, 3), "-1.25");
        assert_eq!(tick(10.0, 0), "10");
    }
}

//! Q-DAS AQDEF export: one DFQ file (description and values in one file,
//! the Q-DAS ASCII transfer format) per result, for qs-STAT, procella and
//! the other SPC programs that import it.
//!
//! Layout, after the K-field list of the Q-DAS ASCII Transfer Format
//! (AQDEF) manual:
//!
//! - `K0100` the number of characteristics;
//! - part: `K1001` part number, `K1002` part description (`[aqdef]`);
//! - per characteristic `i` (`/i`): `K2001` number, `K2002` description,
//!   `K2004 0` (variable characteristic), `K2022` decimal places, `K2101`
//!   nominal (0: every characteristic is a deviation or a height whose ideal
//!   is zero), `K2111` upper specification limit from `[tolerance]` (no
//!   `K2110`: every freeformd limit is an upper one), `K2142` unit (`mm`;
//!   none for the dimensionless Ssk and Sku), `K2401` gage number (the
//!   instrument) and `K2402` gage description (its device id);
//! - one value line: per characteristic `value 0x14 attribute 0x14
//!   date/time`, characteristics separated by 0x0F; attribute 0 (valid), or
//!   255 with no value for a parameter that could not be evaluated, and 255
//!   with its value for one the verdict could not judge (a warning said the
//!   filter is invalid at that cut-off's lattice: `verdict.warnings`);
//!   date/time `DD.MM.YYYY/HH:MM:SS` in UTC, the grid's end (`process`: the
//!   time of processing);
//! - then `K0014/i` part ident (the result's key: the grid id, or
//!   `<grid>.<n>` after a reboot reused it) for every characteristic
//!   (daemon results only).
//!
//! Lines end with CR LF; the text is ISO 8859-1 (the configuration refuses
//! other characters). Numbers are written with a decimal point and without
//! an exponent, every digit that round-trips.

use super::record::ResultRecord;
use crate::config::AqdefConfig;
use crate::verdict::{CheckKey, Component, Tolerance};
use std::fmt::Write as _;

/// Separates the characteristics of a value line.
pub(crate) const VALUE_SEPARATOR: char = '\u{0f}';
/// Separates the fields of one value.
pub(crate) const FIELD_SEPARATOR: char = '\u{14}';
/// Decimal places Q-DAS shows (K2022): six in mm are 1 nm.
pub(crate) const DECIMAL_PLACES: u32 = 6;

/// One characteristic of a DFQ, as written.
#[derive(Clone, Debug, PartialEq)]
pub struct Characteristic {
    pub key: CheckKey,
    pub number: String,
    pub description: String,
    pub(crate) upper_limit: Option<f64>,
    pub unit: Option<&'static str>,
    /// `None`: not evaluated (attribute 255).
    pub value: Option<f64>,
    /// The value is there but the verdict could not judge it: a warning
    /// said the filter is invalid at the lattice of its cut-off
    /// ([`crate::verdict::Verdict::unjudged_cutoffs`]). Written with
    /// attribute 255 like a value that could not be evaluated, so SPC
    /// programs leave it out of their statistics.
    pub(crate) unjudged: bool,
}

/// The value `key` has in `r`.
pub(crate) fn value_of(r: &ResultRecord, key: CheckKey) -> Option<f64> {
    let v = match key {
        CheckKey::FormMaxAbs => Some(r.fit.max_abs),
        CheckKey::FitRms => Some(r.fit.rms),
        CheckKey::Areal {
            component,
            parameter,
            cutoff_mm,
        } => r
            .filters
            .iter()
            .find(|f| f.cutoff_mm == cutoff_mm)
            .and_then(|f| match component {
                Component::Roughness => f.roughness.as_ref(),
                Component::Waviness => f.waviness.as_ref(),
            })
            .map(|a| a.get(parameter)),
    };
    v.filter(|x| x.is_finite())
}

/// The characteristics of result `r`: the configuration's set
/// ([`AqdefConfig::keys`]) with their values.
pub fn characteristics(
    r: &ResultRecord,
    cfg: &AqdefConfig,
    tolerance: &Tolerance,
    cutoffs: &[f64],
) -> Vec<Characteristic> {
    let unjudged = r.verdict.unjudged_cutoffs(tolerance);
    cfg.keys(tolerance, cutoffs)
        .into_iter()
        .map(|key| Characteristic {
            key,
            number: cfg.number(key),
            description: cfg.description(key),
            upper_limit: tolerance.limit(key),
            unit: match key {
                CheckKey::Areal { parameter, .. } => parameter.unit().symbol(),
                _ => Some("mm"),
            },
            value: value_of(r, key),
            unjudged: match key {
                CheckKey::Areal { cutoff_mm, .. } => unjudged.contains(&cutoff_mm),
                CheckKey::FormMaxAbs | CheckKey::FitRms => false,
            },
        })
        .collect()
}

/// `DD.MM.YYYY/HH:MM:SS` of an ISO 8601 UTC time (`YYYY-MM-DDTHH:MM:SS…`).
pub(crate) fn date_time(iso: &str) -> Option<String> {
    let b = iso.as_bytes();
    let digits = |r: std::ops::Range<usize>| {
        iso.get(r.clone())
            .filter(|s| s.bytes().all(|c| c.is_ascii_digit()))
    };
    if b.len() < 19 || b[4] != b'-' || b[7] != b'-' || b[10] != b'T' {
        return None;
    }
    Some(format!(
        "{}.{}.{}/{}:{}:{}",
        digits(8..10)?,
        digits(5..7)?,
        digits(0..4)?,
        digits(11..13)?,
        digits(14..16)?,
        digits(17..19)?
    ))
}

/// Latin-1 bytes of `s`; a character outside it (which the configuration
/// refuses) becomes `?`.
fn latin1(s: &str) -> Vec<u8> {
    s.chars()
        .map(|c| {
            if (c as u32) < 0x100 {
                c as u32 as u8
            } else {
                b'?'
            }
        })
        .collect()
}

/// The fields of the result beyond its numbers.
pub struct Part<'a> {
    /// When the part was measured, `DD.MM.YYYY/HH:MM:SS`.
    pub when: String,
    /// K0014: the result's key (daemon only).
    pub(crate) part_id: Option<&'a str>,
    /// K2401/K2402: instrument name and device id (daemon only).
    pub instrument: Option<(&'a str, &'a str)>,
}

/// The DFQ file of `chars` for one part.
pub fn dfq(cfg: &AqdefConfig, chars: &[Characteristic], part: &Part) -> Vec<u8> {
    let mut t = String::new();
    let line = |t: &mut String, s: String| {
        t.push_str(&s);
        t.push_str("\r\n");
    };
    line(&mut t, format!("K0100 {}", chars.len()));
    line(&mut t, format!("K1001 {}", cfg.part_number));
    line(&mut t, format!("K1002 {}", cfg.part_description));
    for (k, c) in chars.iter().enumerate() {
        let i = k + 1;
        line(&mut t, format!("K2001/{i} {}", c.number));
        line(&mut t, format!("K2002/{i} {}", c.description));
        line(&mut t, format!("K2004/{i} 0"));
        line(&mut t, format!("K2022/{i} {DECIMAL_PLACES}"));
        if let Some(l) = c.upper_limit {
            line(&mut t, format!("K2101/{i} 0"));
            line(&mut t, format!("K2111/{i} {l}"));
        }
        if let Some(u) = c.unit {
            line(&mut t, format!("K2142/{i} {u}"));
        }
        if let Some((name, device)) = part.instrument {
            line(&mut t, format!("K2401/{i} {name}"));
            line(&mut t, format!("K2402/{i} CMM {device}"));
        }
    }
    let mut values = String::new();
    for (k, c) in chars.iter().enumerate() {
        if k > 0 {
            values.push(VALUE_SEPARATOR);
        }
        let (v, attribute) = match c.value {
            Some(v) if c.unjudged => (v.to_string(), 255),
            Some(v) => (v.to_string(), 0),
            None => (String::new(), 255),
        };
        let _ = write!(
            values,
            "{v}{FIELD_SEPARATOR}{attribute}{FIELD_SEPARATOR}{}",
            part.when
        );
    }
    if !chars.is_empty() {
        line(&mut t, values);
    }
    if let Some(id) = part.part_id {
        for i in 1..=chars.len() {
            line(&mut t, format!("K0014/{i} {id}"));
        }
    }
    latin1(&t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn date_time_is_day_month_year_slash_time() {
        assert_eq!(
            date_time("2026-12-04T21:10:35.128Z").as_deref(),
            Some("04.12.2026/21:10:35")
        );
        assert_eq!(date_time("yesterday"), None);
    }

    #[test]
    fn the_file_is_latin1_with_crlf_and_the_separators() {
        let cfg = AqdefConfig {
            part_description: "Gehäuse".into(),
            ..AqdefConfig::default()
        };
        let chars = vec![
            Characteristic {
                key: CheckKey::FitRms,
                number: "FIT-RMS".into(),
                description: "fit RMS".into(),
                upper_limit: Some(0.01),
                unit: Some("mm"),
                value: Some(0.00123),
                unjudged: false,
            },
            Characteristic {
                key: CheckKey::FormMaxAbs,
                number: "FORM".into(),
                description: "form".into(),
                upper_limit: None,
                unit: Some("mm"),
                value: None,
                unjudged: false,
            },
        ];
        let part = Part {
            when: "04.12.2026/21:10:35".into(),
            part_id: Some("7"),
            instrument: Some(("cmm-01", "CMM01")),
        };
        let b = dfq(&cfg, &chars, &part);
        assert!(b.windows(3).any(|w| w == b"Geh"));
        assert!(b.contains(&0xE4), "ä is one ISO 8859-1 byte");
        let text: String = b.iter().map(|&c| c as char).collect();
        assert!(text.ends_with("K0014/2 7\r\n"));
        assert_eq!(text.matches('\n').count(), text.matches("\r\n").count());
        assert!(text.contains(
            "0.00123\u{14}0\u{14}04.12.2026/21:10:35\u{0f}\u{14}255\u{14}04.12.2026/21:10:35\r\n"
        ));
        assert!(text.contains("K2111/1 0.01\r\n") && !text.contains("K2111/2"));
    }
}

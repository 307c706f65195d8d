//! Every problem of a configuration file in one run (`check-config`), in
//! sentences: the loader stops at the first problem, so after each one the
//! key it names is taken out of the document and the rest read again, each
//! problem located in the file as written. Serde's wording ("invalid type:
//! string \"115200\", expected u32", "unknown field `baudrate`, expected one
//! of …") becomes a sentence a person reads, with "did you mean" for a key
//! or value close to a valid one.

use super::error::{find_key_line, find_table_line, read_config_text};
use super::{ConfigError, DaemonConfig};
use std::path::Path;

/// At most this many problems are reported; a file with more has a
/// bigger problem than any list shows.
const MAX_PROBLEMS: usize = 20;

impl DaemonConfig {
    /// [`DaemonConfig::load`], reporting every problem it finds instead
    /// of the first: after each, the key it names is left out and the file
    /// read again, until it loads, a problem names no key that can be left
    /// out, or [`MAX_PROBLEMS`] are found. Problems are in file order.
    pub fn load_reporting_all(path: &Path) -> Result<DaemonConfig, Vec<ConfigError>> {
        let text = read_config_text(path).map_err(|e| vec![e])?;
        let mut doc: toml::Table = match toml::from_str(&text) {
            Ok(d) => d,
            // A syntax error: nothing after it can be read reliably.
            Err(e) => return Err(vec![ConfigError::from_toml(&e, &text, path)]),
        };
        let mut problems: Vec<ConfigError> = Vec::new();
        let mut current = text.clone();
        while problems.len() < MAX_PROBLEMS {
            let e = match DaemonConfig::load_text(&current, path) {
                Ok(cfg) if problems.is_empty() => return Ok(cfg),
                Ok(_) => break,
                Err(e) => e,
            };
            let e = match current == text {
                true => e,
                false => located_in(e, &text),
            };
            let left_out = e.key.as_deref().is_some_and(|k| leave_out(&mut doc, k));
            let repeated = problems.contains(&e);
            if !repeated {
                problems.push(e);
            }
            if !left_out || repeated {
                break;
            }
            current = match toml::to_string(&doc) {
                Ok(t) => t,
                Err(_) => break,
            };
        }
        problems.sort_by_key(|p| p.line.unwrap_or(usize::MAX));
        Err(problems)
    }
}

/// `e`, found in a rewritten document, at its key's line in the file as
/// written (`text`).
fn located_in(mut e: ConfigError, text: &str) -> ConfigError {
    let Some(key) = e.key.clone() else {
        return e;
    };
    let (table, name) = key.rsplit_once('.').unwrap_or(("", key.as_str()));
    let line = find_key_line(text, table, name).or_else(|| find_table_line(text, &key));
    e.line = line.or_else(|| find_table_line(text, table));
    e.column = e.line.map(|_| 1);
    e
}

/// Takes the key `path` (`table.key`, `table`, `table.inline.key`) out
/// of `doc`; false when there is no such key to take out (a key inside an
/// array of tables, or one that is missing rather than wrong).
fn leave_out(doc: &mut toml::Table, path: &str) -> bool {
    let mut parts: Vec<&str> = path.split('.').collect();
    let Some(last) = parts.pop() else {
        return false;
    };
    let mut table = doc;
    for p in parts {
        match table.get_mut(p) {
            Some(toml::Value::Table(t)) => table = t,
            _ => return false,
        }
    }
    table.remove(last).is_some()
}

/// Serde's and toml's wording of a problem as a sentence: Rust type names
/// become what a TOML file holds, an unknown key or value gets the nearest
/// valid one as "did you mean".
pub(super) fn sentence(message: &str) -> String {
    let message = message.trim();
    if let Some(rest) = message.strip_prefix("unknown field ") {
        return unknown("key", rest);
    }
    if let Some(rest) = message.strip_prefix("unknown variant ") {
        return unknown("value", rest);
    }
    for head in ["invalid type: ", "invalid value: "] {
        let parts = message
            .strip_prefix(head)
            .and_then(|rest| rest.rsplit_once(", expected "));
        if let Some((found, expected)) = parts {
            return format!(
                "expected {}, found {}",
                expected_text(expected),
                found_text(found)
            );
        }
    }
    message.to_string()
}

/// "unknown key `baudrate`: did you mean `baud`? (valid: `port`, `baud`)"
/// from "`baudrate`, expected one of `port`, `baud`".
fn unknown(what: &str, rest: &str) -> String {
    let (name, valid) = match rest.split_once(", expected ") {
        Some((n, v)) => (n.trim(), v.trim()),
        None => (rest.trim(), ""),
    };
    let valid = valid
        .strip_prefix("one of ")
        .unwrap_or(valid)
        .trim_end_matches('.');
    let choices: Vec<&str> = valid
        .split(", ")
        .map(|c| c.trim().trim_matches('`'))
        .filter(|c| !c.is_empty())
        .collect();
    let bare = name.trim_matches('`');
    let mut s = format!("unknown {what} {name}");
    if let Some(near) = nearest(bare, &choices) {
        s.push_str(&format!(": did you mean `{near}`?"));
    }
    match choices.len() {
        0 => s.push_str(" (this table takes no keys)"),
        _ => {
            let list: Vec<String> = choices.iter().map(|c| format!("`{c}`")).collect();
            s.push_str(&format!(" (valid: {})", list.join(", ")));
        }
    }
    s
}

/// The choice closest to `name` by edit distance (ignoring case), when it
/// is close: at most a third of the name's length (at least 1 edit), or a
/// choice of 3 or more characters the name begins with (`baudrate` for
/// `baud`).
fn nearest<'a>(name: &str, choices: &[&'a str]) -> Option<&'a str> {
    let name = name.to_lowercase();
    let allowed = (name.chars().count() / 3).max(1);
    choices
        .iter()
        .map(|c| (edit_distance(&name, &c.to_lowercase()), *c))
        .filter(|(d, c)| *d <= allowed || (c.len() >= 3 && name.starts_with(&c.to_lowercase())))
        .min_by_key(|(d, _)| *d)
        .map(|(_, c)| c)
}

/// Levenshtein distance in characters.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut prev = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let cur = row[j + 1];
            row[j + 1] = (prev + usize::from(ca != cb)).min(row[j] + 1).min(cur + 1);
            prev = cur;
        }
    }
    row[b.len()]
}

/// What serde expected, as a TOML value.
fn expected_text(expected: &str) -> String {
    let e = expected.trim();
    let integer = |min: &str, max: &str| format!("an integer from {min} to {max}");
    match e {
        "u8" => integer("0", "255"),
        "u16" => integer("0", "65535"),
        "u32" => integer("0", "4294967295"),
        "u64" | "usize" => "a non-negative integer".into(),
        "i8" | "i16" | "i32" | "i64" | "isize" => "an integer".into(),
        "f32" | "f64" => "a number".into(),
        "a boolean" | "bool" => "true or false".into(),
        "a string" | "string" | "a borrowed string" => "a string (in quotes)".into(),
        "a sequence" => "an array ([…])".into(),
        "a map" => "a table".into(),
        "a character" | "char" => "a single character".into(),
        _ if e.starts_with("struct ") => "a table".into(),
        _ if e.starts_with("enum ") => "one of its values (a string)".into(),
        _ if e.starts_with("tuple of ") || e.starts_with("a tuple of size ") => {
            format!(
                "an array of {}",
                e.rsplit(' ').next().unwrap_or("the right number of")
            ) + " values"
        }
        _ => e.to_string(),
    }
}

/// What the file held, as a TOML value.
fn found_text(found: &str) -> String {
    let f = found.trim();
    let tick = |s: &str| s.trim().trim_matches('`').to_string();
    if let Some(v) = f.strip_prefix("string ") {
        return format!("the string {v}");
    }
    if let Some(v) = f.strip_prefix("integer ") {
        return format!("the integer {}", tick(v));
    }
    if let Some(v) = f.strip_prefix("floating point ") {
        return format!("the number {}", tick(v));
    }
    if let Some(v) = f.strip_prefix("boolean ") {
        return tick(v);
    }
    match f {
        "sequence" => "an array".into(),
        "map" => "a table".into(),
        _ => f.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serde_words_become_sentences() {
        assert_eq!(
            sentence("invalid type: string \"115200\", expected u32"),
            "expected an integer from 0 to 4294967295, found the string \"115200\""
        );
        assert_eq!(
            sentence("invalid type: floating point `1.5`, expected usize"),
            "expected a non-negative integer, found the number 1.5"
        );
        assert_eq!(
            sentence("invalid type: integer `3`, expected a sequence"),
            "expected an array ([…]), found the integer 3"
        );
        assert_eq!(
            sentence("unknown field `baudrate`, expected one of `port`, `baud`, `parity`"),
            "unknown key `baudrate`: did you mean `baud`? (valid: `port`, `baud`, `parity`)"
        );
        assert_eq!(
            sentence("unknown variant `seriel`, expected one of `serial`, `tcp`"),
            "unknown value `seriel`: did you mean `serial`? (valid: `serial`, `tcp`)"
        );
        // Nothing near: the list only.
        assert_eq!(
            sentence("unknown field `colour`, expected `port`"),
            "unknown key `colour` (valid: `port`)"
        );
    }

    #[test]
    fn the_nearest_choice_is_within_a_third_of_the_name() {
        assert_eq!(
            nearest("control_pionts", &["degree", "control_points"]),
            Some("control_points")
        );
        assert_eq!(nearest("Sq_max", &["Sq_max_mm", "Sa_max_mm"]), None);
        assert_eq!(
            nearest("Sq_max_m", &["Sq_max_mm", "Sa_max_mm"]),
            Some("Sq_max_mm")
        );
        assert_eq!(edit_distance("kitten", "sitting"), 3);
    }

    #[test]
    fn a_key_is_left_out_of_tables_not_of_arrays() {
        let mut doc: toml::Table =
            toml::from_str("a = 1\n[t]\nb = 2\nc = { d = 3 }\n[[f]]\ne = 4\n").unwrap();
        assert!(leave_out(&mut doc, "t.b"));
        assert!(leave_out(&mut doc, "t.c.d"));
        assert!(!leave_out(&mut doc, "f.e"));
        assert!(!leave_out(&mut doc, "t.missing"));
        assert!(leave_out(&mut doc, "a"));
        assert!(!doc.contains_key("a") && doc["t"].get("b").is_none());
        assert!(doc["t"]["c"].as_table().unwrap().is_empty());
    }
}

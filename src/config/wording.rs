//! Serde's and toml's wording of a configuration problem ("invalid
//! type: string \"115200\", expected u32", "unknown field `baudrate`,
//! expected one of …") as a sentence a person reads: what a TOML file holds
//! instead of Rust type names, and "did you mean" for a key or value close
//! to a valid one. Pure text; `error.rs` words every problem through it.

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
}

//! The layer rule of `src/lib.rs`, checked on the source text: every
//! `crate::` and `super::` path in every file under `src/` (test modules
//! excluded) must name a module of the file's own layer or below, sources
//! never reach sinks or output, sinks never reach sources, and the modules
//! form no import cycle. The layer table itself is the one `src/lib.rs`
//! and ARCHITECTURE.md show: both are parsed and compared with it.
//!
//! Paths are read from the text, not from the compiler, so the check sees
//! what a reviewer sees: `use` items and paths written inline alike.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The layer table this test enforces, top-level module by module. The
/// tables heading `src/lib.rs` and ARCHITECTURE.md must say the same
/// (`every_layer_table_is_the_one_this_test_enforces`).
const LAYERS: [(&str, u8); 20] = [
    ("util", 0),
    ("scan", 1),
    ("surface", 1),
    ("cad", 1),
    ("mesh", 1),
    ("linalg", 1),
    ("diffusion", 1),
    ("areal", 1),
    ("pipeline", 1),
    ("verdict", 1),
    ("protocol", 1),
    ("sim", 1),
    ("config", 2),
    ("output", 3),
    ("runtime", 3),
    ("sources", 4),
    ("sinks", 4),
    ("history", 4),
    ("http", 4),
    ("daemon", 5),
];

/// The layer of a top-level module of the crate.
fn layer(top: &str) -> Option<u8> {
    match top {
        // The binary and the module list sit above everything.
        "main" | "lib" => Some(6),
        _ => LAYERS.iter().find(|(m, _)| *m == top).map(|&(_, l)| l),
    }
}

/// Pairs of top-level modules that must not import each other (in this
/// direction) although their layers would allow it.
const FORBIDDEN: [(&str, &str); 7] = [
    ("sources", "sinks"),
    ("sources", "output"),
    ("sinks", "sources"),
    ("history", "sources"),
    ("history", "sinks"),
    ("http", "sources"),
    ("http", "sinks"),
];

/// The module path of a file: `src/a/b.rs` and `src/a/b/mod.rs` are
/// `["a", "b"]`; `src/lib.rs` is `["lib"]`.
fn module_of(rel: &Path) -> Vec<String> {
    let mut parts: Vec<String> = rel
        .with_extension("")
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    if parts.last().is_some_and(|p| p == "mod") {
        parts.pop();
    }
    parts
}

/// The source without its `#[cfg(test)] mod …` blocks and comments.
fn code_of(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    let mut lines = text.lines().enumerate().peekable();
    while let Some((n, line)) = lines.next() {
        let t = line.trim();
        if t == "#[cfg(test)]" {
            if let Some((_, next)) = lines.peek() {
                let next = next.trim_start();
                if next.starts_with("mod ") || next.starts_with("pub(crate) mod ") {
                    // Skip the block by brace depth.
                    let mut depth = 0i32;
                    let mut opened = false;
                    for (_, l) in lines.by_ref() {
                        depth += l.matches('{').count() as i32 - l.matches('}').count() as i32;
                        opened |= l.contains('{');
                        if opened && depth <= 0 {
                            break;
                        }
                    }
                    continue;
                }
            }
        }
        let code = match line.find("//") {
            Some(k) => &line[..k],
            None => line,
        };
        out.push((n + 1, code.to_string()));
    }
    out
}

/// Every path that starts with `crate::` or `super::` in `code`, with `{}`
/// groups expanded: `crate::{a::b, c}` gives `crate::a::b` and `crate::c`.
fn paths_in(code: &str) -> Vec<Vec<String>> {
    let bytes = code.as_bytes();
    let mut out = Vec::new();
    let mut k = 0;
    while k < bytes.len() {
        if !code.is_char_boundary(k) {
            k += 1;
            continue;
        }
        let starts = ["crate::", "super::"]
            .iter()
            .any(|p| code[k..].starts_with(p));
        let boundary = k == 0 || !(bytes[k - 1].is_ascii_alphanumeric() || bytes[k - 1] == b'_');
        if starts && boundary {
            let (paths, end) = parse_path(code, k, Vec::new());
            out.extend(paths);
            k = end.max(k + 1);
        } else {
            k += 1;
        }
    }
    out
}

/// Parses a path (with groups) at byte `k`; returns the paths and the end.
fn parse_path(code: &str, mut k: usize, prefix: Vec<String>) -> (Vec<Vec<String>>, usize) {
    let b = code.as_bytes();
    let mut segs = prefix;
    loop {
        while k < b.len() && b[k] == b' ' {
            k += 1;
        }
        if k < b.len() && b[k] == b'{' {
            let mut out = Vec::new();
            k += 1;
            loop {
                while k < b.len() && (b[k] == b' ' || b[k] == b',') {
                    k += 1;
                }
                if k >= b.len() || b[k] == b'}' {
                    return (out, k + 1);
                }
                let (inner, end) = parse_path(code, k, segs.clone());
                out.extend(inner);
                if end <= k {
                    return (out, k + 1);
                }
                k = end;
            }
        }
        let start = k;
        while k < b.len() && (b[k].is_ascii_alphanumeric() || b[k] == b'_' || b[k] == b'*') {
            k += 1;
        }
        if k > start {
            segs.push(code[start..k].to_string());
        }
        if code[k..].starts_with("::") {
            k += 2;
        } else {
            return (vec![segs], k);
        }
    }
}

/// The module a path names: `super` resolved against `from`, then the
/// longest prefix that is a module of the crate.
fn target(
    from: &[String],
    path: &[String],
    modules: &BTreeSet<Vec<String>>,
) -> Option<Vec<String>> {
    let mut base: Vec<String> = Vec::new();
    let mut rest = path;
    match path.first().map(String::as_str) {
        Some("crate") => rest = &path[1..],
        Some("super") => {
            base = from.to_vec();
            while rest.first().is_some_and(|s| s == "super") {
                base.pop();
                rest = &rest[1..];
            }
        }
        _ => return None,
    }
    let mut full = base.clone();
    full.extend(rest.iter().cloned());
    (1..=full.len())
        .rev()
        .map(|n| full[..n].to_vec())
        .find(|m| modules.contains(m))
        .or_else(|| (!base.is_empty()).then_some(base))
}

#[derive(Debug, PartialEq)]
struct Violation {
    file: String,
    line: usize,
    message: String,
}

/// Checks one file's text; `modules` is every module of the crate.
fn check_file(
    rel: &Path,
    text: &str,
    modules: &BTreeSet<Vec<String>>,
) -> (Vec<Violation>, BTreeSet<Vec<String>>) {
    let from = module_of(rel);
    let top = from.first().cloned().unwrap_or_default();
    let mut violations = Vec::new();
    let mut edges = BTreeSet::new();
    let Some(own) = layer(&top) else {
        violations.push(Violation {
            file: rel.display().to_string(),
            line: 1,
            message: format!("module `{top}` has no layer: add it to the table in src/lib.rs and tests/layers.rs"),
        });
        return (violations, edges);
    };
    for (line, code) in code_of(text) {
        for path in paths_in(&code) {
            let Some(to) = target(&from, &path, modules) else {
                continue;
            };
            let to_top = to[0].as_str();
            let Some(theirs) = layer(to_top) else {
                continue;
            };
            let shown = path.join("::");
            if theirs > own {
                violations.push(Violation {
                    file: rel.display().to_string(),
                    line,
                    message: format!(
                        "`{shown}` reaches layer {theirs} (`{to_top}`) but `{top}` is layer {own} and may import only layers 0 to {own}"
                    ),
                });
            }
            if FORBIDDEN.contains(&(top.as_str(), to_top)) {
                violations.push(Violation {
                    file: rel.display().to_string(),
                    line,
                    message: format!("`{shown}`: `{top}` must not import `{to_top}`"),
                });
            }
            if to != from {
                edges.insert(to);
            }
        }
    }
    (violations, edges)
}

fn source_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            source_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

fn crate_files() -> (PathBuf, Vec<PathBuf>, BTreeSet<Vec<String>>) {
    // FREEFORMD_LAYERS_SRC checks another tree (to see the rule fail on it).
    let src = std::env::var_os("FREEFORMD_LAYERS_SRC")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("src"));
    let mut files = Vec::new();
    source_files(&src, &mut files);
    files.sort();
    let modules = files
        .iter()
        .map(|f| module_of(f.strip_prefix(&src).unwrap()))
        .collect();
    (src, files, modules)
}

/// A cycle in `graph`, as the modules along it, if there is one.
fn find_cycle(graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>) -> Option<Vec<String>> {
    fn visit(
        n: &Vec<String>,
        graph: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>,
        state: &mut BTreeMap<Vec<String>, u8>,
        stack: &mut Vec<Vec<String>>,
    ) -> Option<Vec<String>> {
        state.insert(n.clone(), 1);
        stack.push(n.clone());
        for m in graph.get(n).into_iter().flatten() {
            match state.get(m) {
                Some(1) => {
                    let at = stack.iter().position(|s| s == m).unwrap_or(0);
                    let mut c: Vec<String> = stack[at..].iter().map(|s| s.join("::")).collect();
                    c.push(m.join("::"));
                    return Some(c);
                }
                Some(_) => {}
                None => {
                    if let Some(c) = visit(m, graph, state, stack) {
                        return Some(c);
                    }
                }
            }
        }
        stack.pop();
        state.insert(n.clone(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for n in graph.keys() {
        if !state.contains_key(n) {
            let mut stack = Vec::new();
            if let Some(c) = visit(n, graph, &mut state, &mut stack) {
                return Some(c);
            }
        }
    }
    None
}

/// Every file's violations and import edges, by module.
type Checked = Vec<(Vec<String>, Vec<Violation>, BTreeSet<Vec<String>>)>;

fn check_crate() -> Checked {
    let (src, files, modules) = crate_files();
    files
        .iter()
        .map(|f| {
            let rel = f.strip_prefix(&src).unwrap();
            let text = std::fs::read_to_string(f).unwrap();
            let (v, edges) = check_file(rel, &text, &modules);
            (module_of(rel), v, edges)
        })
        .collect()
}

#[test]
fn every_import_in_src_goes_to_its_own_layer_or_below() {
    let all: Vec<Violation> = check_crate().into_iter().flat_map(|c| c.1).collect();
    let report: Vec<String> = all
        .iter()
        .map(|v| format!("src/{}:{}: {}", v.file, v.line, v.message))
        .collect();
    assert!(
        report.is_empty(),
        "layer rule broken:\n{}",
        report.join("\n")
    );
}

#[test]
fn the_modules_of_src_import_each_other_without_a_cycle() {
    let graph: BTreeMap<_, _> = check_crate().into_iter().map(|c| (c.0, c.2)).collect();
    assert_eq!(find_cycle(&graph), None, "an import cycle");
}

#[test]
fn a_wrong_import_is_reported_with_its_file_and_line() {
    let (_, _, modules) = crate_files();
    let text = "//! A source.\nuse crate::protocol::cmml;\nuse crate::{util::fs, sinks::mqtt::MqttSink};\n\n#[cfg(test)]\nmod tests {\n    use crate::daemon::run;\n}\n";
    let (v, _) = check_file(Path::new("sources/serial.rs"), text, &modules);
    assert_eq!(v.len(), 1, "{v:?}");
    assert_eq!((v[0].file.as_str(), v[0].line), ("sources/serial.rs", 3));
    assert!(
        v[0].message.contains("must not import `sinks`"),
        "{}",
        v[0].message
    );
    // Upwards, through `super::` from a nested module.
    let (v, _) = check_file(
        Path::new("config/instrument.rs"),
        "fn f() { super::super::runtime::sd_notify(\"x\"); }\n",
        &modules,
    );
    assert_eq!(v.len(), 1, "{v:?}");
    assert!(
        v[0].message
            .contains("layer 3 (`runtime`) but `config` is layer 2"),
        "{}",
        v[0].message
    );
    // And a cycle is found.
    let a = vec!["a".to_string()];
    let b = vec!["b".to_string()];
    let graph = BTreeMap::from([
        (a.clone(), BTreeSet::from([b.clone()])),
        (b.clone(), BTreeSet::from([a.clone()])),
    ]);
    assert!(find_cycle(&graph).is_some());
}

/// The layer table in a document: the first Markdown table whose header
/// starts with `layer`, in plain Markdown or in `//!` doc comments. Each
/// module is the back-quoted words of a row's second cell, without a
/// trailing `/` or `.rs` (ARCHITECTURE.md writes `surface/` and
/// `runtime.rs`). An error names the line.
fn layer_table(text: &str) -> Result<BTreeMap<String, u8>, String> {
    let mut table = BTreeMap::new();
    let mut in_table = false;
    for (n, line) in text.lines().enumerate() {
        let row = line.trim_start().trim_start_matches("//!").trim();
        let Some(cells) = row
            .strip_prefix('|')
            .map(|r| r.split('|').map(str::trim).collect::<Vec<_>>())
        else {
            if in_table {
                break;
            }
            continue;
        };
        if !in_table {
            in_table = cells.first() == Some(&"layer");
            continue;
        }
        if cells
            .iter()
            .all(|c| c.chars().all(|ch| ch == '-' || ch == ':'))
        {
            continue;
        }
        let layer: u8 = cells[0]
            .parse()
            .map_err(|_| format!("line {}: layer {:?} is not a number", n + 1, cells[0]))?;
        let modules = cells.get(1).copied().unwrap_or_default();
        for name in modules.split('`').skip(1).step_by(2) {
            let name = name
                .trim_end_matches('/')
                .trim_end_matches(".rs")
                .to_string();
            if let Some(other) = table.insert(name.clone(), layer) {
                if other != layer {
                    return Err(format!(
                        "line {}: `{name}` is in layers {other} and {layer}",
                        n + 1
                    ));
                }
            }
        }
    }
    if table.is_empty() {
        return Err("no table with a `layer` column".into());
    }
    Ok(table)
}

/// How the table in `doc` differs from [`LAYERS`], one sentence each.
fn table_differences(doc: &str, table: &BTreeMap<String, u8>) -> Vec<String> {
    let mut out = Vec::new();
    for (module, layer) in LAYERS {
        match table.get(module) {
            None => out.push(format!(
                "{doc} does not list `{module}` (layer {layer} in tests/layers.rs)"
            )),
            Some(&l) if l != layer => out.push(format!(
                "{doc} puts `{module}` in layer {l}, tests/layers.rs in layer {layer}"
            )),
            Some(_) => {}
        }
    }
    for (module, l) in table {
        if !LAYERS.iter().any(|(m, _)| m == module) {
            out.push(format!(
                "{doc} lists `{module}` (layer {l}), which tests/layers.rs does not"
            ));
        }
    }
    out
}

#[test]
fn every_layer_table_is_the_one_this_test_enforces() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut report = Vec::new();
    for doc in ["src/lib.rs", "ARCHITECTURE.md"] {
        let text = std::fs::read_to_string(root.join(doc)).unwrap();
        match layer_table(&text) {
            Ok(table) => report.extend(table_differences(doc, &table)),
            Err(e) => report.push(format!("{doc}: {e}")),
        }
    }
    assert!(
        report.is_empty(),
        "layer tables differ:\n{}",
        report.join("\n")
    );
}

#[test]
fn a_layer_table_that_differs_is_reported_module_by_module() {
    // LAYERS written as ARCHITECTURE.md writes it, then changed: `sim` one
    // layer up, `http` left out, a module the test does not know added.
    let mut text = String::from("## Layers\n\n| layer | modules | owns |\n|---|---|---|\n");
    for (module, layer) in LAYERS {
        let (module, layer) = match module {
            "http" => continue,
            "sim" => ("sim/", 2),
            "runtime" => ("runtime.rs", layer),
            m => (m, layer),
        };
        text.push_str(&format!("| {layer} | `{module}` | what it is |\n"));
    }
    text.push_str("| 4 | `plugins/` | new |\n\nAfter the table: `ignored`.\n");
    let table = layer_table(&text).unwrap();
    assert_eq!(
        table_differences("ARCHITECTURE.md", &table),
        [
            "ARCHITECTURE.md puts `sim` in layer 2, tests/layers.rs in layer 1",
            "ARCHITECTURE.md does not list `http` (layer 4 in tests/layers.rs)",
            "ARCHITECTURE.md lists `plugins` (layer 4), which tests/layers.rs does not",
        ]
    );
    // The same table in doc comments, as src/lib.rs holds it, reads the same.
    let doc: String = text.lines().map(|l| format!("//! {l}\n")).collect();
    assert_eq!(layer_table(&doc).unwrap(), table);
    // A row that is not a layer, and a document without a table, are errors.
    assert_eq!(
        layer_table("| layer | modules |\n|---|---|\n| one | `util` |\n"),
        Err("line 3: layer \"one\" is not a number".to_string())
    );
    assert!(layer_table("no table here\n").is_err());
}

//! The exchange structure's grammar on the tokens: `ISO-10303-21;`, the
//! HEADER section, one or more DATA sections of entity instances `#n =
//! NAME(...)` (simple) or `#n = (A(...) B(...) ...)` (complex), `ENDSEC;`
//! and `END-ISO-10303-21;`. Instances may come in any order and refer to
//! instances later in the file; the table keeps the file order (faces are
//! numbered in it).
//!
//! Bounded: at most [`MAX_ENTITIES`] instances and lists nested at most
//! [`MAX_DEPTH`] deep (the parser recurses once per level), so a hostile
//! file is a located sentence, not a stack overflow.

use super::lexer::{Kind, Token};
use std::collections::HashMap;

/// One parameter value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Integer(i64),
    Real(f64),
    Str(String),
    Enumeration(String),
    Binary(String),
    Ref(u64),
    List(Vec<Value>),
    /// A typed parameter, `LENGTH_MEASURE(1.5)`.
    Typed(String, Box<Value>),
    /// `$`.
    Null,
    /// `*`.
    Derived,
}

/// One simple record: an entity type's name and its parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Record {
    pub name: String,
    pub params: Vec<Value>,
}

/// One entity instance: its records (one for a simple instance, the
/// partial types of a complex one) and the line it starts on.
#[derive(Clone, Debug, PartialEq)]
pub struct Instance {
    pub id: u64,
    pub line: usize,
    pub records: Vec<Record>,
}

impl Instance {
    /// The record of entity type `name`, simple or part of a complex one.
    pub fn record(&self, name: &str) -> Option<&Record> {
        self.records.iter().find(|r| r.name == name)
    }

    /// The type name as a person reads it: `CIRCLE`, or the partial types
    /// of a complex instance `(A B C)`.
    pub(crate) fn type_name(&self) -> String {
        match self.records.as_slice() {
            [r] => r.name.clone(),
            rs => {
                let names: Vec<&str> = rs.iter().map(|r| r.name.as_str()).collect();
                format!("({})", names.join(" "))
            }
        }
    }
}

/// The DATA sections: every instance by its number, and the numbers in
/// file order.
#[derive(Clone, Debug, Default)]
pub struct Table {
    pub instances: HashMap<u64, Instance>,
    pub order: Vec<u64>,
    /// The FILE_SCHEMA names of the header (AP203's CONFIG_CONTROL_DESIGN,
    /// AP214's AUTOMOTIVE_DESIGN, AP242's AP242_MANAGED_MODEL_BASED_3D_
    /// ENGINEERING...), for the log.
    pub schemas: Vec<String>,
}

/// At most this many entity instances (a 140-face part has 6 000; a
/// large assembly a few million).
pub(crate) const MAX_ENTITIES: usize = 20_000_000;

/// Lists nest at most this deep (a B-spline surface's control points are
/// three deep, its weights two).
pub(crate) const MAX_DEPTH: usize = 32;

/// Why the tokens are not an exchange structure: the line and a sentence.
#[derive(Clone, Debug, PartialEq)]
pub struct SyntaxError {
    pub line: usize,
    pub message: String,
}

fn err<T>(line: usize, message: impl Into<String>) -> Result<T, SyntaxError> {
    Err(SyntaxError {
        line,
        message: message.into(),
    })
}

/// The table of `tokens`.
pub fn parse(tokens: &[Token]) -> Result<Table, SyntaxError> {
    let mut p = Parser { tokens, at: 0 };
    p.expect_start()?;
    let mut table = Table::default();
    let mut data = false;
    loop {
        let line = p.line();
        match p.bump().cloned() {
            None => {
                let what = match data {
                    true => "the file ends before END-ISO-10303-21; (truncated?)",
                    false => "the file ends before its DATA section (truncated?)",
                };
                return err(line, what);
            }
            Some(Kind::End) => {
                p.expect(Kind::Semicolon, "END-ISO-10303-21")?;
                break;
            }
            Some(Kind::Keyword(k)) if k == "HEADER" => {
                p.expect(Kind::Semicolon, "HEADER")?;
                table.schemas = p.header()?;
            }
            Some(Kind::Keyword(k)) if k == "DATA" => {
                // Edition 3: DATA('name', ('SCHEMA'));
                if p.peek() == Some(&Kind::Open) {
                    p.value(0)?;
                }
                p.expect(Kind::Semicolon, "DATA")?;
                p.data(&mut table)?;
                data = true;
            }
            Some(Kind::Keyword(k)) => {
                // ANCHOR, REFERENCE, SIGNATURE (edition 3): nothing of the
                // geometry; skipped to their ENDSEC.
                p.skip_section(&k, line)?;
            }
            Some(other) => return err(line, format!("expected a section, found {}", show(&other))),
        }
    }
    if !data {
        return err(p.line(), "the file has no DATA section");
    }
    Ok(table)
}

struct Parser<'a> {
    tokens: &'a [Token],
    at: usize,
}

impl Parser<'_> {
    fn peek(&self) -> Option<&Kind> {
        self.tokens.get(self.at).map(|t| &t.kind)
    }

    /// The line of the next token (or of the last one at the end).
    fn line(&self) -> usize {
        self.tokens
            .get(self.at)
            .or(self.tokens.last())
            .map_or(1, |t| t.line)
    }

    fn bump(&mut self) -> Option<&Kind> {
        let t = self.tokens.get(self.at)?;
        self.at += 1;
        Some(&t.kind)
    }

    fn expect(&mut self, want: Kind, after: &str) -> Result<(), SyntaxError> {
        let line = self.line();
        match self.bump() {
            Some(k) if *k == want => Ok(()),
            Some(k) => err(
                line,
                format!("expected {} after {after}, found {}", show(&want), show(k)),
            ),
            None => err(line, format!("the file ends after {after} (truncated?)")),
        }
    }

    fn expect_start(&mut self) -> Result<(), SyntaxError> {
        match self.bump() {
            Some(Kind::Start) => self.expect(Kind::Semicolon, "ISO-10303-21"),
            _ => err(
                1,
                "this is not a STEP file: it does not start with ISO-10303-21; (ISO 10303-21)",
            ),
        }
    }

    /// The header's entities, keeping FILE_SCHEMA's names.
    fn header(&mut self) -> Result<Vec<String>, SyntaxError> {
        let mut schemas = Vec::new();
        loop {
            let line = self.line();
            match self.bump().cloned() {
                Some(Kind::Keyword(k)) if k == "ENDSEC" => {
                    self.expect(Kind::Semicolon, "ENDSEC")?;
                    return Ok(schemas);
                }
                Some(Kind::Keyword(k)) => {
                    let v = self.value(0)?;
                    self.expect(Kind::Semicolon, &k)?;
                    if k == "FILE_SCHEMA" {
                        collect_strings(&v, &mut schemas);
                    }
                }
                None => return err(line, "the file ends inside its HEADER section (truncated?)"),
                Some(other) => {
                    return err(
                        line,
                        format!("expected a header entity, found {}", show(&other)),
                    )
                }
            }
        }
    }

    fn skip_section(&mut self, name: &str, line: usize) -> Result<(), SyntaxError> {
        loop {
            match self.bump() {
                Some(Kind::Keyword(k)) if k == "ENDSEC" => {
                    return self.expect(Kind::Semicolon, "ENDSEC");
                }
                Some(_) => {}
                None => {
                    return err(
                        line,
                        format!("the {name} section is never closed by ENDSEC;"),
                    )
                }
            }
        }
    }

    fn data(&mut self, table: &mut Table) -> Result<(), SyntaxError> {
        loop {
            let line = self.line();
            match self.bump().cloned() {
                Some(Kind::Keyword(k)) if k == "ENDSEC" => {
                    return self.expect(Kind::Semicolon, "ENDSEC");
                }
                Some(Kind::Instance(id)) => {
                    self.expect(Kind::Equals, &format!("#{id}"))?;
                    let records = self.instance_body(id)?;
                    self.expect(Kind::Semicolon, &format!("instance #{id}"))?;
                    if table.instances.len() >= MAX_ENTITIES {
                        return err(line, format!("more than {MAX_ENTITIES} entity instances"));
                    }
                    let instance = Instance { id, line, records };
                    if let Some(first) = table.instances.insert(id, instance) {
                        return err(
                            line,
                            format!(
                                "instance #{id} is defined twice (first on line {})",
                                first.line
                            ),
                        );
                    }
                    table.order.push(id);
                }
                None => {
                    return err(line, "the file ends inside its DATA section (truncated?)");
                }
                Some(other) => {
                    return err(
                        line,
                        format!("expected an instance #n = ..., found {}", show(&other)),
                    )
                }
            }
        }
    }

    /// `NAME(params)` or `(A(params) B(params) ...)`.
    fn instance_body(&mut self, id: u64) -> Result<Vec<Record>, SyntaxError> {
        let line = self.line();
        match self.peek() {
            Some(Kind::Keyword(_)) => Ok(vec![self.record()?]),
            Some(Kind::Open) => {
                self.at += 1;
                let mut records = Vec::new();
                while let Some(Kind::Keyword(_)) = self.peek() {
                    records.push(self.record()?);
                }
                self.expect(Kind::Close, &format!("the partial types of #{id}"))?;
                if records.is_empty() {
                    return err(
                        line,
                        format!("the complex instance #{id} has no partial type"),
                    );
                }
                Ok(records)
            }
            _ => err(line, format!("#{id} = is not followed by an entity type")),
        }
    }

    fn record(&mut self) -> Result<Record, SyntaxError> {
        let line = self.line();
        let Some(Kind::Keyword(name)) = self.bump().cloned() else {
            return err(line, "expected an entity type");
        };
        match self.value(0)? {
            Value::List(params) => Ok(Record { name, params }),
            _ => err(
                line,
                format!("{name} is not followed by its parameters (...)"),
            ),
        }
    }

    /// One parameter: a list, a typed parameter or a simple value.
    fn value(&mut self, depth: usize) -> Result<Value, SyntaxError> {
        let line = self.line();
        if depth > MAX_DEPTH {
            return err(line, format!("lists nested more than {MAX_DEPTH} deep"));
        }
        let Some(kind) = self.bump().cloned() else {
            return err(line, "the file ends inside a parameter list (truncated?)");
        };
        Ok(match kind {
            Kind::Open => {
                let mut items = Vec::new();
                if self.peek() == Some(&Kind::Close) {
                    self.at += 1;
                    return Ok(Value::List(items));
                }
                loop {
                    items.push(self.value(depth + 1)?);
                    let line = self.line();
                    match self.bump() {
                        Some(Kind::Comma) => {}
                        Some(Kind::Close) => break,
                        Some(k) => {
                            return err(
                                line,
                                format!("expected , or ) in a list, found {}", show(k)),
                            )
                        }
                        None => return err(line, "the file ends inside a list (truncated?)"),
                    }
                }
                Value::List(items)
            }
            Kind::Keyword(name) => {
                let inner = self.value(depth + 1)?;
                let Value::List(mut items) = inner else {
                    return err(line, format!("{name} is not followed by (...)"));
                };
                match items.len() {
                    1 => Value::Typed(name, Box::new(items.remove(0))),
                    _ => Value::Typed(name, Box::new(Value::List(items))),
                }
            }
            Kind::Integer(i) => Value::Integer(i),
            Kind::Real(x) => Value::Real(x),
            Kind::Str(s) => Value::Str(s),
            Kind::Enumeration(e) => Value::Enumeration(e),
            Kind::Binary(b) => Value::Binary(b),
            Kind::Instance(id) => Value::Ref(id),
            Kind::Dollar => Value::Null,
            Kind::Star => Value::Derived,
            other => {
                return err(
                    line,
                    format!("expected a parameter, found {}", show(&other)),
                )
            }
        })
    }
}

fn collect_strings(v: &Value, out: &mut Vec<String>) {
    match v {
        Value::Str(s) => out.push(s.clone()),
        Value::List(items) => items.iter().for_each(|i| collect_strings(i, out)),
        _ => {}
    }
}

/// A token as a person reads it in an error.
fn show(k: &Kind) -> String {
    match k {
        Kind::Start => "ISO-10303-21".into(),
        Kind::End => "END-ISO-10303-21".into(),
        Kind::Keyword(w) => w.clone(),
        Kind::Instance(n) => format!("#{n}"),
        Kind::Integer(i) => i.to_string(),
        Kind::Real(x) => x.to_string(),
        Kind::Str(_) => "a string".into(),
        Kind::Enumeration(e) => format!(".{e}."),
        Kind::Binary(_) => "a binary".into(),
        Kind::Open => "(".into(),
        Kind::Close => ")".into(),
        Kind::Comma => ",".into(),
        Kind::Semicolon => ";".into(),
        Kind::Equals => "=".into(),
        Kind::Dollar => "$".into(),
        Kind::Star => "*".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::super::lexer::tokenize;
    use super::*;

    fn table(text: &str) -> Result<Table, SyntaxError> {
        parse(&tokenize(text.as_bytes()).unwrap())
    }

    const HEAD: &str =
        "ISO-10303-21;\nHEADER;\nFILE_SCHEMA(('AUTOMOTIVE_DESIGN'));\nENDSEC;\nDATA;\n";

    #[test]
    fn simple_complex_and_forward_referenced_instances_are_kept_in_file_order() {
        let text = format!(
            "{HEAD}#9=B(#2,(1,2.5),.T.,LENGTH_MEASURE(1.E-3),$,*);\n#2=(A()C('x'));\nENDSEC;\nEND-ISO-10303-21;\n"
        );
        let t = table(&text).unwrap();
        assert_eq!(t.order, vec![9, 2]);
        assert_eq!(t.schemas, vec!["AUTOMOTIVE_DESIGN".to_string()]);
        let b = &t.instances[&9];
        assert_eq!(b.line, 6);
        assert_eq!(b.records[0].params[0], Value::Ref(2));
        assert_eq!(
            b.records[0].params[3],
            Value::Typed("LENGTH_MEASURE".into(), Box::new(Value::Real(1e-3)))
        );
        assert_eq!(t.instances[&2].type_name(), "(A C)");
        assert!(t.instances[&2].record("C").is_some());
    }

    #[test]
    fn a_truncated_file_says_so_with_its_last_line() {
        let text = format!("{HEAD}#1=A(1,\n");
        let e = table(&text).unwrap_err();
        assert_eq!(e.line, 6);
        assert!(e.message.contains("truncated"), "{e:?}");
        let e = table(&format!("{HEAD}#1=A(1);\nENDSEC;\n")).unwrap_err();
        assert!(e.message.contains("END-ISO-10303-21"), "{e:?}");
        let e = table("solid x\nfacet").unwrap_err();
        assert!(e.message.contains("not a STEP file"), "{e:?}");
    }

    #[test]
    fn over_deep_lists_and_duplicate_instances_are_refused_at_their_line() {
        let deep = format!(
            "{HEAD}#1=A({}{});\nENDSEC;\nEND-ISO-10303-21;\n",
            "(".repeat(100_000),
            ")".repeat(100_000)
        );
        let e = table(&deep).unwrap_err();
        assert!(e.message.contains("nested more than 32"), "{e:?}");
        let twice = format!("{HEAD}#1=A();\n#1=B();\nENDSEC;\nEND-ISO-10303-21;\n");
        let e = table(&twice).unwrap_err();
        assert_eq!(
            (e.line, e.message.as_str()),
            (7, "instance #1 is defined twice (first on line 6)")
        );
    }
}

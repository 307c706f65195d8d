//! A lattice scan: probe points indexed by lattice node `(i, j)`, and its CSV
//! form (`i,j,x,y,z`, the input of `freeformd process` and the `scan.csv`
//! the daemon writes).

use std::fmt;

/// Probe points on an `nu × nv` lattice; a node is `None` where the probe
/// failed or never reported. Node `(i, j)` is stored at `i * nv + j`.
#[derive(Clone, Debug, PartialEq)]
pub struct Scan {
    pub nu: usize,
    pub nv: usize,
    pub nodes: Vec<Option<[f64; 3]>>,
}

impl Scan {
    /// An empty lattice (no node measured yet).
    pub fn new(nu: usize, nv: usize) -> Self {
        Scan {
            nu,
            nv,
            nodes: vec![None; nu * nv],
        }
    }

    pub fn get(&self, i: usize, j: usize) -> Option<[f64; 3]> {
        self.nodes[i * self.nv + j]
    }

    pub fn set(&mut self, i: usize, j: usize, p: [f64; 3]) {
        self.nodes[i * self.nv + j] = Some(p);
    }

    /// Number of measured nodes.
    pub fn measured(&self) -> usize {
        self.nodes.iter().filter(|n| n.is_some()).count()
    }

    pub fn is_complete(&self) -> bool {
        self.nodes.iter().all(|n| n.is_some())
    }

    /// Measured nodes as `(i, j, point)` in `(i, j)` order.
    pub fn iter_measured(&self) -> impl Iterator<Item = (usize, usize, [f64; 3])> + '_ {
        let nv = self.nv;
        self.nodes
            .iter()
            .enumerate()
            .filter_map(move |(k, n)| n.map(|p| (k / nv, k % nv, p)))
    }

    /// Parses a scan CSV. Header must name `i,j,x,y,z` (any order, extra
    /// columns ignored); `#` lines and blank lines are skipped.
    pub fn from_csv(text: &str) -> Result<Scan, CsvError> {
        let mut lines = text
            .lines()
            .enumerate()
            .map(|(n, l)| (n + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
        let (_, header) = lines.next().ok_or(CsvError::Empty)?;
        let names: Vec<&str> = header.split(',').map(|s| s.trim()).collect();
        let col = |name: &str| -> Result<usize, CsvError> {
            names
                .iter()
                .position(|n| n.eq_ignore_ascii_case(name))
                .ok_or_else(|| CsvError::MissingColumn(name.to_string()))
        };
        let cols = [col("i")?, col("j")?, col("x")?, col("y")?, col("z")?];
        let ncols = cols.iter().max().map_or(0, |m| m + 1);

        let mut rows: Vec<(usize, usize, [f64; 3], usize)> = Vec::new();
        for (line_no, line) in lines {
            let fields: Vec<&str> = line.split(',').map(|s| s.trim()).collect();
            if fields.len() < ncols {
                return Err(CsvError::Row {
                    line: line_no,
                    reason: format!("expected at least {ncols} fields, found {}", fields.len()),
                });
            }
            let index = |c: usize, name: &str| -> Result<usize, CsvError> {
                fields[c].parse::<usize>().map_err(|_| CsvError::Row {
                    line: line_no,
                    reason: format!("{name} = {:?} is not a non-negative integer", fields[c]),
                })
            };
            let coord = |c: usize, name: &str| -> Result<f64, CsvError> {
                let v = fields[c].parse::<f64>().map_err(|_| CsvError::Row {
                    line: line_no,
                    reason: format!("{name} = {:?} is not a number", fields[c]),
                })?;
                if v.is_finite() {
                    Ok(v)
                } else {
                    Err(CsvError::Row {
                        line: line_no,
                        reason: format!("{name} = {:?} is not finite", fields[c]),
                    })
                }
            };
            let i = index(cols[0], "i")?;
            let j = index(cols[1], "j")?;
            let p = [
                coord(cols[2], "x")?,
                coord(cols[3], "y")?,
                coord(cols[4], "z")?,
            ];
            rows.push((i, j, p, line_no));
        }
        if rows.is_empty() {
            return Err(CsvError::NoRows);
        }
        let nu = rows.iter().map(|r| r.0).max().unwrap_or(0) + 1;
        let nv = rows.iter().map(|r| r.1).max().unwrap_or(0) + 1;
        let cells = nu
            .checked_mul(nv)
            .filter(|&c| c <= MAX_NODES)
            .ok_or(CsvError::TooLarge { nu, nv })?;
        let mut scan = Scan {
            nu,
            nv,
            nodes: vec![None; cells],
        };
        let mut first_line = vec![0usize; cells];
        for (i, j, p, line) in rows {
            let k = i * nv + j;
            match scan.nodes[k] {
                None => {
                    scan.nodes[k] = Some(p);
                    first_line[k] = line;
                }
                Some(q) if q == p => {}
                Some(_) => {
                    return Err(CsvError::Conflict {
                        i,
                        j,
                        first: first_line[k],
                        second: line,
                    })
                }
            }
        }
        Ok(scan)
    }

    /// Writes the scan as CSV (`i,j,x,y,z`, measured nodes in `(i, j)` order,
    /// coordinates with round-trip precision).
    pub fn to_csv(&self) -> String {
        let mut out = String::with_capacity(self.nodes.len() * 48 + 16);
        out.push_str("i,j,x,y,z\n");
        for (i, j, p) in self.iter_measured() {
            use std::fmt::Write;
            let _ = writeln!(out, "{i},{j},{},{},{}", p[0], p[1], p[2]);
        }
        out
    }
}

/// Largest lattice a CSV may describe; guards against an index typo such as
/// `i = 40000000` allocating gigabytes.
pub const MAX_NODES: usize = 50_000_000;

/// Why a scan CSV could not be read.
#[derive(Debug, Clone, PartialEq)]
pub enum CsvError {
    Empty,
    MissingColumn(String),
    NoRows,
    Row {
        line: usize,
        reason: String,
    },
    Conflict {
        i: usize,
        j: usize,
        first: usize,
        second: usize,
    },
    TooLarge {
        nu: usize,
        nv: usize,
    },
}

impl fmt::Display for CsvError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CsvError::Empty => write!(f, "the file is empty (expected a header line i,j,x,y,z)"),
            CsvError::MissingColumn(c) => {
                write!(f, "the header has no column {c:?} (expected i,j,x,y,z)")
            }
            CsvError::NoRows => write!(f, "the file has a header but no data rows"),
            CsvError::Row { line, reason } => write!(f, "line {line}: {reason}"),
            CsvError::Conflict { i, j, first, second } => write!(
                f,
                "node ({i}, {j}) appears twice with different coordinates (lines {first} and {second})"
            ),
            CsvError::TooLarge { nu, nv } => write!(
                f,
                "the lattice indices describe a {nu} x {nv} lattice, more than {MAX_NODES} nodes"
            ),
        }
    }
}

impl std::error::Error for CsvError {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_any_order_with_comments_extra_columns_and_holes() {
        let text = "# probe run 12\ni,x,j,y,z,probe\n1,1.0,1,2.0,3.5,A\n0,0,0,0,0,B\n\n# gap\n1,1,0,0,0.25,C\n";
        let scan = Scan::from_csv(text).unwrap();
        assert_eq!((scan.nu, scan.nv), (2, 2));
        assert_eq!(scan.get(1, 1), Some([1.0, 2.0, 3.5]));
        assert_eq!(scan.get(1, 0), Some([1.0, 0.0, 0.25]));
        assert_eq!(scan.get(0, 1), None);
        assert_eq!(scan.measured(), 3);
    }

    #[test]
    fn csv_round_trips_bit_for_bit() {
        let mut s = Scan::new(2, 3);
        s.set(0, 0, [0.1, 1.0 / 3.0, -2e-7]);
        s.set(1, 2, [123.456789012345, -0.0, 5.0]);
        let back = Scan::from_csv(&s.to_csv()).unwrap();
        assert_eq!(back.nodes[0], s.nodes[0]);
        assert_eq!(
            back.get(1, 2).map(|p| p[0].to_bits()),
            Some(123.456789012345f64.to_bits())
        );
    }

    #[test]
    fn rejects_bad_input_with_a_reason() {
        assert_eq!(Scan::from_csv(""), Err(CsvError::Empty));
        assert!(matches!(
            Scan::from_csv("a,b,c\n1,2,3"),
            Err(CsvError::MissingColumn(_))
        ));
        assert_eq!(Scan::from_csv("i,j,x,y,z\n"), Err(CsvError::NoRows));
        let nan = Scan::from_csv("i,j,x,y,z\n0,0,1,NaN,2\n").unwrap_err();
        assert!(nan.to_string().contains("line 2") && nan.to_string().contains("not finite"));
        let neg = Scan::from_csv("i,j,x,y,z\n-1,0,1,1,2\n").unwrap_err();
        assert!(neg.to_string().contains("non-negative integer"));
        let dup = Scan::from_csv("i,j,x,y,z\n0,0,1,1,2\n0,0,1,1,2.5\n").unwrap_err();
        assert!(dup.to_string().contains("appears twice"), "{dup}");
        // An identical duplicate is harmless.
        assert!(Scan::from_csv("i,j,x,y,z\n0,0,1,1,2\n0,0,1,1,2\n").is_ok());
        assert!(matches!(
            Scan::from_csv("i,j,x,y,z\n100000,100000,0,0,0\n"),
            Err(CsvError::TooLarge { .. })
        ));
    }
}

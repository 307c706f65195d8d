//! A lattice scan: probe points indexed by lattice node `(i, j)`, and its CSV
//! form (`i,j,x,y,z`, the input of `freeformd process` and the `scan.csv`
//! the daemon writes).
//!
//! Reading is split in two: [`read_scan_file`] (file.rs) takes bytes from
//! the disk under a size bound, [`Scan::from_csv`] (csv.rs) reads the CSV
//! dialects measuring programs write and [`scan_from_qif`] (qif.rs) their
//! QIF 3.0 Results documents. Both refuse with a sentence rather than
//! guess, and neither lets memory follow what a file *declares*: the bounds
//! below are checked before anything of that size is allocated
//! (docs/limits.md lists them all).

mod csv;
mod file;
mod qif;

pub use csv::{CsvError, CsvOptions};
pub use file::{
    qif_scan_of_bytes, read_csv_stream, read_csv_stream_of, read_scan_bytes, read_scan_bytes_of,
    read_scan_file, read_scan_file_with, read_scan_stream, scan_of_bytes, FileDigest,
    ScanFileError,
};
pub use qif::{
    check_depth, format_ranges, looks_like_xml, scan_from_qif, PointSource, QifReadError,
    LATTICE_ATTRIBUTE, MAX_QIF_BYTES, MAX_XML_DEPTH, MAX_XML_NODES, MISSING_ATTRIBUTE,
};

/// Largest input file `freeformd process` reads (1 GiB): a 16 M node lattice
/// with full-precision coordinates is about 1 GB of CSV. Larger regular files
/// are refused from their size before reading; streams and devices are read
/// with `Read::take(MAX_INPUT_BYTES + 1)` and refused when the extra byte
/// arrives.
pub(crate) const MAX_INPUT_BYTES: u64 = 1 << 30;

/// Largest lattice (`nu × nv` nodes, 16 Mi) a CSV may describe; guards
/// against an index typo such as `i = 40000000` allocating gigabytes. It also
/// bounds the number of data rows a CSV may have.
pub const MAX_NODES: usize = 1 << 24;

/// Smallest coverage (distinct measured nodes / `nu × nv`) of the lattice a
/// CSV's indices describe. Below it the indices are wrong (or the file holds
/// something else), and the lattice would be mostly empty memory: the floor
/// keeps the lattice within 100 nodes per point read. Checked before the
/// lattice is allocated.
pub(crate) const MIN_COVERAGE: f64 = 0.01;

/// Longest header or data line (64 KiB): bounds the fields one line can
/// produce.
pub(crate) const MAX_LINE_BYTES: usize = 1 << 16;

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

    /// A complete flat lattice in the plane z = 0, node (i, j) at
    /// (i h, j h): the unit tests' plane.
    #[cfg(test)]
    pub(crate) fn flat(nu: usize, nv: usize, h: f64) -> Self {
        let mut s = Scan::new(nu, nv);
        for i in 0..nu {
            for j in 0..nv {
                s.set(i, j, [i as f64 * h, j as f64 * h, 0.0]);
            }
        }
        s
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

    pub(crate) fn is_complete(&self) -> bool {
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

    /// Parses a scan CSV.
    ///
    /// - A UTF-8 byte-order mark is skipped; lines end in `\n`, `\r\n` or
    ///   `\r`; blank lines and lines starting with `#` are skipped.
    /// - The first other line is the header. The separator is the one of
    ///   `,` `;` tab that makes it name the columns `i, j, x, y, z` (any
    ///   order, any case, quoted or not, a unit such as `X (mm)` or
    ///   `x [mm]` ignored); other columns are ignored.
    /// - Fields may be quoted (`"..."`, `""` for a quote), so a quoted field
    ///   may hold the separator.
    /// - Coordinates may use a decimal comma (`12,345`, with `;` or tab as
    ///   separator, or quoted), but one file uses one decimal mark.
    /// - A row has at most as many fields as the header (trailing empty
    ///   fields do not count) and at least up to its last required column:
    ///   a row with more is refused with its line, so a decimal-comma file
    ///   saved with `,` as separator is never read as other numbers.
    /// - Coordinates must be finite; indices whole numbers from 0.
    /// - Duplicate rows: an exact repeat of a node is read once; the same
    ///   node with different coordinates is refused naming both lines.
    /// - At most [`MAX_NODES`] rows and lattice nodes, at least
    ///   [`MIN_COVERAGE`] of the lattice measured, lines of at most
    ///   [`MAX_LINE_BYTES`]; all checked before the lattice is allocated.
    pub fn from_csv(text: &str) -> Result<Scan, CsvError> {
        csv::parse(text, &CsvOptions::default())
    }

    /// [`Scan::from_csv`] with a fixed separator or decimal mark, or for a
    /// file of x, y, z rows without `i, j` columns, the lattice and order
    /// its rows fill (see [`CsvOptions`]).
    pub(crate) fn from_csv_with(text: &str, opts: &CsvOptions) -> Result<Scan, CsvError> {
        csv::parse(text, opts)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::cmml::ScanOrder;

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
        assert_eq!(Scan::from_csv("\u{feff}# only\n\n"), Err(CsvError::Empty));
        assert!(matches!(
            Scan::from_csv("a,b,c\n1,2,3"),
            Err(CsvError::MissingColumn { .. })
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

    #[test]
    fn the_first_conflict_in_file_order_is_reported() {
        let text = "i,j,x,y,z\n5,5,0,0,0\n1,1,0,0,0\n5,5,0,0,0\n1,1,0,0,1\n5,5,0,0,2\n";
        assert_eq!(
            Scan::from_csv(text),
            Err(CsvError::Conflict {
                i: 1,
                j: 1,
                first: 3,
                second: 5
            })
        );
    }

    #[test]
    fn dialects_read_the_same_lattice() {
        let plain =
            Scan::from_csv("i,j,x,y,z\n0,0,0.5,1,2\n0,1,0.25,-3e-3,4\n1,0,1,1,1\n").unwrap();
        for text in [
            "\u{feff}i,j,x,y,z\n0,0,0.5,1,2\n0,1,0.25,-3e-3,4\n1,0,1,1,1\n",
            "I;J;X;Y;Z\r\n0;0;0,5;1;2\r\n0;1;0,25;-3e-3;4\r\n1;0;1;1;1\r\n;;;;\r\n",
            "\"Z (mm)\"\t\"X (mm)\"\tY\tJ\tI\tnote\n2\t0.5\t1\t0\t0\ta\n4\t0.25\t-3e-3\t1\t0\t\n1\t1\t1\t0\t1\n",
            "\"i\",\"j\",\"x\",\"y\",\"z\"\n\"0\",\"0\",\"0,5\",1,2\n0,1,\"0,25\",-3e-3,4,\n1,0,1,1,1\r",
        ] {
            assert_eq!(Scan::from_csv(text).as_ref(), Ok(&plain), "{text:?}");
        }
    }

    fn lattice(nu: usize, nv: usize, order: ScanOrder) -> CsvOptions {
        CsvOptions {
            lattice: Some((nu, nv)),
            order,
            ..CsvOptions::default()
        }
    }

    #[test]
    fn rows_without_i_j_fill_the_given_lattice_in_its_order() {
        let with_ij = Scan::from_csv(
            "i,j,x,y,z\n0,0,0,0,1\n0,1,0,1,2\n0,2,0,2,3\n1,0,1,0,4\n1,1,1,1,5\n1,2,1,2,6\n",
        )
        .unwrap();
        let raster = "X;Y;Z;Probe\n0;0;1;A\n0;1;2;A\n0;2;3;A\n1;0;4;A\n1;1;5;A\n1;2;6;A\n";
        let got = Scan::from_csv_with(raster, &lattice(2, 3, ScanOrder::Raster));
        assert_eq!(got.as_ref(), Ok(&with_ij));
        // Serpentine: the second row runs back.
        let serpentine = "x,y,z\n0,0,1\n0,1,2\n0,2,3\n1,2,6\n1,1,5\n1,0,4\n";
        let got = Scan::from_csv_with(serpentine, &lattice(2, 3, ScanOrder::Serpentine));
        assert_eq!(got.as_ref(), Ok(&with_ij));
        // With i, j columns the indices win over a configured lattice.
        let text = with_ij.to_csv();
        let got = Scan::from_csv_with(&text, &lattice(3, 2, ScanOrder::Serpentine));
        assert_eq!(got.as_ref(), Ok(&with_ij));
    }

    #[test]
    fn a_row_count_other_than_the_lattice_is_refused_with_both_numbers() {
        let e = Scan::from_csv_with("x,y,z\n0,0,1\n0,1,2\n", &lattice(2, 2, ScanOrder::Raster))
            .unwrap_err();
        assert_eq!(
            e,
            CsvError::LatticeCount {
                rows: 2,
                nu: 2,
                nv: 2
            }
        );
        assert!(e.to_string().contains("2 point rows") && e.to_string().contains("4 nodes"));
        let five = "x,y,z\n0,0,1\n0,1,2\n1,0,1\n1,1,2\n2,2,2\n";
        let e = Scan::from_csv_with(five, &lattice(2, 2, ScanOrder::Raster)).unwrap_err();
        assert!(e.to_string().starts_with("line 6: point row 5"), "{e}");
    }

    #[test]
    fn x_y_z_without_a_lattice_is_refused_saying_what_would_read_it() {
        let e = Scan::from_csv("\u{feff}X;Y;Z\n1;2;3\n").unwrap_err();
        let text = e.to_string();
        for needle in [
            "no column for i, j",
            "lattice = [nu, nv]",
            "--lattice",
            "\"X;Y;Z\"",
        ] {
            assert!(text.contains(needle), "{text} lacks {needle}");
        }
        // One of i, j alone is a wrong file, not a lattice-less one.
        let e = Scan::from_csv_with("i,x,y,z\n0,1,2,3\n", &lattice(1, 1, ScanOrder::Raster))
            .unwrap_err();
        assert!(matches!(e, CsvError::MissingColumn { ref missing, .. } if missing == &["j"]));
    }

    #[test]
    fn a_set_decimal_mark_or_separator_is_held_to() {
        let comma = CsvOptions {
            decimal: Some(','),
            ..CsvOptions::default()
        };
        let point = CsvOptions {
            decimal: Some('.'),
            ..CsvOptions::default()
        };
        let semi = "i;j;x;y;z\n0;0;1,5;2;3\n0;1;1,25;2;3\n";
        let detected = Scan::from_csv(semi).unwrap();
        assert_eq!(detected.get(0, 1), Some([1.25, 2.0, 3.0]));
        assert_eq!(Scan::from_csv_with(semi, &comma).as_ref(), Ok(&detected));
        let e = Scan::from_csv_with(semi, &point).unwrap_err().to_string();
        assert!(
            e.starts_with("line 2: x = \"1,5\" has a decimal comma"),
            "{e}"
        );
        let e = Scan::from_csv_with("i;j;x;y;z\n0;0;1.5;2;3\n", &comma)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("decimal point, but the decimal mark is set to \",\""),
            "{e}"
        );
        // A fixed separator is the only one tried.
        let tab = CsvOptions {
            separator: Some('\t'),
            ..CsvOptions::default()
        };
        let e = Scan::from_csv_with("i,j,x,y,z\n0,0,1,2,3\n", &tab).unwrap_err();
        assert!(matches!(e, CsvError::MissingColumn { .. }), "{e}");
    }

    #[test]
    fn ambiguous_rows_are_refused_never_read_as_other_numbers() {
        let e = Scan::from_csv("i,j,x,y,z\n0,0,1,2,10,348305\n").unwrap_err();
        assert_eq!(e.to_string().split(':').next(), Some("line 2"), "{e}");
        assert!(e.to_string().contains("6 fields"), "{e}");
        let e = Scan::from_csv("i;j;x;y;z\n0;0;1,5;2;3\n0;1;1.5;2;3\n").unwrap_err();
        assert!(
            e.to_string().contains("line 3") && e.to_string().contains("decimal mark"),
            "{e}"
        );
        let e = Scan::from_csv("i;j;x;y;z\n0;0;1.234,5;2;3\n").unwrap_err();
        assert!(e.to_string().contains("not a number"), "{e}");
        let e = Scan::from_csv("i,j,x,y,z\n0,0,1,2\n").unwrap_err();
        assert!(e.to_string().contains("line 2"), "{e}");
        let e = Scan::from_csv("x,y,z,i,j,x\n").unwrap_err();
        assert!(e.to_string().contains("column x twice"), "{e}");
        let e = Scan::from_csv("i,j,x,y,z\n0,0,inf,1,1\n").unwrap_err();
        assert!(e.to_string().contains("not finite"), "{e}");
    }

    #[test]
    fn the_lattice_is_bounded_by_the_rows_read_before_it_is_allocated() {
        let e = Scan::from_csv("i,j,x,y,z\n0,0,0,0,0\n7069,7069,1,1,1\n").unwrap_err();
        assert!(
            matches!(
                e,
                CsvError::TooLarge {
                    nu: 7070,
                    nv: 7070,
                    ..
                }
            ),
            "{e}"
        );
        let e = Scan::from_csv("i,j,x,y,z\n0,0,0,0,0\n16777216,0,1,1,1\n").unwrap_err();
        assert!(e.to_string().starts_with("line 3: i = 16777216"), "{e}");
        // 2 points on 1000 x 1 = 0.2 %; 10 points on 1000 = 1 % is enough.
        let e = Scan::from_csv("i,j,x,y,z\n0,0,0,0,0\n999,0,1,1,1\n").unwrap_err();
        assert!(
            matches!(
                e,
                CsvError::LowCoverage {
                    points: 2,
                    nu: 1000,
                    nv: 1,
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("coverage of 0.20 %"), "{e}");
        let mut ok = String::from("i,j,x,y,z\n");
        for k in 0..9 {
            ok.push_str(&format!("{k},0,{k},0,0\n"));
        }
        ok.push_str("999,0,1,1,1\n");
        assert_eq!(Scan::from_csv(&ok).unwrap().nu, 1000);
        // Repeats of one node do not count as coverage.
        let mut repeats = String::from("i,j,x,y,z\n999,0,1,1,1\n");
        for _ in 0..20 {
            repeats.push_str("0,0,0,0,0\n");
        }
        assert!(matches!(
            Scan::from_csv(&repeats),
            Err(CsvError::LowCoverage { points: 2, .. })
        ));
        let long = format!("i,j,x,y,z,{}\n", "n".repeat(MAX_LINE_BYTES));
        assert!(matches!(
            Scan::from_csv(&long),
            Err(CsvError::LineTooLong { line: 1, .. })
        ));
    }

    #[test]
    fn files_are_read_under_their_bounds() {
        let dir = std::env::temp_dir().join(format!("freeformd-scan-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("s.csv");
        std::fs::write(&path, b"# \xb0C\ni,j,x,y,z\n0,0,1,2,3\n0,1,1,3,3\n").unwrap();
        let (scan, bytes) = read_scan_file(&path).unwrap();
        assert_eq!((scan.measured(), bytes.len()), (2, 35));
        std::fs::write(&path, b"i,j,x,y,z\n0,0,1,2,\xb03\n").unwrap();
        let e = read_scan_file(&path).unwrap_err().to_string();
        assert!(e.starts_with("line 2: z = "), "{e}");
        std::fs::write(&path, b"\xff\xfei\0,\0").unwrap();
        assert!(matches!(read_scan_file(&path), Err(ScanFileError::Utf16)));
        std::fs::write(&path, b"i,j,x,y,z\n\0").unwrap();
        assert!(matches!(
            read_scan_file(&path),
            Err(ScanFileError::Binary { offset: 10 })
        ));
        let f = std::fs::File::create(&path).unwrap();
        f.set_len(MAX_INPUT_BYTES + 1).unwrap();
        let e = read_scan_file(&path).unwrap_err();
        assert!(e.to_string().contains("1 GiB"), "{e}");
        assert!(matches!(
            read_scan_file(&dir.join("none")),
            Err(ScanFileError::Io(_))
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

//! Property tests of the xyz point-line formats (`[instrument] format`,
//! `decimal`, `scale`): a line written in a format reads back as the point
//! it was written from, exactly, and no bytes and no template make the
//! parser panic.

use freeformd::protocol::xyz_format::{Numbers, PointFormat, Template, XyzLine};
use proptest::prelude::*;

/// A template with literal prefixes drawn from letters and punctuation
/// that no number contains, the fields in any order, maybe `{w}` last.
/// Also the template without its `{w}` tail (the same when there is none).
fn template() -> impl Strategy<Value = (String, String)> {
    let literal = "[A-DF-Z:=#@]{0,3}";
    let sep = prop_oneof![Just(";"), Just(" "), Just("|"), Just("\t")];
    (
        proptest::collection::vec(literal, 4),
        sep,
        Just([0usize, 1, 2]).prop_shuffle(),
        any::<bool>(),
    )
        .prop_map(|(lits, sep, order, fourth)| {
            let names = ['x', 'y', 'z'];
            let mut t = lits[0].clone();
            for (k, &d) in order.iter().enumerate() {
                if k > 0 {
                    t.push_str(sep);
                    t.push_str(&lits[k]);
                }
                t.push_str(&format!("{{{}}}", names[d]));
            }
            let short = t.clone();
            if fourth {
                t.push_str(sep);
                t.push_str(&lits[3]);
                t.push_str("{w}");
            }
            (t, short)
        })
}

/// `t` with its fields replaced by the numbers, as a controller prints it.
fn render(t: &str, p: [String; 3], w: &str) -> String {
    t.replace("{x}", &p[0])
        .replace("{y}", &p[1])
        .replace("{z}", &p[2])
        .replace("{w}", w)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn a_line_written_in_a_template_reads_back_as_its_point(
        (t, short) in template(),
        p in proptest::array::uniform3(-1.0e6f64..1.0e6),
        comma in any::<bool>(),
    ) {
        let decimal = if comma { ',' } else { '.' };
        let template = Template::parse(&t).unwrap();
        let f = PointFormat {
            template: template.clone(),
            separator: None,
            numbers: Numbers { decimal, scale: 1.0 },
        };
        let text = p.map(|x| x.to_string().replace('.', &decimal.to_string()));
        let line = render(&t, text.clone(), if comma { "0,5" } else { "0.5" });
        prop_assert_eq!(f.parse(&line), XyzLine::Point(p), "{:?} from {:?}", line, t);
        // The fourth value may be left out, with its text.
        let line = render(&short, text, "");
        prop_assert_eq!(f.parse(&line), XyzLine::Point(p), "{:?} from {:?}", line, t);
        // A template's text reads back as the same template.
        prop_assert_eq!(Template::parse(&template.text()).unwrap(), template);
    }

    #[test]
    fn integer_counts_with_a_scale_read_as_the_decimal_numbers(
        n in proptest::array::uniform3(-100_000_000i64..100_000_000),
        per_mm in prop_oneof![Just(1000i64), Just(10_000), Just(100)],
    ) {
        let ints = PointFormat {
            template: Template::parse("X{x},Y{y},Z{z}").unwrap(),
            separator: None,
            numbers: Numbers { decimal: '.', scale: 1.0 / per_mm as f64 },
        };
        let line = format!("X{},Y{},Z{}", n[0], n[1], n[2]);
        let digits = per_mm.ilog10() as usize;
        let decimal = n.map(|v| {
            let sign = if v < 0 { "-" } else { "" };
            let a = v.unsigned_abs();
            format!("{sign}{}.{:0digits$}", a / per_mm as u64, a % per_mm as u64)
        });
        let expected = decimal.clone().map(|s| s.parse::<f64>().unwrap());
        prop_assert_eq!(ints.parse(&line), XyzLine::Point(expected), "{} vs {:?}", line, decimal);
    }

    #[test]
    fn arbitrary_lines_and_templates_never_panic(
        bytes in proptest::collection::vec(any::<u8>(), 0..200),
        t in "[{}xyzwXYZ,; .0-9]{0,24}",
        comma in any::<bool>(),
    ) {
        let line = String::from_utf8_lossy(&bytes);
        let decimal = if comma { ',' } else { '.' };
        let templates = [Template::parse(&t), Template::parse("x,y,z,w"), Template::parse("X{x} Y{y} Z{z} {w}")];
        for template in templates.into_iter().flatten() {
            let f = PointFormat { template, separator: None, numbers: Numbers { decimal, scale: 0.001 } };
            let _ = f.parse(&line);
            let _ = f.parse(&t);
        }
    }
}

//! The I++ DME codec and the simulated server against published material:
//! the NIST I++ DME test suite's command and response files
//! (`tests/ipp_nist/`, from the NIST test suite 3.0 for I++ DME 1.4) and the
//! example dialogues of the I++ DME specification 1.4.3 (sections 6.2.3.1,
//! 6.3.1.7, 7.1–7.3), replayed over loopback TCP against `cmm_sim::ipp`.
//! Plus property tests: any bytes never panic the splitter or the parsers,
//! and what the formatter writes parses back to the same value.

use cmm_sim::ipp::{IppOptions, IppSim};
use freeformd::protocol::ipp::{
    format_command, format_response, parse_command, parse_items, parse_response, LineSplitter,
    Reply, Tag, MAX_LINE,
};
use proptest::prelude::*;
use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::path::Path;
use std::time::Duration;

/// The lines of a NIST file (CR LF; `\\` separates transactions; `:` ends).
fn nist_lines(name: &str) -> Vec<String> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/ipp_nist")
        .join(name);
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains("\r\n"), "{name} keeps its CR LF");
    text.split("\r\n")
        .filter(|l| !l.is_empty() && *l != "\\\\" && *l != ":")
        .map(str::to_string)
        .collect()
}

#[test]
fn every_nist_command_line_parses_and_formats_back_byte_for_byte() {
    let mut n = 0;
    for file in ["allCmdOK.prg", "simple.prg", "DCXpart.prg"] {
        for line in nist_lines(file) {
            let c = parse_command(&line).unwrap_or_else(|e| panic!("{file}: {line:?}: {e}"));
            assert_eq!(
                format_command(c.tag, &line[6..]),
                format!("{line}\r\n"),
                "{file}"
            );
            assert!(!c.name.is_empty());
            n += 1;
        }
    }
    assert!(n > 150, "{n} command lines");
}

#[test]
fn every_nist_response_line_parses_and_formats_back_byte_for_byte() {
    let mut kinds = [0usize; 4];
    for file in [
        "allResOK.res",
        "errorResponses.res",
        "simple.res",
        "DCXpart.res",
    ] {
        for line in nist_lines(file) {
            let r = parse_response(&line).unwrap_or_else(|e| panic!("{file}: {line:?}: {e}"));
            assert_eq!(
                format_response(r.tag, &r.reply),
                format!("{line}\r\n"),
                "{file}"
            );
            let k = match &r.reply {
                Reply::Ack => 0,
                Reply::Done => 1,
                Reply::Data(d) => {
                    parse_items(d).unwrap_or_else(|e| panic!("{file}: data {d:?}: {e}"));
                    2
                }
                Reply::Error(_) => 3,
            };
            kinds[k] += 1;
        }
    }
    assert!(kinds.iter().all(|&k| k > 0), "{kinds:?}");
}

#[test]
fn the_nist_error_list_gives_each_severity_and_code() {
    let lines = nist_lines("errorResponses.res");
    assert_eq!(lines.len(), 50);
    let errors: Vec<_> = lines
        .iter()
        .map(|l| match parse_response(l).unwrap().reply {
            Reply::Error(e) => e,
            other => panic!("{other:?}"),
        })
        .collect();
    let find = |code| errors.iter().find(|e| e.code == code).unwrap();
    assert_eq!(find(6).severity, 2);
    assert_eq!(find(500).text, "Emergency stop");
    assert_eq!(find(500).severity, 3);
    assert_eq!(find(503).severity, 9);
    assert_eq!(find(1006).text, "Surface not found");
    assert_eq!(find(1003).text, "No touch");
    assert!(errors.iter().all(|e| e.method == "cause"));
}

/// A raw client: sends one line, reads the server's lines to the `%` of
/// its tag.
struct Client {
    w: TcpStream,
    r: BufReader<TcpStream>,
}

impl Client {
    fn connect(sim: &IppSim) -> Client {
        let w = TcpStream::connect(sim.addr).unwrap();
        w.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let r = BufReader::new(w.try_clone().unwrap());
        Client { w, r }
    }

    fn say(&mut self, line: &str) -> Vec<String> {
        self.w.write_all(format!("{line}\r\n").as_bytes()).unwrap();
        let tag = &line[..5];
        let mut out = Vec::new();
        loop {
            let mut l = String::new();
            self.r.read_line(&mut l).unwrap();
            assert!(l.ends_with("\r\n"), "{l:?} lacks CR LF");
            let l = l.trim_end_matches("\r\n").to_string();
            let done = l == format!("{tag} %");
            out.push(l);
            if done {
                return out;
            }
        }
    }
}

fn server() -> IppSim {
    IppSim::start(IppOptions::default(), "127.0.0.1:0".parse().unwrap()).unwrap()
}

/// The names of the properties of a data line (`X(1), Y(2)` → X, Y).
fn names(data_line: &str) -> Vec<String> {
    let r = parse_response(data_line).unwrap();
    let Reply::Data(d) = r.reply else {
        panic!("{data_line:?} is not data")
    };
    parse_items(&d)
        .unwrap()
        .into_iter()
        .map(|i| match i {
            freeformd::protocol::ipp::Item::Call(n, _) => n,
            other => panic!("{other:?}"),
        })
        .collect()
}

#[test]
fn the_specification_dialogues_get_the_specified_replies() {
    let sim = server();
    let mut c = Client::connect(&sim);
    // 7.1: StartSession (written without parentheses in the example).
    assert_eq!(c.say("00001 StartSession"), ["00001 &", "00001 %"]);
    // 6.2.3.1: Home, a move, a move out of limits, ClearAllErrors, Get.
    assert_eq!(c.say("00001 Home()"), ["00001 &", "00001 %"]);
    assert_eq!(c.say("00002 GoTo(X(100))"), ["00002 &", "00002 %"]);
    assert_eq!(
        c.say("00003 GoTo(X(100000))"),
        [
            "00003 &",
            "00003 ! Error(3, 2500, \"GoTo\", \"Machine limit encountered [Move Out Of Limits]\")",
            "00003 %"
        ]
    );
    // 6.3.1.7: in the error state everything else is refused with 0514.
    let refused = c.say("00054 Get(X())");
    assert_eq!(refused.len(), 3);
    assert_eq!(
        refused[1],
        "00054 ! Error(2, 0514, \"Get\", \"Use ClearAllErrors to continue\")"
    );
    assert_eq!(c.say("00004 ClearAllErrors()"), ["00004 &", "00004 %"]);
    let got = c.say("00005 Get(X(), Y())");
    assert_eq!(got[0], "00005 &");
    assert_eq!(got[1], "00005 # X(100), Y(0)");
    assert_eq!(names(&got[1]), ["X", "Y"]);
    assert_eq!(got[2], "00005 %");
    // Data lines as the NIST recorded servers write them.
    assert_eq!(
        c.say("00460 IsHomed()"),
        ["00460 &", "00460 # IsHomed(1)", "00460 %"]
    );
    assert_eq!(
        c.say("00801 GetDMEVersion()"),
        ["00801 &", "00801 # DMEVersion(\"1.4\")", "00801 %"]
    );
    assert_eq!(
        c.say("E0901 GetErrStatusE()"),
        ["E0901 &", "E0901 # ErrStatus(0)", "E0901 %"]
    );
    // 7.2: a move in the part coordinate system.
    assert_eq!(
        c.say("00009 SetCsyTransformation(PartCsy,10, 20,30, 0, 0, 0)"),
        ["00009 &", "00009 %"]
    );
    assert_eq!(
        c.say("00010 SetCoordSystem(PartCsy)"),
        ["00010 &", "00010 %"]
    );
    assert_eq!(c.say("00011 GoTo(X(100))"), ["00011 &", "00011 %"]);
    assert_eq!(c.say("00012 Get(X())")[1], "00012 # X(100)");
    // 7.3 and 7.5: the reply carries exactly the fields asked for, in order.
    assert_eq!(
        c.say("00014 OnPtMeasReport(X(), Y(), Z(), IJK(), ER())"),
        ["00014 &", "00014 %"]
    );
    assert_eq!(
        c.say("00013 GoTo(X(2), Y(4), Z(30))"),
        ["00013 &", "00013 %"]
    );
    // The surface under (2, 4) of the part frame, 30 mm below its origin.
    let z = cmm_sim::ipp::height(&IppOptions::default(), 12.0, 24.0).unwrap() - 30.0;
    let m = c.say(&format!("00015 PtMeas(X(2), Y(4), Z({z}), IJK(0,0,1))"));
    assert_eq!(m.len(), 3, "{m:?}");
    assert_eq!(names(&m[1]), ["X", "Y", "Z", "IJK", "ER"]);
    // An unknown method is 0501, and the session rule holds.
    assert_eq!(
        c.say("00016 ReQualify()")[1],
        "00016 ! Error(3, 0501, \"ReQualify\", \"Unsupported command\")"
    );
    c.say("00017 ClearAllErrors()");
    assert_eq!(
        c.say("00018 StartSession()")[1],
        "00018 ! Error(3, 0008, \"StartSession\", \"Protocol error\")"
    );
    assert_eq!(c.say("00019 EndSession()"), ["00019 &", "00019 %"]);
    assert_eq!(c.say("00020 StartSession()"), ["00020 &", "00020 %"]);
    assert!(sim.stats().violations.is_empty());
}

#[test]
fn the_nist_simple_part_program_gets_the_recorded_kinds_of_reply() {
    let sim = server();
    let mut c = Client::connect(&sim);
    let prg = nist_lines("simple.prg");
    let res = nist_lines("simple.res");
    for cmd in prg {
        let tag = &cmd[..5];
        let ours = c.say(&cmd);
        let theirs: Vec<&String> = res.iter().filter(|l| l.starts_with(tag)).collect();
        if cmd.contains("PtMeas") {
            // The NIST part is a box, this server's a height field: the
            // reply is data or a miss, framed by & and %.
            assert_eq!(
                ours.first().map(String::as_str),
                Some(&format!("{tag} &")[..])
            );
            c.say("99001 ClearAllErrors()");
            continue;
        }
        let kind = |l: &str| {
            parse_response(l)
                .map(|r| std::mem::discriminant(&r.reply))
                .unwrap()
        };
        let ours_k: Vec<_> = ours.iter().map(|l| kind(l)).collect();
        let theirs_k: Vec<_> = theirs.iter().map(|l| kind(l)).collect();
        assert_eq!(ours_k, theirs_k, "{cmd}: {ours:?} vs {theirs:?}");
        if cmd.contains("IsHomed") || cmd.contains("PtMeasPar") {
            // Same property, same value (NIST writes 10.00000, this server 10).
            for (a, b) in ours.iter().zip(&theirs) {
                let (Reply::Data(x), Reply::Data(y)) = (
                    parse_response(a).unwrap().reply,
                    parse_response(b).unwrap().reply,
                ) else {
                    continue;
                };
                assert_eq!(parse_items(&x).unwrap(), parse_items(&y).unwrap(), "{cmd}");
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn any_bytes_never_panic_the_splitter_or_the_parsers(
        chunks in prop::collection::vec(prop::collection::vec(any::<u8>(), 0..200), 0..8)
    ) {
        let mut s = LineSplitter::default();
        for c in &chunks {
            for line in s.push(c).into_iter().flatten() {
                let _ = parse_response(&line);
                let _ = parse_command(&line);
                let _ = parse_items(&line);
            }
        }
    }

    #[test]
    fn printable_lines_never_panic_the_parsers(line in "[ -~]{0,120}") {
        let _ = parse_response(&line);
        let _ = parse_command(&line);
        let _ = parse_items(&line);
    }

    #[test]
    fn formatted_replies_parse_back_to_the_same_reply(
        n in 1u32..=99_999,
        sev in prop::sample::select(vec![0u8, 1, 2, 3, 9]),
        code in 0u16..=9999,
        text in "[A-Za-z0-9 .,()]{0,40}",
        x in -1e4f64..1e4,
    ) {
        let tag = Tag::Command(n);
        for reply in [
            Reply::Ack,
            Reply::Done,
            Reply::Data(format!("X({x}), IJK(0, 0, 1)")),
            Reply::Error(freeformd::protocol::ipp::ErrorReply::new(sev, code, "PtMeas", &text)),
        ] {
            let line = format_response(tag, &reply);
            let mut s = LineSplitter::default();
            let lines = s.push(line.as_bytes());
            prop_assert_eq!(lines.len(), 1);
            let back = parse_response(lines[0].as_ref().unwrap()).unwrap();
            prop_assert_eq!(back.tag, tag);
            prop_assert_eq!(back.reply, reply);
        }
    }

    #[test]
    fn a_line_over_the_limit_is_refused_once_and_the_next_one_read(extra in 1usize..5000) {
        let mut s = LineSplitter::default();
        let mut bytes = vec![b'x'; MAX_LINE + extra];
        bytes.extend_from_slice(b"\r\n00001 %\r\n");
        let out = s.push(&bytes);
        prop_assert_eq!(out.len(), 2);
        prop_assert!(out[0].is_err());
        prop_assert_eq!(out[1].as_deref(), Ok("00001 %"));
    }
}

/// A number as a server writes it (the codec's own formatting).
fn num(v: f64) -> String {
    freeformd::protocol::ipp::fmt_number(v)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    /// `PtMeas` replies name their properties; the order is the server's
    /// (the `OnPtMeasReport` order, or any), and properties this project
    /// does not read (`Tool.A(..)`, `R(..)`) may come between them.
    #[test]
    fn a_pt_report_reads_the_same_in_any_order_of_its_properties(
        p in prop::array::uniform3(-1e4f64..1e4),
        ijk in prop::array::uniform3(-1f64..1.0),
        er in 0f64..10.0,
        extra in prop::collection::vec(0usize..3, 0..3),
        order in Just((0usize..5 + 3).collect::<Vec<_>>()).prop_shuffle(),
    ) {
        use freeformd::protocol::ipp::PtReport;
        let mut items = vec![
            format!("X({})", num(p[0])),
            format!("Y({})", num(p[1])),
            format!("Z({})", num(p[2])),
            format!("IJK({}, {}, {})", num(ijk[0]), num(ijk[1]), num(ijk[2])),
            format!("ER({})", num(er)),
        ];
        let others = ["Tool.A(45)", "R(1.5)", "Q(0, 1)"];
        items.extend(extra.iter().map(|&k| others[k].to_string()));
        let line: Vec<&str> = order
            .iter()
            .filter_map(|&k| items.get(k).map(String::as_str))
            .collect();
        let r = PtReport::parse(&line.join(", ")).unwrap();
        // As written: the codec writes 15 significant digits.
        let w = |v: f64| num(v).parse::<f64>().unwrap();
        prop_assert_eq!(r.xyz(), Some(p.map(w)));
        prop_assert_eq!(r.ijk, Some(ijk.map(w)));
        prop_assert_eq!(r.er, Some(w(er)));
    }

    /// A property with the wrong count of numbers is refused, never read
    /// as a shorter or longer one.
    #[test]
    fn a_property_with_the_wrong_count_of_numbers_is_refused(
        name in prop::sample::select(vec!["X", "Y", "Z", "ER", "IJK"]),
        values in prop::collection::vec(-1e3f64..1e3, 0..6),
    ) {
        use freeformd::protocol::ipp::PtReport;
        let want = if name == "IJK" { 3 } else { 1 };
        let args: Vec<String> = values.iter().map(|&v| num(v)).collect();
        let line = format!("X(1), Y(2), Z(3), {name}({})", args.join(", "));
        let r = PtReport::parse(&line);
        if values.len() == want {
            prop_assert!(r.is_ok(), "{line}: {r:?}");
        } else {
            prop_assert!(r.is_err(), "{line}: {r:?}");
        }
    }

    /// The replies of pipelined commands (each `&`, data, `%`, errors,
    /// interleaved between tags as a server completes them) split anywhere
    /// by the network come out as the same lines, in order, none lost or
    /// added, each parsing back to its reply.
    #[test]
    fn replies_split_anywhere_come_out_whole_counted_and_in_order(
        replies in prop::collection::vec(
            (1u32..=99_999, 0usize..4, -1e4f64..1e4),
            1..40,
        ),
        cuts in prop::collection::vec(1usize..64, 0..40),
    ) {
        let expected: Vec<(Tag, Reply)> = replies
            .iter()
            .map(|&(n, kind, x)| {
                let reply = match kind {
                    0 => Reply::Ack,
                    1 => Reply::Done,
                    2 => Reply::Data(format!("X({}), Y(0), Z(0)", num(x))),
                    _ => Reply::Error(freeformd::protocol::ipp::ErrorReply::new(
                        2, 1006, "PtMeas", "no contact",
                    )),
                };
                (Tag::Command(n), reply)
            })
            .collect();
        let bytes: String = expected
            .iter()
            .map(|(t, r)| format_response(*t, r))
            .collect();
        let mut s = LineSplitter::default();
        let mut got = Vec::new();
        let mut at = 0usize;
        for c in cuts.iter().chain(std::iter::once(&usize::MAX)) {
            let end = at.saturating_add(*c).min(bytes.len());
            got.extend(s.push(&bytes.as_bytes()[at..end]));
            at = end;
        }
        prop_assert_eq!(got.len(), expected.len());
        for (line, (tag, reply)) in got.iter().zip(&expected) {
            let back = parse_response(line.as_ref().unwrap()).unwrap();
            prop_assert_eq!(back.tag, *tag);
            prop_assert_eq!(&back.reply, reply);
        }
    }
}

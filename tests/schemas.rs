//! The JSON Schemas in `schemas/` (draft 2020-12): each is a valid schema,
//! accepts what freeformd writes, and rejects documents that are wrong in
//! the ways a consumer would trip over (a missing field, an unknown one, a
//! value outside its set, another schema version, a result without its
//! numbers). The documents freeformd writes in the other tests are validated
//! where they are read (`common::Env::result`, `Env::failure`,
//! `assert_summary`, tests/golden.rs, tests/mqtt.rs, tests/process_cli.rs).

mod common;

use common::{assert_schema, schema, schema_errors};
use freeformd::config::Config;
use freeformd::daemon::status::{StatusFile, STATUS_FILE_SCHEMA};
use freeformd::output::record::{
    Counters, FailureRecord, Files, GridInfo, InputInfo, Record, Summary, FAILURE_FILE_SCHEMA,
    RESULT_FILE_SCHEMA, SUMMARY_SCHEMA,
};
use freeformd::runtime::{DiskRole, DiskWarning, LastResult, Progress, SinkState};
use serde_json::{json, Value};
use std::path::Path;

const SHA: &str = "2569f7d659280d8f94be7ee33b8a632c98e4560043f42e8d41d3945accc19527";

/// `freeformd process` of a small lattice with a tolerance: result.json.
fn processed_result(name: &str) -> Value {
    let mut rows = String::from("i,j,x,y,z\n");
    for i in 0..20 {
        for j in 0..18 {
            let (x, y) = (i as f64 * 0.1, j as f64 * 0.1);
            let z = 0.3 * x - (y - 0.9).powi(2) / 6.0 + 0.001 * (8.0 * x).sin() * (6.0 * y).cos();
            rows.push_str(&format!("{i},{j},{x},{y},{z}\n"));
        }
    }
    let (dir, r) = common::process_in(
        &format!("schemas-{name}"),
        &rows,
        "[fit]\ncontrol_points = [6, 6]\n[filter]\ncutoffs_mm = [0.5]\n[plots]\nenabled = false\n[tolerance]\nfit_rms_max_mm = 0.01\n",
    );
    let _ = std::fs::remove_dir_all(&dir);
    r
}

fn grid(id: u32) -> GridInfo {
    GridInfo {
        instrument: "cmm-01".into(),
        grid_id: id,
        device_id: "CMM01".into(),
        started: "2026-12-14T21:10:34.707Z".into(),
        ended: "2026-12-14T21:10:35.128Z".into(),
        coverage: 0.4,
        complete: false,
        reason: Some("stalled".into()),
        counters: Counters::default(),
        source_file: None,
    }
}

fn failure_record() -> FailureRecord {
    let input = InputInfo {
        path: "/r/scan.csv".into(),
        bytes: 10,
        sha256: SHA.into(),
    };
    FailureRecord::new(grid(12), "coverage 40.0 % < 95.0 %".into(), &input)
}

/// `doc` must not be valid by `name`; the errors must mention `what`.
fn rejected(name: &str, doc: &Value, what: &str) {
    let errors = schema_errors(name, doc);
    assert!(
        !errors.is_empty(),
        "{name} accepted a wrong document ({what})"
    );
    assert!(
        errors.iter().any(|e| e.contains(what)),
        "{name}: {what} not named in {errors:?}"
    );
}

#[test]
fn every_schema_is_a_draft_2020_12_schema_named_by_its_documents() {
    for (name, id) in [
        ("result-file", RESULT_FILE_SCHEMA),
        ("failure-file", FAILURE_FILE_SCHEMA),
        ("status-file", STATUS_FILE_SCHEMA),
        ("summary", SUMMARY_SCHEMA),
        ("progress", "freeformd.progress/1"),
    ] {
        let s = schema(name);
        assert_eq!(
            s["$schema"], "https://json-schema.org/draft/2020-12/schema",
            "{name}"
        );
        assert!(jsonschema::meta::is_valid(&s), "{name}");
        // The `schema` field of a document is the schema's name and version.
        assert_eq!(s["properties"]["schema"]["const"], id, "{name}");
    }
}

#[test]
fn result_json_is_valid_and_wrong_ones_are_not() {
    let r = processed_result("result");
    assert_eq!(r["schema"], RESULT_FILE_SCHEMA);
    assert_schema("result-file", &r);

    let mut wrong = r.clone();
    wrong["verdict"]["status"] = json!("MAYBE");
    rejected("result-file", &wrong, "MAYBE");
    let mut wrong = r.clone();
    wrong.as_object_mut().unwrap().remove("fit");
    rejected("result-file", &wrong, "fit");
    let mut wrong = r.clone();
    wrong["filters"][0]["roughness"]["Sq"] = json!("0.1");
    rejected("result-file", &wrong, "/filters/0/roughness");
    let mut wrong = r.clone();
    wrong["fitt"] = json!({});
    rejected("result-file", &wrong, "fitt");
    let mut wrong = r.clone();
    wrong["schema"] = json!("freeformd.result-file/2");
    rejected("result-file", &wrong, "/schema");
    // Grid fields come all together or not at all.
    let mut wrong = r.clone();
    wrong["instrument"] = json!("cmm-01");
    rejected("result-file", &wrong, "grid_id");
}

#[test]
fn failure_json_is_valid_and_wrong_ones_are_not() {
    let f = serde_json::to_value(failure_record()).unwrap();
    assert_eq!(f["schema"], FAILURE_FILE_SCHEMA);
    assert_schema("failure-file", &f);
    let mut wrong = f.clone();
    wrong["verdict"]["status"] = json!("PASS");
    rejected("failure-file", &wrong, "/verdict/status");
    let mut wrong = f.clone();
    wrong["started"] = json!("yesterday");
    rejected("failure-file", &wrong, "/started");
    let mut wrong = f;
    wrong.as_object_mut().unwrap().remove("failure");
    rejected("failure-file", &wrong, "failure");
}

#[test]
fn summaries_of_results_and_failures_are_valid_and_mixtures_are_not() {
    let failure = Record::Failure(Box::new(failure_record()));
    let cfg = Config::parse("[qif]\n", Path::new("t.toml")).unwrap();
    let files = Files::of(Path::new("/nonexistent"), &cfg);
    let f = serde_json::to_value(Summary::new(&failure, "12.1", files)).unwrap();
    assert_eq!(f["schema"], SUMMARY_SCHEMA);
    assert_schema("summary", &f);

    // A result's summary from a real result.json.
    let mut r: Value = processed_result("summary");
    r.as_object_mut().unwrap().extend(
        serde_json::to_value(grid(13))
            .unwrap()
            .as_object()
            .unwrap()
            .clone(),
    );
    let record = Record::Result(Box::new(serde_json::from_value(r).unwrap()));
    let s = serde_json::to_value(Summary::new(&record, "13", Files::default())).unwrap();
    assert_schema("summary", &s);

    // A failure with fit, a result without filters, a failure that passed.
    let mut wrong = f.clone();
    wrong["fit"] = s["fit"].clone();
    rejected("summary", &wrong, "oneOf");
    let mut wrong = s.clone();
    wrong.as_object_mut().unwrap().remove("filters");
    rejected("summary", &wrong, "oneOf");
    let mut wrong = f.clone();
    wrong["verdict"]["status"] = json!("PASS");
    rejected("summary", &wrong, "oneOf");
    let mut wrong = s;
    wrong["files"]["qiff"] = json!("x.qif");
    rejected("summary", &wrong, "qiff");
}

#[test]
fn status_json_is_valid_and_wrong_ones_are_not() {
    let mut sinks = std::collections::BTreeMap::new();
    sinks.insert(
        "aqdef".to_string(),
        SinkState {
            broker: "/srv/qdas".into(),
            state: "failing".into(),
            detail: Some("cannot write".into()),
            queued: 2,
        },
    );
    let st = StatusFile {
        schema: STATUS_FILE_SCHEMA.into(),
        pid: 42,
        instrument: "cmm-01".into(),
        started: "2026-12-14T21:10:34.707Z".into(),
        updated: "2026-12-14T21:10:35.128Z".into(),
        updated_ms: 1_797_282_635_128,
        status: "idle".into(),
        grids_closed: 3,
        results: 3,
        last_result: Some(LastResult {
            grid_id: 3,
            dir: "/r/3".into(),
            ended: "2026-12-14T21:10:35.128Z".into(),
            points: 2100,
            coverage: 1.0,
            verdict: "PASS".into(),
            failure: None,
        }),
        sinks,
        disk_warnings: vec![DiskWarning {
            role: DiskRole::Both,
            path: "/var/lib/freeformd/cmm-01".into(),
            used_pct: 93.5,
        }],
    };
    let v = serde_json::to_value(&st).unwrap();
    assert_schema("status-file", &v);
    let mut wrong = v.clone();
    wrong["disk_warnings"][0]["role"] = json!("results");
    rejected("status-file", &wrong, "/disk_warnings/0/role");
    let mut wrong = v.clone();
    wrong["sinks"]["ftp"] = wrong["sinks"]["aqdef"].clone();
    rejected("status-file", &wrong, "ftp");
    let mut wrong = v;
    wrong["last_result"]["coverage"] = json!(1.5);
    rejected("status-file", &wrong, "/last_result");
}

/// A progress message as the MQTT sink sends it: the progress, flattened,
/// between the schema and the status line.
fn progress(p: Progress, status: &str) -> Value {
    let mut v = json!({ "schema": "freeformd.progress/1" });
    let m = v.as_object_mut().unwrap();
    m.extend(
        serde_json::to_value(p)
            .unwrap()
            .as_object()
            .unwrap()
            .clone(),
    );
    m.insert("status".into(), json!(status));
    v
}

#[test]
fn progress_messages_are_valid_and_wrong_ones_are_not() {
    let acquiring = progress(
        Progress::Acquiring {
            grid_id: 7,
            points: 1234,
            lattice_points: 2100,
            coverage: 0.5876,
        },
        "grid 7: 1234/2100 points",
    );
    for v in [
        progress(Progress::Starting, "starting"),
        acquiring.clone(),
        progress(
            Progress::Idle {
                last_grid_id: 7,
                coverage: 1.0,
            },
            "waiting for /dev/ttyUSB0",
        ),
    ] {
        assert_schema("progress", &v);
    }
    let mut wrong = acquiring.clone();
    wrong.as_object_mut().unwrap().remove("points");
    rejected("progress", &wrong, "oneOf");
    let mut wrong = acquiring;
    wrong["state"] = json!("busy");
    rejected("progress", &wrong, "busy");
}

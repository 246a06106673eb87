//! CI gates through the real binary: `anpid run --gate` and `anpid report LOG --gate` on a real
//! run, exit codes 0/1/3, the gate table, JUnit XML that an XML parser reads, and gate files
//! rejected before anything runs.

use std::path::Path;

use crate::common;
use std::process::{Command, Output, Stdio};

const ANPID: &str = env!("CARGO_BIN_EXE_anpid");

fn anpid(args: &[&str]) -> Output {
    Command::new(ANPID)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .expect("the anpid binary runs")
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// `(name, failure message)` of every `<testcase>` of a JUnit file, checked to be well-formed
/// XML with consistent counts.
fn junit_cases(path: &Path) -> Vec<(String, Option<String>)> {
    use quick_xml::events::Event;
    let xml = std::fs::read_to_string(path).expect("the JUnit file exists");
    let mut reader = quick_xml::Reader::from_str(&xml);
    reader.config_mut().check_end_names = true;
    let attribute = |element: &quick_xml::events::BytesStart, name: &str| {
        element
            .try_get_attribute(name)
            .expect("attributes parse")
            .map(|a| {
                a.normalized_value(quick_xml::XmlVersion::Implicit1_0)
                    .expect("attribute text")
                    .into_owned()
            })
    };
    let mut cases: Vec<(String, Option<String>)> = Vec::new();
    let (mut declared_tests, mut declared_failures) = (None, None);
    let mut depth = Vec::new();
    loop {
        match reader.read_event().expect("well-formed XML") {
            Event::Start(element) | Event::Empty(element)
                if element.name().as_ref() == "testsuite" =>
            {
                declared_tests = attribute(&element, "tests");
                declared_failures = attribute(&element, "failures");
                depth.push("testsuite");
            }
            Event::Start(element) => {
                let name = element.name().as_ref().to_owned();
                if name == "testcase" {
                    cases.push((attribute(&element, "name").expect("a testcase name"), None));
                }
                if name == "failure" {
                    let case = cases.last_mut().expect("failure inside a testcase");
                    case.1 = Some(attribute(&element, "message").expect("a failure message"));
                }
                depth.push(if name == "testsuites" {
                    "testsuites"
                } else {
                    "other"
                });
            }
            Event::End(_) => {
                depth.pop();
            }
            Event::Eof => break,
            _ => {}
        }
    }
    assert!(depth.is_empty(), "unclosed elements in {xml}");
    assert_eq!(declared_tests, Some(cases.len().to_string()), "{xml}");
    let failures = cases.iter().filter(|case| case.1.is_some()).count();
    assert_eq!(declared_failures, Some(failures.to_string()), "{xml}");
    cases
}

const GATES: &str = r#"
status = "ok"
deadline_misses_max = 1000000
lost_records_max = 1000000
cycles_completed_min = 1000000000   # fails: the run has 1001 cycles

[round_trip_us]
max_max = 1e12
p9999_max = 1e12                    # fails: 1001 cycles cannot resolve p99.99

[tracking.x]
rms_max = 1e6
"#;

#[test]
fn run_and_report_gates_agree_and_write_junit() {
    let dir = tempfile::tempdir().unwrap();
    let gates = dir.path().join("gates.toml");
    std::fs::write(&gates, GATES).unwrap();
    let junit = dir.path().join("gates.xml");
    let out = dir.path().join("runs");
    let (run, report, run_dir) = common::observed("a sound run's gates", |_| {
        let _ = std::fs::remove_dir_all(&out);
        let run = anpid(&[
            "run",
            "--duration",
            "1",
            "--set",
            "metrics.window_start_s=0.5",
            "--gate",
            gates.to_str().unwrap(),
            "--junit",
            junit.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let run_dir = std::fs::read_dir(&out)
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
            .path();
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run_dir.join("report.json")).unwrap())
                .unwrap();
        let results = report["gates"]["results"]
            .as_array()
            .expect("gates in report.json");
        if report["succeeded"] == true {
            return Ok((run, report, run_dir));
        }
        // A run the shared machine broke: 1 whatever the gates say, and the status gate says so.
        assert_eq!(run.status.code(), Some(1), "{}", text(&run.stderr));
        assert_eq!(results[0]["passed"], false, "{report}");
        Err(format!("the run failed: {}", report["errors"]))
    });
    let stdout = text(&run.stdout);
    // A good run that fails a gate is 3.
    assert_eq!(run.status.code(), Some(3), "{stdout}{}", text(&run.stderr));
    let results = report["gates"]["results"].as_array().unwrap();
    // The run itself is sound (status ok); only its exit code says a gate failed.
    assert_eq!(report["status"], "ok");
    assert_eq!(report["exit_code"], 3);
    let verdicts: Vec<(&str, bool)> = results
        .iter()
        .map(|r| (r["key"].as_str().unwrap(), r["passed"].as_bool().unwrap()))
        .collect();
    assert_eq!(
        verdicts,
        vec![
            ("status", true),
            ("deadline_misses_max", true),
            ("lost_records_max", true),
            ("cycles_completed_min", false),
            ("round_trip_us.max_max", true),
            ("round_trip_us.p9999_max", false),
            ("tracking.x.rms_max", true),
        ]
    );
    assert!(
        results[5]["reason"]
            .as_str()
            .unwrap()
            .contains("needs >= 100000 samples"),
        "{}",
        results[5]
    );
    assert!(stdout.contains("gates from "), "{stdout}");
    assert!(stdout.contains("FAIL: unresolved"), "{stdout}");
    let cases = junit_cases(&junit);
    assert_eq!(cases.len(), 7);
    assert_eq!(cases[3].0, "cycles_completed_min");
    assert_eq!(cases[3].1.as_deref(), Some("1001 < 1000000000"));

    // The same file on the run's log: the same verdicts for what a log records.
    let log_junit = dir.path().join("log.xml");
    let log = run_dir.join("run.mcap");
    let checked = anpid(&[
        "report",
        log.to_str().unwrap(),
        "--json",
        "--gate",
        gates.to_str().unwrap(),
        "--junit",
        log_junit.to_str().unwrap(),
    ]);
    assert_eq!(checked.status.code(), Some(3), "{}", text(&checked.stderr));
    // --json keeps stdout one JSON document; the table goes to stderr.
    let _: serde_json::Value = serde_json::from_slice(&checked.stdout).expect("JSON stdout");
    assert!(text(&checked.stderr).contains("gates from "));
    let log_cases = junit_cases(&log_junit);
    let failed: Vec<&str> = log_cases
        .iter()
        .filter(|case| case.1.is_some())
        .map(|case| case.0.as_str())
        .collect();
    assert_eq!(
        failed,
        vec!["cycles_completed_min", "round_trip_us.p9999_max"]
    );

    // A gate file that passes: exit 0 (for a good run's log).
    let lenient = dir.path().join("lenient.toml");
    std::fs::write(
        &lenient,
        "lost_records_max = 1000000\n[wake_late_us]\np50_max = 1e12\n",
    )
    .unwrap();
    let passed = anpid(&[
        "report",
        log.to_str().unwrap(),
        "--gate",
        lenient.to_str().unwrap(),
    ]);
    assert_eq!(passed.status.code(), Some(0), "{}", text(&passed.stdout));
    assert!(text(&passed.stdout).contains("2 of 2 passed"));
}

#[test]
fn bad_gate_files_are_rejected_before_anything_runs() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("runs");
    let write = |name: &str, body: &str| {
        let path = dir.path().join(name);
        std::fs::write(&path, body).unwrap();
        path.to_str().unwrap().to_owned()
    };
    let cases = [
        (
            write(
                "typo.toml",
                "status = \"ok\"\n\n[round_trip_us]\np999_maxx = 3\n",
            ),
            "typo.toml:4: unknown gate threshold `round_trip_us.p999_maxx`",
        ),
        (
            write("type.toml", "deadline_misses_max = \"none\"\n"),
            "type.toml:1: `deadline_misses_max` must be a finite number",
        ),
        (
            write("floor.toml", "round_trip_vs_floor.p99_max = 2\n"),
            "floor.toml:1: `round_trip_vs_floor.p99_max` compares with the floor",
        ),
        (write("empty.toml", "# nothing\n"), "sets no threshold"),
        (write("broken.toml", "[x\n"), "is not valid TOML"),
    ];
    for (path, message) in &cases {
        for args in [
            vec!["run", "--gate", path, "--out", out.to_str().unwrap()],
            vec!["report", "no-such.mcap", "--gate", path],
        ] {
            let output = anpid(&args);
            assert_eq!(
                output.status.code(),
                Some(2),
                "{args:?}: {}",
                text(&output.stderr)
            );
            assert!(
                text(&output.stderr).contains(message),
                "{args:?}: {}",
                text(&output.stderr)
            );
        }
    }
    let missing = anpid(&[
        "run",
        "--gate",
        "/no/such/gates.toml",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(missing.status.code(), Some(2));
    assert!(text(&missing.stderr).contains("cannot read the gate file /no/such/gates.toml"));
    let junit_alone = anpid(&["run", "--junit", "x.xml", "--out", out.to_str().unwrap()]);
    assert_eq!(junit_alone.status.code(), Some(2));
    assert!(!out.exists(), "nothing ran, so no run directory");
}

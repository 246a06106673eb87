//! cyclictest side by side: the real `cyclictest -h` output and anpid's stage histograms read
//! by the same parser, and `anpid baseline --cyclictest` running both in alternating order.
//!
//! Needs `cyclictest` (rt-tests; `.ci/run` installs it). Without it the tests fail under CI
//! (`CI` set) and are skipped, loudly, elsewhere.

use std::process::{Command, Output, Stdio};

use anpid::analysis::cyclictest::CyclictestHistogram;

const ANPID: &str = env!("CARGO_BIN_EXE_anpid");

fn cyclictest_present() -> bool {
    let present = Command::new("cyclictest")
        .arg("--help")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok();
    if !present {
        assert!(
            std::env::var_os("CI").is_none(),
            "cyclictest is missing under CI: `.ci/run` must install it (apt-get install rt-tests)"
        );
        eprintln!("SKIPPED: cyclictest is not installed (apt-get install rt-tests)");
    }
    present
}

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

#[test]
fn cyclictest_and_anpid_histograms_read_with_one_parser() {
    if !cyclictest_present() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // cyclictest itself, to stdout (with its PM QoS note) and to a --histfile.
    let stdout = Command::new("cyclictest")
        .args([
            "-q", "-i", "500", "-l", "300", "-h", "40", "-t", "2", "--laptop",
        ])
        .output()
        .expect("cyclictest runs");
    assert!(stdout.status.success(), "{}", text(&stdout.stderr));
    let theirs = CyclictestHistogram::parse(&text(&stdout.stdout))
        .unwrap_or_else(|e| panic!("{e}\n{}", text(&stdout.stdout)));
    assert_eq!(theirs.columns.len(), 2);
    // Thread 1 (interval 1000 µs) is stopped when thread 0 ends, after however many loops it
    // reached by then (timing-dependent): only the first column's count is exact.
    assert!(theirs.columns.iter().any(|column| column.samples() == 300));
    for column in &theirs.columns {
        assert_eq!(column.buckets.len(), 40);
        assert!(
            (1..=300).contains(&column.samples()),
            "{}",
            column.samples()
        );
        assert!(column.min_us <= column.avg_us && column.avg_us <= column.max_us);
    }
    let histfile = dir.path().join("cyclictest.hist");
    let written = Command::new("cyclictest")
        .args(["-q", "-i", "500", "-l", "200", "-h", "30", "--laptop"])
        .arg(format!("--histfile={}", histfile.display()))
        .output()
        .unwrap();
    assert!(written.status.success());
    let theirs = CyclictestHistogram::parse(&std::fs::read_to_string(&histfile).unwrap()).unwrap();
    assert_eq!(theirs.columns[0].samples(), 200);

    // anpid's stages of a real run, from `run --hist-cyclictest` and `report --hist-cyclictest`.
    let out = dir.path().join("runs");
    let from_run = dir.path().join("run.hist");
    let run_dir = crate::common::observed("a sound run's histogram", |_| {
        let _ = std::fs::remove_dir_all(&out);
        let run = anpid(&[
            "run",
            "--duration",
            "1",
            "--out",
            out.to_str().unwrap(),
            "--hist-cyclictest",
            from_run.to_str().unwrap(),
        ]);
        let run_dir = std::fs::read_dir(&out)
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
            .path();
        match run.status.success() {
            true => Ok(run_dir),
            false => Err(format!("the run failed: {}", text(&run.stderr))),
        }
    });
    let log = run_dir.join("run.mcap");
    let from_report = dir.path().join("report.hist");
    let report = anpid(&[
        "report",
        log.to_str().unwrap(),
        "--json",
        "--hist-cyclictest",
        from_report.to_str().unwrap(),
    ]);
    assert!(report.status.success(), "{}", text(&report.stderr));
    let analysis: serde_json::Value = serde_json::from_slice(&report.stdout).unwrap();
    let ours_text = std::fs::read_to_string(&from_report).unwrap();
    assert!(ours_text.contains("# Thread 5 = round_trip"), "{ours_text}");
    let ours = CyclictestHistogram::parse(&ours_text).expect("anpid's histogram parses");
    assert_eq!(ours.columns.len(), 6);
    // One column per stage, each holding exactly the samples the report recomputed.
    for (column, check) in ours
        .columns
        .iter()
        .zip(analysis["latency"].as_array().unwrap())
    {
        assert_eq!(
            column.samples(),
            check["recomputed"]["count"].as_u64().unwrap(),
            "{}",
            check["stage"]
        );
        let max_us = check["recomputed"]["max"].as_f64().unwrap();
        // Whole µs, truncated, against the HdrHistogram's max (3 significant digits).
        assert!(
            (column.max_us as f64 - max_us).abs() <= 1.0 + max_us * 1e-3,
            "{}",
            check["stage"]
        );
    }
    let from_run = CyclictestHistogram::parse(&std::fs::read_to_string(&from_run).unwrap())
        .expect("the run's histogram parses");
    assert_eq!(from_run, ours, "run and report write the same histogram");
}

#[test]
fn baseline_runs_cyclictest_alternately_beside_the_timer_floor() {
    if !cyclictest_present() {
        return;
    }
    let out = anpid(&[
        "baseline",
        "--rate",
        "1000",
        "--duration",
        "0.3",
        "--cyclictest",
        "--repeat",
        "2",
        "--json",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let result: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rounds = result["rounds"].as_array().unwrap();
    assert_eq!(rounds.len(), 2);
    assert_eq!(rounds[0]["first"], "anpid");
    assert_eq!(rounds[1]["first"], "cyclictest");
    for round in rounds {
        assert_eq!(round["anpid"]["timer_wake_late_us"]["count"], 300);
        let side = &round["cyclictest"];
        assert_eq!(side["latency_us"]["count"], 300, "{side}");
        let command = side["command_line"].as_str().unwrap();
        // The plant's settings of the default config: FIFO 80 on CPU 0, mlockall, PM QoS 0.
        assert!(
            command.contains("-m -p 80 -a 0 -i 1000 -l 300 -h 10000")
                && command.ends_with("--latency=0"),
            "{command}"
        );
        assert!(round["ratio"]["p50"].as_f64().unwrap() > 0.0);
    }
    let laptop = anpid(&[
        "baseline",
        "--rate",
        "1000",
        "--duration",
        "0.2",
        "--cyclictest",
        "--json",
        "--set",
        "rt.plant.cpu_dma_latency_us=-1",
    ]);
    assert!(laptop.status.success(), "{}", text(&laptop.stderr));
    let result: serde_json::Value = serde_json::from_slice(&laptop.stdout).unwrap();
    let command = result["rounds"][0]["cyclictest"]["command_line"]
        .as_str()
        .unwrap();
    assert!(command.ends_with("--laptop"), "{command}");
    let steps = result["rounds"][0]["anpid"]["ping_rt_steps"].to_string();
    assert!(
        steps.contains("cpu_dma_latency (left alone): not requested"),
        "{steps}"
    );
}

#[test]
fn cyclictest_options_that_cannot_match_are_bad_input() {
    for (args, message) in [
        (vec!["--rate", "0"], "no free-running mode"),
        (vec!["--rate", "3000"], "not a whole number of µs"),
        (vec!["--repeat", "0"], "--repeat 0"),
    ] {
        let mut all = vec!["baseline", "--cyclictest", "--duration", "0.1"];
        all.extend(args);
        let out = anpid(&all);
        assert_eq!(out.status.code(), Some(2), "{all:?}: {}", text(&out.stderr));
        assert!(
            text(&out.stderr).contains(message),
            "{all:?}: {}",
            text(&out.stderr)
        );
    }
}

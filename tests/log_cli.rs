//! The log subcommands through the real `anpid` binary: sim → replay/resim, recovery of a
//! truncated file, and clear errors (never a panic) on unusable input.

mod common;

use std::path::Path;

use common::{anpid, text};

/// A 2 s `anpid sim` log at `path`, with `extra` arguments (a later `--set` wins).
fn sim_log_with(path: &Path, extra: &[&str]) {
    let mut args = vec!["sim", "--set", "run.duration_s=2"];
    args.extend(extra);
    args.extend(["--mcap", path.to_str().unwrap()]);
    let out = anpid(&args);
    assert!(out.status.success(), "sim failed: {}", text(&out.stderr));
}

fn sim_log(path: &Path) {
    sim_log_with(path, &[]);
}

/// Rewrites the value of `key` in the log's `build` metadata to `value`, of the same length.
fn set_build_metadata(path: &Path, key: &str, value: &str) {
    let mut bytes = std::fs::read(path).unwrap();
    // The metadata map entry: key, then the value's u32 length and its text.
    let mut needle = key.as_bytes().to_vec();
    needle.extend((value.len() as u32).to_le_bytes());
    let at = bytes
        .windows(needle.len())
        .position(|w| w == needle)
        .unwrap_or_else(|| {
            panic!(
                "the log records {key} with a value of {} bytes",
                value.len()
            )
        })
        + needle.len();
    bytes[at..at + value.len()].copy_from_slice(value.as_bytes());
    // The edit breaks the data section's CRC in the DataEnd record (opcode 0x0f, length 4, just
    // before the summary): 0 there means "not computed".
    let data_end = [0x0f, 4, 0, 0, 0, 0, 0, 0, 0];
    let crc = bytes
        .windows(data_end.len())
        .rposition(|w| w == data_end)
        .expect("the log has a DataEnd record")
        + data_end.len();
    bytes[crc..crc + 4].fill(0);
    std::fs::write(path, &bytes).unwrap();
}

/// A log whose `build` metadata says another physics version: `replay --resim` refuses it with
/// one clear sentence and a non-zero exit; command replay still works.
#[test]
fn resim_of_a_log_from_another_physics_version_fails_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sim.mcap");
    sim_log(&path);
    let older = (anpid::arm::PHYSICS_VERSION - 1).to_string();
    set_build_metadata(&path, "physics_version", &older);
    let log = path.to_str().unwrap();

    let resim = anpid(&["replay", log, "--resim"]);
    let stderr = text(&resim.stderr);
    assert!(!resim.status.success(), "{}{stderr}", text(&resim.stdout));
    assert!(
        stderr.contains(&format!("physics version {older}"))
            && stderr.contains("cannot be bit-exact"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    let replay = anpid(&["replay", log]);
    assert!(replay.status.success(), "{}", text(&replay.stderr));
}

/// A log from before the network's arithmetic changed (controller version 1): replaying an
/// anPID log says why its torques cannot be reproduced and exits non-zero, rather than
/// reporting mismatches; a cPID log of the same version, whose arithmetic did not change,
/// still replays and re-simulates bit for bit.
#[test]
fn replay_of_a_log_from_another_controller_version_fails_clearly_where_the_controller_changed() {
    let dir = tempfile::tempdir().unwrap();
    let older = (anpid::control::CONTROLLER_VERSION - 1).to_string();
    for (controller, reproducible) in [("anpid", false), ("anpid_plus", false), ("cpid", true)] {
        let path = dir.path().join(format!("{controller}.mcap"));
        sim_log_with(&path, &["--controller", controller]);
        let newer = (anpid::control::CONTROLLER_VERSION + 1).to_string();
        set_build_metadata(&path, "controller_version", &newer);
        let out = anpid(&["replay", path.to_str().unwrap()]);
        assert_eq!(out.status.code(), Some(1), "{}", text(&out.stderr));
        assert!(
            text(&out.stderr).contains(&format!("controller version {newer}, newer than")),
            "{}",
            text(&out.stderr)
        );
        set_build_metadata(&path, "controller_version", &older);
        let log = path.to_str().unwrap();
        for resim in [false, true] {
            let mut args = vec!["replay", log];
            if resim {
                args.push("--resim");
            }
            let out = anpid(&args);
            let stderr = text(&out.stderr);
            assert!(!stderr.contains("panicked"), "{stderr}");
            if reproducible {
                assert!(out.status.success(), "{controller} {args:?}: {stderr}");
            } else {
                assert_eq!(
                    out.status.code(),
                    Some(1),
                    "{controller} {args:?}: {stderr}"
                );
                assert!(
                    stderr.contains(&format!("controller version {older}"))
                        && stderr.contains(&format!("`{controller}` in this build"))
                        && stderr.contains("cannot be reproduced bit for bit"),
                    "{controller} {args:?}: {stderr}"
                );
            }
        }
    }
}

#[test]
fn a_sim_log_replays_and_resimulates_bit_exact() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sim.mcap");
    sim_log(&path);
    let log = path.to_str().unwrap();

    let replay = anpid(&["replay", log, "--json"]);
    assert!(
        replay.status.success(),
        "{}{}",
        text(&replay.stdout),
        text(&replay.stderr)
    );
    let result: serde_json::Value = serde_json::from_slice(&replay.stdout).unwrap();
    assert_eq!(result["exact"], true);
    assert_eq!(result["compared"], 2001);

    let resim = anpid(&["replay", log, "--resim", "--json"]);
    assert!(
        resim.status.success(),
        "{}{}",
        text(&resim.stdout),
        text(&resim.stderr)
    );
    let result: serde_json::Value = serde_json::from_slice(&resim.stdout).unwrap();
    assert_eq!(result["exact"], true);
    assert_eq!(result["compared"], 2001);

    let what_if = anpid(&["replay", log, "--what-if", "--controller", "cpid", "--json"]);
    assert!(what_if.status.success(), "{}", text(&what_if.stderr));
    let result: serde_json::Value = serde_json::from_slice(&what_if.stdout).unwrap();
    assert_eq!(result["what_if"]["controller"], "cpid");

    let csv = dir.path().join("run.csv");
    let report = anpid(&["report", log, "--json", "--csv", csv.to_str().unwrap()]);
    assert!(report.status.success(), "{}", text(&report.stderr));
    let result: serde_json::Value = serde_json::from_slice(&report.stdout).unwrap();
    assert_eq!(result["expected_cycles"], 2001);
    assert_eq!(result["latency_consistent"], true);
    for channel in result["channels"].as_array().unwrap() {
        assert_eq!(channel["missing"], 0, "{channel}");
    }
    let rows = std::fs::read_to_string(&csv).unwrap().lines().count();
    assert_eq!(rows, 2001 + 1);
}

#[test]
fn a_replay_of_an_altered_log_names_the_cycle_and_exits_1() {
    use anpid::config::Config;
    use anpid::latency::LatencyHistograms;
    use anpid::log::{LoggedCycle, McapLogWriter, RunMetadata, RunSummary};

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("altered.mcap");
    let config = Config::load(None, &["run.duration_s=1".to_owned()]).unwrap();
    let mut writer = McapLogWriter::create(&path, &RunMetadata::new(&config)).unwrap();
    let outcome = anpid::sim::run_with(
        &config,
        &mut |record: &anpid::sim::CycleRecord<'_>| -> Result<(), anpid::sim::ObserverError> {
            let mut cycle = LoggedCycle::in_process(record);
            if let Some(command) = cycle.command.as_mut()
                && record.sample.cycle == 321
            {
                command.output.tau.x = f64::from_bits(command.output.tau.x.to_bits() - 1);
            }
            writer.write_cycle(&cycle)?;
            Ok(())
        },
    )
    .unwrap();
    let summary = RunSummary {
        cycles_planned: outcome.cycles,
        cycles_completed: Some(outcome.cycles),
        cycles_logged: outcome.cycles,
        plant_end: Some("completed".to_owned()),
        ..RunSummary::default()
    };
    writer.finish(&summary, &LatencyHistograms::new()).unwrap();

    let out = anpid(&["replay", path.to_str().unwrap()]);
    let stdout = text(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{stdout}{}", text(&out.stderr));
    assert!(stdout.contains("1 mismatched"), "{stdout}");
    assert!(
        stdout.contains("first mismatch: cycle 321 tau[0]"),
        "{stdout}"
    );
}

#[test]
fn set_without_what_if_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sim.mcap");
    sim_log(&path);
    // Overrides change the run: only --what-if takes them, a check must not.
    let out = anpid(&[
        "replay",
        path.to_str().unwrap(),
        "--set",
        "controller.lambda=0",
    ]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
}

#[test]
fn a_log_cut_at_60_percent_is_recovered() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sim.mcap");
    sim_log(&path);
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();

    let read = anpid(&["replay", cut.to_str().unwrap()]);
    assert_eq!(read.status.code(), Some(2));
    let stderr = text(&read.stderr);
    assert!(
        stderr.contains("truncated") && stderr.contains("anpid recover"),
        "{stderr}"
    );
    assert!(stderr.contains("cut.mcap"), "{stderr}");

    let recovered = dir.path().join("recovered.mcap");
    let out = anpid(&[
        "recover",
        cut.to_str().unwrap(),
        recovered.to_str().unwrap(),
    ]);
    // Something was lost (the cut-off chunks): exit 1.
    assert_eq!(out.status.code(), Some(1), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    let messages: u64 = stdout
        .split_whitespace()
        .nth(1)
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no message count in {stdout:?}"));
    assert!(messages > 0, "{stdout}");

    let replay = anpid(&["replay", recovered.to_str().unwrap(), "--json"]);
    assert!(replay.status.success(), "{}", text(&replay.stderr));
    let result: serde_json::Value = serde_json::from_slice(&replay.stdout).unwrap();
    assert_eq!(result["exact"], true);
    assert!(result["compared"].as_u64().unwrap() > 0);
}

#[test]
fn garbage_empty_and_missing_files_give_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let garbage = dir.path().join("garbage.mcap");
    std::fs::write(
        &garbage,
        b"this is not an MCAP file at all, just text\n".repeat(50),
    )
    .unwrap();
    let empty = dir.path().join("empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    let magic_only = dir.path().join("magic.mcap");
    std::fs::write(&magic_only, b"\x89MCAP0\r\n").unwrap();
    // A valid log with a flipped byte in the middle: a chunk CRC catches it.
    let corrupt = dir.path().join("corrupt.mcap");
    let good = dir.path().join("good.mcap");
    sim_log(&good);
    let mut bytes = std::fs::read(&good).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x40;
    std::fs::write(&corrupt, &bytes).unwrap();

    for (file, expected, code) in [
        (&garbage, "not an MCAP file", 2),
        (&empty, "empty", 2),
        (&magic_only, "truncated", 2),
        (&corrupt, "corrupt", 2),
    ] {
        for command in ["replay", "report"] {
            let out = anpid(&[command, file.to_str().unwrap()]);
            let stderr = text(&out.stderr);
            assert_eq!(
                out.status.code(),
                Some(code),
                "{command} {file:?}: {stderr}"
            );
            assert!(stderr.contains(expected), "{command} {file:?}: {stderr}");
            assert!(
                stderr.contains(file.file_name().unwrap().to_str().unwrap()),
                "{stderr}"
            );
            assert!(!stderr.contains("panicked"), "{stderr}");
        }
    }
    for file in [&garbage, &empty] {
        let out = anpid(&[
            "recover",
            file.to_str().unwrap(),
            dir.path().join("o.mcap").to_str().unwrap(),
        ]);
        assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
    }
    let missing = anpid(&["replay", dir.path().join("nope.mcap").to_str().unwrap()]);
    assert_eq!(missing.status.code(), Some(2));
    assert!(text(&missing.stderr).contains("nope.mcap"));
}

#[test]
fn a_slice_replays_resimulates_and_reports_through_the_cli() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sim.mcap");
    sim_log(&path);
    let log = path.to_str().unwrap();
    let slice = ["--from-cycle", "1500", "--to-cycle", "1799", "--json"];
    for resim in [false, true] {
        let mut args = vec!["replay", log];
        if resim {
            args.push("--resim");
        }
        args.extend(slice);
        let out = anpid(&args);
        assert!(
            out.status.success(),
            "{}{}",
            text(&out.stdout),
            text(&out.stderr)
        );
        let result: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(result["exact"], true, "{result}");
        assert_eq!(result["compared"], 300);
        assert_eq!(result["started_at"], 1000, "the snapshot at 1 s");
    }
    let mut args = vec!["report", log];
    args.extend(slice);
    let out = anpid(&args);
    assert!(
        out.status.success(),
        "{}{}",
        text(&out.stdout),
        text(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["expected_cycles"], 300);
    assert_eq!(report["verdicts"]["checked"], 300);
    assert_eq!(report["slice"], serde_json::json!([1500, 1799]));
}

/// With latency, a sample starts with the torque in force from the cycle before (a late
/// command, held): a sliced report takes it from the record before the slice, so its verdicts
/// agree with the log wherever the slice starts.
#[test]
fn a_sliced_report_of_a_run_with_latency_recomputes_every_verdict() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("late.mcap");
    sim_log_with(&path, &["--latency", "normal:800,600"]);
    let log = path.to_str().unwrap();
    for (from, to) in [
        ("1", "40"),
        ("700", "701"),
        ("1200", "1500"),
        ("1999", "2000"),
    ] {
        let out = anpid(&[
            "report",
            log,
            "--from-cycle",
            from,
            "--to-cycle",
            to,
            "--json",
        ]);
        assert!(
            out.status.success(),
            "{from}..={to}: {}{}",
            text(&out.stdout),
            text(&out.stderr)
        );
        let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let checked = report["verdicts"]["checked"].as_u64().unwrap();
        let span = to.parse::<u64>().unwrap() - from.parse::<u64>().unwrap() + 1;
        assert_eq!(checked, span, "{from}..={to}: {report}");
        assert_eq!(
            report["verdicts"]["disagreements"], 0,
            "{from}..={to}: {report}"
        );
    }
}

#[test]
fn a_slice_that_is_reversed_or_beyond_the_log_exits_2_with_a_sentence() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sim.mcap");
    sim_log(&path);
    let log = path.to_str().unwrap();
    for (args, expected) in [
        (
            vec!["replay", log, "--from-cycle", "900", "--to-cycle", "100"],
            "--from-cycle 900 is after --to-cycle 100",
        ),
        (
            vec!["report", log, "--from-cycle", "900", "--to-cycle", "100"],
            "--from-cycle 900 is after --to-cycle 100",
        ),
        (
            vec!["replay", log, "--resim", "--from-cycle", "5000"],
            "--from-cycle 5000 is beyond the log, whose last cycle is 2000",
        ),
        (
            vec!["report", log, "--from-cycle", "10", "--to-cycle", "99999"],
            "--to-cycle 99999 is beyond the log, whose last cycle is 2000",
        ),
    ] {
        let out = anpid(&args);
        assert_eq!(
            out.status.code(),
            Some(2),
            "{args:?}: {}",
            text(&out.stderr)
        );
        let stderr = text(&out.stderr);
        assert!(stderr.contains(expected), "{args:?}: {stderr}");
        assert_eq!(stderr.trim().lines().count(), 1, "one sentence: {stderr}");
        assert!(!stderr.contains("panicked"));
    }
}

//! The log subcommands through the real `anpid` binary: sim → replay/resim, recovery of a
//! truncated file, replay of a log that lost records (recorded, corrupted and recovered for
//! real), and clear errors (never a panic) on unusable input.

use crate::common;

use std::path::Path;
use std::process::Output;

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
/// `anpid replay ARGS…`, with `--resim` when `resim`, asserted to exit with `code`.
fn replay_exits(args: &[&str], resim: bool, code: i32) -> Output {
    let mut all = vec!["replay"];
    all.extend_from_slice(args);
    if resim {
        all.push("--resim");
    }
    let out = anpid(&all);
    assert_eq!(
        out.status.code(),
        Some(code),
        "{all:?}: {}",
        common::output_text(&out)
    );
    out
}

#[test]
fn resim_of_a_log_from_another_physics_version_fails_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sim.mcap");
    sim_log(&path);
    let older = (anpid::model::arm::PHYSICS_VERSION - 1).to_string();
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
    let older = (anpid::model::control::CONTROLLER_VERSION - 1).to_string();
    for (controller, reproducible) in [("anpid", false), ("anpid_plus", false), ("cpid", true)] {
        let path = dir.path().join(format!("{controller}.mcap"));
        sim_log_with(&path, &["--controller", controller]);
        let newer = (anpid::model::control::CONTROLLER_VERSION + 1).to_string();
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
    assert_eq!(result["incomplete"], false, "{result}");
    assert_eq!(result["stopped_at"], serde_json::Value::Null, "{result}");
    assert_eq!(
        result["stopped_reason"],
        serde_json::Value::Null,
        "{result}"
    );
    assert_eq!(result["not_compared_cycles"], 0, "{result}");
    assert_eq!(result["expected_cycles"], 2001, "{result}");
    let text_out = anpid(&["replay", log]);
    assert_eq!(
        text(&text_out.stdout),
        "replay of the controller commands: 2001 cycles compared, 0 mismatched\nbit-exact\n"
    );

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

    // What-if compares tracking over the metric window: a log whose window is in its run.
    let windowed = dir.path().join("windowed.mcap");
    sim_log_with(
        &windowed,
        &[
            "--set",
            "metrics.window_start_s=1",
            "--set",
            "metrics.window_end_s=2",
        ],
    );
    let what_if = anpid(&[
        "replay",
        windowed.to_str().unwrap(),
        "--what-if",
        "--controller",
        "cpid",
        "--json",
    ]);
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

/// A complete 1 s `sim` log at `path` whose records of cycle 321 `edit` altered.
fn sim_log_with_cycle_321_edited(
    path: &std::path::Path,
    edit: impl Fn(&mut anpid::log::LoggedCycle),
) {
    use anpid::config::Config;
    use anpid::log::{LoggedCycle, McapLogWriter, RunMetadata, RunSummary};
    use anpid::platform::latency::LatencyHistograms;

    let config = Config::load(None, &["run.duration_s=1".to_owned()]).unwrap();
    let mut writer = McapLogWriter::create(path, &RunMetadata::new(&config)).unwrap();
    let outcome = anpid::sim::run_with(
        &config,
        &mut |record: &anpid::sim::CycleRecord<'_>| -> Result<(), anpid::sim::ObserverError> {
            let mut cycle = LoggedCycle::in_process(record);
            if record.sample.cycle == 321 {
                edit(&mut cycle);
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
        plant_end: Some(anpid::log::summaries::LoggedEnd::Completed),
        ..RunSummary::default()
    };
    writer.finish(&summary, &LatencyHistograms::new()).unwrap();
}

#[test]
fn a_replay_of_an_altered_log_names_the_cycle_and_exits_1() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("altered.mcap");
    sim_log_with_cycle_321_edited(&path, |cycle| {
        if let Some(command) = cycle.command.as_mut() {
            command.output.tau.x = f64::from_bits(command.output.tau.x.to_bits() - 1);
        }
    });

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

    // The recovered first half has no summary and lacks the plan's last cycles: `report` calls
    // it incomplete, and `replay` compares what it holds and says what it lacks, exit 1.
    let log = recovered.to_str().unwrap();
    let report = anpid(&["report", log, "--json"]);
    assert_eq!(report.status.code(), Some(1), "{}", text(&report.stderr));
    let report: serde_json::Value = serde_json::from_slice(&report.stdout).unwrap();
    let gaps = &report["channels"][0]["first_gaps"];
    let first_lost = gaps[0][0].as_u64().unwrap_or_else(|| panic!("{report}"));
    assert_eq!(gaps, &serde_json::json!([[first_lost, 2000]]), "{report}");
    let last = first_lost - 1;
    for resim in [false, true] {
        let mut args = vec!["replay", log];
        if resim {
            args.push("--resim");
        }
        let out = anpid(&args);
        let stdout = text(&out.stdout);
        assert_eq!(
            out.status.code(),
            Some(1),
            "resim {resim}: {stdout}{}",
            text(&out.stderr)
        );
        assert!(
            stdout.contains(&format!(
                "stopped at cycle {first_lost}: the log ends after cycle {last} and has no summary \
                 (the run did not finish its log): it lacks cycles {first_lost}–2000 of the 2001 planned"
            )),
            "resim {resim}: {stdout}"
        );
        assert!(
            stdout.contains(&format!(
                "INCOMPLETE: the {first_lost} cycles compared are bit-exact, but {} of the 2001 cycles the log should hold were not compared ({first_lost}–2000)",
                2001 - first_lost
            )),
            "resim {resim}: {stdout}"
        );
        assert_no_plain_bit_exact(&stdout);
        args.push("--json");
        let out = anpid(&args);
        assert_eq!(out.status.code(), Some(1), "{args:?}");
        let result: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(result["exact"], false, "{result}");
        assert_eq!(result["incomplete"], true, "{result}");
        assert_eq!(result["mismatched_cycles"], 0, "{result}");
        assert_eq!(result["compared"], first_lost, "{result}");
        assert_eq!(result["stopped_at"], first_lost, "{result}");
        assert_eq!(result["expected_from"], "plan", "{result}");
        assert_eq!(
            result["not_compared"],
            serde_json::json!([[first_lost, 2000]]),
            "{result}"
        );
        assert!(
            result["stopped_reason"]
                .as_str()
                .unwrap()
                .contains("has no summary"),
            "{result}"
        );
    }
    // A slice inside what the log holds is checked whole.
    let to = (last / 2).to_string();
    let out = anpid(&["replay", log, "--from-cycle", "10", "--to-cycle", &to]);
    let stdout = text(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{stdout}{}", text(&out.stderr));
    assert!(stdout.lines().any(|line| line == "bit-exact"), "{stdout}");
    assert!(stdout.contains("the log has no summary"), "{stdout}");
    // Past its last cycle: bad input, one sentence.
    let beyond = (last + 1).to_string();
    let out = anpid(&["replay", log, "--from-cycle", &beyond]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out.stdout));
    let stderr = text(&out.stderr);
    assert!(
        stderr.contains(&format!(
            "--from-cycle {beyond} is beyond the log, whose last cycle is {last}"
        )),
        "{stderr}"
    );
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
}

/// No line of a replay's text says a bare `bit-exact` (the verdict on a whole, complete log).
fn assert_no_plain_bit_exact(stdout: &str) {
    assert!(
        !stdout.lines().any(|line| line.trim() == "bit-exact"),
        "an incomplete log is not called bit-exact: {stdout}"
    );
}

/// A copy of `log` with 16 bytes overwritten in the middle of its middle chunk's compressed
/// data (the review's `dd`), recovered by `anpid recover` into `out` (exit 1: the chunk is
/// dropped). Returns the cycles the recovered log lacks, as `anpid report` lists them.
fn corrupt_and_recover(log: &Path, out: &Path) -> (u64, u64) {
    let mut bytes = std::fs::read(log).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .expect("a finished log has a summary");
    let chunks = &summary.chunk_indexes;
    let middle = &chunks[chunks.len() / 2];
    let at = (middle.compressed_data_offset().unwrap() + middle.compressed_size / 2) as usize;
    bytes[at..at + 16].copy_from_slice(b"XXXXXXXXXXXXXXXX");
    let damaged = out.with_extension("damaged.mcap");
    std::fs::write(&damaged, &bytes).unwrap();
    let recover = anpid(&["recover", damaged.to_str().unwrap(), out.to_str().unwrap()]);
    assert_eq!(
        recover.status.code(),
        Some(1),
        "{}{}",
        text(&recover.stdout),
        text(&recover.stderr)
    );
    let report = anpid(&["report", out.to_str().unwrap(), "--json"]);
    assert_eq!(report.status.code(), Some(1), "{}", text(&report.stderr));
    let report: serde_json::Value = serde_json::from_slice(&report.stdout).unwrap();
    let gaps = &report["channels"][0]["first_gaps"];
    assert_eq!(gaps.as_array().map(Vec::len), Some(1), "one gap: {report}");
    let gap = (gaps[0][0].as_u64().unwrap(), gaps[0][1].as_u64().unwrap());
    for channel in report["channels"].as_array().unwrap().iter().take(3) {
        assert_eq!(
            channel["first_gaps"],
            serde_json::json!([[gap.0, gap.1]]),
            "every per-cycle channel lost the chunk's cycles: {report}"
        );
    }
    assert!(gap.0 > 0 && gap.1 < 2000, "a gap in the middle: {gap:?}");
    (gap.0, gap.1)
}

/// The first cycle after `after` with a controller snapshot (every `every` cycles).
fn snapshot_after(after: u64, every: u64) -> u64 {
    (after / every + 1) * every
}

/// `replay` and `replay --resim` of a 2001-cycle log that lacks `gap` (snapshots every
/// `every` cycles): each compares up to the gap, takes up again at the first snapshot it can
/// (`replay` needs the snapshot's state; `--resim` the cycle before's timing too), says where
/// and why in a sentence, never a bare "bit-exact", and exits 1; the JSON carries it all.
fn assert_replays_incomplete_around(log: &Path, gap: (u64, u64), every: u64) {
    let (a, b) = gap;
    for resim in [false, true] {
        let resumed = snapshot_after(if resim { b + 1 } else { b }, every);
        assert!(resumed <= 2000, "the log has a snapshot after the gap");
        let compared = a + 2001 - resumed;
        let mut args = vec!["replay", log.to_str().unwrap()];
        if resim {
            args.push("--resim");
        }
        let out = anpid(&args);
        let stdout = text(&out.stdout);
        assert_eq!(
            out.status.code(),
            Some(1),
            "resim {resim}: {stdout}{}",
            text(&out.stderr)
        );
        assert!(
            stdout.contains(&format!(
                "stopped at cycle {a}: the log lacks cycles {a}–{b} (lost records; `anpid report` lists them); \
                 taken up again at the controller snapshot of cycle {resumed}"
            )),
            "resim {resim}: {stdout}"
        );
        assert!(
            stdout.contains(&format!(
                "INCOMPLETE: the {compared} cycles compared are bit-exact, but {} of the 2001 cycles the log should hold were not compared ({a}–{})",
                resumed - a,
                resumed - 1
            )),
            "resim {resim}: {stdout}"
        );
        assert_no_plain_bit_exact(&stdout);

        args.push("--json");
        let out = anpid(&args);
        assert_eq!(out.status.code(), Some(1), "{args:?}");
        let result: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(result["exact"], false, "{result}");
        assert_eq!(result["incomplete"], true, "{result}");
        assert_eq!(result["mismatched_cycles"], 0, "{result}");
        assert_eq!(result["compared"], compared, "{result}");
        assert_eq!(result["stopped_at"], a, "{result}");
        assert!(
            result["stopped_reason"]
                .as_str()
                .unwrap()
                .contains(&format!("the log lacks cycles {a}–{b}")),
            "{result}"
        );
        assert_eq!(
            result["resumed_at"],
            serde_json::json!([resumed]),
            "{result}"
        );
        assert_eq!(
            result["not_compared"],
            serde_json::json!([[a, resumed - 1]]),
            "{result}"
        );
        assert_eq!(result["not_compared_cycles"], resumed - a, "{result}");
        assert_eq!(result["expected_cycles"], 2001, "{result}");
        assert_eq!(result["expected_from"], "plant", "{result}");
    }
}

/// The hostile review's case on a real three-process run: a corrupt chunk in the middle of its
/// log, salvaged by `anpid recover`. The original replays bit-exact (exit 0); the recovered
/// copy is compared around the gap and called incomplete, exit 1, in text and JSON.
#[test]
fn a_run_log_recovered_around_a_corrupt_chunk_replays_incomplete_with_exit_1() {
    let (output, report, dir) =
        common::run("replay-gap-run", &["--rate", "1000", "--duration", "2"]);
    assert_eq!(report["status"], "ok", "{}", common::output_text(&output));
    let log = dir.join("run.mcap");
    for resim in [false, true] {
        let out = replay_exits(&[log.to_str().unwrap(), "--json"], resim, 0);
        let result: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(result["exact"], true, "{result}");
        assert_eq!(result["incomplete"], false, "{result}");
        assert_eq!(result["compared"], 2001, "{result}");
    }
    let recovered = dir.join("recovered.mcap");
    let gap = corrupt_and_recover(&log, &recovered);
    assert_replays_incomplete_around(&recovered, gap, 1000);
}

/// The same on an `anpid sim` log with a snapshot every 0.3 s, and its slices: one the log lost
/// whole, or past its end, is bad input (exit 2, one sentence); one that starts after the gap
/// but before the snapshot the replay takes up at leaves its first cycles uncompared (exit 1);
/// one from that snapshot on is bit-exact (exit 0).
#[test]
fn a_sim_log_recovered_around_a_corrupt_chunk_is_incomplete_and_its_slices_say_what_they_hold() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("sim.mcap");
    sim_log_with(&path, &["--set", "log.snapshot_interval_s=0.3"]);
    let recovered = dir.path().join("recovered.mcap");
    let (a, b) = corrupt_and_recover(&path, &recovered);
    assert_replays_incomplete_around(&recovered, (a, b), 300);
    let log = recovered.to_str().unwrap();

    let (from, to) = ((a + 1).to_string(), b.to_string());
    for resim in [false, true] {
        let out = replay_exits(&[log, "--from-cycle", &from, "--to-cycle", &to], resim, 2);
        let stderr = text(&out.stderr);
        assert!(
            stderr.contains(&format!(
                "the log holds no record of cycles {from}–{to}, so the slice has nothing to compare"
            )),
            "{stderr}"
        );
        assert_eq!(stderr.trim().lines().count(), 1, "one sentence: {stderr}");
    }

    // From just after the gap: nothing can be compared before the next snapshot.
    let resumed = snapshot_after(b + 1, 300);
    let (from, to) = ((b + 1).to_string(), (resumed - 1).to_string());
    let out = anpid(&[
        "replay",
        log,
        "--from-cycle",
        &from,
        "--to-cycle",
        &to,
        "--json",
    ]);
    assert_eq!(out.status.code(), Some(1), "{}", text(&out.stderr));
    let result: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(result["compared"], 0, "{result}");
    assert_eq!(result["incomplete"], true, "{result}");
    assert_eq!(
        result["not_compared"],
        serde_json::json!([[b + 1, resumed - 1]]),
        "{result}"
    );
    assert!(
        result["stopped_reason"]
            .as_str()
            .unwrap()
            .contains(&format!("the log lacks cycles {a}–{b}")),
        "{result}"
    );
    let out = anpid(&["replay", log, "--from-cycle", &from, "--to-cycle", &to]);
    assert!(
        text(&out.stdout).contains("INCOMPLETE: nothing was compared"),
        "{}",
        text(&out.stdout)
    );

    // From the snapshot on, the slice holds every cycle.
    let from = resumed.to_string();
    for resim in [false, true] {
        let out = replay_exits(&[log, "--from-cycle", &from, "--json"], resim, 0);
        let result: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(result["exact"], true, "{result}");
        assert_eq!(result["compared"], 2001 - resumed, "{result}");
        assert_eq!(result["stopped_at"], serde_json::Value::Null, "{result}");
    }

    let out = anpid(&["replay", log, "--from-cycle", "2001"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        text(&out.stderr).contains("--from-cycle 2001 is beyond the log, whose last cycle is 2000"),
        "{}",
        text(&out.stderr)
    );
}

/// A foreign controller cannot be restored from a snapshot: `replay --controller-cmd` of a
/// recovered log stops at the gap for good, says so, and exits 1.
#[test]
fn an_external_replay_stops_at_a_gap_for_good_and_exits_1() {
    let Some(example) = common::example_binary() else {
        return;
    };
    let command = format!("{} serve", example.display());
    let (output, report, dir) = common::run(
        "replay-gap-external",
        &[
            "--mode",
            "lockstep",
            "--duration",
            "2",
            "--controller-cmd",
            &command,
        ],
    );
    assert_eq!(report["status"], "ok", "{}", common::output_text(&output));
    let recovered = dir.join("recovered.mcap");
    let (a, b) = corrupt_and_recover(&dir.join("run.mcap"), &recovered);
    for resim in [false, true] {
        let mut args = vec![
            "replay",
            recovered.to_str().unwrap(),
            "--controller-cmd",
            &command,
            "--json",
        ];
        if resim {
            args.push("--resim");
        }
        let out = anpid(&args);
        assert_eq!(out.status.code(), Some(1), "{}", common::output_text(&out));
        let result: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(result["compared"], a, "{result}");
        assert_eq!(result["incomplete"], true, "{result}");
        assert_eq!(result["stopped_at"], a, "{result}");
        assert_eq!(result["resumed_at"], serde_json::json!([]), "{result}");
        assert_eq!(
            result["not_compared"],
            serde_json::json!([[a, 2000]]),
            "{result}"
        );
        let reason = result["stopped_reason"].as_str().unwrap();
        assert!(
            reason.contains(&format!("the log lacks cycles {a}–{b}"))
                && reason.contains("cannot be taken up again"),
            "{result}"
        );
    }
}

/// A log that lost one command record: `replay` goes on past it (the controller saw the
/// state) but does not count it compared, names it, and exits 1; `--resim`, which compares
/// the plant states, all there, is bit-exact.
#[test]
fn a_lost_command_record_is_named_and_replay_exits_1() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("lost-command.mcap");
    sim_log_with_cycle_321_edited(&path, |cycle| cycle.command = None);
    let log = path.to_str().unwrap();

    let out = anpid(&["replay", log]);
    let stdout = text(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{stdout}{}", text(&out.stderr));
    assert!(
        stdout.contains("not compared for want of their command records (lost; `anpid report` lists them): cycles 321 (1 in all)"),
        "{stdout}"
    );
    assert!(
        stdout.contains("INCOMPLETE: the 1000 cycles compared are bit-exact, but 1 of the 1001 cycles the log should hold were not compared (321)"),
        "{stdout}"
    );
    assert_no_plain_bit_exact(&stdout);
    let out = anpid(&["replay", log, "--json"]);
    let result: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(result["exact"], false, "{result}");
    assert_eq!(
        result["stopped_at"],
        serde_json::Value::Null,
        "it went on: {result}"
    );
    assert_eq!(
        result["missing_records"],
        serde_json::json!({"record": "command", "cycles": 1, "first": [[321, 321]]}),
        "{result}"
    );
    assert_eq!(
        result["not_compared"],
        serde_json::json!([[321, 321]]),
        "{result}"
    );

    let out = anpid(&["replay", log, "--resim"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out.stdout));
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
        let out = replay_exits(&[&[log][..], &slice[..]].concat(), resim, 0);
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

/// With `loop.fallback = "zero"` a miss switches to zero torque at the deadline, but only away
/// from a torque that is not zero already: the recomputation needs the commands' values, and
/// takes them from the logged commands (it used to pass zeros and so disagreed on every miss).
#[test]
fn a_zero_fallback_log_recomputes_every_verdict_whole_and_sliced() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("zero.mcap");
    sim_log_with(
        &path,
        &["--latency", "normal:450,200", "--set", "loop.fallback=zero"],
    );
    let log = path.to_str().unwrap();
    for slice in [vec![], vec!["--from-cycle", "700", "--to-cycle", "1500"]] {
        let mut args = vec!["report", log, "--json"];
        args.extend(&slice);
        let out = anpid(&args);
        assert!(
            out.status.success(),
            "{slice:?}: {}{}",
            text(&out.stdout),
            text(&out.stderr)
        );
        let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let misses = report["deadline_misses"].as_u64().unwrap();
        assert!(
            misses > 100,
            "{slice:?}: too few misses to see the rule: {report}"
        );
        assert_eq!(
            report["verdicts"]["disagreements"], 0,
            "{slice:?}: {report}"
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

/// `anpid ARGS`, killed (and the test failed) if it has not ended within 60 s: a command that
/// opens a FIFO for reading waits for a writer forever.
fn anpid_within_a_minute(args: &[&str]) -> Output {
    use std::time::{Duration, Instant};
    let mut child = std::process::Command::new(common::ANPID)
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let started = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if started.elapsed() > Duration::from_secs(60) {
            child.kill().unwrap();
            child.wait().unwrap();
            panic!("anpid {} hung for 60 s", args.join(" "));
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    child.wait_with_output().unwrap()
}

fn make_fifo(path: &Path) {
    rustix::fs::mkfifoat(
        rustix::fs::CWD,
        path,
        rustix::fs::Mode::from_raw_mode(0o600),
    )
    .expect("mkfifo");
}

/// Every command that reads a file (a log, a trace, a configuration, a gate file) refuses one
/// that is not a regular file, at once, with exit 2 and one sentence naming it and what it is:
/// a FIFO (which made them all wait forever for a writer), a character device (`/dev/zero`
/// was called "empty"), a /proc file (which gave exit 1 "Invalid argument (os error 22)") and
/// a directory.
#[test]
fn inputs_that_are_not_regular_files_exit_2_at_once_naming_what_they_are() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("log.fifo");
    make_fifo(&fifo);
    let good = dir.path().join("good.mcap");
    sim_log(&good);
    let good = good.to_str().unwrap();
    let directory = dir.path().join("a-directory");
    std::fs::create_dir(&directory).unwrap();
    let recovered = dir.path().join("out.mcap");
    let recovered = recovered.to_str().unwrap();

    for (file, what) in [
        (
            fifo.to_str().unwrap(),
            "is a FIFO (named pipe), not a regular file",
        ),
        ("/dev/zero", "is a character device, not a regular file"),
        ("/proc/self/status", "is not a regular file on disk"),
        (directory.to_str().unwrap(), "is a directory"),
    ] {
        let trace = format!("trace:{file}");
        let commands: Vec<Vec<&str>> = vec![
            vec!["report", file],
            vec!["replay", file],
            vec!["replay", file, "--resim"],
            vec!["replay", file, "--what-if"],
            vec!["replay", file, "--controller-cmd", "true"],
            vec!["recover", file, recovered],
            vec!["sim", "--latency", &trace],
            vec!["budget", "--trace", file],
            vec!["sim", "--config", file],
            vec!["budget", "--config", file],
            vec!["report", good, "--gate", file],
        ];
        for args in commands {
            let out = anpid_within_a_minute(&args);
            let stderr = text(&out.stderr);
            let shown = args.join(" ");
            assert_eq!(out.status.code(), Some(2), "anpid {shown}: {stderr}");
            assert_eq!(stderr.lines().count(), 1, "anpid {shown}: {stderr}");
            assert!(
                stderr.contains(file) && stderr.contains(what),
                "anpid {shown}: {stderr}"
            );
            assert!(
                out.stdout.is_empty(),
                "anpid {shown}: {}",
                text(&out.stdout)
            );
        }
    }
    use std::os::unix::fs::FileTypeExt as _;
    assert!(
        std::fs::symlink_metadata(&fifo)
            .unwrap()
            .file_type()
            .is_fifo(),
        "the FIFO is left as it was"
    );
    assert!(!Path::new(recovered).exists(), "nothing was recovered");
}

/// `anpid_link` keeps state beyond the paper's (the held torques, the previous velocities, the
/// step count): its log replays bit for bit, whole, sliced from a snapshot, and re-simulated.
#[test]
fn an_anpid_link_log_replays_bit_exact_whole_sliced_and_resimulated() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("link.mcap");
    sim_log_with(&path, &["--controller", "anpid_link"]);
    let log = path.to_str().unwrap();
    for extra in [&[][..], &["--from-cycle", "1500"][..], &["--resim"][..]] {
        let mut args = vec!["replay", log, "--json"];
        args.extend(extra);
        let replay = anpid(&args);
        assert!(
            replay.status.success(),
            "{extra:?}: {}",
            text(&replay.stderr)
        );
        let result: serde_json::Value = serde_json::from_slice(&replay.stdout).unwrap();
        assert_eq!(result["exact"], true, "{extra:?}: {result}");
        let expected = if extra.is_empty() || extra[0] == "--resim" {
            2001
        } else {
            501
        };
        assert_eq!(result["compared"], expected, "{extra:?}: {result}");
    }
    // Behind 3 ms ± 0.5 ms of modelled transport delay, with late torques applied: each state
    // carries the age of the command acting on the arm (the log holds it; the log check
    // recomputes it from the switches), and a plain replay, which feeds the logged states,
    // gives anpid_link the same ages and so the same torques.
    let delayed = dir.path().join("link-delayed.mcap");
    sim_log_with(
        &delayed,
        &[
            "--controller",
            "anpid_link",
            "--latency",
            "normal:3000,500",
            "--set",
            "loop.late=apply",
        ],
    );
    let contents = anpid::log::read_log(&delayed).unwrap();
    let ages: Vec<u64> = contents
        .states
        .iter()
        .map(|s| s.sample.command_age_ns)
        .collect();
    assert_eq!(ages.len(), 2001);
    assert_eq!(ages[0], 0);
    // No command is younger than the modelled delay's floor (3 ms − 6 σ, clamped at 0, is far
    // below; a normal draw under 1 ms in 2000 is beyond 4 σ).
    let young = ages[1..].iter().filter(|&&age| age < 1_000_000).count();
    assert_eq!(young, 0, "{:?}", &ages[..20]);
    let report = anpid(&["report", delayed.to_str().unwrap(), "--json"]);
    let report: serde_json::Value = serde_json::from_slice(&report.stdout).unwrap();
    assert_eq!(report["verdicts"]["checked"], 2001, "{report:#}");
    assert_eq!(report["verdicts"]["disagreements"], 0, "{report:#}");
    for extra in [&[][..], &["--from-cycle", "1500"][..], &["--resim"][..]] {
        let mut args = vec!["replay", delayed.to_str().unwrap(), "--json"];
        args.extend(extra);
        let replay = anpid(&args);
        let result: serde_json::Value = serde_json::from_slice(&replay.stdout).unwrap();
        assert_eq!(result["exact"], true, "{extra:?}: {result}");
        assert!(
            replay.status.success(),
            "{extra:?}: {}",
            text(&replay.stderr)
        );
    }
}

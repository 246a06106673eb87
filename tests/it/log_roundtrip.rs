//! The MCAP log through the library: every channel round-trips bit for bit, and the offline
//! checks (replay, re-simulation, report) catch what they must.

use std::path::Path;

use anpid::analysis::log_report::{LogReport, analyse};
use anpid::analysis::replay::{replay_commands, resimulate};
use anpid::config::Config;
use anpid::log::{
    CycleRange, CycleRecords, LogStream, LoggedCycle, McapLogWriter, RunMetadata, RunSummary,
    read_log, topic,
};
use anpid::platform::latency::LatencyHistograms;
use anpid::sim::{self, CycleRecord, LatencyModel, ObserverError, SimObserver, SimulatedTimeline};
use anpid::timing::machine::LateTorque;

fn open(path: &Path) -> LogStream {
    LogStream::open(path).expect("the log opens")
}

fn report_of(path: &Path, range: CycleRange) -> LogReport {
    analyse(&mut open(path), range, &mut |_| Ok(())).expect("analyse")
}

fn short_config(extra: &[&str]) -> Config {
    let mut overrides: Vec<String> = [
        "run.duration_s=2",
        "metrics.window_start_s=0.5",
        "metrics.window_end_s=1.5",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    overrides.extend(extra.iter().map(|s| s.to_string()));
    Config::load(None, &overrides).expect("test configuration is valid")
}

/// Torque k arrives at its tick, except where `miss` says: then three quarters of a period
/// later, past the default deadline (half a period).
struct Misses<F> {
    miss: F,
    period_ns: u64,
}

impl<F: Fn(u64) -> bool> LatencyModel for Misses<F> {
    fn arrival_offset_ns(&mut self, cycle: u64) -> Option<u64> {
        Some(if (self.miss)(cycle) {
            3 * self.period_ns / 4
        } else {
            0
        })
    }
}

/// Runs `config` in-process (deadline mode), missing the deadline where `miss` says so, and
/// logs every cycle and late torque through `edit` (which may alter what is logged); returns
/// what was logged.
fn write_log(
    path: &Path,
    config: &Config,
    miss: impl Fn(u64) -> bool,
    mut edit: impl FnMut(&mut LoggedCycle),
) -> Vec<LoggedCycle> {
    struct Writer<'a, E> {
        writer: McapLogWriter,
        interval: LatencyHistograms,
        whole_run: LatencyHistograms,
        logged: Vec<LoggedCycle>,
        late: u64,
        edit: &'a mut E,
    }
    impl<E: FnMut(&mut LoggedCycle)> SimObserver for Writer<'_, E> {
        fn snapshot_due(&mut self, cycle: u64) -> bool {
            self.writer.snapshot_due(cycle)
        }
        fn snapshot(&mut self, cycle: u64, values: &[f64]) -> Result<(), ObserverError> {
            self.writer.write_snapshot(cycle, values)?;
            Ok(())
        }
        fn late_torque(&mut self, late: &LateTorque) -> Result<(), ObserverError> {
            self.writer.write_late_torque(late, self.late)?;
            self.late += 1;
            Ok(())
        }
        fn cycle(&mut self, record: &CycleRecord<'_>) -> Result<(), ObserverError> {
            let k = record.sample.cycle;
            let mut cycle = LoggedCycle::in_process(record);
            (self.edit)(&mut cycle);
            self.interval
                .record_cycle(cycle.sample.cycle, &cycle.stamps);
            self.writer.write_cycle(&cycle)?;
            if (k + 1).is_multiple_of(500) {
                self.writer
                    .write_latency_summary(self.writer.log_time_ns(k + 1), &self.interval)?;
                self.whole_run.add(&self.interval);
                self.interval.reset();
            }
            self.logged.push(cycle);
            Ok(())
        }
    }
    let mut observer = Writer {
        writer: McapLogWriter::create(path, &RunMetadata::new(config)).expect("create log"),
        interval: LatencyHistograms::new(),
        whole_run: LatencyHistograms::new(),
        logged: Vec::new(),
        late: 0,
        edit: &mut edit,
    };
    let mut timeline = SimulatedTimeline::new(Misses {
        miss,
        period_ns: config.period_ns(),
    });
    let outcome = sim::run_on(config, &mut timeline, &mut observer).expect("simulation runs");
    let Writer {
        mut writer,
        interval,
        mut whole_run,
        logged,
        ..
    } = observer;
    writer
        .write_latency_summary(writer.log_time_ns(outcome.cycles), &interval)
        .expect("last latency summary");
    whole_run.add(&interval);
    let timing = outcome.timing;
    let summary = RunSummary {
        cycles_planned: config.cycles(),
        cycles_completed: Some(outcome.cycles),
        cycles_logged: outcome.cycles,
        plant_end: Some(anpid::log::summaries::LoggedEnd::Completed),
        deadline_misses: timing.deadline_misses,
        late_discarded: timing.late_discarded,
        late_applied: timing.late_applied,
        skipped_ticks: timing.skipped_ticks,
        tracking: outcome.tracking,
        final_q: outcome.final_state.q.into(),
        final_dq: outcome.final_state.dq.into(),
        ..RunSummary::default()
    };
    let finished = writer.finish(&summary, &whole_run).expect("finish log");
    assert!(finished.messages >= 3 * outcome.cycles - 100);
    logged
}

#[test]
fn every_channel_round_trips_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    let config = short_config(&["loop.fallback=\"hold\""]);
    let lost = |k: u64| k % 97 == 50;
    let written = write_log(
        &path,
        &config,
        |k| k % 11 == 3,
        |cycle| {
            if lost(cycle.sample.cycle) {
                cycle.command = None;
            }
        },
    );

    let log = read_log(&path).expect("read back");
    assert_eq!(log.config_toml, config.to_toml());
    assert_eq!(log.config, config);
    let read = log.cycles();
    assert_eq!(read.len(), written.len());
    for (read, written) in read.iter().zip(&written) {
        // f64 equality accepts -0.0 == 0.0: check the bits of the applied torque too.
        assert_eq!(read, written, "cycle {}", written.sample.cycle);
        for (a, b) in read
            .actuation
            .applied()
            .iter()
            .zip(&written.actuation.applied())
        {
            assert_eq!(a.to_bits(), b.to_bits());
        }
    }
    assert_eq!(
        log.commands.len(),
        written.iter().filter(|c| c.command.is_some()).count()
    );
    assert!(log.commands.iter().all(|c| c.used == (c.cycle % 11 != 3)));
    assert_eq!(log.latency_summaries.len(), 5);
    assert!(log.scene_messages >= 100);
    for stage in anpid::platform::latency::Stage::ALL {
        for ext in ["hlog", "hgrm"] {
            let name = format!("latency/{}.{ext}", stage.name());
            assert!(log.attachment(&name).is_some(), "attachment {name}");
        }
    }
    for name in ["config", "build", "machine", "rt", "summary"] {
        assert!(log.metadata.contains_key(name), "metadata {name}");
    }
    let summary = log.summary().unwrap();
    assert_eq!(summary["cycles_logged"], config.cycles().to_string());

    let report = report_of(&path, CycleRange::ALL);
    assert!(report.latency_consistent, "{:#?}", report.latency);
    let commands = report
        .channels
        .iter()
        .find(|c| c.topic == topic::CONTROLLER_COMMAND)
        .unwrap();
    let expected_lost = (0..config.cycles()).filter(|&k| lost(k)).count() as u64;
    assert_eq!(commands.missing, expected_lost);
    assert_eq!(commands.first_gaps[0], (50, 50));
    assert_eq!(
        report.deadline_misses,
        (0..config.cycles()).filter(|k| k % 11 == 3).count() as u64
    );
    assert!(report.tracking.is_some());
    // Every verdict checks out against the stamps, and so do the summary's counters.
    assert!(report.verdicts.agrees(), "{:#?}", report.verdicts);
    assert_eq!(report.verdicts.checked, config.cycles());
    assert!(!report.complete(), "commands were dropped from the log");
}

#[test]
fn an_altered_verdict_is_caught_at_its_cycle() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("verdict.mcap");
    let config = short_config(&[]);
    write_log(
        &path,
        &config,
        |k| k == 900,
        |cycle| {
            // Cycle 321 was on time; the log claims it missed.
            if cycle.sample.cycle == 321 {
                cycle.verdict.verdict = anpid::timing::machine::Verdict::Missed;
            }
        },
    );
    let report = report_of(&path, CycleRange::ALL);
    assert_eq!(report.verdicts.disagreements, 1);
    let first = report.verdicts.first_disagreement.clone().unwrap();
    assert_eq!(first.cycle, 321);
    assert_eq!(first.field, "verdict");
    assert_eq!(
        (first.logged.as_str(), first.recomputed.as_str()),
        ("missed", "on_time")
    );
    // The summary's miss count (the machine's) is one less than the log's records claim.
    assert!(!report.consistent());
}

/// The command age a state carries is recomputed from the switches of the cycle before: one
/// nanosecond off is a disagreement at its cycle, and only there.
#[test]
fn an_altered_command_age_is_caught_at_its_cycle() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("age.mcap");
    let config = short_config(&[]);
    let logged = write_log(
        &path,
        &config,
        |k| k % 11 == 3,
        |cycle| {
            if cycle.sample.cycle == 321 {
                cycle.sample.command_age_ns += 1;
            }
        },
    );
    // The log's ages are not all zero: each miss leaves the torque in force a period older.
    let aged = logged
        .iter()
        .filter(|c| c.sample.command_age_ns > 0)
        .count();
    assert!(aged > 100, "{aged} states with a command age");
    let report = report_of(&path, CycleRange::ALL);
    assert_eq!(report.verdicts.disagreements, 1, "{:#?}", report.verdicts);
    let first = report.verdicts.first_disagreement.clone().unwrap();
    assert_eq!((first.cycle, first.field.as_str()), (321, "command_age_ns"));
    let age = logged[321].sample.command_age_ns;
    assert_eq!(
        (first.logged, first.recomputed),
        (age.to_string(), (age - 1).to_string())
    );
}

#[test]
fn a_torque_altered_by_one_ulp_is_caught_at_its_cycle() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("altered.mcap");
    let config = short_config(&[]);
    write_log(
        &path,
        &config,
        |_| false,
        |cycle| {
            if cycle.sample.cycle == 1234
                && let Some(command) = cycle.command.as_mut()
            {
                command.output.tau.y = f64::from_bits(command.output.tau.y.to_bits() + 1);
            }
        },
    );
    let report = replay_commands(&mut open(&path), CycleRange::ALL).unwrap();
    assert_eq!(report.compared, config.cycles());
    assert_eq!(report.mismatched_cycles, 1);
    let mismatch = report.first_mismatch.unwrap();
    assert_eq!(
        (mismatch.cycle, mismatch.field.to_string().as_str()),
        (1234, "tau[1]")
    );
    assert_eq!(mismatch.logged.to_bits(), mismatch.recomputed.to_bits() + 1);
}

#[test]
fn a_deadline_run_with_misses_replays_and_resimulates_bit_exact() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("deadline.mcap");
    for fallback in ["hold", "zero"] {
        let config = short_config(&[&format!("loop.fallback=\"{fallback}\"")]);
        write_log(&path, &config, |k| k % 7 == 6, |_| {});
        let log = read_log(&path).unwrap();
        assert!(log.states.iter().any(|s| s.actuation.source.is_fallback()));
        let replay = replay_commands(&mut open(&path), CycleRange::ALL).unwrap();
        assert!(
            replay.is_exact() && replay.compared == config.cycles(),
            "{fallback}: {replay:?}"
        );
        let resim = resimulate(&mut open(&path), CycleRange::ALL).unwrap();
        assert!(
            resim.is_exact() && resim.compared == config.cycles(),
            "{fallback}: {resim:?}"
        );
    }
}

#[test]
fn an_altered_plant_state_is_caught_by_the_resimulation() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("state.mcap");
    let config = short_config(&[]);
    write_log(
        &path,
        &config,
        |_| false,
        |cycle| {
            if cycle.sample.cycle == 700 {
                cycle.sample.dq[0] = f64::from_bits(cycle.sample.dq[0].to_bits() ^ 1);
            }
        },
    );
    let resim = resimulate(&mut open(&path), CycleRange::ALL).unwrap();
    let mismatch = resim.first_mismatch.unwrap();
    assert_eq!(
        (mismatch.cycle, mismatch.field.to_string().as_str()),
        (700, "dq[0]")
    );
}

#[test]
fn a_log_of_another_physics_version_is_refused_by_the_resimulation() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("physics.mcap");
    let config = short_config(&[]);
    write_log(&path, &config, |_| false, |_| {});
    let mut log = open(&path);
    let current = anpid::model::arm::PHYSICS_VERSION;
    assert_eq!(
        log.metadata["build"]["physics_version"],
        current.to_string(),
        "every log records the physics version"
    );
    for older in ["2", "1"] {
        log.metadata
            .get_mut("build")
            .unwrap()
            .insert("physics_version".to_owned(), older.to_owned());
        let error = resimulate(&mut log, CycleRange::ALL).unwrap_err();
        let message = error.to_string();
        assert!(
            message.contains(&format!("physics version {older}"))
                && message.contains(&format!("version {current}"))
                && message.contains("cannot be bit-exact"),
            "{message}"
        );
        // Command replay does not depend on the plant's arithmetic.
        assert!(
            replay_commands(&mut open(&path), CycleRange::ALL)
                .unwrap()
                .is_exact()
        );
    }
    // A log from before the version was recorded counts as version 1.
    log.metadata
        .get_mut("build")
        .unwrap()
        .remove("physics_version");
    assert!(
        resimulate(&mut log, CycleRange::ALL)
            .unwrap_err()
            .to_string()
            .contains("physics version 1")
    );
}

#[test]
fn every_figure_is_written_for_a_log_with_stamps() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("stamped.mcap");
    let config = short_config(&[]);
    write_log(&path, &config, |_| false, |_| {});
    let mut log = open(&path);
    let mut collector = anpid::tools::plot::PlotCollector::new(&config, 0, u64::MAX);
    let report = analyse(&mut log, CycleRange::ALL, &mut |group| {
        collector.feed(group);
        Ok(())
    })
    .unwrap();
    let plots = dir.path().join("plots");
    let written = collector.write(&report, &[], &plots).unwrap();
    let names: Vec<String> = written
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    for expected in [
        "tracking.png",
        "errors.png",
        "torques.png",
        "k0.png",
        "u_nn.png",
        "timing.png",
        "latency_histogram.png",
        "latency_percentiles.png",
    ] {
        assert!(
            names.iter().any(|n| n == expected),
            "{expected} in {names:?}"
        );
        let bytes = std::fs::read(plots.join(expected)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{expected}");
    }
    // Keep a copy for eyeballing when asked to.
    if let Ok(keep) = std::env::var("ANPID_KEEP_PLOTS") {
        for name in &names {
            std::fs::copy(plots.join(name), Path::new(&keep).join(name)).unwrap();
        }
    }
}

/// Every group of records of the stream, as the old reader's vectors hold them.
fn streamed(path: &Path, range: CycleRange) -> Vec<CycleRecords> {
    open(path)
        .records(range)
        .collect::<Result<Vec<_>, _>>()
        .expect("the stream reads")
}

#[test]
fn the_streaming_reader_yields_the_records_the_whole_log_reader_does() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("stream.mcap");
    let config = short_config(&["loop.fallback=\"hold\""]);
    write_log(
        &path,
        &config,
        |k| k % 13 == 4,
        |cycle| {
            if cycle.sample.cycle % 101 == 7 {
                cycle.command = None;
            }
        },
    );
    let log = read_log(&path).unwrap();
    let groups = streamed(&path, CycleRange::ALL);
    let states: Vec<_> = groups.iter().filter_map(|g| g.state).collect();
    let commands: Vec<_> = groups.iter().filter_map(|g| g.command).collect();
    let timing: Vec<_> = groups.iter().filter_map(|g| g.timing).collect();
    let late: Vec<_> = groups
        .iter()
        .flat_map(|g| g.late_torques.iter().copied())
        .collect();
    let summaries: Vec<_> = groups
        .iter()
        .flat_map(|g| g.latency_summaries.iter().cloned())
        .collect();
    let snapshots: Vec<_> = groups.iter().filter_map(|g| g.snapshot.clone()).collect();
    assert_eq!(states, log.states);
    assert_eq!(commands, log.commands);
    assert_eq!(timing, log.timing);
    assert_eq!(late, log.late_torques);
    assert_eq!(summaries, log.latency_summaries);
    assert_eq!(snapshots, log.snapshots);
    assert_eq!(groups.iter().map(|g| g.messages).sum::<u64>(), log.messages);
    let stream = open(&path);
    assert_eq!(stream.config, log.config);
    assert_eq!(stream.metadata, log.metadata);
    assert_eq!(stream.messages(), log.messages);
}

#[test]
fn a_controller_snapshot_is_logged_every_interval() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("snapshots.mcap");
    let config = short_config(&["log.snapshot_interval_s=0.25"]);
    write_log(&path, &config, |_| false, |_| {});
    let log = read_log(&path).unwrap();
    let cycles: Vec<u64> = log.snapshots.iter().map(|s| s.cycle).collect();
    // 2 s at 1 kHz, every 250 cycles from cycle 0.
    assert_eq!(
        cycles,
        (0..config.cycles()).step_by(250).collect::<Vec<_>>()
    );
    for snapshot in &log.snapshots {
        assert_eq!(snapshot.controller, "anpid");
        assert_eq!(
            snapshot.state.len(),
            anpid::model::control::ControllerState::SNAPSHOT_VALUES
        );
    }
    // The first is the initial (zero) state; a later one has learnt.
    assert!(log.snapshots[0].state.iter().all(|v| *v == 0.0));
    assert!(log.snapshots[4].state.iter().any(|v| *v != 0.0));
}

#[test]
fn a_sliced_replay_and_resimulation_are_bit_exact_from_the_snapshot_on() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("slice.mcap");
    let config = short_config(&[
        "log.snapshot_interval_s=0.3",
        "loop.fallback=\"hold\"",
        "log.flush_interval_ms=50",
    ]);
    write_log(&path, &config, |k| k % 9 == 5, |_| {});
    let slice = CycleRange {
        first: 1000,
        last: 1500,
    };
    let replay = replay_commands(&mut open(&path), slice).unwrap();
    assert!(replay.is_exact(), "{replay:?}");
    assert_eq!(replay.compared, 501);
    assert_eq!(replay.started_at, 900, "the snapshot at or before 1000");
    let resim = resimulate(&mut open(&path), slice).unwrap();
    assert!(resim.is_exact(), "{resim:?}");
    assert_eq!(resim.compared, 501);
    assert_eq!(resim.started_at, 900);
    assert_eq!(resim.stopped_at, None);

    // An altered command inside the slice is caught at the same cycle as by a full replay.
    let altered = dir.path().join("altered.mcap");
    write_log(
        &altered,
        &config,
        |k| k % 9 == 5,
        |cycle| {
            if cycle.sample.cycle == 1234
                && let Some(command) = cycle.command.as_mut()
            {
                command.output.e.x = f64::from_bits(command.output.e.x.to_bits() ^ 1);
            }
        },
    );
    let full = replay_commands(&mut open(&altered), CycleRange::ALL).unwrap();
    let sliced = replay_commands(&mut open(&altered), slice).unwrap();
    assert_eq!(full.first_mismatch, sliced.first_mismatch);
    assert_eq!(sliced.first_mismatch.unwrap().cycle, 1234);
}

#[test]
fn a_sliced_report_counts_the_slice_only() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("report.mcap");
    let config = short_config(&["log.flush_interval_ms=50"]);
    write_log(
        &path,
        &config,
        |k| k % 10 == 3,
        |cycle| {
            if cycle.sample.cycle == 1111 {
                cycle.command = None;
            }
        },
    );
    let slice = CycleRange {
        first: 1000,
        last: 1199,
    };
    let report = report_of(&path, slice);
    assert_eq!(report.slice, Some((1000, 1199)));
    assert_eq!(report.expected_cycles, 200);
    assert_eq!(report.deadline_misses, 20);
    assert_eq!(report.verdicts.checked, 200);
    assert!(report.verdicts.agrees(), "{:#?}", report.verdicts);
    assert!(report.verdicts.resynchronised_at.is_empty());
    let commands = &report.channels[1];
    assert_eq!(commands.topic, topic::CONTROLLER_COMMAND);
    assert_eq!((commands.present, commands.missing), (199, 1));
    assert_eq!(commands.first_gaps, vec![(1111, 1111)]);
    assert_eq!(report.channels[0].present, 200);
    assert_eq!(report.channels[0].missing, 0);
    // Fewer messages read than the whole log holds.
    assert!(report.messages < open(&path).messages() / 5);
}

//! The logger process: drains the state, command, cycle, late-torque and snapshot channels off the
//! real-time path, checks continuity per channel (every lost record is counted, never silent),
//! joins each cycle with its command, builds the latency histograms from the stamps, and hands
//! every joined cycle, in cycle order, and every late torque to a [`CycleSink`] (the MCAP
//! writer).
//!
//! A sink that fails (a full disk) does not end the run: the logger records the cycle at which
//! logging failed, stops writing, and goes on draining and counting, so the plant keeps its
//! timing and the run report still has every figure.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use crate::analysis::log_report::CommandLoss;
use crate::analysis::verify::VerdictTotals;
use crate::config::Config;
use crate::ipc::{self, IpcSetupError, RunNames, Services};
use crate::log::summaries::ProcessInfo;
use crate::log::summaries::{LoggerSummary, LostRecords};
use crate::log::{LogWriteError, LoggedCommandOutput, LoggedCycle};
use crate::platform::clock::TerminationSignal;
use crate::platform::latency::LatencyHistograms;
use crate::platform::rt::{self, RtSetupError};
use crate::sim::tracking_window;
use crate::timing::clock::StopToken;
use crate::wire::CycleStamps;
use crate::wire::{CommandMsg, CycleMsg, LateTorqueMsg, SnapshotMsg, StateMsg, kind};

/// The log of one IPC run: every joined cycle, every late torque, a latency summary every
/// `log.summary_interval_s` of run time, and the whole-run histograms at the end.
pub struct McapSink {
    writer: crate::log::McapLogWriter,
    interval: LatencyHistograms,
    summary_every: u64,
    next_summary_cycle: u64,
    /// One past the last cycle written, or whose wait a written late torque came from: where
    /// the last summary's interval ends (not the count of cycles written, which a gap makes
    /// smaller). A summary covers the late torques of the waits before its log time.
    end_cycle: u64,
    live: Option<crate::tools::live::LiveFeed>,
}

/// Why the log could not be finished.
#[derive(Debug, thiserror::Error)]
pub enum LogCloseError {
    #[error("cannot write the last latency summary")]
    Write(#[from] LogWriteError),
    #[error("cannot finish the log")]
    Finish(#[from] crate::log::LogFinishError),
}

impl McapSink {
    pub fn create(
        path: &std::path::Path,
        config: &Config,
    ) -> Result<Self, crate::log::LogCreateError> {
        let mut run = crate::log::RunMetadata::new(config);
        run.load = crate::platform::load::run_metadata(path.parent());
        let writer = crate::log::McapLogWriter::create(path, &run)?;
        let summary_every =
            ((config.log.summary_interval_s / config.run.ts_s).round() as u64).max(1);
        Ok(Self {
            writer,
            interval: LatencyHistograms::new(),
            summary_every,
            next_summary_cycle: summary_every,
            end_cycle: 0,
            live: None,
        })
    }

    /// Also feeds the live view (`log.live`) with what this sink writes.
    pub fn with_live(mut self, live: Option<crate::tools::live::LiveFeed>) -> Self {
        self.live = live;
        self
    }

    /// Closes the file: summary record, latency attachments, index, footer.
    pub fn finish(self, run: &LoggerRun) -> Result<crate::log::FinishedLog, LogCloseError> {
        let mut writer = self.writer;
        let live = self.live;
        let s = &run.summary;
        if !self
            .interval
            .histogram(crate::platform::latency::Stage::WakeLate)
            .is_empty()
        {
            let log_time = writer.log_time_ns(self.end_cycle);
            writer.write_latency_summary(log_time, &self.interval)?;
        }
        let mut summary = crate::log::RunSummary {
            cycles_planned: s.cycles_planned,
            cycles_completed: s.cycles_completed,
            cycles_logged: s.cycles_logged,
            plant_end: s.cycles_completed.map(|completed| {
                crate::log::summaries::LoggedEnd::of_plant(s.plant_end, completed, s.cycles_planned)
            }),
            deadline_misses: s.deadline_misses,
            late_discarded: s.late_torques,
            late_applied: s.late_applied,
            skipped_ticks: s.skipped_ticks,
            lost_commands: s.cycles_without_command,
            tracking: s.tracking,
            final_q: s.final_q.unwrap_or([f64::NAN; 2]),
            final_dq: s.final_dq.unwrap_or([f64::NAN; 2]),
            extra: BTreeMap::from([
                ("lost_records".to_owned(), s.lost_records.total.to_string()),
                ("run_ended".to_owned(), s.run_ended.to_string()),
                (
                    crate::log::metadata::PLANT_WENT_SILENT.to_owned(),
                    s.plant_went_silent.to_string(),
                ),
            ]),
        };
        if let Some(live) = live {
            summary.extra.extend(live.finish().to_metadata());
        }
        Ok(writer.finish(&summary, &run.histograms)?)
    }
}

impl CycleSink for McapSink {
    fn write(
        &mut self,
        cycle: &CycleMsg,
        command: Option<&CommandMsg>,
        lates: &[LateTorqueMsg],
    ) -> Result<(), LogWriteError> {
        self.interval.record_cycle(cycle.cycle, &cycle.stamps);
        let logged = LoggedCycle {
            sample: cycle.sample(),
            actuation: cycle.actuation(),
            command: command.map(|c| LoggedCommandOutput {
                output: c.output(),
                flags: c.flags,
            }),
            stamps: cycle.stamps,
            verdict: cycle.verdict(),
        };
        self.writer.write_cycle(&logged)?;
        // Before the interval can close: a late torque's round trip counts in the interval of
        // the cycle whose wait took it, as the log check recounts it.
        for late in lates {
            let late_torque = late.late_torque();
            self.interval.record_late_arrival(&late_torque);
            self.writer.write_late_torque(&late_torque, late.index)?;
        }
        self.end_cycle = self.end_cycle.max(cycle.cycle + 1);
        if let Some(live) = &mut self.live {
            live.offer_cycle(&logged);
        }
        if cycle.cycle + 1 >= self.next_summary_cycle {
            let log_time = self.writer.log_time_ns(cycle.cycle + 1);
            self.writer
                .write_latency_summary(log_time, &self.interval)?;
            if let Some(live) = &mut self.live {
                live.offer_latency(log_time, &self.interval);
            }
            self.interval.reset();
            // The next interval boundary after this cycle (a gap may have passed several).
            self.next_summary_cycle =
                (cycle.cycle + 1) / self.summary_every * self.summary_every + self.summary_every;
        }
        Ok(())
    }

    fn late_torque(&mut self, late: &LateTorqueMsg) -> Result<(), LogWriteError> {
        let late_torque = late.late_torque();
        self.interval.record_late_arrival(&late_torque);
        self.end_cycle = self.end_cycle.max(late.received_in_cycle + 1);
        self.writer.write_late_torque(&late_torque, late.index)
    }

    fn snapshot(&mut self, snapshot: &SnapshotMsg) -> Result<(), LogWriteError> {
        self.writer.write_snapshot_of(
            snapshot.cycle,
            snapshot.controller_name(),
            snapshot.values(),
        )
    }
}

/// Receives every cycle, joined with its command (None if the command never reached the
/// logger), in cycle order, each with the late torques of its wait.
pub trait CycleSink {
    /// One cycle, then the late torques the plant took during its wait (in their order).
    fn write(
        &mut self,
        cycle: &CycleMsg,
        command: Option<&CommandMsg>,
        lates: &[LateTorqueMsg],
    ) -> Result<(), LogWriteError>;
    /// A late torque whose cycle was not written (its record was lost).
    fn late_torque(&mut self, late: &LateTorqueMsg) -> Result<(), LogWriteError>;
    /// A controller snapshot, as it comes (`/controller/snapshot`; the log groups it with its
    /// cycle by log time).
    fn snapshot(&mut self, _snapshot: &SnapshotMsg) -> Result<(), LogWriteError> {
        Ok(())
    }
}

/// A sink that keeps nothing (counting and histograms only).
pub struct NoSink;

impl CycleSink for NoSink {
    fn write(
        &mut self,
        _: &CycleMsg,
        _: Option<&CommandMsg>,
        _: &[LateTorqueMsg],
    ) -> Result<(), LogWriteError> {
        Ok(())
    }

    fn late_torque(&mut self, _: &LateTorqueMsg) -> Result<(), LogWriteError> {
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LoggerError {
    #[error("real-time setup")]
    Rt(#[from] RtSetupError),
    #[error(transparent)]
    Ipc(#[from] IpcSetupError),
    #[error(
        "no record from the plant for {waited_ms} ms after {} (the plant is gone)",
        match last_cycle { Some(k) => format!("cycle {k}"), None => "the start".to_owned() }
    )]
    PlantSilent {
        last_cycle: Option<u64>,
        waited_ms: u64,
    },
    #[error("iceoryx2 receive on {channel} failed")]
    Receive {
        channel: &'static str,
        #[source]
        source: iceoryx2::port::ReceiveError,
    },
    #[error("writing the log failed at cycle {cycle}")]
    Sink {
        cycle: u64,
        #[source]
        source: LogWriteError,
    },
}

pub struct LoggerRun {
    pub summary: LoggerSummary,
    pub histograms: LatencyHistograms,
    pub error: Option<LoggerError>,
}

/// How far (in cycles) the cycle channel may run ahead of the command channel before a cycle
/// is written without its command, beyond the subscriber depth. A cycle record waits for its
/// command until the command channel has delivered a later command (then the command is lost:
/// channels are in order) or the run ends. Only when the command channel stalls (a dead
/// controller) does this bound apply: `logger_buffer + JOIN_LAG` cycles, more than a command
/// buffer can hold, so a command still in flight is never passed over. A bound in cycles
/// received rather than time: a logger descheduled for tens of ms in the middle of draining the
/// cycle channel takes hundreds of cycle records whose commands are still in their buffer
/// (measured: 3812 commands received and never written at 10 kHz under a build, with the old
/// fixed lag of 256 cycles).
const JOIN_LAG: u64 = 256;

/// Continuity of one channel: records are numbered from 0 (by cycle, or by index).
#[derive(Debug, Default, Clone, Copy)]
struct Continuity {
    next: u64,
    lost: u64,
}

impl Continuity {
    fn observe(&mut self, number: u64) {
        if number > self.next {
            self.lost += number - self.next;
        }
        self.next = self.next.max(number + 1);
    }

    fn close(&mut self, expected_total: u64) {
        if expected_total > self.next {
            self.lost += expected_total - self.next;
            self.next = expected_total;
        }
    }
}

struct Joiner<'a, S: CycleSink> {
    sink: &'a mut S,
    histograms: LatencyHistograms,
    window: crate::model::metrics::TrackingWindow,
    pending_cycles: BTreeMap<u64, CycleMsg>,
    pending_commands: BTreeMap<u64, CommandMsg>,
    next_emit: u64,
    newest_cycle: u64,
    /// One past the newest command received (0: none yet).
    commands_through: u64,
    /// See [`JOIN_LAG`].
    lag_limit: u64,
    cycles_logged: u64,
    commands_logged: u64,
    without_command: u64,
    /// Which of the cycles without a command lost it ([`CommandLoss`]).
    command_loss: CommandLoss,
    /// Cycles not yet written whose command a late-torque record showed was sent.
    sent_late_ahead: std::collections::BTreeSet<u64>,
    /// Late torques not yet written, by the cycle in whose wait the plant took them: a cycle
    /// is written with its own ([`crate::timing::machine::CycleVerdict::late_records`] says how
    /// many).
    pending_late: BTreeMap<u64, Vec<LateTorqueMsg>>,
    /// One past the newest cycle whose wait a late torque came from (the channel is in order:
    /// the late torques of every earlier wait have come, or are lost).
    late_through: u64,
    verdicts: VerdictTotals,
    snapshots_logged: u64,
    /// Records received after the first write failure, which the log does not hold.
    records_not_written: u64,
    /// The first write failure: the cycle and why. Nothing is written after it.
    write_failed: Option<(u64, LogWriteError)>,
}

impl<'a, S: CycleSink> Joiner<'a, S> {
    fn new(sink: &'a mut S, config: &Config) -> Self {
        Self {
            sink,
            histograms: LatencyHistograms::new(),
            window: tracking_window(config),
            pending_cycles: BTreeMap::new(),
            pending_commands: BTreeMap::new(),
            next_emit: 0,
            newest_cycle: 0,
            commands_through: 0,
            lag_limit: u64::try_from(config.loop_.logger_buffer)
                .unwrap_or(u64::MAX)
                .saturating_add(JOIN_LAG),
            cycles_logged: 0,
            commands_logged: 0,
            without_command: 0,
            command_loss: CommandLoss::default(),
            sent_late_ahead: std::collections::BTreeSet::new(),
            pending_late: BTreeMap::new(),
            late_through: 0,
            verdicts: VerdictTotals::default(),
            snapshots_logged: 0,
            records_not_written: 0,
            write_failed: None,
        }
    }
}

impl<S: CycleSink> Joiner<'_, S> {
    fn emit_ready(&mut self, finished: bool) {
        loop {
            let Some(cycle) = self.pending_cycles.get(&self.next_emit).copied() else {
                // A lost cycle record: skip it once later cycles have moved on.
                let skip = self
                    .pending_cycles
                    .keys()
                    .next()
                    .copied()
                    .filter(|_| finished || self.newest_cycle >= self.next_emit + JOIN_LAG);
                match skip {
                    Some(first) if first > self.next_emit => {
                        // Nothing of these cycles reached the logger.
                        self.command_loss.lose(self.next_emit, first - 1);
                        self.write_orphan_lates(first);
                        self.next_emit = first;
                        continue;
                    }
                    _ => break,
                }
            };
            let command = self.pending_commands.get(&cycle.cycle).copied();
            let command_passed = self.commands_through > cycle.cycle;
            let stalled = self.newest_cycle >= cycle.cycle.saturating_add(self.lag_limit);
            if command.is_none() && !finished && !command_passed && !stalled {
                break;
            }
            let lates_taken = self.pending_late.get(&cycle.cycle).map_or(0, Vec::len);
            let lates_complete = lates_taken >= cycle.verdict().late_records() as usize
                || self.late_through > cycle.cycle;
            if !lates_complete && !finished && !stalled {
                break;
            }
            self.pending_cycles.remove(&cycle.cycle);
            self.pending_commands.remove(&cycle.cycle);
            let lates = self.pending_late.remove(&cycle.cycle).unwrap_or_default();
            self.record(&cycle, command.as_ref(), &lates);
            self.next_emit = cycle.cycle + 1;
        }
        if finished {
            self.write_orphan_lates(u64::MAX);
        }
    }

    /// Writes the late torques taken in the waits of cycles before `before` that will not be
    /// written (their records were lost).
    fn write_orphan_lates(&mut self, before: u64) {
        let kept = self.pending_late.split_off(&before);
        let orphans = std::mem::replace(&mut self.pending_late, kept);
        for late in orphans.into_values().flatten() {
            self.write_late(&late);
        }
    }

    fn write_late(&mut self, late: &LateTorqueMsg) {
        self.histograms.record_late_arrival(&late.late_torque());
        if self.write_failed.is_none()
            && let Err(error) = self.sink.late_torque(late)
        {
            self.write_failed = Some((late.received_in_cycle, error));
        }
        self.records_not_written += u64::from(self.write_failed.is_some());
    }

    /// Takes a command from the command channel (in order).
    fn command(&mut self, command: CommandMsg) {
        self.commands_through = self.commands_through.max(command.cycle + 1);
        // A command for a cycle already written (only after a stall beyond the lag limit) has
        // no record left to join: it is counted with the cycles written without a command.
        if command.cycle >= self.next_emit {
            self.pending_commands.insert(command.cycle, command);
        }
    }

    fn record(&mut self, cycle: &CycleMsg, command: Option<&CommandMsg>, lates: &[LateTorqueMsg]) {
        let mut stamps: CycleStamps = cycle.stamps;
        if let Some(command) = command {
            // A late command's stamps reach only the logger; the plant never saw them.
            if stamps.state_received_ns == 0 {
                stamps.state_received_ns = command.state_received_ns;
                stamps.torque_published_ns = command.published_ns;
            }
            self.window.record(cycle.cycle, command.output().e.into());
            self.commands_logged += 1;
            self.sent_late_ahead.remove(&cycle.cycle);
        } else {
            self.without_command += 1;
            let taken = self.sent_late_ahead.remove(&cycle.cycle)
                || cycle.verdict().torque_received_ns.is_some();
            self.command_loss.without_command(cycle.cycle, Some(taken));
        }
        self.histograms.record_cycle(cycle.cycle, &stamps);
        for late in lates {
            self.histograms.record_late_arrival(&late.late_torque());
        }
        let verdict = cycle.verdict();
        self.verdicts.count(&verdict);
        self.cycles_logged += 1;
        let mut joined = *cycle;
        joined.stamps = stamps;
        if self.write_failed.is_none()
            && let Err(error) = self.sink.write(&joined, command, lates)
        {
            self.write_failed = Some((cycle.cycle, error));
        }
        if self.write_failed.is_some() {
            // The state and timing records, the command and the late torques.
            self.records_not_written += 2 + u64::from(command.is_some()) + lates.len() as u64;
        }
    }

    fn late_torque(&mut self, late: &LateTorqueMsg) {
        if late.cycle < self.next_emit {
            self.command_loss.sent_late(late.cycle);
        } else {
            self.sent_late_ahead.insert(late.cycle);
        }
        self.late_through = self.late_through.max(late.received_in_cycle + 1);
        if late.received_in_cycle < self.next_emit {
            // Its cycle was written without it (passed over as stalled).
            self.write_late(late);
        } else {
            self.pending_late
                .entry(late.received_in_cycle)
                .or_default()
                .push(*late);
        }
    }

    fn snapshot(&mut self, snapshot: &SnapshotMsg) {
        if self.write_failed.is_some() {
            self.records_not_written += 1;
            return;
        }
        match self.sink.snapshot(snapshot) {
            Ok(()) => self.snapshots_logged += 1,
            Err(error) => self.write_failed = Some((snapshot.cycle, error)),
        }
    }
}

/// Runs the logger until the plant's end marker (or a signal), then drains and closes.
pub fn run<S: CycleSink>(config: &Config, names: &RunNames, sink: &mut S) -> LoggerRun {
    let (info, rt_error) = match rt::apply_rt_settings(&config.rt.logger) {
        Ok(report) => (ProcessInfo::new(&report), None),
        Err(error) => (ProcessInfo::without_rt(), Some(LoggerError::from(error))),
    };
    let mut joiner = Joiner::new(sink, config);
    let mut continuity = [Continuity::default(); 5];
    let mut end = EndMarker::default();
    let result = match rt_error {
        Some(error) => Err(error),
        None => drain_loop(
            config,
            names,
            &mut joiner,
            &mut continuity,
            &mut end,
            &TerminationSignal,
        ),
    }
    // A signal while waiting for the plant asked the logger to stop: not a failure. No cycle
    // ran: the plant starts only once the logger's subscribers exist, so the (empty) log holds
    // all it produced, as when the plant goes silent.
    .or_else(|error| match error {
        LoggerError::Ipc(ipc) if ipc.is_interruption() => {
            end.plant_went_silent = true;
            Ok(())
        }
        error => Err(error),
    });
    joiner.emit_ready(true);
    let write_failed = joiner.write_failed.take();
    let log_write_failed_at = write_failed.as_ref().map(|(cycle, _)| *cycle);
    let error = result
        .err()
        .or(write_failed.map(|(cycle, source)| LoggerError::Sink { cycle, source }));
    // Records the logger never received after the last cycle it wrote (the plant completed
    // them): their commands too.
    if let Some(completed) = end.completed
        && completed > joiner.next_emit
    {
        joiner.command_loss.lose(joiner.next_emit, completed - 1);
        joiner.next_emit = completed;
    }
    // A gap in the command channel is not a loss by itself: the controller may never have
    // sent those commands ([`CommandLoss`] decides from the plant's records).
    let lost = LostRecords {
        state: continuity[0].lost,
        command: joiner.command_loss.lost,
        cycle: continuity[2].lost,
        late_torque: continuity[3].lost,
        snapshot: continuity[4].lost,
        total: continuity[0].lost
            + joiner.command_loss.lost
            + continuity[2].lost
            + continuity[3].lost
            + continuity[4].lost,
    };
    let latency_us = joiner
        .histograms
        .summaries()
        .into_iter()
        .map(|(name, summary)| (name.to_owned(), summary))
        .collect();
    LoggerRun {
        summary: LoggerSummary {
            process: info,
            cycles_planned: config.cycles(),
            cycles_completed: end.completed,
            cycles_logged: joiner.cycles_logged,
            commands_logged: joiner.commands_logged,
            snapshots_logged: joiner.snapshots_logged,
            cycles_without_command: joiner.without_command,
            commands_never_sent: joiner.command_loss.never_sent(),
            lost_records: lost,
            deadline_misses: joiner.verdicts.deadline_misses,
            late_torques: joiner.verdicts.late_discarded,
            late_applied: joiner.verdicts.late_applied,
            skipped_ticks: joiner.verdicts.skipped_ticks,
            latency_us,
            tracking: joiner.window.result(),
            run_ended: end.ended,
            plant_went_silent: end.plant_went_silent && !end.ended,
            plant_end: end.reason,
            // A signal after the plant's end marker cut nothing short.
            interrupted: TerminationSignal.stop_requested() && !end.ended,
            signal: crate::platform::signals::termination_signal().filter(|_| !end.ended),
            log_write_failed_at,
            records_not_written: joiner.records_not_written,
            final_q: end.final_state.map(|(q, _)| q),
            final_dq: end.final_state.map(|(_, dq)| dq),
            error: error.as_ref().map(|e| crate::process::error_chain(e)),
        },
        histograms: joiner.histograms,
        error,
    }
}

/// What the plant's end marker said.
#[derive(Debug, Default, Clone, Copy)]
struct EndMarker {
    ended: bool,
    /// The logger stopped because the plant had gone silent (dead, or never started), not
    /// while it was still sending: what came after the last record was never produced.
    plant_went_silent: bool,
    reason: Option<crate::log::summaries::PlantEnd>,
    completed: Option<u64>,
    final_state: Option<([f64; 2], [f64; 2])>,
}

/// The controller publishes the snapshot of a due cycle k right after command k: at the end of
/// a run the logger may have every cycle joined while that snapshot is still on its way (the
/// controller preempted between the two). Once the controller has published any snapshot, the
/// one of the newest due cycle with a command is waited for too (within the end's grace).
struct SnapshotsOwed {
    schedule: crate::config::SnapshotSchedule,
    seen: bool,
    owed: Option<u64>,
    newest: Option<u64>,
}

impl SnapshotsOwed {
    fn new(config: &Config) -> Self {
        Self {
            schedule: config.snapshot_schedule(),
            seen: false,
            owed: None,
            newest: None,
        }
    }

    fn command(&mut self, cycle: u64) {
        if self.schedule.due(cycle) {
            self.owed = self.owed.max(Some(cycle));
        }
    }

    fn snapshot(&mut self, cycle: u64) {
        self.seen = true;
        self.newest = self.newest.max(Some(cycle));
    }

    /// Nothing owed: a controller that publishes no snapshots, or the newest owed one came.
    fn settled(&self) -> bool {
        !self.seen || self.newest >= self.owed
    }
}

fn receive_error(channel: &'static str) -> impl Fn(iceoryx2::port::ReceiveError) -> LoggerError {
    move |source| LoggerError::Receive { channel, source }
}

/// After a termination signal, the logger stops once the plant has sent nothing for this long
/// (it is gone, or not running the loop)...
const TERMINATION_SILENCE: Duration = Duration::from_millis(200);
/// ...or this long after the signal, whichever comes first, if the plant's end marker has not
/// come by then.
const TERMINATION_DRAIN_LIMIT: Duration = Duration::from_secs(1);

fn drain_loop<S: CycleSink>(
    config: &Config,
    names: &RunNames,
    joiner: &mut Joiner<'_, S>,
    continuity: &mut [Continuity; 5],
    end: &mut EndMarker,
    stop: &impl StopToken,
) -> Result<(), LoggerError> {
    let node = ipc::create_node(names, "logger")?;
    let services = Services::open(
        &node,
        names,
        Duration::from_millis(config.loop_.connect_timeout_ms),
    )?;
    let depth = config.loop_.logger_buffer;
    // First: the plant starts once the logger's state, command, cycle and late subscribers
    // exist, so the snapshot subscriber, made before them, never misses cycle 0's snapshot.
    let snapshots =
        ipc::subscriber::<ipc::Ipc, SnapshotMsg>(&services.snapshot, ipc::SNAPSHOT_BUFFER)?;
    let states = ipc::subscriber::<ipc::Ipc, StateMsg>(&services.state, depth)?;
    let commands = ipc::subscriber::<ipc::Ipc, CommandMsg>(&services.command, depth)?;
    let cycles = ipc::subscriber::<ipc::Ipc, CycleMsg>(&services.cycle, depth)?;
    let late_torques = ipc::subscriber::<ipc::Ipc, LateTorqueMsg>(&services.late, depth)?;
    let silence_limit = Duration::from_millis(
        config
            .loop_
            .connect_timeout_ms
            .max(config.loop_.watchdog_ms * 2),
    );
    let mut last_record = Instant::now();
    let mut last_cycle = None;
    let mut owed = SnapshotsOwed::new(config);
    let mut end_seen_at: Option<Instant> = None;
    let mut final_pass_done = false;
    let mut terminated_at: Option<Instant> = None;
    loop {
        let mut received_any = false;
        while let Some(sample) = states.receive().map_err(receive_error("state"))? {
            received_any = true;
            if sample.kind == kind::SAMPLE {
                continuity[0].observe(sample.cycle);
            }
        }
        while let Some(sample) = commands.receive().map_err(receive_error("command"))? {
            received_any = true;
            let command = *sample;
            if command.kind == kind::SAMPLE {
                continuity[1].observe(command.cycle);
                owed.command(command.cycle);
                joiner.command(command);
            }
        }
        while let Some(sample) = late_torques
            .receive()
            .map_err(receive_error("late torque"))?
        {
            received_any = true;
            continuity[3].observe(sample.index);
            joiner.late_torque(&sample);
        }
        while let Some(sample) = snapshots.receive().map_err(receive_error("snapshot"))? {
            received_any = true;
            if sample.kind == kind::SAMPLE {
                continuity[4].observe(sample.index);
                owed.snapshot(sample.cycle);
                joiner.snapshot(&sample);
            }
        }
        while let Some(sample) = cycles.receive().map_err(receive_error("cycle"))? {
            received_any = true;
            let cycle = *sample;
            if cycle.kind == kind::SAMPLE {
                continuity[2].observe(cycle.cycle);
                joiner.newest_cycle = joiner.newest_cycle.max(cycle.cycle);
                last_cycle = Some(cycle.cycle);
                joiner.pending_cycles.insert(cycle.cycle, cycle);
            } else {
                end.ended = cycle.kind == kind::END;
                end.reason = crate::log::summaries::PlantEnd::from_code(cycle.verdict);
                end.final_state = Some((cycle.q, cycle.dq));
                end.completed = Some(cycle.cycle);
                end_seen_at.get_or_insert_with(Instant::now);
            }
        }
        joiner.emit_ready(false);
        if received_any {
            last_record = Instant::now();
        }
        if let Some(seen) = end_seen_at {
            // Late commands may trail the end marker; give them a moment.
            // So may the snapshot the controller publishes after the last due command.
            let all_joined = joiner.pending_cycles.is_empty() && owed.settled();
            if all_joined || seen.elapsed() >= Duration::from_millis(200) {
                // The end marker came on the cycle channel, after this pass had drained the
                // others: drain them all once more, since the plant has published its last.
                if !final_pass_done {
                    final_pass_done = true;
                    continue;
                }
                if let Some(total) = end.completed {
                    for channel in continuity.iter_mut().take(3) {
                        channel.close(total);
                    }
                }
                return Ok(());
            }
        } else if stop.stop_requested() {
            // A signal to everyone at once (a dead launcher's, a Ctrl-C to the group) reaches
            // the plant too, which then ends the run with its end marker: wait for it, so that
            // the log holds every cycle the plant ran, unless the plant is silent or it takes
            // longer than a plant told to stop needs.
            let asked_at = *terminated_at.get_or_insert_with(Instant::now);
            let silent = last_record.elapsed() >= TERMINATION_SILENCE;
            if !silent && asked_at.elapsed() < TERMINATION_DRAIN_LIMIT {
                std::thread::sleep(Duration::from_millis(1));
                continue;
            }
            end.plant_went_silent = silent;
            // Take what is already in the buffers before stopping.
            if !final_pass_done {
                final_pass_done = true;
                continue;
            }
            return Ok(());
        } else if last_record.elapsed() >= silence_limit {
            end.plant_went_silent = true;
            return Err(LoggerError::PlantSilent {
                last_cycle,
                waited_ms: silence_limit.as_millis() as u64,
            });
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Keeps, per written cycle, whether its command came with it.
    #[derive(Default)]
    struct Written(Vec<(u64, bool)>);

    impl CycleSink for Written {
        fn write(
            &mut self,
            cycle: &CycleMsg,
            command: Option<&CommandMsg>,
            _: &[LateTorqueMsg],
        ) -> Result<(), LogWriteError> {
            self.0.push((cycle.cycle, command.is_some()));
            Ok(())
        }
        fn late_torque(&mut self, _: &LateTorqueMsg) -> Result<(), LogWriteError> {
            Ok(())
        }
    }

    fn take_cycles<S: CycleSink>(joiner: &mut Joiner<'_, S>, cycles: std::ops::Range<u64>) {
        for k in cycles {
            joiner.newest_cycle = joiner.newest_cycle.max(k);
            joiner.pending_cycles.insert(
                k,
                CycleMsg {
                    cycle: k,
                    ..CycleMsg::default()
                },
            );
        }
    }

    fn take_commands<S: CycleSink>(joiner: &mut Joiner<'_, S>, cycles: impl Iterator<Item = u64>) {
        for k in cycles {
            joiner.command(CommandMsg {
                cycle: k,
                ..CommandMsg::default()
            });
        }
    }

    #[test]
    fn commands_that_trail_a_long_burst_of_cycle_records_are_still_joined() {
        let config = Config::default();
        let mut sink = Written::default();
        let mut joiner = Joiner::new(&mut sink, &config);
        // A descheduled logger takes 5000 cycle records before the commands of most of them.
        take_commands(&mut joiner, 0..100);
        take_cycles(&mut joiner, 0..5000);
        joiner.emit_ready(false);
        take_commands(&mut joiner, 100..5000);
        joiner.emit_ready(false);
        joiner.emit_ready(true);
        assert_eq!(joiner.without_command, 0);
        assert_eq!(joiner.commands_logged, 5000);
        assert!(joiner.pending_commands.is_empty());
        assert_eq!(sink.0.len(), 5000);
        assert!(
            sink.0
                .iter()
                .enumerate()
                .all(|(k, &(c, joined))| c == k as u64 && joined)
        );
    }

    #[test]
    fn a_command_is_given_up_once_a_later_one_arrived_or_the_controller_stalled() {
        let config = Config::default();
        let mut sink = Written::default();
        let mut joiner = Joiner::new(&mut sink, &config);
        take_cycles(&mut joiner, 0..10);
        take_commands(&mut joiner, (0..10).filter(|&k| k != 4));
        joiner.emit_ready(false);
        // Command 4 was passed by command 5: lost, so every cycle is written without waiting.
        assert_eq!(joiner.cycles_logged, 10);
        assert_eq!(joiner.without_command, 1);
        // No command after cycle 9: the cycles wait up to the lag limit, then go out alone.
        let limit = joiner.lag_limit;
        take_cycles(&mut joiner, 10..10 + limit);
        joiner.emit_ready(false);
        assert_eq!(joiner.cycles_logged, 10);
        take_cycles(&mut joiner, 10 + limit..11 + limit);
        joiner.emit_ready(false);
        assert_eq!(joiner.cycles_logged, 11);
        assert_eq!(joiner.without_command, 2);
        drop(joiner);
        assert_eq!(sink.0[4], (4, false));
        assert_eq!(sink.0[10], (10, false));
    }
}

//! The logger process: drains the state, command and cycle channels off the real-time path,
//! checks cycle continuity per channel (every lost record is counted, never silent), joins each
//! cycle with its command, builds the latency histograms from the stamps, and hands every
//! joined cycle, in cycle order, to a [`CycleSink`] (the MCAP writer).

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::ipc::messages::{CommandMsg, CycleMsg, StateMsg, kind};
use crate::ipc::{self, IpcSetupError, RunNames, Services};
use crate::latency::{CycleStamps, LatencyHistograms, PercentileSummary};
use crate::metrics::TrackingMetrics;
use crate::process::{ProcessInfo, termination_requested};
use crate::rt::{self, RtSetupError};
use crate::sim::tracking_window;

/// The log of one IPC run: every joined cycle, a latency summary every
/// `log.summary_interval_s` of run time, and the whole-run histograms at the end.
pub struct McapSink {
    writer: crate::log::McapLogWriter,
    interval: LatencyHistograms,
    summary_every: u64,
    next_summary_cycle: u64,
    live: Option<crate::log::live::LiveFeed>,
}

impl McapSink {
    pub fn create(
        path: &std::path::Path,
        config: &Config,
    ) -> Result<Self, crate::log::LogCreateError> {
        let writer =
            crate::log::McapLogWriter::create(path, &crate::log::RunMetadata::new(config))?;
        let summary_every =
            ((config.log.summary_interval_s / config.run.ts_s).round() as u64).max(1);
        Ok(Self {
            writer,
            interval: LatencyHistograms::new(),
            summary_every,
            next_summary_cycle: summary_every,
            live: None,
        })
    }

    /// Also feeds the live view (`log.live`) with what this sink writes.
    pub fn with_live(mut self, live: Option<crate::log::live::LiveFeed>) -> Self {
        self.live = live;
        self
    }

    /// Closes the file: summary record, latency attachments, index, footer.
    pub fn finish(
        mut self,
        run: &LoggerRun,
        final_state: Option<([f64; 2], [f64; 2])>,
    ) -> Result<crate::log::FinishedLog, String> {
        let cycles = run.summary.cycles_logged;
        if !self
            .interval
            .histogram(crate::latency::Stage::WakeLate)
            .is_empty()
        {
            let log_time = self.writer.log_time_ns(cycles);
            self.writer
                .write_latency_summary(log_time, &self.interval)
                .map_err(|e| e.to_string())?;
        }
        let (final_q, final_dq) = final_state.unwrap_or(([f64::NAN; 2], [f64::NAN; 2]));
        let mut summary = crate::log::RunSummary {
            cycles,
            deadline_misses: run.summary.deadline_misses,
            late_discarded: run.summary.late_torques,
            lost_commands: run.summary.cycles_without_command,
            tracking: run.summary.tracking,
            final_q,
            final_dq,
            extra: BTreeMap::from([(
                "lost_records".to_owned(),
                run.summary.lost_records.total.to_string(),
            )]),
        };
        if let Some(live) = self.live.take() {
            summary.extra.extend(live.finish().to_metadata());
        }
        self.writer
            .finish(&summary, &run.histograms)
            .map_err(|e| e.to_string())
    }
}

impl CycleSink for McapSink {
    fn write(
        &mut self,
        cycle: &CycleMsg,
        command: Option<&CommandMsg>,
        _: &LatencyHistograms,
    ) -> Result<(), String> {
        self.interval.record_cycle(&cycle.stamps);
        let logged = crate::log::LoggedCycle {
            sample: cycle.sample(),
            actuation: cycle.actuation(),
            command: command.map(CommandMsg::output),
            stamps: cycle.stamps,
            deadline_missed: cycle.deadline_missed != 0,
            late_discarded: cycle.late_discarded,
        };
        self.writer
            .write_cycle(&logged)
            .map_err(|e| e.to_string())?;
        if let Some(live) = &mut self.live {
            live.offer_cycle(&logged);
        }
        if cycle.cycle + 1 >= self.next_summary_cycle {
            let log_time = self.writer.log_time_ns(cycle.cycle + 1);
            self.writer
                .write_latency_summary(log_time, &self.interval)
                .map_err(|e| e.to_string())?;
            if let Some(live) = &mut self.live {
                live.offer_latency(log_time, &self.interval);
            }
            self.interval.reset();
            self.next_summary_cycle += self.summary_every;
        }
        Ok(())
    }
}

/// Receives every cycle, joined with its command (None if the command never reached the
/// logger), in cycle order.
pub trait CycleSink {
    fn write(
        &mut self,
        cycle: &CycleMsg,
        command: Option<&CommandMsg>,
        histograms_so_far: &LatencyHistograms,
    ) -> Result<(), String>;
}

/// A sink that keeps nothing (counting and histograms only).
pub struct NoSink;

impl CycleSink for NoSink {
    fn write(
        &mut self,
        _: &CycleMsg,
        _: Option<&CommandMsg>,
        _: &LatencyHistograms,
    ) -> Result<(), String> {
        Ok(())
    }
}

/// Records missing from each channel (cycle gaps), per publisher.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct LostRecords {
    pub state: u64,
    pub command: u64,
    pub cycle: u64,
    pub total: u64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LoggerSummary {
    pub process: ProcessInfo,
    pub cycles_logged: u64,
    pub commands_logged: u64,
    /// Cycles whose command never reached the logger.
    pub cycles_without_command: u64,
    pub lost_records: LostRecords,
    pub deadline_misses: u64,
    pub late_torques: u64,
    pub latency_us: BTreeMap<String, PercentileSummary>,
    pub tracking: Option<TrackingMetrics>,
    pub run_ended: bool,
    pub interrupted: bool,
    /// The plant's state after the last cycle, from its end marker.
    pub final_q: Option<[f64; 2]>,
    pub final_dq: Option<[f64; 2]>,
    pub error: Option<String>,
}

#[derive(Debug, thiserror::Error)]
pub enum LoggerError {
    #[error("real-time setup: {0}")]
    Rt(#[from] RtSetupError),
    #[error(transparent)]
    Ipc(#[from] IpcSetupError),
    #[error(
        "no record from the plant for {waited_ms} ms after cycle {last_cycle:?} (the plant is gone)"
    )]
    PlantSilent {
        last_cycle: Option<u64>,
        waited_ms: u64,
    },
    #[error("iceoryx2 receive on {channel} failed: {reason}")]
    Receive {
        channel: &'static str,
        reason: String,
    },
    #[error("writing cycle {cycle} failed: {reason}")]
    Sink { cycle: u64, reason: String },
}

pub struct LoggerRun {
    pub summary: LoggerSummary,
    pub histograms: LatencyHistograms,
    pub error: Option<LoggerError>,
}

/// A cycle without its command is written once this many later cycles have arrived: a late
/// command trails its cycle record by a few periods at most.
const JOIN_LAG: u64 = 256;

/// Cycle continuity of one channel.
#[derive(Debug, Default, Clone, Copy)]
struct Continuity {
    next: u64,
    lost: u64,
}

impl Continuity {
    fn observe(&mut self, cycle: u64) {
        if cycle > self.next {
            self.lost += cycle - self.next;
        }
        self.next = self.next.max(cycle + 1);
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
    window: crate::metrics::TrackingWindow,
    pending_cycles: BTreeMap<u64, CycleMsg>,
    pending_commands: BTreeMap<u64, CommandMsg>,
    next_emit: u64,
    newest_cycle: u64,
    cycles_logged: u64,
    commands_logged: u64,
    without_command: u64,
    misses: u64,
    late: u64,
}

impl<S: CycleSink> Joiner<'_, S> {
    fn emit_ready(&mut self, finished: bool) -> Result<(), LoggerError> {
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
                        self.next_emit = first;
                        continue;
                    }
                    _ => return Ok(()),
                }
            };
            let command = self.pending_commands.get(&cycle.cycle).copied();
            if command.is_none() && !finished && self.newest_cycle < cycle.cycle + JOIN_LAG {
                return Ok(());
            }
            self.pending_cycles.remove(&cycle.cycle);
            self.pending_commands.remove(&cycle.cycle);
            self.record(&cycle, command.as_ref())?;
            self.next_emit = cycle.cycle + 1;
        }
    }

    fn record(
        &mut self,
        cycle: &CycleMsg,
        command: Option<&CommandMsg>,
    ) -> Result<(), LoggerError> {
        let mut stamps: CycleStamps = cycle.stamps;
        if let Some(command) = command {
            // A late command's stamps reach only the logger; the plant never saw them.
            if stamps.state_received_ns == 0 {
                stamps.state_received_ns = command.state_received_ns;
                stamps.torque_published_ns = command.published_ns;
            }
            self.window.record(cycle.cycle, command.e);
            self.commands_logged += 1;
        } else {
            self.without_command += 1;
        }
        self.histograms.record_cycle(&stamps);
        self.misses += u64::from(cycle.deadline_missed);
        self.late += u64::from(cycle.late_discarded);
        self.cycles_logged += 1;
        let mut joined = *cycle;
        joined.stamps = stamps;
        self.sink
            .write(&joined, command, &self.histograms)
            .map_err(|reason| LoggerError::Sink {
                cycle: cycle.cycle,
                reason,
            })
    }
}

/// Runs the logger until the plant's end marker (or a signal), then drains and closes.
pub fn run<S: CycleSink>(config: &Config, names: &RunNames, sink: &mut S) -> LoggerRun {
    let info = match rt::apply_rt_settings(&config.rt.logger) {
        Ok(report) => ProcessInfo::new(&report),
        Err(error) => {
            return LoggerRun {
                summary: empty_summary(ProcessInfo::without_rt(), error.to_string()),
                histograms: LatencyHistograms::new(),
                error: Some(error.into()),
            };
        }
    };
    let mut joiner = Joiner {
        sink,
        histograms: LatencyHistograms::new(),
        window: tracking_window(config),
        pending_cycles: BTreeMap::new(),
        pending_commands: BTreeMap::new(),
        next_emit: 0,
        newest_cycle: 0,
        cycles_logged: 0,
        commands_logged: 0,
        without_command: 0,
        misses: 0,
        late: 0,
    };
    let mut continuity = [Continuity::default(); 3];
    let mut run_ended = false;
    let mut final_state = None;
    let result = drain_loop(
        config,
        names,
        &mut joiner,
        &mut continuity,
        &mut run_ended,
        &mut final_state,
    );
    let finish = joiner.emit_ready(true);
    let error = result.err().or(finish.err());
    let lost = LostRecords {
        state: continuity[0].lost,
        command: continuity[1].lost,
        cycle: continuity[2].lost,
        total: continuity.iter().map(|c| c.lost).sum(),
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
            cycles_logged: joiner.cycles_logged,
            commands_logged: joiner.commands_logged,
            cycles_without_command: joiner.without_command,
            lost_records: lost,
            deadline_misses: joiner.misses,
            late_torques: joiner.late,
            latency_us,
            tracking: joiner.window.result(),
            run_ended,
            interrupted: termination_requested(),
            final_q: final_state.map(|(q, _)| q),
            final_dq: final_state.map(|(_, dq)| dq),
            error: error.as_ref().map(|e| e.to_string()),
        },
        histograms: joiner.histograms,
        error,
    }
}

fn empty_summary(process: ProcessInfo, error: String) -> LoggerSummary {
    LoggerSummary {
        process,
        cycles_logged: 0,
        commands_logged: 0,
        cycles_without_command: 0,
        lost_records: LostRecords::default(),
        deadline_misses: 0,
        late_torques: 0,
        latency_us: BTreeMap::new(),
        tracking: None,
        run_ended: false,
        interrupted: false,
        final_q: None,
        final_dq: None,
        error: Some(error),
    }
}

fn receive_error(channel: &'static str) -> impl Fn(iceoryx2::port::ReceiveError) -> LoggerError {
    move |e| LoggerError::Receive {
        channel,
        reason: format!("{e:?}"),
    }
}

fn drain_loop<S: CycleSink>(
    config: &Config,
    names: &RunNames,
    joiner: &mut Joiner<'_, S>,
    continuity: &mut [Continuity; 3],
    run_ended: &mut bool,
    final_state: &mut Option<([f64; 2], [f64; 2])>,
) -> Result<(), LoggerError> {
    let node = ipc::create_node(names, "logger")?;
    let services = Services::open(
        &node,
        names,
        Duration::from_millis(config.loop_.connect_timeout_ms),
    )?;
    let depth = config.loop_.logger_buffer;
    let states = ipc::subscriber::<StateMsg>(&services.state, depth)?;
    let commands = ipc::subscriber::<CommandMsg>(&services.command, depth)?;
    let cycles = ipc::subscriber::<CycleMsg>(&services.cycle, depth)?;
    let silence_limit = Duration::from_millis(
        config
            .loop_
            .connect_timeout_ms
            .max(config.loop_.watchdog_ms * 2),
    );
    let mut last_record = Instant::now();
    let mut last_cycle = None;
    let mut end_seen_at: Option<Instant> = None;
    let mut final_pass_done = false;
    let mut completed_cycles = None;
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
                joiner.pending_commands.insert(command.cycle, command);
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
                *run_ended = cycle.kind == kind::END;
                *final_state = Some((cycle.q, cycle.dq));
                completed_cycles = Some(cycle.cycle);
                end_seen_at.get_or_insert_with(Instant::now);
            }
        }
        joiner.emit_ready(false)?;
        if received_any {
            last_record = Instant::now();
        }
        if let Some(seen) = end_seen_at {
            // Late commands may trail the end marker; give them a moment.
            let all_joined = joiner.pending_cycles.is_empty();
            if all_joined || seen.elapsed() >= Duration::from_millis(200) {
                // The end marker came on the cycle channel, after this pass had drained the
                // others: drain them all once more, since the plant has published its last.
                if !final_pass_done {
                    final_pass_done = true;
                    continue;
                }
                if let Some(total) = completed_cycles {
                    for channel in continuity.iter_mut() {
                        channel.close(total);
                    }
                }
                return Ok(());
            }
        } else if termination_requested() {
            // Take what is already in the buffers before stopping.
            if !final_pass_done {
                final_pass_done = true;
                continue;
            }
            return Ok(());
        } else if last_record.elapsed() >= silence_limit {
            return Err(LoggerError::PlantSilent {
                last_cycle,
                waited_ms: silence_limit.as_millis() as u64,
            });
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

//! [`McapLogWriter`]: the per-cycle MCAP writer shared by `anpid sim --mcap` and the logger
//! process.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write as _};
use std::path::{Path, PathBuf};

use mcap::records::{MessageHeader, Metadata};
use mcap::{Attachment, Compression, McapError, WriteOptions};
use prost::Message as _;

use super::proto::anpid as pb;
use super::scene::ArmScene;
use super::{LoggedCycle, RunMetadata, RunSummary, build_description, codec, metadata, topic};
use crate::platform::latency::{
    IntervalLog, IntervalLogAppendError, IntervalLogStartError, LatencyHistograms, Stage,
    encode_v2_deflate, hgrm,
};
use crate::timing::cycle::TorqueSource;
use crate::timing::machine::LateTorque;

/// Uncompressed chunk size target; chunks also close on every time-based flush.
const CHUNK_SIZE_BYTES: u64 = 1 << 20;

/// Why a log file could not be created.
#[derive(Debug, thiserror::Error)]
pub enum LogCreateError {
    #[error("cannot create log file {path}: {source}")]
    Create {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write the header of log file {path}: {source}")]
    Mcap { path: PathBuf, source: McapError },
    #[error("cannot start the latency interval log: {0}")]
    IntervalLog(#[from] IntervalLogStartError),
}

/// Why a record could not be written.
#[derive(Debug, thiserror::Error)]
pub enum LogWriteError {
    #[error("cannot write to log file {path}: {source}")]
    Mcap { path: PathBuf, source: McapError },
    #[error("cannot encode a protobuf message: {0}")]
    Encode(#[from] prost::EncodeError),
    #[error("cannot encode the latency histogram: {0}")]
    Histogram(#[from] crate::platform::latency::EncodeError),
    #[error("cannot append to the latency interval log: {0}")]
    IntervalLog(#[from] IntervalLogAppendError),
}

/// Why the log could not be completed.
#[derive(Debug, thiserror::Error)]
pub enum LogFinishError {
    #[error("cannot finish log file {path}: {source}")]
    Mcap { path: PathBuf, source: McapError },
    #[error("cannot flush log file {path}: {source}")]
    Flush {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot append to the latency interval log: {0}")]
    IntervalLog(#[from] IntervalLogAppendError),
}

/// What a completed log holds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FinishedLog {
    pub path: PathBuf,
    pub messages: u64,
    pub chunks: usize,
    pub attachments: usize,
}

#[derive(Debug, Clone, Copy)]
struct Channel {
    id: u16,
    sequence: u32,
}

impl Channel {
    /// The header of the next message; MCAP's u32 sequence wraps, the cycle number in the
    /// payload does not.
    fn next_header(&mut self, log_time: u64, publish_time: u64) -> MessageHeader {
        let header = MessageHeader {
            channel_id: self.id,
            sequence: self.sequence,
            log_time,
            publish_time,
        };
        self.sequence = self.sequence.wrapping_add(1);
        header
    }
}

/// Writes one run to an MCAP file. Per-cycle writes reuse their messages and buffer: after the
/// first cycle, [`Self::write_cycle`] allocates only when the MCAP library grows a chunk.
pub struct McapLogWriter {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    plant_state: Channel,
    controller_command: Channel,
    cycle_timing: Channel,
    late_torque: Channel,
    latency_summary: Channel,
    arm_scene: Channel,
    controller_snapshot: Channel,
    period_ns: u64,
    snapshots: crate::config::SnapshotSchedule,
    controller_name: String,
    snapshot_message: pb::ControllerSnapshot,
    flush_interval_ns: u64,
    last_flush_log_time_ns: u64,
    /// A scene message every this many cycles.
    scene_every_cycles: u64,
    scene: ArmScene,
    state_message: pb::PlantState,
    command_message: pb::ControllerCommand,
    timing_message: pb::CycleTiming,
    encoded: Vec<u8>,
    interval_logs: Vec<(Stage, IntervalLog)>,
    intervals_logged: u64,
    last_summary_log_time_ns: u64,
    start_unix_s: f64,
}

impl McapLogWriter {
    /// Creates the file, registers every schema and channel, writes the `config`, `build`,
    /// `machine` and `rt` metadata and flushes, so that even a log killed at once is readable.
    pub fn create(path: &Path, run: &RunMetadata) -> Result<Self, LogCreateError> {
        let mcap_error = |source| LogCreateError::Mcap {
            path: path.to_owned(),
            source,
        };
        let file = File::create(path).map_err(|source| LogCreateError::Create {
            path: path.to_owned(),
            source,
        })?;
        let settings = &run.config.log;
        let mut writer = WriteOptions::new()
            .compression(Some(Compression::Zstd))
            .compression_level(settings.zstd_level)
            // zstd worker threads were slower and stalled for milliseconds on 2 cores.
            .compression_threads(0)
            .chunk_size(Some(CHUNK_SIZE_BYTES))
            .profile("anpid")
            .create(BufWriter::new(file))
            .map_err(mcap_error)?;
        let mut channel = |schema: &str, topic: &str| -> Result<Channel, McapError> {
            let schema_id = writer.add_schema(schema, "protobuf", super::FILE_DESCRIPTOR_SET)?;
            let id = writer.add_channel(schema_id, topic, "protobuf", &BTreeMap::new())?;
            Ok(Channel { id, sequence: 0 })
        };
        let plant_state = channel("anpid.PlantState", topic::PLANT_STATE).map_err(mcap_error)?;
        let controller_command =
            channel("anpid.ControllerCommand", topic::CONTROLLER_COMMAND).map_err(mcap_error)?;
        let cycle_timing = channel("anpid.CycleTiming", topic::CYCLE_TIMING).map_err(mcap_error)?;
        let late_torque = channel("anpid.LateTorque", topic::LATE_TORQUE).map_err(mcap_error)?;
        let latency_summary =
            channel("anpid.LatencySummary", topic::LATENCY_SUMMARY).map_err(mcap_error)?;
        let arm_scene = channel("foxglove.SceneUpdate", topic::ARM_SCENE).map_err(mcap_error)?;
        let controller_snapshot =
            channel("anpid.ControllerSnapshot", topic::CONTROLLER_SNAPSHOT).map_err(mcap_error)?;

        let config_record =
            BTreeMap::from([(metadata::CONFIG_TOML_KEY.to_owned(), run.config.to_toml())]);
        for (name, record) in [
            (metadata::CONFIG, config_record),
            (metadata::BUILD, build_description()),
            (metadata::MACHINE, run.machine.clone()),
            (metadata::RT, run.rt.clone()),
            (metadata::LOAD, run.load.clone()),
        ] {
            if name == metadata::LOAD && record.is_empty() {
                continue;
            }
            writer
                .write_metadata(&Metadata {
                    name: name.to_owned(),
                    metadata: record,
                })
                .map_err(mcap_error)?;
        }
        writer.flush().map_err(mcap_error)?;

        let period_ns = run.config.period_ns().max(1);
        let scene_period_ns = if run.config.log.scene_rate_hz > 0.0 {
            1e9 / run.config.log.scene_rate_hz
        } else {
            f64::INFINITY
        };
        let scene_every_cycles = if scene_period_ns.is_finite() {
            ((scene_period_ns / period_ns as f64).round() as u64).max(1)
        } else {
            u64::MAX
        };
        let mut interval_logs = Vec::with_capacity(Stage::ALL.len());
        for stage in Stage::ALL {
            interval_logs.push((stage, IntervalLog::new(run.start_unix_s)?));
        }
        Ok(Self {
            path: path.to_owned(),
            writer,
            plant_state,
            controller_command,
            cycle_timing,
            late_torque,
            latency_summary,
            arm_scene,
            controller_snapshot,
            period_ns,
            snapshots: run.config.snapshot_schedule(),
            controller_name: run.config.run.controller.to_string(),
            snapshot_message: pb::ControllerSnapshot::default(),
            flush_interval_ns: settings.flush_interval_ms.saturating_mul(1_000_000),
            last_flush_log_time_ns: 0,
            scene_every_cycles,
            scene: ArmScene::new(run.config.arm),
            state_message: pb::PlantState::default(),
            command_message: pb::ControllerCommand::default(),
            timing_message: pb::CycleTiming::default(),
            encoded: Vec::with_capacity(512),
            interval_logs,
            intervals_logged: 0,
            last_summary_log_time_ns: 0,
            start_unix_s: run.start_unix_s,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write_error(&self, source: McapError) -> LogWriteError {
        LogWriteError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    /// The log time of cycle k: t_k in ns since the run start.
    pub fn log_time_ns(&self, cycle: u64) -> u64 {
        cycle.saturating_mul(self.period_ns)
    }

    /// Writes the plant state, the command (if any), the timing and, every
    /// `1 / scene_rate_hz`, the arm scene of one cycle; flushes when the log time has advanced
    /// by the flush interval.
    pub fn write_cycle(&mut self, cycle: &LoggedCycle) -> Result<(), LogWriteError> {
        let k = cycle.sample.cycle;
        let log_time = self.log_time_ns(k);
        let stamps = &cycle.stamps;

        codec::encode_state(&cycle.sample, &cycle.actuation, &mut self.state_message);
        self.encoded.clear();
        self.state_message.encode(&mut self.encoded)?;
        let header = self
            .plant_state
            .next_header(log_time, stamps.state_published_ns);
        self.writer
            .write_to_known_channel(&header, &self.encoded)
            .map_err(|e| self.write_error(e))?;

        if let Some(command) = &cycle.command {
            let used = cycle.verdict.source == TorqueSource::Controller;
            codec::encode_command(
                k,
                &command.output,
                used,
                command.flags,
                &mut self.command_message,
            );
            self.encoded.clear();
            self.command_message.encode(&mut self.encoded)?;
            let header = self
                .controller_command
                .next_header(log_time, stamps.torque_published_ns);
            self.writer
                .write_to_known_channel(&header, &self.encoded)
                .map_err(|e| self.write_error(e))?;
        }

        codec::encode_timing(stamps, &cycle.verdict, &mut self.timing_message);
        self.encoded.clear();
        self.timing_message.encode(&mut self.encoded)?;
        let header = self
            .cycle_timing
            .next_header(log_time, stamps.state_published_ns);
        self.writer
            .write_to_known_channel(&header, &self.encoded)
            .map_err(|e| self.write_error(e))?;

        if k.is_multiple_of(self.scene_every_cycles) {
            let x_d = cycle.command.map(|command| command.output.x_d.into());
            let scene = self.scene.update(log_time, cycle.sample.q, x_d);
            self.encoded.clear();
            scene.encode(&mut self.encoded)?;
            let header = self
                .arm_scene
                .next_header(log_time, stamps.state_published_ns);
            self.writer
                .write_to_known_channel(&header, &self.encoded)
                .map_err(|e| self.write_error(e))?;
        }

        self.flush_if_due(log_time)
    }

    /// Whether cycle k is due a controller snapshot ([`crate::config::Config::snapshot_due`]).
    pub fn snapshot_due(&self, cycle: u64) -> bool {
        self.snapshots.due(cycle)
    }

    /// Writes one `/controller/snapshot` message: the controller's state before it steps
    /// cycle k ([`crate::timing::cycle::ControllerSide::snapshot`]), at the log time of cycle k, under
    /// the configured controller's name.
    pub fn write_snapshot(&mut self, cycle: u64, state: &[f64]) -> Result<(), LogWriteError> {
        self.snapshot_message
            .controller
            .clone_from(&self.controller_name);
        self.encode_snapshot(cycle, state)
    }

    /// [`Self::write_snapshot`] under the name the controller gave itself (the controller
    /// process's snapshots: a controller of your own is not `run.controller`).
    pub fn write_snapshot_of(
        &mut self,
        cycle: u64,
        controller: &str,
        state: &[f64],
    ) -> Result<(), LogWriteError> {
        self.snapshot_message.controller.clear();
        self.snapshot_message.controller.push_str(controller);
        self.encode_snapshot(cycle, state)
    }

    fn encode_snapshot(&mut self, cycle: u64, state: &[f64]) -> Result<(), LogWriteError> {
        let log_time = self.log_time_ns(cycle);
        self.snapshot_message.cycle = cycle;
        self.snapshot_message.state.clear();
        self.snapshot_message.state.extend_from_slice(state);
        self.encoded.clear();
        self.snapshot_message.encode(&mut self.encoded)?;
        let header = self.controller_snapshot.next_header(log_time, 0);
        self.writer
            .write_to_known_channel(&header, &self.encoded)
            .map_err(|e| self.write_error(e))
    }

    /// Writes one `/cycle/late_torque` message, at the log time of the cycle in which the
    /// plant took the torque.
    /// `index` counts the run's late torques from 0 (the plant's count), so a reader sees a
    /// lost record as a gap.
    pub fn write_late_torque(
        &mut self,
        late: &LateTorque,
        index: u64,
    ) -> Result<(), LogWriteError> {
        let log_time = self.log_time_ns(late.received_in_cycle);
        self.encoded.clear();
        codec::encode_late(late, index).encode(&mut self.encoded)?;
        let header = self.late_torque.next_header(log_time, late.received_ns);
        self.writer
            .write_to_known_channel(&header, &self.encoded)
            .map_err(|e| self.write_error(e))
    }

    /// Closes the chunk and flushes the file when `log_time_ns` is a flush interval past the
    /// last flush.
    fn flush_if_due(&mut self, log_time_ns: u64) -> Result<(), LogWriteError> {
        if log_time_ns.saturating_sub(self.last_flush_log_time_ns) >= self.flush_interval_ns {
            self.last_flush_log_time_ns = log_time_ns;
            self.writer.flush().map_err(|e| self.write_error(e))?;
        }
        Ok(())
    }

    /// Writes one `/latency/summary` message for the interval that ends at `log_time_ns`
    /// (percentiles and the V2-deflate histogram of every stage) and appends the interval to
    /// the stage's `.hlog`. Allocates: call it at the summary rate (1 Hz), not per cycle.
    pub fn write_latency_summary(
        &mut self,
        log_time_ns: u64,
        interval: &LatencyHistograms,
    ) -> Result<(), LogWriteError> {
        let start_s = self.last_summary_log_time_ns as f64 / 1e9;
        let duration_s = log_time_ns.saturating_sub(self.last_summary_log_time_ns) as f64 / 1e9;
        let mut message = pb::LatencySummary {
            t: log_time_ns as f64 / 1e9,
            stages: Vec::with_capacity(Stage::ALL.len()),
        };
        for (stage, log) in &mut self.interval_logs {
            let histogram = interval.histogram(*stage);
            message.stages.push(stage_latency(stage.name(), histogram)?);
            log.append(stage.name(), histogram, start_s, duration_s)?;
        }
        self.intervals_logged += 1;
        self.last_summary_log_time_ns = log_time_ns;
        self.encoded.clear();
        message.encode(&mut self.encoded)?;
        let header = self.latency_summary.next_header(log_time_ns, 0);
        self.writer
            .write_to_known_channel(&header, &self.encoded)
            .map_err(|e| self.write_error(e))?;
        Ok(())
    }

    /// Writes the `summary` metadata and the latency attachments (`latency/<stage>.hlog`,
    /// `latency/<stage>.hgrm` from `whole_run`), then the MCAP summary and footer. A log that
    /// never wrote a latency summary gets the whole run as the one interval of its `.hlog`.
    pub fn finish(
        mut self,
        summary: &RunSummary,
        whole_run: &LatencyHistograms,
    ) -> Result<FinishedLog, LogFinishError> {
        let path = self.path.clone();
        let mcap_error = |source| LogFinishError::Mcap {
            path: path.clone(),
            source,
        };
        let end_log_time = self.log_time_ns(summary.cycles_logged);
        if self.intervals_logged == 0 {
            let duration_s = end_log_time as f64 / 1e9;
            for (stage, log) in &mut self.interval_logs {
                log.append(stage.name(), whole_run.histogram(*stage), 0.0, duration_s)?;
            }
        }
        self.writer
            .write_metadata(&Metadata {
                name: metadata::SUMMARY.to_owned(),
                metadata: summary.to_metadata(),
            })
            .map_err(mcap_error)?;
        let create_time = (self.start_unix_s * 1e9) as u64;
        let mut attachments = 0;
        for (stage, log) in &self.interval_logs {
            let texts = [
                (
                    format!("latency/{}.hlog", stage.name()),
                    log.text().to_owned(),
                ),
                (
                    format!("latency/{}.hgrm", stage.name()),
                    hgrm(whole_run.histogram(*stage)),
                ),
            ];
            for (name, text) in texts {
                self.writer
                    .attach(&Attachment {
                        log_time: end_log_time,
                        create_time,
                        name,
                        media_type: "text/plain".to_owned(),
                        data: Cow::Owned(text.into_bytes()),
                    })
                    .map_err(mcap_error)?;
                attachments += 1;
            }
        }
        let mcap_summary = self.writer.finish().map_err(mcap_error)?;
        let messages = mcap_summary
            .stats
            .as_ref()
            .map_or(0, |stats| stats.message_count);
        let chunks = mcap_summary.chunk_indexes.len();
        let mut file = self.writer.into_inner();
        file.flush().map_err(|source| LogFinishError::Flush {
            path: path.clone(),
            source,
        })?;
        Ok(FinishedLog {
            path,
            messages,
            chunks,
            attachments,
        })
    }
}

fn stage_latency(
    name: &str,
    histogram: &hdrhistogram::Histogram<u64>,
) -> Result<pb::StageLatency, crate::platform::latency::EncodeError> {
    Ok(pb::StageLatency {
        hdr_v2_deflate: encode_v2_deflate(histogram)?,
        ..stage_percentiles(
            name,
            &crate::platform::latency::PercentileSummary::of(histogram),
        )
    })
}

/// One stage of a `/latency/summary` message, without the histogram.
pub(crate) fn stage_percentiles(
    name: &str,
    summary: &crate::platform::latency::PercentileSummary,
) -> pb::StageLatency {
    pb::StageLatency {
        name: name.to_owned(),
        count: summary.count,
        p50_us: summary.p50,
        p90_us: summary.p90,
        p99_us: summary.p99,
        p999_us: summary.p999,
        p9999_us: summary.p9999,
        max_us: summary.max,
        hdr_v2_deflate: Vec::new(),
    }
}

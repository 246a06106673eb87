//! [`read_log`]: the whole log in memory, CRC-checked, per-cycle channels in cycle order.

use std::collections::{BTreeMap, HashMap};

use std::path::{Path, PathBuf};

use mcap::records::Record;
use prost::Message as _;

use super::codec::{self, ShapeError};
use super::proto::anpid as pb;
use super::scan::{self, FileShape, ScanError};
use super::{LoggedCommandOutput, LoggedCycle, metadata, topic};
use crate::config::{Config, ConfigError};
use crate::model::control::ControllerOutput;
use crate::timing::cycle::{Actuation, PlantSample};
use crate::timing::machine::{CycleVerdict, LateTorque, Switch, Switches, Verdict};
use crate::wire::CycleStamps;

/// Why a log could not be read.
#[derive(Debug, thiserror::Error)]
pub enum LogReadError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Not a regular file (a FIFO, a device, a directory, a /proc file).
    #[error(transparent)]
    NotAFile(crate::config::input_file::InputFileError),
    #[error("{path} is empty, not an MCAP log")]
    Empty { path: PathBuf },
    #[error("{path} is not an MCAP file (no MCAP magic at its start)")]
    NotMcap { path: PathBuf },
    #[error(
        "{path} starts with a damaged MCAP magic (one or two of its first 8 bytes changed); \
         `anpid recover {path} OUT.mcap` salvages it"
    )]
    DamagedMagic { path: PathBuf },
    #[error(
        "{path} is truncated: it has no footer, so the writer never finished (killed?); \
         `anpid recover {path} OUT.mcap` salvages the complete chunks"
    )]
    Truncated { path: PathBuf },
    #[error("{path} is corrupt: {detail}")]
    Corrupt { path: PathBuf, detail: String },
    #[error("{path} has no channel {topic}: not an anpid log?")]
    MissingChannel { path: PathBuf, topic: &'static str },
    #[error("{path} has no `{name}` metadata record: not an anpid log?")]
    MissingMetadata { path: PathBuf, name: &'static str },
    #[error("{path}: cannot decode message {index} on {topic}: {source}")]
    Decode {
        path: PathBuf,
        topic: &'static str,
        index: u64,
        #[source]
        source: MessageDecodeError,
    },
    #[error("{path}: the logged configuration is not valid: {source}")]
    BadConfig {
        path: PathBuf,
        #[source]
        source: ConfigError,
    },
}

/// Why one message could not be decoded.
#[derive(Debug, thiserror::Error)]
pub enum MessageDecodeError {
    /// Its bytes are not the protobuf message of its channel.
    #[error(transparent)]
    Protobuf(#[from] prost::DecodeError),
    /// It decoded as protobuf but does not have the shape anpid writes.
    #[error(transparent)]
    Shape(#[from] ShapeError),
}

/// One `/plant/state` message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoggedState {
    pub sample: PlantSample,
    pub actuation: Actuation,
    pub publish_time_ns: u64,
}

/// One `/controller/command` message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoggedCommand {
    pub cycle: u64,
    pub output: ControllerOutput,
    /// Whether the plant applied it.
    pub used: bool,
    /// `crate::wire::command_flags` bits.
    pub flags: u32,
}

/// One `/cycle/timing` message: the stamps and the verdict record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoggedTiming {
    pub cycle: u64,
    pub stamps: CycleStamps,
    pub verdict: CycleVerdict,
}

/// One `/controller/snapshot` message: the controller's state before it steps `cycle`.
#[derive(Debug, Clone, PartialEq)]
pub struct LoggedSnapshot {
    pub cycle: u64,
    pub controller: String,
    pub state: Vec<f64>,
}

/// One attachment.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoggedAttachment {
    pub name: String,
    pub media_type: String,
    pub log_time: u64,
    pub data: Vec<u8>,
}

/// Everything in a log. Per-cycle vectors are sorted by cycle (a stable sort: duplicates keep
/// file order).
#[derive(Debug, Clone)]
pub struct LogContents {
    pub path: PathBuf,
    /// The resolved configuration as logged, and parsed.
    pub config_toml: String,
    pub config: Config,
    /// Every metadata record by name (`config`, `build`, `machine`, `rt`, `summary`).
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    pub states: Vec<LoggedState>,
    pub commands: Vec<LoggedCommand>,
    pub timing: Vec<LoggedTiming>,
    /// `/cycle/late_torque` with each record's running index, sorted by index.
    pub late_torques: Vec<(LateTorque, u64)>,
    pub latency_summaries: Vec<pb::LatencySummary>,
    /// `/controller/snapshot`, in cycle order.
    pub snapshots: Vec<LoggedSnapshot>,
    pub scene_messages: u64,
    pub attachments: Vec<LoggedAttachment>,
    /// Messages on every channel.
    pub messages: u64,
}

impl LogContents {
    /// The `summary` record, absent when the run did not finish normally.
    pub fn summary(&self) -> Option<&BTreeMap<String, String>> {
        self.metadata.get(metadata::SUMMARY)
    }

    pub fn attachment(&self, name: &str) -> Option<&LoggedAttachment> {
        self.attachments.iter().find(|a| a.name == name)
    }

    /// The cycles that have a plant state, joined with their command (None: not logged) and
    /// timing (its switches and verdict; zero stamps and an empty verdict when not logged), in
    /// cycle order.
    pub fn cycles(&self) -> Vec<LoggedCycle> {
        let mut commands = self.commands.iter().peekable();
        let mut timing = self.timing.iter().peekable();
        self.states
            .iter()
            .map(|state| {
                let k = state.sample.cycle;
                while commands.next_if(|c| c.cycle < k).is_some() {}
                while timing.next_if(|t| t.cycle < k).is_some() {}
                let command = commands.next_if(|c| c.cycle == k);
                let timing = timing.next_if(|t| t.cycle == k);
                join_cycle(state, command, timing)
            })
            .collect()
    }
}

/// One cycle's records joined as [`LogContents::cycles`] and the streaming tools see them: the
/// command (None: not logged), the timing's switches and verdict (zero stamps and an empty
/// verdict when not logged). `command` and `timing` must be of the state's cycle.
pub fn join_cycle(
    state: &LoggedState,
    command: Option<&LoggedCommand>,
    timing: Option<&LoggedTiming>,
) -> LoggedCycle {
    let k = state.sample.cycle;
    let command = command.map(|c| LoggedCommandOutput {
        output: c.output,
        flags: c.flags,
    });
    let actuation = state.actuation;
    let verdict = match timing {
        Some(timing) => CycleVerdict {
            source: actuation.source,
            ..timing.verdict
        },
        None => CycleVerdict {
            cycle: k,
            scheduled_ns: 0,
            wake_ns: 0,
            deadline_ns: None,
            wait_end_ns: 0,
            torque_received_ns: None,
            torque_valid: true,
            verdict: Verdict::Missed,
            source: actuation.source,
            late_discarded: 0,
            late_applied: 0,
            deferred_switches: 0,
            skipped_ticks: 0,
            miss_streak: 0,
            controller_lost: false,
            // Without the timing record: the torque in force at the end of the sample.
            switches: Switches::single(Switch {
                offset_ns: 0,
                tau: actuation.tau,
                source: actuation.source,
                command_cycle: None,
            }),
        },
    };
    LoggedCycle {
        sample: state.sample,
        actuation,
        command,
        stamps: timing.map_or_else(CycleStamps::default, |t| t.stamps),
        verdict,
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Topic {
    PlantState,
    ControllerCommand,
    CycleTiming,
    LateTorque,
    LatencySummary,
    ArmScene,
    ControllerSnapshot,
    Other,
}

impl Topic {
    pub(crate) fn of(name: &str) -> Self {
        match name {
            topic::PLANT_STATE => Self::PlantState,
            topic::CONTROLLER_COMMAND => Self::ControllerCommand,
            topic::CYCLE_TIMING => Self::CycleTiming,
            topic::LATE_TORQUE => Self::LateTorque,
            topic::LATENCY_SUMMARY => Self::LatencySummary,
            topic::ARM_SCENE => Self::ArmScene,
            topic::CONTROLLER_SNAPSHOT => Self::ControllerSnapshot,
            _ => Self::Other,
        }
    }

    pub(crate) fn name(self) -> &'static str {
        match self {
            Self::PlantState => topic::PLANT_STATE,
            Self::ControllerCommand => topic::CONTROLLER_COMMAND,
            Self::CycleTiming => topic::CYCLE_TIMING,
            Self::LateTorque => topic::LATE_TORQUE,
            Self::LatencySummary => topic::LATENCY_SUMMARY,
            Self::ArmScene => topic::ARM_SCENE,
            Self::ControllerSnapshot => topic::CONTROLLER_SNAPSHOT,
            Self::Other => "(other)",
        }
    }
}

/// Decoded messages, reused: prost's `clear` keeps the vectors' capacity, so decoding a
/// message allocates nothing after the first.
#[derive(Default)]
pub(crate) struct Decoders {
    state: pb::PlantState,
    command: pb::ControllerCommand,
    timing: pb::CycleTiming,
}

/// One message, decoded: the one definition both readers use. A timing record (its switch list)
/// is the largest by far; it is not boxed because a reader holds one `Decoded` at a time and
/// boxing would allocate per record, which the decoders above exist to avoid.
#[allow(clippy::large_enum_variant)]
pub(crate) enum Decoded {
    State(LoggedState),
    Command(LoggedCommand),
    Timing(LoggedTiming),
    Late((LateTorque, u64)),
    Summary(pb::LatencySummary),
    Snapshot(LoggedSnapshot),
    Scene,
    Other,
}

impl Decoders {
    /// Decodes one message of `topic`.
    pub(crate) fn decode(
        &mut self,
        topic: Topic,
        publish_time: u64,
        data: &[u8],
    ) -> Result<Decoded, MessageDecodeError> {
        Ok(match topic {
            Topic::PlantState => {
                self.state.clear();
                self.state.merge(data)?;
                let (sample, actuation) = codec::decode_state(&self.state)?;
                Decoded::State(LoggedState {
                    sample,
                    actuation,
                    publish_time_ns: publish_time,
                })
            }
            Topic::ControllerCommand => {
                self.command.clear();
                self.command.merge(data)?;
                let output = codec::decode_command(&mut self.command)?;
                Decoded::Command(LoggedCommand {
                    cycle: self.command.cycle,
                    output,
                    used: self.command.used,
                    flags: self.command.flags,
                })
            }
            Topic::CycleTiming => {
                self.timing.clear();
                self.timing.merge(data)?;
                let (stamps, verdict) = codec::decode_timing(&self.timing)?;
                Decoded::Timing(LoggedTiming {
                    cycle: verdict.cycle,
                    stamps,
                    verdict,
                })
            }
            Topic::LateTorque => {
                let late = pb::LateTorque::decode(data)?;
                Decoded::Late(codec::decode_late(&late))
            }
            Topic::LatencySummary => Decoded::Summary(pb::LatencySummary::decode(data)?),
            Topic::ControllerSnapshot => {
                let snapshot = pb::ControllerSnapshot::decode(data)?;
                Decoded::Snapshot(LoggedSnapshot {
                    cycle: snapshot.cycle,
                    controller: snapshot.controller,
                    state: snapshot.state,
                })
            }
            Topic::ArmScene => Decoded::Scene,
            Topic::Other => Decoded::Other,
        })
    }
}

struct Collected {
    channels: HashMap<u16, Topic>,
    topics_seen: Vec<Topic>,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    states: Vec<LoggedState>,
    commands: Vec<LoggedCommand>,
    timing: Vec<LoggedTiming>,
    late_torques: Vec<(LateTorque, u64)>,
    latency_summaries: Vec<pb::LatencySummary>,
    snapshots: Vec<LoggedSnapshot>,
    scene_messages: u64,
    attachments: Vec<LoggedAttachment>,
    messages: u64,
    claimed_messages: Option<u64>,
}

struct DecodeFailure {
    topic: Topic,
    index: u64,
    source: MessageDecodeError,
}

impl Collected {
    fn visit(&mut self, record: Record<'_>, decoders: &mut Decoders) -> Result<(), DecodeFailure> {
        match record {
            Record::Channel(channel) => {
                let topic = Topic::of(&channel.topic);
                self.channels.insert(channel.id, topic);
                if !self.topics_seen.contains(&topic) {
                    self.topics_seen.push(topic);
                }
            }
            Record::Message { header, data } => {
                let topic = self
                    .channels
                    .get(&header.channel_id)
                    .copied()
                    .unwrap_or(Topic::Other);
                let index = self.messages;
                self.messages += 1;
                let fail = move |source| DecodeFailure {
                    topic,
                    index,
                    source,
                };
                match decoders
                    .decode(topic, header.publish_time, &data)
                    .map_err(fail)?
                {
                    Decoded::State(state) => self.states.push(state),
                    Decoded::Command(command) => self.commands.push(command),
                    Decoded::Timing(timing) => self.timing.push(timing),
                    Decoded::Late(late) => self.late_torques.push(late),
                    Decoded::Summary(summary) => self.latency_summaries.push(summary),
                    Decoded::Snapshot(snapshot) => self.snapshots.push(snapshot),
                    Decoded::Scene => self.scene_messages += 1,
                    Decoded::Other => {}
                }
            }
            Record::Metadata(record) => {
                self.metadata.insert(record.name, record.metadata);
            }
            Record::Attachment { header, data, .. } => {
                self.attachments.push(LoggedAttachment {
                    name: header.name,
                    media_type: header.media_type,
                    log_time: header.log_time,
                    data: data.into_owned(),
                });
            }
            Record::Statistics(statistics) => {
                self.claimed_messages = Some(statistics.message_count);
            }
            _ => {}
        }
        Ok(())
    }
}

/// Checks that the log starts and ends as a finished MCAP file ([`scan::shape`]); leaves it
/// positioned at its start.
pub(crate) fn check_shape(
    path: &Path,
    file: &mut (impl std::io::Read + std::io::Seek),
) -> Result<(), LogReadError> {
    let path = path.to_owned();
    match scan::shape(file) {
        Err(source) => Err(LogReadError::Io { path, source }),
        Ok(FileShape::Empty) => Err(LogReadError::Empty { path }),
        Ok(FileShape::NotMcap) => Err(LogReadError::NotMcap { path }),
        Ok(FileShape::DamagedMagic) => Err(LogReadError::DamagedMagic { path }),
        Ok(FileShape::Unfinished) => Err(LogReadError::Truncated { path }),
        Ok(FileShape::Complete) => Ok(()),
    }
}

/// Reads a complete anpid log, validating every CRC. A file without a footer is reported as
/// [`LogReadError::Truncated`]: run [`super::recover`] on it first.
pub fn read_log(path: &Path) -> Result<LogContents, LogReadError> {
    read_log_from(path, super::open_input(path)?)
}

/// [`read_log`] of a log already in memory; `path` names it in errors and in
/// [`LogContents::path`].
pub fn read_log_bytes(path: &Path, bytes: &[u8]) -> Result<LogContents, LogReadError> {
    read_log_from(path, std::io::Cursor::new(bytes))
}

fn read_log_from(
    path: &Path,
    mut file: impl std::io::Read + std::io::Seek,
) -> Result<LogContents, LogReadError> {
    let io_error = |source| LogReadError::Io {
        path: path.to_owned(),
        source,
    };
    let file_length = file.seek(std::io::SeekFrom::End(0)).map_err(io_error)?;
    check_shape(path, &mut file)?;
    let mut collected = Collected {
        channels: HashMap::new(),
        topics_seen: Vec::new(),
        metadata: BTreeMap::new(),
        states: Vec::new(),
        commands: Vec::new(),
        timing: Vec::new(),
        late_torques: Vec::new(),
        latency_summaries: Vec::new(),
        snapshots: Vec::new(),
        scene_messages: 0,
        attachments: Vec::new(),
        messages: 0,
        claimed_messages: None,
    };
    let mut decoders = Decoders::default();
    scan::for_each_record(file, scan::options(false, file_length), |record| {
        collected.visit(record, &mut decoders)
    })
    .map_err(|error| match error {
        ScanError::Io(source) => io_error(source),
        ScanError::Mcap(error) => LogReadError::Corrupt {
            path: path.to_owned(),
            detail: error.to_string(),
        },
        ScanError::Visit(failure) => LogReadError::Decode {
            path: path.to_owned(),
            topic: failure.topic.name(),
            index: failure.index,
            source: failure.source,
        },
    })?;

    if let Some(claimed) = collected.claimed_messages
        && claimed != collected.messages
    {
        return Err(LogReadError::Corrupt {
            path: path.to_owned(),
            detail: format!(
                "the statistics record counts {claimed} messages, the file holds {}",
                collected.messages
            ),
        });
    }
    for (required, topic) in [
        (Topic::PlantState, topic::PLANT_STATE),
        (Topic::ControllerCommand, topic::CONTROLLER_COMMAND),
        (Topic::CycleTiming, topic::CYCLE_TIMING),
    ] {
        if !collected.topics_seen.contains(&required) {
            return Err(LogReadError::MissingChannel {
                path: path.to_owned(),
                topic,
            });
        }
    }
    let config_toml = collected
        .metadata
        .get(metadata::CONFIG)
        .and_then(|record| record.get(metadata::CONFIG_TOML_KEY))
        .cloned()
        .ok_or_else(|| LogReadError::MissingMetadata {
            path: path.to_owned(),
            name: metadata::CONFIG,
        })?;
    let origin = format!("{} (config metadata)", path.display());
    let config = Config::from_text(&origin, &config_toml, &[]).map_err(|source| {
        LogReadError::BadConfig {
            path: path.to_owned(),
            source,
        }
    })?;
    collected.states.sort_by_key(|s| s.sample.cycle);
    collected.commands.sort_by_key(|c| c.cycle);
    collected.timing.sort_by_key(|t| t.cycle);
    collected.late_torques.sort_by_key(|(_, index)| *index);
    collected.snapshots.sort_by_key(|s| s.cycle);
    Ok(LogContents {
        path: path.to_owned(),
        config_toml,
        config,
        metadata: collected.metadata,
        states: collected.states,
        commands: collected.commands,
        timing: collected.timing,
        late_torques: collected.late_torques,
        latency_summaries: collected.latency_summaries,
        snapshots: collected.snapshots,
        scene_messages: collected.scene_messages,
        attachments: collected.attachments,
        messages: collected.messages,
    })
}

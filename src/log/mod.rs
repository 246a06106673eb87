//! The MCAP run log: one file per run, readable by Foxglove, the stock Python `mcap` +
//! `mcap-protobuf-support` readers, and this crate's offline tools (`anpid replay`, `report`,
//! `recover`).
//!
//! # Layout
//!
//! | topic | schema | rate |
//! |---|---|---|
//! | `/plant/state` | `anpid.PlantState` | every cycle |
//! | `/controller/command` | `anpid.ControllerCommand` | every cycle whose command reached the logger |
//! | `/cycle/timing` | `anpid.CycleTiming` | every cycle: stamps, verdict, torque switches |
//! | `/cycle/late_torque` | `anpid.LateTorque` | every torque that was not on time |
//! | `/latency/summary` | `anpid.LatencySummary` | every `log.summary_interval_s` (IPC runs) |
//! | `/arm/scene` | `foxglove.SceneUpdate` | `log.scene_rate_hz`, decimated by cycle |
//! | `/controller/snapshot` | `anpid.ControllerSnapshot` | every `log.snapshot_interval_s`: the controller's state, where a sliced replay starts |
//!
//! With `log.live` the logger also serves these topics while the run goes on ([`crate::tools::live`]).
//!
//! Every schema is protobuf, described by one self-contained FileDescriptorSet compiled from
//! `proto/` at build time ([`FILE_DESCRIPTOR_SET`]); every per-cycle message carries the 64-bit
//! cycle number k. Metadata records: `config` (the resolved TOML), `build`, `machine`, `rt`,
//! and at the end `summary`. Attachments written by [`McapLogWriter::finish`]:
//! `latency/<stage>.hlog` (HdrHistogram interval log) and `latency/<stage>.hgrm` (percentile
//! table) per stage.
//!
//! # Timestamps
//!
//! * `log_time` = the simulated time of the cycle, t_k = k · period in ns since the run start,
//!   so Foxglove plays the log at simulated speed and a paced and an unpaced run of the same
//!   configuration share one time axis.
//! * `publish_time` = the `CLOCK_MONOTONIC` stamp when the sample was published (the state's
//!   publish stamp for the plant and timing channels, the torque's for the command channel); 0
//!   for in-process runs (`anpid sim`), which read no clock.
//!
//! # Durability
//!
//! The writer closes a chunk (and flushes the file) whenever the log time has advanced by
//! `log.flush_interval_ms` since the last flush, and once right after the schemas, channels
//! and metadata: a killed logger loses about one interval, and [`crate::tools::recover`] rebuilds a valid file
//! from what survived.
//!
//! Beside the log, each process leaves its summary ([`summaries`]).
//!
//! May use: [`crate::model`], [`crate::wire`], [`crate::config`], [`crate::timing`],
//! [`crate::platform`].

pub(crate) mod codec;
pub mod columns;
pub(crate) mod reader;
pub(crate) mod scan;
pub(crate) mod scene;
pub(crate) mod stream;
pub mod summaries;
pub(crate) mod writer;

use std::collections::BTreeMap;

use crate::model::control::ControllerOutput;
use crate::model::metrics::TrackingMetrics;
use crate::timing::cycle::{Actuation, PlantSample};
use crate::timing::machine::CycleVerdict;
use crate::wire::CycleStamps;

pub use codec::ShapeError;
pub use reader::{
    LogContents, LogReadError, LoggedAttachment, LoggedCommand, LoggedSnapshot, LoggedState,
    LoggedTiming, MessageDecodeError, join_cycle, read_log, read_log_bytes,
};
pub use stream::{CycleRange, CycleRecords, LogStream, Records};
pub use writer::{FinishedLog, LogCreateError, LogFinishError, LogWriteError, McapLogWriter};

/// The generated protobuf types of `proto/` (prost).
#[allow(clippy::all, missing_docs)]
pub mod proto {
    pub mod anpid {
        include!(concat!(env!("OUT_DIR"), "/anpid.rs"));
    }
    pub mod foxglove {
        include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));
    }
}

/// The FileDescriptorSet of every schema in the log (imports included), as stored in MCAP
/// schema records with encoding `protobuf`.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/anpid.fds.bin"));

/// Topic names.
pub mod topic {
    pub const PLANT_STATE: &str = "/plant/state";
    pub const CONTROLLER_COMMAND: &str = "/controller/command";
    pub const CYCLE_TIMING: &str = "/cycle/timing";
    pub const LATE_TORQUE: &str = "/cycle/late_torque";
    pub const LATENCY_SUMMARY: &str = "/latency/summary";
    pub const ARM_SCENE: &str = "/arm/scene";
    pub const CONTROLLER_SNAPSHOT: &str = "/controller/snapshot";
}

/// Metadata record names.
pub mod metadata {
    pub const CONFIG: &str = "config";
    pub const BUILD: &str = "build";
    pub const MACHINE: &str = "machine";
    pub const RT: &str = "rt";
    pub const SUMMARY: &str = "summary";
    /// The load generator that ran beside the run (absent: none did); see `crate::platform::load`.
    pub const LOAD: &str = "load";
    /// The key of the resolved TOML in the `config` record.
    pub const CONFIG_TOML_KEY: &str = "toml";
    /// The `summary` key that says the logger stopped because the plant had gone silent
    /// without its end marker (`true`): the log then holds all the plant produced.
    pub const PLANT_WENT_SILENT: &str = "plant_went_silent";
}

/// Everything logged about one cycle k: produced alike by the in-process runner and the logger
/// process.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoggedCycle {
    pub sample: PlantSample,
    pub actuation: Actuation,
    /// The controller's output for this sample; None when it never reached the logger.
    pub command: Option<LoggedCommandOutput>,
    /// CLOCK_MONOTONIC stamps of the IPC loop; simulated-time stamps for in-process runs.
    pub stamps: CycleStamps,
    /// The timing machine's verdict on the cycle.
    pub verdict: CycleVerdict,
}

/// A command as logged: the output and the controller's flags.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoggedCommandOutput {
    pub output: ControllerOutput,
    /// `crate::wire::command_flags` bits.
    pub flags: u32,
}

impl LoggedCommandOutput {
    /// The command as the controller process publishes it (a non-finite τ becomes a flagged
    /// zero): the in-process runner logs exactly this, so its logs read like a loop's.
    pub fn published(output: &ControllerOutput) -> Self {
        let message = crate::wire::CommandMsg::from_output(0, output);
        Self {
            output: message.output(),
            flags: message.flags,
        }
    }
}

/// What the log records about the run before it starts.
#[derive(Debug, Clone)]
pub struct RunMetadata {
    /// The resolved configuration; its TOML goes into the `config` record and its period,
    /// arm and log settings drive the writer.
    pub config: crate::config::Config,
    /// Free-form machine description (`machine` record); see [`machine_description`].
    pub machine: BTreeMap<String, String>,
    /// Per-process real-time outcome, free-form (`rt` record), e.g. `plant.sched_fifo = "ok 80"`.
    pub rt: BTreeMap<String, String>,
    /// The load beside the run (`load` record, written only when not empty), see
    /// [`crate::platform::load::LoadDescription::to_metadata`].
    pub load: BTreeMap<String, String>,
    /// Wall-clock start of the run in seconds since the Unix epoch (the interval logs' base
    /// time).
    pub start_unix_s: f64,
}

impl RunMetadata {
    /// Metadata for `config` started now, with this machine's description and no RT outcome.
    pub fn new(config: &crate::config::Config) -> Self {
        let start_unix_s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0.0, |elapsed| elapsed.as_secs_f64());
        Self {
            config: config.clone(),
            machine: machine_description(),
            rt: BTreeMap::new(),
            load: BTreeMap::new(),
            start_unix_s,
        }
    }
}

/// The `build` record: crate version, git revision (from build.rs) and cargo profile.
pub fn build_description() -> BTreeMap<String, String> {
    BTreeMap::from([
        ("version".to_owned(), env!("CARGO_PKG_VERSION").to_owned()),
        (
            "git_revision".to_owned(),
            env!("ANPID_GIT_REVISION").to_owned(),
        ),
        ("profile".to_owned(), env!("ANPID_BUILD_PROFILE").to_owned()),
        (
            "physics_version".to_owned(),
            crate::model::arm::PHYSICS_VERSION.to_string(),
        ),
        (
            "controller_version".to_owned(),
            crate::model::control::CONTROLLER_VERSION.to_string(),
        ),
    ])
}

/// Opens a log for reading through the one input check ([`crate::config::input_file::open`]): a file
/// that cannot be opened is [`LogReadError::Io`], one that is not a regular file
/// [`LogReadError::NotAFile`].
fn open_input(path: &std::path::Path) -> Result<std::fs::File, LogReadError> {
    use crate::config::input_file::InputFileError;
    crate::config::input_file::open(path).map_err(|error| match error {
        InputFileError::Open { path, source } => LogReadError::Io { path, source },
        other => LogReadError::NotAFile(other),
    })
}

/// Host name, kernel, architecture, CPU model and count, as far as they can be read.
pub fn machine_description() -> BTreeMap<String, String> {
    let mut machine = BTreeMap::new();
    machine.insert("arch".to_owned(), std::env::consts::ARCH.to_owned());
    machine.insert("os".to_owned(), std::env::consts::OS.to_owned());
    if let Ok(cpus) = std::thread::available_parallelism() {
        machine.insert("cpus".to_owned(), cpus.to_string());
    }
    let read_trimmed = |path: &str| {
        std::fs::read_to_string(path)
            .ok()
            .map(|text| text.trim().to_owned())
    };
    if let Some(hostname) = read_trimmed("/proc/sys/kernel/hostname") {
        machine.insert("hostname".to_owned(), hostname);
    }
    if let Some(kernel) = read_trimmed("/proc/sys/kernel/osrelease") {
        machine.insert("kernel".to_owned(), kernel);
    }
    if let Some(model) = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|info| {
            info.lines()
                .find(|line| line.starts_with("model name"))
                .and_then(|line| line.split_once(':'))
                .map(|(_, model)| model.trim().to_owned())
        })
    {
        machine.insert("cpu_model".to_owned(), model);
    }
    machine
}

/// What the log records about the run at its end (`summary` metadata record). Numbers are
/// stored with Rust's shortest round-trip formatting, so they read back bit for bit.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RunSummary {
    /// The plant's plan: the configuration's cycle count.
    pub cycles_planned: u64,
    /// Cycles the plant completed, from its end marker (None: no end marker reached the log).
    pub cycles_completed: Option<u64>,
    /// Cycle records in the log.
    pub cycles_logged: u64,
    /// How the run ended: `completed`, or why the plant stopped early (`diverged`,
    /// `controller_lost`…); None when no end marker reached the log.
    pub plant_end: Option<summaries::LoggedEnd>,
    /// Sums of the logged verdict records.
    pub deadline_misses: u64,
    pub late_discarded: u64,
    pub late_applied: u64,
    pub skipped_ticks: u64,
    /// Cycles whose command never reached the logger.
    pub lost_commands: u64,
    pub tracking: Option<TrackingMetrics>,
    /// Plant state after the last cycle's integration.
    pub final_q: [f64; 2],
    pub final_dq: [f64; 2],
    /// Anything else the runner wants on record.
    pub extra: BTreeMap<String, String>,
}

impl RunSummary {
    /// The `summary` record's key-value pairs.
    pub fn to_metadata(&self) -> BTreeMap<String, String> {
        let mut map = self.extra.clone();
        map.insert("cycles_planned".into(), self.cycles_planned.to_string());
        if let Some(completed) = self.cycles_completed {
            map.insert("cycles_completed".into(), completed.to_string());
        }
        map.insert("cycles_logged".into(), self.cycles_logged.to_string());
        if let Some(end) = &self.plant_end {
            map.insert("plant_end".into(), end.name().to_owned());
        }
        map.insert("deadline_misses".into(), self.deadline_misses.to_string());
        map.insert("late_discarded".into(), self.late_discarded.to_string());
        map.insert("late_applied".into(), self.late_applied.to_string());
        map.insert("skipped_ticks".into(), self.skipped_ticks.to_string());
        map.insert("lost_commands".into(), self.lost_commands.to_string());
        map.insert("final_q".into(), format!("{:?}", self.final_q));
        map.insert("final_dq".into(), format!("{:?}", self.final_dq));
        if let Some(tracking) = &self.tracking {
            map.insert("ma_x".into(), format!("{:?}", tracking.x.ma));
            map.insert("ma_y".into(), format!("{:?}", tracking.y.ma));
            map.insert("rms_x".into(), format!("{:?}", tracking.x.rms));
            map.insert("rms_y".into(), format!("{:?}", tracking.y.rms));
            map.insert(
                "window_first_sample".into(),
                tracking.first_sample.to_string(),
            );
            map.insert(
                "window_last_sample".into(),
                tracking.last_sample.to_string(),
            );
            map.insert("window_samples".into(), tracking.samples.to_string());
        }
        map
    }
}

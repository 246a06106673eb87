//! Reading a log named on the command line: unusable files are bad input (exit 2).

use std::path::Path;

use anpid::model::errors::error_chain_sentence;

use anpid::analysis::replay::{ControllerChoice, SliceErrorOrRead, check_controller_source, slice};
use anpid::cli::{BadInput, check_input_file};
use anpid::log::{CycleRange, LogReadError, LogStream};

/// `--from-cycle A --to-cycle B`: a slice of the log.
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct SliceArgs {
    /// Start at this cycle (inclusive). Only the chunks from the nearest controller snapshot
    /// at or before it are read.
    #[arg(long, value_name = "A")]
    pub from_cycle: Option<u64>,
    /// End at this cycle (inclusive).
    #[arg(long, value_name = "B")]
    pub to_cycle: Option<u64>,
}

/// The log opened for streaming, or an error that names the file and the problem. A log that
/// does not exist, is a directory, cannot be opened or is not a valid anpid log (its embedded
/// configuration included, validated like any other) exits with code 2; an I/O error while
/// reading it, 1.
pub fn open_log_input(path: &Path) -> anyhow::Result<LogStream> {
    check_input_file(path, "log")?;
    LogStream::open(path).map_err(read_error)
}

/// The whole log in memory (the tools that need every record at once: an external replay, the
/// cyclictest histogram), with the errors of [`open_log_input`].
pub fn read_log_input(path: &Path) -> anyhow::Result<anpid::log::LogContents> {
    check_input_file(path, "log")?;
    anpid::log::read_log(path).map_err(read_error)
}

/// A read error met while streaming: a damaged log is bad input (exit 2), an I/O error is not.
pub fn read_error(error: LogReadError) -> anyhow::Error {
    match error {
        LogReadError::Io { .. } => anyhow::Error::new(error),
        other => anyhow::Error::new(BadInput(error_chain_sentence(&other))),
    }
}

/// The slice the arguments name, checked against the log (exit 2 when it names none).
pub fn slice_input(stream: &mut LogStream, args: &SliceArgs) -> anyhow::Result<CycleRange> {
    slice(stream, args.from_cycle, args.to_cycle).map_err(|error| match error {
        SliceErrorOrRead::Slice(error) => {
            anyhow::Error::new(BadInput(format!("{}: {error}", stream.path().display())))
        }
        SliceErrorOrRead::Read(error) => read_error(error),
    })
}

/// The rule of every tool that runs a built-in controller on a recorded run
/// ([`check_controller_source`]), for the tools that take only its timing (`sim --latency
/// trace:`, `budget --trace`): a log whose torques came from an external controller is refused
/// (exit 2) unless a built-in controller was named explicitly (`explicit`).
pub fn check_trace_controller(
    path: &Path,
    tool: &'static str,
    explicit: bool,
    remedy: &'static str,
) -> anyhow::Result<()> {
    let log = open_log_input(path)?;
    let choice = if explicit {
        ControllerChoice::Builtin
    } else {
        ControllerChoice::Logged
    };
    check_controller_source(path, &log.config, tool, choice, remedy)
        .map_err(|e| anyhow::Error::new(BadInput::of(&e)))
}

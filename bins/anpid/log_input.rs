//! Reading a log named on the command line: unusable files are bad input (exit 2).

use std::path::Path;

use anpid::cli::{BadInput, check_input_file, error_chain_sentence};
use anpid::log::{LogContents, LogReadError, read_log};

/// The log, or an error that names the file and the problem. A log that does not exist, is a
/// directory, cannot be opened or is not a valid anpid log (its embedded configuration
/// included, validated like any other) exits with code 2; an I/O error while reading it, 1.
pub fn read_log_input(path: &Path) -> anyhow::Result<LogContents> {
    check_input_file(path, "log")?;
    read_log(path).map_err(|error| match error {
        LogReadError::Io { .. } => anyhow::Error::new(error),
        other => anyhow::Error::new(BadInput(error_chain_sentence(&other))),
    })
}

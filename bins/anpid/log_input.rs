//! Reading a log named on the command line: unusable files are bad input (exit 2).

use std::path::Path;

use anpid::cli::BadInput;
use anpid::log::{LogContents, LogReadError, read_log};

/// The log, or an error that names the file and the problem. Files that are not readable
/// anpid logs exit with code 2; I/O errors with 1.
pub fn read_log_input(path: &Path) -> anyhow::Result<LogContents> {
    read_log(path).map_err(|error| match error {
        LogReadError::Io { .. } => anyhow::Error::new(error),
        other => anyhow::Error::new(BadInput(other.to_string())),
    })
}

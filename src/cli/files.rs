//! The checks of the files a command line names, made before anything is created: an input
//! is a regular file this process can read, an output can be created, and no output is the
//! same file as an input or as another output. Each failure is [`BadInput`] (exit code 2), or
//! a [`LaunchRefusal`] for a configuration that cannot run as processes (exit code 2 as well).

use std::path::PathBuf;

/// A command-line value rejected before anything ran (exit code 2).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct BadInput(pub String);

impl BadInput {
    /// `error` refused as input: its sentence with every cause (`to_string` alone would drop
    /// them, e.g. why a file could not be opened).
    pub fn of(error: &dyn std::error::Error) -> Self {
        Self(crate::model::errors::error_chain_sentence(error))
    }
}

/// Checks that `path`, named on the command line as `what` (e.g. "log"), is a regular file this
/// process can open for reading ([`crate::config::input_file::open`], the check every reader of an
/// input makes): a missing file, a directory, a FIFO, a device, a /proc file or a refused
/// permission is bad input (exit code 2), unlike an I/O error while reading it later (exit
/// code 1).
pub fn check_input_file(path: &std::path::Path, what: &str) -> Result<(), BadInput> {
    use crate::config::input_file::InputFileError;
    let shown = path.display();
    crate::config::input_file::open(path)
        .map(drop)
        .map_err(|error| {
            BadInput(match &error {
                InputFileError::Open { source, .. } => match source.kind() {
                    std::io::ErrorKind::NotFound => format!("{what} {shown} does not exist"),
                    std::io::ErrorKind::PermissionDenied => {
                        format!("{what} {shown} is not readable: permission denied")
                    }
                    _ => format!("cannot open {what} {shown}: {source}"),
                },
                other => format!("{what} {other}"),
            })
        })
}

/// Checks, before anything is created, that `path` (named on the command line as `what`) can
/// be a new file: not a directory, in a directory that exists. A command that writes several
/// outputs checks them all first, so that a bad one does not leave another truncated.
pub fn check_output_file(path: &std::path::Path, what: &str) -> Result<(), BadInput> {
    let shown = path.display();
    if path.is_dir() {
        return Err(BadInput(format!(
            "{what} {shown} is a directory, not a file"
        )));
    }
    let parent = path
        .parent()
        .filter(|parent| !parent.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."));
    if !parent.is_dir() {
        let why = if parent.exists() {
            "is not a directory"
        } else {
            "does not exist"
        };
        return Err(BadInput(format!(
            "{what} {shown}: {} {why}",
            parent.display()
        )));
    }
    Ok(())
}

/// Checks, before anything is created, that `path` (named on the command line as `what`) can
/// hold new files: an existing directory, or a path whose missing directories are created, as
/// `mkdir -p` does, under a directory this process may write. A file on the way is bad input.
pub fn check_output_dir(path: &std::path::Path, what: &str) -> Result<(), BadInput> {
    let shown = path.display();
    // The path itself, else its nearest ancestor that exists.
    let mut existing = path;
    let metadata = loop {
        match std::fs::metadata(existing) {
            Ok(metadata) => break Some(metadata),
            Err(error)
                if matches!(
                    error.kind(),
                    std::io::ErrorKind::NotFound | std::io::ErrorKind::NotADirectory
                ) =>
            {
                match existing.parent() {
                    Some(parent) if !parent.as_os_str().is_empty() => existing = parent,
                    // A relative path: created in the working directory.
                    _ => break None,
                }
            }
            Err(error) => return Err(BadInput(format!("cannot access {what} {shown}: {error}"))),
        }
    };
    let existing = match metadata {
        Some(metadata) if !metadata.is_dir() => {
            let kind = if metadata.is_file() {
                "is a file, not a directory"
            } else {
                "is not a directory"
            };
            return Err(BadInput(if existing == path {
                format!("{what} {shown} {kind}")
            } else {
                format!("{what} {shown}: {} {kind}", existing.display())
            }));
        }
        Some(_) => existing,
        None => std::path::Path::new("."),
    };
    use std::os::unix::ffi::OsStrExt as _;
    if let Ok(name) = std::ffi::CString::new(existing.as_os_str().as_bytes()) {
        use rustix::fs::Access;
        if let Err(errno) = rustix::fs::access(name.as_c_str(), Access::WRITE_OK | Access::EXEC_OK)
        {
            let error = std::io::Error::from(errno);
            return Err(BadInput(if existing == path {
                format!("{what} {shown} is not writable: {error}")
            } else {
                format!(
                    "{what} {shown}: cannot create it in {}: {error}",
                    existing.display()
                )
            }));
        }
    }
    Ok(())
}

/// What a path names on disk, to tell whether two paths of a command line are one file.
#[derive(Debug, Clone, PartialEq, Eq)]
enum FileIdentity {
    /// An existing regular file: its device and inode, which every path to it shares (a
    /// symlink, a hard link, `/proc/self/fd/N`), and its canonical path.
    Existing {
        dev: u64,
        ino: u64,
        canonical: Option<PathBuf>,
    },
    /// A file not created yet: where creating it would put it (the canonical parent directory
    /// joined with the name, after following a dangling symlink).
    New(PathBuf),
    /// A directory, a device, a FIFO or a path that cannot be resolved: nothing to compare
    /// (writing `/dev/null` twice destroys nothing; the other checks name the rest).
    Other,
}

impl FileIdentity {
    fn of(path: &std::path::Path) -> Self {
        use std::os::unix::fs::MetadataExt as _;
        match std::fs::metadata(path) {
            Ok(metadata) if metadata.is_file() => Self::Existing {
                dev: metadata.dev(),
                ino: metadata.ino(),
                canonical: std::fs::canonicalize(path).ok(),
            },
            Ok(_) => Self::Other,
            Err(error) if error.kind() == std::io::ErrorKind::NotFound => {
                creation_target(path).map_or(Self::Other, Self::New)
            }
            Err(_) => Self::Other,
        }
    }

    fn same_as(&self, other: &Self) -> bool {
        match (self, other) {
            (
                Self::Existing {
                    dev,
                    ino,
                    canonical,
                    ..
                },
                Self::Existing {
                    dev: other_dev,
                    ino: other_ino,
                    canonical: other_canonical,
                },
            ) => {
                (dev, ino) == (other_dev, other_ino)
                    || canonical.is_some() && canonical == other_canonical
            }
            (Self::New(a), Self::New(b)) => a == b,
            (Self::New(new), Self::Existing { canonical, .. })
            | (Self::Existing { canonical, .. }, Self::New(new)) => canonical.as_ref() == Some(new),
            (Self::Other, _) | (_, Self::Other) => false,
        }
    }
}

/// Where creating the missing file `path` would put it: the canonical parent joined with the
/// name, after following symlinks that dangle (creating through one creates its target).
fn creation_target(path: &std::path::Path) -> Option<PathBuf> {
    let mut path = path.to_owned();
    // As many links as the kernel follows (MAXSYMLINKS).
    for _ in 0..40 {
        match std::fs::symlink_metadata(&path) {
            Ok(metadata) if metadata.file_type().is_symlink() => {
                let target = std::fs::read_link(&path).ok()?;
                // A relative target is relative to the link's directory; an absolute one
                // replaces the path.
                path = match path.parent() {
                    Some(parent) => parent.join(target),
                    None => target,
                };
            }
            _ => break,
        }
    }
    let name = path.file_name()?;
    let parent = path
        .parent()
        .filter(|parent| !parent.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."));
    Some(std::fs::canonicalize(parent).ok()?.join(name))
}

/// Refuses, before anything is created, an output that is the same file as one of the inputs
/// or as another output, by any path: a symlink, a hard link, `./x` for `x`, or a dangling
/// symlink to another output. `inputs` and `outputs` pair each path, if given, with how the
/// messages name it (e.g. `("the trace log", path)`, `("--mcap", path)`). Existing files
/// compare by device and inode and by canonical path; a file not created yet by its canonical
/// parent and name. The one comparison of every command that writes files.
pub fn check_distinct_files(
    inputs: &[(&str, Option<&std::path::Path>)],
    outputs: &[(&str, Option<&std::path::Path>)],
) -> Result<(), BadInput> {
    let identify =
        |files: &[(&str, Option<&std::path::Path>)]| -> Vec<(String, PathBuf, FileIdentity)> {
            files
                .iter()
                .filter_map(|&(what, path)| {
                    let path = path?;
                    Some((what.to_owned(), path.to_owned(), FileIdentity::of(path)))
                })
                .collect()
        };
    let (inputs, outputs) = (identify(inputs), identify(outputs));
    for (index, (what, path, identity)) in outputs.iter().enumerate() {
        if let Some((input_what, input, _)) = inputs.iter().find(|(_, _, i)| i.same_as(identity)) {
            return Err(BadInput(format!(
                "{what} {} is the same file as {input_what} {}: writing it would destroy \
                 {input_what}, so nothing was written; name another output file",
                path.display(),
                input.display()
            )));
        }
        if let Some((other_what, other, _)) = outputs[..index]
            .iter()
            .find(|(_, _, other)| other.same_as(identity))
        {
            return Err(BadInput(format!(
                "{other_what} {} and {what} {} are the same file: both would be written into \
                 it, so nothing was written; name two different files",
                other.display(),
                path.display()
            )));
        }
    }
    Ok(())
}

/// Why a configuration cannot run as processes ([`check_launchable`]): input rejected before
/// anything started (exit code 2).
#[derive(Debug, thiserror::Error)]
pub enum LaunchRefusal {
    /// Not a real-time loop, or a layout of the processes that cannot make progress.
    #[error(transparent)]
    RealTime(#[from] crate::config::ConfigError),
    /// The live view could not listen on `log.live_addr` (taken, or not this machine's).
    #[error("log.live_addr: {source}{}", cause_of(source))]
    LiveAddress {
        #[source]
        source: crate::tools::live::LiveStartError,
    },
}

/// `: CAUSE` of an error with a source, else nothing.
fn cause_of(error: &dyn std::error::Error) -> String {
    error
        .source()
        .map_or(String::new(), |source| format!(": {source}"))
}

/// Checks, before anything starts, that `config` can run as processes: a layout that can make
/// progress, and a live view's address free to listen on.
pub fn check_launchable(config: &crate::config::Config) -> Result<(), LaunchRefusal> {
    config.check_real_time()?;
    if config.log.live {
        crate::tools::live::check_address(config.log.live_addr)
            .map_err(|source| LaunchRefusal::LiveAddress { source })?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn input_files_that_cannot_be_read_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.mcap");
        let error = check_input_file(&missing, "log").unwrap_err().to_string();
        assert_eq!(error, format!("log {} does not exist", missing.display()));
        let error = check_input_file(dir.path(), "log").unwrap_err().to_string();
        assert!(error.ends_with("is a directory, not a file"), "{error}");
        let file = dir.path().join("present");
        std::fs::write(&file, b"x").unwrap();
        check_input_file(&file, "log").unwrap();
    }
}

//! Command-line pieces shared by every binary (`#[path]`-included by each): the configuration
//! and process options, how an error is printed, and the exit codes.

use std::path::PathBuf;
use std::process::ExitCode;

use anpid::config::{Config, ConfigError};
use anpid::model::control::ControllerKind;
use anpid::model::errors::error_sentence;
use anpid::process::ProcessOptions;

/// Exit code for a configuration or command-line value that was rejected before anything ran.
pub const EXIT_BAD_INPUT: u8 = anpid::analysis::run_report::exit_code::BAD_INPUT;
/// Exit code for a run that started and failed.
pub const EXIT_FAILURE: u8 = anpid::analysis::run_report::exit_code::FAILED;

/// `--config`, `--controller` and `--set`, the same for every binary.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConfigArgs {
    /// TOML configuration file [default: the built-in config/default.toml].
    #[arg(long, short = 'c', value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Controller to run: cpid, apid, anpid, ct, anpid_ff or anpid_plus (overrides
    /// run.controller).
    #[arg(long, value_name = "KIND")]
    pub controller: Option<ControllerKind>,
    /// Override any configuration key, e.g. --set arm.l1=0.25 (repeatable).
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    pub overrides: Vec<String>,
}

impl ConfigArgs {
    /// The overrides in the order they apply: `--set` first, then the dedicated options.
    pub fn all_overrides(&self, extra: &[String]) -> Vec<String> {
        let mut all = self.overrides.clone();
        if let Some(kind) = self.controller {
            all.push(format!("run.controller={kind}"));
        }
        all.extend_from_slice(extra);
        all
    }

    pub fn load(&self, extra: &[String]) -> Result<Config, ConfigError> {
        Config::load(self.config.as_deref(), &self.all_overrides(extra))
    }
}

/// Whether the error rejects the input (exit code 2) rather than reporting a failed run.
pub fn is_bad_input(error: &anyhow::Error) -> bool {
    error.chain().any(|cause| {
        cause.downcast_ref::<ConfigError>().is_some()
            || cause.downcast_ref::<BadInput>().is_some()
            || cause.downcast_ref::<anpid::ipc::BadRunIdError>().is_some()
            || cause
                .downcast_ref::<anpid::analysis::gate::GateFileError>()
                .is_some()
            || cause
                .downcast_ref::<anpid::platform::load::LoadError>()
                .is_some_and(anpid::platform::load::LoadError::is_bad_input)
    })
}

/// Prints an error with its causes, as one line, and picks the exit code: 2 when the input was
/// rejected.
pub fn report_error(program: &str, error: &anyhow::Error) -> ExitCode {
    eprintln!("{program}: error: {}", error_sentence(error.chain()));
    ExitCode::from(if is_bad_input(error) {
        EXIT_BAD_INPUT
    } else {
        EXIT_FAILURE
    })
}

/// The exit code of a binary's body: its own on success, else the error reported by
/// [`report_error`].
pub fn exit_code(program: &str, result: anyhow::Result<ExitCode>) -> ExitCode {
    result.unwrap_or_else(|error| report_error(program, &error))
}

/// Lets a closed output pipe (`anpid report LOG | head`) end the process quietly, as it does
/// for other command-line tools, instead of panicking inside `println!`.
pub fn default_sigpipe() {
    // SAFETY: resetting a signal disposition to its default has no preconditions.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
}

/// A command-line value rejected before anything ran (exit code 2).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct BadInput(pub String);

/// Checks that `path`, named on the command line as `what` (e.g. "log"), is a regular file this
/// process can open for reading ([`anpid::config::input_file::open`], the check every reader of an
/// input makes): a missing file, a directory, a FIFO, a device, a /proc file or a refused
/// permission is bad input (exit code 2), unlike an I/O error while reading it later (exit
/// code 1).
pub fn check_input_file(path: &std::path::Path, what: &str) -> Result<(), BadInput> {
    use anpid::config::input_file::InputFileError;
    let shown = path.display();
    anpid::config::input_file::open(path)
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
        // SAFETY: `name` is a NUL-terminated string that outlives the call.
        if unsafe { libc::access(name.as_ptr(), libc::W_OK | libc::X_OK) } != 0 {
            let error = std::io::Error::last_os_error();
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

/// Options every loop process takes besides the configuration.
#[derive(Debug, Clone, clap::Args)]
pub struct ProcessArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Run id shared by the three processes of one run: it names the iceoryx2 domain and
    /// services, so runs with different ids never meet.
    #[arg(long, value_name = "ID", default_value = anpid::process::DEFAULT_RUN_ID)]
    pub run_id: String,
    /// Directory for this process's JSON summary (the launcher reads it).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

impl ProcessArgs {
    /// The library's options of the process (the dedicated options become overrides).
    pub fn options(&self) -> ProcessOptions {
        ProcessOptions {
            run_id: self.run_id.clone(),
            config: self.config.config.clone(),
            overrides: self.config.all_overrides(&[]),
            out: self.out.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn root() -> std::io::Error {
        std::io::Error::from_raw_os_error(21)
    }

    #[test]
    fn an_anyhow_chain_is_one_line() {
        let error = anyhow::Error::new(root()).context("while replaying");
        assert_eq!(
            error_sentence(error.chain()),
            format!("while replaying: {}", root())
        );
        let multi_line = anyhow::anyhow!("first line\n  second line\n");
        assert_eq!(error_sentence(multi_line.chain()), "first line second line");
    }

    #[test]
    fn input_errors_exit_2_and_run_errors_1() {
        let config = Config::from_text("x.toml", "", &["arm.l1=-1".into()]).unwrap_err();
        assert!(is_bad_input(&anyhow::Error::new(config).context("loading")));
        assert!(is_bad_input(&anyhow::Error::new(BadInput("--rate".into()))));
        let run_id = ProcessOptions {
            run_id: "a/b".into(),
            ..ProcessOptions::default()
        };
        assert!(is_bad_input(&anyhow::Error::new(
            run_id.names().unwrap_err()
        )));
        assert!(!is_bad_input(&anyhow::Error::new(root())));
    }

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

    #[test]
    fn the_process_options_are_the_librarys() {
        use clap::Parser as _;
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            args: ProcessArgs,
        }
        let cli = Cli::parse_from([
            "p",
            "--run-id",
            "r1",
            "-c",
            "f.toml",
            "--set",
            "a.b=1",
            "--controller",
            "ct",
        ]);
        let expected = ProcessOptions {
            run_id: "r1".into(),
            config: Some("f.toml".into()),
            overrides: vec!["a.b=1".into(), "run.controller=ct".into()],
            out: None,
        };
        assert_eq!(cli.args.options(), expected);
        assert_eq!(
            Cli::parse_from(["p"]).args.options(),
            ProcessOptions::default()
        );
    }
}

//! What a loop process (plant, controller, logger) is told when it starts: which run, which
//! configuration, where its summary goes. The binaries fill it from their command line; a
//! controller binary of your own reads it from the arguments `anpid run --controller-cmd`
//! appends ([`ProcessOptions::from_args`]).

use std::ffi::OsString;
use std::path::PathBuf;

use crate::config::{Config, ConfigError};
use crate::ipc::{BadRunIdError, RunNames};

/// The run id of a process started by hand without `--run-id`.
pub const DEFAULT_RUN_ID: &str = "manual";

/// The options of one loop process besides its role.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ProcessOptions {
    /// Run id shared by the three processes of one run: it names the iceoryx2 domain and
    /// services, so runs with different ids never meet.
    pub run_id: String,
    /// TOML configuration file; `None`: the built-in config/default.toml.
    pub config: Option<PathBuf>,
    /// `SECTION.KEY=VALUE` overrides, applied over the file in order.
    pub overrides: Vec<String>,
    /// Directory for this process's JSON summary (the launcher reads it from its pipe besides).
    pub out: Option<PathBuf>,
}

impl Default for ProcessOptions {
    fn default() -> Self {
        Self {
            run_id: DEFAULT_RUN_ID.to_owned(),
            config: None,
            overrides: Vec::new(),
            out: None,
        }
    }
}

/// An argument [`ProcessOptions::from_args`] cannot take.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ProcessArgsError {
    #[error("{0} needs a value")]
    MissingValue(String),
    #[error("the value of {0} is not valid UTF-8")]
    NotUtf8(String),
    #[error(
        "unexpected argument `{0}`: a controller process takes --run-id ID, --config FILE, \
         --set SECTION.KEY=VALUE, --out DIR (and the launcher's --service-prefix, \
         --iceoryx-prefix, --iceoryx-root)"
    )]
    Unexpected(String),
}

impl ProcessOptions {
    /// The options from a process's arguments (without the program name): `--run-id ID`,
    /// `--config FILE`, `--set SECTION.KEY=VALUE` (repeatable), `--out DIR`, each also as
    /// `--name=value`. The launcher's `--service-prefix`, `--iceoryx-prefix` and
    /// `--iceoryx-root` (docs/controller-contract.md §1) are accepted and ignored: the library
    /// derives the same names and domain from the run id.
    pub fn from_args<I, T>(args: I) -> Result<Self, ProcessArgsError>
    where
        I: IntoIterator<Item = T>,
        T: Into<OsString>,
    {
        let mut options = Self::default();
        let mut args = args.into_iter().map(Into::into);
        while let Some(arg) = args.next() {
            let (name, inline) = match arg.to_str().and_then(|text| text.split_once('=')) {
                Some((name, value)) if name.starts_with("--") => {
                    (name.to_owned(), Some(OsString::from(value)))
                }
                _ => (arg.to_string_lossy().into_owned(), None),
            };
            let value = inline
                .or_else(|| args.next())
                .ok_or_else(|| ProcessArgsError::MissingValue(name.clone()));
            let text = |value: OsString| {
                value
                    .into_string()
                    .map_err(|_| ProcessArgsError::NotUtf8(name.clone()))
            };
            match name.as_str() {
                "--run-id" => options.run_id = text(value?)?,
                "--config" => options.config = Some(value?.into()),
                "--set" => options.overrides.push(text(value?)?),
                "--out" => options.out = Some(value?.into()),
                "--service-prefix" | "--iceoryx-prefix" | "--iceoryx-root" => {
                    value?;
                }
                _ => return Err(ProcessArgsError::Unexpected(name)),
            }
        }
        Ok(options)
    }

    /// The configuration: the file (or the built-in one) with the overrides.
    pub fn load_config(&self) -> Result<Config, ConfigError> {
        Config::load(self.config.as_deref(), &self.overrides)
    }

    /// The run's service names and domain.
    pub fn names(&self) -> Result<RunNames, BadRunIdError> {
        RunNames::new(&self.run_id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_launchers_arguments_parse_and_its_prefixes_are_ignored() {
        let options = ProcessOptions::from_args([
            "--run-id",
            "r1",
            "--config",
            "/tmp/run/config.toml",
            "--service-prefix",
            "anpid/r1/",
            "--iceoryx-prefix=x",
            "--iceoryx-root",
            "/tmp/iox/",
            "--set",
            "arm.l1=0.25",
            "--set=run.duration_s=1",
            "--out",
            "/tmp/out",
        ])
        .unwrap();
        assert_eq!(
            options,
            ProcessOptions {
                run_id: "r1".into(),
                config: Some("/tmp/run/config.toml".into()),
                overrides: vec!["arm.l1=0.25".into(), "run.duration_s=1".into()],
                out: Some("/tmp/out".into()),
            }
        );
        assert_eq!(
            ProcessOptions::from_args(Vec::<String>::new()).unwrap(),
            ProcessOptions::default()
        );
    }

    #[test]
    fn a_wrong_argument_is_named() {
        assert_eq!(
            ProcessOptions::from_args(["--run-id"]),
            Err(ProcessArgsError::MissingValue("--run-id".into()))
        );
        assert_eq!(
            ProcessOptions::from_args(["--rate", "10"]),
            Err(ProcessArgsError::Unexpected("--rate".into()))
        );
        assert_eq!(
            ProcessOptions::from_args(["cfg.toml"]),
            Err(ProcessArgsError::Unexpected("cfg.toml".into()))
        );
        let bad = std::os::unix::ffi::OsStringExt::from_vec(vec![b'r', 0xff]);
        assert_eq!(
            ProcessOptions::from_args([OsString::from("--run-id"), bad]),
            Err(ProcessArgsError::NotUtf8("--run-id".into()))
        );
    }
}

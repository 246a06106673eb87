//! Command-line pieces shared by every binary: configuration options and exit codes.

use std::path::PathBuf;
use std::process::ExitCode;

use crate::config::{Config, ConfigError};
use crate::control::ControllerKind;

/// Exit code for a configuration or command-line value that was rejected before anything ran.
pub const EXIT_BAD_INPUT: u8 = 2;
/// Exit code for a run that started and failed.
pub const EXIT_FAILURE: u8 = 1;

/// `--config`, `--controller` and `--set`, the same for every binary.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConfigArgs {
    /// TOML configuration file [default: the built-in config/default.toml].
    #[arg(long, short = 'c', value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Controller to run: cpid, apid or anpid (overrides run.controller).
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

/// Prints an error with its causes and picks the exit code: 2 when the input was rejected.
pub fn report_error(program: &str, error: &anyhow::Error) -> ExitCode {
    eprintln!("{program}: error: {error:#}");
    let bad_input = error.chain().any(|cause| {
        cause.downcast_ref::<ConfigError>().is_some() || cause.downcast_ref::<BadInput>().is_some()
    });
    ExitCode::from(if bad_input {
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

/// Options every loop process takes besides the configuration.
#[derive(Debug, Clone, clap::Args)]
pub struct ProcessArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Run id shared by the three processes of one run: it names the iceoryx2 domain and
    /// services, so runs with different ids never meet.
    #[arg(long, value_name = "ID", default_value = "manual")]
    pub run_id: String,
    /// Directory for this process's JSON summary (the launcher reads it).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

impl ProcessArgs {
    pub fn names(&self) -> Result<crate::ipc::RunNames, BadInput> {
        crate::ipc::RunNames::new(&self.run_id).map_err(|e| BadInput(e.to_string()))
    }
}

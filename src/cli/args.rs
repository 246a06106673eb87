//! The options every binary shares: the configuration (`--config`, `--controller`, `--set`)
//! and the options of a loop process, which become the library's [`ProcessOptions`].

use std::path::PathBuf;

use crate::config::{Config, ConfigError};
use crate::model::control::ControllerKind;
use crate::process::ProcessOptions;

use super::files::BadInput;

/// `--config`, `--controller` and `--set`, the same for every binary.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConfigArgs {
    /// TOML configuration file [default: the built-in config/default.toml].
    #[arg(long, short = 'c', value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Controller to run: cpid, apid, anpid, ct, anpid_ff, anpid_plus or anpid_link (overrides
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

    /// Whether the user chose `section.key` (in the config file or with `--set`), rather
    /// than leaving it to its default: for defaults that depend on other options (`loop.late`
    /// with `--controller-at`). A file that cannot be read chose nothing here; loading it
    /// names its error.
    pub fn chooses(&self, section: &str, key: &str) -> bool {
        let dotted = format!("{section}.{key}");
        let by_set = self.overrides.iter().any(|o| {
            o.split_once('=')
                .is_some_and(|(name, _)| name.trim() == dotted)
        });
        let in_file = self
            .config
            .as_deref()
            .and_then(|path| std::fs::read_to_string(path).ok())
            .and_then(|text| text.parse::<toml::Table>().ok())
            .is_some_and(|table| {
                table
                    .get(section)
                    .and_then(toml::Value::as_table)
                    .is_some_and(|section| section.contains_key(key))
            });
        by_set || in_file
    }
}

/// Options every loop process takes besides the configuration.
#[derive(Debug, Clone, clap::Args)]
pub struct ProcessArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Run id shared by the three processes of one run: it names the iceoryx2 domain and
    /// services, so runs with different ids never meet.
    #[arg(long, value_name = "ID", default_value = crate::process::DEFAULT_RUN_ID)]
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

/// The plant's options: the common ones and whether to wait for a logger.
#[derive(Debug, Clone, clap::Args)]
pub struct PlantArgs {
    #[command(flatten)]
    pub process: ProcessArgs,
    /// Start without waiting for a logger.
    #[arg(long)]
    pub no_logger: bool,
}

/// The loop options of `anpid run` (`--rate`, `--duration`, `--mode`, `--controller-cmd`,
/// `--live`): each stands for configuration keys (`--rate HZ` for `run.ts_s` and
/// `loop.paced`), so that the configuration checks them as it checks `--set`.
#[derive(Debug, Clone, Default)]
pub struct LoopFlags {
    pub rate: Option<f64>,
    pub duration: Option<f64>,
    pub mode: Option<ModeArg>,
    pub controller_cmd: Option<String>,
    pub live: Option<std::net::SocketAddr>,
}

/// `--mode`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ModeArg {
    Lockstep,
    Deadline,
}

impl LoopFlags {
    /// The overrides these options stand for, in the order they apply.
    pub fn overrides(&self) -> Result<Vec<String>, BadInput> {
        let mut overrides = Vec::new();
        if let Some(rate) = self.rate {
            // The period 1/rate must be a valid run.ts_s.
            let ts = crate::config::ranges::RUN_TS_S;
            if rate != 0.0 && !ts.contains(1.0 / rate) {
                return Err(BadInput(format!(
                    "--rate {rate}: must be 0 (free-running) or a rate whose period is in {}, \
                 i.e. 1 to 1000000 Hz",
                    ts.describe()
                )));
            }
            if rate == 0.0 {
                overrides.push("loop.paced=false".into());
            } else {
                overrides.push("loop.paced=true".into());
                overrides.push(format!("run.ts_s={:e}", 1.0 / rate));
            }
        }
        if let Some(duration) = self.duration {
            if !duration.is_finite() || duration <= 0.0 {
                return Err(BadInput(format!(
                    "--duration {duration}: must be a positive number of seconds"
                )));
            }
            overrides.push(format!("run.duration_s={duration:e}"));
        }
        if let Some(mode) = self.mode {
            let mode = match mode {
                ModeArg::Lockstep => "lockstep",
                ModeArg::Deadline => "deadline",
            };
            overrides.push(format!("loop.mode=\"{mode}\""));
        }
        if let Some(command) = &self.controller_cmd {
            overrides.push(format!(
                "run.controller_cmd={}",
                toml::Value::String(command.clone())
            ));
        }
        if let Some(address) = self.live {
            overrides.push("log.live=true".into());
            overrides.push(format!("log.live_addr=\"{address}\""));
        }
        Ok(overrides)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_key_is_chosen_by_the_file_or_by_set_and_not_by_a_default() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("c.toml");
        std::fs::write(&file, "[loop]\nlate = \"discard\"\n").unwrap();
        let args = |config: Option<&std::path::Path>, set: &[&str]| ConfigArgs {
            config: config.map(Into::into),
            controller: None,
            overrides: set.iter().map(|s| (*s).to_owned()).collect(),
        };
        assert!(args(Some(&file), &[]).chooses("loop", "late"));
        assert!(!args(Some(&file), &[]).chooses("loop", "mode"));
        assert!(args(None, &[" loop.late =apply"]).chooses("loop", "late"));
        assert!(!args(None, &["loop.lateness=1"]).chooses("loop", "late"));
        assert!(!args(None, &[]).chooses("loop", "late"));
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

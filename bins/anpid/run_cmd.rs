//! `anpid run`: the three-process loop through the library's launcher, with a progress bar on a
//! terminal and the report printed at the end.

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

use anpid::cli::{ConfigArgs, LoopFlags, ModeArg, check_distinct_files, check_output_dir};
use anpid::ipc::{self, RunNames};
use anpid::platform::signals;
use anpid::process::{self, launcher, launcher::LaunchObserver};

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Loop rate in Hz (sets run.ts_s = 1/HZ); 0 runs free (lockstep, no pacing).
    #[arg(long, value_name = "HZ")]
    pub rate: Option<f64>,
    /// Run length in seconds of simulated time (sets run.duration_s).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// lockstep (wait for every torque) or deadline (fallback torque on a miss).
    #[arg(long, value_name = "MODE")]
    pub mode: Option<ModeArg>,
    /// Parent directory of the run directories.
    #[arg(long, value_name = "DIR", default_value = "runs")]
    pub out: PathBuf,
    /// Print the report as JSON (no progress bar).
    #[arg(long)]
    pub json: bool,
    /// Measure the machine's floor first and print the loop's percentiles beside it.
    #[arg(long)]
    pub baseline: bool,
    /// Serve the run live to Foxglove (WebSocket) on ADDR:PORT [default: 127.0.0.1:8765].
    #[arg(long, value_name = "ADDR:PORT", num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    pub live: Option<std::net::SocketAddr>,
    /// Start this shell command as the controller process instead of the built-in controller
    /// (a foreign controller speaking docs/controller-contract.md). It gets the run id, the
    /// config path and the service prefix as arguments and in the environment.
    #[arg(long, value_name = "CMD")]
    pub controller_cmd: Option<String>,
    /// Run the controller on another computer, at the `anpid controller-host` listening on
    /// ENDPOINT (PROTOCOL/ADDRESS:PORT, e.g. tcp/10.0.0.2:7447, or quic/… for TLS). Needs
    /// --secret-file.
    #[arg(long, value_name = "ENDPOINT", conflicts_with = "controller_cmd")]
    pub controller_at: Option<String>,
    /// The secret the controller host was started with (with --controller-at).
    #[arg(long, value_name = "FILE", requires = "controller_at")]
    pub secret_file: Option<PathBuf>,
    /// A Zenoh configuration (JSON5) for --controller-at, e.g. the certificates of quic/ (TLS
    /// 1.3, with mutual authentication).
    #[arg(long, value_name = "FILE", requires = "controller_at")]
    pub zenoh_config: Option<PathBuf>,
    #[command(flatten)]
    pub load: anpid::cli::LoadArgs,
    #[command(flatten)]
    pub gates: anpid::cli::GateArgs,
}

/// The progress bar on a terminal, drawn from the plant's progress channel once the plant's
/// services exist.
struct ProgressDisplay {
    enabled: bool,
    feed: Option<launcher::ProgressFeed>,
}

impl LaunchObserver for ProgressDisplay {
    fn running(&mut self, names: &RunNames, planned_cycles: u64) {
        if !self.enabled {
            return;
        }
        if self.feed.is_none() {
            self.feed = launcher::ProgressFeed::open(names);
        }
        if let Some(feed) = self.feed.as_mut() {
            print!("{}", feed.bar(planned_cycles));
            let _ = std::io::stdout().flush();
        }
    }
}

pub fn run(args: &RunArgs) -> anyhow::Result<ExitCode> {
    // From the start a Ctrl-C only asks: the launcher then ends the run in order, as
    // `interrupted`, with its report (even before any process started), instead of the
    // process dying with a half-made run directory.
    signals::install_termination_handler();
    let mut overrides = LoopFlags {
        rate: args.rate,
        duration: args.duration,
        mode: args.mode,
        controller_cmd: args.controller_cmd.clone(),
        live: args.live,
    }
    .overrides()?;
    let mut config = args.config.load(&overrides)?;
    if late_applies_by_default(args, &config) {
        overrides.push("loop.late=apply".into());
        config = args.config.load(&overrides)?;
    }
    let config = config.resolved();
    let secret = remote_secret(args, &config)?;
    // With --controller-at the controller process here is the link's end, placed as a
    // foreign controller is (the controller's placement is the host's).
    let mut launched = config.clone();
    if args.controller_at.is_some() {
        launched.run.controller_cmd = Some("anpid link-workstation".into());
    }
    anpid::cli::files::check_launchable(&launched)?;
    // Before anything is created: --out can hold the run directory (created, parents
    // included, when missing), and no output file is an input or another output.
    check_output_dir(&args.out, "--out")?;
    check_distinct_files(
        &[
            ("the config file", args.config.config.as_deref()),
            ("the gate file", args.gates.gate.as_deref()),
        ],
        &[
            ("--junit", args.gates.junit.as_deref()),
            ("--hist-cyclictest", args.gates.hist_cyclictest.as_deref()),
        ],
    )?;
    // Runs whose processes all died (kill -9, a crash) leave shared memory nothing else removes.
    let cleaned = ipc::remove_dead_runs().context("cannot clean up after dead runs")?;
    if !args.json && !cleaned.removed.is_empty() {
        println!(
            "removed the leftovers of {} dead runs",
            cleaned.removed.len()
        );
    }
    // Before anything runs: the gate file, the output files, stress-ng and its options.
    let mut outputs = args.gates.prepare(if args.baseline {
        Ok(())
    } else {
        Err("only `anpid run --baseline` measures")
    })?;
    args.load.check(&config)?;
    let (names, dir) = launcher::prepare(&args.out, &config)?;
    let config = match &secret {
        Some(secret) => match connect_remote(args, config, &names, &dir, secret) {
            Ok(config) => config,
            // A Ctrl-C while the host is asked: nothing ran, and the run directory is gone.
            Err(ref error)
                if let Some(interrupted @ anpid::process::remote::RemoteError::Interrupted) =
                    error.downcast_ref::<anpid::process::remote::RemoteError>() =>
            {
                let signal =
                    signals::termination_signal().unwrap_or(rustix::process::Signal::INT.as_raw());
                eprintln!("anpid: {interrupted}");
                return Ok(ExitCode::from(signals::interrupted_exit_code(signal)));
            }
            Err(error) => return Err(error),
        },
        None => config,
    };
    let load = args.load.start_for_run(
        &config,
        &dir,
        launcher::planned_duration(&config, args.baseline),
        &mut std::io::stderr(),
    )?;
    let baseline = if args.baseline {
        match anpid::process::baseline::measure_for_run(&config) {
            Ok(floor) => Some(floor),
            // A Ctrl-C reaches the floor's measuring child too; the load stops with `load`.
            Err(_) if signals::termination_requested() => {
                let signal =
                    signals::termination_signal().unwrap_or(rustix::process::Signal::INT.as_raw());
                eprintln!("anpid: interrupted while measuring the floor; nothing ran");
                return Ok(ExitCode::from(signals::interrupted_exit_code(signal)));
            }
            Err(error) => return Err(error.into()),
        }
    } else {
        None
    };

    if config.log.live && !args.json {
        println!(
            "live view: ws://{} (Foxglove: Open connection → Foxglove WebSocket)",
            config.log.live_addr
        );
    }
    let mut display = ProgressDisplay {
        enabled: !args.json && std::io::stdout().is_terminal(),
        feed: None,
    };
    let mut report = launcher::run(&config, &names, &dir, &mut display)?;
    let shown = display.feed.is_some();
    drop(display);
    if shown {
        println!();
    }
    report.baseline.clone_from(&baseline);
    let mut output_errors = Vec::new();
    if let Some(guard) = load {
        report.record_load(guard.stop());
    }
    if outputs.wants_histogram() {
        // The run's own log, whatever the run's status: what it holds is what it measured.
        let written = crate::log_input::read_log_input(&dir.join("run.mcap"))
            .and_then(|log| outputs.write_histogram(&log));
        if let Err(error) = written {
            output_errors.push(format!("--hist-cyclictest: {error:#}"));
        }
    }
    match outputs.evaluate(&anpid::analysis::gate::run_metrics(&report)) {
        Ok(Some(gates)) => report.record_gates(gates),
        Ok(None) => {}
        Err(error) => output_errors.push(format!("{error:#}")),
    }
    report.record_output_errors(&output_errors);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.closing_text(&config, &dir));
    }
    if let Some(gates) = &report.gates {
        crate::deploy::print_gates(gates, args.json);
    }
    for error in &output_errors {
        eprintln!("anpid: error: {error}");
    }
    // After the report is shown: on a full disk it still reached the user.
    if let Err(error) = launcher::write_report(&dir, &report) {
        eprintln!("anpid: error: {}", process::error_chain(&error));
        return Ok(ExitCode::from(report.exit_code.max(1)));
    }
    Ok(ExitCode::from(report.exit_code))
}

/// With `--controller-at`, `loop.late` defaults to `apply` in deadline mode (where torques act
/// from their arrival): over a network transport delay is the normal case. A choice in the
/// file or `--set` stands; lockstep has no late torques.
fn late_applies_by_default(args: &RunArgs, config: &anpid::config::Config) -> bool {
    args.controller_at.is_some()
        && !args.config.chooses("loop", "late")
        && config.loop_.resolved_actuation() == anpid::config::ActuationMode::AtArrival
}

/// The secret of `--controller-at` (checked before anything starts), or None for a run on
/// this machine.
fn remote_secret(
    args: &RunArgs,
    config: &anpid::config::Config,
) -> anyhow::Result<Option<anpid::link::auth::Secret>> {
    let bad = |text: String| anyhow::Error::new(anpid::cli::BadInput(text));
    match (&args.controller_at, &args.secret_file) {
        (None, _) if config.run.remote.is_some() => Err(bad(
            "the configuration's [run.remote] records where a past run's controller ran: give --controller-at ENDPOINT --secret-file FILE to run it on a controller host again, or remove the section"
                .into(),
        )),
        (None, _) => Ok(None),
        (Some(_), None) => Err(bad(
            "--controller-at needs --secret-file: a controller host serves only runs that hold its secret"
                .into(),
        )),
        (Some(endpoint), Some(file)) => {
            anpid::link::session::config(
                &anpid::link::session::Endpoint::Connect(endpoint.clone()),
                args.zenoh_config.as_deref(),
            )
            .map_err(|e| bad(anpid::model::errors::error_chain_sentence(&e)))?;
            anpid::link::auth::read_secret_file(file)
                .map(Some)
                .map_err(|e| bad(anpid::model::errors::error_chain_sentence(&e)))
        }
    }
}

/// The handshake with the controller host, before any process of the run starts: on
/// acceptance the configuration records where the controller runs (`[run.remote]`, in the
/// run directory's config.toml and so in the log); a refusal removes the run directory
/// again and is the one sentence the host printed too.
fn connect_remote(
    args: &RunArgs,
    mut config: anpid::config::Config,
    names: &RunNames,
    dir: &std::path::Path,
    secret: &anpid::link::auth::Secret,
) -> anyhow::Result<anpid::config::Config> {
    let (Some(endpoint), Some(secret_file)) = (&args.controller_at, &args.secret_file) else {
        return Ok(config);
    };
    // Absolute: the link's process reads them from the run's configuration.
    let absolute = |path: &std::path::Path| std::path::absolute(path).unwrap_or(path.to_owned());
    let secret_file = absolute(secret_file);
    let zenoh_file = args.zenoh_config.as_deref().map(absolute);
    let host = anpid::process::remote::HostAddress {
        endpoint,
        zenoh_file: zenoh_file.as_deref(),
        secret,
        secret_file: &secret_file,
    };
    let timeout = std::time::Duration::from_millis(config.loop_.connect_timeout_ms.max(3000));
    let accepted = anpid::process::remote::connect(
        &names.run_id,
        config.to_toml(),
        &host,
        timeout,
        &anpid::platform::clock::MonotonicClock,
        &anpid::platform::clock::TerminationSignal,
    );
    let remote = match accepted {
        Ok(remote) => remote,
        Err(error) => {
            let _ = std::fs::remove_dir_all(dir);
            return Err(match error {
                anpid::process::remote::RemoteError::Refused(refusal) => {
                    anyhow::Error::new(anpid::cli::BadInput(format!(
                        "the controller host at {endpoint} refused the run: {refusal}"
                    )))
                }
                other => anyhow::Error::new(other)
                    .context(format!("cannot reach the controller host at {endpoint}")),
            });
        }
    };
    if let Some(kind) = remote.host_controller_kind {
        config.run.controller = kind;
    }
    config.run.remote = Some(remote);
    let path = dir.join("config.toml");
    std::fs::write(&path, config.to_toml())
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(config)
}

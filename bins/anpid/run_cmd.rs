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
    let config = args
        .config
        .load(
            &LoopFlags {
                rate: args.rate,
                duration: args.duration,
                mode: args.mode,
                controller_cmd: args.controller_cmd.clone(),
                live: args.live,
            }
            .overrides()?,
        )?
        .resolved();
    anpid::cli::files::check_launchable(&config)?;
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
    // From here a Ctrl-C stops the run in order, and the load with it.
    signals::install_termination_handler();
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

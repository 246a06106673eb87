//! `anpid run`: the three-process loop through the library's launcher, with a progress bar on a
//! terminal and the report printed at the end.

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context;

use anpid::cli::{BadInput, ConfigArgs, check_distinct_files, check_output_dir};
use anpid::config::LoopMode;
use anpid::ipc::{self, RunNames, Services};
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
    pub load: crate::deploy::LoadArgs,
    #[command(flatten)]
    pub gates: crate::deploy::GateArgs,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ModeArg {
    Lockstep,
    Deadline,
}

/// The overrides that `--rate`, `--duration` and `--mode` stand for.
fn loop_overrides(args: &RunArgs) -> Result<Vec<String>, BadInput> {
    let mut overrides = Vec::new();
    if let Some(rate) = args.rate {
        // The period 1/rate must be a valid run.ts_s.
        let ts = anpid::config::ranges::RUN_TS_S;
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
    if let Some(duration) = args.duration {
        if !duration.is_finite() || duration <= 0.0 {
            return Err(BadInput(format!(
                "--duration {duration}: must be a positive number of seconds"
            )));
        }
        overrides.push(format!("run.duration_s={duration:e}"));
    }
    if let Some(mode) = args.mode {
        let mode = match mode {
            ModeArg::Lockstep => "lockstep",
            ModeArg::Deadline => "deadline",
        };
        overrides.push(format!("loop.mode=\"{mode}\""));
    }
    if let Some(command) = &args.controller_cmd {
        overrides.push(format!(
            "run.controller_cmd={}",
            toml::Value::String(command.clone())
        ));
    }
    if let Some(address) = args.live {
        overrides.push("log.live=true".into());
        overrides.push(format!("log.live_addr=\"{address}\""));
    }
    Ok(overrides)
}

/// Shows cycles, achieved rate and misses from the plant's progress channel, which drops what a
/// slow reader does not take, so the display never slows the loop.
struct Progress {
    _node: iceoryx2::node::Node<ipc::Ipc>,
    _services: Services,
    progress: iceoryx2::port::subscriber::Subscriber<ipc::Ipc, anpid::wire::ProgressMsg, ()>,
    planned: u64,
    last_draw: Instant,
    last_done: u64,
    latest: anpid::wire::ProgressMsg,
}

impl Progress {
    fn open(names: &RunNames, planned: u64) -> Option<Self> {
        let node = ipc::create_node(names, "launcher").ok()?;
        let services = Services::open(&node, names, Duration::from_millis(20)).ok()?;
        let progress = ipc::subscriber(&services.progress, 1).ok()?;
        Some(Self {
            _node: node,
            _services: services,
            progress,
            planned,
            last_draw: Instant::now(),
            last_done: 0,
            latest: anpid::wire::ProgressMsg::default(),
        })
    }

    fn show(&mut self) {
        while let Ok(Some(sample)) = self.progress.receive() {
            self.latest = *sample;
        }
        let done = self.latest.cycles_completed;
        // The rate over the last redraw interval: what the loop achieves now.
        let elapsed = self.last_draw.elapsed().as_secs_f64().max(1e-9);
        let rate = done.saturating_sub(self.last_done) as f64 / elapsed;
        self.last_draw = Instant::now();
        self.last_done = done;
        let width = 30usize;
        let filled = ((done as f64 / self.planned.max(1) as f64) * width as f64) as usize;
        let filled = filled.min(width);
        print!(
            "\r[{}{}] {}/{} cycles  {:.0} Hz  {} misses  {} skipped ticks ",
            "#".repeat(filled),
            " ".repeat(width - filled),
            done,
            self.planned,
            rate,
            self.latest.deadline_misses,
            self.latest.skipped_ticks
        );
        let _ = std::io::stdout().flush();
    }
}

impl LaunchObserver for ProgressDisplay {
    fn running(&mut self, names: &RunNames, planned_cycles: u64) {
        if !self.enabled {
            return;
        }
        if self.progress.is_none() {
            self.progress = Progress::open(names, planned_cycles);
        }
        if let Some(progress) = self.progress.as_mut() {
            progress.show();
        }
    }
}

/// The progress bar on a terminal, opened once the plant's services exist.
struct ProgressDisplay {
    enabled: bool,
    progress: Option<Progress>,
}

/// How long the load must last: the floor (`--baseline`), the loop, the connection and a
/// margin. stress-ng's own `--timeout` is a multiple of this, a safety net only.
fn planned_duration(config: &anpid::config::Config, baseline: bool) -> Duration {
    let loop_s = if config.loop_.paced {
        config.cycles() as f64 * config.run.ts_s
    } else {
        config.cycles() as f64 * 1e-4
    };
    let floor_s = if baseline { 10.0 } else { 0.0 };
    Duration::from_secs_f64(
        loop_s.min(1e7) + floor_s + config.loop_.connect_timeout_ms as f64 / 1e3 + 10.0,
    )
}

pub fn run(args: &RunArgs) -> anyhow::Result<ExitCode> {
    let config = args.config.load(&loop_overrides(args)?)?.resolved();
    config
        .check_real_time()
        .map_err(|e| BadInput(e.to_string()))?;
    if config.log.live {
        anpid::tools::live::check_address(config.log.live_addr).map_err(|error| {
            let cause =
                std::error::Error::source(&error).map_or(String::new(), |s| format!(": {s}"));
            BadInput(format!("log.live_addr: {error}{cause}"))
        })?;
    }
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
    let load = args
        .load
        .start(&config, &dir, planned_duration(&config, args.baseline))?;
    if let Some(guard) = &load {
        anpid::platform::load::write_run_description(&dir, guard.description())
            .with_context(|| format!("cannot write the load description into {}", dir.display()))?;
    }

    let baseline = if args.baseline {
        match anpid::process::baseline::measure_for_run(&config) {
            Ok(floor) => Some(floor),
            // A Ctrl-C reaches the floor's measuring child too; the load stops with `load`.
            Err(_) if signals::termination_requested() => {
                let signal = signals::termination_signal().unwrap_or(libc::SIGINT);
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
        progress: None,
    };
    let mut report = launcher::run(&config, &names, &dir, &mut display)?;
    let shown = display.progress.is_some();
    drop(display);
    if shown {
        println!();
    }
    if let Some(floor) = &baseline {
        report.baseline = Some(serde_json::to_value(floor)?);
    }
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
    if !output_errors.is_empty() {
        report.errors.extend(output_errors.iter().cloned());
        report.exit_code = report
            .exit_code
            .max(anpid::analysis::run_report::exit_code::FAILED);
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.render());
        if let Some(floor) = &baseline {
            print!(
                "{}",
                anpid::analysis::floor::compare_text(floor, &report.latency_us)
            );
        }
        println!("run directory: {}", dir.display());
        if config.loop_.mode == LoopMode::Deadline && report.deadline_misses > 0 {
            println!(
                "note: {} deadline misses ({:.4} % of cycles) used the `{:?}` fallback",
                report.deadline_misses,
                100.0 * report.deadline_misses as f64 / report.cycles_completed.max(1) as f64,
                config.loop_.fallback
            );
        }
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

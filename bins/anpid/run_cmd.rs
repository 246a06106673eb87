//! `anpid run`: the three-process loop through the library's launcher, with a progress bar on a
//! terminal and the report printed at the end.

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context;

use anpid::cli::{BadInput, ConfigArgs};
use anpid::config::LoopMode;
use anpid::ipc::{self, RunNames, Services};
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
    progress: iceoryx2::port::subscriber::Subscriber<ipc::Ipc, ipc::messages::ProgressMsg, ()>,
    planned: u64,
    last_draw: Instant,
    last_done: u64,
    latest: ipc::messages::ProgressMsg,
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
            latest: ipc::messages::ProgressMsg::default(),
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

pub fn run(args: &RunArgs) -> anyhow::Result<ExitCode> {
    let config = args.config.load(&loop_overrides(args)?)?.resolved();
    config
        .check_real_time()
        .map_err(|e| BadInput(e.to_string()))?;
    if config.log.live {
        anpid::log::live::check_address(config.log.live_addr).map_err(|error| {
            let cause =
                std::error::Error::source(&error).map_or(String::new(), |s| format!(": {s}"));
            BadInput(format!("log.live_addr: {error}{cause}"))
        })?;
    }
    // Runs whose processes all died (kill -9, a crash) leave shared memory nothing else removes.
    let cleaned = ipc::remove_dead_runs().context("cannot clean up after dead runs")?;
    if !args.json && !cleaned.removed.is_empty() {
        println!(
            "removed the leftovers of {} dead runs",
            cleaned.removed.len()
        );
    }
    let (names, dir) = launcher::prepare(&args.out, &config)?;

    let baseline = if args.baseline {
        Some(crate::baseline_cmd::measure(&config, &names)?)
    } else {
        None
    };

    process::install_termination_handler();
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
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.render());
        if let Some(floor) = &baseline {
            print!("{}", crate::baseline_cmd::render_ratios(floor, &report));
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
    // After the report is shown: on a full disk it still reached the user.
    if let Err(error) = launcher::write_report(&dir, &report) {
        eprintln!("anpid: error: {}", process::error_chain(&error));
        return Ok(ExitCode::from(report.exit_code.max(1)));
    }
    Ok(ExitCode::from(report.exit_code))
}

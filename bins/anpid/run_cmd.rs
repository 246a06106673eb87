//! `anpid run`: starts the plant, the controller and the logger as three processes, shows
//! progress, stops and reaps them, and writes the run report.

use std::fs::File;
use std::io::{IsTerminal, Write};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context;

use anpid::cli::{BadInput, ConfigArgs};
use anpid::config::LoopMode;
use anpid::ipc::{self, RunNames, Services};
use anpid::process;
use anpid::report::{RunReport, Summaries};
use anpid::rt::MachineSampler;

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
        if !rate.is_finite() || !(0.0..=1e6).contains(&rate) {
            return Err(BadInput(format!(
                "--rate {rate}: must be a number of Hz in 0..=1000000 (0 = free-running)"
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

struct Peer {
    name: &'static str,
    child: Child,
    status: Option<std::process::ExitStatus>,
}

/// Starts `anpid <name>`: the same executable, so the three processes are always of this very
/// build (the `anpid-<name>` binaries are the same code, for starting by hand).
fn spawn(name: &'static str, dir: &Path, run_id: &str) -> anyhow::Result<Peer> {
    let log = File::create(dir.join(format!("{name}.log")))
        .with_context(|| format!("cannot create {name}.log in {}", dir.display()))?;
    let exe = std::env::current_exe().context("cannot locate the anpid executable")?;
    let child = Command::new(exe)
        .arg(name)
        .arg("--config")
        .arg(dir.join("config.toml"))
        .args(["--run-id", run_id, "--out"])
        .arg(dir)
        .stdin(Stdio::null())
        // Their own process group: a Ctrl-C reaches only the launcher, which stops the run in
        // order (plant first) instead of every process at once.
        .process_group(0)
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .with_context(|| format!("cannot start the {name} process"))?;
    Ok(Peer {
        name,
        child,
        status: None,
    })
}

fn signal(peer: &Peer, signal: libc::c_int) {
    if peer.status.is_none() {
        // SAFETY: kill has no memory-safety preconditions; the pid is our own unreaped child.
        unsafe { libc::kill(peer.child.id() as libc::pid_t, signal) };
    }
}

fn read_summary<T: serde::de::DeserializeOwned>(dir: &Path, name: &str) -> Option<T> {
    let text = std::fs::read_to_string(dir.join(format!("{name}.json"))).ok()?;
    serde_json::from_str(&text).ok()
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

pub fn run(args: &RunArgs) -> anyhow::Result<ExitCode> {
    let config = args.config.load(&loop_overrides(args)?)?;
    if config.log.live {
        anpid::log::live::check_address(config.log.live_addr).map_err(|error| {
            let cause =
                std::error::Error::source(&error).map_or(String::new(), |s| format!(": {s}"));
            BadInput(format!("log.live_addr: {error}{cause}"))
        })?;
    }
    let names = RunNames::unique();
    let dir = args.out.join(format!(
        "{}-{}-{}",
        config.run.scenario, config.run.controller, names.run_id
    ));
    std::fs::create_dir_all(&dir)
        .with_context(|| format!("cannot create run directory {}", dir.display()))?;
    std::fs::write(dir.join("config.toml"), config.to_toml())
        .with_context(|| format!("cannot write {}", dir.join("config.toml").display()))?;

    let baseline = if args.baseline {
        Some(crate::baseline_cmd::measure(&config, &names)?)
    } else {
        None
    };

    process::install_termination_handler();
    let machine = MachineSampler::start();
    let show_progress = !args.json && std::io::stdout().is_terminal();
    if config.log.live && !args.json {
        println!(
            "live view: ws://{} (Foxglove: Open connection → Foxglove WebSocket)",
            config.log.live_addr
        );
    }
    let mut peers = vec![spawn("plant", &dir, &names.run_id)?];
    peers.push(spawn("controller", &dir, &names.run_id)?);
    peers.push(spawn("logger", &dir, &names.run_id)?);

    let paced_s = if config.loop_.paced {
        config.cycles() as f64 * config.run.ts_s
    } else {
        config.cycles() as f64 * 1e-4
    };
    let give_up = Duration::from_secs_f64(
        paced_s * 2.0 + config.loop_.connect_timeout_ms as f64 / 1e3 + 30.0,
    );
    let started = Instant::now();
    let mut progress: Option<Progress> = None;
    let mut errors = Vec::new();
    let mut stopping_since: Option<Instant> = None;
    let mut last_draw = Instant::now();
    while peers.iter().any(|p| p.status.is_none()) {
        for peer in peers.iter_mut().filter(|p| p.status.is_none()) {
            if let Some(status) = peer.child.try_wait()? {
                peer.status = Some(status);
                if !status.success() {
                    errors.push(format!("{} exited with {status}", peer.name));
                }
            }
        }
        let failed = peers.iter().any(|p| p.status.is_some_and(|s| !s.success()));
        let interrupted = process::termination_requested();
        let overdue = started.elapsed() >= give_up;
        if (failed || interrupted || overdue) && stopping_since.is_none() {
            if overdue {
                errors.push(format!(
                    "the run did not finish within {:.0} s",
                    give_up.as_secs_f64()
                ));
            }
            // The plant alone first: it ends the run with its end marker, which the controller
            // and the logger follow, so the log gets every cycle the plant completed.
            signal(&peers[0], libc::SIGTERM);
            stopping_since = Some(Instant::now());
        }
        let stopping_for = stopping_since.map(|since| since.elapsed());
        if stopping_for.is_some_and(|t| t >= Duration::from_secs(2)) {
            for peer in &peers {
                signal(peer, libc::SIGTERM);
            }
        }
        if stopping_for.is_some_and(|t| t >= Duration::from_secs(5)) {
            for peer in &peers {
                signal(peer, libc::SIGKILL);
            }
        }
        if show_progress && last_draw.elapsed() >= Duration::from_millis(200) {
            last_draw = Instant::now();
            if progress.is_none() {
                progress = Progress::open(&names, config.cycles());
            }
            if let Some(progress) = progress.as_mut() {
                progress.show();
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    drop(progress);
    if show_progress {
        println!();
    }
    // Every process is reaped: nothing of this run's domain is alive any more.
    if let Err(error) = ipc::remove_run_leftovers(&names) {
        errors.push(format!("cleaning up shared memory: {error}"));
    }
    let summaries = Summaries {
        plant: read_summary(&dir, "plant"),
        controller: read_summary(&dir, "controller"),
        logger: read_summary(&dir, "logger"),
    };
    let mut report =
        RunReport::assemble(&names.run_id, &config, &summaries, machine.finish(), errors);
    if let Some(floor) = &baseline {
        report.baseline = Some(serde_json::to_value(floor)?);
    }
    std::fs::write(
        dir.join("report.json"),
        serde_json::to_string_pretty(&report)?,
    )
    .with_context(|| format!("cannot write {}", dir.join("report.json").display()))?;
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
    Ok(if report.succeeded {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(anpid::cli::EXIT_FAILURE)
    })
}

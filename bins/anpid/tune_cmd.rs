//! `anpid tune`: measures the layouts this machine allows at a rate and writes the best as a
//! configuration. What to try, in which order, and how to rank is the library's
//! ([`anpid::tools::tune`]); this command makes the measurements it asks for: the ping-pong
//! floor of a pairing (`anpid baseline` in a child) and short real runs of the loop (the
//! launcher of `anpid run`).

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;

use anpid::analysis::run_report::{RunReport, exit_code};
use anpid::cli::{ConfigArgs, check_distinct_files, check_output_dir, check_output_file};
use anpid::config::Config;
use anpid::platform::latency::PercentileSummary;
use anpid::platform::{rt, signals};
use anpid::process::launcher;
use anpid::tools::tune::{self, Survey, TunePlan};

#[derive(Debug, clap::Args)]
pub struct TuneArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// The loop rate to tune for, in Hz.
    #[arg(long, value_name = "HZ")]
    pub rate: f64,
    /// Seconds of each real run of the loop.
    #[arg(long, value_name = "S", default_value_t = 5.0)]
    pub duration: f64,
    /// Seconds of each ping-pong floor measurement (timer and ping-pong each).
    #[arg(long, value_name = "S", default_value_t = 0.5)]
    pub floor_duration: f64,
    /// How many pairings (CPU and wait of plant and controller), best ping-pong p99 first, get
    /// real runs, besides the configuration's own.
    #[arg(long, value_name = "N", default_value_t = 3)]
    pub keep: usize,
    /// Write the winner as a configuration file (`anpid run --config FILE`).
    #[arg(long, value_name = "FILE")]
    pub write: Option<PathBuf>,
    /// Parent directory of the runs' directories.
    #[arg(long, value_name = "DIR", default_value = "runs/tune")]
    pub out: PathBuf,
    /// Also try the best layouts with the kernel's RT throttle lifted
    /// (sched_rt_runtime_us = -1, root only); the setting is restored afterwards.
    #[arg(long)]
    pub allow_rt_throttle_change: bool,
}

/// Restores `sched_rt_runtime_us` when dropped (also on an error or a Ctrl-C: the termination
/// handler turns those into a normal return).
struct ThrottleGuard {
    original: i64,
}

impl Drop for ThrottleGuard {
    fn drop(&mut self) {
        if let Err(error) = rt::write_rt_runtime_us(self.original) {
            let (file, original) = (rt::SCHED_RT_RUNTIME_US, self.original);
            eprintln!("anpid tune: error: cannot restore {file} to {original}: {error}");
        }
    }
}

/// The measurements, on this machine. Progress goes to stderr: on a terminal one line redrawn,
/// else a line per step (not indicatif, which draws nothing off a terminal: a tune under CI or
/// `nohup` should still leave a line per measured layout in its log).
struct Machine<'a> {
    args: &'a TuneArgs,
    terminal: bool,
}

impl tune::Bench for Machine<'_> {
    type Error = anyhow::Error;
    type Lifted = ThrottleGuard;

    fn config(&mut self, overrides: &[String]) -> anyhow::Result<Config> {
        Ok(self.args.config.load(overrides)?.resolved())
    }

    fn floor(&mut self, config: &Config) -> anyhow::Result<PercentileSummary> {
        let (rate, duration) = (self.args.rate, self.args.floor_duration);
        Ok(anpid::process::baseline::measure_child(config, rate, duration)?.pingpong_round_trip_us)
    }

    fn run(&mut self, config: &Config) -> anyhow::Result<(RunReport, PathBuf)> {
        let (names, dir) = launcher::prepare(&self.args.out, config)?;
        let report = launcher::run(config, &names, &dir, &mut launcher::Quiet)?;
        launcher::write_report(&dir, &report)?;
        Ok((report, dir))
    }

    fn lift_throttle(&mut self) -> anyhow::Result<ThrottleGuard> {
        let original = rt::read_rt_throttle()
            .context("cannot read the RT throttle")?
            .runtime_us;
        rt::write_rt_runtime_us(-1)
            .with_context(|| format!("cannot write -1 to {}", rt::SCHED_RT_RUNTIME_US))?;
        Ok(ThrottleGuard { original })
    }

    fn progress(&mut self, line: &str) {
        if self.terminal {
            eprint!("\r\x1b[2K{line}");
        } else {
            eprintln!("{line}");
        }
        let _ = std::io::stderr().flush();
    }

    fn stop_requested(&self) -> bool {
        signals::termination_requested()
    }
}

pub fn run(args: &TuneArgs) -> anyhow::Result<ExitCode> {
    let plan = TunePlan {
        rate_hz: args.rate,
        duration_s: args.duration,
        floor_duration_s: args.floor_duration,
        keep: args.keep,
        lift_throttle: args.allow_rt_throttle_change,
    };
    plan.check()?;
    if let Some(path) = &args.write {
        check_output_file(path, "--write")?;
    }
    check_output_dir(&args.out, "--out")?;
    check_distinct_files(
        &[("the config file", args.config.config.as_deref())],
        &[("--write", args.write.as_deref())],
    )?;
    let terminal = std::io::stderr().is_terminal();
    let mut machine = Machine { args, terminal };
    // The base: what `anpid run --rate HZ` would run (its layout is "the default").
    let base = tune::Bench::config(&mut machine, &plan.overrides(&[], None))?;
    plan.check_base(&base)?;
    let started = Instant::now();
    let survey = Survey::new(base)?;
    signals::install_termination_handler();
    println!("{}", survey.intro(&plan));
    let report = tune::search(&plan, &survey, &mut machine, started)?;
    if terminal {
        eprintln!();
    }
    if let Some(signal) = signals::termination_signal() {
        eprintln!("anpid tune: interrupted; nothing written");
        return Ok(ExitCode::from(signals::interrupted_exit_code(signal)));
    }
    print!("{report}");
    let Some(winner) = report.winner() else {
        return Ok(ExitCode::from(exit_code::FAILED));
    };
    if let Some(path) = &args.write {
        let layout = winner.candidate.overrides();
        let config = tune::Bench::config(&mut machine, &plan.overrides(&layout, None))?;
        let text = tune::winner_file(&plan, &winner.candidate, &config);
        std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))?;
        println!("written: {}", path.display());
    }
    Ok(ExitCode::SUCCESS)
}

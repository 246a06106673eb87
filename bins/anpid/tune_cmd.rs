//! `anpid tune`: measures the layouts this machine allows at a rate and writes the best as a
//! configuration. What to try and how to rank is the library's ([`anpid::tools::tune`]); this
//! command measures: the ping-pong floor of every accepted pairing (`anpid baseline` in a
//! child), then short real runs of the loop (the launcher of `anpid run`) for the promising
//! ones.

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context;

use anpid::cli::{BadInput, ConfigArgs, check_distinct_files, check_output_dir, check_output_file};
use anpid::config::Config;
use anpid::platform::signals;
use anpid::process::launcher;
use anpid::tools::tune::{self, Candidate, Outcome, Pairing, PairingFloor};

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

impl ThrottleGuard {
    fn lift() -> anyhow::Result<Self> {
        let original = anpid::platform::rt::read_rt_throttle()
            .context("cannot read the RT throttle")?
            .runtime_us;
        anpid::platform::rt::write_rt_runtime_us(-1).with_context(|| {
            format!(
                "cannot write -1 to {}",
                anpid::platform::rt::SCHED_RT_RUNTIME_US
            )
        })?;
        Ok(Self { original })
    }
}

impl Drop for ThrottleGuard {
    fn drop(&mut self) {
        if let Err(error) = anpid::platform::rt::write_rt_runtime_us(self.original) {
            eprintln!(
                "anpid tune: error: cannot restore {} to {}: {error}",
                anpid::platform::rt::SCHED_RT_RUNTIME_US,
                self.original
            );
        }
    }
}

/// `[done/total] what` on one line of a terminal (redrawn), else one line per step on stderr.
/// Not indicatif: off a terminal it draws nothing, and a tune run in CI or under `nohup` should
/// still leave a line per measured layout in its log.
struct Progress {
    total: usize,
    done: usize,
    terminal: bool,
    started: Instant,
}

impl Progress {
    fn step(&mut self, what: &str) {
        self.done += 1;
        let width = 24;
        let filled = (self.done * width / self.total.max(1)).min(width);
        let line = format!(
            "[{}{}] {}/{} {:>4.0} s  {what}",
            "#".repeat(filled),
            " ".repeat(width - filled),
            self.done,
            self.total,
            self.started.elapsed().as_secs_f64()
        );
        if self.terminal {
            eprint!("\r\x1b[2K{line}");
        } else {
            eprintln!("{line}");
        }
        let _ = std::io::stderr().flush();
    }

    fn finish(&self) {
        if self.terminal {
            eprintln!();
        }
    }
}

fn check_args(args: &TuneArgs) -> Result<(), BadInput> {
    let ts = anpid::config::ranges::RUN_TS_S;
    if !args.rate.is_finite() || args.rate <= 0.0 || !ts.contains(1.0 / args.rate) {
        return Err(BadInput(format!(
            "--rate {}: must be a rate whose period is in {}, i.e. 1 to 1000000 Hz (tune \
             needs a paced loop)",
            args.rate,
            ts.describe()
        )));
    }
    for (name, value) in [
        ("--duration", args.duration),
        ("--floor-duration", args.floor_duration),
    ] {
        if !value.is_finite() || value <= 0.0 || value > 600.0 {
            return Err(BadInput(format!(
                "{name} {value}: must be a number of seconds in (0, 600]"
            )));
        }
    }
    if args.keep == 0 {
        return Err(BadInput(
            "--keep 0: at least one pairing must get real runs".into(),
        ));
    }
    if let Some(path) = &args.write {
        check_output_file(path, "--write")?;
    }
    check_output_dir(&args.out, "--out")?;
    check_distinct_files(
        &[("the config file", args.config.config.as_deref())],
        &[("--write", args.write.as_deref())],
    )
}

fn rate_overrides(args: &TuneArgs) -> Vec<String> {
    vec![
        "loop.paced=true".to_owned(),
        format!("run.ts_s={:e}", 1.0 / args.rate),
    ]
}

/// The configuration of `candidate`: the base (file, `--set`, `--controller`), the rate, the
/// candidate's layout, and `duration`.
fn config_of(
    args: &TuneArgs,
    candidate: &[String],
    duration: Option<f64>,
) -> anyhow::Result<Config> {
    let mut overrides = rate_overrides(args);
    overrides.extend_from_slice(candidate);
    if let Some(duration) = duration {
        overrides.push(format!("run.duration_s={duration:e}"));
    }
    Ok(args.config.load(&overrides)?.resolved())
}

fn row(outcome: &Outcome, base: &Config, winner: bool) -> String {
    let c = &outcome.candidate;
    let pick = |s: Option<anpid::platform::latency::PercentileSummary>, f: fn(&_) -> f64| {
        s.map_or_else(|| "-".to_owned(), |s| format!("{:.1}", f(&s)))
    };
    let rt = outcome.round_trip_us;
    let floor = outcome.floor_round_trip_us;
    format!(
        "{:<2}{:<6}{:<7}{:<6}{:<7}{:<4}{:<5}{:<9}{:<18}{:>7} {:>7.3} {:>7} {:>7} {:>8} {:>7} {:>7} {:>6} {:>7}{}",
        if winner { "*" } else { "" },
        c.pairing.plant_cpu,
        tune::wait_name(c.pairing.plant_wait),
        c.pairing.controller_cpu,
        tune::wait_name(c.pairing.controller_wait),
        c.logger_cpu,
        c.spin_us,
        if c.lift_throttle { "lifted" } else { "kernel" },
        outcome.status.name(),
        outcome.deadline_misses,
        100.0 * outcome.deadline_misses as f64 / outcome.cycles_completed.max(1) as f64,
        pick(rt, |s| s.p50),
        pick(rt, |s| s.p99),
        pick(rt, |s| s.p9999),
        pick(floor, |s| s.p50),
        pick(floor, |s| s.p99),
        outcome.lost_records,
        outcome.skipped_ticks,
        if c.is_layout_of(base) {
            "  (default)"
        } else {
            ""
        }
    )
}

const HEADER: &str = "  plant       ctrl        log spin kernel   status                misses  miss %  rt p50  rt p99 rt p99.99  floor50 floor99   lost skipped\n  cpu   wait  cpu   wait        us   throttle                                       (us)    (us)     (us)     (us)    (us)";

pub fn run(args: &TuneArgs) -> anyhow::Result<ExitCode> {
    check_args(args)?;
    // The base: what `anpid run --rate HZ` would run (its layout is "the default").
    let base = config_of(args, &[], None)?;
    base.check_real_time()
        .map_err(|e| BadInput(format!("the configuration to tune: {e}")))?;
    let cpus: Vec<usize> = anpid::analysis::run_report::RtSystem::read().cpus;
    if cpus.is_empty() {
        anyhow::bail!("cannot read the CPUs this process may use");
    }
    let started = Instant::now();
    ipc_cleanup()?;
    signals::install_termination_handler();
    let (accepted, refused) = tune::pairings(&base, &cpus);
    let base_pairing = Pairing::of(&base);
    println!(
        "tune at {} Hz on CPUs {cpus:?}: {} pairings of plant and controller, {} refused as \
         unable to make progress (a busy-wait starving its peer)",
        args.rate,
        accepted.len() + refused.len(),
        refused.len()
    );
    let planned_runs = args.keep.saturating_add(1) * cpus.len() * 2;
    let mut progress = Progress {
        total: accepted.len() + planned_runs + usize::from(args.allow_rt_throttle_change) * 2,
        done: 0,
        terminal: std::io::stderr().is_terminal(),
        started,
    };
    // 1. The floor of every accepted pairing.
    let mut floors = Vec::new();
    for pairing in &accepted {
        if signals::termination_requested() {
            break;
        }
        let config = config_of(args, &pairing.overrides(), None)?;
        let measured =
            anpid::process::baseline::measure_child(&config, args.rate, args.floor_duration)
                .map(|floor| floor.pingpong_round_trip_us)
                .map_err(|e| format!("{:#}", anyhow::Error::from(e)));
        progress.step(&format!(
            "ping-pong {}: {}",
            pairing.describe(),
            match &measured {
                Ok(rt) => format!("p99 {:.1} us", rt.p99),
                Err(why) => format!("failed: {why}"),
            }
        ));
        floors.push(PairingFloor {
            pairing: *pairing,
            round_trip_us: measured,
        });
    }
    // 2. Real runs of the promising pairings.
    // Only pairings that leave the logger a CPU get runs (a starved logger loses records, and
    // a run that loses records never wins).
    let runnable: Vec<PairingFloor> = floors
        .iter()
        .filter(|f| !tune::candidates(&base, &f.pairing, &cpus).is_empty())
        .cloned()
        .collect();
    let kept = tune::promising(&runnable, args.keep, base_pairing);
    let mut candidates: Vec<Candidate> = kept
        .iter()
        .flat_map(|pairing| tune::candidates(&base, pairing, &cpus))
        .collect();
    progress.total =
        progress.done + candidates.len() + usize::from(args.allow_rt_throttle_change) * 2;
    let floor_of = |pairing: &Pairing| {
        floors
            .iter()
            .find(|f| f.pairing == *pairing)
            .and_then(|f| f.round_trip_us.clone().ok())
    };
    let mut outcomes = Vec::new();
    let run_one = |candidate: &Candidate,
                   progress: &mut Progress,
                   outcomes: &mut Vec<Outcome>|
     -> anyhow::Result<()> {
        let config = config_of(args, &candidate.overrides(), Some(args.duration))?;
        let (names, dir) = launcher::prepare(&args.out, &config)?;
        let report = launcher::run(&config, &names, &dir, &mut launcher::Quiet)?;
        launcher::write_report(&dir, &report)?;
        let outcome = Outcome {
            candidate: *candidate,
            status: report.status,
            cycles_completed: report.cycles_completed,
            cycles_planned: report.cycles_planned,
            deadline_misses: report.deadline_misses,
            lost_records: report.lost_records,
            skipped_ticks: report.skipped_ticks,
            round_trip_us: report.latency_us.get("round_trip").copied(),
            floor_round_trip_us: floor_of(&candidate.pairing),
            dir: dir.display().to_string(),
        };
        progress.step(&format!(
            "run {}: {} misses, {} lost, {}",
            candidate.describe(),
            outcome.deadline_misses,
            outcome.lost_records,
            outcome.status.name()
        ));
        outcomes.push(outcome);
        Ok(())
    };
    for candidate in &candidates {
        if signals::termination_requested() {
            break;
        }
        run_one(candidate, &mut progress, &mut outcomes)?;
    }
    // 3. With --allow-rt-throttle-change: the two best again, the throttle lifted.
    if args.allow_rt_throttle_change && !signals::termination_requested() {
        let mut ranked = outcomes.clone();
        tune::rank(&mut ranked, &base);
        let best: Vec<Candidate> = ranked
            .iter()
            .take(2)
            .map(|o| Candidate {
                lift_throttle: true,
                ..o.candidate
            })
            .collect();
        let guard = ThrottleGuard::lift()?;
        for candidate in &best {
            if signals::termination_requested() {
                break;
            }
            run_one(candidate, &mut progress, &mut outcomes)?;
        }
        drop(guard);
        candidates.extend(best);
    }
    progress.finish();
    if let Some(signal) = signals::termination_signal() {
        eprintln!("anpid tune: interrupted; nothing written");
        return Ok(ExitCode::from(signals::interrupted_exit_code(signal)));
    }

    let winner = tune::rank(&mut outcomes, &base).cloned();
    println!("{HEADER}");
    for (index, outcome) in outcomes.iter().enumerate() {
        println!("{}", row(outcome, &base, index == 0 && winner.is_some()));
    }
    let base_floor = base_pairing.and_then(|p| floor_of(&p));
    if let Some(floor) = base_floor {
        println!(
            "floor (ping-pong of the default pairing, {} s at {} Hz): round trip p50 {:.1} us, p99 {:.1} us, p99.99 {:.1} us",
            args.floor_duration, args.rate, floor.p50, floor.p99, floor.p9999
        );
    }
    if let Some((_, why)) = refused.first() {
        println!("refused, e.g.: {why}");
    }
    for (pairing, _) in &refused {
        println!("refused: {}", pairing.describe());
    }
    let starving = floors.len() - runnable.len();
    if starving > 0 {
        println!(
            "{starving} pairings not run: their busy-waits leave the logger no CPU of its own"
        );
    }
    println!(
        "{} pairings measured, {} runs of {} s, {:.0} s in all",
        floors.len(),
        outcomes.len(),
        args.duration,
        started.elapsed().as_secs_f64()
    );
    let Some(winner) = winner else {
        println!("no layout ran clean (status ok with 0 lost records): nothing to recommend");
        return Ok(ExitCode::from(
            anpid::analysis::run_report::exit_code::FAILED,
        ));
    };
    let c = &winner.candidate;
    if c.is_layout_of(&base) {
        println!("the default layout wins: {}", c.describe());
    } else {
        println!(
            "winner: {} ({} misses, round trip p99 {})",
            c.describe(),
            winner.deadline_misses,
            winner
                .round_trip_us
                .map_or_else(|| "-".to_owned(), |rt| format!("{:.1} us", rt.p99))
        );
    }
    if let Some(path) = &args.write {
        let config = config_of(args, &c.overrides(), None)?;
        let mut text = format!(
            "# anpid tune --rate {} winner: {}\n",
            args.rate,
            c.describe()
        );
        text.push_str(&config.to_toml());
        std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))?;
        println!("written: {}", path.display());
    }
    Ok(ExitCode::SUCCESS)
}

fn ipc_cleanup() -> anyhow::Result<()> {
    anpid::ipc::remove_dead_runs().context("cannot clean up after dead runs")?;
    Ok(())
}

//! `anpid baseline`: what this machine allows without our logic — the timer floor
//! (cyclictest-style wake lateness on the absolute grid) and a raw iceoryx2 ping-pong between
//! two processes carrying the loop's payloads, with the loop's RT setup and wait strategies.

use std::io::Write;
use std::process::{Command, ExitCode, Stdio};
use std::time::Duration;

use anyhow::{Context, bail};
use serde::Serialize;

use anpid::analysis::cyclictest::{CyclictestOptions, CyclictestRun};
use anpid::analysis::floor::Floor;
use anpid::analysis::run_report::RunReport;
use anpid::cli::{BadInput, ConfigArgs};
use anpid::config::Config;
use anpid::ipc::RunNames;
use anpid::platform::latency::PercentileSummary;
use anpid::platform::load::{LoadGuard, LoadRecord};
use anpid::platform::rt;

#[derive(Debug, clap::Args)]
pub struct BaselineArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Rate in Hz of both measurements; 0 runs the ping-pong back to back.
    #[arg(long, value_name = "HZ", default_value_t = 1000.0)]
    pub rate: f64,
    /// Seconds per measurement.
    #[arg(long, value_name = "S", default_value_t = 2.0)]
    pub duration: f64,
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub load: crate::deploy::LoadArgs,
    /// Also run the real cyclictest with the same rate, priority, CPU, memory locking, PM QoS
    /// request and length, one after the other, and print its percentiles beside anpid's.
    #[arg(long)]
    pub cyclictest: bool,
    /// Measure N times (with --cyclictest in alternating order: anpid first in odd rounds).
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub repeat: u32,
    /// Internal: be the echoing side of the ping-pong.
    #[arg(long, hide = true)]
    pub pong: bool,
    /// Internal: run id of the ping-pong to join.
    #[arg(long, hide = true, value_name = "ID")]
    pub run_id: Option<String>,
}

/// What the ping side writes to the pong's stdin once its timer floor is measured.
const PONG_GO: &[u8] = b"go\n";

/// Measures the floor with `config`'s plant RT setup (ping) and controller RT setup (pong).
pub fn measure_in_process(config: &Config, rate: f64, duration: f64) -> anyhow::Result<Floor> {
    let period_ns = if rate > 0.0 {
        (1e9 / rate).round() as u64
    } else {
        0
    };
    let cycles = if rate > 0.0 {
        (rate * duration).round() as u64
    } else {
        (duration * 50_000.0) as u64
    };
    let names = RunNames::unique();
    // Removed when dropped, whichever way this function returns.
    let config_file = tempfile::Builder::new()
        .prefix("anpid-baseline-")
        .suffix(".toml")
        .tempfile()?;
    std::fs::write(config_file.path(), config.to_toml())?;
    // The pong starts before this process takes its RT setup: a child would inherit the
    // pinning and the FIFO priority and could be starved by a spinning parent. It then blocks
    // on its stdin until the timer floor is measured: a pong polling for the services every
    // 5 ms at FIFO 79 on the same CPU (in syscalls a non-preemptible kernel does not cut
    // short) put 2–3 ms into the floor's p99.9 on the project VM.
    let mut child = Command::new(std::env::current_exe()?)
        .args(["baseline", "--pong", "--run-id", &names.run_id, "--config"])
        .arg(config_file.path())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .context("cannot start the pong process")?;
    let report = rt::apply_rt_settings(&config.rt.plant)?;
    // Free-running has no grid: its timer floor is taken at 10 kHz.
    let (timer_period, timer_cycles) = if period_ns == 0 {
        (100_000, (duration * 1e4) as u64)
    } else {
        (period_ns, cycles)
    };
    let (timer, timer_skipped) = anpid::analysis::floor::timer_floor(
        timer_period,
        config.loop_.spin_us * 1000,
        timer_cycles,
    );
    if let Some(mut go) = child.stdin.take() {
        // A pong that already died shows up as a failed ping-pong below.
        let _ = go.write_all(PONG_GO);
    }
    let result = anpid::analysis::floor::ping(config, &names, period_ns, cycles);
    let output = child.wait_with_output()?;
    drop(config_file);
    let round_trip = result?;
    let pong_sched = String::from_utf8_lossy(&output.stdout).trim().to_owned();
    Ok(Floor {
        rate_hz: rate,
        cycles,
        timer_wake_late_us: timer,
        timer_skipped,
        pingpong_round_trip_us: round_trip,
        ping_rt_steps: report.to_string().lines().map(str::to_owned).collect(),
        ping_sched: report.sched,
        pong_sched,
    })
}

/// Runs `anpid baseline --json` as a child, so that the caller keeps its own scheduling (and
/// the child's RT setup, PM QoS request included, ends with it).
pub fn measure_child(config: &Config, rate: f64, duration: f64) -> anyhow::Result<Floor> {
    let exe = std::env::current_exe()?;
    let config_file = tempfile::Builder::new()
        .prefix("anpid-floor-")
        .suffix(".toml")
        .tempfile()?;
    std::fs::write(config_file.path(), config.to_toml())?;
    let output = Command::new(exe)
        .args([
            "baseline",
            "--json",
            "--duration",
            &duration.to_string(),
            "--rate",
            &rate.to_string(),
            "--config",
        ])
        .arg(config_file.path())
        .stdin(Stdio::null())
        .output()
        .context("cannot start anpid baseline")?;
    drop(config_file);
    if !output.status.success() {
        bail!(
            "anpid baseline failed: {}",
            String::from_utf8_lossy(&output.stderr)
        );
    }
    Ok(serde_json::from_slice(&output.stdout)?)
}

/// The floor at the run's rate (2 s), measured in a child.
pub fn measure(config: &Config, _names: &RunNames) -> anyhow::Result<Floor> {
    let rate = if config.loop_.paced {
        1.0 / config.run.ts_s
    } else {
        0.0
    };
    measure_child(config, rate, 2.0)
}

/// The loop's percentiles beside the floor's, as ratios.
pub fn render_ratios(floor: &Floor, report: &RunReport) -> String {
    let mut out = String::from("\nloop vs floor (same RT setup, same run):\n");
    for row in anpid::analysis::floor::compare(floor, &report.latency_us) {
        out.push_str(&format!(
            "{:<11} vs {:<19}",
            row.pair.stage, row.pair.reference
        ));
        for (name, pick) in [
            ("p50", (|s| s.p50) as fn(&PercentileSummary) -> f64),
            ("p99", |s| s.p99),
            ("p99.9", |s| s.p999),
        ] {
            out.push_str(&format!(
                "  {name} {:.2}/{:.2} us = {:.2}x",
                pick(&row.run),
                pick(&row.floor),
                row.ratio(pick)
            ));
        }
        out.push('\n');
    }
    out
}

pub fn run(args: &BaselineArgs) -> anyhow::Result<ExitCode> {
    let config = args.config.load(&[])?;
    // The ping-pong waits as the loop does: a layout where one side starves the other cannot
    // be measured either.
    if let Some(refusal) = anpid::config::layout::Layout::of(&config).refusal() {
        return Err(BadInput(refusal.to_string()).into());
    }
    if args.pong {
        let names = RunNames::new(args.run_id.as_deref().unwrap_or("manual"))
            .map_err(|e| BadInput(e.to_string()))?;
        let mut go = String::new();
        std::io::stdin().read_line(&mut go)?;
        if go.as_bytes() != PONG_GO {
            // The ping side gave up before the ping-pong (its stdin closed): nothing to answer.
            return Ok(ExitCode::SUCCESS);
        }
        let report = rt::apply_rt_settings(&config.rt.controller)?;
        println!("{}", report.sched);
        std::io::stdout().flush()?;
        anpid::analysis::floor::pong(&config, &names)?;
        return Ok(ExitCode::SUCCESS);
    }
    if !args.rate.is_finite() || !(0.0..=1e6).contains(&args.rate) {
        return Err(BadInput(format!("--rate {}: must be in 0..=1000000 Hz", args.rate)).into());
    }
    if !args.duration.is_finite() || args.duration <= 0.0 || args.duration > 3600.0 {
        return Err(BadInput(format!(
            "--duration {}: must be in (0, 3600] s",
            args.duration
        ))
        .into());
    }
    if !(1..=100).contains(&args.repeat) {
        return Err(BadInput(format!("--repeat {}: must be in 1..=100", args.repeat)).into());
    }
    if args.cyclictest || args.repeat > 1 || args.load.stress.is_some() {
        return compare(args, &config);
    }
    let floor = measure_in_process(&config, args.rate, args.duration)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&floor)?);
    } else {
        println!(
            "floor at {} Hz, {} cycles (ping {}, pong {})",
            floor.rate_hz, floor.cycles, floor.ping_sched, floor.pong_sched
        );
        println!(
            "{:<22} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
            "(us)", "p50", "p90", "p99", "p99.9", "p99.99", "max"
        );
        for (name, s) in [
            ("timer wake-late", &floor.timer_wake_late_us),
            ("iceoryx2 round trip", &floor.pingpong_round_trip_us),
        ] {
            println!(
                "{name:<22} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2}",
                s.p50, s.p90, s.p99, s.p999, s.p9999, s.max
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// cyclictest's p50 and p99 goals for anpid's timer floor (anpid / cyclictest at most this).
const GOAL_P50: f64 = 1.15;
const GOAL_P99: f64 = 1.5;
/// cyclictest's histogram range (`-h`), µs.
const CYCLICTEST_BUCKETS: usize = 10_000;

/// cyclictest with the plant's RT settings, at `rate` for `duration`.
fn cyclictest_options(
    config: &Config,
    rate: f64,
    duration: f64,
) -> Result<CyclictestOptions, BadInput> {
    if rate <= 0.0 {
        return Err(BadInput(
            "--cyclictest needs --rate > 0: cyclictest has no free-running mode".into(),
        ));
    }
    let period_ns = (1e9 / rate).round() as u64;
    if !period_ns.is_multiple_of(1000) || period_ns == 0 {
        return Err(BadInput(format!(
            "--rate {rate}: its period of {period_ns} ns is not a whole number of µs, which \
             cyclictest's -i needs"
        )));
    }
    let plant = &config.rt.plant;
    Ok(CyclictestOptions {
        interval_us: period_ns / 1000,
        loops: (rate * duration).round() as u64,
        priority: plant.fifo_priority,
        cpu: plant.cpu,
        mlockall: plant.mlockall,
        cpu_dma_latency_us: (plant.cpu_dma_latency_us
            != anpid::config::rt_settings::LEAVE_CPU_DMA_LATENCY)
            .then_some(plant.cpu_dma_latency_us),
        buckets: CYCLICTEST_BUCKETS,
    })
}

#[derive(Debug, Serialize)]
struct Ratios {
    p50: f64,
    p99: f64,
    p50_goal_met: bool,
    p99_goal_met: bool,
}

#[derive(Debug, Serialize)]
struct CyclictestSide {
    version: String,
    command_line: String,
    latency_us: PercentileSummary,
}

#[derive(Debug, Serialize)]
struct Round {
    first: &'static str,
    anpid: Floor,
    cyclictest: Option<CyclictestSide>,
    /// anpid's timer floor / cyclictest's wake-up latency.
    ratio: Option<Ratios>,
}

#[derive(Debug, Serialize)]
struct Comparison {
    rate_hz: f64,
    duration_s: f64,
    goal: String,
    rounds: Vec<Round>,
    load: Option<LoadRecord>,
}

/// `--cyclictest`, `--repeat` or `--stress`: each anpid measurement in a child (so its RT setup
/// and PM QoS request end before cyclictest starts), alternating with cyclictest.
fn compare(args: &BaselineArgs, config: &Config) -> anyhow::Result<ExitCode> {
    let options = if args.cyclictest {
        let options = cyclictest_options(config, args.rate, args.duration)?;
        // A missing cyclictest is found before anything runs.
        anpid::analysis::cyclictest::version().map_err(|error| BadInput(error.to_string()))?;
        Some(options)
    } else {
        None
    };
    args.load.check(config)?;
    let scratch_dir = tempfile::Builder::new()
        .prefix("anpid-baseline-")
        .tempdir()
        .context("cannot create a temporary directory")?;
    let scratch = scratch_dir.path().to_path_buf();
    let per_round = args.duration * if args.cyclictest { 3.0 } else { 2.0 } + 5.0;
    let planned = Duration::from_secs_f64(per_round * f64::from(args.repeat));
    let result = (|| {
        let load = args.load.start(config, &scratch, planned)?;
        let mut rounds = Vec::new();
        for round in 0..args.repeat {
            let anpid_first = round % 2 == 0;
            let mut floor = None;
            let mut cyclictest: Option<CyclictestRun> = None;
            for anpid_turn in [anpid_first, !anpid_first] {
                if anpid_turn {
                    floor = Some(measure_child(config, args.rate, args.duration)?);
                } else if let Some(options) = &options {
                    let histfile = scratch.join(format!("cyclictest-{round}.hist"));
                    cyclictest = Some(anpid::analysis::cyclictest::run(options, &histfile)?);
                }
            }
            let Some(anpid) = floor else {
                bail!("round {round} measured no floor");
            };
            let ratio = cyclictest.as_ref().map(|run| {
                let p50 = anpid.timer_wake_late_us.p50 / run.latency_us.p50;
                let p99 = anpid.timer_wake_late_us.p99 / run.latency_us.p99;
                Ratios {
                    p50,
                    p99,
                    p50_goal_met: p50 <= GOAL_P50,
                    p99_goal_met: p99 <= GOAL_P99,
                }
            });
            rounds.push(Round {
                first: if anpid_first || options.is_none() {
                    "anpid"
                } else {
                    "cyclictest"
                },
                anpid,
                cyclictest: cyclictest.map(|run| CyclictestSide {
                    version: run.version,
                    command_line: run.command_line,
                    latency_us: run.latency_us,
                }),
                ratio,
            });
        }
        let load = load.map(LoadGuard::stop);
        let load_errors: Vec<String> = load
            .iter()
            .flat_map(|record| &record.ended_early)
            .map(|reason| format!("load: {reason}, so the floor was not all measured under load"))
            .collect();
        Ok((rounds, load, load_errors))
    })();
    drop(scratch_dir);
    let (rounds, load, load_errors) = result?;
    let comparison = Comparison {
        rate_hz: args.rate,
        duration_s: args.duration,
        goal: format!(
            "anpid timer floor / cyclictest <= {GOAL_P50}x at p50, <= {GOAL_P99}x at p99"
        ),
        rounds,
        load,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&comparison)?);
    } else {
        print_comparison(&comparison, config);
    }
    for error in &load_errors {
        eprintln!("anpid: error: {error}");
    }
    Ok(if load_errors.is_empty() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(anpid::cli::EXIT_FAILURE)
    })
}

fn print_comparison(comparison: &Comparison, config: &Config) {
    let Some(first) = comparison.rounds.first() else {
        return;
    };
    println!(
        "floor at {} Hz, {} cycles per measurement, {} round(s); ping {}, pong {}",
        comparison.rate_hz,
        first.anpid.cycles,
        comparison.rounds.len(),
        first.anpid.ping_sched,
        first.anpid.pong_sched
    );
    if let Some(step) = first
        .anpid
        .ping_rt_steps
        .iter()
        .find(|line| line.contains("cpu_dma_latency"))
    {
        println!("{step}");
    }
    if config.loop_.spin_us > 0 {
        println!(
            "note: loop.spin_us = {}: anpid's timer spins before each deadline, cyclictest does not",
            config.loop_.spin_us
        );
    }
    if let Some(load) = &comparison.load {
        println!(
            "under load `{}` (stress-ng {})",
            load.description.spec, load.description.version
        );
    }
    println!(
        "{:<6} {:<24} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "round", "(us)", "p50", "p90", "p99", "p99.9", "p99.99", "max"
    );
    let row = |round: &str, name: &str, s: &PercentileSummary| {
        println!(
            "{round:<6} {name:<24} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2}",
            s.p50, s.p90, s.p99, s.p999, s.p9999, s.max
        );
    };
    let (mut p50_met, mut p99_met) = (0, 0);
    for (index, round) in comparison.rounds.iter().enumerate() {
        let label = format!("{}", index + 1);
        let timer = |round: &Round| {
            row(
                &label,
                "anpid timer wake-late",
                &round.anpid.timer_wake_late_us,
            )
        };
        let cyclictest = |round: &Round| {
            if let Some(side) = &round.cyclictest {
                row(&label, "cyclictest", &side.latency_us);
            }
        };
        if round.first == "anpid" {
            timer(round);
            cyclictest(round);
        } else {
            cyclictest(round);
            timer(round);
        }
        row(
            &label,
            "anpid iceoryx2 round trip",
            &round.anpid.pingpong_round_trip_us,
        );
        if let Some(ratio) = &round.ratio {
            p50_met += usize::from(ratio.p50_goal_met);
            p99_met += usize::from(ratio.p99_goal_met);
            println!(
                "{label:<6} {:<24} {:>8.2}x {:>9} {:>8.2}x",
                "anpid / cyclictest", ratio.p50, "", ratio.p99
            );
        }
    }
    if let Some(side) = first.cyclictest.as_ref() {
        println!("cyclictest {}: {}", side.version, side.command_line);
        println!(
            "goal ({}): p50 met in {p50_met}/{n}, p99 met in {p99_met}/{n} rounds",
            comparison.goal,
            n = comparison.rounds.len()
        );
    }
}

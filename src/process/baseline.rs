//! `anpid baseline`: what this machine allows without our logic — the timer floor
//! (cyclictest-style wake lateness on the absolute grid) and a raw iceoryx2 ping-pong between
//! two processes carrying the loop's payloads, with the loop's RT setup and wait strategies —
//! and the same floor beside the real cyclictest, round after round.
//!
//! The measuring loops are [`crate::analysis::floor`]'s; this module runs them in the two
//! processes they need (this one pings, a child `anpid baseline --pong` echoes) and in the
//! rounds of a comparison.

use std::io::{BufRead, Write};
use std::path::Path;
use std::process::{Command, Stdio};

use serde::Serialize;

use crate::analysis::cyclictest::{self, CyclictestError, CyclictestOptions, CyclictestRun};
use crate::analysis::floor::{self, Floor, PingPongError};
use crate::config::Config;
use crate::ipc::{BadRunIdError, RunNames};
use crate::platform::latency::PercentileSummary;
use crate::platform::load::LoadRecord;
use crate::platform::rt::{self, RtSetupError};

/// What the ping side writes to the pong's stdin once its timer floor is measured.
const PONG_GO: &[u8] = b"go\n";

/// cyclictest's p50 and p99 goals for anpid's timer floor (anpid / cyclictest at most this).
const GOAL_P50: f64 = 1.15;
const GOAL_P99: f64 = 1.5;
/// cyclictest's histogram range (`-h`), µs.
const CYCLICTEST_BUCKETS: usize = 10_000;

/// A value of `anpid baseline`'s command line that cannot be measured (exit code 2).
#[derive(Debug, thiserror::Error)]
pub enum BaselineInputError {
    #[error("--rate {0}: must be in 0..=1000000 Hz")]
    Rate(f64),
    #[error("--duration {0}: must be in (0, 3600] s")]
    Duration(f64),
    #[error("--repeat {0}: must be in 1..=100")]
    Repeat(u32),
    #[error("--cyclictest needs --rate > 0: cyclictest has no free-running mode")]
    CyclictestFreeRunning,
    #[error(
        "--rate {rate}: its period of {period_ns} ns is not a whole number of µs, which \
         cyclictest's -i needs"
    )]
    CyclictestPeriod { rate: f64, period_ns: u64 },
    /// cyclictest is not installed or does not run: found before anything runs.
    #[error(transparent)]
    CyclictestMissing(CyclictestError),
    #[error(transparent)]
    RunId(BadRunIdError),
}

/// Why a floor could not be measured.
#[derive(Debug, thiserror::Error)]
pub enum BaselineError {
    #[error(transparent)]
    Input(#[from] BaselineInputError),
    /// The configuration file handed to the child, or the child's pipes.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error("cannot start the pong process")]
    StartPong(#[source] std::io::Error),
    #[error("cannot start anpid baseline")]
    StartChild(#[source] std::io::Error),
    #[error("anpid baseline failed: {stderr}")]
    ChildFailed { stderr: String },
    #[error(transparent)]
    ChildOutput(#[from] serde_json::Error),
    #[error(transparent)]
    RtSetup(#[from] RtSetupError),
    #[error(transparent)]
    PingPong(#[from] PingPongError),
    #[error(transparent)]
    Cyclictest(#[from] CyclictestError),
}

impl BaselineError {
    /// Whether the error rejects the command line (exit code 2) rather than a measurement.
    pub fn is_bad_input(&self) -> bool {
        matches!(self, Self::Input(_))
    }
}

/// The rate, length and rounds of a measurement, checked.
#[derive(Debug, Clone, Copy)]
pub struct BaselineRequest {
    /// Hz; 0 runs the ping-pong back to back.
    pub rate: f64,
    /// Seconds per measurement.
    pub duration: f64,
    pub repeat: u32,
}

impl BaselineRequest {
    pub fn check(&self) -> Result<(), BaselineInputError> {
        if !self.rate.is_finite() || !(0.0..=1e6).contains(&self.rate) {
            return Err(BaselineInputError::Rate(self.rate));
        }
        if !self.duration.is_finite() || self.duration <= 0.0 || self.duration > 3600.0 {
            return Err(BaselineInputError::Duration(self.duration));
        }
        if !(1..=100).contains(&self.repeat) {
            return Err(BaselineInputError::Repeat(self.repeat));
        }
        Ok(())
    }
}

/// Measures the floor with `config`'s plant RT setup (ping) and controller RT setup (pong).
pub fn measure_in_process(
    config: &Config,
    rate: f64,
    duration: f64,
) -> Result<Floor, BaselineError> {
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
        .map_err(BaselineError::StartPong)?;
    let report = rt::apply_rt_settings(&config.rt.plant)?;
    // Free-running has no grid: its timer floor is taken at 10 kHz.
    let (timer_period, timer_cycles) = if period_ns == 0 {
        (100_000, (duration * 1e4) as u64)
    } else {
        (period_ns, cycles)
    };
    let (timer, timer_skipped) =
        floor::timer_floor(timer_period, config.loop_.spin_us * 1000, timer_cycles);
    if let Some(mut go) = child.stdin.take() {
        // A pong that already died shows up as a failed ping-pong below.
        let _ = go.write_all(PONG_GO);
    }
    let result = floor::ping(config, &names, period_ns, cycles);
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
        zenoh: None,
    })
}

/// The echoing side (`anpid baseline --pong`): waits for the ping's go on `go`, takes the
/// controller's RT setup, writes its scheduling as one line to `sched_out`, and echoes until the
/// ping ends. A ping that gave up before the ping-pong (its pipe closed) gets no answer.
pub fn serve_pong(
    config: &Config,
    run_id: &str,
    go: &mut dyn BufRead,
    sched_out: &mut dyn Write,
) -> Result<(), BaselineError> {
    let names = RunNames::new(run_id).map_err(BaselineInputError::RunId)?;
    let mut line = String::new();
    go.read_line(&mut line)?;
    if line.as_bytes() != PONG_GO {
        return Ok(());
    }
    let report = rt::apply_rt_settings(&config.rt.controller)?;
    writeln!(sched_out, "{}", report.sched)?;
    sched_out.flush()?;
    floor::pong(config, &names)?;
    Ok(())
}

/// Runs `anpid baseline --json` as a child, so that the caller keeps its own scheduling (and
/// the child's RT setup, PM QoS request included, ends with it).
pub fn measure_child(config: &Config, rate: f64, duration: f64) -> Result<Floor, BaselineError> {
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
        .map_err(BaselineError::StartChild)?;
    drop(config_file);
    if !output.status.success() {
        return Err(BaselineError::ChildFailed {
            stderr: String::from_utf8_lossy(&output.stderr).into_owned(),
        });
    }
    Ok(serde_json::from_slice(&output.stdout)?)
}

/// The floor at the run's rate (2 s), measured in a child.
pub fn measure_for_run(config: &Config) -> Result<Floor, BaselineError> {
    let rate = if config.loop_.paced {
        1.0 / config.run.ts_s
    } else {
        0.0
    };
    measure_child(config, rate, 2.0)
}

/// One floor as the text table `anpid baseline` prints.
pub fn floor_text(floor: &Floor) -> String {
    let mut out = format!(
        "floor at {} Hz, {} cycles (ping {}, pong {})\n",
        floor.rate_hz, floor.cycles, floor.ping_sched, floor.pong_sched
    );
    out.push_str(&format!(
        "{:<22} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}\n",
        "(us)", "p50", "p90", "p99", "p99.9", "p99.99", "max"
    ));
    let zenoh = floor
        .zenoh
        .iter()
        .map(|z| ("zenoh round trip", &z.round_trip_us));
    for (name, s) in [
        ("timer wake-late", &floor.timer_wake_late_us),
        ("iceoryx2 round trip", &floor.pingpong_round_trip_us),
    ]
    .into_iter()
    .chain(zenoh)
    {
        out.push_str(&format!(
            "{name:<22} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2}\n",
            s.p50, s.p90, s.p99, s.p999, s.p9999, s.max
        ));
    }
    if let Some(zenoh) = &floor.zenoh {
        out.push_str(&format!(
            "zenoh round trip: to the controller host at {}, a state's frame out and a command's back, each pong awaited as loop.link_wait = \"{}\"\n",
            zenoh.endpoint,
            zenoh.wait.name()
        ));
    }
    out
}

/// cyclictest with the plant's RT settings, at `rate` for `duration`; checked to be installed.
pub fn cyclictest_options(
    config: &Config,
    rate: f64,
    duration: f64,
) -> Result<CyclictestOptions, BaselineInputError> {
    if rate <= 0.0 {
        return Err(BaselineInputError::CyclictestFreeRunning);
    }
    let period_ns = (1e9 / rate).round() as u64;
    if !period_ns.is_multiple_of(1000) || period_ns == 0 {
        return Err(BaselineInputError::CyclictestPeriod { rate, period_ns });
    }
    // A missing cyclictest is found before anything runs.
    cyclictest::version().map_err(BaselineInputError::CyclictestMissing)?;
    let plant = &config.rt.plant;
    Ok(CyclictestOptions {
        interval_us: period_ns / 1000,
        loops: (rate * duration).round() as u64,
        priority: plant.fifo_priority,
        cpu: plant.cpu,
        mlockall: plant.mlockall,
        cpu_dma_latency_us: (plant.cpu_dma_latency_us
            != crate::config::rt_settings::LEAVE_CPU_DMA_LATENCY)
            .then_some(plant.cpu_dma_latency_us),
        buckets: CYCLICTEST_BUCKETS,
    })
}

/// anpid's timer floor / cyclictest's wake-up latency, and whether the goals are met.
#[derive(Debug, Serialize)]
pub struct Ratios {
    pub p50: f64,
    pub p99: f64,
    pub p50_goal_met: bool,
    pub p99_goal_met: bool,
}

#[derive(Debug, Serialize)]
pub struct CyclictestSide {
    pub version: String,
    pub command_line: String,
    pub latency_us: PercentileSummary,
}

/// One round of a comparison: anpid's floor and, with cyclictest, its measurement.
#[derive(Debug, Serialize)]
pub struct Round {
    pub first: &'static str,
    pub anpid: Floor,
    pub cyclictest: Option<CyclictestSide>,
    /// anpid's timer floor / cyclictest's wake-up latency.
    pub ratio: Option<Ratios>,
}

/// `anpid baseline --cyclictest | --repeat N | --stress SPEC`: every round, and the load.
#[derive(Debug, Serialize)]
pub struct Comparison {
    pub rate_hz: f64,
    pub duration_s: f64,
    pub goal: String,
    pub rounds: Vec<Round>,
    pub load: Option<LoadRecord>,
}

/// How long a comparison of `request` is planned to take (what a load is sized for).
pub fn planned_duration(request: &BaselineRequest, with_cyclictest: bool) -> std::time::Duration {
    let per_round = request.duration * if with_cyclictest { 3.0 } else { 2.0 } + 5.0;
    std::time::Duration::from_secs_f64(per_round * f64::from(request.repeat))
}

/// The rounds of a comparison: each anpid measurement in a child (so its RT setup and PM QoS
/// request end before cyclictest starts), alternating with cyclictest (`cyclictest`, if
/// given), whose histograms go to `scratch`.
pub fn compare_rounds(
    config: &Config,
    request: &BaselineRequest,
    cyclictest: Option<&CyclictestOptions>,
    scratch: &Path,
) -> Result<Vec<Round>, BaselineError> {
    let mut rounds = Vec::new();
    for round in 0..request.repeat {
        let anpid_first = round % 2 == 0;
        let mut measured: Option<CyclictestRun> = None;
        let mut anpid = None;
        for anpid_turn in [anpid_first, !anpid_first] {
            if anpid_turn {
                anpid = Some(measure_child(config, request.rate, request.duration)?);
            } else if let Some(options) = cyclictest {
                let histfile = scratch.join(format!("cyclictest-{round}.hist"));
                measured = Some(cyclictest::run(options, &histfile)?);
            }
        }
        let Some(anpid) = anpid else {
            unreachable!("each round measures anpid in one of its two turns");
        };
        let ratio = measured.as_ref().map(|run| {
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
            first: if anpid_first || cyclictest.is_none() {
                "anpid"
            } else {
                "cyclictest"
            },
            anpid,
            cyclictest: measured.map(|run| CyclictestSide {
                version: run.version,
                command_line: run.command_line,
                latency_us: run.latency_us,
            }),
            ratio,
        });
    }
    Ok(rounds)
}

impl Comparison {
    pub fn new(request: &BaselineRequest, rounds: Vec<Round>, load: Option<LoadRecord>) -> Self {
        Self {
            rate_hz: request.rate,
            duration_s: request.duration,
            goal: format!(
                "anpid timer floor / cyclictest <= {GOAL_P50}x at p50, <= {GOAL_P99}x at p99"
            ),
            rounds,
            load,
        }
    }

    /// Why the comparison is not all it says: a load that ended before the measurement did.
    pub fn errors(&self) -> Vec<String> {
        self.load
            .iter()
            .flat_map(|record| &record.ended_early)
            .map(|reason| format!("load: {reason}, so the floor was not all measured under load"))
            .collect()
    }

    /// The comparison as the text table `anpid baseline` prints.
    pub fn text(&self, config: &Config) -> String {
        let Some(first) = self.rounds.first() else {
            return String::new();
        };
        let mut out = String::new();
        let mut line = |text: String| {
            out.push_str(&text);
            out.push('\n');
        };
        line(format!(
            "floor at {} Hz, {} cycles per measurement, {} round(s); ping {}, pong {}",
            self.rate_hz,
            first.anpid.cycles,
            self.rounds.len(),
            first.anpid.ping_sched,
            first.anpid.pong_sched
        ));
        if let Some(step) = first
            .anpid
            .ping_rt_steps
            .iter()
            .find(|step| step.contains("cpu_dma_latency"))
        {
            line(step.clone());
        }
        if config.loop_.spin_us > 0 {
            line(format!(
                "note: loop.spin_us = {}: anpid's timer spins before each deadline, cyclictest does not",
                config.loop_.spin_us
            ));
        }
        if let Some(load) = &self.load {
            line(format!(
                "under load `{}` (stress-ng {})",
                load.description.spec, load.description.version
            ));
        }
        line(format!(
            "{:<6} {:<24} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
            "round", "(us)", "p50", "p90", "p99", "p99.9", "p99.99", "max"
        ));
        let row = |round: &str, name: &str, s: &PercentileSummary| {
            format!(
                "{round:<6} {name:<24} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>9.2}",
                s.p50, s.p90, s.p99, s.p999, s.p9999, s.max
            )
        };
        let (mut p50_met, mut p99_met) = (0, 0);
        for (index, round) in self.rounds.iter().enumerate() {
            let label = format!("{}", index + 1);
            let timer = row(
                &label,
                "anpid timer wake-late",
                &round.anpid.timer_wake_late_us,
            );
            let cyclictest = round
                .cyclictest
                .as_ref()
                .map(|side| row(&label, "cyclictest", &side.latency_us));
            if round.first == "anpid" {
                line(timer);
                cyclictest.into_iter().for_each(&mut line);
            } else {
                cyclictest.into_iter().for_each(&mut line);
                line(timer);
            }
            line(row(
                &label,
                "anpid iceoryx2 round trip",
                &round.anpid.pingpong_round_trip_us,
            ));
            if let Some(ratio) = &round.ratio {
                p50_met += usize::from(ratio.p50_goal_met);
                p99_met += usize::from(ratio.p99_goal_met);
                line(format!(
                    "{label:<6} {:<24} {:>8.2}x {:>9} {:>8.2}x",
                    "anpid / cyclictest", ratio.p50, "", ratio.p99
                ));
            }
        }
        if let Some(side) = first.cyclictest.as_ref() {
            line(format!(
                "cyclictest {}: {}",
                side.version, side.command_line
            ));
            line(format!(
                "goal ({}): p50 met in {p50_met}/{n}, p99 met in {p99_met}/{n} rounds",
                self.goal,
                n = self.rounds.len()
            ));
        }
        out
    }
}

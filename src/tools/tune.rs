//! `anpid tune`: the layouts a machine allows, and how their measured runs rank.
//!
//! The command (bins/anpid/tune_cmd.rs) makes the measurements, which need processes, through
//! a [`Bench`]; this module says what to try, in which order, how to rank what was measured
//! and how the result reads ([`search`], [`TuneReport`]), so the rule is written once and
//! tested without a machine:
//!
//! 1. every [`Pairing`] (CPU and wait strategy of the plant and of the controller) that
//!    [`Layout::refusal`] accepts gets its ping-pong floor measured (`anpid baseline`);
//! 2. the best few pairings by ping-pong p99, and the base configuration's own, get real runs
//!    of the loop for each logger CPU that no busy-waiter starves and each tick wait
//!    (`loop.spin_us`, sleep only or hybrid): the [`Candidate`]s;
//! 3. [`rank`]: fewest deadline misses among the runs that ended `ok` (so with 0 lost
//!    records), then the lowest round-trip p99; a run that lost records or failed is never the
//!    winner.

use std::cmp::Ordering;
use std::fmt;
use std::path::PathBuf;
use std::time::Instant;

use serde::Serialize;

use crate::analysis::run_report::{RunReport, RunStatus};
use crate::config::layout::Layout;
use crate::config::{Config, ConfigError, WaitStrategy};
use crate::ipc::IpcSetupError;
use crate::platform::latency::PercentileSummary;

/// The wait strategies, in the order they are tried.
pub const WAITS: [WaitStrategy; 3] = [WaitStrategy::Event, WaitStrategy::Yield, WaitStrategy::Spin];

/// Where the plant and the controller run and how they wait for each other: what the
/// ping-pong floor depends on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Pairing {
    pub plant_cpu: usize,
    pub controller_cpu: usize,
    pub plant_wait: WaitStrategy,
    pub controller_wait: WaitStrategy,
}

impl Pairing {
    /// The base configuration's own pairing; `None` when it leaves a process unpinned.
    pub fn of(config: &Config) -> Option<Self> {
        Some(Self {
            plant_cpu: config.rt.plant.cpu?,
            controller_cpu: config.rt.controller.cpu?,
            plant_wait: config.loop_.plant_wait,
            controller_wait: config.loop_.controller_wait,
        })
    }

    /// The `--set` overrides that make it.
    pub fn overrides(&self) -> Vec<String> {
        vec![
            format!("rt.plant.cpu={}", self.plant_cpu),
            format!("rt.controller.cpu={}", self.controller_cpu),
            format!("loop.plant_wait=\"{}\"", self.plant_wait.name()),
            format!("loop.controller_wait=\"{}\"", self.controller_wait.name()),
        ]
    }

    /// E.g. `plant 0 event, controller 0 event`.
    pub fn describe(&self) -> String {
        format!(
            "plant {} {}, controller {} {}",
            self.plant_cpu,
            self.plant_wait.name(),
            self.controller_cpu,
            self.controller_wait.name()
        )
    }
}

/// One layout to run: a pairing, the logger's CPU, the plant's tick wait and whether the RT
/// throttle is lifted for it (`--allow-rt-throttle-change`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Candidate {
    pub pairing: Pairing,
    pub logger_cpu: usize,
    pub spin_us: u64,
    pub lift_throttle: bool,
}

impl Candidate {
    /// The `--set` overrides that make it (the throttle is not a configuration key).
    pub fn overrides(&self) -> Vec<String> {
        let mut overrides = self.pairing.overrides();
        overrides.push(format!("rt.logger.cpu={}", self.logger_cpu));
        overrides.push(format!("loop.spin_us={}", self.spin_us));
        overrides
    }

    /// `plant 1 event, controller 1 yield, logger 0, spin_us 0`, and whether the RT throttle
    /// was lifted for it.
    pub fn describe(&self) -> String {
        format!(
            "{}, logger {}, spin_us {}{}",
            self.pairing.describe(),
            self.logger_cpu,
            self.spin_us,
            if self.lift_throttle {
                ", with the RT throttle lifted (kernel.sched_rt_runtime_us = -1)"
            } else {
                ""
            }
        )
    }

    /// Whether it is the layout `config` already has.
    pub fn is_layout_of(&self, config: &Config) -> bool {
        Pairing::of(config) == Some(self.pairing)
            && config.rt.logger.cpu == Some(self.logger_cpu)
            && config.loop_.spin_us == self.spin_us
            && !self.lift_throttle
    }
}

/// `config` with `pairing` applied (priorities and everything else unchanged).
fn with_pairing(config: &Config, pairing: &Pairing) -> Config {
    let mut config = config.clone();
    config.rt.plant.cpu = Some(pairing.plant_cpu);
    config.rt.controller.cpu = Some(pairing.controller_cpu);
    config.loop_.plant_wait = pairing.plant_wait;
    config.loop_.controller_wait = pairing.controller_wait;
    config
}

/// Every pairing over `cpus`, split into those [`Layout::refusal`] accepts and those it
/// refuses (with the sentence why).
pub fn pairings(config: &Config, cpus: &[usize]) -> (Vec<Pairing>, Vec<(Pairing, String)>) {
    let mut accepted = Vec::new();
    let mut refused = Vec::new();
    for &plant_cpu in cpus {
        for &controller_cpu in cpus {
            for plant_wait in WAITS {
                for controller_wait in WAITS {
                    let pairing = Pairing {
                        plant_cpu,
                        controller_cpu,
                        plant_wait,
                        controller_wait,
                    };
                    match Layout::of(&with_pairing(config, &pairing)).refusal() {
                        None => accepted.push(pairing),
                        Some(refusal) => refused.push((pairing, refusal.to_string())),
                    }
                }
            }
        }
    }
    (accepted, refused)
}

/// The hybrid tick waits tried: sleep only, and a spin of a fifth of the period (5–50 µs).
pub fn spin_values(period_ns: u64) -> Vec<u64> {
    let hybrid = (period_ns / 5_000).clamp(5, 50);
    if hybrid * 1000 < period_ns {
        vec![0, hybrid]
    } else {
        vec![0]
    }
}

/// The runs for `pairing`: each logger CPU of `cpus` that no busy-waiter starves
/// ([`Layout::warnings`] names none), each tick wait of [`spin_values`].
pub fn candidates(config: &Config, pairing: &Pairing, cpus: &[usize]) -> Vec<Candidate> {
    let mut all = Vec::new();
    for &logger_cpu in cpus {
        let mut placed = with_pairing(config, pairing);
        placed.rt.logger.cpu = Some(logger_cpu);
        let starved = Layout::of(&placed)
            .warnings(cpus)
            .iter()
            .any(|w| w.starts_with("the logger shares"));
        if starved {
            continue;
        }
        for spin_us in spin_values(config.period_ns()) {
            all.push(Candidate {
                pairing: *pairing,
                logger_cpu,
                spin_us,
                lift_throttle: false,
            });
        }
    }
    all
}

/// A pairing's measured ping-pong floor; `E` is the bench's error.
#[derive(Debug, Clone, Serialize)]
pub struct PairingFloor<E> {
    pub pairing: Pairing,
    /// The round trip, or why the measurement failed.
    pub round_trip_us: Result<PercentileSummary, E>,
}

/// The `keep` pairings with the lowest ping-pong p99 (failed measurements last), and `base`
/// whatever its floor.
pub fn promising<E>(
    floors: &[&PairingFloor<E>],
    keep: usize,
    base: Option<Pairing>,
) -> Vec<Pairing> {
    let mut measured: Vec<(&Pairing, f64)> = floors
        .iter()
        .filter_map(|f| f.round_trip_us.as_ref().ok().map(|rt| (&f.pairing, rt.p99)))
        .collect();
    measured.sort_by(|a, b| a.1.total_cmp(&b.1));
    let mut kept: Vec<Pairing> = measured.iter().take(keep).map(|(p, _)| **p).collect();
    if let Some(base) = base
        && !kept.contains(&base)
    {
        kept.push(base);
    }
    kept
}

/// What one run of a candidate measured.
#[derive(Debug, Clone, Serialize)]
pub struct Outcome {
    pub candidate: Candidate,
    pub status: RunStatus,
    pub cycles_completed: u64,
    pub cycles_planned: u64,
    pub deadline_misses: u64,
    pub lost_records: u64,
    pub skipped_ticks: u64,
    pub round_trip_us: Option<PercentileSummary>,
    /// The pairing's ping-pong floor (p50, p99), when measured.
    pub floor_round_trip_us: Option<PercentileSummary>,
    /// The run directory.
    pub dir: String,
}

impl Outcome {
    /// It may win: the run ended `ok`, every planned cycle ran and the log lost nothing.
    pub fn eligible(&self) -> bool {
        self.status == RunStatus::Ok
            && self.lost_records == 0
            && self.cycles_completed == self.cycles_planned
    }

    fn round_trip_p99(&self) -> f64 {
        self.round_trip_us.map_or(f64::INFINITY, |rt| rt.p99)
    }
}

/// The ranking rule: eligible runs first, by fewest deadline misses, then lowest round-trip
/// p99; the rest after them by fewest lost records, then misses.
pub fn compare(a: &Outcome, b: &Outcome) -> Ordering {
    b.eligible()
        .cmp(&a.eligible())
        .then_with(|| {
            if a.eligible() {
                Ordering::Equal
            } else {
                a.lost_records.cmp(&b.lost_records)
            }
        })
        .then(a.deadline_misses.cmp(&b.deadline_misses))
        .then(a.round_trip_p99().total_cmp(&b.round_trip_p99()))
}

/// Sorts `outcomes` by [`compare`], `base`'s own layout first among equals; the winner is the
/// first, if it is eligible.
pub fn rank<'a>(outcomes: &'a mut [Outcome], base: &Config) -> Option<&'a Outcome> {
    // A stable sort: what is first among equals stays first.
    outcomes.sort_by_key(|o| !o.candidate.is_layout_of(base));
    outcomes.sort_by(compare);
    outcomes.first().filter(|o| o.eligible())
}

/// What one `anpid tune` measures: the rate, how long each measurement lasts, how many
/// pairings get real runs, and whether the RT throttle may be lifted for the best two.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TunePlan {
    pub rate_hz: f64,
    pub duration_s: f64,
    pub floor_duration_s: f64,
    pub keep: usize,
    pub lift_throttle: bool,
}

/// A tune argument rejected before anything was measured.
#[derive(Debug, thiserror::Error)]
pub enum TuneInputError {
    #[error(
        "--rate {rate}: must be a rate whose period is in {periods}, i.e. 1 to 1000000 Hz \
         (tune needs a paced loop)"
    )]
    Rate { rate: f64, periods: String },
    #[error("{flag} {value}: must be a number of seconds in (0, 600]")]
    Duration { flag: &'static str, value: f64 },
    #[error("--keep 0: at least one pairing must get real runs")]
    KeepNone,
    #[error("the configuration to tune: {0}")]
    NotRealTime(#[source] ConfigError),
}

/// Why a tune could not start measuring.
#[derive(Debug, thiserror::Error)]
pub enum TuneError {
    #[error("cannot read the CPUs this process may use")]
    NoCpus,
    #[error("cannot clean up after dead runs")]
    Cleanup(#[source] IpcSetupError),
}

impl TunePlan {
    /// Checks the numbers, in the order the command names them.
    pub fn check(&self) -> Result<(), TuneInputError> {
        let ts = crate::config::ranges::RUN_TS_S;
        let rate = self.rate_hz;
        if !rate.is_finite() || rate <= 0.0 || !ts.contains(1.0 / rate) {
            return Err(TuneInputError::Rate {
                rate,
                periods: ts.describe(),
            });
        }
        for (flag, value) in [
            ("--duration", self.duration_s),
            ("--floor-duration", self.floor_duration_s),
        ] {
            if !value.is_finite() || value <= 0.0 || value > 600.0 {
                return Err(TuneInputError::Duration { flag, value });
            }
        }
        if self.keep == 0 {
            return Err(TuneInputError::KeepNone);
        }
        Ok(())
    }

    /// The overrides of a configuration tune runs, after the base's own: the paced rate, a
    /// layout's, and the run's `duration` (None: the base's).
    pub fn overrides(&self, layout: &[String], duration: Option<f64>) -> Vec<String> {
        let mut overrides = vec![
            "loop.paced=true".to_owned(),
            format!("run.ts_s={:e}", 1.0 / self.rate_hz),
        ];
        overrides.extend_from_slice(layout);
        if let Some(duration) = duration {
            overrides.push(format!("run.duration_s={duration:e}"));
        }
        overrides
    }

    /// Checks that `base` (what `anpid run --rate HZ` would run) can run in real time.
    pub fn check_base(&self, base: &Config) -> Result<(), TuneInputError> {
        base.check_real_time().map_err(TuneInputError::NotRealTime)
    }
}

/// What there is to try on this machine, found before anything is measured.
#[derive(Debug, Clone)]
pub struct Survey {
    /// Its layout is "the default".
    pub base: Config,
    /// The CPUs this process may use.
    pub cpus: Vec<usize>,
    pub accepted: Vec<Pairing>,
    /// With the sentence why.
    pub refused: Vec<(Pairing, String)>,
}

impl Survey {
    /// Reads the CPUs, removes what dead runs left (a tune starts many runs) and splits the
    /// pairings.
    pub fn new(base: Config) -> Result<Self, TuneError> {
        let cpus = crate::analysis::run_report::RtSystem::read().cpus;
        if cpus.is_empty() {
            return Err(TuneError::NoCpus);
        }
        crate::ipc::remove_dead_runs().map_err(TuneError::Cleanup)?;
        let (accepted, refused) = pairings(&base, &cpus);
        Ok(Self {
            base,
            cpus,
            accepted,
            refused,
        })
    }

    /// The line that opens a tune.
    pub fn intro(&self, plan: &TunePlan) -> String {
        format!(
            "tune at {} Hz on CPUs {:?}: {} pairings of plant and controller, {} refused as \
             unable to make progress (a busy-wait starving its peer)",
            plan.rate_hz,
            self.cpus,
            self.accepted.len() + self.refused.len(),
            self.refused.len()
        )
    }
}

/// The measurements, which need processes: the command makes them (a child `anpid
/// baseline`, the launcher), this module decides which.
pub trait Bench {
    /// Shown `{:#}` for a failed floor (an `anyhow` chain reads as one line so).
    type Error: fmt::Display;
    /// Held while the RT throttle is lifted; dropping it restores the throttle.
    type Lifted;
    /// The base configuration with `overrides` applied after its own.
    fn config(&mut self, overrides: &[String]) -> Result<Config, Self::Error>;
    /// The ping-pong round trip of `config`'s pairing.
    fn floor(&mut self, config: &Config) -> Result<PercentileSummary, Self::Error>;
    /// One real run of the loop: its report and its directory.
    fn run(&mut self, config: &Config) -> Result<(RunReport, PathBuf), Self::Error>;
    fn lift_throttle(&mut self) -> Result<Self::Lifted, Self::Error>;
    /// One line of progress: `[###   ] done/total  elapsed  what`.
    fn progress(&mut self, line: &str);
    /// A termination was asked for: measure nothing more.
    fn stop_requested(&self) -> bool;
}

/// Counts the steps for the progress lines.
struct Progress {
    total: usize,
    done: usize,
    started: Instant,
}

impl Progress {
    fn step(&mut self, what: &str) -> String {
        self.done += 1;
        let width = 24;
        let filled = (self.done * width / self.total.max(1)).min(width);
        format!(
            "[{}{}] {}/{} {:>4.0} s  {what}",
            "#".repeat(filled),
            " ".repeat(width - filled),
            self.done,
            self.total,
            self.started.elapsed().as_secs_f64()
        )
    }
}

/// What a tune measured, ranked.
#[derive(Debug, Clone, Serialize)]
pub struct TuneReport {
    pub plan: TunePlan,
    /// By [`rank`]: the winner first, when one ran clean.
    pub outcomes: Vec<Outcome>,
    pub winner: bool,
    /// The base configuration's own layout, when it pins every process.
    pub default_layout: Option<Candidate>,
    /// The ping-pong floor of the default pairing.
    pub base_floor: Option<PercentileSummary>,
    pub refused: Vec<(Pairing, String)>,
    pub pairings_measured: usize,
    /// Pairings not run: their busy-waits leave the logger no CPU.
    pub starving: usize,
    pub elapsed_s: f64,
}

impl Candidate {
    /// The layout `config` has, when it pins the three processes.
    pub fn of(config: &Config) -> Option<Self> {
        Some(Self {
            pairing: Pairing::of(config)?,
            logger_cpu: config.rt.logger.cpu?,
            spin_us: config.loop_.spin_us,
            lift_throttle: false,
        })
    }
}

fn run_candidate<B: Bench>(
    bench: &mut B,
    plan: &TunePlan,
    candidate: &Candidate,
    floor: Option<PercentileSummary>,
    progress: &mut Progress,
) -> Result<Outcome, B::Error> {
    let config = bench.config(&plan.overrides(&candidate.overrides(), Some(plan.duration_s)))?;
    let (report, dir) = bench.run(&config)?;
    let outcome = Outcome {
        candidate: *candidate,
        status: report.status,
        cycles_completed: report.cycles_completed,
        cycles_planned: report.cycles_planned,
        deadline_misses: report.deadline_misses,
        lost_records: report.lost_records,
        skipped_ticks: report.skipped_ticks,
        round_trip_us: report.latency_us.get("round_trip").copied(),
        floor_round_trip_us: floor,
        dir: dir.display().to_string(),
    };
    let line = progress.step(&format!(
        "run {}: {} misses, {} lost, {}",
        candidate.describe(),
        outcome.deadline_misses,
        outcome.lost_records,
        outcome.status.name()
    ));
    bench.progress(&line);
    Ok(outcome)
}

/// The tune: 1. the floor of every accepted pairing; 2. real runs of the candidates of the
/// promising ones; 3. with `plan.lift_throttle`, the best two again with the throttle lifted.
/// Stops measuring at a termination request and returns what it has.
pub fn search<B: Bench>(
    plan: &TunePlan,
    survey: &Survey,
    bench: &mut B,
    started: Instant,
) -> Result<TuneReport, B::Error> {
    let (base, cpus) = (&survey.base, &survey.cpus);
    let base_pairing = Pairing::of(base);
    let throttle_runs = usize::from(plan.lift_throttle) * 2;
    let planned_runs = plan.keep.saturating_add(1) * cpus.len() * 2;
    let mut progress = Progress {
        total: survey.accepted.len() + planned_runs + throttle_runs,
        done: 0,
        started,
    };
    let mut floors = Vec::new();
    for pairing in &survey.accepted {
        if bench.stop_requested() {
            break;
        }
        let config = bench.config(&plan.overrides(&pairing.overrides(), None))?;
        let measured = bench.floor(&config);
        let line = progress.step(&format!(
            "ping-pong {}: {}",
            pairing.describe(),
            match &measured {
                Ok(rt) => format!("p99 {:.1} us", rt.p99),
                Err(why) => format!("failed: {why:#}"),
            }
        ));
        bench.progress(&line);
        floors.push(PairingFloor {
            pairing: *pairing,
            round_trip_us: measured,
        });
    }
    // Only pairings that leave the logger a CPU get runs (a starved logger loses records, and
    // a run that loses records never wins).
    let runnable: Vec<&PairingFloor<B::Error>> = floors
        .iter()
        .filter(|f| !candidates(base, &f.pairing, cpus).is_empty())
        .collect();
    let candidates: Vec<Candidate> = promising(&runnable, plan.keep, base_pairing)
        .iter()
        .flat_map(|pairing| candidates(base, pairing, cpus))
        .collect();
    progress.total = progress.done + candidates.len() + throttle_runs;
    let floor_of = |pairing: &Pairing| {
        floors
            .iter()
            .find(|f| f.pairing == *pairing)
            .and_then(|f| f.round_trip_us.as_ref().ok().copied())
    };
    let mut outcomes = Vec::new();
    for candidate in &candidates {
        if bench.stop_requested() {
            break;
        }
        let floor = floor_of(&candidate.pairing);
        outcomes.push(run_candidate(bench, plan, candidate, floor, &mut progress)?);
    }
    if plan.lift_throttle && !bench.stop_requested() {
        let mut ranked = outcomes.clone();
        rank(&mut ranked, base);
        let best: Vec<Candidate> = ranked
            .iter()
            .take(2)
            .map(|o| Candidate {
                lift_throttle: true,
                ..o.candidate
            })
            .collect();
        let lifted = bench.lift_throttle()?;
        for candidate in &best {
            if bench.stop_requested() {
                break;
            }
            let floor = floor_of(&candidate.pairing);
            outcomes.push(run_candidate(bench, plan, candidate, floor, &mut progress)?);
        }
        drop(lifted);
    }
    let winner = rank(&mut outcomes, base).is_some();
    Ok(TuneReport {
        plan: *plan,
        outcomes,
        winner,
        default_layout: Candidate::of(base),
        base_floor: base_pairing.and_then(|p| floor_of(&p)),
        refused: survey.refused.clone(),
        pairings_measured: floors.len(),
        starving: floors.len() - runnable.len(),
        elapsed_s: started.elapsed().as_secs_f64(),
    })
}

const HEADER: &str = "  plant       ctrl        log spin kernel   status                misses  miss %  rt p50  rt p99 rt p99.99  floor50 floor99   lost skipped\n  cpu   wait  cpu   wait        us   throttle                                       (us)    (us)     (us)     (us)    (us)";

impl TuneReport {
    /// The winner: the first outcome, when it ran clean.
    pub fn winner(&self) -> Option<&Outcome> {
        self.outcomes.first().filter(|_| self.winner)
    }

    fn row(&self, outcome: &Outcome, winner: bool) -> String {
        let c = &outcome.candidate;
        let pick = |s: Option<PercentileSummary>, f: fn(&PercentileSummary) -> f64| {
            s.map_or_else(|| "-".to_owned(), |s| format!("{:.1}", f(&s)))
        };
        let rt = outcome.round_trip_us;
        let floor = outcome.floor_round_trip_us;
        format!(
            "{:<2}{:<6}{:<7}{:<6}{:<7}{:<4}{:<5}{:<9}{:<18}{:>7} {:>7.3} {:>7} {:>7} {:>8} {:>7} {:>7} {:>6} {:>7}{}",
            if winner { "*" } else { "" },
            c.pairing.plant_cpu,
            c.pairing.plant_wait.name(),
            c.pairing.controller_cpu,
            c.pairing.controller_wait.name(),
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
            if self.default_layout == Some(*c) {
                "  (default)"
            } else {
                ""
            }
        )
    }
}

/// The table of every run, the floor, the refusals, and the winner.
impl fmt::Display for TuneReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let plan = &self.plan;
        writeln!(f, "{HEADER}")?;
        for (index, outcome) in self.outcomes.iter().enumerate() {
            writeln!(f, "{}", self.row(outcome, index == 0 && self.winner))?;
        }
        if let Some(floor) = self.base_floor {
            writeln!(
                f,
                "floor (ping-pong of the default pairing, {} s at {} Hz): round trip p50 {:.1} us, p99 {:.1} us, p99.99 {:.1} us",
                plan.floor_duration_s, plan.rate_hz, floor.p50, floor.p99, floor.p9999
            )?;
        }
        if let Some((_, why)) = self.refused.first() {
            writeln!(f, "refused, e.g.: {why}")?;
        }
        for (pairing, _) in &self.refused {
            writeln!(f, "refused: {}", pairing.describe())?;
        }
        if self.starving > 0 {
            writeln!(
                f,
                "{} pairings not run: their busy-waits leave the logger no CPU of its own",
                self.starving
            )?;
        }
        writeln!(
            f,
            "{} pairings measured, {} runs of {} s, {:.0} s in all",
            self.pairings_measured,
            self.outcomes.len(),
            plan.duration_s,
            self.elapsed_s
        )?;
        let Some(winner) = self.winner() else {
            return writeln!(
                f,
                "no layout ran clean (status ok with 0 lost records): nothing to recommend"
            );
        };
        let c = &winner.candidate;
        if self.default_layout == Some(*c) {
            writeln!(f, "the default layout wins: {}", c.describe())
        } else {
            writeln!(
                f,
                "winner: {} ({} misses, round trip p99 {})",
                c.describe(),
                winner.deadline_misses,
                winner
                    .round_trip_us
                    .map_or_else(|| "-".to_owned(), |rt| format!("{:.1} us", rt.p99))
            )
        }
    }
}

/// The configuration file of the winner `candidate` (its configuration `config`), headed by
/// the command that found it.
pub fn winner_file(plan: &TunePlan, candidate: &Candidate, config: &Config) -> String {
    let mut text = format!(
        "# anpid tune --rate {} winner: {}\n",
        plan.rate_hz,
        candidate.describe()
    );
    text.push_str(&config.to_toml());
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(p99: f64) -> PercentileSummary {
        PercentileSummary {
            p50: p99 / 2.0,
            p90: p99,
            p99,
            p999: p99,
            p9999: p99,
            max: p99,
            count: 10,
        }
    }

    fn outcome(misses: u64, lost: u64, p99: f64, status: RunStatus) -> Outcome {
        let default = Config::load(None, &[]).expect("the built-in default.toml");
        Outcome {
            candidate: Candidate {
                pairing: Pairing::of(&default).unwrap(),
                logger_cpu: 1,
                spin_us: misses,
                lift_throttle: false,
            },
            status,
            cycles_completed: 100,
            cycles_planned: 100,
            deadline_misses: misses,
            lost_records: lost,
            skipped_ticks: 0,
            round_trip_us: Some(summary(p99)),
            floor_round_trip_us: None,
            dir: String::new(),
        }
    }

    #[test]
    fn fewest_misses_win_then_p99_and_a_lossy_run_never_wins() {
        let mut outcomes = vec![
            outcome(5, 0, 10.0, RunStatus::Ok),
            outcome(0, 3, 5.0, RunStatus::LogIncomplete),
            outcome(2, 0, 50.0, RunStatus::Ok),
            outcome(2, 0, 40.0, RunStatus::Ok),
            outcome(0, 0, 1.0, RunStatus::ControllerLost),
        ];
        let base = Config::load(None, &[]).expect("the built-in default.toml");
        let winner = rank(&mut outcomes, &base).expect("a winner");
        assert_eq!((winner.deadline_misses, winner.round_trip_p99()), (2, 40.0));
        let order: Vec<(u64, u64)> = outcomes
            .iter()
            .map(|o| (o.deadline_misses, o.lost_records))
            .collect();
        assert_eq!(order, [(2, 0), (2, 0), (5, 0), (0, 0), (0, 3)]);
        // A tie goes to the base's own layout.
        let mut other = outcome(0, 0, 10.0, RunStatus::Ok);
        other.candidate.logger_cpu = 0;
        let mut tied = vec![other, outcome(0, 0, 10.0, RunStatus::Ok)];
        assert!(
            rank(&mut tied, &base)
                .unwrap()
                .candidate
                .is_layout_of(&base)
        );
        let mut lossy = vec![outcome(0, 1, 1.0, RunStatus::LogIncomplete)];
        assert!(rank(&mut lossy, &base).is_none());
        // Lost records with status ok cannot happen, but would not win either.
        let mut odd = vec![outcome(0, 1, 1.0, RunStatus::Ok)];
        assert!(rank(&mut odd, &base).is_none());
    }

    #[test]
    fn pairings_cover_every_combination_and_refuse_the_stuck_ones() {
        let config = Config::load(None, &[]).expect("the built-in default.toml");
        let (accepted, refused) = pairings(&config, &[0, 1]);
        assert_eq!(accepted.len() + refused.len(), 2 * 2 * 3 * 3);
        // Same CPU, plant (80) spin or yield over the controller (79): refused, whatever the
        // controller does (3 waits × 2 plant waits × 2 CPUs).
        assert_eq!(refused.len(), 12);
        for (pairing, why) in &refused {
            assert_eq!(pairing.plant_cpu, pairing.controller_cpu);
            assert_ne!(pairing.plant_wait, WaitStrategy::Event);
            assert!(why.contains("loop.plant_wait"), "{why}");
        }
        assert!(accepted.contains(&Pairing::of(&config).unwrap()));
    }

    #[test]
    fn candidates_skip_a_starved_logger_and_try_both_tick_waits() {
        let config = Config::load(None, &["run.ts_s=1e-4".to_owned()]).expect("10 kHz loads");
        assert_eq!(spin_values(config.period_ns()), [0, 20]);
        assert_eq!(spin_values(1_000_000), [0, 50]);
        assert_eq!(spin_values(10_000), [0, 5]);
        assert_eq!(spin_values(5_000), [0]);
        let default = Pairing::of(&config).unwrap();
        // Event waits: the logger may go anywhere.
        assert_eq!(candidates(&config, &default, &[0, 1]).len(), 4);
        // Plant spinning on CPU 0, controller spinning on CPU 1: the logger starves on both.
        let spinning = Pairing {
            plant_cpu: 0,
            controller_cpu: 1,
            plant_wait: WaitStrategy::Spin,
            controller_wait: WaitStrategy::Spin,
        };
        assert!(candidates(&config, &spinning, &[0, 1]).is_empty());
        let candidate = candidates(&config, &default, &[0, 1])[0];
        assert!(candidate.is_layout_of(&config) == (candidate.logger_cpu == 1));
        let overrides = candidate.overrides();
        let loaded = Config::load(None, &overrides).expect("overrides load");
        assert_eq!(Pairing::of(&loaded), Some(default));
    }

    #[test]
    fn promising_keeps_the_lowest_p99_and_the_base() {
        let config = Config::load(None, &[]).expect("the built-in default.toml");
        let (accepted, _) = pairings(&config, &[0, 1]);
        let floors: Vec<PairingFloor<&str>> = accepted
            .iter()
            .enumerate()
            .map(|(i, p)| PairingFloor {
                pairing: *p,
                round_trip_us: if i == 3 {
                    Err("failed")
                } else {
                    Ok(summary(100.0 - i as f64))
                },
            })
            .collect();
        let base = Pairing::of(&config);
        let kept = promising(&floors.iter().collect::<Vec<_>>(), 2, base);
        let n = accepted.len();
        assert_eq!(kept[..2], [accepted[n - 1], accepted[n - 2]]);
        assert_eq!(kept.len(), 3);
        assert_eq!(kept[2], base.unwrap());
    }
}

//! `anpid tune`: the layouts a machine allows, and how their measured runs rank.
//!
//! The command (bins/anpid/tune_cmd.rs) measures; this module says what to try and how to
//! rank what was measured, so the rule is written once and tested without a machine:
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

use serde::Serialize;

use crate::analysis::run_report::RunStatus;
use crate::config::layout::Layout;
use crate::config::{Config, WaitStrategy};
use crate::platform::latency::PercentileSummary;

/// The wait strategies, in the order they are tried.
pub const WAITS: [WaitStrategy; 3] = [WaitStrategy::Event, WaitStrategy::Yield, WaitStrategy::Spin];

/// The configuration's spelling of a wait strategy.
pub fn wait_name(wait: WaitStrategy) -> &'static str {
    match wait {
        WaitStrategy::Spin => "spin",
        WaitStrategy::Yield => "yield",
        WaitStrategy::Event => "event",
    }
}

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
            format!("loop.plant_wait=\"{}\"", wait_name(self.plant_wait)),
            format!(
                "loop.controller_wait=\"{}\"",
                wait_name(self.controller_wait)
            ),
        ]
    }

    /// E.g. `plant 0 event, controller 0 event`.
    pub fn describe(&self) -> String {
        format!(
            "plant {} {}, controller {} {}",
            self.plant_cpu,
            wait_name(self.plant_wait),
            self.controller_cpu,
            wait_name(self.controller_wait)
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

/// A pairing's measured ping-pong floor.
#[derive(Debug, Clone, Serialize)]
pub struct PairingFloor {
    pub pairing: Pairing,
    /// The round trip; `None` when the measurement failed (the reason).
    pub round_trip_us: Result<PercentileSummary, String>,
}

/// The `keep` pairings with the lowest ping-pong p99 (failed measurements last), and `base`
/// whatever its floor.
pub fn promising(floors: &[PairingFloor], keep: usize, base: Option<Pairing>) -> Vec<Pairing> {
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
        let floors: Vec<PairingFloor> = accepted
            .iter()
            .enumerate()
            .map(|(i, p)| PairingFloor {
                pairing: *p,
                round_trip_us: if i == 3 {
                    Err("failed".into())
                } else {
                    Ok(summary(100.0 - i as f64))
                },
            })
            .collect();
        let base = Pairing::of(&config);
        let kept = promising(&floors, 2, base);
        let n = accepted.len();
        assert_eq!(kept[..2], [accepted[n - 1], accepted[n - 2]]);
        assert_eq!(kept.len(), 3);
        assert_eq!(kept[2], base.unwrap());
    }
}

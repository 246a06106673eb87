//! The in-process closed loop: the plant and controller sides of [`crate::timing::cycle`] and the
//! timing machine of [`crate::timing::machine`], driven in simulated time as fast as the CPU allows.
//! No clock, no I/O: observers see every cycle.
//!
//! May use: [`crate::model`], [`crate::wire`], [`crate::config`], [`crate::timing`],
//! [`crate::log`] (a recorded trace as a latency model).
//!
//! Where the torques arrive is a [`Timeline`]: [`SimulatedTimeline`] draws them from a latency
//! model (every torque at its tick for plain `anpid sim`), `replay --resim` replays the stamps a
//! log recorded. Either way the same machine decides what acts when, so `sim`, the plant process
//! and a re-simulation share one set of rules.

pub mod latency_model;

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use crate::config::Config;
use crate::model::arm::{ArmState, UnreachableError};
use crate::model::control::ControllerOutput;
use crate::model::metrics::{TrackingMetrics, TrackingWindow};
use crate::model::reference::ReferenceSample;
use crate::timing::cycle::{
    Actuation, ControllerSide, CycleController, PlantFault, PlantSample, PlantSide,
};
use crate::timing::machine::{
    Arrival, ArrivalOutcome, CycleVerdict, LateTorque, TimingCounters, TimingMachine, TimingRules,
    Verdict,
};

/// Everything one cycle produced, for observers (CSV, MCAP, tests).
#[derive(Debug, Clone, Copy)]
pub struct CycleRecord<'a> {
    pub sample: &'a PlantSample,
    pub output: &'a ControllerOutput,
    pub verdict: &'a CycleVerdict,
    pub actuation: &'a Actuation,
}

/// An observer's own error, kept whole.
pub type ObserverError = Box<dyn std::error::Error + Send + Sync>;

/// Sees every late torque (as it shows up) and every completed cycle, in order.
pub trait SimObserver {
    /// Whether the observer wants the controller's snapshot before it steps cycle k.
    fn snapshot_due(&mut self, _cycle: u64) -> bool {
        false
    }
    /// The controller's state before it steps cycle k (see [`ControllerSide::snapshot`]).
    fn snapshot(&mut self, _cycle: u64, _values: &[f64]) -> Result<(), ObserverError> {
        Ok(())
    }
    fn late_torque(&mut self, _late: &LateTorque) -> Result<(), ObserverError> {
        Ok(())
    }
    fn cycle(&mut self, record: &CycleRecord<'_>) -> Result<(), ObserverError>;
}

impl<F> SimObserver for F
where
    F: FnMut(&CycleRecord<'_>) -> Result<(), ObserverError>,
{
    fn cycle(&mut self, record: &CycleRecord<'_>) -> Result<(), ObserverError> {
        self(record)
    }
}

/// Observes nothing.
pub fn no_observer(_: &CycleRecord<'_>) -> Result<(), ObserverError> {
    Ok(())
}

/// How the run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SimEnd {
    /// Every planned cycle ran.
    Completed,
    /// [`crate::config::LoopSettings::miss_limit`] misses in a row at this cycle (it was still integrated).
    ControllerLost { cycle: u64 },
    /// The timeline had no cycle `cycle` (the end of a log, or a gap in it).
    TimelineEnded { cycle: u64 },
}

/// The result of a whole run.
#[derive(Debug, Clone, PartialEq)]
pub struct SimOutcome {
    /// Cycles completed.
    pub cycles: u64,
    pub tracking: Option<TrackingMetrics>,
    /// The plant state after the last cycle's integration.
    pub final_state: ArmState,
    pub timing: TimingCounters,
    pub end: SimEnd,
}

/// Why a timeline cannot supply a cycle.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TimelineError {
    #[error(
        "torque {cycle} arrives after the last {capacity} commands, which are all that are kept"
    )]
    TooLate { cycle: u64, capacity: usize },
    #[error("cycle {cycle}: {reason}")]
    Inconsistent { cycle: u64, reason: String },
    #[error(
        "torque {cycle} arrives, but the re-simulation knows the commands from cycle {first} on: \
         start the slice earlier, or re-simulate the whole log"
    )]
    BeforeHistory { cycle: u64, first: u64 },
}

/// Why an in-process run could not complete.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("initial state: x_d(0) is unreachable")]
    Unreachable(#[from] UnreachableError),
    #[error("the closed loop diverged")]
    Diverged(#[from] PlantFault),
    #[error("cycle {cycle}: lockstep torque is not finite")]
    InvalidTorque { cycle: u64 },
    #[error("cycle {cycle}: lockstep torque never arrived")]
    Watchdog { cycle: u64 },
    #[error("cycle {cycle}: the controller sent a torque for cycle {got}")]
    FutureTorque { cycle: u64, got: u64 },
    #[error("the timeline of the run")]
    Timeline(#[from] TimelineError),
    #[error("cycle {cycle}: observer failed")]
    Observer {
        cycle: u64,
        #[source]
        source: ObserverError,
    },
    #[error("cycle {cycle}: the controller failed")]
    Controller {
        cycle: u64,
        #[source]
        source: ObserverError,
    },
}

/// The tracking window of a configuration, in samples.
pub fn tracking_window(config: &Config) -> TrackingWindow {
    TrackingWindow::from_times(
        config.metrics.window_start_s,
        config.metrics.window_end_s,
        config.run.ts_s,
    )
}

/// A metric window that holds no sample of the run: a run shorter than its window's start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("the metric window [{start_s}, {end_s}] s holds no sample of the {duration_s} s run")]
pub struct EmptyWindow {
    pub start_s: f64,
    pub end_s: f64,
    pub duration_s: f64,
}

/// Whether the metric window of `config` holds a sample of its run, its first sample found
/// as the metrics find it (rounded to a sample): the check of every tool that compares
/// tracking (`budget`, `replay --what-if`); `sim` reports the same case in its output.
pub fn check_tracking_window(config: &Config) -> Result<(), EmptyWindow> {
    if tracking_window(config).first_sample() < config.cycles() {
        return Ok(());
    }
    Err(EmptyWindow {
        start_s: config.metrics.window_start_s,
        end_s: config.metrics.window_end_s,
        duration_s: config.run.duration_s,
    })
}

/// `x − x_d` at the sample, from the plant's joints, the configured kinematics and the
/// reference the controller was given: the metrics never take a controller's word for its
/// error (a built-in controller's `e` is the same number, bit for bit).
pub fn tracking_error(
    config: &Config,
    sample: &PlantSample,
    reference: &ReferenceSample,
) -> [f64; 2] {
    let x = config
        .arm
        .forward_kinematics(&nalgebra::Vector2::from(sample.q));
    (x - reference.x).into()
}

/// The wait of one cycle, as the machine defined it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wait {
    pub scheduled_ns: u64,
    pub wake_ns: u64,
    /// The deadline (deadline mode) or the watchdog limit (lockstep).
    pub limit_ns: u64,
    pub deadline_mode: bool,
    /// The tick of the next cycle.
    pub next_tick_ns: u64,
}

/// A torque the plant takes during a wait.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Taken {
    pub cycle: u64,
    pub received_ns: u64,
    /// As the timeline recorded it; None: as the command itself is.
    pub valid: Option<bool>,
}

/// Where and when the torques of a run reach the plant.
pub trait Timeline {
    /// Cycle k's tick and the plant's wake-up. `grid_ns` is the machine's tick for it. None:
    /// the timeline ends before cycle k (a log's last record, or a gap in it).
    fn start(&mut self, cycle: u64, grid_ns: u64) -> Result<Option<(u64, u64)>, TimelineError>;
    /// Torque k has just been computed for the wait `wait`.
    fn sent(&mut self, cycle: u64, wait: &Wait);
    /// The next torque the plant takes during cycle k's wait.
    fn next_arrival(&mut self, cycle: u64, wait: &Wait) -> Option<Taken>;
    /// When the wait of cycle k ended; `taken` is the stamp of torque k if it was on time.
    fn wait_end(&mut self, cycle: u64, wait: &Wait, taken: Option<u64>) -> u64;
}

/// A latency model of simulated time: the plant's wake lateness and each torque's arrival
/// offset after its tick.
pub trait LatencyModel {
    fn wake_late_ns(&mut self, _cycle: u64) -> u64 {
        0
    }
    /// ns after the tick of its cycle; None: the torque never arrives.
    fn arrival_offset_ns(&mut self, cycle: u64) -> Option<u64>;
}

/// Every torque at its tick: plain `anpid sim`.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoLatency;

impl LatencyModel for NoLatency {
    fn arrival_offset_ns(&mut self, _cycle: u64) -> Option<u64> {
        Some(0)
    }
}

/// Simulated time: torques arrive where a latency model puts them, and the ideal simulated
/// plant takes each one at the instant it arrives. Cycle k's wait takes every arrival before
/// the next tick, and torque k up to its deadline even when that lies beyond the next tick; its
/// wait ends when torque k arrives on time, else at the deadline.
#[derive(Debug, Clone)]
pub struct SimulatedTimeline<M> {
    model: M,
    /// Torques on their way: (arrival, cycle), earliest first.
    in_flight: BinaryHeap<Reverse<(u64, u64)>>,
}

impl<M: LatencyModel> SimulatedTimeline<M> {
    pub fn new(model: M) -> Self {
        Self {
            model,
            in_flight: BinaryHeap::with_capacity(1024),
        }
    }
}

impl<M: LatencyModel> Timeline for SimulatedTimeline<M> {
    fn start(&mut self, cycle: u64, grid_ns: u64) -> Result<Option<(u64, u64)>, TimelineError> {
        Ok(Some((grid_ns, grid_ns + self.model.wake_late_ns(cycle))))
    }

    fn sent(&mut self, cycle: u64, wait: &Wait) {
        if let Some(offset) = self.model.arrival_offset_ns(cycle) {
            self.in_flight
                .push(Reverse((wait.scheduled_ns.saturating_add(offset), cycle)));
        }
    }

    fn next_arrival(&mut self, cycle: u64, wait: &Wait) -> Option<Taken> {
        let &Reverse((arrival, of)) = self.in_flight.peek()?;
        let before_next_tick = arrival < wait.next_tick_ns;
        let own_in_time = of == cycle && wait.deadline_mode && arrival <= wait.limit_ns;
        if before_next_tick || own_in_time || !wait.deadline_mode && of == cycle {
            self.in_flight.pop();
            Some(Taken {
                cycle: of,
                received_ns: arrival,
                valid: None,
            })
        } else {
            None
        }
    }

    fn wait_end(&mut self, _cycle: u64, wait: &Wait, taken: Option<u64>) -> u64 {
        taken.unwrap_or(wait.limit_ns)
    }
}

/// The commands whose torques did not reach the plant in their own cycle's wait, by cycle, for
/// the wait they show up in. Only those are kept: in a run without latency nothing is, so
/// none of the ring's pages is ever touched.
struct CommandRing {
    /// Per slot: cycle + 1 (0: empty), the bits of τ, valid (0 or 1). All integers, so that the
    /// ring is allocated zeroed and a page is touched only when a command is kept in it.
    slots: Vec<[u64; 4]>,
    /// The first cycle whose command the run knows (a sliced re-simulation knows a few
    /// thousand before its start).
    first_known: u64,
}

const COMMAND_RING: usize = 1 << 16;

impl CommandRing {
    fn new(first_known: u64) -> Self {
        Self {
            slots: vec![[0; 4]; COMMAND_RING],
            first_known,
        }
    }

    fn put(&mut self, cycle: u64, tau: [f64; 2], valid: bool) {
        self.slots[(cycle as usize) % COMMAND_RING] = [
            cycle.wrapping_add(1),
            tau[0].to_bits(),
            tau[1].to_bits(),
            u64::from(valid),
        ];
    }

    /// The command of `cycle`, whose torque the plant takes during the wait of cycle `now`; a
    /// torque reaches the plant once, so the command is taken out.
    fn take(&mut self, cycle: u64, now: u64) -> Result<([f64; 2], bool), TimelineError> {
        let slot = &mut self.slots[(cycle as usize) % COMMAND_RING];
        match *slot {
            [stored, tau0, tau1, valid] if stored == cycle.wrapping_add(1) && stored != 0 => {
                *slot = [0; 4];
                Ok(([f64::from_bits(tau0), f64::from_bits(tau1)], valid != 0))
            }
            _ if cycle < self.first_known => Err(TimelineError::BeforeHistory {
                cycle,
                first: self.first_known,
            }),
            _ if now.saturating_sub(cycle) < COMMAND_RING as u64 => {
                Err(TimelineError::Inconsistent {
                    cycle: now,
                    reason: format!("torque {cycle} reaches the plant a second time"),
                })
            }
            _ => Err(TimelineError::TooLate {
                cycle,
                capacity: COMMAND_RING,
            }),
        }
    }
}

/// Where a run that does not start at cycle 0 takes up (a sliced re-simulation): the plant's
/// state at its first cycle, the timing history before it, and the commands before it that may
/// still arrive late. The controller comes restored from its snapshot.
#[derive(Debug, Clone, PartialEq)]
pub struct ResumePoint {
    /// The plant's state sample of the first cycle.
    pub sample: PlantSample,
    /// The tick of the first cycle.
    pub scheduled_ns: u64,
    /// Consecutive misses before the first cycle.
    pub miss_streak: u64,
    /// Consecutive cycles before the first one whose wait took no command
    /// ([`crate::timing::machine::TimingMachine::silent_streak`]).
    pub silent_streak: u64,
    /// The torque in force at the end of the cycle before.
    pub in_force: crate::timing::machine::Switch,
    /// Earlier commands (cycle, τ, valid) that may arrive during the run.
    pub commands: Vec<(u64, [f64; 2], bool)>,
    /// The first cycle `commands` covers: a torque of an earlier cycle is beyond what the run
    /// knows.
    pub commands_from: u64,
}

/// Runs `controller` against the configured plant on `timeline`, through the timing machine.
pub fn run_controller(
    config: &Config,
    controller: impl CycleController,
    timeline: &mut dyn Timeline,
    observer: &mut dyn SimObserver,
) -> Result<SimOutcome, SimError> {
    run_controller_from(config, controller, None, timeline, observer)
}

/// [`run_controller`] from `resume` (None: from cycle 0).
pub fn run_controller_from(
    config: &Config,
    mut controller: impl CycleController,
    resume: Option<&ResumePoint>,
    timeline: &mut dyn Timeline,
    observer: &mut dyn SimObserver,
) -> Result<SimOutcome, SimError> {
    let mut plant = PlantSide::new(config)?;
    let rules = TimingRules::from_config(config);
    let mut machine = TimingMachine::new(rules, 0);
    // Which late torque carries its cycle's round trip.
    let mut awaited = crate::timing::first_arrival::AwaitedTorques::new();
    let mut window = tracking_window(config);
    let mut commands = CommandRing::new(resume.map_or(0, |resume| resume.commands_from));
    let mut first = 0;
    if let Some(resume) = resume {
        first = resume.sample.cycle;
        plant.resume(&resume.sample);
        machine.resume_at(
            first,
            resume.scheduled_ns,
            crate::timing::machine::Streaks {
                misses: resume.miss_streak,
                silent: resume.silent_streak,
            },
            resume.in_force,
        );
        for &(cycle, tau, valid) in &resume.commands {
            commands.put(cycle, tau, valid);
        }
    }
    let cycles = config.cycles();
    let mut end = SimEnd::Completed;
    let mut snapshot = Vec::new();
    for k in first..cycles {
        let Some((scheduled_ns, wake_ns)) = timeline.start(k, machine.next_scheduled_ns())? else {
            end = SimEnd::TimelineEnded { cycle: k };
            break;
        };
        let limit_ns = machine.begin_cycle(scheduled_ns, wake_ns, wake_ns);
        let wait = Wait {
            scheduled_ns,
            wake_ns,
            limit_ns,
            deadline_mode: machine.rules().mode == crate::config::LoopMode::Deadline,
            next_tick_ns: machine.following_tick_ns(),
        };
        let sample = plant.sample();
        if observer.snapshot_due(k) {
            controller.snapshot(&mut snapshot);
            observer
                .snapshot(k, &snapshot)
                .map_err(|source| SimError::Observer { cycle: k, source })?;
        }
        let (output, reference) = controller
            .step_cycle(&sample)
            .map_err(|source| SimError::Controller { cycle: k, source })?;
        if window.contains(sample.cycle) {
            window.record(sample.cycle, tracking_error(config, &sample, &reference));
        }
        let tau: [f64; 2] = output.tau.into();
        let command = (tau, tau.iter().all(|v| v.is_finite()));
        timeline.sent(k, &wait);
        let mut command_taken = false;
        let mut taken = None;
        while let Some(taken_torque) = timeline.next_arrival(k, &wait) {
            let Taken {
                cycle: of,
                received_ns,
                valid,
            } = taken_torque;
            let (tau, command_valid) = match of.cmp(&k) {
                std::cmp::Ordering::Equal if !command_taken => {
                    command_taken = true;
                    command
                }
                std::cmp::Ordering::Greater => {
                    return Err(SimError::FutureTorque { cycle: k, got: of });
                }
                _ => commands.take(of, k)?,
            };
            let arrival = Arrival {
                cycle: of,
                received_ns,
                tau,
                valid: valid.unwrap_or(command_valid),
            };
            match machine.arrival(&arrival) {
                ArrivalOutcome::Current { on_time } => {
                    if on_time {
                        taken = Some(received_ns);
                    }
                }
                ArrivalOutcome::Late(mut late) => {
                    // Simulated time has no publication stamp of its own for a torque.
                    late.first_arrival = awaited.take(late.cycle, 0);
                    observer
                        .late_torque(&late)
                        .map_err(|source| SimError::Observer { cycle: k, source })?;
                }
                ArrivalOutcome::Future => {
                    return Err(SimError::FutureTorque { cycle: k, got: of });
                }
            }
        }
        if !command_taken {
            // Torque k is still on its way, or lost: kept for the wait it may show up in.
            commands.put(k, command.0, command.1);
        }
        let verdict = machine.end_cycle(timeline.wait_end(k, &wait, taken));
        match verdict.verdict {
            Verdict::Invalid => return Err(SimError::InvalidTorque { cycle: k }),
            Verdict::Watchdog => return Err(SimError::Watchdog { cycle: k }),
            _ => {}
        }
        let actuation = plant.actuate(&verdict)?;
        // The state of an in-process cycle is published at the wake (`LoggedCycle::in_process`).
        awaited.end_cycle(k, verdict.wake_ns, verdict.torque_received_ns.is_some());
        observer
            .cycle(&CycleRecord {
                sample: &sample,
                output: &output,
                verdict: &verdict,
                actuation: &actuation,
            })
            .map_err(|source| SimError::Observer { cycle: k, source })?;
        if verdict.controller_lost {
            end = SimEnd::ControllerLost { cycle: k };
            break;
        }
    }
    Ok(SimOutcome {
        cycles: plant.cycle(),
        tracking: window.result(),
        final_state: *plant.state(),
        timing: machine.counters(),
        end,
    })
}

/// Runs the configured scenario and controller in-process on `timeline`.
pub fn run_on(
    config: &Config,
    timeline: &mut dyn Timeline,
    observer: &mut dyn SimObserver,
) -> Result<SimOutcome, SimError> {
    run_controller(config, ControllerSide::new(config), timeline, observer)
}

/// Runs the configured scenario in-process with every torque at its tick, observing each cycle.
pub fn run_with(config: &Config, observer: &mut dyn SimObserver) -> Result<SimOutcome, SimError> {
    run_on(config, &mut SimulatedTimeline::new(NoLatency), observer)
}

/// Runs the configured scenario in-process with every torque at its tick.
pub fn run(config: &Config) -> Result<SimOutcome, SimError> {
    run_with(config, &mut no_observer)
}

/// [`run`] with your controller in place of `run.controller`: the plant, the reference, the
/// noise and the metric window still come from `config`.
pub fn run_custom(
    config: &Config,
    controller: Box<dyn crate::model::control::Controller>,
) -> Result<SimOutcome, SimError> {
    let side = ControllerSide::with_controller(controller, config.reference.clone());
    run_controller(
        config,
        side,
        &mut SimulatedTimeline::new(NoLatency),
        &mut no_observer,
    )
}

/// The in-process runner writes its cycles into the same log as the IPC processes.
impl crate::log::LoggedCycle {
    /// An in-process cycle as the log records it: its stamps are simulated time (ns since the
    /// run's start) — the tick, the plant's wake-up (= the state's publication) and the
    /// arrival of torque k — so that `report` re-checks its verdicts like a loop's.
    pub fn in_process(record: &CycleRecord<'_>) -> Self {
        let verdict = *record.verdict;
        Self {
            sample: *record.sample,
            actuation: *record.actuation,
            command: Some(crate::log::LoggedCommandOutput::published(record.output)),
            stamps: crate::wire::CycleStamps {
                scheduled_ns: verdict.scheduled_ns,
                wake_ns: verdict.wake_ns,
                state_published_ns: verdict.wake_ns,
                state_received_ns: 0,
                torque_published_ns: 0,
                torque_received_ns: verdict.torque_received_ns.unwrap_or(0),
            },
            verdict,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_command_ring_returns_each_command_once_bit_for_bit_until_it_is_overwritten() {
        let mut ring = CommandRing::new(0);
        assert!(matches!(
            ring.take(0, 1),
            Err(TimelineError::Inconsistent { .. })
        ));
        let odd = [f64::from_bits(0x7ff8_0000_0000_0001), -0.0];
        ring.put(0, odd, false);
        ring.put(7, [1.5, -2.25], true);
        let (tau, valid) = ring.take(0, 9).unwrap();
        assert_eq!(tau.map(f64::to_bits), odd.map(f64::to_bits));
        assert!(!valid);
        assert_eq!(ring.take(7, 9).unwrap(), ([1.5, -2.25], true));
        assert_eq!(
            ring.take(7, 10).unwrap_err().to_string(),
            "cycle 10: torque 7 reaches the plant a second time"
        );
        let never_kept = ring.take(6, 9).unwrap_err().to_string();
        assert_eq!(
            never_kept,
            "cycle 9: torque 6 reaches the plant a second time"
        );
        let ring_later = COMMAND_RING as u64;
        ring.put(3, [3.0, 4.0], true);
        ring.put(ring_later + 3, [5.0, 6.0], true);
        assert!(
            matches!(
                ring.take(3, ring_later + 4),
                Err(TimelineError::TooLate { .. })
            ),
            "overwritten by the cycle a ring later"
        );
        assert_eq!(
            ring.take(ring_later + 3, ring_later + 4).unwrap(),
            ([5.0, 6.0], true)
        );
    }

    #[test]
    fn a_resumed_run_names_a_torque_from_before_what_it_knows() {
        let mut ring = CommandRing::new(5_904);
        ring.put(5_904, [1.0, 2.0], true);
        assert_eq!(
            ring.take(5_000, 10_000).unwrap_err().to_string(),
            "torque 5000 arrives, but the re-simulation knows the commands from cycle 5904 on: \
             start the slice earlier, or re-simulate the whole log"
        );
        assert_eq!(ring.take(5_904, 10_000).unwrap(), ([1.0, 2.0], true));
    }
}

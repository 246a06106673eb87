//! The timing rules of one cycle, written once: a pure state machine that every driver feeds
//! with stamps.
//!
//! ```text
//!  plant process   (real clock)       ─┐
//!  sim             (simulated clock)  ─┼─► TimingMachine ─┬─► the torque switches of the sample
//!  replay --resim  (logged stamps)    ─┤   (this module)  └─► the cycle's verdict record
//!  report          (logged stamps)    ─┘
//! ```
//!
//! The machine reads no clock, does no I/O and allocates nothing: time enters as arguments
//! (`CLOCK_MONOTONIC` ns in the plant process, simulated ns elsewhere), so the same rules run in
//! real time, in simulated time and in a unit test with a scripted clock.
//!
//! # The rules
//!
//! * **Tick.** Cycle k is scheduled on the absolute grid `t0 + (k + skipped)·Ts`; `skipped` are
//!   the ticks dropped after late wake-ups (`loop.overrun = "skip"`, counted). With `catch_up`
//!   no tick is dropped and a late plant runs the missed cycles back to back.
//! * **Deadline** (deadline mode) of cycle k: `max(scheduled, wake) + deadline_fraction·Ts`. The
//!   controller's budget starts when it could first see the state: a tick the plant itself woke
//!   late for is the plant's lateness, shown in `wake_late`, not a miss of the controller's.
//! * **The stamp is the truth.** Torque k is on time if and only if its receive stamp is ≤ the
//!   deadline, it is finite and the controller did not flag it — whatever order the calls
//!   returned in, however long a wait overshot. The receive stamp is when the plant *looked*:
//!   plant-side preemption after the wait is charged to the controller.
//! * **Late torques.** A torque that is not on time is late, in whichever cycle's wait it shows
//!   up (its own, after the deadline, or a later one). With `loop.late = "discard"` it is counted
//!   and dropped. With `"apply"` (transport delay) it still acts from its arrival instant, unless
//!   a newer command has already arrived; its own cycle is still a miss. With `"apply"` the wait
//!   of cycle k takes every arrival before the next tick (and torque k up to its deadline, should
//!   that lie beyond it), so sample k is integrated once all of its switching instants are known:
//!   the real-time plant at the start of cycle k + 1, simulated time at once.
//! * **Actuation.** `whole_sample`: the cycle's resolved torque (the on-time command, else the
//!   fallback) acts over the whole sample. `at_arrival`: the command of cycle k acts from
//!   `a_k = received − scheduled` into the sample (the physical delay since the tick, the plant's
//!   own wake lateness included; clipped to [0, Ts]) and the torque in force before it goes on
//!   until then; on a miss the torque in force goes on until the deadline instant and the
//!   fallback from there to the end of the sample. The deadline keeps its own base,
//!   `max(scheduled, wake)`: the verdict is about the controller, the actuation about physics.
//! * **Fallback.** `hold` keeps the torque in force; `zero` switches to zero torque. At cycle 0
//!   the torque in force is zero.
//! * **Lost.** `loop.max_consecutive_misses` (or `loop.controller_lost_after_ms` in periods) misses in a row (exactly that many) end the run:
//!   the controller is lost. With `late = "apply"` late commands still act, so the count is of
//!   cycles in a row whose wait took no command at all ([`TimingMachine::silent_streak`]): the
//!   controller is lost when it is silent, not when it is merely late. That cycle is still
//!   integrated (with the fallback) and logged. 0 disables the stop.
//! * **Lockstep** waits for every torque, bounded by the watchdog (`loop.watchdog_ms` after the
//!   state's publication); every torque acts over its whole sample, so the trajectory is the one
//!   of `anpid sim`. A non-finite or flagged torque ends a lockstep run: a fallback would break
//!   lockstep ≡ `sim`.

use crate::config::{ActuationMode, Config, Fallback, LatePolicy, LoopMode, Overrun};

/// Where the torque in force came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TorqueSource {
    /// A command of the controller (its cycle is in [`Switch::command_cycle`]).
    Controller,
    /// The fallback `hold`: the torque in force was kept.
    Hold,
    /// The fallback `zero`, or nothing at all yet (cycle 0).
    #[default]
    Zero,
}

impl TorqueSource {
    pub fn is_fallback(self) -> bool {
        self != Self::Controller
    }
}

/// From `offset_ns` into the sample on, `tau` (before the plant's noise) acts.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Switch {
    pub offset_ns: u64,
    pub tau: [f64; 2],
    pub source: TorqueSource,
    /// The cycle of the command, for [`TorqueSource::Controller`] and a held command.
    pub command_cycle: Option<u64>,
}

/// How many switches one sample holds: as many as a cycle record carries, in every runner, so
/// that a re-simulation of a real run decides as the plant did. Without `late = "apply"` a
/// sample needs at most two (the torque in force, then the command or the fallback). An
/// arrival that finds the list full takes effect at the start of the next sample (counted in
/// [`CycleVerdict::deferred_switches`]), so the rule stays exact and defined.
pub const MAX_SWITCHES: usize = crate::wire::WIRE_SWITCHES;

/// The piecewise-constant torque of one sample, in time order, the first at offset 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Switches {
    len: usize,
    items: [Switch; MAX_SWITCHES],
}

impl Default for Switches {
    fn default() -> Self {
        Self {
            len: 0,
            items: [Switch::default(); MAX_SWITCHES],
        }
    }
}

impl Switches {
    /// A sample with one torque throughout.
    pub fn single(switch: Switch) -> Self {
        let mut switches = Self::default();
        switches.items[0] = Switch {
            offset_ns: 0,
            ..switch
        };
        switches.len = 1;
        switches
    }

    pub fn as_slice(&self) -> &[Switch] {
        &self.items[..self.len]
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The torque in force at the end of the sample.
    pub fn last(&self) -> Switch {
        self.items[self.len.saturating_sub(1)]
    }

    /// Appends a switch read back from a record (a log, a message); beyond the capacity it is
    /// dropped — records never hold more than the machine made.
    pub fn push_logged(&mut self, switch: Switch) {
        if self.len < MAX_SWITCHES {
            self.items[self.len] = switch;
            self.len += 1;
        }
    }

    /// Appends a switch at `offset_ns` (≥ the last one's). A switch at the same instant as the
    /// last replaces it (a zero-length segment takes no integration step). False when full.
    fn push(&mut self, switch: Switch) -> bool {
        if self.len > 0 && self.items[self.len - 1].offset_ns == switch.offset_ns {
            self.items[self.len - 1] = switch;
            return true;
        }
        if self.len == MAX_SWITCHES {
            return false;
        }
        self.items[self.len] = switch;
        self.len += 1;
        true
    }
}

/// Everything the rules depend on, taken once from the configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimingRules {
    pub mode: LoopMode,
    /// Ticks on the absolute grid; false runs free (no grid, no deadline, lockstep).
    pub paced: bool,
    pub period_ns: u64,
    /// `deadline_fraction · Ts` in ns.
    pub deadline_ns: u64,
    /// Lockstep: how long after the state's publication the plant waits for a torque.
    pub watchdog_ns: u64,
    pub fallback: Fallback,
    /// 0: the controller is never declared lost ([`crate::config::LoopSettings::miss_limit`]).
    pub max_consecutive_misses: u64,
    pub overrun: Overrun,
    pub actuation: ActuationMode,
    pub late: LatePolicy,
}

impl TimingRules {
    pub fn from_config(config: &Config) -> Self {
        let deadline_mode = config.loop_.mode == LoopMode::Deadline && config.loop_.paced;
        Self {
            mode: if deadline_mode {
                LoopMode::Deadline
            } else {
                LoopMode::Lockstep
            },
            paced: config.loop_.paced,
            period_ns: config.period_ns(),
            deadline_ns: config.deadline_ns(),
            watchdog_ns: config.loop_.watchdog_ms.saturating_mul(1_000_000),
            fallback: config.loop_.fallback,
            max_consecutive_misses: config.loop_.miss_limit(config.run.ts_s).cycles,
            overrun: config.loop_.overrun,
            actuation: config.loop_.resolved_actuation(),
            late: config.loop_.late,
        }
    }

    fn deadline_mode(&self) -> bool {
        self.mode == LoopMode::Deadline
    }
}

/// A torque as the plant received it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arrival {
    /// The cycle the controller computed it for.
    pub cycle: u64,
    /// When the plant took it from the channel.
    pub received_ns: u64,
    pub tau: [f64; 2],
    /// Finite and not flagged by the controller.
    pub valid: bool,
}

/// A torque that was not on time, with its own cycle and receive stamp: what makes a miss
/// re-checkable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LateTorque {
    pub cycle: u64,
    pub received_ns: u64,
    /// The cycle in whose wait the plant received it.
    pub received_in_cycle: u64,
    pub valid: bool,
    /// It acted (`late = "apply"`); otherwise it was discarded.
    pub applied: bool,
    /// Set by the loop when this is the first arrival of a torque whose own cycle took none:
    /// its round trip, which that cycle's record could not hold. The machine leaves it unset
    /// (it never sees the stamps).
    pub first_arrival: Option<FirstArrival>,
}

/// The stamps of a torque that first reached the plant after its own cycle's wait had ended,
/// on the plant's clock: with [`LateTorque::received_ns`] they make the round trip and the
/// torque transfer of its cycle (`crate::platform::latency::LatencyHistograms::record_late_arrival`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FirstArrival {
    /// When the plant published the state of the torque's own cycle.
    pub state_published_ns: u64,
    /// When the controller published the torque (0: unknown).
    pub torque_published_ns: u64,
}

/// What the driver does after handing the machine one arrival.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArrivalOutcome {
    /// The torque of the current cycle: the wait is over (on time or not).
    Current { on_time: bool },
    /// A torque of an earlier cycle: log it and go on waiting. (Torque k itself, when it
    /// arrives after its deadline, is [`ArrivalOutcome::Current`] with `on_time: false`; its
    /// stamp is in the cycle's own record.)
    Late(LateTorque),
    /// A torque of a cycle that has not started: the controller is out of step.
    Future,
}

/// Why a cycle's torque did not act.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    OnTime,
    /// Deadline mode: no torque k by the deadline.
    Missed,
    /// Deadline mode: torque k arrived, after the deadline.
    MissedLate,
    /// Deadline mode: torque k arrived in time but was not finite or was flagged.
    MissedInvalid,
    /// Lockstep: no torque within the watchdog. The run ends.
    Watchdog,
    /// Lockstep: torque k was not finite or was flagged. The run ends.
    Invalid,
}

impl Verdict {
    pub fn is_miss(self) -> bool {
        matches!(self, Self::Missed | Self::MissedLate | Self::MissedInvalid)
    }

    /// Whether the run cannot go on after this cycle.
    pub fn ends_run(self) -> bool {
        matches!(self, Self::Watchdog | Self::Invalid)
    }

    /// A stable snake-case name for logs and reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::OnTime => "on_time",
            Self::Missed => "missed",
            Self::MissedLate => "missed_late",
            Self::MissedInvalid => "missed_invalid",
            Self::Watchdog => "watchdog",
            Self::Invalid => "invalid",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        [
            Self::OnTime,
            Self::Missed,
            Self::MissedLate,
            Self::MissedInvalid,
            Self::Watchdog,
            Self::Invalid,
        ]
        .into_iter()
        .find(|verdict| verdict.name() == name)
    }
}

/// The verdict record of one cycle: what the logger stores, and what a re-check recomputes
/// from the stamps alone.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleVerdict {
    pub cycle: u64,
    pub scheduled_ns: u64,
    pub wake_ns: u64,
    /// Deadline mode only.
    pub deadline_ns: Option<u64>,
    /// When the plant's wait for torque k ended (torque k taken, or the limit reached).
    pub wait_end_ns: u64,
    /// When the plant took torque k, if it did so during this cycle's wait.
    pub torque_received_ns: Option<u64>,
    /// Whether that torque was finite and not flagged (true when none was taken).
    pub torque_valid: bool,
    pub verdict: Verdict,
    /// What the sample resolved to: the controller's command, or the fallback.
    pub source: TorqueSource,
    /// Late torques seen during this cycle's wait that did not act (torque k itself included
    /// when it came after its deadline).
    pub late_discarded: u32,
    /// Late torques that acted in this sample (`late = "apply"`).
    pub late_applied: u32,
    /// Arrivals that found the switch list full and act from the next sample on.
    pub deferred_switches: u32,
    /// Grid ticks dropped after this cycle's wake-up (`overrun = "skip"`).
    pub skipped_ticks: u64,
    /// Consecutive misses up to and including this cycle.
    pub miss_streak: u64,
    /// This cycle made the streak that loses the controller (the miss streak, or with
    /// `late = "apply"` the silent streak, [`TimingMachine::silent_streak`]) reach `max_consecutive_misses`: the run ends after it.
    pub controller_lost: bool,
    pub switches: Switches,
}

/// Totals over the run, kept by the machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TimingCounters {
    pub cycles: u64,
    pub deadline_misses: u64,
    pub late_discarded: u64,
    pub late_applied: u64,
    pub skipped_ticks: u64,
    pub longest_miss_streak: u64,
}

/// The cycle being run.
#[derive(Debug, Clone, Copy, Default)]
struct Open {
    scheduled_ns: u64,
    wake_ns: u64,
    deadline_ns: Option<u64>,
    /// Torque k: its stamp, whether it was on time, whether it was valid.
    current: Option<(u64, bool, bool)>,
    late_discarded: u32,
    late_applied: u32,
    deferred: u32,
}

/// The streaks before a cycle the machine takes up at ([`TimingMachine::resume_at`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Streaks {
    /// Deadline misses in a row.
    pub misses: u64,
    /// Cycles in a row whose wait took no command ([`TimingMachine::silent_streak`]).
    pub silent: u64,
}

/// The timing rules with their state: feed it one cycle at a time.
///
/// ```text
/// let scheduled = machine.next_scheduled_ns();       // plant: sleep until then
/// let limit = machine.begin_cycle(scheduled, wake, published);
/// while let Some(torque) = wait_until(limit) {       // each torque the plant takes
///     match machine.arrival(&torque) { Current { .. } => break, Late(late) => log(late), Future => fail }
/// }
/// let verdict = machine.end_cycle(wait_end);          // integrate verdict.switches, log verdict
/// ```
#[derive(Debug, Clone)]
pub struct TimingMachine {
    rules: TimingRules,
    /// The grid: cycle `anchor_cycle` was scheduled at `anchor_ns` with `anchor_skipped`
    /// ticks skipped before it.
    anchor_ns: u64,
    anchor_cycle: u64,
    anchor_skipped: u64,
    cycle: u64,
    counters: TimingCounters,
    streak: u64,
    silent_streak: u64,
    /// The torque acting at the end of the last sample.
    in_force: Switch,
    /// The newest command that has acted (for `late = "apply"`).
    newest_applied: Option<u64>,
    /// An arrival that found the last sample's switch list full.
    deferred: Option<Switch>,
    switches: Switches,
    open: Open,
}

impl CycleVerdict {
    /// How many late-torque records this cycle's wait produced: its late torques, less torque
    /// k itself when it came after its deadline (counted late, but held in this record).
    pub fn late_records(&self) -> u32 {
        let own = u32::from(matches!(
            self.verdict,
            Verdict::MissedLate | Verdict::MissedInvalid
        ));
        (self.late_discarded + self.late_applied).saturating_sub(own)
    }

    /// Whether this cycle's wait took a command of the controller, on time or late: the rule
    /// of the silent streak, readable from the record alone.
    pub fn took_a_command(&self) -> bool {
        took_a_command(
            self.torque_received_ns,
            self.late_discarded,
            self.late_applied,
        )
    }
}

/// A wait took a command when it took torque k (on time or not) or a late one of any cycle.
fn took_a_command(torque_received_ns: Option<u64>, late_discarded: u32, late_applied: u32) -> bool {
    torque_received_ns.is_some() || late_discarded > 0 || late_applied > 0
}

impl TimingMachine {
    /// A machine whose grid starts at `t0_ns` (the first tick).
    pub fn new(rules: TimingRules, t0_ns: u64) -> Self {
        Self {
            rules,
            anchor_ns: t0_ns,
            anchor_cycle: 0,
            anchor_skipped: 0,
            cycle: 0,
            counters: TimingCounters::default(),
            streak: 0,
            silent_streak: 0,
            in_force: Switch::default(),
            newest_applied: None,
            deferred: None,
            switches: Switches::default(),
            open: Open::default(),
        }
    }

    pub fn rules(&self) -> &TimingRules {
        &self.rules
    }

    /// The cycle about to run (or running).
    pub fn cycle(&self) -> u64 {
        self.cycle
    }

    pub fn counters(&self) -> TimingCounters {
        self.counters
    }

    /// Consecutive cycles up to and including the last completed one whose wait took no
    /// command at all, neither torque k nor a late one ([`CycleVerdict::took_a_command`]):
    /// with `late = "apply"`, the streak that loses the controller. Not in the cycle record:
    /// recomputable from the records before.
    pub fn silent_streak(&self) -> u64 {
        self.silent_streak
    }

    /// The torque acting at the end of the last completed sample.
    pub fn torque_in_force(&self) -> Switch {
        self.in_force
    }

    /// The grid tick of the next cycle: `t0 + (k + skipped)·Ts`.
    pub fn next_scheduled_ns(&self) -> u64 {
        self.tick_ns(self.cycle, self.counters.skipped_ticks)
    }

    fn tick_ns(&self, cycle: u64, skipped: u64) -> u64 {
        let ticks = (cycle - self.anchor_cycle) + (skipped - self.anchor_skipped);
        self.anchor_ns + ticks * self.rules.period_ns
    }

    /// Continues at `cycle`, scheduled at `scheduled_ns`, after a stretch the machine did not
    /// see (a re-check of a log with lost records): the history it cannot recompute — the miss
    /// and silent streaks before the cycle and the torque in force — is taken as given.
    pub fn resume_at(&mut self, cycle: u64, scheduled_ns: u64, before: Streaks, in_force: Switch) {
        self.cycle = cycle;
        self.anchor_cycle = cycle;
        self.anchor_ns = scheduled_ns;
        self.anchor_skipped = self.counters.skipped_ticks;
        self.streak = before.misses;
        self.silent_streak = before.silent;
        self.in_force = in_force;
        self.deferred = None;
        self.newest_applied = in_force.command_cycle;
    }

    /// `overrun = "skip"`: the grid ticks the current cycle's late wake-up slept through.
    fn ticks_to_skip(&self) -> u64 {
        if self.rules.paced && self.rules.overrun == Overrun::Skip {
            self.open.wake_ns.saturating_sub(self.open.scheduled_ns) / self.rules.period_ns.max(1)
        } else {
            0
        }
    }

    /// During a cycle: the tick of the cycle after it, skipped ticks included.
    pub fn following_tick_ns(&self) -> u64 {
        self.tick_ns(
            self.cycle + 1,
            self.counters.skipped_ticks + self.ticks_to_skip(),
        )
    }

    /// Starts the next cycle: its tick, when the plant woke, and when it published the state.
    /// Returns the instant until which the plant waits for torque k: the deadline (deadline
    /// mode) or the watchdog limit (lockstep).
    pub fn begin_cycle(&mut self, scheduled_ns: u64, wake_ns: u64, published_ns: u64) -> u64 {
        let deadline_ns = self
            .rules
            .deadline_mode()
            .then(|| scheduled_ns.max(wake_ns) + self.rules.deadline_ns);
        self.switches = Switches::single(self.deferred.take().unwrap_or(self.in_force));
        self.open = Open {
            scheduled_ns,
            wake_ns,
            deadline_ns,
            ..Open::default()
        };
        deadline_ns.unwrap_or_else(|| published_ns.saturating_add(self.rules.watchdog_ns))
    }

    /// The sample offset of an instant: `t − scheduled`, clipped to [0, Ts].
    fn offset(&self, instant_ns: u64) -> u64 {
        instant_ns
            .saturating_sub(self.open.scheduled_ns)
            .min(self.rules.period_ns)
    }

    /// Puts a command into the sample from `offset_ns` on (never before the last switch: the
    /// offsets are clipped, time does not run backwards); a full list defers it to the next
    /// sample.
    fn actuate_command(&mut self, arrival: &Arrival, offset_ns: u64) {
        let switch = Switch {
            offset_ns: offset_ns.max(self.switches.last().offset_ns),
            tau: arrival.tau,
            source: TorqueSource::Controller,
            command_cycle: Some(arrival.cycle),
        };
        if !self.switches.push(switch) {
            self.deferred = Some(switch);
            self.open.deferred += 1;
        }
        self.newest_applied = Some(
            self.newest_applied
                .map_or(arrival.cycle, |newest| newest.max(arrival.cycle)),
        );
    }

    /// Hands the machine one torque the plant took during the current cycle's wait.
    pub fn arrival(&mut self, arrival: &Arrival) -> ArrivalOutcome {
        let k = self.cycle;
        if arrival.cycle > k {
            return ArrivalOutcome::Future;
        }
        if arrival.cycle == k && self.open.current.is_none() {
            let in_time = self
                .open
                .deadline_ns
                .is_none_or(|deadline| arrival.received_ns <= deadline);
            let on_time = in_time && arrival.valid;
            self.open.current = Some((arrival.received_ns, on_time, arrival.valid));
            if on_time {
                let offset_ns = match self.rules.actuation {
                    ActuationMode::WholeSample => 0,
                    ActuationMode::AtArrival => self.offset(arrival.received_ns),
                };
                self.actuate_command(arrival, offset_ns);
            } else if self.rules.deadline_mode() {
                self.late(arrival);
            }
            return ArrivalOutcome::Current { on_time };
        }
        // An earlier cycle's torque (or a second copy of this one's).
        let applied = self.late(arrival);
        ArrivalOutcome::Late(LateTorque {
            cycle: arrival.cycle,
            received_ns: arrival.received_ns,
            received_in_cycle: k,
            valid: arrival.valid,
            applied,
            first_arrival: None,
        })
    }

    /// A torque that is not on time: with `late = "apply"` a valid one acts from its arrival
    /// unless a newer command already has; otherwise it is discarded. Counts it and says
    /// whether it acted.
    fn late(&mut self, arrival: &Arrival) -> bool {
        let newer_acted = self.newest_applied.is_some_and(|n| n >= arrival.cycle);
        let applies = self.rules.late == LatePolicy::Apply && arrival.valid && !newer_acted;
        if applies {
            self.actuate_command(arrival, self.offset(arrival.received_ns));
            self.open.late_applied += 1;
        } else {
            self.open.late_discarded += 1;
        }
        applies
    }

    /// Ends the current cycle when the plant's wait ended at `wait_end_ns`: applies the
    /// fallback on a miss, updates the streak and the counters, and returns the verdict.
    pub fn end_cycle(&mut self, wait_end_ns: u64) -> CycleVerdict {
        let open = self.open;
        let verdict = match (open.current, self.rules.deadline_mode()) {
            (Some((_, true, _)), _) => Verdict::OnTime,
            (Some((_, false, false)), true) => Verdict::MissedInvalid,
            (Some((_, false, true)), true) => Verdict::MissedLate,
            (Some(_), false) => Verdict::Invalid,
            (None, true) => Verdict::Missed,
            (None, false) => Verdict::Watchdog,
        };
        let source = if verdict == Verdict::OnTime {
            TorqueSource::Controller
        } else {
            match self.rules.fallback {
                Fallback::Hold => TorqueSource::Hold,
                Fallback::Zero => TorqueSource::Zero,
            }
        };
        if verdict.is_miss() {
            self.apply_fallback();
            self.streak += 1;
            self.counters.deadline_misses += 1;
        } else {
            self.streak = 0;
        }
        self.counters.longest_miss_streak = self.counters.longest_miss_streak.max(self.streak);
        let torque_received_ns = open.current.map(|(received, _, _)| received);
        self.silent_streak =
            if took_a_command(torque_received_ns, open.late_discarded, open.late_applied) {
                0
            } else {
                self.silent_streak + 1
            };
        let limit = self.rules.max_consecutive_misses;
        let controller_lost = limit > 0
            && verdict.is_miss()
            && match self.rules.late {
                LatePolicy::Discard => self.streak == limit,
                LatePolicy::Apply => self.silent_streak == limit,
            };
        let skipped_ticks = self.ticks_to_skip();
        self.counters.skipped_ticks += skipped_ticks;
        self.counters.late_discarded += u64::from(open.late_discarded);
        self.counters.late_applied += u64::from(open.late_applied);
        self.counters.cycles += 1;
        self.in_force = self.switches.last();
        self.open = Open::default();
        let record = CycleVerdict {
            cycle: self.cycle,
            scheduled_ns: open.scheduled_ns,
            wake_ns: open.wake_ns,
            deadline_ns: open.deadline_ns,
            wait_end_ns,
            torque_received_ns,
            torque_valid: open.current.is_none_or(|(_, _, valid)| valid),
            verdict,
            source,
            late_discarded: open.late_discarded,
            late_applied: open.late_applied,
            deferred_switches: open.deferred,
            skipped_ticks,
            miss_streak: self.streak,
            controller_lost,
            switches: self.switches,
        };
        self.cycle += 1;
        record
    }

    /// On a miss. `hold` keeps the torque in force: no switch (so the integration is not split
    /// for nothing). `zero` switches to zero torque: for the whole sample with `whole_sample`,
    /// from the deadline instant with `at_arrival`.
    fn apply_fallback(&mut self) {
        let last = self.switches.last();
        match (self.rules.fallback, self.rules.actuation) {
            (Fallback::Hold, _) => {}
            (Fallback::Zero, ActuationMode::WholeSample) => {
                self.switches = Switches::single(ZERO_TORQUE);
            }
            (Fallback::Zero, ActuationMode::AtArrival) => {
                if last.tau != [0.0; 2] {
                    let instant = self.open.deadline_ns.unwrap_or(self.open.scheduled_ns);
                    let offset_ns = self.offset(instant).max(last.offset_ns);
                    if !self.switches.push(Switch {
                        offset_ns,
                        ..ZERO_TORQUE
                    }) {
                        self.deferred = Some(ZERO_TORQUE);
                    }
                }
            }
        }
    }
}

const ZERO_TORQUE: Switch = Switch {
    offset_ns: 0,
    tau: [0.0; 2],
    source: TorqueSource::Zero,
    command_cycle: None,
};

#[cfg(test)]
mod tests {
    use super::*;

    const TS: u64 = 1_000_000;
    const T0: u64 = 10_000_000;

    fn rules() -> TimingRules {
        TimingRules {
            mode: LoopMode::Deadline,
            paced: true,
            period_ns: TS,
            deadline_ns: TS / 2,
            watchdog_ns: 2_000_000_000,
            fallback: Fallback::Hold,
            max_consecutive_misses: 3,
            overrun: Overrun::Skip,
            actuation: ActuationMode::WholeSample,
            late: LatePolicy::Discard,
        }
    }

    fn torque(cycle: u64, received_ns: u64) -> Arrival {
        Arrival {
            cycle,
            received_ns,
            tau: [cycle as f64 + 1.0, -(cycle as f64) - 1.0],
            valid: true,
        }
    }

    /// A scripted cycle: wake `late_ns` after the tick, take the given torques, end the wait.
    fn run_cycle(
        machine: &mut TimingMachine,
        late_ns: u64,
        arrivals: &[Arrival],
        wait_end_ns: Option<u64>,
    ) -> (CycleVerdict, Vec<ArrivalOutcome>) {
        let scheduled = machine.next_scheduled_ns();
        let wake = scheduled + late_ns;
        let limit = machine.begin_cycle(scheduled, wake, wake + 100);
        let mut outcomes = Vec::new();
        let mut end = limit;
        for arrival in arrivals {
            let outcome = machine.arrival(arrival);
            outcomes.push(outcome);
            if let ArrivalOutcome::Current { .. } = outcome {
                end = arrival.received_ns;
                break;
            }
        }
        (machine.end_cycle(wait_end_ns.unwrap_or(end)), outcomes)
    }

    #[test]
    fn on_time_at_exactly_the_deadline() {
        let mut machine = TimingMachine::new(rules(), T0);
        let deadline = T0 + TS / 2;
        let (verdict, outcomes) = run_cycle(&mut machine, 0, &[torque(0, deadline)], None);
        assert_eq!(outcomes, [ArrivalOutcome::Current { on_time: true }]);
        assert_eq!(verdict.verdict, Verdict::OnTime);
        assert_eq!(verdict.deadline_ns, Some(deadline));
        assert_eq!(verdict.switches.as_slice().len(), 1);
        assert_eq!(verdict.switches.last().tau, [1.0, -1.0]);
        assert_eq!(verdict.source, TorqueSource::Controller);
    }

    #[test]
    fn one_nanosecond_late_is_a_miss() {
        let mut machine = TimingMachine::new(rules(), T0);
        let deadline = T0 + TS / 2;
        let (verdict, outcomes) = run_cycle(&mut machine, 0, &[torque(0, deadline + 1)], None);
        assert_eq!(outcomes, [ArrivalOutcome::Current { on_time: false }]);
        assert_eq!(verdict.verdict, Verdict::MissedLate);
        assert_eq!(verdict.late_discarded, 1);
        assert_eq!(verdict.torque_received_ns, Some(deadline + 1));
        // Hold at cycle 0 holds the zero torque in force.
        assert_eq!(verdict.switches.last().tau, [0.0, 0.0]);
        assert_eq!(verdict.source, TorqueSource::Hold);
        assert_eq!(machine.counters().deadline_misses, 1);
    }

    #[test]
    fn a_torque_taken_after_an_overshooting_wait_is_late_whatever_the_call_returned() {
        // The wait was programmed for the deadline, overshot by 300 µs, and then found the
        // torque in the channel: the stamp decides, so it is a miss.
        let mut machine = TimingMachine::new(rules(), T0);
        let deadline = T0 + TS / 2;
        let (verdict, _) = run_cycle(
            &mut machine,
            0,
            &[torque(0, deadline + 300_000)],
            Some(deadline + 300_000),
        );
        assert_eq!(verdict.verdict, Verdict::MissedLate);
        assert_eq!(verdict.wait_end_ns, deadline + 300_000);
    }

    #[test]
    fn a_late_torque_is_counted_in_the_cycle_where_it_shows_up() {
        let mut machine = TimingMachine::new(rules(), T0);
        // Cycle 0 misses: nothing arrives.
        let (v0, _) = run_cycle(&mut machine, 0, &[], None);
        assert_eq!(v0.verdict, Verdict::Missed);
        assert_eq!(v0.torque_received_ns, None);
        // Torque 0 shows up one cycle later, before torque 1.
        let t1 = machine.next_scheduled_ns();
        let (v1, outcomes) = run_cycle(
            &mut machine,
            0,
            &[torque(0, t1 + 10), torque(1, t1 + 20)],
            None,
        );
        assert_eq!(
            outcomes[0],
            ArrivalOutcome::Late(LateTorque {
                cycle: 0,
                received_ns: t1 + 10,
                received_in_cycle: 1,
                valid: true,
                applied: false,
                first_arrival: None,
            })
        );
        assert_eq!(v1.verdict, Verdict::OnTime);
        assert_eq!(v1.late_discarded, 1);
        assert_eq!(v1.miss_streak, 0);
    }

    #[test]
    fn a_late_torque_three_cycles_later() {
        let mut machine = TimingMachine::new(rules(), T0);
        run_cycle(&mut machine, 0, &[torque(0, T0 + 10)], None);
        run_cycle(&mut machine, 0, &[], None);
        run_cycle(&mut machine, 0, &[], None);
        let t3 = machine.next_scheduled_ns();
        let (v3, outcomes) = run_cycle(&mut machine, 0, &[torque(1, t3 + 5)], None);
        assert!(matches!(
            outcomes[0],
            ArrivalOutcome::Late(LateTorque {
                cycle: 1,
                received_in_cycle: 3,
                ..
            })
        ));
        assert_eq!(v3.late_discarded, 1);
        assert_eq!(v3.verdict, Verdict::Missed);
        assert_eq!(machine.counters().late_discarded, 1);
    }

    #[test]
    fn lost_at_exactly_the_configured_streak() {
        let mut machine = TimingMachine::new(rules(), T0);
        let (a, _) = run_cycle(&mut machine, 0, &[], None);
        let (b, _) = run_cycle(&mut machine, 0, &[], None);
        assert!(!a.controller_lost && !b.controller_lost);
        assert_eq!(b.miss_streak, 2);
        let (c, _) = run_cycle(&mut machine, 0, &[], None);
        assert!(
            c.controller_lost,
            "the third miss in a row loses the controller"
        );
        assert_eq!(c.miss_streak, 3);

        // An on-time cycle resets the streak: two misses after it are not enough.
        let mut machine = TimingMachine::new(rules(), T0);
        run_cycle(&mut machine, 0, &[], None);
        run_cycle(&mut machine, 0, &[], None);
        let t = machine.next_scheduled_ns();
        run_cycle(&mut machine, 0, &[torque(2, t + 1)], None);
        run_cycle(&mut machine, 0, &[], None);
        let (e, _) = run_cycle(&mut machine, 0, &[], None);
        assert!(!e.controller_lost);
        assert_eq!(machine.counters().longest_miss_streak, 2);

        // 0 disables the stop.
        let mut machine = TimingMachine::new(
            TimingRules {
                max_consecutive_misses: 0,
                ..rules()
            },
            T0,
        );
        for _ in 0..100 {
            assert!(!run_cycle(&mut machine, 0, &[], None).0.controller_lost);
        }
    }

    #[test]
    fn skip_versus_catch_up_after_a_two_and_a_half_period_stall() {
        for (overrun, expected_skip, expected_next) in [
            (Overrun::Skip, 2, T0 + 3 * TS),
            (Overrun::CatchUp, 0, T0 + TS),
        ] {
            let mut machine = TimingMachine::new(TimingRules { overrun, ..rules() }, T0);
            let (v, _) = run_cycle(&mut machine, 5 * TS / 2, &[], None);
            assert_eq!(v.skipped_ticks, expected_skip, "{overrun:?}");
            assert_eq!(machine.next_scheduled_ns(), expected_next, "{overrun:?}");
            // The deadline counts from the late wake-up, not from the tick.
            assert_eq!(v.deadline_ns, Some(T0 + 5 * TS / 2 + TS / 2));
        }
    }

    #[test]
    fn hold_versus_zero() {
        for (fallback, expected) in [(Fallback::Hold, [1.0, -1.0]), (Fallback::Zero, [0.0; 2])] {
            let mut machine = TimingMachine::new(
                TimingRules {
                    fallback,
                    ..rules()
                },
                T0,
            );
            run_cycle(&mut machine, 0, &[torque(0, T0 + 1)], None);
            let (v, _) = run_cycle(&mut machine, 0, &[], None);
            assert_eq!(v.switches.as_slice().len(), 1);
            assert_eq!(v.switches.last().tau, expected, "{fallback:?}");
        }
    }

    #[test]
    fn at_arrival_switches_at_the_arrival_and_the_deadline() {
        let at_arrival = TimingRules {
            actuation: ActuationMode::AtArrival,
            fallback: Fallback::Zero,
            ..rules()
        };
        let mut machine = TimingMachine::new(at_arrival, T0);
        let (v0, _) = run_cycle(&mut machine, 0, &[torque(0, T0 + 250_000)], None);
        let s = v0.switches.as_slice();
        assert_eq!(s.len(), 2);
        assert_eq!((s[0].offset_ns, s[0].tau), (0, [0.0; 2]));
        assert_eq!((s[1].offset_ns, s[1].tau), (250_000, [1.0, -1.0]));
        // A miss: the command in force goes on until the deadline, zero from there.
        let (v1, _) = run_cycle(&mut machine, 20_000, &[], None);
        let s = v1.switches.as_slice();
        assert_eq!(s.len(), 2);
        assert_eq!((s[0].offset_ns, s[0].tau), (0, [1.0, -1.0]));
        assert_eq!((s[1].offset_ns, s[1].tau), (20_000 + TS / 2, [0.0; 2]));
        // Arrival at the tick: one switch, no split.
        let t2 = machine.next_scheduled_ns();
        let (v2, _) = run_cycle(&mut machine, 0, &[torque(2, t2)], None);
        assert_eq!(v2.switches.as_slice().len(), 1);
    }

    #[test]
    fn apply_lets_a_late_torque_act_unless_a_newer_one_did() {
        let apply = TimingRules {
            actuation: ActuationMode::AtArrival,
            late: LatePolicy::Apply,
            ..rules()
        };
        let mut machine = TimingMachine::new(apply, T0);
        run_cycle(&mut machine, 0, &[], None);
        let t1 = machine.next_scheduled_ns();
        let (v1, outcomes) = run_cycle(
            &mut machine,
            0,
            &[torque(0, t1 + 100), torque(1, t1 + 200)],
            None,
        );
        assert!(matches!(
            outcomes[0],
            ArrivalOutcome::Late(LateTorque { applied: true, .. })
        ));
        let s = v1.switches.as_slice();
        assert_eq!(s.len(), 3);
        assert_eq!(s[1].offset_ns, 100);
        assert_eq!(s[2].command_cycle, Some(1));
        // Torque 1 has acted: a late copy of torque 0 must not.
        let t2 = machine.next_scheduled_ns();
        let (_, outcomes) = run_cycle(&mut machine, 0, &[torque(0, t2 + 1)], None);
        assert!(matches!(
            outcomes[0],
            ArrivalOutcome::Late(LateTorque { applied: false, .. })
        ));
    }

    #[test]
    fn the_first_cycle_and_lockstep() {
        let lockstep = TimingRules {
            mode: LoopMode::Lockstep,
            ..rules()
        };
        let mut machine = TimingMachine::new(lockstep, T0);
        assert_eq!(machine.next_scheduled_ns(), T0);
        // Lockstep has no deadline: a torque a whole second late is on time.
        let (v, _) = run_cycle(&mut machine, 0, &[torque(0, T0 + 1_000_000_000)], None);
        assert_eq!(v.verdict, Verdict::OnTime);
        assert_eq!(v.deadline_ns, None);
        let (v, _) = run_cycle(&mut machine, 0, &[], None);
        assert_eq!(v.verdict, Verdict::Watchdog);
        assert!(v.verdict.ends_run());
    }

    #[test]
    fn an_invalid_torque_is_a_miss_in_deadline_mode_and_ends_lockstep() {
        let invalid = Arrival {
            valid: false,
            ..torque(0, T0 + 1)
        };
        let mut machine = TimingMachine::new(rules(), T0);
        let (v, _) = run_cycle(&mut machine, 0, &[invalid], None);
        assert_eq!(v.verdict, Verdict::MissedInvalid);
        assert_eq!(v.switches.last().tau, [0.0; 2]);
        let mut machine = TimingMachine::new(
            TimingRules {
                mode: LoopMode::Lockstep,
                ..rules()
            },
            T0,
        );
        let (v, _) = run_cycle(&mut machine, 0, &[invalid], None);
        assert_eq!(v.verdict, Verdict::Invalid);
    }

    #[test]
    fn a_torque_from_the_future_is_refused() {
        let mut machine = TimingMachine::new(rules(), T0);
        let (_, outcomes) = run_cycle(&mut machine, 0, &[torque(5, T0 + 1)], None);
        assert_eq!(outcomes, [ArrivalOutcome::Future]);
    }

    #[test]
    fn a_full_switch_list_defers_to_the_next_sample() {
        let apply = TimingRules {
            actuation: ActuationMode::AtArrival,
            late: LatePolicy::Apply,
            max_consecutive_misses: 0,
            ..rules()
        };
        let mut machine = TimingMachine::new(apply, T0);
        for _ in 0..40 {
            run_cycle(&mut machine, 0, &[], None);
        }
        let t = machine.next_scheduled_ns();
        let burst: Vec<Arrival> = (0..40).map(|j| torque(j, t + 1 + j)).collect();
        let (v, _) = run_cycle(&mut machine, 0, &burst, Some(t + TS / 2));
        assert_eq!(v.switches.len(), MAX_SWITCHES);
        assert_eq!(v.late_applied, 40);
        assert_eq!(v.deferred_switches, 40 - (MAX_SWITCHES as u32 - 1));
        // The newest deferred command is in force from the start of the next sample.
        let (next, _) = run_cycle(&mut machine, 0, &[], None);
        assert_eq!(next.switches.as_slice()[0].command_cycle, Some(39));
    }
}

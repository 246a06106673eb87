//! One control cycle, split into the side each process owns. Written once: the in-process
//! runner ([`crate::sim`]) and the IPC processes both drive exactly these two objects, so a
//! lockstep IPC run and `anpid sim` compute the same numbers.
//!
//! ```text
//! tick k:  plant.sample() ─state_k─► controller.step(state_k) ─τ_k─► timing machine ─switches─►
//!          (q, dq at t_k)            (reference, gain law, NN)        (deadline, fallback)
//!                                                                    plant.actuate(switches)
//!                                                                    (+ w_k, RK4 over the sample)
//! ```
//!
//! The plant owns the noise `w_k` (the actuator's disturbance); the timing rules (which torque
//! acts from when) are [`crate::timing::machine`]'s; the controller owns the reference and its adaptive
//! state.

use nalgebra::Vector2;

use crate::config::Config;
use crate::model::arm::{ArmParams, ArmState, TorqueSwitch, UnreachableError};
use crate::model::control::{Controller, ControllerOutput, SensorSample};
use crate::model::noise::NoiseParams;
use crate::model::reference::{ReferenceSample, ReferenceSpec};
pub use crate::timing::machine::TorqueSource;
use crate::timing::machine::{CycleVerdict, MAX_SWITCHES, Switches};

/// What the plant publishes at tick k.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlantSample {
    pub cycle: u64,
    /// t_k = k · Ts, computed by multiplication, never by summing.
    pub t: f64,
    pub q: [f64; 2],
    pub dq: [f64; 2],
    /// The age (ns) of the last command the plant applied in sample k − 1, as it measured it
    /// from that sample's switches ([`measured_command_age_ns`]): what
    /// [`SensorSample::command_age_s`] is made of. 0 at k = 0 and whenever every torque acts
    /// on its own tick (lockstep, no latency).
    pub command_age_ns: u64,
}

impl PlantSample {
    pub fn is_finite(&self) -> bool {
        self.t.is_finite() && self.q.iter().chain(&self.dq).all(|v| v.is_finite())
    }
}

/// What the plant did in cycle k: the torque in force at the end of the sample plus its own
/// noise. Which torques acted from which instant of the sample is the verdict's
/// ([`CycleVerdict::switches`]), not copied here.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Actuation {
    pub cycle: u64,
    /// What the cycle resolved to: the controller's command on time, else the fallback.
    pub source: TorqueSource,
    /// The noise pair w_k, the same over the whole sample.
    pub noise: [f64; 2],
    /// The torque before noise in force at the end of the sample: the last switch's.
    pub tau: [f64; 2],
}

impl Actuation {
    /// The torque before noise in force at the end of the sample.
    pub fn tau(&self) -> [f64; 2] {
        self.tau
    }

    /// τ + w_k in force at the end of the sample.
    pub fn applied(&self) -> [f64; 2] {
        let tau = self.tau();
        [tau[0] + self.noise[0], tau[1] + self.noise[1]]
    }
}

/// Why the plant cannot go on. `before` is the state it stays in: the one before the sample
/// that failed, as a run's summary reports it.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum PlantFault {
    #[error("cycle {cycle}: torque ({}, {}) is not finite", tau[0], tau[1])]
    NonFiniteTorque {
        cycle: u64,
        tau: [f64; 2],
        before: ArmState,
    },
    #[error("cycle {cycle}: the arm diverged ({quantity} = {value} after the sample)")]
    Diverged {
        cycle: u64,
        quantity: &'static str,
        value: f64,
        before: ArmState,
    },
}

impl PlantFault {
    /// The cycle whose sample failed; the cycles before it completed.
    pub fn cycle(&self) -> u64 {
        match *self {
            Self::NonFiniteTorque { cycle, .. } | Self::Diverged { cycle, .. } => cycle,
        }
    }

    /// The state the plant stays in.
    pub fn before(&self) -> ArmState {
        match *self {
            Self::NonFiniteTorque { before, .. } | Self::Diverged { before, .. } => before,
        }
    }
}

/// The first non-finite quantity of a state, by name.
fn first_non_finite(state: &ArmState) -> Option<(&'static str, f64)> {
    [
        ("q[0]", state.q.x),
        ("q[1]", state.q.y),
        ("dq[0]", state.dq.x),
        ("dq[1]", state.dq.y),
    ]
    .into_iter()
    .find(|(_, value)| !value.is_finite())
}

/// The age (ns) of the last command applied in sample `cycle` = k (the last of its switches
/// that carries a command, a held one too), which the state of cycle k + 1 carries: command j
/// acting from offset o into sample k was `(k − j) Ts + o` on its way. A sample whose switches
/// carry no command (the zero fallback) ages the previous value by a period.
/// Computed from the switches alone, which the log holds, so that a re-simulation and the log
/// check measure the same age.
pub fn measured_command_age_ns(
    cycle: u64,
    switches: &Switches,
    period_ns: u64,
    previous_ns: u64,
) -> u64 {
    let newest = switches
        .as_slice()
        .iter()
        .rev()
        .find_map(|switch| switch.command_cycle.map(|j| (j, switch.offset_ns)));
    match newest {
        Some((j, offset_ns)) if j <= cycle => (cycle - j)
            .saturating_mul(period_ns)
            .saturating_add(offset_ns),
        _ => previous_ns.saturating_add(period_ns),
    }
}

/// The plant's side of the cycle: the arm, its state and the noise.
#[derive(Debug, Clone)]
pub struct PlantSide {
    arm: ArmParams,
    noise: NoiseParams,
    ts: f64,
    period_ns: u64,
    substeps: u32,
    state: ArmState,
    cycle: u64,
    /// [`PlantSample::command_age_ns`] of the current cycle.
    command_age_ns: u64,
}

impl PlantSide {
    /// The arm at rest at q(0) = IK(x_d(0)).
    pub fn new(config: &Config) -> Result<Self, UnreachableError> {
        let start = config.reference.sample(0.0).x;
        let q = config.arm.inverse_kinematics(&start, config.run.elbow)?;
        Ok(Self {
            arm: config.arm,
            noise: config.noise,
            ts: config.run.ts_s,
            period_ns: config.period_ns(),
            substeps: config.run.substeps,
            state: ArmState {
                q,
                dq: Vector2::zeros(),
            },
            cycle: 0,
            command_age_ns: 0,
        })
    }

    pub fn cycle(&self) -> u64 {
        self.cycle
    }

    pub fn state(&self) -> &ArmState {
        &self.state
    }

    /// The state sample of the current cycle k.
    pub fn sample(&self) -> PlantSample {
        PlantSample {
            cycle: self.cycle,
            t: self.cycle as f64 * self.ts,
            q: self.state.q.into(),
            dq: self.state.dq.into(),
            command_age_ns: self.command_age_ns,
        }
    }

    /// Continues at the cycle of `sample` from its logged state (a sliced re-simulation).
    pub fn resume(&mut self, sample: &PlantSample) {
        self.cycle = sample.cycle;
        self.command_age_ns = sample.command_age_ns;
        self.state = ArmState {
            q: Vector2::from(sample.q),
            dq: Vector2::from(sample.dq),
        };
    }

    /// Fault injection for tests (`ANPID_TEST_FAULT`): makes the arm's state non-finite, as a
    /// diverging integration would. Never called outside that hook.
    #[doc(hidden)]
    pub fn inject_non_finite_state(&mut self) {
        self.state.q.x = f64::NAN;
    }

    /// Integrates the sample with one torque throughout (plus the noise): what a lockstep cycle
    /// does, for drivers that need no timing rules (warm-ups, tests).
    pub fn actuate_whole(&mut self, tau: [f64; 2]) -> Result<Actuation, PlantFault> {
        let switch = crate::timing::machine::Switch {
            offset_ns: 0,
            tau,
            source: TorqueSource::Controller,
            command_cycle: Some(self.cycle),
        };
        self.integrate(
            crate::timing::machine::TorqueSource::Controller,
            &Switches::single(switch),
        )
    }

    /// Integrates over [t_k, t_k+1] with the verdict's switches plus the noise w_k (the same
    /// over the whole sample), and advances to cycle k+1. A non-finite torque or a non-finite
    /// state after the sample is a fault: the state is not advanced past it.
    pub fn actuate(&mut self, verdict: &CycleVerdict) -> Result<Actuation, PlantFault> {
        self.integrate(verdict.source, &verdict.switches)
    }

    fn integrate(
        &mut self,
        source: TorqueSource,
        switches: &Switches,
    ) -> Result<Actuation, PlantFault> {
        let noise = self.noise.torque_noise(self.cycle);
        let mut applied = [TorqueSwitch {
            offset_ns: 0,
            applied: Vector2::zeros(),
        }; MAX_SWITCHES];
        let list = switches.as_slice();
        for (out, switch) in applied.iter_mut().zip(list) {
            if !switch.tau.iter().all(|v| v.is_finite()) {
                return Err(PlantFault::NonFiniteTorque {
                    cycle: self.cycle,
                    tau: switch.tau,
                    before: self.state,
                });
            }
            *out = TorqueSwitch {
                offset_ns: switch.offset_ns,
                applied: Vector2::new(switch.tau[0] + noise[0], switch.tau[1] + noise[1]),
            };
        }
        let next = self.arm.integrate_switched(
            &self.state,
            &applied[..list.len()],
            self.ts,
            self.period_ns,
            self.substeps,
        );
        if let Some((quantity, value)) = first_non_finite(&next) {
            return Err(PlantFault::Diverged {
                cycle: self.cycle,
                quantity,
                value,
                before: self.state,
            });
        }
        self.state = next;
        self.command_age_ns =
            measured_command_age_ns(self.cycle, switches, self.period_ns, self.command_age_ns);
        let actuation = Actuation {
            cycle: self.cycle,
            source,
            noise,
            tau: switches.last().tau,
        };
        self.cycle += 1;
        Ok(actuation)
    }
}

/// Why a [`CycleController`] could not answer a state: a foreign controller process that
/// failed or went silent. A built-in controller never fails.
pub type StepError = Box<dyn std::error::Error + Send + Sync>;

/// The controller side of a cycle, as every runner drives it: `sim` and `table1`
/// ([`crate::sim`]), the controller process (`crate::process::controller::serve`), `replay`
/// and `--resim` (`crate::analysis::replay`), and a foreign controller process put in the loop
/// (`crate::process::external_replay`). [`ControllerSide`] is the one for every
/// [`Controller`], built-in or yours.
pub trait CycleController {
    /// τ_k and its internals for the state of cycle k, and the reference sample the tracking
    /// error is measured against. Deterministic (the same states in, the same outputs out) for
    /// the run's log to replay; no I/O, no allocation, when it runs on the real-time path. An
    /// error ends the run.
    fn step_cycle(
        &mut self,
        sample: &PlantSample,
    ) -> Result<(ControllerOutput, ReferenceSample), StepError>;

    /// The name the controller's snapshots are logged under (`/controller/snapshot`); None, the
    /// default: it has no state the runner can see, publishes no snapshot, and slices of its
    /// log replay from cycle 0.
    fn snapshot_name(&self) -> Option<&str> {
        None
    }

    /// Its state before the next step, into `out` (cleared first): what its restore reads
    /// ([`Controller::snapshot`]). No allocation within `out`'s capacity.
    fn snapshot(&self, out: &mut Vec<f64>) {
        out.clear();
    }

    /// Steps a copy a few times before a real-time loop starts, so that its first cycle does
    /// not pay for the first calls into libm (lazy symbol binding) and cold caches. The state
    /// of `self` is untouched. The default does nothing.
    fn warm_up(&self) {}
}

impl<C: CycleController + ?Sized> CycleController for &mut C {
    fn step_cycle(
        &mut self,
        sample: &PlantSample,
    ) -> Result<(ControllerOutput, ReferenceSample), StepError> {
        (**self).step_cycle(sample)
    }

    fn snapshot_name(&self) -> Option<&str> {
        (**self).snapshot_name()
    }

    fn snapshot(&self, out: &mut Vec<f64>) {
        (**self).snapshot(out);
    }

    fn warm_up(&self) {
        (**self).warm_up();
    }
}

impl CycleController for ControllerSide {
    fn step_cycle(
        &mut self,
        sample: &PlantSample,
    ) -> Result<(ControllerOutput, ReferenceSample), StepError> {
        Ok(self.step_with_reference(sample))
    }

    fn snapshot_name(&self) -> Option<&str> {
        Some(self.controller().name())
    }

    fn snapshot(&self, out: &mut Vec<f64>) {
        ControllerSide::snapshot(self, out);
    }

    fn warm_up(&self) {
        let mut copy = self.clone();
        let mut sample = PlantSample {
            q: [0.1, 1.0],
            ..Default::default()
        };
        for cycle in 0..8 {
            sample.cycle = cycle;
            std::hint::black_box(copy.step(&sample));
        }
    }
}

/// The controller's side of the cycle: the reference and the controller, a built-in one or
/// yours (any [`Controller`]).
#[derive(Debug, Clone)]
pub struct ControllerSide {
    controller: Box<dyn Controller>,
    reference: ReferenceSpec,
}

impl ControllerSide {
    /// The built-in controller that `run.controller` names, on the configured reference.
    pub fn new(config: &Config) -> Self {
        Self::with_controller(
            crate::config::builtin::from_config(config),
            config.reference.clone(),
        )
    }

    /// Any controller against a reference.
    pub fn with_controller(controller: Box<dyn Controller>, reference: ReferenceSpec) -> Self {
        Self {
            controller,
            reference,
        }
    }

    pub fn controller(&self) -> &dyn Controller {
        self.controller.as_ref()
    }

    /// The controller's adaptive state, flattened into `out`: what `/controller/snapshot`
    /// logs. Restoring it with [`Self::restore`] continues bit for bit.
    pub fn snapshot(&self, out: &mut Vec<f64>) {
        self.controller.snapshot(out);
    }

    /// Continues from a snapshot taken by [`Self::snapshot`] of the same controller.
    pub fn restore(
        &mut self,
        values: &[f64],
    ) -> Result<(), crate::model::control::SnapshotLengthError> {
        self.controller.restore(values)
    }

    /// τ_k and its internals for the state sample of cycle k.
    pub fn step(&mut self, sample: &PlantSample) -> ControllerOutput {
        self.step_with_reference(sample).0
    }

    /// [`Self::step`] and the reference sample the controller was given, so that a runner can
    /// measure the tracking error itself rather than take the controller's word for it.
    pub fn step_with_reference(
        &mut self,
        sample: &PlantSample,
    ) -> (ControllerOutput, ReferenceSample) {
        let reference = self.reference.sample(sample.t);
        let sensor = SensorSample {
            q: Vector2::from(sample.q),
            dq: Vector2::from(sample.dq),
            command_age_s: sample.command_age_ns as f64 * 1e-9,
        };
        (
            self.controller.step(&sensor, sample.t, &reference),
            reference,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::timing::machine::Switch;

    const PERIOD: u64 = 1_000_000;

    fn switch(offset_ns: u64, command_cycle: Option<u64>) -> Switch {
        Switch {
            offset_ns,
            tau: [0.0; 2],
            source: if command_cycle.is_some() {
                TorqueSource::Controller
            } else {
                TorqueSource::Zero
            },
            command_cycle,
        }
    }

    #[test]
    fn a_commands_age_is_counted_from_its_own_tick_to_where_it_acted() {
        // Command 7 acting 250 µs into sample 7: on time, 250 µs old.
        let on_time = Switches::single(switch(0, Some(6)));
        let mut late = on_time;
        late.push_logged(switch(250_000, Some(7)));
        assert_eq!(measured_command_age_ns(7, &late, PERIOD, 0), 250_000);
        // Command 4 acting 100 µs into sample 7 (late = apply): 3.1 ms on its way.
        let mut older = on_time;
        older.push_logged(switch(100_000, Some(4)));
        assert_eq!(measured_command_age_ns(7, &older, PERIOD, 0), 3_100_000);
        // The held command 6 throughout sample 7: a period old.
        assert_eq!(measured_command_age_ns(7, &on_time, PERIOD, 0), PERIOD);
        // The last switch that carries a command counts, not a zero fallback after it.
        let mut zeroed = late;
        zeroed.push_logged(switch(900_000, None));
        assert_eq!(measured_command_age_ns(7, &zeroed, PERIOD, 0), 250_000);
        // No command in the sample: the previous age, a period older.
        let zero = Switches::single(switch(0, None));
        assert_eq!(measured_command_age_ns(7, &zero, PERIOD, 400), PERIOD + 400);
        // A command from the future (a corrupt record) is not an age.
        let future = Switches::single(switch(0, Some(9)));
        assert_eq!(
            measured_command_age_ns(7, &future, PERIOD, 400),
            PERIOD + 400
        );
    }

    #[test]
    fn the_plant_carries_the_age_into_the_next_state_and_a_resume_takes_it_up() {
        let config = Config::load(None, &[]).unwrap();
        let mut plant = PlantSide::new(&config).unwrap();
        assert_eq!(plant.sample().command_age_ns, 0);
        let mut switches = Switches::single(switch(0, None));
        switches.push_logged(switch(300_000, Some(0)));
        plant
            .integrate(TorqueSource::Controller, &switches)
            .unwrap();
        assert_eq!(plant.sample().command_age_ns, 300_000);
        // Lockstep: every torque on its tick, age 0.
        plant.actuate_whole([0.0; 2]).unwrap();
        assert_eq!(plant.sample().command_age_ns, 0);
        let logged = PlantSample {
            command_age_ns: 1_234,
            ..plant.sample()
        };
        let mut resumed = PlantSide::new(&config).unwrap();
        resumed.resume(&logged);
        assert_eq!(resumed.sample(), logged);
    }
}

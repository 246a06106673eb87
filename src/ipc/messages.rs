//! Filling and reading the shared-memory messages whose layouts [`crate::wire`] defines: from
//! and into the cycle's samples, commands, verdicts and switches.
//!
//! Per cycle k:
//! - the plant publishes [`StateMsg`] k (to the controller and the logger);
//! - the controller publishes [`CommandMsg`] k (to the plant and the logger);
//! - the plant publishes [`CycleMsg`] k once it has integrated cycle k (to the logger): what it
//!   applied, every stamp of the cycle (including the torque-received stamp it learns last) and
//!   the timing machine's verdict;
//! - the plant publishes a [`LateTorqueMsg`] for every torque that was not on time, with its own
//!   cycle and receive stamp, so that every miss can be re-checked from the log;
//! - now and then the plant publishes a [`ProgressMsg`] for progress displays, on a channel of
//!   its own that may drop samples, so that no display can slow the loop;
//! - every `log.snapshot_interval_s` the controller may publish a [`SnapshotMsg`] (to the
//!   logger): its state before it steps that cycle, where a sliced replay of the log starts.

use crate::model::control::ControllerOutput;
use crate::timing::cycle::{Actuation, PlantSample};
use crate::timing::machine::{
    CycleVerdict, FirstArrival, LateTorque, Switch, Switches, TorqueSource, Verdict,
};
use crate::wire::{
    CommandMsg, CycleMsg, CycleStamps, HELLO_NAME_BYTES, LateTorqueMsg, SNAPSHOT_MAX_VALUES,
    SNAPSHOT_NAME_BYTES, SnapshotMsg, StateMsg, SwitchMsg, WIRE_SWITCHES, command_flags, kind,
    source,
};

impl StateMsg {
    pub fn sample(&self) -> PlantSample {
        PlantSample {
            cycle: self.cycle,
            t: self.t,
            q: self.q,
            dq: self.dq,
            command_age_ns: self.command_age_ns,
        }
    }

    pub fn from_sample(sample: &PlantSample) -> Self {
        Self {
            cycle: sample.cycle,
            kind: kind::SAMPLE,
            t: sample.t,
            q: sample.q,
            dq: sample.dq,
            command_age_ns: sample.command_age_ns,
            ..Self::default()
        }
    }
}

impl CommandMsg {
    /// The command for `output`. A non-finite τ is never published: it becomes zero, flagged.
    pub fn from_output(cycle: u64, output: &ControllerOutput) -> Self {
        let mut signals = output.signals();
        let finite = signals[0].iter().all(|v| v.is_finite());
        if !finite {
            signals[0] = [0.0; 2];
        }
        Self {
            cycle,
            kind: kind::SAMPLE,
            flags: if finite { 0 } else { command_flags::NOT_FINITE },
            t: output.t,
            signals,
            state_published_ns: 0,
            state_received_ns: 0,
            published_ns: 0,
        }
    }

    pub fn tau(&self) -> [f64; 2] {
        self.signals[0]
    }

    /// Finite and not flagged: a torque the plant may apply.
    pub fn is_valid(&self) -> bool {
        self.flags & command_flags::NOT_FINITE == 0 && self.tau().iter().all(|v| v.is_finite())
    }

    pub fn output(&self) -> ControllerOutput {
        ControllerOutput::from_signals(self.t, &self.signals)
    }
}

pub fn source_code(source: TorqueSource) -> u32 {
    match source {
        TorqueSource::Controller => source::CONTROLLER,
        TorqueSource::Hold => source::HOLD,
        TorqueSource::Zero => source::ZERO,
    }
}

pub fn source_from_code(code: u32) -> Option<TorqueSource> {
    match code {
        source::CONTROLLER => Some(TorqueSource::Controller),
        source::HOLD => Some(TorqueSource::Hold),
        source::ZERO => Some(TorqueSource::Zero),
        _ => None,
    }
}

/// `Verdict` on the wire.
pub fn verdict_code(verdict: Verdict) -> u32 {
    match verdict {
        Verdict::OnTime => 0,
        Verdict::Missed => 1,
        Verdict::MissedLate => 2,
        Verdict::MissedInvalid => 3,
        Verdict::Watchdog => 4,
        Verdict::Invalid => 5,
    }
}

pub fn verdict_from_code(code: u32) -> Option<Verdict> {
    Some(match code {
        0 => Verdict::OnTime,
        1 => Verdict::Missed,
        2 => Verdict::MissedLate,
        3 => Verdict::MissedInvalid,
        4 => Verdict::Watchdog,
        5 => Verdict::Invalid,
        _ => return None,
    })
}

/// A verdict with more switches than a cycle record carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error(
    "cycle {cycle}: {count} torque switches, more than the {WIRE_SWITCHES} a cycle record carries"
)]
pub struct TooManySwitchesError {
    pub cycle: u64,
    pub count: usize,
}

impl CycleMsg {
    pub fn new(
        sample: &PlantSample,
        actuation: &Actuation,
        verdict: &CycleVerdict,
        stamps: CycleStamps,
    ) -> Result<Self, TooManySwitchesError> {
        let switches = verdict.switches.as_slice();
        if switches.len() > WIRE_SWITCHES {
            return Err(TooManySwitchesError {
                cycle: sample.cycle,
                count: switches.len(),
            });
        }
        let mut wire = [SwitchMsg::default(); WIRE_SWITCHES];
        for (out, switch) in wire.iter_mut().zip(switches) {
            *out = SwitchMsg {
                offset_ns: switch.offset_ns,
                tau: switch.tau,
                source: source_code(switch.source),
                has_command: u32::from(switch.command_cycle.is_some()),
                command_cycle: switch.command_cycle.unwrap_or(0),
            };
        }
        Ok(Self {
            cycle: sample.cycle,
            kind: kind::SAMPLE,
            source: source_code(actuation.source),
            t: sample.t,
            q: sample.q,
            dq: sample.dq,
            noise: actuation.noise,
            stamps,
            deadline_ns: verdict.deadline_ns.unwrap_or(0),
            wait_end_ns: verdict.wait_end_ns,
            skipped_ticks: verdict.skipped_ticks,
            miss_streak: verdict.miss_streak,
            verdict: verdict_code(verdict.verdict),
            late_discarded: verdict.late_discarded,
            late_applied: verdict.late_applied,
            deferred_switches: verdict.deferred_switches,
            controller_lost: u32::from(verdict.controller_lost),
            switch_count: switches.len() as u32,
            torque_valid: u32::from(verdict.torque_valid),
            _reserved: 0,
            switches: wire,
            command_age_ns: sample.command_age_ns,
        })
    }

    pub fn sample(&self) -> PlantSample {
        PlantSample {
            cycle: self.cycle,
            t: self.t,
            q: self.q,
            dq: self.dq,
            command_age_ns: self.command_age_ns,
        }
    }

    fn switches(&self) -> Switches {
        let mut switches = Switches::default();
        let count = (self.switch_count as usize).min(WIRE_SWITCHES);
        for wire in &self.switches[..count] {
            switches.push_logged(Switch {
                offset_ns: wire.offset_ns,
                tau: wire.tau,
                source: source_from_code(wire.source).unwrap_or_default(),
                command_cycle: (wire.has_command != 0).then_some(wire.command_cycle),
            });
        }
        switches
    }

    pub fn actuation(&self) -> Actuation {
        Actuation {
            cycle: self.cycle,
            source: source_from_code(self.source).unwrap_or_default(),
            noise: self.noise,
            tau: self.switches().last().tau,
        }
    }

    /// The verdict record as the plant's machine produced it.
    pub fn verdict(&self) -> CycleVerdict {
        CycleVerdict {
            cycle: self.cycle,
            scheduled_ns: self.stamps.scheduled_ns,
            wake_ns: self.stamps.wake_ns,
            deadline_ns: (self.deadline_ns != 0).then_some(self.deadline_ns),
            wait_end_ns: self.wait_end_ns,
            torque_received_ns: (self.stamps.torque_received_ns != 0)
                .then_some(self.stamps.torque_received_ns),
            torque_valid: self.torque_valid != 0,
            verdict: verdict_from_code(self.verdict).unwrap_or(Verdict::Missed),
            source: source_from_code(self.source).unwrap_or_default(),
            late_discarded: self.late_discarded,
            late_applied: self.late_applied,
            deferred_switches: self.deferred_switches,
            skipped_ticks: self.skipped_ticks,
            miss_streak: self.miss_streak,
            controller_lost: self.controller_lost != 0,
            switches: self.switches(),
        }
    }
}

impl LateTorqueMsg {
    pub fn new(late: &LateTorque, index: u64) -> Self {
        let first = late.first_arrival;
        Self {
            cycle: late.cycle,
            received_ns: late.received_ns,
            received_in_cycle: late.received_in_cycle,
            index,
            state_published_ns: first.map_or(0, |f| f.state_published_ns),
            torque_published_ns: first.map_or(0, |f| f.torque_published_ns),
            valid: u32::from(late.valid),
            applied: u32::from(late.applied),
            first_arrival: u32::from(first.is_some()),
            _reserved: 0,
        }
    }

    pub fn late_torque(&self) -> LateTorque {
        LateTorque {
            cycle: self.cycle,
            received_ns: self.received_ns,
            received_in_cycle: self.received_in_cycle,
            valid: self.valid != 0,
            applied: self.applied != 0,
            first_arrival: (self.first_arrival != 0).then_some(FirstArrival {
                state_published_ns: self.state_published_ns,
                torque_published_ns: self.torque_published_ns,
            }),
        }
    }
}

/// `name` NUL-padded into a [`HelloMsg`] name field (cut at [`HELLO_NAME_BYTES`]).
pub fn hello_name(name: &str) -> [u8; HELLO_NAME_BYTES] {
    let mut out = [0u8; HELLO_NAME_BYTES];
    for (slot, byte) in out.iter_mut().zip(name.bytes()) {
        *slot = byte;
    }
    out
}

/// A [`HelloMsg`] name field as text (up to the first NUL; invalid UTF-8 shown lossily).
pub fn hello_name_text(name: &[u8; HELLO_NAME_BYTES]) -> String {
    let end = name.iter().position(|b| *b == 0).unwrap_or(name.len());
    String::from_utf8_lossy(&name[..end]).into_owned()
}

/// A snapshot with more values than a [`SnapshotMsg`] carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error(
    "a controller snapshot of {len} values, more than the {SNAPSHOT_MAX_VALUES} a snapshot message carries"
)]
pub struct SnapshotTooLarge {
    pub len: usize,
}

impl SnapshotMsg {
    /// Fills the message in place (a loaned sample): no allocation.
    pub fn fill(
        &mut self,
        cycle: u64,
        index: u64,
        controller: &str,
        values: &[f64],
    ) -> Result<(), SnapshotTooLarge> {
        if values.len() > SNAPSHOT_MAX_VALUES {
            return Err(SnapshotTooLarge { len: values.len() });
        }
        self.cycle = cycle;
        self.index = index;
        self.kind = kind::SAMPLE;
        self.len = values.len() as u32;
        self.controller = [0; SNAPSHOT_NAME_BYTES];
        for (slot, byte) in self.controller.iter_mut().zip(controller.bytes()) {
            *slot = byte;
        }
        self.values[..values.len()].copy_from_slice(values);
        self.values[values.len()..].fill(0.0);
        Ok(())
    }

    /// The values used (a `len` beyond the array is cut to it).
    pub fn values(&self) -> &[f64] {
        &self.values[..(self.len as usize).min(SNAPSHOT_MAX_VALUES)]
    }

    /// The controller's name, up to the first NUL (invalid UTF-8 up to where it is valid).
    pub fn controller_name(&self) -> &str {
        let end = self
            .controller
            .iter()
            .position(|b| *b == 0)
            .unwrap_or(SNAPSHOT_NAME_BYTES);
        match std::str::from_utf8(&self.controller[..end]) {
            Ok(name) => name,
            Err(error) => {
                std::str::from_utf8(&self.controller[..error.valid_up_to()]).unwrap_or_default()
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::mem::{align_of, offset_of, size_of};

    use super::*;
    use crate::model::control::signals::SIGNAL_COUNT;
    use crate::wire::ProgressMsg;

    #[test]
    fn state_layout() {
        assert_eq!(size_of::<StateMsg>(), 88);
        assert_eq!(align_of::<StateMsg>(), 8);
        assert_eq!(offset_of!(StateMsg, cycle), 0);
        assert_eq!(offset_of!(StateMsg, kind), 8);
        assert_eq!(offset_of!(StateMsg, t), 16);
        assert_eq!(offset_of!(StateMsg, q), 24);
        assert_eq!(offset_of!(StateMsg, dq), 40);
        assert_eq!(offset_of!(StateMsg, scheduled_ns), 56);
        assert_eq!(offset_of!(StateMsg, wake_ns), 64);
        assert_eq!(offset_of!(StateMsg, published_ns), 72);
        assert_eq!(offset_of!(StateMsg, command_age_ns), 80);
    }

    #[test]
    fn command_layout() {
        assert_eq!(size_of::<CommandMsg>(), 272);
        assert_eq!(align_of::<CommandMsg>(), 8);
        assert_eq!(offset_of!(CommandMsg, cycle), 0);
        assert_eq!(offset_of!(CommandMsg, kind), 8);
        assert_eq!(offset_of!(CommandMsg, flags), 12);
        assert_eq!(offset_of!(CommandMsg, t), 16);
        assert_eq!(offset_of!(CommandMsg, signals), 24);
        assert_eq!(
            offset_of!(CommandMsg, state_published_ns),
            24 + 16 * SIGNAL_COUNT
        );
        assert_eq!(offset_of!(CommandMsg, state_received_ns), 256);
        assert_eq!(offset_of!(CommandMsg, published_ns), 264);
    }

    #[test]
    fn cycle_layout() {
        assert_eq!(size_of::<CycleStamps>(), 48);
        assert_eq!(size_of::<SwitchMsg>(), 40);
        assert_eq!(align_of::<CycleMsg>(), 8);
        assert_eq!(offset_of!(CycleMsg, cycle), 0);
        assert_eq!(offset_of!(CycleMsg, kind), 8);
        assert_eq!(offset_of!(CycleMsg, source), 12);
        assert_eq!(offset_of!(CycleMsg, t), 16);
        assert_eq!(offset_of!(CycleMsg, q), 24);
        assert_eq!(offset_of!(CycleMsg, noise), 56);
        assert_eq!(offset_of!(CycleMsg, stamps), 72);
        assert_eq!(offset_of!(CycleMsg, deadline_ns), 120);
        assert_eq!(offset_of!(CycleMsg, verdict), 152);
        assert_eq!(offset_of!(CycleMsg, switch_count), 172);
        assert_eq!(offset_of!(CycleMsg, torque_valid), 176);
        assert_eq!(offset_of!(CycleMsg, switches), 184);
        assert_eq!(offset_of!(CycleMsg, command_age_ns), 184 + 4 * 40);
        assert_eq!(size_of::<CycleMsg>(), 184 + 4 * 40 + 8);
    }

    #[test]
    fn late_torque_layout() {
        assert_eq!(size_of::<LateTorqueMsg>(), 64);
        assert_eq!(offset_of!(LateTorqueMsg, index), 24);
        assert_eq!(offset_of!(LateTorqueMsg, torque_published_ns), 40);
        assert_eq!(offset_of!(LateTorqueMsg, applied), 52);
        assert_eq!(offset_of!(LateTorqueMsg, first_arrival), 56);
    }

    #[test]
    fn progress_layout() {
        assert_eq!(size_of::<ProgressMsg>(), 32);
        assert_eq!(align_of::<ProgressMsg>(), 8);
        assert_eq!(offset_of!(ProgressMsg, cycles_completed), 0);
        assert_eq!(offset_of!(ProgressMsg, deadline_misses), 8);
        assert_eq!(offset_of!(ProgressMsg, late_torques), 16);
        assert_eq!(offset_of!(ProgressMsg, skipped_ticks), 24);
    }

    #[test]
    fn snapshot_layout_and_round_trip() {
        assert_eq!(align_of::<SnapshotMsg>(), 8);
        assert_eq!(offset_of!(SnapshotMsg, index), 8);
        assert_eq!(offset_of!(SnapshotMsg, kind), 16);
        assert_eq!(offset_of!(SnapshotMsg, len), 20);
        assert_eq!(offset_of!(SnapshotMsg, controller), 24);
        assert_eq!(offset_of!(SnapshotMsg, values), 56);
        assert_eq!(size_of::<SnapshotMsg>(), 56 + 8 * SNAPSHOT_MAX_VALUES);
        let mut message = SnapshotMsg::default();
        message.values[7] = 1.0;
        message.fill(250, 1, "anpid", &[1.5, -0.0, 2.0]).unwrap();
        assert_eq!(message.values(), &[1.5, -0.0, 2.0]);
        assert_eq!(message.values[7], 0.0);
        assert_eq!(message.controller_name(), "anpid");
        let too_many = vec![0.0; SNAPSHOT_MAX_VALUES + 1];
        assert_eq!(
            message.fill(0, 0, "x", &too_many),
            Err(SnapshotTooLarge {
                len: SNAPSHOT_MAX_VALUES + 1
            })
        );
        let long = "n".repeat(SNAPSHOT_NAME_BYTES + 5);
        message.fill(0, 0, &long, &[]).unwrap();
        assert_eq!(message.controller_name().len(), SNAPSHOT_NAME_BYTES);
    }

    #[test]
    fn type_names_are_versioned() {
        use iceoryx2::prelude::ZeroCopySend;
        // SAFETY: type_name only returns the static name the derive attached.
        let names = unsafe {
            [
                StateMsg::type_name(),
                CommandMsg::type_name(),
                CycleMsg::type_name(),
                LateTorqueMsg::type_name(),
                ProgressMsg::type_name(),
                SnapshotMsg::type_name(),
            ]
        };
        assert_eq!(
            names,
            [
                "anpid::StateMsg.v2",
                "anpid::CommandMsg.v2",
                "anpid::CycleMsg.v4",
                "anpid::LateTorqueMsg.v2",
                "anpid::ProgressMsg.v1",
                "anpid::SnapshotMsg.v1"
            ]
        );
    }

    #[test]
    fn command_round_trips_the_controller_output() {
        let output = ControllerOutput {
            t: 0.5,
            tau: nalgebra::Vector2::new(1.0, -2.0),
            k0: nalgebra::Vector2::new(3.0, 4.0),
            ..ControllerOutput::default()
        };
        let command = CommandMsg::from_output(7, &output);
        assert_eq!(command.output(), output);
        assert!(command.is_valid());
    }

    #[test]
    fn a_non_finite_torque_is_never_published() {
        let output = ControllerOutput {
            tau: nalgebra::Vector2::new(f64::NAN, 1.0),
            ..ControllerOutput::default()
        };
        let command = CommandMsg::from_output(3, &output);
        assert_eq!(command.tau(), [0.0; 2]);
        assert_eq!(command.flags, command_flags::NOT_FINITE);
        assert!(!command.is_valid());
    }
}

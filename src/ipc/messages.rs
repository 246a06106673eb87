//! The shared-memory messages: defined once, used by every process. `#[repr(C)]`, plain values
//! only (no pointers), and a versioned iceoryx2 type name: iceoryx2 matches types by name and
//! size but not by field layout, so a layout change must change the name (`.v2`, …).
//!
//! Per cycle k:
//! - the plant publishes [`StateMsg`] k (to the controller and the logger);
//! - the controller publishes [`CommandMsg`] k (to the plant and the logger);
//! - the plant publishes [`CycleMsg`] k once it has integrated cycle k (to the logger): what it
//!   applied and every stamp of the cycle, including the torque-received stamp it learns last;
//! - now and then the plant publishes a [`ProgressMsg`] for progress displays, on a channel of
//!   its own that may drop samples, so that no display can slow the loop.

use iceoryx2::prelude::ZeroCopySend;

use crate::control::ControllerOutput;
use crate::control::gain_law::PidGains;
use crate::cycle::{Actuation, PlantSample, TorqueSource};
use crate::latency::CycleStamps;

// SAFETY: CycleStamps is #[repr(C)] and holds only u64 fields: no pointers, no padding, valid
// for every bit pattern, so it may be shared between processes.
unsafe impl ZeroCopySend for CycleStamps {}

/// What a message stands for.
pub mod kind {
    /// A sample of the running loop.
    pub const SAMPLE: u32 = 0;
    /// The sender has finished; `cycle` is the number of cycles it completed.
    pub const END: u32 = 1;
    /// The sender is giving up; `cycle` is the cycle at which it failed.
    pub const ABORT: u32 = 2;
}

/// Plant → controller, logger: the state at tick k.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("anpid::StateMsg.v1")]
pub struct StateMsg {
    pub cycle: u64,
    pub kind: u32,
    pub _reserved: u32,
    pub t: f64,
    pub q: [f64; 2],
    pub dq: [f64; 2],
    pub scheduled_ns: u64,
    pub wake_ns: u64,
    pub published_ns: u64,
}

impl StateMsg {
    pub fn sample(&self) -> PlantSample {
        PlantSample {
            cycle: self.cycle,
            t: self.t,
            q: self.q,
            dq: self.dq,
        }
    }

    pub fn from_sample(sample: &PlantSample) -> Self {
        Self {
            cycle: sample.cycle,
            kind: kind::SAMPLE,
            t: sample.t,
            q: sample.q,
            dq: sample.dq,
            ..Self::default()
        }
    }
}

/// Controller → plant, logger: τ_k and every internal signal that produced it.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("anpid::CommandMsg.v1")]
pub struct CommandMsg {
    pub cycle: u64,
    pub kind: u32,
    pub _reserved: u32,
    pub t: f64,
    pub tau: [f64; 2],
    pub x: [f64; 2],
    pub dx: [f64; 2],
    pub x_d: [f64; 2],
    pub dx_d: [f64; 2],
    pub e: [f64; 2],
    pub de: [f64; 2],
    pub ev: [f64; 2],
    pub k0: [f64; 2],
    pub kp: [f64; 2],
    pub kd: [f64; 2],
    pub ki: [f64; 2],
    pub u_pid: [f64; 2],
    pub u_nn: [f64; 2],
    /// The state's publish stamp, echoed so that the plant can match and time the round trip.
    pub state_published_ns: u64,
    pub state_received_ns: u64,
    pub published_ns: u64,
}

impl CommandMsg {
    pub fn from_output(cycle: u64, output: &ControllerOutput) -> Self {
        Self {
            cycle,
            kind: kind::SAMPLE,
            _reserved: 0,
            t: output.t,
            tau: output.tau.into(),
            x: output.x.into(),
            dx: output.dx.into(),
            x_d: output.x_d.into(),
            dx_d: output.dx_d.into(),
            e: output.e.into(),
            de: output.de.into(),
            ev: output.ev.into(),
            k0: output.k0.into(),
            kp: [output.gains[0].kp, output.gains[1].kp],
            kd: [output.gains[0].kd, output.gains[1].kd],
            ki: [output.gains[0].ki, output.gains[1].ki],
            u_pid: output.u_pid.into(),
            u_nn: output.u_nn.into(),
            state_published_ns: 0,
            state_received_ns: 0,
            published_ns: 0,
        }
    }

    pub fn output(&self) -> ControllerOutput {
        let gains = |axis: usize| PidGains {
            kp: self.kp[axis],
            kd: self.kd[axis],
            ki: self.ki[axis],
        };
        ControllerOutput {
            t: self.t,
            tau: self.tau.into(),
            x: self.x.into(),
            dx: self.dx.into(),
            x_d: self.x_d.into(),
            dx_d: self.dx_d.into(),
            e: self.e.into(),
            de: self.de.into(),
            ev: self.ev.into(),
            k0: self.k0.into(),
            gains: [gains(0), gains(1)],
            u_pid: self.u_pid.into(),
            u_nn: self.u_nn.into(),
        }
    }
}

/// `TorqueSource` on the wire.
pub mod source {
    pub const CONTROLLER: u32 = 0;
    pub const HOLD: u32 = 1;
    pub const ZERO: u32 = 2;
}

fn source_code(source: TorqueSource) -> u32 {
    match source {
        TorqueSource::Controller => source::CONTROLLER,
        TorqueSource::Hold => source::HOLD,
        TorqueSource::Zero => source::ZERO,
    }
}

/// Plant → logger: cycle k, complete — the state, what was applied, every stamp.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("anpid::CycleMsg.v2")]
pub struct CycleMsg {
    pub cycle: u64,
    pub kind: u32,
    /// [`source`] code of the torque that was integrated.
    pub source: u32,
    pub t: f64,
    pub q: [f64; 2],
    pub dq: [f64; 2],
    pub tau: [f64; 2],
    pub noise: [f64; 2],
    pub applied: [f64; 2],
    pub stamps: CycleStamps,
    /// 1 when torque_k missed its deadline.
    pub deadline_missed: u32,
    /// Late torques (of earlier cycles) discarded while waiting in this cycle.
    pub late_discarded: u32,
}

impl CycleMsg {
    pub fn new(sample: &PlantSample, actuation: &Actuation, stamps: CycleStamps) -> Self {
        Self {
            cycle: sample.cycle,
            kind: kind::SAMPLE,
            source: source_code(actuation.source),
            t: sample.t,
            q: sample.q,
            dq: sample.dq,
            tau: actuation.tau,
            noise: actuation.noise,
            applied: actuation.applied,
            stamps,
            deadline_missed: u32::from(actuation.source.is_fallback()),
            late_discarded: 0,
        }
    }

    pub fn sample(&self) -> PlantSample {
        PlantSample {
            cycle: self.cycle,
            t: self.t,
            q: self.q,
            dq: self.dq,
        }
    }

    pub fn torque_source(&self) -> TorqueSource {
        match self.source {
            source::HOLD => TorqueSource::Hold,
            source::ZERO => TorqueSource::Zero,
            _ => TorqueSource::Controller,
        }
    }

    pub fn actuation(&self) -> Actuation {
        Actuation {
            cycle: self.cycle,
            source: self.torque_source(),
            tau: self.tau,
            noise: self.noise,
            applied: self.applied,
        }
    }
}

/// Plant → anyone watching: the run so far, about 20 times per second.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("anpid::ProgressMsg.v1")]
pub struct ProgressMsg {
    pub cycles_completed: u64,
    pub deadline_misses: u64,
    pub late_torques: u64,
    pub skipped_ticks: u64,
}

#[cfg(test)]
mod tests {
    use std::mem::{align_of, offset_of, size_of};

    use super::*;

    #[test]
    fn state_layout() {
        assert_eq!(size_of::<StateMsg>(), 80);
        assert_eq!(align_of::<StateMsg>(), 8);
        assert_eq!(offset_of!(StateMsg, cycle), 0);
        assert_eq!(offset_of!(StateMsg, kind), 8);
        assert_eq!(offset_of!(StateMsg, t), 16);
        assert_eq!(offset_of!(StateMsg, q), 24);
        assert_eq!(offset_of!(StateMsg, dq), 40);
        assert_eq!(offset_of!(StateMsg, scheduled_ns), 56);
        assert_eq!(offset_of!(StateMsg, wake_ns), 64);
        assert_eq!(offset_of!(StateMsg, published_ns), 72);
    }

    #[test]
    fn command_layout() {
        assert_eq!(size_of::<CommandMsg>(), 272);
        assert_eq!(align_of::<CommandMsg>(), 8);
        assert_eq!(offset_of!(CommandMsg, cycle), 0);
        assert_eq!(offset_of!(CommandMsg, kind), 8);
        assert_eq!(offset_of!(CommandMsg, t), 16);
        assert_eq!(offset_of!(CommandMsg, tau), 24);
        assert_eq!(offset_of!(CommandMsg, x), 40);
        assert_eq!(offset_of!(CommandMsg, u_nn), 232);
        assert_eq!(offset_of!(CommandMsg, state_published_ns), 248);
        assert_eq!(offset_of!(CommandMsg, state_received_ns), 256);
        assert_eq!(offset_of!(CommandMsg, published_ns), 264);
    }

    #[test]
    fn cycle_layout() {
        assert_eq!(size_of::<CycleStamps>(), 48);
        assert_eq!(size_of::<CycleMsg>(), 160);
        assert_eq!(align_of::<CycleMsg>(), 8);
        assert_eq!(offset_of!(CycleMsg, cycle), 0);
        assert_eq!(offset_of!(CycleMsg, kind), 8);
        assert_eq!(offset_of!(CycleMsg, source), 12);
        assert_eq!(offset_of!(CycleMsg, t), 16);
        assert_eq!(offset_of!(CycleMsg, q), 24);
        assert_eq!(offset_of!(CycleMsg, applied), 88);
        assert_eq!(offset_of!(CycleMsg, stamps), 104);
        assert_eq!(offset_of!(CycleMsg, deadline_missed), 152);
        assert_eq!(offset_of!(CycleMsg, late_discarded), 156);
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
    fn type_names_are_versioned() {
        use iceoryx2::prelude::ZeroCopySend;
        assert_eq!(unsafe { StateMsg::type_name() }, "anpid::StateMsg.v1");
        assert_eq!(unsafe { CommandMsg::type_name() }, "anpid::CommandMsg.v1");
        assert_eq!(unsafe { CycleMsg::type_name() }, "anpid::CycleMsg.v2");
        assert_eq!(unsafe { ProgressMsg::type_name() }, "anpid::ProgressMsg.v1");
    }

    #[test]
    fn command_round_trips_the_controller_output() {
        let output = ControllerOutput {
            t: 0.5,
            tau: nalgebra::Vector2::new(1.0, -2.0),
            k0: nalgebra::Vector2::new(3.0, 4.0),
            gains: [
                PidGains {
                    kp: 1.0,
                    kd: 2.0,
                    ki: 3.0,
                },
                PidGains {
                    kp: 4.0,
                    kd: 5.0,
                    ki: 6.0,
                },
            ],
            ..ControllerOutput::default()
        };
        assert_eq!(CommandMsg::from_output(7, &output).output(), output);
    }
}

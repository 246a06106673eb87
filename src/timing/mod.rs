//! The timing rules of one cycle, written once for simulated and real time: the per-cycle
//! state machine that decides on-time, late, missed and the torque in force ([`machine`]), and
//! the plant side and the controller side of a cycle ([`cycle`]), which the in-process runner
//! and the IPC processes both drive.
//!
//! May use: [`crate::model`] and [`crate::config`]. No I/O and no clock: every instant is an
//! argument.

pub mod cycle;
pub mod machine;

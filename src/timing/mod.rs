//! The timing rules of one cycle, written once for simulated and real time: the per-cycle
//! state machine that decides on-time, late, missed and the torque in force ([`machine`]), and
//! the plant side and the controller side of a cycle ([`cycle`]), which the in-process runner
//! and the IPC processes both drive; and the [`clock`] and stop token the loops are given.
//!
//! May use: [`crate::model`] and [`crate::config`]. No I/O and no clock: every instant is an
//! argument, or comes from a [`clock::Clock`] passed in.

pub mod clock;
pub mod cycle;
pub mod machine;

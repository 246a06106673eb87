//! The timing rules of one cycle, written once for simulated and real time: the per-cycle
//! state machine that decides on-time, late, missed and the torque in force ([`machine`]), and
//! the plant side and the controller side of a cycle ([`cycle`]), which the in-process runner
//! and the IPC processes both drive; the [`clock`] and stop token the loops are given; and the
//! [`clock_offset`] estimate that reads another host's stamps beside the plant's, and the
//! [`clock_drift`] check of that estimate against the run's own cycles.
//!
//! May use: [`crate::model`], [`crate::wire`] and [`crate::config`]. No I/O and no clock: every instant is an
//! argument, or comes from a [`clock::Clock`] passed in.

pub mod clock;
pub mod clock_drift;
pub mod clock_offset;
pub mod cycle;
pub mod first_arrival;
pub mod machine;

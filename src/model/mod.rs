//! The pure core: the arm's dynamics and kinematics ([`arm`]), the controllers ([`control`]),
//! the reference trajectories ([`reference`]), the measurement noise ([`noise`]) and the
//! tracking metrics ([`metrics`]), with the lossless number formats they are stored in
//! ([`lossless`]) and how an error reads as one sentence ([`errors`]).
//!
//! May use: nothing of this crate outside this layer. No I/O, no clock, no allocation in any
//! `step`: every state is explicit and time comes in as an argument.

pub mod arm;
pub mod control;
pub mod errors;
pub mod lossless;
pub mod metrics;
pub mod noise;
pub mod reference;

//! The machine the loop runs on: clocks, absolute sleeps and the real-time setup (CPU pinning,
//! SCHED_FIFO, mlockall, the RT throttle) in [`rt`]; the per-cycle stamps and their
//! HdrHistograms in [`latency`]; the background load (stress-ng) and /proc sampling in
//! [`load`]; the termination signals and the flag the loops poll in [`signals`]; the real clock
//! and stop token the processes pass to their loops in [`clock`].
//!
//! May use: [`crate::model`], [`crate::wire`], [`crate::config`], [`crate::timing`].

pub mod clock;
pub mod latency;
pub mod load;
pub mod rt;
pub mod signals;

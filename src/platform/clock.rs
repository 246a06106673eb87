//! The real [`Clock`] and [`StopToken`] the processes hand their loops: `CLOCK_MONOTONIC` with
//! absolute sleeps ([`crate::platform::rt`]), and the termination signal flag
//! ([`crate::platform::signals`]).

use crate::timing::clock::{Clock, StopToken};

/// `CLOCK_MONOTONIC`: [`crate::platform::rt::now_ns`] and [`crate::platform::rt::wait_until_ns`].
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        crate::platform::rt::now_ns()
    }

    fn wait_until_ns(&self, deadline_ns: u64, spin_ns: u64) -> u64 {
        crate::platform::rt::wait_until_ns(deadline_ns, spin_ns)
    }
}

/// Stop once SIGINT, SIGTERM or SIGHUP arrived
/// ([`crate::platform::signals::install_termination_handler`]).
#[derive(Debug, Clone, Copy, Default)]
pub struct TerminationSignal;

impl StopToken for TerminationSignal {
    fn stop_requested(&self) -> bool {
        crate::platform::signals::termination_requested()
    }
}

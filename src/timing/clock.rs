//! Time and the request to stop, as the loops see them: passed in, never read from a global.
//!
//! The plant and controller loops take a [`Clock`] and a [`StopToken`] as arguments. A real run
//! gives them the monotonic clock and the termination signal flag (`crate::platform`); a test
//! gives them a [`ScriptedClock`] and a [`StopAfter`], and drives the same loop through a miss,
//! a late torque and a stop without a single real sleep. (The model is copper-rs's injectable
//! `RobotClock`.)

use std::cell::Cell;
use std::rc::Rc;

/// The loop's clock: nanoseconds on a monotonic time line, and a wait until an instant on it.
pub trait Clock {
    /// Now, in nanoseconds. Real-time safe: no allocation, no lock.
    fn now_ns(&self) -> u64;

    /// Waits until `deadline_ns` (absolute, so that a period grid never drifts) and returns
    /// the instant it woke; returns at once if the deadline has passed. The last `spin_ns`
    /// before the deadline may be spent spinning instead of sleeping.
    fn wait_until_ns(&self, deadline_ns: u64, spin_ns: u64) -> u64;
}

impl<C: Clock + ?Sized> Clock for &C {
    fn now_ns(&self) -> u64 {
        (**self).now_ns()
    }

    fn wait_until_ns(&self, deadline_ns: u64, spin_ns: u64) -> u64 {
        (**self).wait_until_ns(deadline_ns, spin_ns)
    }
}

/// Whether the loop was asked to stop (a termination signal, in a real process).
pub trait StopToken {
    /// True once a stop was requested. Real-time safe: one load, no lock.
    fn stop_requested(&self) -> bool;
}

impl<S: StopToken + ?Sized> StopToken for &S {
    fn stop_requested(&self) -> bool {
        (**self).stop_requested()
    }
}

/// A clock that moves only when told to: by [`ScriptedClock::set`] and [`ScriptedClock::advance`],
/// and by waits, which jump to their deadline (plus a scripted oversleep). Clones share one time
/// line, so that a test's scripted transport and the loop under test see the same instant.
#[derive(Debug, Clone, Default)]
pub struct ScriptedClock {
    now_ns: Rc<Cell<u64>>,
    /// Added to every wake: a wait that always oversleeps this much.
    oversleep_ns: Rc<Cell<u64>>,
    waits: Rc<Cell<u64>>,
}

impl ScriptedClock {
    /// A clock standing at `start_ns`.
    pub fn at(start_ns: u64) -> Self {
        let clock = Self::default();
        clock.set(start_ns);
        clock
    }

    /// Moves the clock to `now_ns`; it never goes back (a monotonic clock does not).
    pub fn set(&self, now_ns: u64) {
        self.now_ns.set(self.now_ns.get().max(now_ns));
    }

    /// Moves the clock forward by `by_ns`.
    pub fn advance(&self, by_ns: u64) {
        self.now_ns.set(self.now_ns.get().saturating_add(by_ns));
    }

    /// From now on, every wait wakes `oversleep_ns` after its deadline.
    pub fn oversleep(&self, oversleep_ns: u64) {
        self.oversleep_ns.set(oversleep_ns);
    }

    /// How many waits the clock has served.
    pub fn waits(&self) -> u64 {
        self.waits.get()
    }
}

impl Clock for ScriptedClock {
    fn now_ns(&self) -> u64 {
        self.now_ns.get()
    }

    fn wait_until_ns(&self, deadline_ns: u64, _spin_ns: u64) -> u64 {
        self.waits.set(self.waits.get() + 1);
        if self.now_ns() < deadline_ns {
            self.set(deadline_ns.saturating_add(self.oversleep_ns.get()));
        }
        self.now_ns()
    }
}

/// A stop token that a test trips by hand ([`StopAfter::request`]) or that trips itself after
/// it was asked `checks` times.
#[derive(Debug, Clone, Default)]
pub struct StopAfter {
    remaining_checks: Rc<Cell<Option<u64>>>,
    requested: Rc<Cell<bool>>,
}

impl StopAfter {
    /// A token that is never tripped unless [`Self::request`] is called.
    pub fn never() -> Self {
        Self::default()
    }

    /// A token that says "stop" from its `checks + 1`-th question on.
    pub fn after_checks(checks: u64) -> Self {
        let token = Self::default();
        token.remaining_checks.set(Some(checks));
        token
    }

    /// Asks to stop now.
    pub fn request(&self) {
        self.requested.set(true);
    }
}

impl StopToken for StopAfter {
    fn stop_requested(&self) -> bool {
        if let Some(left) = self.remaining_checks.get() {
            if left == 0 {
                self.requested.set(true);
            } else {
                self.remaining_checks.set(Some(left - 1));
            }
        }
        self.requested.get()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scripted_wait_jumps_to_its_deadline_and_never_back() {
        let clock = ScriptedClock::at(1_000);
        assert_eq!(clock.wait_until_ns(5_000, 0), 5_000);
        // A deadline already past returns at once, without moving the clock.
        assert_eq!(clock.wait_until_ns(2_000, 0), 5_000);
        clock.oversleep(300);
        assert_eq!(clock.wait_until_ns(6_000, 0), 6_300);
        clock.set(10);
        assert_eq!(clock.now_ns(), 6_300);
        assert_eq!(clock.waits(), 3);
        let shared = clock.clone();
        shared.advance(700);
        assert_eq!(clock.now_ns(), 7_000);
    }

    #[test]
    fn a_stop_token_trips_after_its_checks_or_by_hand() {
        let token = StopAfter::after_checks(2);
        assert!(!token.stop_requested());
        assert!(!token.stop_requested());
        assert!(token.stop_requested());
        assert!(token.stop_requested());
        let manual = StopAfter::never();
        assert!(!manual.stop_requested());
        manual.clone().request();
        assert!(manual.stop_requested());
    }
}

//! Which late torque is the *first arrival* of its cycle's torque, the one whose round trip
//! counts ([`FirstArrival`]).
//!
//! With `late = "apply"` the plant waits to the next tick; a torque that comes after it is
//! taken during a later cycle's wait, when its own cycle's record (and its stamps) has already
//! gone. Its round trip is then carried by its late torque's record instead: the first one for
//! that cycle, if that cycle's own wait took no torque. The plant applies this rule as the
//! torques come, and the log check applies it again to the records, so both count the same
//! arrivals.
//!
//! The window is [`FIRST_ARRIVAL_WINDOW`] cycles: a torque that comes later than that after its
//! own cycle counts as missing in the round trip (at 1 kHz: more than a second late).

use crate::timing::machine::FirstArrival;

/// How many of the latest cycles the rule remembers.
pub const FIRST_ARRIVAL_WINDOW: usize = 1024;

#[derive(Debug, Clone, Copy, Default)]
struct Slot {
    /// The cycle this slot holds, +1 (0: empty).
    cycle_plus_one: u64,
    state_published_ns: u64,
    /// Its wait took no torque, and no late one has come for it yet.
    awaiting: bool,
}

/// The latest cycles' state stamps and whether each still awaits its torque. Allocated once,
/// before the loop; [`Self::end_cycle`] and [`Self::take`] are **RT-safe**.
#[derive(Debug, Clone)]
pub struct AwaitedTorques {
    slots: Box<[Slot]>,
}

impl Default for AwaitedTorques {
    fn default() -> Self {
        Self::new()
    }
}

impl AwaitedTorques {
    pub fn new() -> Self {
        Self {
            slots: vec![Slot::default(); FIRST_ARRIVAL_WINDOW].into_boxed_slice(),
        }
    }

    fn slot(&mut self, cycle: u64) -> &mut Slot {
        &mut self.slots[(cycle % FIRST_ARRIVAL_WINDOW as u64) as usize]
    }

    /// Cycle `cycle` ended: its state went out at `state_published_ns`, and its wait took its
    /// own torque or not.
    pub fn end_cycle(&mut self, cycle: u64, state_published_ns: u64, took_its_torque: bool) {
        *self.slot(cycle) = Slot {
            cycle_plus_one: cycle + 1,
            state_published_ns,
            awaiting: !took_its_torque,
        };
    }

    /// Whether the window holds `cycle` (it has ended, and not more than the window ago).
    pub fn holds(&self, cycle: u64) -> bool {
        self.slots[(cycle % FIRST_ARRIVAL_WINDOW as u64) as usize].cycle_plus_one == cycle + 1
    }

    /// A late torque of `cycle`, published by the controller at `torque_published_ns`: the
    /// stamps of its round trip if it is the first arrival of a torque its cycle awaited (the
    /// cycle then awaits no more), `None` otherwise (a second copy, a cycle whose wait took its
    /// torque, one outside the window, or one not ended yet).
    pub fn take(&mut self, cycle: u64, torque_published_ns: u64) -> Option<FirstArrival> {
        let slot = self.slot(cycle);
        if slot.cycle_plus_one != cycle + 1 || !slot.awaiting {
            return None;
        }
        slot.awaiting = false;
        Some(FirstArrival {
            state_published_ns: slot.state_published_ns,
            torque_published_ns,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_first_late_torque_of_a_cycle_that_took_none_carries_its_round_trip() {
        let mut awaited = AwaitedTorques::new();
        awaited.end_cycle(0, 100, true);
        awaited.end_cycle(1, 200, false);
        // Cycle 0 took its torque: a late copy is no first arrival.
        assert_eq!(awaited.take(0, 150), None);
        // Cycle 2 has not ended: its torque is not late.
        assert_eq!(awaited.take(2, 250), None);
        assert_eq!(
            awaited.take(1, 260),
            Some(FirstArrival {
                state_published_ns: 200,
                torque_published_ns: 260
            })
        );
        assert_eq!(awaited.take(1, 260), None, "a second copy");
        // Out of the window: the slot holds a later cycle.
        let far = 1 + FIRST_ARRIVAL_WINDOW as u64;
        awaited.end_cycle(3, 300, false);
        awaited.end_cycle(far + 2, 900, false);
        assert!(!awaited.holds(3));
        assert_eq!(awaited.take(3, 310), None);
        assert!(awaited.take(far + 2, 910).is_some());
    }
}

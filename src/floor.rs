//! The machine's floor (`anpid baseline`) as data, and the loop's percentiles divided by it.
//!
//! The floor is measured by the `anpid baseline` command; this module holds what it measures,
//! so that a run report that carries a floor (`anpid run --baseline`) can be read and gated by
//! the library.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::latency::PercentileSummary;

/// What `anpid baseline` measures, with the RT setup of the loop.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Floor {
    pub rate_hz: f64,
    pub cycles: u64,
    /// Wake lateness of an absolute-grid sleep (+ the configured spin), no IPC.
    pub timer_wake_late_us: PercentileSummary,
    /// Grid points the timer measurement skipped because a wake was later than them (as
    /// cyclictest does).
    #[serde(default)]
    pub timer_skipped: u64,
    /// Two-process iceoryx2 round trip, state payload out, command payload back.
    pub pingpong_round_trip_us: PercentileSummary,
    pub ping_sched: String,
    pub pong_sched: String,
    /// Every RT step of the measuring (ping) process, one line each.
    #[serde(default)]
    pub ping_rt_steps: Vec<String>,
}

/// A loop stage and the floor measurement it is compared with.
#[derive(Debug, Clone, Copy)]
pub struct FloorPair {
    /// The loop's stage ([`crate::latency::Stage::name`]).
    pub stage: &'static str,
    /// The floor measurement in words.
    pub reference: &'static str,
    pick: fn(&Floor) -> &PercentileSummary,
}

impl FloorPair {
    pub fn floor<'a>(&self, floor: &'a Floor) -> &'a PercentileSummary {
        (self.pick)(floor)
    }
}

/// The stages a floor bounds from below: wake lateness by the bare timer, the round trip by the
/// bare iceoryx2 ping-pong.
pub const FLOOR_PAIRS: [FloorPair; 2] = [
    FloorPair {
        stage: "wake_late",
        reference: "timer floor",
        pick: |floor| &floor.timer_wake_late_us,
    },
    FloorPair {
        stage: "round_trip",
        reference: "iceoryx2 ping-pong",
        pick: |floor| &floor.pingpong_round_trip_us,
    },
];

/// One stage of the loop beside its floor.
#[derive(Debug, Clone, Copy)]
pub struct FloorComparison {
    pub pair: FloorPair,
    pub run: PercentileSummary,
    pub floor: PercentileSummary,
}

impl FloorComparison {
    /// run / floor at one percentile.
    pub fn ratio(&self, pick: fn(&PercentileSummary) -> f64) -> f64 {
        pick(&self.run) / pick(&self.floor)
    }
}

/// Every stage of `latency_us` (a run's percentiles by stage name) that has a floor.
pub fn compare(
    floor: &Floor,
    latency_us: &BTreeMap<String, PercentileSummary>,
) -> Vec<FloorComparison> {
    FLOOR_PAIRS
        .iter()
        .filter_map(|pair| {
            latency_us.get(pair.stage).map(|run| FloorComparison {
                pair: *pair,
                run: *run,
                floor: *pair.floor(floor),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(p50: f64) -> PercentileSummary {
        PercentileSummary {
            p50,
            p90: p50 * 2.0,
            p99: p50 * 3.0,
            p999: p50 * 4.0,
            p9999: p50 * 5.0,
            max: p50 * 6.0,
            count: 1000,
        }
    }

    #[test]
    fn each_stage_is_divided_by_its_own_floor() {
        let floor = Floor {
            rate_hz: 1000.0,
            cycles: 1000,
            timer_wake_late_us: summary(10.0),
            timer_skipped: 0,
            pingpong_round_trip_us: summary(4.0),
            ping_sched: String::new(),
            pong_sched: String::new(),
            ping_rt_steps: Vec::new(),
        };
        let latency = BTreeMap::from([
            ("wake_late".to_owned(), summary(20.0)),
            ("round_trip".to_owned(), summary(6.0)),
            ("compute".to_owned(), summary(1.0)),
        ]);
        let rows = compare(&floor, &latency);
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].pair.stage, "wake_late");
        assert_eq!(rows[0].ratio(|s| s.p50), 2.0);
        assert_eq!(rows[1].ratio(|s| s.p99), 1.5);
    }
}

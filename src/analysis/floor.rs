//! The machine's floor (`anpid baseline`) as data, and the loop's percentiles divided by it.
//!
//! The floor is measured by the `anpid baseline` command with the loops of this module (the
//! timer floor and the raw iceoryx2 ping-pong); the module also holds what they measure, so
//! that a run report that carries a floor (`anpid run --baseline`) can be read and gated by the
//! library.

use crate::platform::clock::{MonotonicClock, TerminationSignal};
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use std::time::Duration;

use crate::config::Config;
use crate::ipc::{self, IpcSetupError, Qos, RunNames, Services};
use crate::platform::latency::{PercentileSummary, new_latency_histogram};
use crate::platform::rt;
use crate::wire::{CommandMsg, StateMsg, kind};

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
    /// `anpid baseline --zenoh ENDPOINT`: the raw Zenoh ping-pong to that controller host,
    /// the loop's payloads and QoS, at the same rate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub zenoh: Option<ZenohFloor>,
}

/// The floor of a link to a controller host.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ZenohFloor {
    pub endpoint: String,
    /// How the pinger waited for each pong: the run's `loop.link_wait`, as the loop's link
    /// ends wait for their samples.
    #[serde(default = "event_wait")]
    pub wait: crate::config::WaitStrategy,
    pub round_trip_us: PercentileSummary,
}

fn event_wait() -> crate::config::WaitStrategy {
    crate::config::WaitStrategy::Event
}

/// A loop stage and the floor measurement it is compared with.
#[derive(Debug, Clone, Copy)]
pub struct FloorPair {
    /// The loop's stage ([`crate::platform::latency::Stage::name`]).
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

/// The loop's percentiles beside the floor's, as ratios: the text `anpid run --baseline`
/// prints after its report.
pub fn compare_text(floor: &Floor, latency_us: &BTreeMap<String, PercentileSummary>) -> String {
    let mut out = String::from("\nloop vs floor (same RT setup, same run):\n");
    for row in compare(floor, latency_us) {
        out.push_str(&format!(
            "{:<11} vs {:<19}",
            row.pair.stage, row.pair.reference
        ));
        for (name, pick) in [
            ("p50", (|s| s.p50) as fn(&PercentileSummary) -> f64),
            ("p99", |s| s.p99),
            ("p99.9", |s| s.p999),
        ] {
            out.push_str(&format!(
                "  {name} {:.2}/{:.2} us = {:.2}x",
                pick(&row.run),
                pick(&row.floor),
                row.ratio(pick)
            ));
        }
        out.push('\n');
    }
    out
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
            zenoh: None,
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

// --- the measuring loops (real-time: no allocation inside the loops) ---------------------------

/// Why the ping-pong measurement failed.
#[derive(Debug, thiserror::Error)]
pub enum PingPongError {
    #[error("the ping-pong's iceoryx2 setup")]
    Setup(#[from] IpcSetupError),
    #[error("the pong process did not connect within {timeout_ms} ms")]
    NotConnected { timeout_ms: u64 },
    #[error("cannot send ping-pong message {cycle}")]
    Send {
        cycle: u64,
        #[source]
        source: iceoryx2::port::SendError,
    },
    #[error("cannot receive the ping-pong reply to {cycle}")]
    Receive {
        cycle: u64,
        #[source]
        source: iceoryx2::port::ReceiveError,
    },
    #[error("no pong for ping {cycle} within 1 s")]
    NoReply { cycle: u64 },
    #[error("the ping process went silent for 10 s")]
    Silent,
}

/// Wake lateness on the absolute grid; returns it and the grid points skipped. Like cyclictest
/// (`while (now > next) next += interval`) and the loop's `overrun = "skip"`, grid points that
/// passed while a wake was late are skipped: measuring them would turn one host stall into a
/// run of ever smaller latenesses (a 5 ms stall at 10 kHz: 50 samples) and inflate every
/// percentile beyond what cyclictest reports for the same machine.
pub fn timer_floor(period_ns: u64, spin_ns: u64, cycles: u64) -> (PercentileSummary, u64) {
    let mut histogram = new_latency_histogram();
    let mut scheduled = rt::now_ns() + 2_000_000;
    let mut skipped = 0;
    for _ in 0..cycles {
        let woke = rt::wait_until_ns(scheduled, spin_ns);
        histogram.saturating_record(woke.saturating_sub(scheduled).max(1));
        scheduled += period_ns;
        while woke > scheduled {
            scheduled += period_ns;
            skipped += 1;
        }
    }
    (PercentileSummary::of(&histogram), skipped)
}

/// The ping side of the raw iceoryx2 ping-pong: `cycles` state payloads out on the grid (back to
/// back when `period_ns` is 0), each answered by a command payload; the round trips.
pub fn ping(
    config: &Config,
    names: &RunNames,
    period_ns: u64,
    cycles: u64,
) -> Result<PercentileSummary, PingPongError> {
    let node = ipc::create_node(names, "ping")?;
    let services = Services::create(
        &node,
        names,
        Qos {
            max_buffer: crate::wire::PEER_BUFFER,
            lossless: false,
        },
    )?;
    let publisher = ipc::publisher(&services.state)?;
    let subscriber = ipc::subscriber(&services.command, crate::wire::PEER_BUFFER)?;
    let notifier = ipc::notifier(&services.state_event)?;
    let listener = ipc::listener(&services.command_event)?;
    let waited = std::time::Instant::now();
    use iceoryx2::service::port_factory::PortFactory as _;
    while services.command.dynamic_config().number_of_publishers() < 1 {
        if waited.elapsed() > Duration::from_millis(config.loop_.connect_timeout_ms) {
            return Err(PingPongError::NotConnected {
                timeout_ms: config.loop_.connect_timeout_ms,
            });
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let mut histogram = new_latency_histogram();
    let spin = config.loop_.spin_us * 1000;
    let t0 = rt::now_ns() + 2_000_000;
    for k in 0..=cycles {
        if period_ns > 0 {
            rt::wait_until_ns(t0 + k * period_ns, spin);
        }
        let kind_code = if k == cycles { kind::END } else { kind::SAMPLE };
        let sent = rt::now_ns();
        publisher
            .send_copy(StateMsg {
                cycle: k,
                kind: kind_code,
                published_ns: sent,
                ..StateMsg::default()
            })
            .map_err(|source| PingPongError::Send { cycle: k, source })?;
        let _ = notifier.notify();
        if k == cycles {
            break;
        }
        let deadline = sent + 1_000_000_000;
        loop {
            let reply = ipc::receive_until(
                &subscriber,
                &listener,
                config.loop_.plant_wait,
                deadline,
                &MonotonicClock,
                &TerminationSignal,
            )
            .map_err(|source| PingPongError::Receive { cycle: k, source })?;
            match reply {
                Some(reply) if reply.cycle == k => {
                    histogram.saturating_record((rt::now_ns() - sent).max(1));
                    break;
                }
                Some(_) => continue,
                None => return Err(PingPongError::NoReply { cycle: k }),
            }
        }
    }
    Ok(PercentileSummary::of(&histogram))
}

/// The echoing side of the ping-pong, until the ping's end marker.
pub fn pong(config: &Config, names: &RunNames) -> Result<(), PingPongError> {
    let node = ipc::create_node(names, "pong")?;
    let services = Services::open(
        &node,
        names,
        Duration::from_millis(config.loop_.connect_timeout_ms),
    )?;
    let subscriber = ipc::subscriber(&services.state, crate::wire::PEER_BUFFER)?;
    let listener = ipc::listener(&services.state_event)?;
    let publisher = ipc::publisher(&services.command)?;
    let notifier = ipc::notifier(&services.command_event)?;
    loop {
        let deadline = rt::now_ns() + 10_000_000_000;
        let received = ipc::receive_until(
            &subscriber,
            &listener,
            config.loop_.controller_wait,
            deadline,
            &MonotonicClock,
            &TerminationSignal,
        )
        .map_err(|source| PingPongError::Receive {
            cycle: u64::MAX,
            source,
        })?;
        let Some(state) = received else {
            return Err(PingPongError::Silent);
        };
        if state.kind != kind::SAMPLE {
            return Ok(());
        }
        publisher
            .send_copy(CommandMsg {
                cycle: state.cycle,
                published_ns: rt::now_ns(),
                ..CommandMsg::default()
            })
            .map_err(|source| PingPongError::Send {
                cycle: state.cycle,
                source,
            })?;
        let _ = notifier.notify();
    }
}

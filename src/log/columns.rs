//! The per-cycle table of a run, defined once: the columns of `anpid sim --csv` and
//! `anpid report --csv`, derived from the controller's signal list.

use super::LoggedCycle;
use crate::model::control::signals::SIGNALS;
use crate::wire::CycleStamps;

/// Column names, in order. Signal `s` of the controller gives `s_0` and `s_1` (x/y, or joint
/// 1/2 for τ).
pub fn header() -> Vec<String> {
    let mut columns: Vec<String> = ["cycle", "t", "q_0", "q_1", "dq_0", "dq_1"]
        .map(str::to_owned)
        .to_vec();
    for signal in SIGNALS {
        columns.push(format!("{signal}_0"));
        columns.push(format!("{signal}_1"));
    }
    columns.extend(
        [
            "command_flags",
            "torque_source",
            "tau_in_force_0",
            "tau_in_force_1",
            "applied_0",
            "applied_1",
            "noise_0",
            "noise_1",
            "switches",
            "verdict",
            "scheduled_ns",
            "wake_ns",
            "state_published_ns",
            "state_received_ns",
            "torque_published_ns",
            "torque_received_ns",
            "deadline_ns",
            "wait_end_ns",
            "late_discarded",
            "command_age_ns",
        ]
        .map(str::to_owned),
    );
    columns
}

/// The row of one cycle, matching [`header`]; a cycle without a logged command has empty
/// signal cells. Numbers use Rust's shortest round-trip formatting.
pub fn row(cycle: &LoggedCycle, out: &mut Vec<String>) {
    out.clear();
    let s = &cycle.sample;
    out.push(s.cycle.to_string());
    for value in [s.t, s.q[0], s.q[1], s.dq[0], s.dq[1]] {
        out.push(value.to_string());
    }
    match &cycle.command {
        Some(command) => {
            for pair in command.output.signals() {
                out.push(pair[0].to_string());
                out.push(pair[1].to_string());
            }
            out.push(command.flags.to_string());
        }
        None => out.extend(std::iter::repeat_n(String::new(), 2 * SIGNALS.len() + 1)),
    }
    let a = &cycle.actuation;
    out.push(format!("{:?}", a.source).to_lowercase());
    let (tau, applied) = (a.tau(), a.applied());
    for value in [
        tau[0], tau[1], applied[0], applied[1], a.noise[0], a.noise[1],
    ] {
        out.push(value.to_string());
    }
    // offset_ns:command_cycle pairs, e.g. "0:41 250000:42"; `-` for a fallback.
    let switches: Vec<String> = cycle
        .verdict
        .switches
        .as_slice()
        .iter()
        .map(|switch| {
            let from = switch
                .command_cycle
                .map_or_else(|| "-".to_owned(), |cycle| cycle.to_string());
            format!("{}:{from}", switch.offset_ns)
        })
        .collect();
    out.push(switches.join(" "));
    out.push(cycle.verdict.verdict.name().to_owned());
    let CycleStamps {
        scheduled_ns,
        wake_ns,
        state_published_ns,
        state_received_ns,
        torque_published_ns,
        torque_received_ns,
    } = cycle.stamps;
    for value in [
        scheduled_ns,
        wake_ns,
        state_published_ns,
        state_received_ns,
        torque_published_ns,
        torque_received_ns,
        cycle.verdict.deadline_ns.unwrap_or(0),
        cycle.verdict.wait_end_ns,
        u64::from(cycle.verdict.late_discarded),
        cycle.sample.command_age_ns,
    ] {
        out.push(value.to_string());
    }
}

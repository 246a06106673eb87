//! Every conversion between the domain types and the log's protobuf messages, in one place:
//! the writer encodes with these, the reader decodes with them, so the two cannot drift.

use super::proto::anpid as pb;
use crate::model::control::ControllerOutput;
use crate::model::control::signals::{SIGNAL_COUNT, SIGNALS, Signals};
use crate::platform::latency::Stage;
use crate::timing::cycle::{Actuation, PlantSample};
use crate::timing::machine::{
    CycleVerdict, FirstArrival, LateTorque, Switch, Switches, TorqueSource, Verdict,
};
use crate::wire::CycleStamps;

/// A message that decoded as protobuf but does not have the shape anpid writes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ShapeError(pub String);

fn set_pair(field: &mut Vec<f64>, values: [f64; 2]) {
    field.clear();
    field.extend_from_slice(&values);
}

fn pair(field: &str, values: &[f64]) -> Result<[f64; 2], ShapeError> {
    <[f64; 2]>::try_from(values).map_err(|_| {
        ShapeError(format!(
            "field {field} has {} values, expected 2",
            values.len()
        ))
    })
}

pub fn source_to_pb(source: TorqueSource) -> pb::TorqueSource {
    match source {
        TorqueSource::Controller => pb::TorqueSource::Controller,
        TorqueSource::Hold => pb::TorqueSource::Hold,
        TorqueSource::Zero => pb::TorqueSource::Zero,
    }
}

fn source_from_pb(code: i32) -> Result<TorqueSource, ShapeError> {
    match pb::TorqueSource::try_from(code) {
        Ok(pb::TorqueSource::Controller) => Ok(TorqueSource::Controller),
        Ok(pb::TorqueSource::Hold) => Ok(TorqueSource::Hold),
        Ok(pb::TorqueSource::Zero) => Ok(TorqueSource::Zero),
        Err(_) => Err(ShapeError(format!("unknown torque source {code}"))),
    }
}

fn verdict_to_pb(verdict: Verdict) -> pb::Verdict {
    match verdict {
        Verdict::OnTime => pb::Verdict::OnTime,
        Verdict::Missed => pb::Verdict::Missed,
        Verdict::MissedLate => pb::Verdict::MissedLate,
        Verdict::MissedInvalid => pb::Verdict::MissedInvalid,
        Verdict::Watchdog => pb::Verdict::Watchdog,
        Verdict::Invalid => pb::Verdict::Invalid,
    }
}

fn verdict_from_pb(code: i32) -> Result<Verdict, ShapeError> {
    Ok(match pb::Verdict::try_from(code) {
        Ok(pb::Verdict::OnTime) => Verdict::OnTime,
        Ok(pb::Verdict::Missed) => Verdict::Missed,
        Ok(pb::Verdict::MissedLate) => Verdict::MissedLate,
        Ok(pb::Verdict::MissedInvalid) => Verdict::MissedInvalid,
        Ok(pb::Verdict::Watchdog) => Verdict::Watchdog,
        Ok(pb::Verdict::Invalid) => Verdict::Invalid,
        Err(_) => return Err(ShapeError(format!("unknown verdict {code}"))),
    })
}

// --- /plant/state ------------------------------------------------------------------------------

pub fn encode_state(sample: &PlantSample, actuation: &Actuation, m: &mut pb::PlantState) {
    m.cycle = sample.cycle;
    m.t = sample.t;
    set_pair(&mut m.q, sample.q);
    set_pair(&mut m.dq, sample.dq);
    set_pair(&mut m.applied_torque, actuation.applied());
    set_pair(&mut m.noise, actuation.noise);
    set_pair(&mut m.tau, actuation.tau());
    m.torque_source = source_to_pb(actuation.source) as i32;
    m.command_age_ns = sample.command_age_ns;
}

/// The state and what was applied; the switches come from the cycle's timing record.
pub fn decode_state(m: &pb::PlantState) -> Result<(PlantSample, Actuation), ShapeError> {
    let sample = PlantSample {
        cycle: m.cycle,
        t: m.t,
        q: pair("q", &m.q)?,
        dq: pair("dq", &m.dq)?,
        command_age_ns: m.command_age_ns,
    };
    let tau = pair("tau", &m.tau)?;
    pair("applied_torque", &m.applied_torque)?;
    let source = source_from_pb(m.torque_source)?;
    let actuation = Actuation {
        cycle: m.cycle,
        source,
        noise: pair("noise", &m.noise)?,
        tau,
    };
    Ok((sample, actuation))
}

// --- /controller/command -----------------------------------------------------------------------

/// The message's signal fields in [`SIGNALS`] order: the one place that maps the field list
/// onto the schema (a test checks the names against the compiled `.proto`).
fn signal_fields(m: &mut pb::ControllerCommand) -> [&mut Vec<f64>; SIGNAL_COUNT] {
    [
        &mut m.tau,
        &mut m.x,
        &mut m.dx,
        &mut m.x_d,
        &mut m.dx_d,
        &mut m.e,
        &mut m.de,
        &mut m.ev,
        &mut m.k0,
        &mut m.kp,
        &mut m.kd,
        &mut m.ki,
        &mut m.u_pid,
        &mut m.u_nn,
    ]
}

pub fn encode_command(
    cycle: u64,
    output: &ControllerOutput,
    used: bool,
    flags: u32,
    m: &mut pb::ControllerCommand,
) {
    m.cycle = cycle;
    m.t = output.t;
    for (field, values) in signal_fields(m).into_iter().zip(output.signals()) {
        set_pair(field, values);
    }
    m.used = used;
    m.flags = flags;
}

pub fn decode_command(m: &mut pb::ControllerCommand) -> Result<ControllerOutput, ShapeError> {
    let t = m.t;
    let mut signals: Signals = [[0.0; 2]; SIGNAL_COUNT];
    for ((out, field), name) in signals.iter_mut().zip(signal_fields(m)).zip(SIGNALS) {
        *out = pair(name, field)?;
    }
    Ok(ControllerOutput::from_signals(t, &signals))
}

// --- /cycle/timing ------------------------------------------------------------------------------

pub fn encode_timing(stamps: &CycleStamps, verdict: &CycleVerdict, m: &mut pb::CycleTiming) {
    m.cycle = verdict.cycle;
    m.scheduled_ns = stamps.scheduled_ns;
    m.wake_ns = stamps.wake_ns;
    m.state_published_ns = stamps.state_published_ns;
    m.state_received_ns = stamps.state_received_ns;
    m.torque_published_ns = stamps.torque_published_ns;
    m.torque_received_ns = stamps.torque_received_ns;
    m.wake_late_us = stamps.stage(Stage::WakeLate).micros_or_zero();
    m.state_transfer_us = stamps.stage(Stage::StateTransfer).micros_or_zero();
    m.compute_us = stamps.stage(Stage::Compute).micros_or_zero();
    m.torque_transfer_us = stamps.stage(Stage::TorqueTransfer).micros_or_zero();
    m.round_trip_us = stamps.stage(Stage::RoundTrip).micros_or_zero();
    m.late_discarded = verdict.late_discarded;
    m.deadline_ns = verdict.deadline_ns.unwrap_or(0);
    m.wait_end_ns = verdict.wait_end_ns;
    m.verdict = verdict_to_pb(verdict.verdict) as i32;
    m.late_applied = verdict.late_applied;
    m.deferred_switches = verdict.deferred_switches;
    m.skipped_ticks = verdict.skipped_ticks;
    m.miss_streak = verdict.miss_streak;
    m.controller_lost = verdict.controller_lost;
    m.torque_valid = verdict.torque_valid;
    m.torque_arrived = verdict.torque_received_ns.is_some();
    let switches = verdict.switches.as_slice();
    m.switches.resize_with(switches.len(), Default::default);
    for (out, switch) in m.switches.iter_mut().zip(switches) {
        out.offset_ns = switch.offset_ns;
        set_pair(&mut out.tau, switch.tau);
        out.source = source_to_pb(switch.source) as i32;
        out.has_command = switch.command_cycle.is_some();
        out.command_cycle = switch.command_cycle.unwrap_or(0);
    }
}

/// The stamps and the verdict record; the verdict's `source` is filled in from the plant state
/// when the two are joined (it is logged there).
pub fn decode_timing(m: &pb::CycleTiming) -> Result<(CycleStamps, CycleVerdict), ShapeError> {
    let stamps = CycleStamps {
        scheduled_ns: m.scheduled_ns,
        wake_ns: m.wake_ns,
        state_published_ns: m.state_published_ns,
        state_received_ns: m.state_received_ns,
        torque_published_ns: m.torque_published_ns,
        torque_received_ns: m.torque_received_ns,
    };
    let mut switches = Switches::default();
    for switch in &m.switches {
        switches.push_logged(Switch {
            offset_ns: switch.offset_ns,
            tau: pair("switches.tau", &switch.tau)?,
            source: source_from_pb(switch.source)?,
            command_cycle: switch.has_command.then_some(switch.command_cycle),
        });
    }
    let verdict = verdict_from_pb(m.verdict)?;
    let verdict = CycleVerdict {
        cycle: m.cycle,
        scheduled_ns: m.scheduled_ns,
        wake_ns: m.wake_ns,
        deadline_ns: (m.deadline_ns != 0).then_some(m.deadline_ns),
        wait_end_ns: m.wait_end_ns,
        torque_received_ns: m.torque_arrived.then_some(m.torque_received_ns),
        torque_valid: m.torque_valid || !m.torque_arrived,
        verdict,
        source: if verdict == Verdict::OnTime {
            TorqueSource::Controller
        } else {
            TorqueSource::Hold
        },
        late_discarded: m.late_discarded,
        late_applied: m.late_applied,
        deferred_switches: m.deferred_switches,
        skipped_ticks: m.skipped_ticks,
        miss_streak: m.miss_streak,
        controller_lost: m.controller_lost,
        switches,
    };
    Ok((stamps, verdict))
}

// --- /cycle/late_torque -------------------------------------------------------------------------

pub fn encode_late(late: &LateTorque, index: u64) -> pb::LateTorque {
    let first = late.first_arrival;
    let (mut round_trip_us, mut torque_transfer_us) = (0.0, 0.0);
    for (stage, sample) in crate::platform::latency::late_arrival_samples(late)
        .into_iter()
        .flatten()
    {
        match stage {
            Stage::RoundTrip => round_trip_us = sample.micros_or_zero(),
            Stage::TorqueTransfer => torque_transfer_us = sample.micros_or_zero(),
            _ => {}
        }
    }
    pb::LateTorque {
        round_trip_us,
        torque_transfer_us,
        cycle: late.cycle,
        received_ns: late.received_ns,
        received_in_cycle: late.received_in_cycle,
        valid: late.valid,
        applied: late.applied,
        index,
        first_arrival: first.is_some(),
        state_published_ns: first.map_or(0, |f| f.state_published_ns),
        torque_published_ns: first.map_or(0, |f| f.torque_published_ns),
    }
}

/// The late torque and its running index.
pub fn decode_late(m: &pb::LateTorque) -> (LateTorque, u64) {
    (
        LateTorque {
            cycle: m.cycle,
            received_ns: m.received_ns,
            received_in_cycle: m.received_in_cycle,
            valid: m.valid,
            applied: m.applied,
            first_arrival: m.first_arrival.then_some(FirstArrival {
                state_published_ns: m.state_published_ns,
                torque_published_ns: m.torque_published_ns,
            }),
        },
        m.index,
    )
}

#[cfg(test)]
mod tests {
    use prost::Message as _;
    use prost_types::FileDescriptorSet;

    use super::*;

    #[test]
    fn the_schema_lists_the_signals_in_order() {
        let set = FileDescriptorSet::decode(super::super::FILE_DESCRIPTOR_SET).unwrap();
        let message = set
            .file
            .iter()
            .flat_map(|file| &file.message_type)
            .find(|message| message.name() == "ControllerCommand")
            .expect("ControllerCommand in the schema");
        let repeated_doubles: Vec<&str> = message
            .field
            .iter()
            .filter(|field| {
                field.r#type() == prost_types::field_descriptor_proto::Type::Double
                    && field.label() == prost_types::field_descriptor_proto::Label::Repeated
            })
            .map(|field| field.name())
            .collect();
        let mut expected = SIGNALS.to_vec();
        let mut sorted_schema = repeated_doubles.clone();
        expected.sort_unstable();
        sorted_schema.sort_unstable();
        assert_eq!(sorted_schema, expected, "the .proto and SIGNALS disagree");

        // Each signal lands in the schema field of its own name: encode distinct values and
        // read every packed field back by the number the schema gives its name.
        let mut signals = [[0.0; 2]; SIGNAL_COUNT];
        for (i, pair) in signals.iter_mut().enumerate() {
            *pair = [i as f64 + 0.5, -(i as f64)];
        }
        let mut m = pb::ControllerCommand::default();
        encode_command(
            0,
            &ControllerOutput::from_signals(0.0, &signals),
            true,
            0,
            &mut m,
        );
        let bytes = m.encode_to_vec();
        for (name, values) in SIGNALS.iter().zip(signals) {
            let number = message
                .field
                .iter()
                .find(|field| field.name() == *name)
                .map(|field| field.number() as u64)
                .unwrap();
            assert_eq!(packed_doubles(&bytes, number), values, "field {name}");
        }
    }

    /// The packed doubles of field `number` in an encoded message.
    fn packed_doubles(mut bytes: &[u8], number: u64) -> Vec<f64> {
        use prost::encoding::{WireType, decode_key, decode_varint};
        let mut found = Vec::new();
        while !bytes.is_empty() {
            let (tag, wire_type) = decode_key(&mut bytes).unwrap();
            match wire_type {
                WireType::LengthDelimited => {
                    let length = decode_varint(&mut bytes).unwrap() as usize;
                    let (field, rest) = bytes.split_at(length);
                    if u64::from(tag) == number {
                        found = field
                            .chunks_exact(8)
                            .map(|chunk| f64::from_le_bytes(chunk.try_into().unwrap()))
                            .collect();
                    }
                    bytes = rest;
                }
                WireType::Varint => {
                    decode_varint(&mut bytes).unwrap();
                }
                WireType::SixtyFourBit => bytes = &bytes[8..],
                WireType::ThirtyTwoBit => bytes = &bytes[4..],
                other => panic!("unexpected wire type {other:?}"),
            }
        }
        found
    }

    #[test]
    fn a_first_arrival_record_carries_its_cycles_round_trip_and_decodes_back() {
        let late = LateTorque {
            cycle: 7,
            received_ns: 9_500_000,
            received_in_cycle: 9,
            valid: true,
            applied: true,
            first_arrival: Some(FirstArrival {
                state_published_ns: 7_000_000,
                torque_published_ns: 9_000_000,
            }),
        };
        let m = encode_late(&late, 3);
        assert_eq!((m.round_trip_us, m.torque_transfer_us), (2500.0, 500.0));
        assert_eq!(decode_late(&m), (late, 3));
        // Not a first arrival, or no publication stamp: nothing to show.
        let plain = encode_late(
            &LateTorque {
                first_arrival: None,
                ..late
            },
            4,
        );
        assert_eq!((plain.round_trip_us, plain.torque_transfer_us), (0.0, 0.0));
        let unknown = encode_late(
            &LateTorque {
                first_arrival: Some(FirstArrival {
                    state_published_ns: 7_000_000,
                    torque_published_ns: 0,
                }),
                ..late
            },
            5,
        );
        assert_eq!(
            (unknown.round_trip_us, unknown.torque_transfer_us),
            (2500.0, 0.0)
        );
    }

    #[test]
    fn a_command_round_trips_through_the_schema() {
        let mut signals = [[0.0; 2]; SIGNAL_COUNT];
        for (i, pair) in signals.iter_mut().enumerate() {
            *pair = [i as f64, 100.0 + i as f64];
        }
        let output = ControllerOutput::from_signals(0.25, &signals);
        let mut m = pb::ControllerCommand::default();
        encode_command(3, &output, true, 0, &mut m);
        let mut decoded = pb::ControllerCommand::decode(&*m.encode_to_vec()).unwrap();
        assert_eq!(decode_command(&mut decoded).unwrap(), output);
    }
}
